"""What the measurement plans: the adaptive frequencies and the planned device time.

:func:`choose_frequencies` places the excitation where theta4/theta2 carries the most
information on c; :func:`plan_duration` is the device time the sequence expects (for
progress, and for the bounds a server puts on a request).
"""

from __future__ import annotations

import math

import numpy as np

from ..config import ProtocolConfig
from ..linearization import frequency_response_map
from ..params import GripperParams

__all__ = [
    "PROBE_FREQUENCIES",
    "PROBE_PERIODS",
    "ADAPTIVE_RANGE",
    "PLANNED_FREQUENCIES",
    "choose_frequencies",
    "plan_duration",
    "excitation_duration",
    "MULTISINE_PROBE",
    "MULTISINE_PROBE_PERIODS",
    "multisine_duration",
]

PROBE_FREQUENCIES = (3.0, 30.0, 300.0)  # [rad/s], coarse sweep of the adaptive protocol
PROBE_PERIODS = 4  # periods acquired per probe frequency
ADAPTIVE_RANGE = (1.0, 600.0)  # [rad/s]: >= 1 to bound the time; well below the 4898 rad/s mode
PLANNED_FREQUENCIES = (5.0, 10.0, 20.0, 40.0)  # [rad/s], a middle guess for the first plan
MULTISINE_PROBE = (6.0, 30.0, 300.0)  # [rad/s], the adaptive multisine's probe lines
MULTISINE_PROBE_PERIODS = 1  # fundamental periods of the multisine probe


def choose_frequencies(params: GripperParams, op, k: float, c: float) -> tuple[float, ...]:
    """Four frequencies [rad/s] where theta4/theta2 carries the most information on c.

    The direct estimator's information on c per second of acquisition at omega is, for white
    readout noise, proportional to |dH/dc|^2 |W11|^2 / (1 + |H|^2) (the variance of the ratio
    H = theta4/theta2 of two lock-in phasors, theta2's amplitude being |W11| eps). It is
    evaluated on a log grid at the static k and a rough c (from the probe sweep), and the
    frequencies are the best one times 2^-1.5, 2^-0.5, 2^0.5, 2^1.5, kept in ADAPTIVE_RANGE.
    """
    lo, hi = ADAPTIVE_RANGE
    grid = np.geomspace(lo, hi, 41)
    c = min(max(c, 1e-6), 1.0)
    rel = 1e-4
    w21, h = frequency_response_map(params, k, c, grid, op.theta2, op.theta4)
    _, hp = frequency_response_map(params, k, c * (1 + rel), grid, op.theta2, op.theta4)
    _, hm = frequency_response_map(params, k, c * (1 - rel), grid, op.theta2, op.theta4)
    dh = (hp - hm) / (2 * rel * c)
    score = np.abs(dh) ** 2 * np.abs(w21 / h) ** 2 / (1 + np.abs(h) ** 2)
    best = float(grid[int(np.argmax(score))])
    best = min(max(best, lo * 2**1.5), hi / 2**1.5)
    return tuple(float(f"{best * 2**e:.3g}") for e in (-1.5, -0.5, 0.5, 1.5))


def excitation_duration(config: ProtocolConfig, frequencies, periods: int | None = None) -> float:
    """Planned device time [s] of the excitation at ``frequencies`` (least settling included)."""
    ex = config.excitation
    periods = ex.periods if periods is None else periods
    return sum((ex.settle_periods + periods) * 2 * math.pi / w for w in frequencies)


def multisine_duration(config: ProtocolConfig, frequencies, periods: int | None = None) -> float:
    """Planned device time [s] of a multisine on ``frequencies`` (one period of settling).

    ``periods`` (default ``excitation.periods``) counts periods of the lines' fundamental.
    """
    from ..excitation import common_fundamental

    periods = config.excitation.periods if periods is None else periods
    fundamental, _ = common_fundamental(frequencies)
    return (1 + periods) * 2 * math.pi / fundamental


def plan_duration(config: ProtocolConfig, frequencies=None) -> float:
    """Planned device time of the whole measurement [s] (for progress; settling may add).

    Without ``frequencies`` (adaptive protocol) the probes and four frequencies at the
    default ones' durations are planned. With a target, its time limit (the most it takes).
    """
    if config.target is not None:  # acquires until the target, at most until its time limit
        return config.target.time_limit
    grip = config.grip
    t = (grip.ramp_time if grip.theta4_ref is None else 0.0) + 2 * grip.settle_window
    t += config.static_time
    if config.excitation.waveform == "multisine":
        if frequencies is None:
            t += multisine_duration(config, MULTISINE_PROBE, MULTISINE_PROBE_PERIODS)
            frequencies = PLANNED_FREQUENCIES
        return t + multisine_duration(config, frequencies)
    if frequencies is None:
        frequencies = PLANNED_FREQUENCIES  # re-planned once the probes have chosen
        t += excitation_duration(config, PROBE_FREQUENCIES, PROBE_PERIODS)
    return t + excitation_duration(config, frequencies)
