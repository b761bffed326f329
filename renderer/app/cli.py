"""The ``dance2video`` command: music in, a video of a dancer out."""
from __future__ import annotations

from generator.contract import cli as cliutil
from renderer.app.commands import make, demo, generate, render, features, styles, serve

COMMANDS = {
    "make": make,
    "demo": demo,
    "generate": generate,
    "render": render,
    "features": features,
    "styles": styles,
    "serve": serve,
}


def build_parser():
    return cliutil.build_parser("dance2video", __doc__, COMMANDS)


def main(argv=None) -> int:
    return cliutil.run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
