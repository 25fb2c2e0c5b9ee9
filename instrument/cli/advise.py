"""``tweezers advise``: the PID advisor's gains, margins and predicted step response.

Without ``--ki`` it proposes the integral gain with the target gain margin for every sample
stiffness in [--k-min, --k-max], from the linearized model at the grip with the loop's
sampling delay. With ``--ki`` it checks that gain instead: a gain margin below 1 at any k of
the range means the grip loop is unstable there; the command says so on stderr and exits
with status 1 (``--force`` prints the table anyway and exits 0). A margin above 1 but below
the target is a warning only.
"""

from __future__ import annotations

import argparse
import math
import sys

from .options import positive

__all__ = ["register", "run", "EXIT_UNSTABLE", "TABLE_POINTS"]

EXIT_UNSTABLE = 1
TABLE_POINTS = 5  # stiffnesses shown, log-spaced over the range


def register(sub) -> None:
    p = sub.add_parser(
        "advise",
        help="propose grip-regulator gains from the linearized model, with margins",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--k-min", type=positive, default=1e-3,
                   help="softest sample [N/m] (default 1e-3)")
    p.add_argument("--k-max", type=positive, default=1.0,
                   help="stiffest sample [N/m] (default 1)")
    p.add_argument("--gain-margin", type=positive, default=3.0,
                   help="target gain margin, > 1 (default 3)")
    p.add_argument("--rate", type=positive, default=10_000.0,
                   help="loop rate [Hz] (default 10000)")
    p.add_argument("--ki", type=positive, default=None,
                   help="check this integral gain [N m/(rad s)] instead of proposing one")
    p.add_argument("--force", action="store_true",
                   help="with --ki: exit 0 even if the gain is unstable for some k")
    p.add_argument("--plot", default=None, metavar="FILE",
                   help="write the predicted step responses to FILE (.png, .svg or .pdf)")
    p.add_argument("--dpi", type=positive, default=150.0,
                   help="resolution of a PNG plot [dots per inch] (default 150)")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from ..controller import advise_gains, loop_margins

    if not args.k_min <= args.k_max:
        raise ValueError("--k-min and --k-max must satisfy 0 < k-min <= k-max")
    if not args.gain_margin > 1:
        raise ValueError(f"--gain-margin must be > 1, got {args.gain_margin:g}")
    if args.ki is None:
        advice = advise_gains(k_range=(args.k_min, args.k_max),
                              target_gain_margin=args.gain_margin, rate_hz=args.rate)
        ki, label = advice.settings.ki, "proposed"
    else:
        ki, label = args.ki, "given"
    print(f"{label} integral gain Ki = {ki:.4g} N m/(rad s)  (Kp = Kd = 0: proportional action "
          "destabilises soft samples)")
    print(f"{'k [N/m]':>10s} {'gain margin':>12s} {'phase margin':>13s} {'crossover':>12s}")
    ks = np.geomspace(args.k_min, args.k_max, TABLE_POINTS)
    margins = [loop_margins(ki, 0.0, 0.0, k, rate_hz=args.rate) for k in ks]
    for k, (gm, pm, wc) in zip(ks, margins, strict=True):
        print(f"{k:10.3g} {gm:12.2f} {math.degrees(pm):11.1f} deg {wc:8.3g} rad/s")
    status = 0
    if args.ki is not None:
        unstable = [k for k, (gm, _, _) in zip(ks, margins, strict=True) if gm <= 1]
        low = [k for k, (gm, _, _) in zip(ks, margins, strict=True) if 1 < gm < args.gain_margin]
        if unstable:
            print(f"warning: Ki = {ki:.4g} N m/(rad s) makes the grip loop UNSTABLE (gain margin "
                  f"<= 1) for k = {', '.join(f'{k:.3g}' for k in unstable)} N/m; "
                  "propose a gain with: tweezers advise"
                  + ("" if args.force else "  (--force to exit 0)"), file=sys.stderr)
            status = 0 if args.force else EXIT_UNSTABLE
        elif low:
            print(f"warning: Ki = {ki:.4g} N m/(rad s) leaves a gain margin below the target "
                  f"{args.gain_margin:g} for k = {', '.join(f'{k:.3g}' for k in low)} N/m",
                  file=sys.stderr)
    if args.plot:
        _plot(args.plot, ki, ks, args.dpi)
        print(f"wrote {args.plot}")
    return status


def _plot(path: str, ki: float, ks, dpi: float) -> None:
    """Draw the predicted step responses at each k into ``path`` (format by its extension)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..controller import predicted_step

    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for k in ks:
        t, y = predicted_step(ki, k)
        ax.plot(t, y, label=f"k = {k:.3g} N/m")
    ax.set_xscale("log")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"$\theta_4 / \theta_{4,\mathrm{ref}}$ [-]")
    ax.set_title(f"Predicted grip step response, Ki = {ki:.3g} N m/(rad s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    try:
        fig.savefig(path, dpi=dpi)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--plot {path}: {exc}") from None
