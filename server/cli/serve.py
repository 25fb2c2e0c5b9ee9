"""``tweezers serve``: run the instrument server (REST, WebSocket, web page) with uvicorn.

With ``--scheduler ADDRESS`` (or ``TWEEZERS_DASK_SCHEDULER``) campaigns run on that Dask
scheduler instead of a local cluster; it is reached first, and one that does not answer is
one error line and exit status 2, with nothing started (a scheduler that answers is one
line, its workers). The HTTP port is bound next, before anything else is printed: a port in
use is one error line and exit status 2, with no URL. Once the app has started (store open, 3D view bound) the command
prints the URLs; when the simulator must be compiled (numba, on the first start only: about
30 s, longer on a busy machine; later starts load it from numba's on-disk cache in about a
second) it says so; then it prints ``ready`` once ``/api/health`` answers 200.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import socket
import sys
import time
from pathlib import Path

__all__ = ["register", "run", "settings_from_args", "check_scheduler", "bind", "simulator_cached", "READY",
           "COMPILING"]

COMPILING = "compiling the simulator (first start only, about 30 s)…"
READY = "ready"
WARM_POLL = 0.2  # [s] between two looks at the warm-up


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the instrument server and print the URL to open",
        description="Serve the REST/WebSocket API and the web page. Options override the "
        "TWEEZERS_* environment variables.",
    )
    p.add_argument("--host", help="address to bind (default 127.0.0.1; others need --token)")
    p.add_argument("--port", type=int, help="HTTP port (default 8000)")
    p.add_argument("--viewer-port", type=int,
                   help="port of the live 3D view (default 8080; $TWEEZERS_VIEWER_PORT)")
    p.add_argument("--db", dest="database", help="SQLite file of the session store")
    p.add_argument("--backend", choices=["simulated", "hardware"], help="default backend")
    p.add_argument("--hardware-address", help="host:port of the device (default 127.0.0.1:5025)")
    p.add_argument("--token", help="token required on mutating requests and WebSockets")
    p.add_argument("--max-simulated", dest="max_simulated_sessions", type=int,
                   help="simulated sessions run at once (default 4)")
    p.add_argument("--scheduler", dest="dask_scheduler", metavar="ADDRESS",
                   help="Dask scheduler campaigns run on (tcp://host:8786, e.g. started by "
                   "`dask scheduler`), reached before the server starts; default: a local "
                   "cluster ($TWEEZERS_DASK_SCHEDULER)")
    p.add_argument("--no-viewer", dest="viewer", action="store_false", default=None,
                   help="do not serve the live 3D view")
    p.add_argument("--log-level", default="info",
                   choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    """The :class:`~server.settings.Settings` of the environment, overridden by the options."""
    from pydantic import ValidationError  # here, as asyncio: `tweezers measure` starts without them

    from server.settings import Settings

    names = ("host", "port", "viewer_port", "database", "backend", "hardware_address", "token",
             "max_simulated_sessions", "viewer", "dask_scheduler")
    overrides = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        messages = "; ".join(
            (f"{'.'.join(map(str, e['loc']))}: " if e["loc"] else "") + e["msg"].removeprefix("Value error, ")
            for e in exc.errors()
        )
        raise ValueError(messages) from None


def _check_database(path) -> None:
    """``ValueError`` with a clear message if the store's file cannot be created or written."""
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"database: cannot create the folder {folder}: {exc.strerror}") from None
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"database: {path} is not writable")


def check_scheduler(settings) -> None:
    """``ValueError`` naming ``--scheduler`` if the configured Dask scheduler cannot be reached.

    Nothing is started: the check comes before the port is bound. A scheduler with no worker
    yet is accepted (workers may join later, e.g. from dask-jobqueue); the count is printed.
    """
    if not settings.dask_scheduler:
        return
    from instrument.campaigns.run import ClusterUnavailable, probe

    try:
        workers = probe(settings.dask_scheduler, timeout=settings.dask_connect_timeout)
    except ClusterUnavailable as exc:
        raise ValueError(f"--scheduler: {exc}; start it (`dask scheduler`, then `dask worker "
                         "ADDRESS`) or leave --scheduler out for a local cluster") from None
    print(f"Dask scheduler {settings.dask_scheduler}: {workers} worker"
          f"{'' if workers == 1 else 's'}", flush=True)


