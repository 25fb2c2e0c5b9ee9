"""Parameters of the MEMS tweezers and of the sample, as frozen dataclasses with units.

Values come from Table 1 of Di Giamberardino et al., Micromachines 2018, 9(1), 15 (the
"paper"); the comb-drive geometry is not given there and uses documented assumptions
(see ``docs/physics.md``). Derived quantities (rest length of the sample,
comb-drive equivalent radius, air damping) are computed, never typed in.

Conventions: SI units, angles in rad; absolute jaw angles are counter-clockwise from the
frame link AD; ``theta2``/``theta4`` are the jaw rotations from the initial configuration.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields

__all__ = [
    "AirDamping",
    "CombDrive",
    "GripperParams",
    "KelvinVoigt",
    "OperatingLimits",
    "Tolerances",
    "CalibrationUncertainty",
    "check_positive",
    "DEFAULT_GRIPPER",
    "DEFAULT_TOLERANCES",
    "SILICON_DENSITY",
]

SILICON_DENSITY = 2329.0  # [kg/m^3], crystalline silicon at 25 degC (known to < 0.01 %)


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
    # K_T [N m/V^2] when it is known better than Eq. 16 predicts it (a self-calibration, or
    # a fabricated device's own value); None: Eq. 16 from the geometry above.
    measured_torque_constant: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.fingers, int) or self.fingers < 1:
            raise ValueError(f"CombDrive.fingers must be a positive integer, got {self.fingers!r}")
        check_positive(
            self, "gap", "finger_width", "inner_radius", "overlap", "thickness", "permittivity"
        )
        if self.measured_torque_constant is not None:
            check_positive(self, "measured_torque_constant")

    @property
    def outer_radius(self) -> float:
        """r_max = r0 + 2 n (g + w) [m] (paper, after Eq. 16)."""
        return self.inner_radius + 2 * self.fingers * (self.gap + self.finger_width)

    @functools.cached_property
    def equivalent_radius(self) -> float:
        """R_hat [m] from the sums over A_k and B_k (paper, Eq. 16); computed once (the
        fields are frozen)."""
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
        """K_T [N m/V^2]: torque magnitude T = K_T v^2 = R_hat n eps0 h v^2 / g (paper, Eq. 16).

        ``measured_torque_constant`` instead, when it is set.
        """
        if self.measured_torque_constant is not None:
            return self.measured_torque_constant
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

    @functools.cached_property
    def rest_length(self) -> float:
        """u_hat [m]: length of BC at theta2 = theta4 = 0 (loop closure, Eqs. 6-10), computed
        once (the fields are frozen).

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


