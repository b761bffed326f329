"""What both command-line tools share: one-line errors with exit status 2."""

from __future__ import annotations

import argparse
import signal
import sys
from types import ModuleType

from generator.contract import files
from generator.contract.errors import InputError

EXIT_BAD_INPUT = 2


def run_main(parser: argparse.ArgumentParser, argv=None) -> int:
    """Parse, dispatch to ``args.func``, and turn bad input into one line on stderr."""
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return EXIT_BAD_INPUT
    prog = parser.prog
    files.install_stop_handler()  # SIGTERM unwinds the command: partial outputs go, status 143
    try:
        result = args.func(args)
        return int(result or 0)
    except files.Interrupted as err:
        return _stopped(prog, err.signum)
    except KeyboardInterrupt:
        return _stopped(prog, signal.SIGINT)
    except InputError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
    except OSError as err:  # disk full (ENOSPC), permissions, missing folders...: one line, exit 2
        where = f"{' '.join(str(err.filename).split())}: " if err.filename else ""
        print(f"{prog}: error: {where}{' '.join(str(err.strerror or err).split())}", file=sys.stderr)
    except MemoryError:
        print(f"{prog}: error: out of memory", file=sys.stderr)
    if files.stop_signal is not None:  # a stop signal, then an error while unwinding: still a stop
        return _stopped(prog, files.stop_signal)
    return EXIT_BAD_INPUT


def _stopped(prog: str, signum: int) -> int:
    """A command ended by SIGTERM or Ctrl-C: its partial outputs removed, one quiet line, 128 + signal."""
    files.remove_active()
    print(f"{prog}: stopped by {signal.Signals(signum).name}", file=sys.stderr)
    return 128 + int(signum)


def add_module_commands(subparsers, commands: dict[str, ModuleType]) -> None:
    """Each subcommand lives in its own module with ``add_arguments(p)`` and ``run(args)``
    and a one-line docstring used as its help (the modules import their heavy parts lazily)."""
    for name, module in commands.items():
        doc = (module.__doc__ or "").strip()
        p = subparsers.add_parser(
            name,
            help=doc.splitlines()[0] if doc else None,
            description=doc,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.set_defaults(func=module.run)


def build_parser(prog: str, description: str, commands: dict[str, ModuleType]) -> argparse.ArgumentParser:
    """A command with one subcommand per module of ``commands``."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    add_module_commands(sub, commands)
    return parser


def entry_point(prog: str, description: str, commands: dict[str, ModuleType]):
    """``main(argv=None) -> int`` of a command with these subcommands (what pyproject's scripts call)."""

    def main(argv=None) -> int:
        return run_main(build_parser(prog, description, commands), argv)

    main.__doc__ = f"The ``{prog}`` command."
    return main
