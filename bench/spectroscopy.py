"""A two-decade spectrum on a Zener and a power-law sample: time, accuracy of K*, the fits.

    python bench/spectroscopy.py [--noise 1e-6] [--points-per-decade 3] [--seed 1]
    python bench/spectroscopy.py --seeds 30 [--jobs 2] [--models zener,power-law] [--first-seed 1]

For each sample: the device time the measurement took and the wall time it cost, the worst
relative error of the measured K*(omega) against the sample's exact one (realisation and
linearisation included), the model selected and the fitted parameters against the truth.

``--seeds N``: model selection over seeds instead. Each of :data:`SELECTION` (one sample of
every model, its time constants or exponent inside the band, so the models can be told
apart; and :data:`INDISTINGUISHABLE`, which cannot) is measured over seeds 1..N (or
FIRST..FIRST+N-1 with ``--first-seed``; ``--models`` keeps the samples of those models) at
the given noise; printed per sample: how often the true model was selected (and what was chosen
otherwise), and for the true model's fit the mean and std over seeds of each parameter's
z-score (value - truth) / std. Well-calibrated stds give a z std near 1 (0.8-1.25 is what 30
seeds allow: the std of a std estimated from N draws is about 1/sqrt(2N) = 13 %).
``--floor 0`` leaves out the spectrum's type B floor (a diagnostic).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from instrument import spectroscopy
from instrument.config import ExcitationConfig, GripConfig, NoiseConfig, ProtocolConfig
from instrument.events import Frames
from instrument.measurement import run_measurement
from instrument.samples import parse_sample
from instrument.simulator import SimulatedGripper

SAMPLES = ("zener:k_inf=0.008,k1=0.012,c1=6e-4", "power-law:k0=0.01,alpha=0.2")
# One sample of every model whose features lie inside the 3-300 rad/s band.
SELECTION = (
    "kelvin-voigt:k=0.01,c=1e-4",
    "maxwell:k=0.01,c=1e-4",  # corner 1/tau = 100 rad/s
    "zener:k_inf=0.008,k1=0.012,c1=6e-4",  # corner 20 rad/s
    "generalized-maxwell:k_inf=0.005,c=0,arms=0.01/5e-5;0.01/2e-3",  # corners 200 and 5 rad/s
    "fractional-kelvin-voigt:k=0.01,c_alpha=2e-3,alpha=0.4",
    "power-law:k0=0.01,alpha=0.2",
)
# Models the band cannot tell apart: a Zener whose corner (1e5 rad/s) lies far above it is a
# Kelvin-Voigt body there (K* = k_inf + i omega c1 to 1e-5), so Kelvin-Voigt is rightly chosen.
INDISTINGUISHABLE = ("zener:k_inf=0.01,k1=0.01,c1=1e-7",)


def _config(omegas) -> ProtocolConfig:
    return ProtocolConfig(grip=GripConfig(timeout=10.0),
                          excitation=ExcitationConfig(frequencies=omegas, periods=10))


def _selection_run(job):
    """One seed of one sample: (model selected, {parameter: z} of the true model's fit)."""
    spec, seed, omegas, noise_std = job
    truth = parse_sample(spec)
    noise = NoiseConfig(noise_std) if noise_std > 0 else None
    gripper = SimulatedGripper(truth, noise=noise, rng=np.random.default_rng(seed))
    result = run_measurement(gripper, _config(omegas))
    fit = next((m for m in result.models if m.model == truth.name), None)
    z = {}
    if fit is not None:
        values = truth.values()
        for name, p in fit.parameters.items():
            true = values.get(name)
            if isinstance(true, float | int) and p.std > 0:  # held parameters have std 0
                z[name] = (p.value - true) / p.std
    return spec, result.selected_model, z


def selection(omegas, noise_std: float, seeds: int, jobs: int,
              only: set[str] | None = None, first_seed: int = 1) -> None:
    """Model selection and parameter z-scores over seeds first_seed..first_seed+seeds-1 of
    the samples whose model is in ``only`` (all if None); see the module docstring."""
    from collections import Counter
    from concurrent.futures import ProcessPoolExecutor

    specs = tuple(spec for spec in (*SELECTION, *INDISTINGUISHABLE)
                  if only is None or parse_sample(spec).name in only)
    work = [(spec, seed, omegas, noise_std) for spec in specs
            for seed in range(first_seed, first_seed + seeds)]
    t0 = time.perf_counter()
    runs = []

    def report(run):  # one line per measurement as it ends: a long run shows its progress
        runs.append(run)
        spec, chosen, z = run
        zs = ", ".join(f"{k} {v:+.2f}" for k, v in sorted(z.items()))
        print(f"  [{len(runs)}/{len(work)} {time.perf_counter() - t0:.0f} s] {spec}: "
              f"{chosen or 'none'} selected; z: {zs}", flush=True)

    if jobs > 1:
        with ProcessPoolExecutor(jobs) as pool:
            for run in pool.map(_selection_run, work):
                report(run)
    else:
        for job in work:
            report(_selection_run(job))
    wall = time.perf_counter() - t0
    print(f"{len(runs)} measurements in {wall:.0f} s wall ({jobs} process(es))")
    for spec in specs:
        mine = [r for r in runs if r[0] == spec]
        truth = parse_sample(spec).name
        chosen = Counter(r[1] or "none" for r in mine)
        right = chosen.get(truth, 0)
        tag = "" if spec in SELECTION else "   [not distinguishable in the band]"
        others = ", ".join(f"{m} {n}" for m, n in chosen.most_common() if m != truth)
        print(f"\n{spec}{tag}")
        print(f"  true model selected in {right}/{len(mine)} = {100 * right / len(mine):.0f} %"
              + (f" (otherwise: {others})" if others else ""))
        names = sorted({name for r in mine for name in r[2]})
        for name in names:
            zs = np.array([r[2][name] for r in mine if name in r[2]])
            print(f"    z({name}): mean {zs.mean():+.2f}, std {zs.std(ddof=1):.2f} "
                  f"over {zs.size} seeds")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, default=1e-6, help="angle noise [rad] (0: none)")
    ap.add_argument("--points-per-decade", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=0,
                    help="model selection and z-scores over seeds 1..N (0: one run per sample)")
    ap.add_argument("--jobs", type=int, default=1, help="processes for --seeds")
    ap.add_argument("--first-seed", type=int, default=1,
                    help="with --seeds: seeds FIRST..FIRST+N-1 (to extend an earlier run)")
    ap.add_argument("--models", default=None, metavar="NAMES",
                    help="with --seeds: only the samples of these models (comma-separated, "
                    "e.g. zener,power-law)")
    ap.add_argument("--floor", type=float, default=None, metavar="REL",
                    help="diagnostic: replace the spectrum's type B floor "
                    "(instrument.spectroscopy.FLOOR_REL, 1e-5 |K*|) by REL, e.g. 0 to "
                    "see the statistical stds alone")
    args = ap.parse_args()
    if args.floor is not None:  # before any worker is forked
        spectroscopy.FLOOR_REL = args.floor
        print(f"type B floor of the spectrum: {args.floor:g} |K*|")
    omegas = tuple(float(f"{w:.4g}") for w in
                   np.geomspace(3.0, 300.0, int(round(2 * args.points_per_decade)) + 1))
    noise = NoiseConfig(args.noise) if args.noise > 0 else None
    print(f"frequencies {', '.join(f'{w:g}' for w in omegas)} rad/s; noise {args.noise:g} rad")
    if args.seeds > 0:
        only = set(args.models.split(",")) if args.models else None
        known = {parse_sample(spec).name for spec in (*SELECTION, *INDISTINGUISHABLE)}
        if only is not None and only - known:
            ap.error(f"--models: unknown {', '.join(sorted(only - known))}; "
                     f"known: {', '.join(sorted(known))}")
        selection(omegas, args.noise, args.seeds, max(1, args.jobs), only, args.first_seed)
        return
    for spec in SAMPLES:
        truth = parse_sample(spec)
        config = _config(omegas)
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
