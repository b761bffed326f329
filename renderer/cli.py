"""The ``dance2video`` command: music in, a video of a dancer out."""
from __future__ import annotations

import argparse

from generator.cliutil import add_module_commands, run_main

COMMANDS = {
    "make": "renderer.commands.make",
    "demo": "renderer.commands.demo",
    "generate": "renderer.commands.generate",
    "render": "renderer.commands.render",
    "features": "renderer.commands.features",
    "styles": "renderer.commands.styles",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dance2video", description=__doc__)
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    add_module_commands(sub, COMMANDS)
    return parser


def main(argv=None) -> int:
    return run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
