"""Parameters of the MEMS tweezers and of the sample, as frozen dataclasses with units.

Values come from Table 1 of Di Giamberardino et al., Micromachines 2018, 9(1), 15 (the
"paper"); the comb-drive geometry is not given there and uses documented assumptions
(see ``docs/physics.md``). Derived quantities (rest length of the sample,
comb-drive equivalent radius, air damping) are computed, never typed in.

Conventions: SI units, angles in rad; absolute jaw angles are counter-clockwise from the
frame link AD; ``theta2``/``theta4`` are the jaw rotations from the initial configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

__all__ = [
    "AirDamping",
    "CombDrive",
    "GripperParams",
    "KelvinVoigt",
    "OperatingLimits",
    "check_positive",
    "DEFAULT_GRIPPER",
]


def check_positive(obj: object, *names: str, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` naming the first field of ``obj`` that is not a finite positive number."""
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"{type(obj).__name__}.{name} must be a finite number, got {value!r}")
        if value < 0 or (value == 0 and not allow_zero):
            bound = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"{type(obj).__name__}.{name} must be {bound}, got {value!r}")


@dataclass(frozen=True)
class AirDamping:
    """Slide-film air damping of a rotating jaw (paper, Section 3).

    ``c = mu_e * J_p / z0`` with the Knudsen-corrected viscosity ``mu_e = mu / (1 + 2 Kn)``.
    """

    viscosity: float = 18.6e-6  # mu [Pa s], air at 25 degC (Table 1)
    mean_free_path: float = 0.07e-6  # lambda [m], air at 1e5 Pa (Section 3)
    critical_dimension: float = 2e-6  # d_c [m], gap between the conjugate surfaces
    polar_moment: float = 1.34e-13  # J_p [m^4] (Table 1)
    gap: float = 2e-6  # z0 [m], device-handle gap (Table 1)
    knudsen_correction: bool = True  # apply mu_e = mu/(1+2Kn); False gives Table 1's c2

    def __post_init__(self) -> None:
        check_positive(self, "viscosity", "critical_dimension", "polar_moment", "gap")
        check_positive(self, "mean_free_path", allow_zero=True)

    @property
    def knudsen_number(self) -> float:
        """Kn = lambda / d_c [-]."""
        return self.mean_free_path / self.critical_dimension

    @property
    def effective_viscosity(self) -> float:
        """mu_e [Pa s] (paper, Section 3: mu_e = mu / (1 + 2 Kn))."""
        if not self.knudsen_correction:
            return self.viscosity
        return self.viscosity / (1.0 + 2.0 * self.knudsen_number)

    @property
    def coefficient(self) -> float:
        """Rotational damping c_{2,4} = mu_e J_p / z0 [N m s/rad] (paper, Section 3)."""
        return self.effective_viscosity * self.polar_moment / self.gap


@dataclass(frozen=True)
class CombDrive:
    """Rotary comb drive (paper, Section 4 and Fig. 6).

    The paper gives the formulas but not the finger geometry; these defaults are assumptions
    that give sensible voltages (about 24 V for 2 nN m) and are kept configurable.
    """

    fingers: int = 40  # n [-]
    gap: float = 3e-6  # g [m], finger gap
    finger_width: float = 5e-6  # w [m]
    inner_radius: float = 400e-6  # r0 [m]
    overlap: float = 0.2  # chi [rad], finger overlap angle at rest
    thickness: float = 40e-6  # h [m], device layer thickness
    permittivity: float = 8.854e-12  # eps0 [F/m]

    def __post_init__(self) -> None:
        if not isinstance(self.fingers, int) or self.fingers < 1:
            raise ValueError(f"CombDrive.fingers must be a positive integer, got {self.fingers!r}")
        check_positive(
            self, "gap", "finger_width", "inner_radius", "overlap", "thickness", "permittivity"
        )

    @property
    def outer_radius(self) -> float:
        """r_max = r0 + 2 n (g + w) [m] (paper, after Eq. 16)."""
        return self.inner_radius + 2 * self.fingers * (self.gap + self.finger_width)

    @property
    def equivalent_radius(self) -> float:
        """R_hat [m] from the sums over A_k and B_k (paper, Eq. 16)."""
        n, g, w, r0 = self.fingers, self.gap, self.finger_width, self.inner_radius
        total = 0.0
        for k in range(1, n):
            a_k = (r0 + 2 * k * (w + g)) / (r0 + 2 * k * (w + g) - g)  # A_k
            total += 1.0 / math.log(a_k)
        for k in range(n):
            b_k = (r0 + (2 * k + 1) * (w + g)) / (r0 + 2 * k * (w + g) + w)  # B_k
            total += 1.0 / math.log(b_k)
        return g / (2 * n) * total  # Eq. 16

    @property
    def torque_constant(self) -> float:
        """K_T [N m/V^2]: torque magnitude T = K_T v^2 = R_hat n eps0 h v^2 / g (paper, Eq. 16)."""
        return self.equivalent_radius * self.fingers * self.permittivity * self.thickness / self.gap

    @property
    def capacitance_slope(self) -> float:
        """dC/dtheta magnitude [F/rad]: C = 2 eps0 h R_hat n (chi -/+ theta) / g (paper, Eq. 16)."""
        return 2 * self.permittivity * self.thickness * self.equivalent_radius * self.fingers / self.gap

    @property
    def rest_capacitance(self) -> float:
        """C at zero rotation [F]."""
        return self.capacitance_slope * self.overlap


