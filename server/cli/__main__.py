"""``python -m server.cli``: the ``tweezers`` command."""

from . import entry

entry()