def bind(host: str, port: int, what: str) -> socket.socket:
    """A listening TCP socket on ``host:port``; ``ValueError`` naming the port if it is busy.

    ``what`` names the option in the message (e.g. ``--port``).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        reason = "is in use" if exc.errno in (98, 48, 10048) else f"cannot be bound: {exc.strerror}"
        raise ValueError(f"{what}: {host}:{port} {reason}; choose another with {what}") from None
    sock.set_inheritable(True)
    return sock


def _check_free(host: str, port: int, what: str) -> None:
    """``ValueError`` if ``host:port`` cannot be bound now (the 3D view binds it later)."""
    bind(host, port, what).close()


def _shown(host: str) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    return f"[{shown}]" if ":" in shown else shown


def _server_class(app):
    import uvicorn

    cached = simulator_cached()  # before the warm-up writes the cache

    class Server(uvicorn.Server):
        """uvicorn's server that prints the URLs once the app has started, then the warm-up."""

        async def startup(self, sockets=None) -> None:
            await super().startup(sockets=sockets)
            if self.should_exit:  # the lifespan failed: uvicorn has logged why
                return
            _announce(app)
            import asyncio

            self._warm_task = asyncio.get_running_loop().create_task(
                _follow_warm_up(app, cached))

    return Server


def _announce(app) -> None:
    settings = app.state.settings
    print(f"MEMS tweezers: open http://{_shown(settings.host)}:{settings.port}/  "
          f"(API docs: /docs; store: {settings.database})", flush=True)
    viewer = getattr(app.state, "viewer", None)
    if viewer is not None:
        print(f"3D view: {viewer.url}", flush=True)
        tunnel = getattr(viewer, "tunnel_hint", "")
        if tunnel:
            print(tunnel, flush=True)


def simulator_cached() -> bool:
    """Whether numba's on-disk cache holds the simulator's compiled loop (a later start).

    Looks where numba writes it: ``$NUMBA_CACHE_DIR``, else the ``__pycache__`` folder beside
    :mod:`instrument.simulator`, else the user's cache folder (when that one is read-only).
    """
    spec = importlib.util.find_spec("instrument.simulator")
    folders = [Path(os.environ["NUMBA_CACHE_DIR"])] if os.environ.get("NUMBA_CACHE_DIR") else [
        Path(spec.origin).parent / "__pycache__",
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "numba",
    ]
    return any(next(f.rglob("simulator._run-*.nbi"), None) for f in folders if f.is_dir())


async def _follow_warm_up(app, cached: bool) -> None:
    import asyncio

    manager = app.state.manager
    start = time.monotonic()
    warming = manager.warm_status()
    if not cached and warming is not None and warming.startswith("warming"):
        print(COMPILING, flush=True)
    while (status := manager.warm_status()) is not None and status.startswith("warming"):
        await asyncio.sleep(WARM_POLL)
    if status is None:
        print(f"{READY} ({time.monotonic() - start:.1f} s)", flush=True)
    else:
        print(f"error: {status}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from server.main import create_app

    settings = settings_from_args(args)
    _check_database(settings.database)
    check_scheduler(settings)
    sock = bind(settings.host, settings.port, "--port")
    try:
        if settings.viewer:
            from server.viewer import viewer_host

            _check_free(viewer_host(settings.host), settings.viewer_port, "--viewer-port")
        app = create_app(settings)
        # Frames are already decimated JSON; compressing them per message costs the event
        # loop more than it saves on a lab network (bench/server.py: half the CPU).
        config = uvicorn.Config(app, log_level=args.log_level, ws_per_message_deflate=False)
        _server_class(app)(config).run(sockets=[sock])
    finally:
        sock.close()
    return 0
