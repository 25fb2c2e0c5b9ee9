"""The ``tweezers`` entry point: the instrument's command tree plus the server's commands.

:mod:`instrument.cli` holds the parser and the commands that need only the instrument
(``measure``, ``advise``, ``figures``, ``emulate``); this package adds those that need the
web layer: ``serve`` (the server), ``run`` (the headless client) and ``campaign`` (campaigns
of virtual sessions on Dask). ``python -m server.cli``
is the same as ``tweezers``.
"""

from __future__ import annotations

from typing import NoReturn

from instrument.cli import INSTRUMENT_COMMANDS
from instrument.cli import build_parser as _build_parser
from instrument.cli import entry as _entry
from instrument.cli import main as _main

__all__ = ["COMMANDS", "build_parser", "main", "entry"]

# Every subcommand, in the order ``tweezers --help`` lists them.
COMMANDS = ("server.cli.serve", "server.cli.run", "server.cli.calibrate", "server.cli.campaign",
            "server.cli.spectrum",
            *INSTRUMENT_COMMANDS)


def build_parser():
    """The whole ``tweezers`` parser."""
    return _build_parser(COMMANDS)


def main(argv: list[str] | None = None) -> int:
    """Run ``tweezers`` with ``argv`` (the process's arguments when None)."""
    return _main(argv, COMMANDS)


def entry() -> NoReturn:
    """The process's entry point: ``tweezers`` and ``python -m server.cli``
    (:func:`instrument.cli.entry`)."""
    _entry(COMMANDS)
