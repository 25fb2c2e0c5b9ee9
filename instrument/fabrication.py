"""A fabricated virtual device: a gripper whose true parameters differ from its drawing.

A real device is not its drawing: DRIE etches its hinges a little narrower or wider, the
buried oxide is a little thicker or thinner, the comb's fingers stand a little further
apart. :func:`fabricate` draws such a device from the standard uncertainties of
:class:`~instrument.params.Tolerances` (fabrication and model parts, normal distributions;
with ``digits=True`` also Table 1's rounding, rectangular), from a device seed: the same
seed gives the same device. The etch bias is taken common to both jaws of a die (one
sidewall bias per die; within-die mismatch is smaller and the model carries k2 = k4).

The simulator runs the true parameters; the host knows only the nominal ones or the last
calibration (:class:`HostView`, a gripper whose ``info`` says what the host knows), as with
a real device. :func:`fabricated_gripper` builds both.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .device import DeviceInfo, Drive, RegulatorSettings, SampleBlock
from .params import DEFAULT_GRIPPER, DEFAULT_TOLERANCES, GripperParams, Tolerances

__all__ = ["Fabricated", "fabricate", "HostView"]


@dataclass(frozen=True)
class Fabricated:
    """A drawn device: its ``true`` parameters, the ``nominal`` drawing, and what was drawn.

    ``deviations`` maps each drawn cause to its value (relative causes as fractions, the
    others in m or in the parameter's unit).
    """

    seed: int
    nominal: GripperParams
    true: GripperParams
    deviations: dict

    def relative_error(self, name: str) -> float:
        """(true - nominal) / nominal of ``hinge_stiffness``, ``damping``, ``inertia`` or
        ``torque_constant``."""
        get = {
            "hinge_stiffness": lambda p: p.hinge_stiffness,
            "damping": lambda p: p.hinge_damping,
            "inertia": lambda p: p.inertia,
            "torque_constant": lambda p: p.comb.torque_constant,
        }[name]
        return get(self.true) / get(self.nominal) - 1.0


def fabricate(seed: int, nominal: GripperParams = DEFAULT_GRIPPER,
              tolerances: Tolerances = DEFAULT_TOLERANCES, *, digits: bool = False) -> Fabricated:
    """Draw a fabricated device from ``tolerances`` with the generator seeded by ``seed``.

    Parameters
    ----------
    seed : int
        The device seed (>= 0).
    nominal : GripperParams
        The drawing.
    tolerances : Tolerances
        Standard uncertainties of the causes.
    digits : bool
        Also draw Table 1's rounding (a virtual device built to Table 1 has none).
    """
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"device seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    t = tolerances
    dev = {
        "hinge_width": float(rng.normal(0.0, t.hinge_width)),  # [m]
        "hinge_radius": float(rng.normal(0.0, t.hinge_radius)),  # [m]
        "handle_gap": float(rng.normal(0.0, t.handle_gap)),  # [m]
        "damping_model": float(rng.normal(0.0, t.damping_model)),  # [-]
        "comb_gap": float(rng.normal(0.0, t.comb_gap)),  # [m]
        "torque_constant_model": float(rng.normal(0.0, t.torque_constant_model)),  # [-]
        "inertia_fabrication": float(rng.normal(0.0, t.inertia_fabrication)),  # [-]
    }
    p = nominal
    if digits:  # rectangular within half a unit of the last digit: half-width sqrt(3) u
        half = math.sqrt(3.0)
        for name, u in (("theta2_hat", t.theta_hat), ("theta4_hat", t.theta_hat),
                        ("frame_length", t.frame_length), ("jaw_length", t.jaw_length),
                        ("inertia", t.inertia_digits), ("hinge_stiffness", t.hinge_stiffness_digits)):
            dev[name] = float(rng.uniform(-half * u, half * u))
            p = dataclasses.replace(p, **{name: getattr(p, name) + dev[name]})
        dev["damping"] = float(rng.uniform(-half * t.damping_digits, half * t.damping_digits))
        p = dataclasses.replace(p, damping=p.hinge_damping + dev["damping"])
    b, r, z0 = t.hinge_width_nominal, t.hinge_radius_nominal, t.handle_gap_nominal
    k_h = p.hinge_stiffness * ((b + dev["hinge_width"]) / b) ** 3 * r / (r + dev["hinge_radius"])
    c_h = p.hinge_damping * z0 / (z0 + dev["handle_gap"]) * (1 + dev["damping_model"])
    comb = dataclasses.replace(p.comb, measured_torque_constant=None)
    etched = dataclasses.replace(comb, gap=comb.gap + dev["comb_gap"])
    kt = etched.torque_constant * (1 + dev["torque_constant_model"])  # Eq. 16, then its model error
    true = dataclasses.replace(
        p, hinge_stiffness=k_h, damping=c_h, inertia=p.inertia * (1 + dev["inertia_fabrication"]),
        comb=dataclasses.replace(p.comb, measured_torque_constant=kt))
    return Fabricated(int(seed), nominal, true, dev)


class HostView:
    """A gripper as the host knows it: every call goes to ``gripper``, ``info`` is ``info``.

    The simulator of a fabricated device runs its true parameters; the pipeline must see
    only the nominal ones or the last calibration's, as on a real device. ``torque_scale``
    g = K_T,calibrated / K_T,firmware corrects a device whose firmware still holds another
    torque constant than the calibration found: the host's torque is g times the recorded
    one (tau2 of every block), and a torque drive asks the device for tau / g.
    """

    def __init__(self, gripper, info: DeviceInfo, torque_scale: float = 1.0):
        if not (math.isfinite(torque_scale) and torque_scale > 0):
            raise ValueError(f"torque_scale must be a positive number, got {torque_scale!r}")
        self._gripper = gripper
        self._info = info
        self._scale = float(torque_scale)

    @property
    def info(self) -> DeviceInfo:
        return self._info

    @property
    def device(self):
        """The gripper behind the view (a simulator's truth, for tests and the viewer)."""
        return self._gripper

    def configure(self, regulator: RegulatorSettings) -> None:
        self._gripper.configure(regulator)

    def drive(self, command: Drive) -> float:
        if command.mode == "torque" and self._scale != 1.0:
            command = dataclasses.replace(command, offset=command.offset / self._scale,
                                          amplitude=command.amplitude / self._scale)
        return self._gripper.drive(command)

    def read(self, n: int) -> SampleBlock:
        block = self._gripper.read(n)
        if self._scale != 1.0:
            block = dataclasses.replace(block, tau2=block.tau2 * self._scale)
        return block

    def stop(self) -> None:
        self._gripper.stop()

    def reset(self) -> None:
        self._gripper.reset()

    def close(self) -> None:
        self._gripper.close()

    def __getattr__(self, name: str):  # simulator extras (sample, state, voltages, tripped)
        return getattr(self._gripper, name)
