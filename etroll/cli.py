"""The ``etroll`` command: every package's commands under one entry point.

Every bad input ends in one line on stderr (``etroll CMD: error: ...``) and exit status 2, and no
output file is left behind.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from common import __version__
from common.cli import EXIT_USAGE, CliError, Parser

#: The packages whose ``commands.register(subparsers)`` add commands, in help order.
COMMAND_PACKAGES = ("twin", "augment", "learn", "real", "twinmode")


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = Parser(prog="etroll", description="E-TRoll Twin: the digital twin of the E-TRoll "
                    "tactile rolling gripper.")
    parser.add_argument("--version", action="version", version=f"etroll {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for pkg in COMMAND_PACKAGES:
        importlib.import_module(f"{pkg}.commands").register(sub)
    importlib.import_module("etroll.reproduce").register(sub)  # every package's work, end to end
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from common import cli, files

    cli.ASKED.clear()
    files.WRITTEN.clear()
    args = None
    try:
        args = build_parser().parse_args(argv)  # Ctrl-C while the commands load: one line too
        return int(args.func(args) or 0)
    except CliError as e:
        sys.stderr.write(f"etroll {args.command}: error: {e}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        prog = f"etroll {args.command}" if args is not None else "etroll"
        sys.stderr.write(f"{prog}: interrupted{cli.interrupted_outputs()}\n")
        return 130
    except BrokenPipeError:  # e.g. `etroll dataset info F | head`: stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
