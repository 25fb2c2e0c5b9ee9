"""The device's readout conventions and what they do to a recorded frequency response."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["sampled_data_factor"]


def sampled_data_factor(omega: float, dt: float) -> complex:
    """theta_recorded / tau_recorded over the continuous W21 at omega, for a sample time dt.

    The device holds a recorded torque over the interval that follows its sample (zero-order
    hold: the torque's fundamental lags by dt/2 and shrinks by sinc(omega dt/2)), and a
    recorded angle is the mean over the interval that precedes its sample (an integrating
    capacitance-to-digital converter: the same lag and factor again). So the recorded ratio
    is W21(i omega) sinc^2(omega dt / 2) e^{-i omega dt}; H = theta4/theta2 is unaffected.
    """
    x = 0.5 * omega * dt
    sinc = math.sin(x) / x if x != 0 else 1.0
    return complex(sinc * sinc * np.exp(-2j * x))
