"""``tweezers run``: one measurement on a running server, followed in the terminal.

Creates a session over REST (:class:`server.client.TweezersClient`), shows its phase and
progress with a progress bar, then prints k and c with their uncertainties and units, every
other estimate beside them (the paper's amplitude and phase inversions), and the true values
of the simulated sample. ``--out`` saves the session (configuration and result) as JSON,
``--data`` the raw traces (CSV, JSON or HDF5, chosen by the file's extension).

Exit status: 0 completed; 1 the session failed, was aborted or interrupted; 2 the request
was refused (the server's message is printed) or an option is invalid; 3 no server
answered at ``--url``; 130 interrupted from the keyboard (the session is aborted).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from instrument.cli.measure import print_spectrum
from instrument.cli.options import add_noise, add_protocol, add_sample, add_seed, chosen_sample
from instrument.formatting import (
    estimate_line,
    format_number,
    format_std,
    format_unit,
    format_value,
)

if TYPE_CHECKING:
    from ..client import Estimate, Session, TweezersClient

__all__ = ["register", "run", "build_request", "data_format"]

EXIT_OK, EXIT_SESSION, EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

_EXTENSIONS = {".csv": "csv", ".json": "json", ".h5": "hdf5", ".hdf5": "hdf5", ".hdf": "hdf5"}


def data_format(path: str | Path) -> str:
    """The export format for a file name: ``.csv``, ``.json``, ``.h5``/``.hdf5``."""
    suffix = Path(path).suffix.lower()
    if suffix not in _EXTENSIONS:
        raise ValueError(
            f"--data {path}: the extension must be one of {', '.join(_EXTENSIONS)} "
            "(it chooses the format)"
        )
    return _EXTENSIONS[suffix]


def register(subparsers) -> None:
    """Add the ``run`` subcommand."""
    p = subparsers.add_parser(
        "run",
        help="run one measurement on a server and print k and c",
        description="Create a measurement session on a running server, follow its progress, "
        "print k and c with their uncertainties, the paper's estimates and the true values "
        "beside them; optionally save the session (--out) and the raw traces (--data).",
    )
    p.add_argument("--url", default="http://127.0.0.1:8000",
                   help="the server's URL (default http://127.0.0.1:8000)")
    p.add_argument("--token", default=argparse.SUPPRESS,
                   help="the server's token (default: $TWEEZERS_TOKEN)")
    add_sample(p, required=False)
    p.add_argument("--backend", choices=("simulated", "hardware"), default=None,
                   help="backend (default: simulated when --k is given, else the server's)")
    p.add_argument("--name", default="", help="a label for the session")
    add_protocol(p, defaults="the server's")
    add_noise(p, shown="the server's")
    add_seed(p, shown="drawn by the server")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="save the session (configuration, seed, version) and result as JSON")
    p.add_argument("--data", type=Path, default=None, metavar="FILE",
                   help="save the raw traces; .csv, .json or .h5 chooses the format")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up (and abort the session) after S seconds (default: wait)")
    p.add_argument("--stream", action="store_true",
                   help="follow the progress over the WebSocket instead of polling")
    p.set_defaults(func=run)


def build_request(args: argparse.Namespace) -> dict:
    """The ``POST /api/sessions`` body for the command's options (only those given)."""
    sample = chosen_sample(args, required=False)
    backend = args.backend or ("simulated" if sample is not None else None)
    body: dict = {}
    if args.name:
        body["name"] = args.name
    if backend:
        body["backend"] = backend
    if backend == "simulated":
        if sample is None:
            raise ValueError("a simulated session needs its sample: --k [N/m] and --c [N s/m], "
                             "or --sample")
        body["sample"] = sample.to_dict()
    elif sample is not None:
        raise ValueError("--k/--c and --sample describe a simulated sample: not with "
                         "--backend hardware")
    excitation = {
        key: value
        for key, value in (
            ("mode", args.mode),
            ("amplitude", args.amplitude),
            ("frequencies", args.frequencies),
            ("periods", args.periods),
        )
        if value is not None
    }
    if excitation:
        body["protocol"] = {"excitation": excitation}
    if hasattr(args, "noise"):
        body["noise"] = None if args.noise is None else {"angle_std": args.noise}
    if args.seed is not None:
        body["seed"] = args.seed
    if args.pace is not None:
        body["pace"] = args.pace
    return body


def _truth_for(est: Estimate, truth: dict) -> float | None:
    return truth.get(est.symbol)


