"""A two-decade spectrum on a Zener and a power-law sample: time, accuracy of K*, the fits.

    python bench/spectroscopy.py [--noise 1e-6] [--points-per-decade 3] [--seed 1]

For each sample: the device time the measurement took and the wall time it cost, the worst
relative error of the measured K*(omega) against the sample's exact one (realisation and
linearisation included), the model selected and the fitted parameters against the truth.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from instrument.config import ExcitationConfig, GripConfig, NoiseConfig, ProtocolConfig
from instrument.events import Frames
from instrument.measurement import run_measurement
from instrument.samples import parse_sample
from instrument.simulator import SimulatedGripper

SAMPLES = ("zener:k_inf=0.008,k1=0.012,c1=6e-4", "power-law:k0=0.01,alpha=0.2")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, default=1e-6, help="angle noise [rad] (0: none)")
    ap.add_argument("--points-per-decade", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    omegas = tuple(float(f"{w:.4g}") for w in
                   np.geomspace(3.0, 300.0, int(round(2 * args.points_per_decade)) + 1))
    noise = NoiseConfig(args.noise) if args.noise > 0 else None
    print(f"frequencies {', '.join(f'{w:g}' for w in omegas)} rad/s; noise {args.noise:g} rad")
    for spec in SAMPLES:
        truth = parse_sample(spec)
        config = ProtocolConfig(grip=GripConfig(timeout=10.0),
                                excitation=ExcitationConfig(frequencies=omegas, periods=10))
        samples = [0]

        def count(event, samples=samples):
            if isinstance(event, Frames):
                samples[0] += len(event.block)

        gripper = SimulatedGripper(truth, noise=noise, rng=np.random.default_rng(args.seed))
        t0 = time.perf_counter()
        result = run_measurement(gripper, config, count)
        wall = time.perf_counter() - t0
        device = samples[0] / gripper.info.rate_hz
        errors = [abs(complex(p.storage, p.loss) - complex(truth.complex_stiffness(p.omega)))
                  / abs(complex(truth.complex_stiffness(p.omega))) for p in result.spectrum]
        print(f"\n{spec}")
        print(f"  device time {device:.1f} s, wall {wall:.1f} s ({device / wall:.1f}x real time)")
        print(f"  worst |K* - K*_exact| / |K*_exact| = {max(errors):.2e} over {len(errors)} "
              "frequencies")
        print(f"  {result.model_summary}")
        chosen = next((m for m in result.models if m.selected), None)
        if chosen is not None:
            for name, p in chosen.parameters.items():
                true = truth.values().get(name)
                z = (p.value - true) / p.std if true is not None and p.std > 0 else math.nan
                print(f"    {name} = {p.value:.5g} ± {p.std:.2g} {p.unit}"
                      + (f"   true {true:g}, z = {z:+.2f}" if true is not None else ""))
        print(f"  stiffness: {result.stiffness.note or result.stiffness.value}")


if __name__ == "__main__":
    main()
