"""Do the reported stds mean what they say? z-scores over seeds, across the k x c range.

For each case, ``SEEDS`` measurements with the default sensor noise (1e-6 rad), each with its
own seed, give z = (estimate - truth) / std for k and for c. If the stds are right, z is
standard normal and the sample std of the z's follows the chi-square law of a sample
variance; :func:`window` is its two-sided ``ALPHA`` acceptance window and :func:`power` the
chance of leaving it when the stds are off by a factor.

Two tiers. The default run takes the first ``QUICK_SEEDS`` = 60 seeds of every case: window
[0.768, 1.240], stds 30 % too small fail it with probability 0.92 (a gross error of the
stds is caught on every change). The full check, 300 seeds a case, is marked ``extended``
(about 11 min on 2 cores): ``pytest -m extended``. With 300 seeds and alpha = 1 %:

- the window for std(z) is [0.895, 1.106];
- stds 15 % too small (std(z) = 1/0.85 = 1.18): the check fails with probability 0.93;
- stds 15 % too large (std(z) = 1/1.15 = 0.87): it fails with probability 0.76;
- stds right: it fails by luck with probability 0.01 (the seeds are fixed, so a given
  version of the code passes or fails deterministically; a change of the code draws anew).

:func:`test_the_stated_power_holds` checks these figures. A check that fails on a known
defect is an expected failure naming it (``KNOWN_DEFECTS``), until the defect is fixed and
the mark removed (strict: an unexpected pass fails the suite). The mean of z must be within
3.3 std(z)/sqrt(n) of 0 (a bias, by luck 0.1 %), and at most one |z| of the 300 may exceed
4 (heavy tails: one such is expected 0.02 times).

Cases: stiff (k = 1 N/m, c = 1e-3 N s/m), soft (1e-3, 1e-4), viscous (0.01, 0.01) in torque
mode; reference mode at (0.01, 0.001); the hardware path (the controller box's emulator over
TCP, the line protocol's encoding and the host's ``HardwareGripper``) at (0.01, 0.001). The
runs are spread over the cores this pytest worker has (at most 2) by a process pool.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest
from scipy.stats import chi2

SEEDS = 300  # the extended check
QUICK_SEEDS = 60  # the default run's
ALPHA = 0.01  # two-sided chance that right stds fail the std(z) window
OFF = 0.15  # the std error the checks must catch
BIAS_Z = 3.3  # |mean z| < BIAS_Z std(z) / sqrt(n): 0.1 % by luck
# Found by these checks (300 seeds): kept failing, not loosened. Strict: a fix shows as a
# failure (XPASS) until its entry is removed.
KNOWN_DEFECTS: dict[tuple[str, str], str] = {}


def window(n: int, alpha: float = ALPHA) -> tuple[float, float]:
    """Two-sided acceptance window of the sample std (ddof 1) of n standard normal draws."""
    lo = math.sqrt(chi2.ppf(alpha / 2, n - 1) / (n - 1))
    hi = math.sqrt(chi2.ppf(1 - alpha / 2, n - 1) / (n - 1))
    return lo, hi


def power(n: int, sigma: float, alpha: float = ALPHA) -> float:
    """Chance that the sample std of n normal draws of std ``sigma`` leaves :func:`window`."""
    lo, hi = window(n, alpha)
    return float(chi2.cdf((n - 1) * lo**2 / sigma**2, n - 1)
                 + chi2.sf((n - 1) * hi**2 / sigma**2, n - 1))


@dataclass(frozen=True)
class Case:
    """One calibration case: the sample, the protocol's frequencies and mode, the backend."""

    k: float  # [N/m]
    c: float  # [N s/m]
    frequencies: tuple[float, ...]  # [rad/s]
    mode: str = "torque"
    hardware: bool = False


