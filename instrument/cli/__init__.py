"""The ``tweezers`` command tree: the instrument's commands, and the parser they share.

Each subcommand lives in its own module exposing ``register(subparsers)``, which adds an
``argparse`` parser whose ``func(args) -> int`` runs it. This package holds the commands that
need only the instrument (``measure``, ``advise``, ``figures``, ``emulate``); the web layer
adds its own (``serve``, ``run``) through :func:`build_parser`'s ``commands`` and
:mod:`server.cli` is the ``tweezers`` entry point. Options that mean the same thing have the
same name and help in every command (:mod:`instrument.cli.options`).

Exit status of every command: 0 done; 1 the measurement or session failed; 2 an option or a
request was refused (the message says which); 130 interrupted from the keyboard.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from .. import __version__
from ..threads import single_threaded_blas

__all__ = ["INSTRUMENT_COMMANDS", "build_parser", "main", "entry", "EXIT_USAGE", "EXIT_INTERRUPTED"]

# Subcommand modules of the instrument, in the order ``--help`` lists them.
INSTRUMENT_COMMANDS = (
    "instrument.cli.measure",
    "instrument.cli.advise",
    "instrument.cli.figures",
    "instrument.cli.emulate",
)
EXIT_USAGE, EXIT_INTERRUPTED = 2, 130


def build_parser(commands: Sequence[str] = INSTRUMENT_COMMANDS) -> argparse.ArgumentParser:
    """The ``tweezers`` parser with the subcommands of the modules named in ``commands``."""
    parser = argparse.ArgumentParser(
        prog="tweezers",
        description="MEMS tweezers: measure the stiffness k [N/m] and the damping c [N s/m] "
        "of soft samples, on a simulated gripper or on the device.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in commands:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None, commands: Sequence[str] = INSTRUMENT_COMMANDS, *,
         parser: argparse.ArgumentParser | None = None) -> int:
    """Parse ``argv`` and run the command; return its exit status. ``parser``: the one
    :func:`build_parser` gives for ``commands``, if the caller has built it already."""
    args = (parser or build_parser(commands)).parse_args(argv)
    single_threaded_blas()
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE


def entry(commands: Sequence[str] = INSTRUMENT_COMMANDS) -> NoReturn:
    """The process's entry point (the ``tweezers`` script, ``python -m``): :func:`main`, with
    the cyclic garbage collector spared what the imports make.

    The parser's imports (numpy, scipy, numba and the instrument) make objects that live as
    long as the process; collecting while they are made, and walking them again in every
    later full collection and at exit, cost a short command such as ``tweezers measure``
    about 0.4 s. So the collector is off while the parser is built, and what exists then is
    moved to its permanent generation (``gc.freeze``). The command itself runs with the
    collector as usual, and what it creates is collected and finalized as usual.
    """
    gc.disable()
    try:
        parser = build_parser(commands)
    finally:
        gc.enable()
    gc.freeze()
    sys.exit(main(None, commands, parser=parser))


if __name__ == "__main__":
    entry()
