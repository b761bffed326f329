"""The ``dance2video`` command: music in, a video of a dancer out."""
from __future__ import annotations

from generator.contract import cli as cliutil

COMMANDS = {
    "make": "renderer.app.commands.make",
    "demo": "renderer.app.commands.demo",
    "generate": "renderer.app.commands.generate",
    "render": "renderer.app.commands.render",
    "features": "renderer.app.commands.features",
    "styles": "renderer.app.commands.styles",
    "serve": "renderer.app.commands.serve",
}


def build_parser():
    return cliutil.build_parser("dance2video", __doc__, COMMANDS)


def main(argv=None) -> int:
    return cliutil.run_main(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
