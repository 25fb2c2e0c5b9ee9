"""Are the reported uncertainties honest, and how close to the Cramér-Rao bound are they?

For a few samples, runs the default protocol on the simulated gripper with the default
sensor noise (1e-6 rad per sample at 10 kHz) over many seeds and prints, for k and c:
coverage (fraction of runs with the truth within 3 reported std; target >= 97 %), the
spread of the z-scores (estimate - truth) / std (target 0.7 to 1.4), the empirical std of
the estimates against the mean reported std, and against the Cramér-Rao bound of the same
protocol (``instrument.fisher``; target within 1.5x), with the torque amplitudes unknown
(what an estimator from the angles alone can reach) and known.

    python bench/identification.py [--seeds 30] [--cases 0.01:0.001,0.1:0.01] [--frequencies 2,5,10,20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig
from instrument.fisher import cramer_rao
from instrument.measurement import PROBE_PERIODS, run_measurement
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.simulator import SimulatedGripper

NOISE = 1e-6


def run_case(k: float, c: float, seeds: int, config: ProtocolConfig):
    """Estimates, reported stds and the two bounds (torque unknown, known) of every seed.

    The adaptive protocol's frequencies may differ from seed to seed, so each seed's bound is
    computed for the frequencies that seed used (its probes, 4 periods each, come first).
    """
    est, std, bounds = [], [], []
    omegas: list[float] = []
    for seed in range(seeds):
        sim = SimulatedGripper(KelvinVoigt(k, c), noise=NoiseConfig(NOISE),
                               rng=np.random.default_rng(10_000 + seed))
        r = run_measurement(sim, config)
        est.append((r.stiffness.value, r.damping.value))
        std.append((r.stiffness.std, r.damping.std))
        omegas = [f.omega for f in r.per_frequency]
        periods = ([PROBE_PERIODS] * (len(omegas) - 4) + [config.excitation.periods] * 4
                   if config.excitation.frequencies is None else None)
        bounds.append([np.sqrt(np.diag(cramer_rao(
            DEFAULT_GRIPPER, KelvinVoigt(k, c), config, NOISE,
            grip_torque=r.operating_point["tau2"], torque_known=known, frequencies=omegas,
            periods=periods))) for known in (False, True)])
    return np.array(est), np.array(std), np.array(bounds), omegas


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--cases", default="0.01:0.001,0.1:0.01,0.001:0.0001",
                    help="comma-separated k:c pairs")
    ap.add_argument("--frequencies", default=None,
                    help="comma-separated frequencies [rad/s] (default: the adaptive protocol)")
    args = ap.parse_args()
    freqs = tuple(float(f) for f in args.frequencies.split(",")) if args.frequencies else None
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=freqs))
    print(f"default protocol, {args.seeds} seeds per case, angle noise {NOISE:g} rad/sample")
    header = (f"{'case':>20s} {'par':>3s} {'cover3':>7s} {'std(z)':>7s} {'emp std':>10s} "
              f"{'rep std':>10s} {'CRB(U?)':>10s} {'emp/CRB':>8s} {'CRB(U)':>10s}")
    print(header)
    for case in args.cases.split(","):
        k, c = (float(v) for v in case.split(":"))
        t0 = time.perf_counter()
        est, std, bounds, omegas = run_case(k, c, args.seeds, config)
        # RMS over the seeds of each seed's bound.
        crb_u, crb_known = np.sqrt(np.mean(bounds**2, axis=0))
        print(f"{'':>20s} frequencies (last seed) " + ", ".join(f"{w:g}" for w in omegas)
              + " rad/s")
        for i, (name, truth) in enumerate((("k", k), ("c", c))):
            z = (est[:, i] - truth) / std[:, i]
            emp = np.std(est[:, i], ddof=1)
            print(f"{f'k={k:g} c={c:g}':>20s} {name:>3s} {np.mean(np.abs(z) < 3):7.1%} "
                  f"{np.std(z, ddof=1):7.2f} {emp:10.3e} {np.mean(std[:, i]):10.3e} "
                  f"{crb_u[i]:10.3e} {emp / crb_u[i]:8.2f} {crb_known[i]:10.3e}")
        print(f"{'':>20s} ({time.perf_counter() - t0:.0f} s wall)")


if __name__ == "__main__":
    main()
