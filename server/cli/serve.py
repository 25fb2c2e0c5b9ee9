"""``tweezers serve``: run the instrument server (REST, WebSocket, web page) with uvicorn."""

from __future__ import annotations

import argparse
import os

from pydantic import ValidationError

__all__ = ["register", "run", "settings_from_args"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the instrument server and print the URL to open",
        description="Serve the REST/WebSocket API and the web page. Options override the "
        "TWEEZERS_* environment variables.",
    )
    p.add_argument("--host", help="address to bind (default 127.0.0.1; others need --token)")
    p.add_argument("--port", type=int, help="HTTP port (default 8000)")
    p.add_argument("--db", dest="database", help="SQLite file of the session store")
    p.add_argument("--backend", choices=["simulated", "hardware"], help="default backend")
    p.add_argument("--hardware-address", help="host:port of the device (default 127.0.0.1:5025)")
    p.add_argument("--token", help="token required on mutating requests and WebSockets")
    p.add_argument("--max-simulated", dest="max_simulated_sessions", type=int,
                   help="simulated sessions run at once (default 4)")
    p.add_argument("--no-viewer", dest="viewer", action="store_false", default=None,
                   help="do not serve the live 3D view")
    p.add_argument("--log-level", default="info",
                   choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    """The :class:`~server.settings.Settings` of the environment, overridden by the options."""
    from server.settings import Settings

    names = ("host", "port", "database", "backend", "hardware_address", "token",
             "max_simulated_sessions", "viewer")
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


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from server.main import create_app

    settings = settings_from_args(args)
    _check_database(settings.database)
    app = create_app(settings)
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    if ":" in shown:
        shown = f"[{shown}]"
    print(f"MEMS tweezers: open http://{shown}:{settings.port}/  (API docs: /docs; "
          f"store: {settings.database})", flush=True)
    # Frames are already decimated JSON; compressing them per message costs the event loop
    # more than it saves on a lab network (measured with bench/server.py: half the CPU).
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level,
                ws_per_message_deflate=False)
    return 0