CASES = {
    "stiff": Case(1.0, 1e-3, (100.0, 400.0)),
    "soft": Case(1e-3, 1e-4, (20.0, 80.0)),
    "viscous": Case(1e-2, 1e-2, (2.0, 8.0)),
    "reference": Case(1e-2, 1e-3, (10.0, 20.0), mode="reference"),
    "hardware": Case(1e-2, 1e-3, (10.0, 20.0), hardware=True),
}


def _protocol(case: Case):
    from instrument.config import ExcitationConfig, GripConfig, ProtocolConfig

    # Short: the claim is that the stds are right for whatever protocol is run. Through the
    # controller box, reads of 0.5 s (5000 samples a data line) instead of 0.05 s: a tenth of
    # the round trips, half the CPU of a measurement, the same encoding and path.
    return ProtocolConfig(
        grip=GripConfig(ramp_time=0.5, settle_window=0.3),
        excitation=ExcitationConfig(mode=case.mode, frequencies=case.frequencies, periods=6,
                                    settle_periods=2, max_settle_periods=10),
        static_time=0.5,
        block_seconds=0.5 if case.hardware else 0.05,
    )


def _measure(case: Case, seed: int, *, full: bool = False):
    """One seeded measurement of ``case``; its MeasurementResult.

    ``full=False`` leaves out the sample-model fits and the uncertainty budget
    (``conftest.measure_statistics_only``): k and c, their statistical stds and CRBs are the
    same either way (:func:`test_leaving_out_the_fits_and_the_budget_leaves_k_and_c_alone`).
    """
    from conftest import measure_statistics_only

    from instrument.config import NoiseConfig
    from instrument.measurement import run_measurement
    from instrument.params import KelvinVoigt
    from instrument.simulator import SimulatedGripper

    run = run_measurement if full else measure_statistics_only
    sim = SimulatedGripper(KelvinVoigt(case.k, case.c), noise=NoiseConfig(1e-6),
                           rng=np.random.default_rng(seed))
    if case.hardware:
        from instrument.hardware.backend import HardwareGripper
        from instrument.hardware.emulator import ControllerEmulator, EmulatorThread

        # 40 device seconds a wall second (the same samples as real time, sooner), with a
        # buffer deep enough for the host's analysis pauses on a loaded machine: 900 device
        # seconds are 22 s of wall time (60 s, 1.5 s of wall time, overran at a load of 7 on
        # 2 cores); the ring is allocated lazily, only what the run produces is touched.
        with EmulatorThread(ControllerEmulator(sim, speed=40.0, buffer_seconds=900.0)) as emu, \
                HardwareGripper(*emu.address, timeout=10.0) as gripper:
            # (a 10 s reply deadline: the pool's process shares the cores with the rest of
            # the suite, and a stalled reply here is not what this check is about)
            return run(gripper, _protocol(case))
    return run(sim, _protocol(case))


def _z(args: tuple[Case, int]) -> tuple[float, float]:
    """(z_k, z_c) of one seeded measurement."""
    case, seed = args
    r = _measure(case, seed)
    return ((r.stiffness.value - case.k) / r.stiffness.std,
            (r.damping.value - case.c) / r.damping.std)


@cache
def zscores(name: str, n: int = SEEDS) -> np.ndarray:
    """z of (k, c) over the first ``n`` seeds of case ``name``, shape (n, 2); computed once."""
    case = CASES[name]
    seeds = [(case, 20_000 + 1000 * list(CASES).index(name) + i) for i in range(n)]
    from conftest import pool_workers

    workers = pool_workers()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return np.array(list(pool.map(_z, seeds, chunksize=10)))


def _assert_calibrated(z: np.ndarray, what: str) -> None:
    assert np.all(np.isfinite(z)), what
    lo, hi = window(len(z))
    s = float(np.std(z, ddof=1))
    assert lo < s < hi, f"{what}: std(z) = {s:.3f}, outside [{lo:.3f}, {hi:.3f}]"
    assert abs(np.mean(z)) < BIAS_Z * s / math.sqrt(len(z)), f"{what}: mean(z) = {np.mean(z):.3f}"
    assert np.sum(np.abs(z) > 4) <= 1, f"{what}: {np.sum(np.abs(z) > 4)} of |z| > 4"


