"""``tweezers figures``: regenerate the paper's simulation figures (PNG + CSV) from the model."""

from __future__ import annotations

import time

__all__ = ["register", "run"]


def register(sub) -> None:
    p = sub.add_parser(
        "figures",
        help="regenerate the paper's simulation figures (Figs. 8-10, 12-18) as PNG + CSV",
        description="Compute the steady grip angles against k (Figs. 8-10), a grip and "
        "excitation time history of the nonlinear plant (Fig. 12) and the magnitude and phase "
        "maps of theta4/tau2 and theta4/theta2 (Figs. 13-18), and write each as a PNG with "
        "its data beside it as a CSV.",
    )
    p.add_argument("--out", required=True, metavar="DIR",
                   help="directory to write into (created if missing)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..figures import write_all

    start = time.perf_counter()
    written = write_all(args.out)
    for path in written:
        print(f"wrote {path}")
    print(f"{len(written)} files in {time.perf_counter() - start:.1f} s")
    return 0
