"""``tweezers advise``: the PID advisor's gains, margins and predicted step response."""

from __future__ import annotations

import math

__all__ = ["register", "run"]


def register(sub) -> None:
    p = sub.add_parser(
        "advise",
        help="propose grip-regulator gains from the linearized model, with margins",
        description="Propose the integral gain of the grip regulator that gives the target gain "
        "margin for every sample stiffness in the range, from the linearized model at the grip "
        "(with the loop's sampling delay), and show the margins and the predicted step response.",
    )
    p.add_argument("--k-min", type=float, default=1e-3, help="softest sample [N/m]")
    p.add_argument("--k-max", type=float, default=1.0, help="stiffest sample [N/m]")
    p.add_argument("--gain-margin", type=float, default=3.0, help="target gain margin")
    p.add_argument("--rate", type=float, default=10_000.0, help="loop rate [Hz]")
    p.add_argument("--ki", type=float, default=None,
                   help="check this integral gain [N m/(rad s)] instead of proposing one")
    p.add_argument("--plot", default=None, help="write the predicted step responses to this PNG")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from ..controller import advise_gains, loop_margins, predicted_step

    if not 0 < args.k_min <= args.k_max:
        raise ValueError("--k-min and --k-max must satisfy 0 < k-min <= k-max")
    advice = advise_gains(k_range=(args.k_min, args.k_max), target_gain_margin=args.gain_margin,
                          rate_hz=args.rate)
    ki = advice.settings.ki if args.ki is None else args.ki
    label = "proposed" if args.ki is None else "given"
    print(f"{label} integral gain Ki = {ki:.4g} N m/(rad s)  (Kp = Kd = 0: proportional action "
          "destabilises soft samples)")
    print(f"{'k [N/m]':>10s} {'gain margin':>12s} {'phase margin':>13s} {'crossover':>12s}")
    ks = np.geomspace(args.k_min, args.k_max, 5)
    for k in ks:
        gm, pm, wc = loop_margins(ki, 0.0, 0.0, k, rate_hz=args.rate)
        print(f"{k:10.3g} {gm:12.2f} {math.degrees(pm):11.1f} deg {wc:8.3g} rad/s")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for k in ks:
            t, y = predicted_step(ki, k)
            ax.plot(t, y, label=f"k = {k:.3g} N/m")
        ax.set_xscale("log")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"$\theta_4 / \theta_{4,ref}$ [-]")
        ax.set_title(f"Predicted grip step response, Ki = {ki:.3g} N m/(rad s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")
    return 0
