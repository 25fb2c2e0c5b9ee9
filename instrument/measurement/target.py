"""Stop at the precision asked for: the information-weighted multisine and the stopping rule.

The target-driven protocol (``protocol.target``, :class:`instrument.config.TargetConfig`)
measures one quantity, k or c, to a relative std within a time limit:

1. **Design** (:func:`informative_multisine`). From the linearized model at the current
   estimate (the static k, the probe's rough c) and the readout noise the probe's lock-in
   residuals show, the Fisher information of :mod:`instrument.fisher` gives the variance of
   the quantity per second of data for any multisine. Among the single line at the most
   informative frequency (a scan of ADAPTIVE_RANGE, whole periods counted) and the lines at harmonics
   :data:`~instrument.excitation.LINE_HARMONICS` around it with their power shares
   optimised, the design kept is the one whose acquisition is shortest: its data time for
   the target times MARGIN, rounded up to whole fundamental periods (the lock-in needs
   them; :attr:`Design.acquired`). Given
   ``excitation.frequencies``, those lines are kept and only their shares are optimised (each
   at least :data:`MIN_SHARE` of the power). The sum is scaled to the peak the one-sided
   torque range allows (``excitation.amplitude`` |tau2^0|), which the configuration already
   keeps inside the voltage limit.
2. **Stopping rule** (:func:`first_stage`, :func:`next_stage`). The record grows by whole
   fundamental periods. After each stage the whole record is demodulated and analysed, and
   the decision uses the *predicted* std: the Cramér-Rao bound of the design at the current
   estimate, times the estimator's inefficiency eta = std / bound measured once, on the pilot
   stage, and frozen. The bound depends on the data only through the estimate at which it is
   evaluated (at a relative precision of 1e-3 a negligible dependence) and through the noise
   level of the residuals (nearly independent of the estimate's error, as in Stein's
   two-stage procedure); the empirical std, which fluctuates with the noise realisation, does
   not decide when to stop. The reported std is then that of the whole record, as for a
   fixed design of the same length, and z stays calibrated (checked over seeds in
   ``bench/time_to_result.py`` and the slow test). Each stage aims :data:`MARGIN` beyond the
   predicted time to target, so that the reported std meets the target even where the
   inefficiency grew.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..config import ProtocolConfig
from ..excitation import (
    LINE_HARMONICS,
    Multisine,
    common_fundamental,
    design_multisine,
    schroeder_phases,
)
from ..fisher import cramer_rao
from ..params import GripperParams, KelvinVoigt
from .planning import ADAPTIVE_RANGE

__all__ = [
    "LEAST_K",
    "MARGIN",
    "MIN_SHARE",
    "PILOT_FRACTION",
    "Design",
    "StageDecision",
    "quantity_variance",
    "informative_multisine",
    "first_stage",
    "next_stage",
    "noise_from_lines",
    "floor_relative_std",
]

QUANTITY_INDEX = {"stiffness": 0, "damping": 1}
MARGIN = 1.1  # each stage acquires this much beyond the predicted time to target
MIN_SHARE = 0.05  # the least power share of a line the request asked for
PILOT_FRACTION = 0.5  # of the predicted data time, acquired before the inefficiency is measured
ETA_MAX = 4.0  # the largest inefficiency std / bound the rule believes (a pilot outlier)
SCAN_POINTS = 25  # frequencies of the single-line scan over ADAPTIVE_RANGE
LEAST_K = 1e-6  # [N/m] the least k a design is linearized at (the bound's k-steps need k > 0)
REFERENCE_NOISE = 1e-5  # [rad] the noise at which floor_relative_std is computed, then scaled


def quantity_variance(params: GripperParams, k: float, c: float, grip_torque: float, omegas,
                      amplitudes, seconds: float, noise_std: float, rate_hz: float,
                      static_samples: float, quantity: str) -> float:
    """Cramér-Rao variance of k or c [unit^2] for ``seconds`` of a multisine.

    Every line of ``omegas`` [rad/s] with torque amplitude ``amplitudes`` [N m] is in the
    same record of ``seconds`` (its means of theta2 and theta4 count once); the static block of
    ``static_samples`` is in too; the torque amplitudes are unknown (as the direct estimator
    treats them).
    """
    omegas = np.asarray(omegas, float)
    bound = cramer_rao(params, KelvinVoigt(k, c), ProtocolConfig(), noise_std, rate_hz=rate_hz,
                       grip_torque=grip_torque, frequencies=omegas,
                       periods=omegas * seconds / (2 * math.pi),
                       amplitudes=np.asarray(amplitudes, float), static_samples=static_samples,
                       records=[0] * len(omegas))
    i = QUANTITY_INDEX[quantity]
    return float(bound[i, i])


@dataclass(frozen=True)
class Design:
    """An information-weighted multisine and what it is predicted to give.

    ``variance_per_second`` [unit^2 s]: the quantity's Cramér-Rao variance times the data
    time (so ``variance_per_second / T`` for ``T`` seconds of data); ``seconds`` [s] the data
    time it needs for the target variance.
    """

    signal: Multisine
    variance_per_second: float
    seconds: float

    @property
    def acquired(self) -> float:
        """[s] the data time it needs times MARGIN, in whole fundamental periods: what
        :func:`first_stage` acquires for a need of up to two periods, and about what the
        stages add up to beyond. The designs are compared on it, so that a line whose period
        the need (with its margin) just exceeds pays for the whole period more."""
        return _whole(self.seconds * MARGIN, self.signal.period)


def _quick(omegas, peak: float, weights=None) -> Multisine:
    """Schroeder phases only, scaled to ``peak``: the search's cheap stand-in for
    :func:`design_multisine` (whose clipping iterations only lower the crest factor)."""
    w = np.ones(len(omegas)) if weights is None else np.asarray(weights, float)
    fundamental, harmonics = common_fundamental(omegas)
    unit = Multisine(fundamental, harmonics, tuple(float(v) for v in w), schroeder_phases(w))
    return Multisine(fundamental, harmonics, tuple(float(v * peak / unit.peak()) for v in w),
                     unit.phases)


def _rounded(omega: float) -> float:
    return float(f"{omega:.3g}")


def _whole(seconds: float, period: float) -> float:
    return max(1, math.ceil(seconds / period - 1e-9)) * period


def informative_multisine(params: GripperParams, k: float, c: float, grip_torque: float,
                          peak: float, quantity: str, target_var: float, noise_std: float,
                          rate_hz: float, static_samples: float, lines=None) -> Design:
    """The multisine that reaches ``target_var`` of ``quantity`` in the least data time.

    Parameters
    ----------
    k, c : float
        The current estimate [N/m, N s/m] at which the model is linearized.
    grip_torque : float
        tau2^0 [N m]; ``peak`` [N m] the largest |tau2 - tau2^0| the sum may reach.
    target_var : float
        The variance to reach [unit^2].
    noise_std : float
        Readout noise per sample [rad]; ``static_samples`` the static block's length.
    lines : sequence of float, optional
        The lines asked for [rad/s]: kept, only their power shares optimised.
    """
    def var_1s(signal: Multisine) -> float:
        return quantity_variance(params, k, c, grip_torque, signal.omegas, signal.amplitudes,
                                 1.0, noise_std, rate_hz, static_samples, quantity)

    def design(signal: Multisine) -> Design:
        v = var_1s(signal)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"no finite positive variance of {quantity} for lines "
                             f"{', '.join(f'{w:g}' for w in signal.omegas)} rad/s at "
                             f"k = {k:.3g} N/m, c = {c:.3g} N s/m")
        return Design(signal, v, v / target_var)

    def weighted(omegas, floor: float) -> Design:
        m = len(omegas)
        if m == 1:
            return design(design_multisine(omegas, peak))

        def shares(x):
            e = np.exp(x - np.max(x))
            return floor + (1 - m * floor) * e / e.sum()

        def objective(x):
            try:
                return math.log(var_1s(_quick(omegas, peak, weights=np.sqrt(shares(x)))))
            except (ValueError, np.linalg.LinAlgError):
                return 1e300  # not a design (finite, for the simplex's comparisons)

        simplex = np.vstack([np.zeros(m), 2.0 * np.eye(m)])  # steps of e^2 in power share
        from scipy.optimize import minimize  # here: a measurement without a target needs none

        best = minimize(objective, np.zeros(m), method="Nelder-Mead",
                        options={"xatol": 0.05, "fatol": 1e-3, "maxfev": 30 * m,
                                 "initial_simplex": simplex})
        return design(design_multisine(omegas, peak, weights=np.sqrt(shares(best.x))))

    if lines is not None:
        return weighted([float(w) for w in lines], MIN_SHARE)
    lo, hi = ADAPTIVE_RANGE
    scan = []
    for omega in np.geomspace(lo, hi, SCAN_POINTS):
        try:
            scan.append(design(_quick([_rounded(omega)], peak)))
        except (ValueError, np.linalg.LinAlgError):
            continue
    if not scan:
        raise ValueError("no frequency of the adaptive range gives information on "
                         f"{quantity} at k = {k:.3g} N/m, c = {c:.3g} N s/m")
    # The single line that is fastest in whole periods, and the spread around the most
    # informative one (harmonic 5 at it) with its power shares optimised.
    candidates = [min(scan, key=lambda d: (d.acquired, d.variance_per_second))]
    w0 = _rounded(min(scan, key=lambda d: d.variance_per_second).signal.omegas[0]
                  / LINE_HARMONICS[1])
    spread = [n * w0 for n in LINE_HARMONICS if lo <= n * w0 <= hi]
    try:
        candidates.append(weighted(spread, 0.0))
    except ValueError:  # no common fundamental after all: the single line
        pass
    return min(candidates, key=lambda d: (d.acquired, d.variance_per_second))


@dataclass(frozen=True)
class StageDecision:
    """What the stopping rule says after a stage: ``periods`` more fundamental periods to
    acquire (0: stop), and why (``"met"``, ``"acquire"`` or ``"time limit"``)."""

    periods: int
    reason: str


def first_stage(predicted_seconds: float, period: float, time_left: float) -> StageDecision:
    """The pilot: PILOT_FRACTION of the predicted data time [s], whole periods, at least one.

    A prediction of one or two periods is acquired whole (MARGIN included): there is no
    shorter pilot. ``time_left`` [s] bounds it.
    """
    fit = math.floor(time_left / period + 1e-9)
    if fit < 1:
        return StageDecision(0, "time limit")
    wanted = predicted_seconds * MARGIN / period
    periods = math.ceil(wanted) if wanted <= 2 else math.ceil(PILOT_FRACTION * wanted)
    return StageDecision(max(1, min(periods, fit)), "acquire")


def next_stage(acquired: float, predicted_std: float, target_std: float, period: float,
               time_left: float) -> StageDecision:
    """After ``acquired`` seconds of data: stop, or how many periods more.

    ``predicted_std`` is the Fisher-predicted std of the record so far (the bound at the
    current estimate times the pilot's inefficiency), ``target_std`` the std asked for (same
    unit). Stops when the prediction meets the target; otherwise acquires what the 1/T law
    predicts is missing, times MARGIN, whole periods, at least one, at most what fits in
    ``time_left`` [s] (none fits: stop at the time limit).
    """
    if not (math.isfinite(predicted_std) and predicted_std > 0):
        raise ValueError(f"predicted_std must be a positive std, got {predicted_std!r}")
    if predicted_std <= target_std:
        return StageDecision(0, "met")
    fit = math.floor(time_left / period + 1e-9)
    if fit < 1:
        return StageDecision(0, "time limit")
    missing = acquired * ((predicted_std / target_std) ** 2 * MARGIN - 1)
    return StageDecision(max(1, min(math.ceil(missing / period - 1e-9), fit)), "acquire")


def noise_from_lines(fdatas) -> float:
    """Readout noise per sample [rad]: the lock-in residuals of theta2 and theta4 (mean
    variance over every line's fit of the record)."""
    var = [x.noise_var for fd in fdatas for x in fd.phasors[:2]]
    return math.sqrt(float(np.mean(var)))


@lru_cache(maxsize=16)
def _best_relative(params: GripperParams, quantity: str, grip_torque: float, peak: float,
                   rate_hz: float) -> float:
    """min over a grid of the range of (std / |value|) for 1 s of data at REFERENCE_NOISE."""
    best = math.inf
    for k in np.geomspace(1e-3, 1.0, 3):
        for c in np.geomspace(1e-5, 1e-1, 4):
            for omega in np.geomspace(*ADAPTIVE_RANGE, 7):
                try:
                    var = quantity_variance(params, k, c, grip_torque, [omega], [peak], 1.0,
                                            REFERENCE_NOISE, rate_hz, rate_hz, quantity)
                except (ValueError, np.linalg.LinAlgError):
                    continue
                value = k if quantity == "stiffness" else c
                if var > 0:
                    best = min(best, math.sqrt(var) / value)
    return best


def floor_relative_std(params: GripperParams, config: ProtocolConfig, noise_std: float) -> float:
    """The least relative std the target's time limit could give any sample of the range.

    An optimistic bound (so that only the surely unreachable is refused): every second of the
    time limit beyond the grip's least duration counted both as static block and as data of
    one line at the full peak, at the best frequency, for the most favourable sample of a grid
    over k in [1e-3, 1] N/m and c in [1e-5, 0.1] N s/m, at readout noise ``noise_std`` [rad].
    0 for a noise-free device.
    """
    target, grip = config.target, config.grip
    if noise_std <= 0:
        return 0.0
    seconds = target.time_limit - ((grip.ramp_time if grip.theta4_ref is None else 0.0)
                                   + 2 * grip.settle_window)
    if seconds <= 0:
        return math.inf
    torque = grip.grip_torque
    per_second = _best_relative(params, target.quantity, torque,
                                config.excitation.amplitude * abs(torque),
                                config.controller.rate_hz)
    return per_second * (noise_std / REFERENCE_NOISE) / math.sqrt(seconds)
