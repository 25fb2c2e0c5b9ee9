"""The one gripper protocol that the measurement pipeline drives.

A gripper is the device side of the instrument: the two comb drives with their
high-voltage drivers, the capacitive readout of both jaw angles, and a real-time loop at
``rate_hz`` that runs the regulator (PID on theta4), holds jaw 2's position (PID on theta2)
or plays a torque waveform. The host
never computes a control update: it sends :class:`Drive` commands and reads time-stamped
:class:`SampleBlock` s. :class:`~instrument.simulator.SimulatedGripper` and
:class:`~instrument.hardware.backend.HardwareGripper` implement this protocol with the
same names; the pipeline cannot tell them apart (in the spirit of bluesky's ``Readable`` /
``Movable`` / ``Stoppable``).

Time ``t`` is the device's own sample clock [s] since it was opened; sample ``n`` is at
``t = n / rate_hz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from .params import DEFAULT_TOLERANCES, CalibrationUncertainty, GripperParams, Tolerances
from .readout import INTEGRATING, ReadoutConventions

__all__ = [
    "Drive",
    "DRIVE_MODES",
    "RegulatorSettings",
    "SampleBlock",
    "DeviceInfo",
    "Gripper",
    "DeviceError",
    "InterlockTripped",
    "TRACE_FIELDS",
    "MAX_DRIVE_LINES",
]

TRACE_FIELDS = ("t", "theta2", "theta4", "tau2", "v2", "v4")
DRIVE_MODES = ("off", "torque", "regulate", "position")
MAX_DRIVE_LINES = 16  # multisine lines a drive command may carry


class DeviceError(RuntimeError):
    """The device or the link to it failed (timeout, lost connection, corrupt data)."""


class InterlockTripped(DeviceError):
    """A safety interlock stopped the drive; ``reason`` says which and why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class RegulatorSettings:
    """Gains of the device's discrete PIDs: on theta4 (error = theta4_ref - theta4) for the
    ``regulate`` drive, on theta2 (error = theta2_ref - theta2) for the ``position`` drive.

    The output is tau2 [N m], one-sided (<= 0) and limited by the voltage limit, with
    anti-windup (conditional integration) on the integrator; both PIDs share the
    derivative filter's cutoff.

    The position gains hold jaw 2's own angle. Its plant tau2 -> theta2 has a static gain
    between 1/k2 = 3.3e6 rad/(N m) (no sample, or a fluid at rest) and 1.8e6 rad/(N m) (a
    1 N/m sample; jaw 4 follows) and the lightly damped mode of the jaws near 5e3 rad/s;
    integral action alone with ``position_ki = 2e-5`` has a gain margin of at least 3.5 over
    Kelvin-Voigt samples of k in [0, 1] N/m at the 10 kHz loop (its computation delay
    included), with a gain crossover of 35 to 65 rad/s. A Maxwell body or a springpot
    looks like no sample at low frequency and like a spring of at most its arms' stiffness
    at high frequency, inside the same range. A proportional term would have to stay below
    about k2 / (Q GM) = 2e-9 N m/rad (the mode's Q is about 50) and is not used.
    """

    ki: float = 2e-5  # [N m/(rad s)]
    kp: float = 0.0  # [N m/rad]
    kd: float = 0.0  # [N m s/rad]
    derivative_cutoff_hz: float = 100.0  # first-order filter on the derivative term
    position_ki: float = 2e-5  # [N m/(rad s)], PID on theta2
    position_kp: float = 0.0  # [N m/rad]
    position_kd: float = 0.0  # [N m s/rad]