@dataclass(frozen=True)
class Tolerances:
    """Standard uncertainties of the gripper's parameters (GUM type B), with their sources.

    Two kinds (``docs/uncertainty.md``):

    - *Table 1's digits*: a value printed to a last digit is known to half a unit of that
      digit, a rectangular distribution of half-width a, so u = a / sqrt(3) (GUM 4.3.7).
      ``theta_hat`` (1.44, 1.70 rad: a = 0.005 rad), ``frame_length`` (5.47e-4 m: a = 5e-7 m),
      ``jaw_length`` (1.496e-3 m: a = 5e-7 m), ``inertia_digits`` (1.25e-14 kg m^2: a =
      5e-17), ``hinge_stiffness_digits`` (0.30e-6 N m/rad: a = 5e-9), ``damping_digits``
      (1.24e-12 N m s/rad: a = 5e-15). These describe what is known of the paper's device;
      a virtual device built to Table 1 does not deviate by them.
    - *Fabrication and models* (normal, standard uncertainty): a fabricated device differs
      from its drawing by these. DRIE etches a line width to about +-0.1 um (a sidewall bias
      that varies over a wafer), so ``hinge_width`` u = 0.1 um on the CSFH beam's b = 5 um;
      the CSFH's torsional stiffness goes as E h b^3 / (r_b beta), i.e. as the cube of its
      width (2 % in b is 6 % in k2, k4). ``hinge_radius``: the beam radius r_b = 62.5 um
      (its length r_b beta) to 0.1 um (lithography: the mask, not the etch, sets it).
      ``comb_gap``: the fingers' gap g = 3 um widens by the same etch bias, u = 0.1 um,
      into K_T through Eq. 16. ``torque_constant_model``: Eq. 16 leaves out fringe fields,
      relative u = 5 %. ``handle_gap``: the buried oxide z0 = 2 um to 0.05 um, and
      ``damping_model``: the slide-film model against the real flow (Knudsen correction
      alone moves c2 by 6 %), relative u = 5 %; c2 = mu J_p / z0. ``inertia_fabrication``:
      J of a jaw of solid silicon (density :data:`SILICON_DENSITY`) whose mm-size outline is
      etched to 0.1 um on features >= 20 um wide: relative u = 0.1 %; J is the best-known
      quantity of the device, and a self-calibration takes its absolute scale from it.

    Every tolerance must be > 0 (a zero would claim a perfectly known parameter).
    """

    theta_hat: float = 0.005 / math.sqrt(3)  # [rad], each of theta2_hat, theta4_hat
    frame_length: float = 5e-7 / math.sqrt(3)  # [m], d
    jaw_length: float = 5e-7 / math.sqrt(3)  # [m], l
    inertia_digits: float = 5e-17 / math.sqrt(3)  # [kg m^2], I2 = I4
    hinge_stiffness_digits: float = 5e-9 / math.sqrt(3)  # [N m/rad], k2 = k4
    damping_digits: float = 5e-15 / math.sqrt(3)  # [N m s/rad], c2 = c4
    hinge_width: float = 0.1e-6  # [m], CSFH beam width b (DRIE sidewall bias)
    hinge_width_nominal: float = 5e-6  # [m], b (docs/MODEL.md)
    hinge_radius: float = 0.1e-6  # [m], CSFH beam radius r_b
    hinge_radius_nominal: float = 62.5e-6  # [m], r_b (Table 1)
    comb_gap: float = 0.1e-6  # [m], comb finger gap g
    torque_constant_model: float = 0.05  # [-], relative, Eq. 16's fringe-field omission
    handle_gap: float = 0.05e-6  # [m], device-handle gap z0
    handle_gap_nominal: float = 2e-6  # [m], z0 (Table 1)
    damping_model: float = 0.05  # [-], relative, slide-film air damping model
    inertia_fabrication: float = 1e-3  # [-], relative, J from geometry and silicon's density

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"Tolerances.{f.name} must be a finite number > 0 (a standard "
                                 f"uncertainty), got {value!r}")

    @property
    def hinge_stiffness_rel(self) -> float:
        """Relative standard uncertainty of a fabricated k2 = k4 [-] (b^3 / r_b)."""
        return math.hypot(3 * self.hinge_width / self.hinge_width_nominal,
                          self.hinge_radius / self.hinge_radius_nominal)

    @property
    def damping_rel(self) -> float:
        """Relative standard uncertainty of a fabricated c2 = c4 [-] (model, 1 / z0)."""
        return math.hypot(self.damping_model, self.handle_gap / self.handle_gap_nominal)

    def to_dict(self) -> dict:
        """Plain-data view, field by field."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class CalibrationUncertainty:
    """What a self-calibration leaves uncertain (see :mod:`instrument.calibration`).

    ``*_std`` are the calibration's statistical standard uncertainties of k2 = k4
    [N m/rad], c2 = c4 [N m s/rad] and K_T [N m/V^2] at a fixed inertia; ``inertia_std``
    [kg m^2] is the uncertainty of the J that sets their common absolute scale (each of them
    is proportional to J).
    """

    hinge_stiffness_std: float
    damping_std: float
    torque_constant_std: float
    inertia_std: float

    def __post_init__(self) -> None:
        check_positive(self, "hinge_stiffness_std", "damping_std", "torque_constant_std",
                       "inertia_std")


DEFAULT_GRIPPER = GripperParams()
DEFAULT_TOLERANCES = Tolerances()
