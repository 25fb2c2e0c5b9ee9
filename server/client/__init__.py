"""A small synchronous client of the instrument's REST API (docs/API.md), with typed results.

>>> from server.client import TweezersClient
>>> with TweezersClient("http://127.0.0.1:8000") as tw:                  # doctest: +SKIP
...     s = tw.create_session(sample={"k": 0.01, "c": 0.001}, seed=1)
...     s = tw.wait(s.id, on_progress=lambda s: print(s.phase, s.progress))
...     print(s.result.stiffness.value, s.result.damping.value)
...     traces = tw.data(s.id, "hdf5")                # parsed: metadata, columns, arrays

Every error the server reports (4xx, 5xx) raises :class:`ClientError` with the HTTP status
and the server's ``detail`` message; a server that cannot be reached raises
:class:`ServerUnreachable` (a ``ClientError`` whose ``status`` is None). A session's result
is :class:`instrument.results.MeasurementResult`, the instrument's own type.

``api`` holds the HTTP client, ``types`` the records it returns, ``errors`` what it raises.
A file named ``server.py`` in the working directory shadows this package's import: run
from elsewhere or rename it.
"""

from . import types
from .api import TweezersClient
from .errors import ClientError, ServerUnreachable
from .types import *  # noqa: F403 (the records: exactly types.__all__)

__all__ = ["TweezersClient", "ClientError", "ServerUnreachable", *types.__all__]