@dataclass(frozen=True)
class Drive:
    """What the device's real-time loop does from the next sample on.

    mode ``"off"``: both voltages zero.
    mode ``"torque"``: open loop, tau2(t) = offset + amplitude sin(omega (t - t0)) [N m].
    mode ``"regulate"``: PID on theta4 with theta4_ref(t) = offset + amplitude sin(omega (t - t0))
    [rad]; the integrator starts from the torque being applied (bumpless transfer).
    mode ``"position"``: PID on theta2 (jaw 2's own angle, the position gains of
    :class:`RegulatorSettings`) with theta2_ref(t) = offset + amplitude sin(omega (t - t0))
    [rad], bumpless likewise, with the same one-sided torque, voltage limit and saturation
    interlock. The drive for a sample without an equilibrium stiffness (a fluid, a
    springpot): under a constant torque such a sample flows, under a held position its
    force relaxes.
    ``lines``: a multisine added to the target, ``((omega_l [rad/s], amplitude_l, phase_l
    [rad]), ...)``, each line ``amplitude_l sin(omega_l (t - t0) + phase_l)`` (in the mode's
    unit; :mod:`instrument.excitation` designs them), on top of the single sine (usually
    zero then); at most :data:`MAX_DRIVE_LINES`.
    ``ramp``: seconds over which the offset moves linearly from its current value to the new
    one (0: a step). ``t0`` is the device time at which the command takes effect (returned by
    :meth:`Gripper.drive`).
    """

    mode: Literal["off", "torque", "regulate", "position"]
    offset: float = 0.0
    amplitude: float = 0.0
    omega: float = 0.0  # [rad/s]
    ramp: float = 0.0  # [s]
    lines: tuple[tuple[float, float, float], ...] = ()  # multisine (omega, amplitude, phase)


@dataclass(frozen=True)
class SampleBlock:
    """Consecutive samples of the device's loop; every array has the same length.

    ``theta2``, ``theta4``: measured jaw rotations [rad] (capacitive readout);
    ``tau2``: torque applied on jaw 2 [N m] (from the actual drive voltage); ``v2``, ``v4``:
    drive voltages [V]. ``trip`` is the interlock reason if the device tripped during this
    block (the block ends at the trip; the device then holds both voltages at zero).
    """

    t: np.ndarray
    theta2: np.ndarray
    theta4: np.ndarray
    tau2: np.ndarray
    v2: np.ndarray
    v4: np.ndarray
    trip: str | None = None

    def __len__(self) -> int:
        return len(self.t)

    def as_dict(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in TRACE_FIELDS}

    @staticmethod
    def concatenate(blocks: list[SampleBlock]) -> SampleBlock:
        if not blocks:
            empty = np.empty(0)
            return SampleBlock(empty, empty, empty, empty, empty, empty)
        trips = [b.trip for b in blocks if b.trip]
        return SampleBlock(
            *(np.concatenate([getattr(b, n) for b in blocks]) for n in TRACE_FIELDS),
            trip=trips[0] if trips else None,
        )


@dataclass(frozen=True)
class DeviceInfo:
    """Identity of a gripper backend and what the host knows of it.

    ``params`` are the gripper's parameters as the host knows them (the nominal drawing or
    the last self-calibration: never a fabricated device's truth); ``tolerances`` their
    standard uncertainties when nominal, ``calibration`` those of the calibration in use
    (None: not calibrated); ``readout`` the conventions of the recorded samples;
    ``calibration_id`` the stored calibration the params come from ("" if none).
    """

    backend: str  # "simulated" or "hardware"
    model: str  # e.g. "MEMS tweezers (simulated)"
    rate_hz: float  # real-time loop rate [Hz]
    params: GripperParams = field(default_factory=GripperParams)
    firmware: str = ""
    readout: ReadoutConventions = INTEGRATING
    tolerances: Tolerances = DEFAULT_TOLERANCES
    calibration: CalibrationUncertainty | None = None
    calibration_id: str = ""


@runtime_checkable
class Gripper(Protocol):
    """What the pipeline needs from a gripper backend."""

    @property
    def info(self) -> DeviceInfo: ...

    def configure(self, regulator: RegulatorSettings) -> None:
        """Load regulator gains (takes effect at the next ``regulate`` drive)."""

    def drive(self, command: Drive) -> float:
        """Apply a drive command from the next sample on; return its device time t0 [s].

        Raises :class:`InterlockTripped` while the device is tripped (until :meth:`reset`).
        """

    def read(self, n: int) -> SampleBlock:
        """Return the next ``n`` samples (blocks until they exist on a real-time device)."""

    def stop(self) -> None:
        """Emergency stop: both voltages to zero at once. Always works, never raises."""

    def reset(self) -> None:
        """Clear a trip and the device errors; voltages stay at zero."""

    def close(self) -> None:
        """Stop and release the device."""