def print_result(console: Console, session: Session) -> None:
    """Print the result: k and c first, then every estimate beside the truth if known."""
    result = session.result
    backend = session.config.get("backend", "?")
    sample = session.config.get("sample") or {}
    described = ", ".join(f"{k} = {v}" for k, v in sample.items() if k not in ("model", "arms"))
    where = (f"simulated gripper, virtual sample {sample.get('model', 'kelvin-voigt')} {described}"
             if backend == "simulated" else f"{backend} gripper")
    seed = session.config.get("seed")
    console.print(f"session {session.id} {session.status} on the {where}"
                  + (f", seed {seed}" if seed is not None else "")
                  + (f": {session.error}" if session.error else ""), markup=False)
    if result is None:
        console.print("no result")
        return
    console.print(estimate_line("stiffness", result.stiffness, unicode=True), markup=False)
    console.print(estimate_line("damping", result.damping, unicode=True), markup=False)
    truth = session.config.get("sample") or {}
    table = Table(title="All estimates (the paper's methods beside the best ones)")
    for col in ("quantity", "value", "± std", "unit", "method", "true value", "note"):
        table.add_column(col, justify="right" if col in ("value", "± std", "true value") else "left")
    estimates = list(result.estimates) or [e for e in (result.stiffness, result.damping) if e]
    for est in estimates:
        table.add_row(est.symbol, format_value(est), format_std(est),
                      format_unit(est.unit, unicode=True), escape(est.method),
                      format_number(_truth_for(est, truth)), escape(est.note))
    console.print(table)
    if result.per_frequency:
        freq = Table(title=escape("Per frequency: ω [rad/s], |θ4/τ2| [rad/(N m)], phases [rad], "
                                  "c from the paper's amplitude and phase inversions [N·s/m]"))
        for col in ("ω", "|θ4/τ2|", "∠θ4/τ2", "|θ4/θ2|", "∠θ4/θ2", "c (ampl.)", "c (phase)"):
            freq.add_column(col, justify="right")
        for fp in result.per_frequency:
            freq.add_row(format_number(fp.omega), format_number(fp.theta4_over_tau2.magnitude, 4),
                         format_number(fp.theta4_over_tau2.phase, 4),
                         format_number(fp.theta4_over_theta2.magnitude, 4),
                         format_number(fp.theta4_over_theta2.phase, 4),
                         format_number(fp.damping_from_amplitude, 4),
                         format_number(fp.damping_from_phase, 4))
        console.print(freq)
    print_spectrum(console, result)


def run(args: argparse.Namespace) -> int:
    """Run the command; return the exit status (see the module docstring)."""
    from ..client import ClientError, ServerUnreachable, TweezersClient  # here: a cheap start

    # a pipe or file gets the tables at full width, not cut at 80 columns
    out = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 132)
    err = Console(stderr=True, soft_wrap=True)
    body = build_request(args)  # ValueError: the CLI prints it and exits 2
    fmt = data_format(args.data) if args.data is not None else None
    try:
        token = getattr(args, "token", None) or os.environ.get("TWEEZERS_TOKEN")
        client = TweezersClient(args.url, token=token)
    except ValueError as exc:
        raise ValueError(f"--url: {exc}") from None
    session = None
    with client:
        try:
            session = client.create_session(body)
            err.print(f"session {session.id} created ({session.status}) on {args.url}")
            columns = (TextColumn("{task.description:<12}"), BarColumn(), TaskProgressColumn(),
                       TimeElapsedColumn())
            with Progress(*columns, console=err, transient=False) as bar:
                task = bar.add_task(session.status, total=1.0)

                def show(s: Session) -> None:
                    label = s.phase if s.status == "running" and s.phase else s.status
                    if s.status == "queued" and s.queue_position is not None:
                        label = f"queued #{s.queue_position + 1}"
                    bar.update(task, completed=s.progress, description=label)

                session = client.wait(session.id, on_progress=show, timeout=args.timeout,
                                      stream=args.stream)
        except ServerUnreachable as exc:
            err.print(f"error: cannot reach the server at {args.url}: {exc.message}", markup=False)
            err.print("is it running? start one with: tweezers serve", markup=False)
            return EXIT_UNREACHABLE
        except ClientError as exc:
            err.print(f"error: the server refused the request (HTTP {exc.status}): {exc.message}",
                      markup=False)
            return EXIT_REFUSED if exc.status is not None and exc.status < 500 else EXIT_SESSION
        except TimeoutError as exc:
            err.print(f"error: {exc}; aborting it", markup=False)
            _abort(client, session)
            return EXIT_SESSION
        except KeyboardInterrupt:
            err.print("interrupted: aborting the session", markup=False)
            _abort(client, session)
            raise
        print_result(out, session)
        status = EXIT_OK if session.status == "completed" else EXIT_SESSION
        try:
            if args.out is not None:
                args.out.write_text(json.dumps(session.raw, indent=2) + "\n")
                err.print(f"session saved to {args.out}")
            if args.data is not None:
                args.data.write_bytes(client.data(session.id, fmt, parse=False))
                err.print(f"traces saved to {args.data} ({fmt})")
        except ClientError as exc:
            err.print(f"error: could not fetch the traces: {exc.message}", markup=False)
            return EXIT_SESSION
        except OSError as exc:
            err.print(f"error: could not write the file: {exc}", markup=False)
            return EXIT_SESSION
    return status


def _abort(client: TweezersClient, session: Session | None) -> None:
    from ..client import ClientError

    if session is None:
        return
    try:
        client.abort(session.id)
    except ClientError as exc:
        print(f"could not abort session {session.id}: {exc.message}", file=sys.stderr)
