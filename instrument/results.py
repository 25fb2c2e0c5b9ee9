"""The result contract: the one definition of what a measurement returns.

Every other form of the result is derived from these frozen dataclasses: the REST API's
response models (:mod:`server.schemas.responses` builds them from the fields here), the
headless client (:mod:`server.client` parses JSON back into these same classes with
:func:`from_dict`), the exports, the terminal and the page (whose field list a test checks
against the schema). A new quantity is added here once.

Conventions
-----------
- An :class:`Estimate` knows its ``quantity`` (``"stiffness"`` or ``"damping"``); its
  ``unit`` follows from it (:data:`UNITS`). Nobody guesses k from c by a unit string.
- A value that cannot be resolved is ``nan`` with ``std = inf`` here; JSON has neither, so
  the API writes ``null`` and :func:`from_dict` reads ``null`` back as ``nan`` (or ``inf``
  for a std).
- Angles in rad, torques in N m, lengths in m, frequencies in rad/s.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

__all__ = [
    "Quantity",
    "Method",
    "Phase",
    "SessionStatus",
    "PHASES",
    "SESSION_STATUSES",
    "TERMINAL_STATUSES",
    "UNITS",
    "SYMBOLS",
    "BudgetEntry",
    "Estimate",
    "Ratio",
    "OperatingPoint",
    "FrequencyResult",
    "SpectrumPoint",
    "Parameter",
    "ModelFitResult",
    "TargetOutcome",
    "MeasurementResult",
    "from_dict",
]

Quantity = Literal["stiffness", "damping"]
Method = Literal["static", "direct", "amplitude", "phase"]
Phase = Literal["grip", "stiffness", "excitation", "analysis", "done"]
SessionStatus = Literal["queued", "running", "completed", "failed", "aborted", "interrupted"]

PHASES: tuple[str, ...] = get_args(Phase)
SESSION_STATUSES: tuple[str, ...] = get_args(SessionStatus)
# A session in one of these states will not change any more.
TERMINAL_STATUSES = frozenset({"completed", "failed", "aborted", "interrupted"})

UNITS: dict[str, str] = {"stiffness": "N/m", "damping": "N s/m"}
SYMBOLS: dict[str, str] = {"stiffness": "k", "damping": "c"}


@dataclass(frozen=True)
class BudgetEntry:
    """One line of an uncertainty budget (GUM, JCGM 100:2008, Section 5 and Table H.1).

    An input quantity (a parameter of the gripper, e.g. ``hinge_stiffness``) with its standard
    uncertainty ``u`` in ``input_unit``, the sensitivity coefficient of the estimate to it
    (``sensitivity`` = d estimate / d input) and its contribution |sensitivity| u, in the
    estimate's unit.
    """

    source: str
    value: float  # the input's value used [input_unit]
    u: float  # its standard uncertainty [input_unit]
    input_unit: str
    sensitivity: float  # [estimate unit / input_unit]
    contribution: float  # [estimate unit]
    kind: Literal["A", "B"] = "B"


@dataclass(frozen=True)
class Estimate:
    """One estimated quantity with its one-sigma uncertainties.

    ``value`` and ``std`` are in ``unit`` (derived from ``quantity`` when not given);
    ``method`` says which estimator gave it (``static``: Eq. 18 at the grip; ``direct``: the
    fit of theta4/theta2 and jaw 4's force balance; ``amplitude`` / ``phase``: the paper's
    inversions of |theta4/tau2| and arg(theta4/theta2)); ``note`` why the uncertainty is large
    or what was done (empty when there is nothing to say).

    Uncertainties (GUM vocabulary): ``std`` is the statistical (type A) standard uncertainty
    of this measurement; ``calibration_std`` the part due to the gripper's own parameters
    (type B: Table 1's digits, fabrication tolerances, or the last self-calibration), with
    its ``budget``; ``combined_std`` their quadrature sum (the combined standard uncertainty);
    ``crb`` the Cramér-Rao bound of ``std`` for the design actually used (None: not computed).
    """

    quantity: Quantity
    value: float
    std: float
    method: Method
    note: str = ""
    unit: str = ""
    calibration_std: float = 0.0
    combined_std: float | None = None
    crb: float | None = None
    budget: list[BudgetEntry] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.quantity not in UNITS:
            raise ValueError(f"quantity must be one of {sorted(UNITS)}, got {self.quantity!r}")
        if not self.unit:
            object.__setattr__(self, "unit", UNITS[self.quantity])
        if self.combined_std is None:
            object.__setattr__(self, "combined_std", math.hypot(self.std, self.calibration_std))

    @property
    def symbol(self) -> str:
        """The quantity's symbol (``k`` or ``c``)."""
        return SYMBOLS[self.quantity]

    @property
    def resolved(self) -> bool:
        """True when the value and its std are finite."""
        return math.isfinite(self.value) and math.isfinite(self.std)


@dataclass(frozen=True)
class Ratio:
    """A complex ratio as magnitude and phase [rad], with their one-sigma uncertainties."""

    magnitude: float
    phase: float
    magnitude_std: float = 0.0
    phase_std: float = 0.0

    @property
    def complex(self) -> complex:
        return self.magnitude * complex(math.cos(self.phase), math.sin(self.phase))


@dataclass(frozen=True)
class OperatingPoint:
    """A grip point (paper, Eqs. 17-18): jaw rotations, sample inclination and deformation, torque."""

    theta2: float  # [rad]
    theta4: float  # [rad]
    theta3: float  # [rad], absolute inclination of the sample BC
    u: float  # [m], sample deformation (compression < 0)
    tau2: float = math.nan  # [N m], torque on jaw 2 (<= 0 to grip); nan: not known

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class FrequencyResult:
    """What one excitation frequency gave."""

    omega: float  # [rad/s]
    theta4_over_tau2: Ratio  # [rad/(N m)]
    theta4_over_theta2: Ratio  # [-]
    damping_from_amplitude: float | None = None  # [N s/m], paper's blocks C-E
    damping_from_phase: float | None = None  # [N s/m], phase inversion (branch resolved)
    phase_branch: str = ""  # "low-c", "high-c", "ambiguous", or "none" (no inversion)
    amplitude_theta4: float = 0.0  # [rad], steady-state amplitude of theta4
    settle_periods: int = 0  # periods waited before acquiring


@dataclass(frozen=True)
class SpectrumPoint:
    """The sample's complex stiffness K*(omega) = K' + i K'' at one frequency, model-free.

    ``storage`` K' and ``loss`` K'' in N/m with their stds and covariance [(N/m)^2];
    ``tan_delta`` = K''/K' with its std. With a sample geometry, the moduli E' and E'' [Pa]
    with their stds (else None).
    """

    omega: float  # [rad/s]
    storage: float  # [N/m]
    loss: float  # [N/m]
    storage_std: float  # [N/m]
    loss_std: float  # [N/m]
    storage_loss_cov: float  # [(N/m)^2]
    tan_delta: float  # [-]
    tan_delta_std: float  # [-]
    storage_modulus: float | None = None  # [Pa]
    loss_modulus: float | None = None  # [Pa]
    storage_modulus_std: float | None = None  # [Pa]
    loss_modulus_std: float | None = None  # [Pa]
    # The parts of the stds due to the gripper's parameters (type B, instrument.uncertainty).
    storage_calibration_std: float = 0.0  # [N/m]
    loss_calibration_std: float = 0.0  # [N/m]


@dataclass(frozen=True)
class Parameter:
    """A fitted model parameter with its one-sigma uncertainty, in ``unit``.

    ``std`` is statistical (type A); ``calibration_std`` the part due to the gripper's
    parameters (type B, :mod:`instrument.uncertainty`).
    """

    value: float
    std: float
    unit: str
    calibration_std: float = 0.0


@dataclass(frozen=True)
class ModelFitResult:
    """One sample model fitted to the spectrum (and the static point, where there is one).

    ``parameters`` by name (the model's own names, e.g. ``k_inf``, ``k1``, ``c1``); ``chi2``
    with ``dof`` degrees of freedom and its ``p_value`` (nan when dof = 0); ``aic`` and
    ``bic``; ``selected`` for the one model chosen (least BIC among those not rejected);
    ``rejected`` when its p-value is below the rejection level. ``curve_*`` sample the fitted
    model's K*(omega) over the measured band.
    """

    model: str
    parameters: dict[str, Parameter]
    chi2: float
    dof: int
    p_value: float
    aic: float
    bic: float
    selected: bool = False
    rejected: bool = False
    # The fitted model's K*(omega) on a log grid over the measured band (for plots).
    curve_omega: list[float] = field(default_factory=list)  # [rad/s]
    curve_storage: list[float] = field(default_factory=list)  # K' [N/m]
    curve_loss: list[float] = field(default_factory=list)  # K'' [N/m]


@dataclass(frozen=True)
class TargetOutcome:
    """How a measurement with a target (``protocol.target``) ended.

    ``quantity`` and ``relative_std`` [-] are the target asked for, ``time_limit`` [s] its
    limit; ``reached`` [-] the result's std over |value| (the std reported, statistical);
    ``predicted`` [-] the Fisher-predicted std over |value| on which the acquisition stopped
    (the Cramér-Rao bound at the estimate times the pilot's inefficiency); ``met`` whether
    ``reached`` <= ``relative_std``; ``stages`` the acquisitions of the growing record;
    ``lines`` [rad/s] and ``amplitudes`` [N m] the information-weighted multisine played;
    ``note`` why it stopped, in words (e.g. the time limit).
    """

    quantity: Quantity
    relative_std: float  # asked [-]
    time_limit: float  # [s] of device time
    reached: float  # [-]
    predicted: float  # [-]
    met: bool
    stages: int
    lines: list[float] = field(default_factory=list)  # [rad/s]
    amplitudes: list[float] = field(default_factory=list)  # [N m]
    note: str = ""


@dataclass(frozen=True)
class MeasurementResult:
    """Best estimates of k and c, the operating point, per-frequency data, every estimate.

    ``spectrum`` is the model-free K*(omega) at each frequency; ``models`` the sample models
    fitted to it, ``selected_model`` the one chosen (None if every model is rejected) and
    ``model_summary`` the verdict in words (e.g. whether Kelvin-Voigt is rejected);
    ``device_seconds`` the device time from the grip to the last sample [s] (nan if unknown);
    ``target`` how a measurement with a target ended (None without one).
    """

    stiffness: Estimate
    damping: Estimate | None
    operating_point: OperatingPoint
    per_frequency: list[FrequencyResult] = field(default_factory=list)
    estimates: list[Estimate] = field(default_factory=list)  # every estimate, the paper's too
    spectrum: list[SpectrumPoint] = field(default_factory=list)
    models: list[ModelFitResult] = field(default_factory=list)
    selected_model: str | None = None
    model_summary: str = ""
    device_seconds: float = math.nan  # [s] of device time from the grip to the last sample
    target: TargetOutcome | None = None  # how a target-driven measurement ended

    def to_dict(self) -> dict:
        return asdict(self)

    def estimate(self, quantity: Quantity, method: Method) -> Estimate | None:
        """The estimate of ``quantity`` by ``method``, if there is one."""
        return next((e for e in self.estimates
                     if e.quantity == quantity and e.method == method), None)


# --------------------------------------------------------------------------- parsing


def _is_std(name: str) -> bool:
    return name == "std" or name.endswith("_std")


def _convert(tp: Any, value: Any, name: str) -> Any:
    """``value`` (plain JSON data) as type ``tp``; null floats become nan (inf for a std)."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        options = [a for a in get_args(tp) if a is not type(None)]
        if value is None and len(options) < len(get_args(tp)):
            return None
        return _convert(options[0], value, name) if len(options) == 1 else value
    if tp is float:
        if value is None:
            return math.inf if _is_std(name) else math.nan
        return float(value)
    if tp is int:
        return int(value) if value is not None else 0
    if origin in (list, tuple):
        (item,) = get_args(tp)[:1]
        seq = [_convert(item, v, name) for v in (value or [])]
        return seq if origin is list else tuple(seq)
    if origin is dict:
        _, item = get_args(tp)
        return {key: _convert(item, v, str(key)) for key, v in (value or {}).items()}
    if is_dataclass(tp):
        return from_dict(tp, value)
    return value


_HINTS: dict[type, dict[str, Any]] = {}


def from_dict(cls: type, data: typing.Mapping[str, Any] | None):
    """Build the dataclass ``cls`` from plain (JSON) data, recursively; None gives None.

    Fields the data lacks take their defaults; fields the class does not know are ignored
    (a newer server's additions do not break an older reader).
    """
    if data is None:
        return None
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = get_type_hints(cls)
    kwargs = {}
    for f in fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name], f.name)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise ValueError(f"{cls.__name__}: missing field {f.name!r}")
    return cls(**kwargs)
