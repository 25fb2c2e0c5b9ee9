"""Are the reported uncertainties honest, and how close to the Cramér-Rao bound are they?

For a few samples, runs the default protocol on the simulated gripper with the default
sensor noise (1e-6 rad per sample at 10 kHz) over many seeds and prints, for k and c:

- ``std(z)``: the spread of the z-scores (estimate - truth) / reported std (target 0.9-1.1);
- ``in 2s``: the fraction of runs with the truth within 2 reported std (target 95 +- 3 %);
- ``in 3s``: within 3 reported std;
- the empirical std of the estimates against the mean reported std, and against the
  Cramér-Rao bound of the same design at the true sample and noise (``instrument.fisher``,
  torque amplitudes unknown: what an estimator from the angles alone can reach);
- ``min std/CRB``: the least reported std over that bound (target >= 0.97: an unbiased
  estimator cannot beat it), and ``std/crb``: the mean ratio of the reported std to the bound
  the result itself carries (``Estimate.crb``, at the estimate and the estimated noise).

    python bench/identification.py [--seeds 80] [--cases 0.01:0.001,0.1:0.01] \\
        [--frequencies 2,5,10,20] [--jobs 2] [--out table.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig
from instrument.fisher import cramer_rao
from instrument.measurement import PROBE_PERIODS, run_measurement
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.simulator import SimulatedGripper

NOISE = 1e-6
CASES = "0.01:0.001,0.1:0.01,0.001:0.0001,1:0.1,1:0.0001"  # k [N/m] : c [N s/m]
RATE = 10_000.0


def run_seed(k: float, c: float, seed: int, freqs):
    """One measurement: (estimates, reported stds, reported crbs, the bound at the truth)."""
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=freqs))
    sim = SimulatedGripper(KelvinVoigt(k, c), noise=NoiseConfig(NOISE),
                           rng=np.random.default_rng(10_000 + seed))
    r = run_measurement(sim, config)
    omegas = [f.omega for f in r.per_frequency]
    # The adaptive protocol's frequencies may differ from seed to seed: each seed's bound is
    # for the frequencies it used (its probes, PROBE_PERIODS each, come first).
    periods = ([PROBE_PERIODS] * (len(omegas) - 4) + [config.excitation.periods] * 4
               if config.excitation.frequencies is None else None)
    bound = np.sqrt(np.diag(cramer_rao(
        DEFAULT_GRIPPER, KelvinVoigt(k, c), config, NOISE, rate_hz=RATE,
        grip_torque=r.operating_point.tau2, frequencies=omegas, periods=periods)))
    crb = [e.crb if e.crb is not None else np.nan for e in (r.stiffness, r.damping)]
    return ((r.stiffness.value, r.damping.value), (r.stiffness.std, r.damping.std), crb, bound,
            omegas)


def run_case(k: float, c: float, seeds: int, freqs, jobs: int = 1):
    """Estimates, reported stds, reported crbs and the true bound of every seed."""
    out = []

    def progress(result) -> None:
        out.append(result)
        if len(out) % 20 == 0 or len(out) == seeds:
            print(f"  k={k:g} c={c:g}: {len(out)}/{seeds} seeds", file=sys.stderr, flush=True)

    if jobs > 1:
        with ProcessPoolExecutor(jobs) as pool:
            for result in pool.map(run_seed, [k] * seeds, [c] * seeds, range(seeds),
                                   [freqs] * seeds):
                progress(result)
    else:
        for s in range(seeds):
            progress(run_seed(k, c, s, freqs))
    est, std, crb, bound = (np.array([o[i] for o in out], float) for i in range(4))
    return est, std, crb, bound, out[-1][4]


HEADER = ("| k [N/m] | c [N s/m] | par | runs | std(z) | in 2 std | in 3 std | emp std | "
          "mean std | CRB | emp/CRB | min std/CRB | std/crb |")


def rows(k, c, est, std, crb, bound):
    """The table's two rows (k and c) for one case."""
    out = []
    for i, (name, truth) in enumerate((("k", k), ("c", c))):
        z = (est[:, i] - truth) / std[:, i]
        emp = np.std(est[:, i], ddof=1)
        rms_bound = np.sqrt(np.mean(bound[:, i] ** 2))
        out.append(
            f"| {k:g} | {c:g} | {name} | {len(z)} | {np.std(z, ddof=1):.3f} | "
            f"{np.mean(np.abs(z) < 2):.1%} | {np.mean(np.abs(z) < 3):.1%} | {emp:.3e} | "
            f"{np.mean(std[:, i]):.3e} | {rms_bound:.3e} | {emp / rms_bound:.2f} | "
            f"{np.min(std[:, i] / bound[:, i]):.3f} | {np.nanmean(std[:, i] / crb[:, i]):.3f} |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=80)
    ap.add_argument("--cases", default=CASES, help="comma-separated k:c pairs")
    ap.add_argument("--frequencies", default=None,
                    help="comma-separated frequencies [rad/s] (default: the adaptive protocol)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--out", default=None, help="also write the table (markdown) to this file")
    args = ap.parse_args()
    freqs = tuple(float(f) for f in args.frequencies.split(",")) if args.frequencies else None
    lines = [f"default protocol, {args.seeds} seeds per case, angle noise {NOISE:g} rad/sample",
             "", HEADER, "|" + "---|" * (HEADER.count("|") - 1)]
    for line in lines:
        print(line, flush=True)
    all_z = []
    for case in args.cases.split(","):
        k, c = (float(v) for v in case.split(":"))
        t0 = time.perf_counter()
        est, std, crb, bound, omegas = run_case(k, c, args.seeds, freqs, args.jobs)
        case_rows = rows(k, c, est, std, crb, bound)
        all_z.append((est - np.array([k, c])) / std)
        for line in case_rows:
            print(line, flush=True)
        print(f"<!-- k={k:g} c={c:g}: {time.perf_counter() - t0:.0f} s wall, frequencies (last "
              "seed) " + ", ".join(f"{w:g}" for w in omegas) + " rad/s -->", flush=True)
        lines += case_rows
        if args.out:
            with open(args.out, "w") as fh:
                fh.write("\n".join(lines) + "\n")
    z = np.vstack(all_z)
    summary = (f"all cases: std(z) k {np.std(z[:, 0], ddof=1):.3f}, c {np.std(z[:, 1], ddof=1):.3f};"
               f" within 2 std k {np.mean(np.abs(z[:, 0]) < 2):.1%}, c "
               f"{np.mean(np.abs(z[:, 1]) < 2):.1%} ({len(z)} runs)")
    print(summary)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write("\n".join(lines + ["", summary]) + "\n")


if __name__ == "__main__":
    main()
