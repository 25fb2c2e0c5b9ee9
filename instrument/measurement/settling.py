"""When the jaws have settled: the grip, the relaxation, and each excitation's transient.

Settling is detected, not a fixed wait: the grip is settled when theta4 stays within a band
of its target and its drift is below it over a window; an excitation has settled when two
consecutive one-period estimates of theta4/theta2 agree to within their noise. Since noise
cannot tell a slow creep from a settled state within a few periods, every wait also lasts at
least ``SETTLE_TIME_CONSTANTS`` of the linearized plant's slowest time constant. Within that
least wait the one-period estimates decide nothing: they are shown (emitted) at most one per
``SHOW_INTERVAL`` of device time, and the two the first comparison needs always.
"""

from __future__ import annotations

import math

import numpy as np

from .. import analysis
from ..config import ProtocolConfig
from ..device import SampleBlock
from ..events import FrequencyEstimate
from ..linearization import state_matrices
from ..params import GripperParams, KelvinVoigt
from .recorder import BlockReader

__all__ = [
    "SETTLE_RTOL",
    "SETTLE_TIME_CONSTANTS",
    "SHOW_INTERVAL",
    "SLOW_C",
    "slowest_time_constant",
    "settle_grip",
    "settle_excitation",
]

# Convergence test of the excitation transient: two consecutive one-period estimates of
# theta4/theta2 must agree to this relative tolerance, or to 4 of their noise stds.
SETTLE_RTOL = 2e-5
# Noise cannot tell a slow creep from a settled grip within a few periods, so every wait also
# lasts at least this many of the linearized plant's slowest time constants (e^-10 ~ 5e-5),
# evaluated at the damping estimate so far, or at SLOW_C before there is one.
SETTLE_TIME_CONSTANTS = 10.0
SLOW_C = 0.1  # [N s/m], the most viscous sample of the specified range (MODEL.md)
# Within the least wait a one-period estimate is only shown: at most one per this much device
# time (a display's pace; at 300 rad/s a period lasts 21 ms), the first period's always; from
# period least - 1 on (the first comparison's two) every one is analysed and shown.
SHOW_INTERVAL = 0.5  # [s]


def slowest_time_constant(params: GripperParams, op, k: float, c: float) -> float:
    """The open-loop plant's slowest time constant [s] at the grip point (linearized model).

    A static k at or below zero (a fluid's relaxed grip holds no force) counts as no sample
    spring: the hinges alone, with the dashpot c.
    """
    if not (math.isfinite(k) and math.isfinite(c) and c >= 0):
        return 0.0
    k = max(k, 0.0)
    a, _, _, _ = state_matrices(params, KelvinVoigt(k, c), op)
    rates = -np.real(np.linalg.eigvals(a))
    rates = rates[rates > 0]
    return float(1.0 / np.min(rates)) if len(rates) else 0.0


def settle_grip(reader: BlockReader, target: float | None, config: ProtocolConfig) -> SampleBlock:
    """Read until theta4 settles (around ``target``, or anywhere if None); return the window."""
    grip = config.grip
    window_n = max(2, int(round(grip.settle_window * reader.rate_hz)))
    waited = 0.0
    while True:
        win = reader.read(window_n)
        waited += grip.settle_window
        half = len(win) // 2
        m1 = float(np.mean(win.theta4[:half]))
        m2 = float(np.mean(win.theta4[half:]))
        near = target is None or abs(m2 - target) <= grip.settle_tolerance
        if near and abs(m2 - m1) <= grip.settle_tolerance:
            return win
        if waited > grip.timeout:
            where = f"{m2:.3e} rad" + ("" if target is None else f" for a target of {target:.3e}")
            raise RuntimeError(
                f"the grip did not settle within {grip.timeout:g} s (theta4 at {where}); "
                "check the regulator gains or the grip target"
            )


def settle_excitation(reader: BlockReader, params: GripperParams, op, omega: float,
                      k_static: float, config: ProtocolConfig, index: int,
                      least: int = 0) -> int:
    """Wait whole periods until the one-period estimates of theta4/theta2 converge.

    At least ``settle_periods`` and ``least`` periods, at most ``max_settle_periods``;
    returns the number of periods waited. The one-period estimates are emitted (not
    converged): every one from period ``least - 1`` on (the test compares period p with p - 1
    from p = ``least``), and before it one per ``SHOW_INTERVAL`` of device time, which decide
    nothing and are not analysed otherwise.
    """
    ex = config.excitation
    period_n = 2 * math.pi / omega * reader.rate_hz
    least = min(max(ex.settle_periods, least), ex.max_settle_periods)
    prev = None
    shown = -math.inf  # [s] device time at the end of the last period shown
    for p in range(1, ex.max_settle_periods + 1):
        block = reader.read(int(math.ceil(period_n)) + 1)  # one whole period at least
        end = float(block.t[-1]) if len(block) else math.inf
        if p < least - 1 and end - shown < SHOW_INTERVAL:
            continue  # within the least wait and shown recently: nothing to decide or show
        shown = end
        fres = analysis.analyse_frequency(params, op, block, omega, ex.mode, k_static,
                                          settle_periods=p, balance=False,
                                          inversions=False).result
        reader.emit(FrequencyEstimate(index, fres, converged=False))
        h = fres.theta4_over_theta2
        cur = h.magnitude * np.exp(1j * h.phase)
        if prev is not None and p >= least:
            tol = max(SETTLE_RTOL * abs(cur), 4 * math.hypot(h.magnitude_std,
                                                             h.magnitude * h.phase_std))
            if abs(cur - prev) <= tol:
                return p
        prev = cur
    return ex.max_settle_periods
