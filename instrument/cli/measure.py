"""``tweezers measure``: one simulated measurement in this process, with a progress bar.

The simulated gripper holds a virtual Kelvin-Voigt sample (``--k`` [N/m], ``--c`` [N s/m]);
the default protocol grips it, measures k from the static equilibrium and c from the
excitation, and the command prints k and c with their one-sigma uncertainties beside the
true values. ``--json`` prints instead one JSON object: the ``result`` (as the API writes
it: null for a value that could not be resolved), the ``seed`` used, the full ``config``
(protocol, noise, pace, loop rate), the ``software_version`` and the ``truth`` (the virtual
sample), so the run can be replayed.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import sys

from .options import add_noise, add_protocol, add_sample, add_seed

__all__ = ["register", "run", "SEED_BITS", "strict_json"]

SEED_BITS = 32  # seeds drawn when --seed is not given (as the server draws them)
DEFAULT_NOISE = 1e-6  # [rad], angle readout noise std per sample


def register(sub) -> None:
    p = sub.add_parser(
        "measure",
        help="one simulated measurement of k and c in the terminal",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_sample(p, required=True)
    add_protocol(p, defaults={"mode": "torque", "amplitude": "0.2", "periods": "20",
                              "pace": "fast"})
    p.add_argument("--theta4-ref", type=float, default=None,
                   help="grip by the PID straight to this theta4 [rad] (default: torque ramp)")
    p.add_argument("--tau2", type=float, default=None,
                   help="grip torque [N m] (default -2e-9)")
    add_noise(p, default=DEFAULT_NOISE, shown=f"{DEFAULT_NOISE:g} rad")
    add_seed(p, shown="drawn at random")
    p.add_argument("--json", action="store_true",
                   help="print the result, seed, configuration, version and truth as JSON")
    p.set_defaults(func=run)


def strict_json(value):
    """``value`` with every non-finite float replaced by None (strict JSON, as the API)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def run(args) -> int:
    import numpy as np
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .. import __version__
    from ..config import ExcitationConfig, GripConfig, NoiseConfig, ProtocolConfig
    from ..events import Status
    from ..formatting import estimate_line, format_estimate
    from ..measurement import run_measurement
    from ..params import KelvinVoigt
    from ..simulator import SimulatedGripper

    seed = secrets.randbits(SEED_BITS) if args.seed is None else args.seed
    noise = None if args.noise is None else NoiseConfig(float(args.noise))
    given = {"mode": args.mode, "amplitude": args.amplitude, "periods": args.periods,
             "frequencies": tuple(args.frequencies) if args.frequencies else None}
    excitation = ExcitationConfig(**{k: v for k, v in given.items() if v is not None})
    config = ProtocolConfig(grip=GripConfig(theta4_ref=args.theta4_ref, tau2=args.tau2),
                            excitation=excitation)
    config.validate()
    pace = args.pace or "fast"
    gripper = SimulatedGripper(KelvinVoigt(args.k, args.c), noise=noise,
                               rng=np.random.default_rng(seed), pace=pace)
    console = Console(stderr=True)
    with Progress(TextColumn("{task.description:<44}"), BarColumn(),
                  TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), console=console,
                  transient=not console.is_terminal) as bar:
        task = bar.add_task("starting", total=1.0)

        def emit(event) -> None:
            if isinstance(event, Status):
                bar.update(task, completed=event.progress,
                           description=f"{event.phase}: {event.message}" if event.message
                           else event.phase)

        result = run_measurement(gripper, config, emit)
    if args.json:
        record = {
            "result": result.to_dict(),
            "seed": seed,
            "config": {"protocol": config.to_dict(),
                       "noise": None if noise is None else {"angle_std": noise.angle_std,
                                                            "resolution": noise.resolution},
                       "pace": pace, "backend": "simulated"},
            "software_version": __version__,
            "truth": {"model": "kelvin-voigt", "k": args.k, "c": args.c},
        }
        json.dump(strict_json(record), sys.stdout, indent=2, allow_nan=False)
        print()
        return 0
    out = Console(soft_wrap=True)
    truth = {"stiffness": args.k, "damping": args.c}
    for quantity, est in (("stiffness", result.stiffness), ("damping", result.damping)):
        out.print(f"{estimate_line(quantity, est, unicode=True)}   true {truth[quantity]:g}",
                  markup=False)
    out.print(f"seed {seed} (--seed {seed} replays this run)", markup=False)
    out.print("every estimate:", markup=False)
    for e in result.estimates:
        out.print(f"  {e.symbol} {e.method:>10s}: {format_estimate(e, method=False, unicode=True)}",
                  markup=False)
    return 0
