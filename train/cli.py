"""The ``dance2video-train`` command: make data, train, fine-tune and evaluate."""
from __future__ import annotations

from generator.contract import cli as cliutil

COMMANDS = {
    "synth": "train.commands.synth",
    "corpus": "train.commands.corpus",
    "generator": "train.commands.generator",
    "prepare": "train.commands.prepare",
    "renderer": "train.commands.renderer",
    "evaluate": "train.commands.evaluate",
}


def build_parser():
    return cliutil.build_parser("dance2video-train", __doc__, COMMANDS)


def main(argv=None) -> int:
    return cliutil.run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
