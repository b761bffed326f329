"""The ``dance2video`` command: music in, a video of a dancer out."""

from __future__ import annotations

from generator.contract import cli as cliutil
from renderer.app.commands import make, demo, generate, render, features, styles, serve, live

# one module a subcommand, named as the command
COMMANDS = {
    module.__name__.rpartition(".")[2]: module
    for module in (make, demo, generate, render, features, styles, serve, live)
}


main = cliutil.entry_point("dance2video", __doc__, COMMANDS)

if __name__ == "__main__":
    raise SystemExit(main())
