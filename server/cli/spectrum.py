"""``tweezers spectrum``: the figure of a measured spectrum and its fitted models.

Draws K'(omega) and K''(omega) with their error bars, the curves of every sample model fitted
to them (the selected one bold) and tan delta below (:mod:`instrument.spectrum_figure`), into
``--out`` (``.png`` at ``--dpi``, or vector ``.svg`` or ``.pdf``: the extension chooses), of
``--size`` inches. The result comes from one of:

- ``--session ID``: a stored session of the server at ``--url``;
- ``--result FILE``: a JSON file holding a ``result`` (``tweezers run --out``,
  ``tweezers measure --json``);
- neither: a fresh simulated measurement in this process, of the sample ``--sample`` (or
  ``--k``/``--c``) with the protocol options of ``tweezers measure``.

Exit status: 0 written; 1 the session has no result (not completed) or the file cannot be
written; 2 an option was refused; 3 no server answered at ``--url``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from instrument.cli.options import (
    add_noise,
    add_protocol,
    add_sample,
    add_seed,
    chosen_sample,
    positive,
)

__all__ = ["register", "run", "size"]

EXIT_OK, EXIT_FAILED, EXIT_REFUSED, EXIT_UNREACHABLE = 0, 1, 2, 3
DEFAULT_NOISE = 1e-6  # [rad], as tweezers measure


def size(text: str) -> tuple[float, float]:
    """``W,H``: the figure's width and height [inches], each > 0."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected W,H in inches, like 6.4,5.6: got {text!r}")
    return positive(parts[0]), positive(parts[1])


def register(sub) -> None:
    from instrument.figures import DEFAULT_DPI
    from instrument.spectrum_figure import DEFAULT_SIZE

    p = sub.add_parser(
        "spectrum",
        help="draw K'(ω), K''(ω) and the fitted models of a session or a fresh run "
        "(PNG, SVG or PDF)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="the image to write; .png, .svg or .pdf chooses the format")
    p.add_argument("--dpi", type=positive, default=DEFAULT_DPI,
                   help=f"resolution of a PNG [dots per inch] (default {DEFAULT_DPI:g})")
    p.add_argument("--size", type=size, default=DEFAULT_SIZE, metavar="W,H",
                   help="width and height of the figure [inches] (default "
                   f"{DEFAULT_SIZE[0]:g},{DEFAULT_SIZE[1]:g})")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--session", default=None, metavar="ID",
                        help="a stored session of the server at --url")
    source.add_argument("--result", type=Path, default=None, metavar="FILE",
                        help="a JSON file with a 'result' (tweezers run --out, measure --json)")
    p.add_argument("--url", default="http://127.0.0.1:8000",
                   help="the server's URL, with --session (default http://127.0.0.1:8000)")
    p.add_argument("--token", default=argparse.SUPPRESS,
                   help="the server's token, with --session (default: $TWEEZERS_TOKEN)")
    add_sample(p, required=False)
    add_protocol(p, defaults={"mode": "torque", "amplitude": "the protocol's",
                              "periods": "the protocol's", "pace": "fast"})
    add_noise(p, default=DEFAULT_NOISE, shown=f"{DEFAULT_NOISE:g} rad")
    add_seed(p, shown="drawn at random")
    p.set_defaults(func=run)


def _from_session(args, err) -> tuple[object | None, int]:
    from ..client import ClientError, ServerUnreachable, TweezersClient

    token = getattr(args, "token", None) or os.environ.get("TWEEZERS_TOKEN")
    try:
        client = TweezersClient(args.url, token=token)
    except ValueError as exc:
        raise ValueError(f"--url: {exc}") from None
    with client:
        try:
            session = client.get_session(args.session)
        except ServerUnreachable as exc:
            print(f"error: cannot reach the server at {args.url}: {exc.message}", file=err)
            return None, EXIT_UNREACHABLE
        except ClientError as exc:
            print(f"error: session {args.session!r}: {exc.message} (HTTP {exc.status})",
                  file=err)
            return None, EXIT_REFUSED if exc.status == 404 else EXIT_FAILED
    if session.result is None:
        print(f"error: session {args.session} has no result (it is {session.status})", file=err)
        return None, EXIT_FAILED
    return session.result, EXIT_OK


def _from_file(path: Path):
    from instrument.results import MeasurementResult, from_dict

    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--result {str(path)!r}: cannot read it as JSON ({exc})") from None
    if not isinstance(record, dict) or not isinstance(record.get("result"), dict):
        raise ValueError(f"--result {str(path)!r}: no 'result' object in the file")
    return from_dict(MeasurementResult, record["result"])


def _fresh(args):
    import secrets

    import numpy as np

    from instrument.cli.measure import SEED_BITS
    from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig
    from instrument.measurement import run_measurement
    from instrument.simulator import SimulatedGripper

    sample = chosen_sample(args, required=True)
    seed = secrets.randbits(SEED_BITS) if args.seed is None else args.seed
    given = {"mode": args.mode, "amplitude": args.amplitude, "periods": args.periods,
             "frequencies": tuple(args.frequencies) if args.frequencies else None}
    config = ProtocolConfig(excitation=ExcitationConfig(
        **{k: v for k, v in given.items() if v is not None}))
    config.validate()
    noise = None if args.noise is None else NoiseConfig(float(args.noise))
    gripper = SimulatedGripper(sample, noise=noise, rng=np.random.default_rng(seed),
                               pace=args.pace or "fast")
    print(f"measuring {sample.name} "
          + ", ".join(f"{k} = {v:g}" for k, v in sample.values().items())
          + f" (seed {seed})", file=sys.stderr)
    return run_measurement(gripper, config)


def run(args) -> int:
    from instrument.spectrum_figure import check_output, draw_spectrum

    check_output(args.out, args.dpi, args.size)  # refuse bad options before measuring
    err = sys.stderr
    if args.session is not None:
        result, status = _from_session(args, err)
        if result is None:
            return status
        title = f"Session {args.session}: K*(ω) = K′ + i K″"
    elif args.result is not None:
        result, title = _from_file(args.result), None
    else:
        result, title = _fresh(args), None
    try:
        path = draw_spectrum(result, args.out, dpi=args.dpi, size=args.size, title=title)
    except OSError as exc:
        print(f"error: could not write {args.out}: {exc}", file=err)
        return EXIT_FAILED
    selected = result.selected_model or "none"
    print(f"wrote {path} ({len(result.spectrum)} frequencies, {len(result.models)} models, "
          f"selected: {selected})")
    return EXIT_OK
