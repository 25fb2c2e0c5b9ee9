"""Device time until c reaches a relative precision: stepped sine, multisine, target, floor.

For each of three Kelvin-Voigt samples across the range, at angle noise 1e-5 rad per sample
(10 kHz), runs the adaptive measurement with the stepped sine (the paper's protocol: probes
at 3, 30, 300 rad/s, then four frequencies one after another) and with the multisine (the
probes at once, then four lines at once), each with the periods scaled until the damping's
relative std reaches ``--target`` (std scales as 1/sqrt(acquisition): a first run, then the
periods it implies). Prints each protocol's device seconds (``MeasurementResult.
device_seconds``, grip to last sample), the precision reached and the z-scores of k and c
against the truth, beside the Cramér-Rao floor from ``instrument.fisher``: the data time one
line at the most informative frequency needs for the target, and that plus the grip, ten of
the sample's slowest time constants and one period of that line. The target-driven protocol
(``protocol.target``: an information-weighted multisine acquired until the Fisher-predicted
std of c meets the target) runs once, beside them: it needs no scaling runs.

With ``--z-seeds N`` (30 for the figures of the README) it then runs the multisine (at the
periods found above) and the target protocol over seeds 1..N (``--z-first F``: F..F+N-1)
on each sample and prints
std(z) of k and c, with the target protocol's device seconds and how often it met the target
(calibrated: std(z) in 0.8-1.25).

    python bench/time_to_result.py [--target 1e-3] [--seed 1] [--z-seeds 30] [--z-first 1]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig, TargetConfig
from instrument.equilibrium import equilibrium_for_torque
from instrument.fisher import cramer_rao
from instrument.measurement import run_measurement
from instrument.measurement.settling import SETTLE_TIME_CONSTANTS, slowest_time_constant
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.simulator import SimulatedGripper

NOISE = 1e-5  # [rad] per sample
SAMPLES = (KelvinVoigt(0.002, 2e-4), KelvinVoigt(0.017, 0.0029), KelvinVoigt(0.2, 0.02))
FIRST_PERIODS = {"sine": 20, "multisine": 2}
MAX_RUNS = 3


TIME_LIMIT = 120.0  # [s] of the target protocol


def measure(sample, waveform: str, periods: int, seed: int, target: float | None = None):
    """One measurement; ``target`` (relative std of c) runs the target-driven protocol."""
    gripper = SimulatedGripper(sample, noise=NoiseConfig(NOISE), rng=np.random.default_rng(seed))
    config = ProtocolConfig(excitation=ExcitationConfig(waveform=waveform, periods=periods),
                            fit_models=("kelvin-voigt",),
                            target=None if target is None else TargetConfig(
                                "damping", target, TIME_LIMIT))
    t = time.perf_counter()
    result = run_measurement(gripper, config)
    return result, time.perf_counter() - t


def until_target(sample, waveform: str, target: float, seed: int):
    """Runs with the periods scaled to what c's relative std implies for ``target``.

    Fewer periods when a run is more precise than asked, more when less; returns the
    shortest run that met the target (or the last run if none did).
    """
    periods, met, last = FIRST_PERIODS[waveform], None, None
    for _ in range(MAX_RUNS):
        result, wall = measure(sample, waveform, periods, seed)
        rel = result.damping.std / result.damping.value
        last = (result, wall, periods, rel)
        if rel <= target and (met is None or result.device_seconds < met[0].device_seconds):
            met = last
        wanted = max(1, math.ceil(periods * (rel / target) ** 2 * 1.1))
        if wanted == periods or (met is not None and wanted > periods):
            break
        periods = wanted
    return met if met is not None else last


def floor(sample, target: float) -> tuple[float, float, float]:
    """(data seconds at the best line, best omega [rad/s], floor [s]) from the Fisher bound."""
    config = ProtocolConfig()
    best = (math.inf, math.nan)
    for omega in np.geomspace(1.0, 600.0, 61):
        periods = omega / (2 * math.pi)  # one second of data
        var_c = cramer_rao(DEFAULT_GRIPPER, sample, config, NOISE, frequencies=[omega],
                           periods=[periods])[1, 1]
        seconds = var_c / (target * sample.c) ** 2  # variance ~ 1 / data time
        best = min(best, (seconds, float(omega)))
    seconds, omega = best
    op = equilibrium_for_torque(DEFAULT_GRIPPER, sample, config.grip.grip_torque)
    transient = SETTLE_TIME_CONSTANTS * slowest_time_constant(DEFAULT_GRIPPER, op, sample.k,
                                                              sample.c)
    grip = config.grip.ramp_time + 2 * config.grip.settle_window
    return seconds, omega, grip + transient + max(seconds, 2 * math.pi / omega)


def z_scores(sample, result) -> tuple[float, float]:
    return ((result.stiffness.value - sample.k) / result.stiffness.std,
            (result.damping.value - sample.c) / result.damping.std)


def z_check(sample, periods: int, target: float, seeds: int, first: int = 1) -> None:
    """std(z) of k and c over seeds first..first+seeds-1: the multisine at ``periods``, the
    target."""
    name = f"k={sample.k:g} c={sample.c:g}"
    for label, kwargs in (("multisine", {"periods": periods}), ("target", {"target": target})):
        zs, device, met = [], [], 0
        for seed in range(first, first + seeds):
            r, _ = measure(sample, "multisine", kwargs.get("periods", 2), seed,
                           kwargs.get("target"))
            zs.append(z_scores(sample, r))
            device.append(r.device_seconds)
            met += bool(r.target is not None and r.target.met)
        z = np.array(zs)
        extra = f"  met {met}/{seeds}" if label == "target" else f"  periods {periods}"
        print(f"{name:>24s} {label:>10s} std(z_k) {np.std(z[:, 0], ddof=1):5.2f}  "
              f"std(z_c) {np.std(z[:, 1], ddof=1):5.2f}  mean(z_c) {np.mean(z[:, 1]):+5.2f}  "
              f"device s {min(device):.2f}-{max(device):.2f}{extra}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", type=float, default=1e-3, help="relative std of c to reach")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--z-seeds", type=int, default=0,
                    help="seeds of the std(z) check of the multisine and target protocols")
    ap.add_argument("--z-first", type=int, default=1, help="the std(z) check's first seed")
    args = ap.parse_args()
    print(f"angle noise {NOISE:g} rad at 10 kHz, target std(c)/c = {args.target:g}")
    print("(periods: of the fundamental per run; for the target protocol, its stages)")
    print(f"{'sample':>24s} {'protocol':>10s} {'periods':>7s} {'device s':>9s} {'wall s':>7s} "
          f"{'std(c)/c':>9s} {'z(k)':>6s} {'z(c)':>6s}")
    found = {}
    for sample in SAMPLES:
        name = f"k={sample.k:g} c={sample.c:g}"
        seconds = {}
        for waveform in ("sine", "multisine", "target"):
            if waveform == "target":
                r, wall = measure(sample, "multisine", 2, args.seed, args.target)
                periods, rel = r.target.stages, r.damping.std / r.damping.value
            else:
                r, wall, periods, rel = until_target(sample, waveform, args.target, args.seed)
            found[sample, waveform] = periods
            seconds[waveform] = r.device_seconds
            zk, zc = z_scores(sample, r)
            print(f"{name:>24s} {waveform:>10s} {periods:7d} {r.device_seconds:9.2f} {wall:7.2f} "
                  f"{rel:9.2e} {zk:6.2f} {zc:6.2f}"
                  + (f"  lines {', '.join(f'{w:g}' for w in r.target.lines)} rad/s, "
                     f"{'met' if r.target.met else 'NOT met'}" if waveform == "target" else ""))
        data, omega, total = floor(sample, args.target)
        print(f"{name:>24s} {'CRB floor':>10s} {'':>7s} {total:9.2f} {'':>7s} "
              f"(data {data:.3g} s at {omega:.3g} rad/s; grip, transient, one period)")
        for waveform in ("multisine", "target"):
            print(f"{'':>24s} {waveform:>9s} {seconds['sine'] / seconds[waveform]:.2f}x shorter "
                  f"than the stepped sine, {seconds[waveform] / total:.2f}x the floor")
    if args.z_seeds:
        print(f"\nz-scores over seeds {args.z_first}-{args.z_first + args.z_seeds - 1} "
              "(calibrated: std(z) in 0.8-1.25)")
        for sample in SAMPLES:
            z_check(sample, found[sample, "multisine"], args.target, args.z_seeds, args.z_first)


if __name__ == "__main__":
    main()