def test_the_stated_power_holds():
    """The figures of the module docstring, from the chi-square law."""
    lo, hi = window(SEEDS)
    assert (round(lo, 3), round(hi, 3)) == (0.895, 1.106)
    assert power(SEEDS, 1.0) == pytest.approx(ALPHA, rel=1e-6)
    assert power(SEEDS, 1 / (1 - OFF)) > 0.92  # stds 15 % too small
    assert power(SEEDS, 1 / (1 + OFF)) > 0.75  # stds 15 % too large
    # And by simulation: 2000 sets of SEEDS normal draws with stds 15 % too small.
    rng = np.random.default_rng(0)
    s = np.std(rng.standard_normal((2000, SEEDS)) / (1 - OFF), axis=1, ddof=1)
    assert np.mean((s < lo) | (s > hi)) == pytest.approx(power(SEEDS, 1 / (1 - OFF)), abs=0.02)
    # The default run's 60 seeds: a gross error (30 % too small) is caught.
    assert tuple(round(x, 3) for x in window(QUICK_SEEDS)) == (0.768, 1.240)
    assert power(QUICK_SEEDS, 1 / 0.7) > 0.9


def test_the_calibration_check_catches_a_15_percent_error():
    """:func:`_assert_calibrated` on z's whose stds are 15 % small fails; on right ones not."""
    rng = np.random.default_rng(1)
    right = rng.standard_normal(SEEDS)
    _assert_calibrated(right, "right")
    with pytest.raises(AssertionError, match="std"):
        _assert_calibrated(right * 1.25, "too small")
    with pytest.raises(AssertionError, match="mean"):
        _assert_calibrated(right + 0.3, "biased")


def test_leaving_out_the_fits_and_the_budget_leaves_k_and_c_alone():
    full = _measure(CASES["stiff"], 7, full=True)
    short = _measure(CASES["stiff"], 7)
    # the fits and the budget did run in one and not the other
    assert full.models and not short.models
    assert full.stiffness.budget and not short.stiffness.budget
    for a, b in ((short.stiffness, full.stiffness), (short.damping, full.damping)):
        assert (a.value, a.std, a.crb, a.method) == (b.value, b.std, b.crb, b.method)
        assert a.crb is not None and a.crb > 0


def _params(extended: bool) -> list:
    params = []
    for name in CASES:
        for index, quantity in enumerate(("k", "c")):
            marks = [pytest.mark.slow, pytest.mark.extended] if extended else [pytest.mark.slow]
            if extended and (name, quantity) in KNOWN_DEFECTS:
                marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_DEFECTS[name, quantity]))
            params.append(pytest.param(name, index, id=f"{name}-{quantity}", marks=marks))
    return params


def _check(name: str, index: int, n: int) -> None:
    case = CASES[name]
    z = zscores(name, n)[:, index]
    what = f"{name} (k={case.k:g}, c={case.c:g}) {'kc'[index]}, {n} seeds"
    print(f"{what}: std(z) = {np.std(z, ddof=1):.3f}, mean(z) = {np.mean(z):.3f}")  # pytest -rP
    _assert_calibrated(z, what)


@pytest.mark.parametrize("name, index", _params(extended=False))
def test_stds_are_roughly_calibrated_over_60_seeds(name, index):
    """std(z), mean(z) and tails over the first 60 seeds (the default run's tier)."""
    _check(name, index, QUICK_SEEDS)


@pytest.mark.parametrize("name, index", _params(extended=True))
def test_stds_are_calibrated_over_seeds(name, index):
    """std(z), mean(z) and tails over 300 seeds; power in the module docstring."""
    _check(name, index, SEEDS)
