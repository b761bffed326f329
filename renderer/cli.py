"""The ``dance2video`` command: music in, a video of a dancer out."""
from __future__ import annotations

from generator import cliutil

COMMANDS = {
    "make": "renderer.commands.make",
    "demo": "renderer.commands.demo",
    "generate": "renderer.commands.generate",
    "render": "renderer.commands.render",
    "features": "renderer.commands.features",
    "styles": "renderer.commands.styles",
    "serve": "renderer.commands.serve",
}


def build_parser():
    return cliutil.build_parser("dance2video", __doc__, COMMANDS)


def main(argv=None) -> int:
    return cliutil.run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
