"""The ``dance2video-train`` command: make data, train, fine-tune and evaluate."""
from __future__ import annotations

from generator.contract import cli as cliutil
from train.commands import synth, corpus, generator, prepare, renderer, evaluate

COMMANDS = {
    "synth": synth,
    "corpus": corpus,
    "generator": generator,
    "prepare": prepare,
    "renderer": renderer,
    "evaluate": evaluate,
}


def build_parser():
    return cliutil.build_parser("dance2video-train", __doc__, COMMANDS)


def main(argv=None) -> int:
    return cliutil.run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
