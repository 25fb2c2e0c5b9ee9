"""``tweezers measure``: one simulated measurement in the terminal, with a progress bar."""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["register", "run"]


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from exc


def register(sub) -> None:
    p = sub.add_parser(
        "measure",
        help="run one simulated measurement of k and c in the terminal",
        description="Simulate the tweezers gripping a Kelvin-Voigt sample of stiffness K and "
        "damping C, run the default protocol and print the identified k and c with their "
        "one-sigma uncertainties.",
    )
    p.add_argument("--k", type=float, required=True, help="true sample stiffness [N/m]")
    p.add_argument("--c", type=float, required=True, help="true sample damping [N s/m]")
    p.add_argument("--frequencies", type=_floats, default=None,
                   help="excitation frequencies [rad/s], comma-separated (default: chosen by the "
                   "protocol from the static k and a probe sweep)")
    p.add_argument("--mode", choices=["torque", "reference"], default="torque")
    p.add_argument("--amplitude", type=float, default=0.2,
                   help="excitation amplitude relative to the grip (default 0.2)")
    p.add_argument("--periods", type=int, default=20, help="periods acquired per frequency")
    p.add_argument("--theta4-ref", type=float, default=None,
                   help="grip by the PID straight to this theta4 [rad] (default: torque ramp)")
    p.add_argument("--tau2", type=float, default=None, help="grip torque [N m] (default -2e-9)")
    p.add_argument("--noise", type=str, default="1e-6",
                   help="angle noise per sample [rad], or 'none' for a noise-free run")
    p.add_argument("--seed", type=int, default=1, help="seed of the sensor noise")
    p.add_argument("--pace", choices=["fast", "realtime"], default="fast")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from ..config import ExcitationConfig, GripConfig, NoiseConfig, ProtocolConfig
    from ..events import Status
    from ..measurement import run_measurement
    from ..params import KelvinVoigt
    from ..simulator import SimulatedGripper

    if not args.k > 0:
        raise ValueError(f"--k must be > 0 N/m, got {args.k:g}")
    if not args.c >= 0:
        raise ValueError(f"--c must be >= 0 N s/m, got {args.c:g}")
    console = Console(stderr=True)
    noise = None if args.noise.lower() in ("none", "null", "0") else NoiseConfig(float(args.noise))
    excitation = ExcitationConfig(
        mode=args.mode, amplitude=args.amplitude, periods=args.periods,
        **({"frequencies": args.frequencies} if args.frequencies else {}),
    )
    config = ProtocolConfig(grip=GripConfig(theta4_ref=args.theta4_ref, tau2=args.tau2),
                            excitation=excitation)
    config.validate()
    gripper = SimulatedGripper(KelvinVoigt(args.k, args.c), noise=noise,
                               rng=np.random.default_rng(args.seed), pace=args.pace)
    with Progress(TextColumn("{task.description:<44}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                  TimeElapsedColumn(), console=console, transient=not console.is_terminal) as bar:
        task = bar.add_task("starting", total=1.0)

        def emit(event) -> None:
            if isinstance(event, Status):
                bar.update(task, completed=event.progress,
                           description=f"{event.phase}: {event.message}" if event.message
                           else None)

        result = run_measurement(gripper, config, emit)
    if args.json:
        json.dump(result.to_dict(), sys.stdout, indent=2, default=float)
        print()
        return 0
    out = Console()
    k, c = result.stiffness, result.damping
    out.print(f"k = {k.value:.6g} ± {k.std:.2g} {k.unit}  ({k.method})   true {args.k:g}")
    if c is not None:
        out.print(f"c = {c.value:.6g} ± {c.std:.2g} {c.unit}  ({c.method})   true {args.c:g}")
    out.print("every estimate:")
    for e in result.estimates:
        note = f"  [{e.note}]" if e.note else ""
        out.print(f"  {e.method:>10s}: {e.value:.6g} ± {e.std:.2g} {e.unit}{note}")
    return 0
