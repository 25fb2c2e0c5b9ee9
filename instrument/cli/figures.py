"""``tweezers figures``: regenerate the paper's simulation figures from the model.

Computes the steady grip angles against k (Figs. 8-10), a grip and excitation time history
of the nonlinear plant (Fig. 12) and the magnitude and phase maps of θ4/τ2 and θ4/θ2
(Figs. 13-18), and writes each as an image (PNG at ``--dpi``, or vector SVG or PDF) with its
data beside it as a CSV whose header gives the units.
"""

from __future__ import annotations

import argparse
import time

from .options import positive

__all__ = ["register", "run"]


def register(sub) -> None:
    from ..figures import DEFAULT_DPI, FORMATS

    p = sub.add_parser(
        "figures",
        help="regenerate the paper's simulation figures (Figs. 8-10, 12-18) with their CSV data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR",
                   help="directory to write into (created if missing)")
    p.add_argument("--format", choices=FORMATS, default="png",
                   help="image format: png (raster), svg or pdf (vector) (default png)")
    p.add_argument("--dpi", type=positive, default=DEFAULT_DPI,
                   help=f"resolution of PNG images [dots per inch] (default {DEFAULT_DPI:g})")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..figures import write_all

    start = time.perf_counter()
    written = write_all(args.out, fmt=args.format, dpi=args.dpi)
    for path in written:
        print(f"wrote {path}")
    print(f"{len(written)} files in {time.perf_counter() - start:.1f} s")
    return 0
