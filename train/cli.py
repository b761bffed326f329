"""The ``dance2video-train`` command: make data, train, fine-tune and evaluate."""

from __future__ import annotations

from generator.contract import cli as cliutil
from train.commands import synth, corpus, generator, calibrate, prepare, renderer, evaluate

# one module a subcommand, named as the command
COMMANDS = {
    module.__name__.rpartition(".")[2]: module
    for module in (synth, corpus, generator, calibrate, prepare, renderer, evaluate)
}


main = cliutil.entry_point("dance2video-train", __doc__, COMMANDS)

if __name__ == "__main__":
    raise SystemExit(main())