@dataclass(frozen=True)
class OperatingLimits:
    """Safety interlocks of the instrument, with their defaults."""

    max_voltage: float = 120.0  # [V], high-voltage driver limit (torque ~ 4.8e-8 N m)
    max_jaw_angle: float = 0.05  # [rad], |theta2|, |theta4| beyond this trips
    max_compression_strain: float = 0.30  # [-], -u/u_hat beyond this trips
    saturation_timeout: float = 2.0  # [s], regulator saturated this long trips

    def __post_init__(self) -> None:
        check_positive(
            self, "max_voltage", "max_jaw_angle", "max_compression_strain", "saturation_timeout"
        )


@dataclass(frozen=True)
class GripperParams:
    """The microgripper of the paper (Table 1): two jaws on CSFH hinges and the frame link AD.

    Jaw 2 (AB) pivots at A = 0, jaw 4 (DC) at D = d; both have length ``l``. Jaw 2 and jaw 4
    share inertia, hinge stiffness and air damping (I2 = I4, k2 = k4, c2 = c4 in Table 1).
    """

    theta2_hat: float = 1.44  # [rad], initial absolute angle of jaw 2 (Table 1)
    theta4_hat: float = 1.70  # [rad], initial absolute angle of jaw 4 (Table 1)
    frame_length: float = 5.47e-4  # d [m], AD (Table 1)
    jaw_length: float = 1.496e-3  # l [m], AB = DC (Table 1)
    inertia: float = 1.25e-14  # I2 = I4 [kg m^2] (Table 1)
    hinge_stiffness: float = 0.30e-6  # k2 = k4 [N m/rad], CSFH (Table 1)
    # c2 = c4 [N m s/rad]: Table 1's 1.24e-12 (mu J_p / z0 rounded, the paper takes mu_e ~ mu).
    # None derives it from the air-damping model instead (mu_e J_p / z0 with Knudsen: 1.165e-12).
    damping: float | None = 1.24e-12
    air: AirDamping = field(default_factory=AirDamping)
    comb: CombDrive = field(default_factory=CombDrive)
    limits: OperatingLimits = field(default_factory=OperatingLimits)

    def __post_init__(self) -> None:
        check_positive(
            self, "theta2_hat", "theta4_hat", "frame_length", "jaw_length", "inertia",
            "hinge_stiffness",
        )
        if self.damping is not None:
            check_positive(self, "damping", allow_zero=True)
        if self.rest_length <= 0:
            raise ValueError("GripperParams geometry closes the jaws: the rest length u_hat is not > 0")

    @property
    def hinge_damping(self) -> float:
        """c2 = c4 [N m s/rad], air damping of each jaw (Table 1, or the air model if unset)."""
        return self.air.coefficient if self.damping is None else self.damping

    @property
    def rest_length(self) -> float:
        """u_hat [m]: length of BC at theta2 = theta4 = 0 (loop closure, Eqs. 6-10).

        The code takes the sample as unstressed in the initial configuration (159.135 um with
        Table 1's angles); Table 1's rounded 150 um and d - 2 l cos(theta2_hat) are not used.
        """
        l, d = self.jaw_length, self.frame_length
        re = d - l * math.cos(self.theta2_hat) + l * math.cos(self.theta4_hat)
        im = -l * math.sin(self.theta2_hat) + l * math.sin(self.theta4_hat)
        return math.hypot(re, im)

    @property
    def tip_stiffness(self) -> float:
        """k4 / l^2 [N/m]: a jaw's own translational stiffness at its tip."""
        return self.hinge_stiffness / self.jaw_length**2

    def to_dict(self) -> dict:
        """Plain-data view (nested dataclasses as dicts), with the derived values."""
        out: dict = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = (
                {g.name: getattr(value, g.name) for g in fields(value)}
                if hasattr(value, "__dataclass_fields__")
                else value
            )
        out["derived"] = {
            "rest_length": self.rest_length,
            "hinge_damping": self.hinge_damping,
            "tip_stiffness": self.tip_stiffness,
            "comb_equivalent_radius": self.comb.equivalent_radius,
            "comb_torque_constant": self.comb.torque_constant,
            "comb_capacitance_slope": self.comb.capacitance_slope,
        }
        return out


@dataclass(frozen=True)
class KelvinVoigt:
    """The sample: a spring k in parallel with a dashpot c along BC (paper, Section 3).

    The force along BC is F = k u + c du/dt, tension positive.
    """

    k: float  # [N/m]
    c: float  # [N s/m]

    def __post_init__(self) -> None:
        check_positive(self, "k", "c", allow_zero=True)


DEFAULT_GRIPPER = GripperParams()
