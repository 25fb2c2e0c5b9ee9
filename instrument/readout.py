"""The device's readout conventions and what they do to a recorded frequency response.

A device states them (:class:`ReadoutConventions` in its
:class:`~instrument.device.DeviceInfo`; over the line protocol ``SYST:READ?`` from version
1.2): how a recorded torque is applied (``hold``: ``"zero-order"``, held over the interval
that follows its sample), what a recorded angle is (``sampling``: ``"integrating"``, the
mean over the interval that precedes its sample, as a capacitance-to-digital converter
integrates charge; or ``"instantaneous"``, the angle at the sample instant) and the
``latency`` [s] by which a recorded angle is older than its time stamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["ReadoutConventions", "INTEGRATING", "INSTANTANEOUS", "sampled_data_factor",
           "SAMPLINGS"]

SAMPLINGS = ("integrating", "instantaneous")


@dataclass(frozen=True)
class ReadoutConventions:
    """How the device's recorded samples relate to the continuous torque and angles."""

    sampling: Literal["integrating", "instantaneous"] = "integrating"
    hold: Literal["zero-order"] = "zero-order"
    latency: float = 0.0  # [s], age of a recorded angle at its time stamp

    def __post_init__(self) -> None:
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"ReadoutConventions.sampling must be one of {SAMPLINGS}, "
                             f"got {self.sampling!r}")
        if self.hold != "zero-order":
            raise ValueError(f"ReadoutConventions.hold must be 'zero-order', got {self.hold!r}")
        if not (isinstance(self.latency, int | float) and math.isfinite(self.latency)
                and self.latency >= 0):
            raise ValueError(f"ReadoutConventions.latency must be a finite number >= 0 [s], "
                             f"got {self.latency!r}")


INTEGRATING = ReadoutConventions("integrating")
INSTANTANEOUS = ReadoutConventions("instantaneous")


def sampled_data_factor(omega: float, dt: float,
                        readout: ReadoutConventions = INTEGRATING) -> complex:
    """theta_recorded / tau_recorded over the continuous W21 at omega, for a sample time dt.

    A zero-order hold applies a recorded torque over the interval that follows its sample:
    the torque's fundamental lags by dt/2 and shrinks by sinc(omega dt/2). An integrating
    readout's angle is the mean over the interval that precedes its sample: the same lag
    and factor again; an instantaneous one adds nothing. A latency L adds e^{-i omega L}. So
    the recorded ratio is W21(i omega) sinc^2(x) e^{-2ix} (integrating) or
    W21(i omega) sinc(x) e^{-ix} (instantaneous), x = omega dt / 2, times e^{-i omega L};
    H = theta4/theta2 is unaffected (both angles are read alike).
    """
    x = 0.5 * omega * dt
    sinc = math.sin(x) / x if x != 0 else 1.0
    hold = sinc * np.exp(-1j * x)  # zero-order hold of the torque
    sample = hold if readout.sampling == "integrating" else 1.0
    return complex(hold * sample * np.exp(-1j * omega * readout.latency))
