"""The ``dance2video-train`` command: make data, train, fine-tune and evaluate."""
from __future__ import annotations

import argparse

from generator.cliutil import add_module_commands, run_main

COMMANDS = {
    "synth": "train.commands.synth",
    "generator": "train.commands.generator",
    "prepare": "train.commands.prepare",
    "renderer": "train.commands.renderer",
    "evaluate": "train.commands.evaluate",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dance2video-train", description=__doc__)
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    add_module_commands(sub, COMMANDS)
    return parser


def main(argv=None) -> int:
    return run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
