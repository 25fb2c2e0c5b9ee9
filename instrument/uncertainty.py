"""The uncertainty budget (GUM): the gripper's parameters propagated into k, c and the spectrum.

Every estimate of the result depends on the gripper's parameters (k4 above all: Eq. 18 makes
k proportional to it). Their standard uncertainties (:class:`~instrument.params.Tolerances`,
or the last self-calibration) are propagated to first order (GUM, JCGM 100:2008, Eq. 10)

.. math::  u_c^2(y) = \\sum_i (\\partial y / \\partial x_i)^2\\, u^2(x_i)

with each sensitivity computed, not derived by hand: the final analysis
(:func:`instrument.analysis.analyse_measurement` and
:func:`instrument.spectroscopy.with_model_fits`) is run again on the same recorded data
(:class:`Recorded`: the grip's means, each frequency's phasors and balance) with the input
moved by +-u (a central difference over the input's own standard uncertainty, GUM 5.1.3
note 2). Inputs are independent; an input that moves several parameters at once (the
inertia of a calibrated device, which scales every calibrated parameter) is one input.

- :func:`tolerance_inputs`: the inputs of a device known by its drawing (Table 1's digits,
  fabrication and model tolerances).
- :func:`calibrated_inputs`: the inputs of a self-calibrated device (the calibration's own
  statistical uncertainties at fixed J, J's uncertainty, and the geometry's digits).
- :func:`reanalyse`: the final analysis of :class:`Recorded` data with other parameters.
- :func:`with_budget`: the result with ``calibration_std``, ``combined_std`` and ``budget``
  on every estimate, and the calibration parts on the spectrum and the fitted parameters.

Units: SI; each input's own unit is in its :class:`Input`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from . import analysis
from .analysis import FrequencyData, GripData
from .equilibrium import operating_point_from_angles, stiffness_from_angles
from .estimators import static_stiffness
from .estimators.direct import balance_terms, hinge_balance
from .params import DEFAULT_TOLERANCES, CalibrationUncertainty, GripperParams, Tolerances
from .results import BudgetEntry, Estimate, MeasurementResult, OperatingPoint, Ratio
from .spectroscopy import measured_spectrum, with_model_fits

__all__ = [
    "Input",
    "CalibrationUncertainty",
    "Recorded",
    "tolerance_inputs",
    "calibrated_inputs",
    "device_inputs",
    "reanalyse",
    "held_shift",
    "sensitivities",
    "model_sensitivities",
    "with_budget",
    "apply_input",
]

BALANCE_GRID = 64  # points per period on which a frequency's balance is re-evaluated


@dataclass(frozen=True)
class Input:
    """An input quantity of the budget: a parameter (or a cause of several) with its u.

    ``shift(params, delta)`` returns the parameters with this input moved by ``delta`` (in
    ``unit``) from ``value``.
    """

    source: str
    value: float
    u: float
    unit: str
    shift: Callable[[GripperParams, float], GripperParams]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.u) and self.u > 0):
            raise ValueError(f"input {self.source!r}: u must be a finite number > 0, got {self.u!r}")


def _replace(params: GripperParams, **changes) -> GripperParams:
    return dataclasses.replace(params, **changes)


def _with_torque_constant(params: GripperParams, kt: float) -> GripperParams:
    return _replace(params, comb=dataclasses.replace(params.comb, measured_torque_constant=kt))


def _geometry_inputs(params: GripperParams, tol: Tolerances) -> list[Input]:
    """Table 1's digits of the four-bar's geometry."""
    return [
        Input("theta2_hat (Table 1 digits)", params.theta2_hat, tol.theta_hat, "rad",
              lambda p, d: _replace(p, theta2_hat=p.theta2_hat + d)),
        Input("theta4_hat (Table 1 digits)", params.theta4_hat, tol.theta_hat, "rad",
              lambda p, d: _replace(p, theta4_hat=p.theta4_hat + d)),
        Input("frame_length (Table 1 digits)", params.frame_length, tol.frame_length, "m",
              lambda p, d: _replace(p, frame_length=p.frame_length + d)),
        Input("jaw_length (Table 1 digits)", params.jaw_length, tol.jaw_length, "m",
              lambda p, d: _replace(p, jaw_length=p.jaw_length + d)),
    ]


def tolerance_inputs(params: GripperParams, tol: Tolerances = DEFAULT_TOLERANCES) -> list[Input]:
    """The budget's inputs for a device known by its drawing and Table 1.

    The hinge stiffness goes as b^3 / r_b (CSFH beam width b, radius r_b), c2 as 1 / z0,
    K_T through Eq. 16's gap; the model tolerances are relative inputs (unit "1").
    """
    b, r, z0 = tol.hinge_width_nominal, tol.hinge_radius_nominal, tol.handle_gap_nominal
    return _geometry_inputs(params, tol) + [
        Input("inertia (Table 1 digits)", params.inertia, tol.inertia_digits, "kg m^2",
              lambda p, d: _replace(p, inertia=p.inertia + d)),
        Input("inertia (fabrication)", 1.0, tol.inertia_fabrication, "1",
              lambda p, d: _replace(p, inertia=p.inertia * (1 + d))),
        Input("hinge_stiffness (Table 1 digits)", params.hinge_stiffness,
              tol.hinge_stiffness_digits, "N m/rad",
              lambda p, d: _replace(p, hinge_stiffness=p.hinge_stiffness + d)),
        Input("hinge width b (DRIE)", b, tol.hinge_width, "m",  # k2 ~ b^3
              lambda p, d: _replace(p, hinge_stiffness=p.hinge_stiffness * ((b + d) / b) ** 3)),
        Input("hinge radius r_b", r, tol.hinge_radius, "m",  # k2 ~ 1 / (r_b beta)
              lambda p, d: _replace(p, hinge_stiffness=p.hinge_stiffness * r / (r + d))),
        Input("damping (Table 1 digits)", params.hinge_damping, tol.damping_digits, "N m s/rad",
              lambda p, d: _replace(p, damping=p.hinge_damping + d)),
        Input("handle gap z0", z0, tol.handle_gap, "m",  # c2 = mu J_p / z0
              lambda p, d: _replace(p, damping=p.hinge_damping * z0 / (z0 + d))),
        Input("damping (air model)", 1.0, tol.damping_model, "1",
              lambda p, d: _replace(p, damping=p.hinge_damping * (1 + d))),
        Input("comb gap g (DRIE)", params.comb.gap, tol.comb_gap, "m",
              lambda p, d: _with_torque_constant(
                  p, p.comb.torque_constant * _gap_factor(p, d))),
        Input("torque constant (Eq. 16 model)", 1.0, tol.torque_constant_model, "1",
              lambda p, d: _with_torque_constant(p, p.comb.torque_constant * (1 + d))),
    ]


def _gap_factor(params: GripperParams, delta: float) -> float:
    """K_T(g + delta) / K_T(g) by Eq. 16 with the comb's geometry."""
    comb = dataclasses.replace(params.comb, measured_torque_constant=None)
    moved = dataclasses.replace(comb, gap=comb.gap + delta)
    return moved.torque_constant / comb.torque_constant


def calibrated_inputs(params: GripperParams, cal: CalibrationUncertainty,
                      tol: Tolerances = DEFAULT_TOLERANCES) -> list[Input]:
    """The budget's inputs for a self-calibrated device (``params`` holds the calibration).

    The inertia is one input that scales J, k2, c2 and K_T together (the calibration took
    their absolute scale from J); the calibration's statistical parts are the others.
    """
    return _geometry_inputs(params, tol) + [
        Input("inertia (scale of the calibration)", params.inertia, cal.inertia_std, "kg m^2",
              lambda p, d: _scaled(p, (p.inertia + d) / p.inertia)),
        Input("hinge_stiffness (calibration)", params.hinge_stiffness, cal.hinge_stiffness_std,
              "N m/rad", lambda p, d: _replace(p, hinge_stiffness=p.hinge_stiffness + d)),
        Input("damping (calibration)", params.hinge_damping, cal.damping_std, "N m s/rad",
              lambda p, d: _replace(p, damping=p.hinge_damping + d)),
        Input("torque constant (calibration)", params.comb.torque_constant,
              cal.torque_constant_std, "N m/V^2",
              lambda p, d: _with_torque_constant(p, p.comb.torque_constant + d)),
    ]


def _kept(maxsize: int):
    """``functools.lru_cache(maxsize)`` for calls whose arguments can be hashed (frozen
    dataclasses); a call with an argument that cannot be is worked out each time."""
    def wrap(fn):
        kept = functools.lru_cache(maxsize=maxsize)(fn)

        @functools.wraps(fn)
        def call(*args):
            try:
                hash(args)
            except TypeError:
                return fn(*args)
            return kept(*args)
        return call
    return wrap


@_kept(16)
def device_inputs(info) -> tuple[Input, ...]:
    """The budget's inputs for a device (a :class:`~instrument.device.DeviceInfo`).

    A calibrated device (``info.calibration`` set) gives :func:`calibrated_inputs`, else
    :func:`tolerance_inputs` of ``info.tolerances``. Kept by ``info`` (frozen): the same
    inputs for every measurement on a device, so that what :func:`sensitivities` derives
    from each (:func:`_moved`) is kept with them (an info that cannot be hashed gets new
    ones each time).
    """
    if info.calibration is not None:
        return tuple(calibrated_inputs(info.params, info.calibration, info.tolerances))
    return tuple(tolerance_inputs(info.params, info.tolerances))


def _scaled(params: GripperParams, ratio: float) -> GripperParams:
    out = _replace(params, inertia=params.inertia * ratio,
                   hinge_stiffness=params.hinge_stiffness * ratio,
                   damping=params.hinge_damping * ratio)
    return _with_torque_constant(out, params.comb.torque_constant * ratio)


def apply_input(params: GripperParams, item: Input, delta: float) -> GripperParams:
    """``params`` with ``item`` moved by ``delta`` (in the input's unit)."""
    return item.shift(params, delta)


# --------------------------------------------------------------------------- re-analysis


@dataclass(frozen=True)
class Recorded:
    """What the final analysis needs of a measurement, independent of the gripper's parameters.

    ``params`` are the parameters the measurement was analysed with; ``grip`` the held
    grip's means and covariances; ``per_frequency`` each frequency's data
    (:class:`~instrument.analysis.FrequencyData`); ``creeping`` whether the grip had no
    equilibrium (then no static point enters the model fits); ``models`` the sample models
    fitted (None: all).
    """

    params: GripperParams
    grip: GripData
    per_frequency: tuple[FrequencyData, ...]
    creeping: bool = False
    models: tuple[str, ...] | None = None


def _fitted(d, t):
    """The demodulated (noise-free) trajectory and its rate at times ``t``."""
    e = np.exp(1j * d.omega * t)
    return d.baseline(t) + np.real(d.phasor * e), d.baseline_rate(t) + np.real(1j * d.omega * d.phasor * e)




def _orbit(fd: FrequencyData):
    """The fitted orbit of ``fd`` on which its balance is re-evaluated: (f2, f4, r2, r4).

    The demodulated trajectories of theta2, theta4 and their rates on a grid of whole periods
    (``BALANCE_GRID`` points a period); None without a balance.
    """
    if fd.balance is None:
        return None
    x2, x4 = fd.phasors[0], fd.phasors[1]
    periods = max(1, int(round(2 * x2.half_span * x2.omega / (2 * math.pi))))
    t = x2.t_mid + x2.half_span * np.linspace(-1.0, 1.0, BALANCE_GRID * periods, endpoint=False)
    f2, r2 = _fitted(x2, t)
    f4, r4 = _fitted(x4, t)
    return f2, f4, r2, r4


def _rebalance(fd: FrequencyData, old: GripperParams, new: GripperParams, orbit=None,
               old_terms=None):
    """Jaw 4's block balance of ``fd`` for the parameters ``new`` (first order in new - old).

    The balance's means are over the raw samples, which are not kept; the fitted trajectory
    (whose mean equals the samples': the lock-in regression has a constant) is evaluated on a
    grid of whole periods with both parameter sets, and the difference added to the recorded
    balance. Its covariance (the noise's) is kept: it moves only to second order.
    ``orbit`` (:func:`_orbit`) and ``old_terms`` (the balance terms of ``old`` on it) may be
    passed in when several parameter sets are tried on the same data.
    """
    bal = fd.balance
    if bal is None:
        return None
    f2, f4, r2, r4 = _orbit(fd) if orbit is None else orbit
    a0, b0, r0 = balance_terms(old, f2, f4, r2, r4) if old_terms is None else old_terms
    if _geometry(new) == _geometry(old):  # A, B are the four-bar's alone: only R moves
        a1, b1, r1 = a0, b0, hinge_balance(new, f4, r4)
    else:
        a1, b1, r1 = balance_terms(new, f2, f4, r2, r4)
    return dataclasses.replace(bal, A=bal.A + a1 - a0, B=bal.B + b1 - b0, R=bal.R + r1 - r0)


def _geometry(params: GripperParams) -> tuple[float, float, float, float]:
    """The four-bar's parameters, the only ones the balance's A and B depend on (Eq. 15)."""
    return params.theta2_hat, params.theta4_hat, params.frame_length, params.jaw_length


@dataclass(frozen=True)
class _Orbits:
    """Per frequency of a :class:`Recorded`: the fitted orbit and its balance terms at the
    recorded parameters (the part of :func:`_rebalance` that does not depend on the new ones)."""

    orbits: tuple
    terms: tuple

    @classmethod
    def of(cls, rec: Recorded) -> _Orbits:
        orbits = tuple(_orbit(fd) for fd in rec.per_frequency)
        terms = tuple(None if o is None else balance_terms(rec.params, *o) for o in orbits)
        return cls(orbits, terms)


def _retorqued(fd: FrequencyData, scale: float) -> FrequencyData:
    """``fd`` with the recorded torque rescaled: W21 = theta4 / tau2 divided by ``scale``."""
    if scale == 1.0:
        return fd
    w = fd.result.theta4_over_tau2
    ratio = Ratio(w.magnitude / scale, w.phase, w.magnitude_std / scale, w.phase_std)
    return dataclasses.replace(fd, result=dataclasses.replace(fd.result, theta4_over_tau2=ratio),
                               w21=fd.w21 / scale, w21_cov=fd.w21_cov / scale**2)


TORQUE_CONSTANT = "comb.measured_torque_constant"  # the field a torque-constant input moves


def _grip_with(rec: Recorded, params: GripperParams, *, std: bool = True
               ) -> tuple[OperatingPoint, Estimate, float]:
    """With ``params``: the recorded grip's operating point, its static k (Eq. 18; with its
    std, or with ``std=False`` a std of 0, for re-analyses that read values only: where Eq.
    18 is undefined that k is nan, which gives those outputs a nan sensitivity, instead of
    :func:`~instrument.estimators.static_stiffness`'s ValueError), and the factor K_T' / K_T
    by which the recorded torques (the device's K_T v^2) were in truth scaled."""
    m2, m4, tau = rec.grip.mean
    op = operating_point_from_angles(params, m2, m4, tau)
    if std:
        st = static_stiffness(params, m2, m4, rec.grip.angle_cov)  # Eq. 18
        k_static = Estimate("stiffness", st.k, st.std, "static")
    else:
        k_static = Estimate("stiffness", float(stiffness_from_angles(params, m2, m4)), 0.0,
                            "static")  # Eq. 18
    scale = params.comb.torque_constant / rec.params.comb.torque_constant
    return op, k_static, scale


def reanalyse(rec: Recorded, params: GripperParams, *, models: bool = True,
              orbits: _Orbits | None = None,
              joint_starts: Mapping[str, float] | None = None,
              h_shift: np.ndarray | None = None) -> MeasurementResult:
    """The final analysis of the recorded data with the gripper's parameters ``params``.

    With ``params == rec.params`` this is the measurement's own final result (to round-off).
    A different torque constant means the recorded torques (the device's K_T v^2) were in
    truth scaled by K_T' / K_T. ``models=False`` leaves out the model fits (the budget
    propagates into them by their linearization instead, :func:`with_budget`). ``orbits``
    (``_Orbits.of(rec)``) saves their re-evaluation when ``rec`` is re-analysed many times.
    Without the model fits the analysis computes values only
    (:func:`~instrument.analysis.analyse_measurement`'s ``values_only``: the same values,
    no stds they do not depend on): the budget reads values, and the fits, which would weigh
    the points by their stds, are not run. ``joint_starts`` (by method, the measured joint
    fits' c) start the joint fits there (:func:`~instrument.analysis.analyse_measurement`).
    ``h_shift`` (:func:`~instrument.analysis.linearisation_shift` of ``rec``) holds the
    linearization's error of H at the measurement's instead of estimating it anew.
    """
    grip = rec.grip
    op, k_static, scale = _grip_with(rec, params, std=models)
    if orbits is None:
        orbits = _Orbits.of(rec)
    per = [_retorqued(dataclasses.replace(fd, balance=_rebalance(fd, rec.params, params, orbit,
                                                                 terms)), scale)
           for fd, orbit, terms in zip(rec.per_frequency, orbits.orbits, orbits.terms,
                                       strict=True)]
    result = analysis.analyse_measurement(params, k_static, op, per, grip=grip,
                                          values_only=not models, joint_starts=joint_starts,
                                          h_shift=h_shift)
    if not models:
        return result
    static = None
    k = k_static
    if k.resolved and k.value > 0 and not rec.creeping:
        static = (k.value, k.std)
    return with_model_fits(result, static=static, models=rec.models)


# --------------------------------------------------------------------------- the budget


def _values(result: MeasurementResult) -> dict[str, float]:
    """Every propagated output of a result, by a stable key."""
    out: dict[str, float] = {}
    for est in result.estimates:  # the best k and c are among them, by their method
        out[_key(est)] = est.value
    for j, p in enumerate(result.spectrum):
        out[f"spectrum:{j}:storage"] = p.storage
        out[f"spectrum:{j}:loss"] = p.loss
    for fit in result.models:
        for name, par in fit.parameters.items():
            out[f"model:{fit.model}:{name}"] = par.value
    return out


def _fields(params, prefix: str = "") -> dict[str, object]:
    """Every leaf field of a (nested) parameters dataclass, by its dotted name."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_fields(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = value
    return out


@_kept(256)
def _moved(params: GripperParams, item: Input) -> tuple[str, float, float] | None:
    """The one parameter ``item`` moves: (its dotted name, d parameter / d input, the change
    over +-u); None if the input moves several parameters (or a field that is not a number).

    A field counts as moved where either shifted set differs from ``params`` (a field that a
    shift sets to the same new value at +u and -u is moved too). Kept by (``params``,
    ``item``): both are frozen, and :func:`device_inputs` gives a device the same inputs
    (an input that cannot be hashed, with a shift of its own, is worked out each time)."""
    base = _fields(params)
    plus, minus = _fields(item.shift(params, item.u)), _fields(item.shift(params, -item.u))
    moved = [name for name in base if plus[name] != base[name] or minus[name] != base[name]]
    if len(moved) != 1:
        return None
    a, b = plus[moved[0]], minus[moved[0]]
    if not (isinstance(a, float) and isinstance(b, float) and math.isfinite(a - b)):
        return None
    return moved[0], (a - b) / (2 * item.u), abs(a - b)


def held_shift(rec: Recorded) -> np.ndarray | None:
    """The linearization's error of H that the measurement corrected ``rec``'s direct fit by
    (:func:`~instrument.analysis.linearisation_shift` at the recorded parameters): what the
    budget's re-analyses hold (:func:`reanalyse`'s ``h_shift``)."""
    op = _grip_with(rec, rec.params, std=False)[0]
    return analysis.linearisation_shift(rec.params, op, rec.per_frequency, rec.grip)


def sensitivities(rec: Recorded, inputs: Sequence[Input],
                  joint_starts: Mapping[str, float] | None = None) -> list[dict[str, float]]:
    """d output / d input for each input, by output key (:func:`_values`).

    The outputs are the estimates and the spectrum (the model fits are propagated by
    :func:`model_sensitivities`); the re-analyses are :func:`reanalyse` without the fits,
    which computes values only. Central differences (GUM 5.1.3): inputs that move the same
    single parameter (Table 1's digits of k2, the hinge's width and radius) share one, over
    the +-u that moves it least (above round-off), and the chain rule d output / d input = (d output / d
    parameter)(d parameter / d input); any other input has its own over +-u. An output
    missing or not finite in either re-analysis gets a nan sensitivity. The torque constant
    enters the analysis through the recorded torques alone (:func:`reanalyse`), and they
    only through |W21|: its re-analyses are the amplitude fit's alone, every other output
    keeping its value (a sensitivity of 0), where that fit starts at a measured c. The
    re-analyses hold the linearization's error of H at the measurement's
    (:func:`~instrument.analysis.linearisation_shift`): an O(eps^2) correction whose own
    change with the device's parameters is of second order (below 2e-3 of any budget
    entry, docs/uncertainty.md).
    """
    orbits = _Orbits.of(rec)
    starts = dict(joint_starts or {})
    held = held_shift(rec)

    def retorqued(item: Input) -> float:
        """(amplitude c at +u - at -u) / 2u, the torques rescaled by the shifted K_T."""
        values = []
        for sign in (1.0, -1.0):
            params = item.shift(rec.params, sign * item.u)
            op, k_static, scale = _grip_with(rec, params, std=False)
            per = [_retorqued(fd, scale) for fd in rec.per_frequency]
            values.append(analysis.joint_estimate(params, op, k_static, per, "magnitude",
                                                  start=starts["amplitude"]).value)
        a, b = values
        return (a - b) / (2 * item.u) if math.isfinite(a) and math.isfinite(b) else math.nan

    def difference(item: Input) -> dict[str, float]:
        plus = _values(reanalyse(rec, item.shift(rec.params, item.u), models=False,
                                 orbits=orbits, joint_starts=joint_starts, h_shift=held))
        minus = _values(reanalyse(rec, item.shift(rec.params, -item.u), models=False,
                                  orbits=orbits, joint_starts=joint_starts, h_shift=held))
        row = {}
        for key in plus.keys() | minus.keys():
            a, b = plus.get(key, math.nan), minus.get(key, math.nan)
            row[key] = (a - b) / (2 * item.u) if math.isfinite(a) and math.isfinite(b) else math.nan
        return row

    moved = [_moved(rec.params, item) for item in inputs]
    groups: dict[str, list[int]] = {}
    for i, m in enumerate(moved):
        if m is not None:
            groups.setdefault(m[0], []).append(i)
    recorded = _fields(rec.params)
    sens: list[dict[str, float] | None] = [None] * len(inputs)
    torque_only = TORQUE_CONSTANT in groups and len(groups) > 1 and "amplitude" in starts
    keys: set[str] = set()  # every output, from the other groups' rows
    # the torque constant's group last: its row takes the others' outputs
    for name in sorted(groups, key=lambda nm: torque_only and nm == TORQUE_CONSTANT):
        members = groups[name]
        # the smallest change of the parameter (the most local derivative) above round-off
        # (of its recorded value; a field the inputs set, unset before, has none)
        scale = abs(recorded[name] or 0.0)
        usable = [i for i in members if moved[i][2] > 1e-9 * scale] or members
        lead = min(usable, key=lambda i: moved[i][2])
        if torque_only and name == TORQUE_CONSTANT:
            row = dict.fromkeys(keys, 0.0)
            row["damping:amplitude"] = retorqued(inputs[lead])
        else:
            row = difference(inputs[lead])
            keys |= row.keys()
        for i in members:
            ratio = moved[i][1] / moved[lead][1]
            sens[i] = row if i == lead else {key: v * ratio for key, v in row.items()}
    for i, item in enumerate(inputs):
        if sens[i] is None:
            sens[i] = difference(item)
    return sens


def _usable(p) -> bool:
    """The filter of :func:`instrument.spectroscopy.with_model_fits` on spectrum points."""
    return (all(math.isfinite(v) for v in (p.storage, p.loss, p.storage_std, p.loss_std))
            and p.storage_std > 0 and p.loss_std > 0)


def model_sensitivities(result: MeasurementResult, rec: Recorded, fit, sens: list[dict],
                        data: _FitData | None = None) -> dict[str, list[float]]:
    """d parameter / d input of one fitted model, by the fit's linearization.

    At the weighted least-squares optimum of r(p) = W (K*(p) - y) (and the static point's
    (k_eq(p) - k_static) / u), a change dy of the data moves the parameters by
    dp = J^+ W dy, J = dr/dp (the fit's analytic one, at the fitted p, and W the fit's own
    whitening); dy is each input's sensitivity of the spectrum points (and of the static k).
    Returns, per parameter name, one sensitivity per input (nan where an input's dy is
    not finite); empty where the fit's model or its Jacobian cannot be had. ``data``
    (:meth:`_FitData.of` the same result, record and sensitivities) saves its
    re-evaluation when several models are propagated.
    """
    from . import fitting  # the fitted model's parametrisation

    if data is None:
        data = _FitData.of(result, rec, sens)
    if data.spectrum is None:
        return {}
    sp, w, static = data.spectrum, data.whitening, data.spectrum.static
    omega0 = fit.parameters["omega0"].value if "omega0" in fit.parameters else 1.0
    try:
        spec = fitting._spec(fit.model, gm_arms=2, gm_dashpot=False, omega0=omega0)
        p0 = np.array([fit.parameters[name].value for name in spec.names], float)
    except (ValueError, KeyError):
        return {}

    # the fit's own analytic dK*/dp and dK_eq/dp, whitened as its residuals are
    dk, dk_eq = spec.grad(sp.omega, p0)
    jac = fitting._whitened_jacobian(w, np.asarray(dk, dtype=complex),
                                     np.asarray(dk_eq, dtype=float),
                                     math.nan if static is None else static[1],
                                     np.ones(p0.size), sp.n_data)
    if not np.all(np.isfinite(jac)):
        return {}
    pinv = np.linalg.pinv(jac)
    rows: dict[str, list[float]] = {name: [] for name in spec.names}
    for dw in data.whitened:
        dp = pinv @ dw if dw is not None else np.full(p0.size, math.nan)
        for name, value in zip(spec.names, dp, strict=True):
            rows[name].append(float(value))
    return rows


@dataclass(frozen=True)
class _FitData:
    """What :func:`model_sensitivities` propagates, the same for every model of a result: the
    spectrum as the fits weighed it (None without a usable point), its whitening, and each
    input's whitened change of the data (None where not finite)."""

    spectrum: object
    whitening: np.ndarray | None
    whitened: tuple

    @classmethod
    def of(cls, result: MeasurementResult, rec: Recorded, sens: list[dict]) -> _FitData:
        from . import fitting

        # in the fitter's order (it sorts the points by frequency)
        index = sorted((j for j, p in enumerate(result.spectrum) if _usable(p)),
                       key=lambda j: result.spectrum[j].omega)
        if not index:
            return cls(None, None, ())
        points = [result.spectrum[j] for j in index]
        static = None
        k = result.estimate("stiffness", "static")
        if k is not None and k.resolved and k.value > 0 and not rec.creeping:
            static = (k.value, k.std)  # measured_spectrum adds the floor
        sp = measured_spectrum(points, static)
        static = sp.static  # (value, std with its floor) as the fit weighed it, or None
        w = sp.whitening()
        whitened = []
        for row in sens:
            dy = np.array([complex(row.get(f"spectrum:{j}:storage", math.nan),
                                   row.get(f"spectrum:{j}:loss", math.nan)) for j in index])
            dk = math.nan if static is None else row.get("stiffness:static", math.nan) / static[1]
            dw = fitting._whitened_residuals(w, dy, dk, sp.n_data)
            whitened.append(dw if np.all(np.isfinite(dw)) else None)
        return cls(sp, w, tuple(whitened))


def _key(est: Estimate | None) -> str:
    """The key of an estimate in :func:`_values` (the best k and c by their method)."""
    return "" if est is None else f"{est.quantity}:{est.method}"


def _contribution(item: Input, c: float) -> float:
    """|c| u of an input of sensitivity ``c`` (inf where c is not finite)."""
    return abs(c) * item.u if math.isfinite(c) else math.inf


def _largest_first(contribution: float) -> float:
    """The sort key that puts the largest contribution (an infinite one first) first."""
    return -contribution if math.isfinite(contribution) else -math.inf


def _entries(key: str, inputs: Sequence[Input], sens: list[dict[str, float]]) -> list[BudgetEntry]:
    out = []
    for item, row in zip(inputs, sens, strict=True):
        c = row.get(key, math.nan)
        out.append(BudgetEntry(source=item.source, value=float(item.value), u=float(item.u),
                               input_unit=item.unit, sensitivity=float(c),
                               contribution=_contribution(item, c)))
    out.sort(key=lambda e: _largest_first(e.contribution))
    return out


def _calibration_std(contributions) -> float:
    """The quadrature sum of the contributions (GUM Eq. 10), in their order."""
    return math.sqrt(sum(v**2 for v in contributions))  # GUM Eq. 10


def _quadrature(key: str, inputs: Sequence[Input], sens: list[dict[str, float]]) -> float:
    """``_calibration_std`` of :func:`_entries`' contributions without building the
    entries: the same contributions in the same (largest first) order."""
    return _calibration_std(sorted(
        (_contribution(item, row.get(key, math.nan)) for item, row in zip(inputs, sens,
                                                                            strict=True)),
        key=_largest_first))


def _with(est: Estimate | None, key: str, inputs, sens) -> Estimate | None:
    if est is None:
        return None
    entries = _entries(key, inputs, sens)
    cal = _calibration_std(e.contribution for e in entries) if est.resolved else math.inf
    return dataclasses.replace(est, calibration_std=cal, combined_std=None, budget=entries)


def _joint_starts(result: MeasurementResult) -> dict[str, float]:
    """The joint fits' c of ``result`` by method, where positive and finite: the re-analyses
    start their joint fits there (:func:`reanalyse`)."""
    return {e.method: e.value for e in result.estimates
            if e.method in ("amplitude", "phase") and math.isfinite(e.value) and e.value > 0}


def with_budget(result: MeasurementResult, rec: Recorded, inputs: Sequence[Input]
                ) -> MeasurementResult:
    """``result`` with the uncertainty budget of ``inputs`` on every estimate.

    Each estimate gets its ``budget`` (one :class:`~instrument.results.BudgetEntry` per
    input, largest contribution first), ``calibration_std`` (their quadrature sum) and
    ``combined_std`` = hypot(std, calibration_std); each spectrum point its
    ``storage_calibration_std`` and ``loss_calibration_std``; each fitted parameter its
    ``calibration_std``. The values themselves are not changed.
    """
    inputs = list(inputs)
    sens = sensitivities(rec, inputs, _joint_starts(result))

    def cal_of(key: str) -> float:
        if key.startswith("model:") and all(key not in row for row in sens):
            return 0.0  # a parameter the model holds fixed
        return _quadrature(key, inputs, sens)

    estimates = [_with(e, _key(e), inputs, sens) for e in result.estimates]
    spectrum = [dataclasses.replace(p, storage_calibration_std=cal_of(f"spectrum:{j}:storage"),
                                    loss_calibration_std=cal_of(f"spectrum:{j}:loss"))
                for j, p in enumerate(result.spectrum)]
    data = _FitData.of(result, rec, sens) if result.models else None
    for fit in result.models:
        for name, row in model_sensitivities(result, rec, fit, sens, data).items():
            for j, value in enumerate(row):
                sens[j][f"model:{fit.model}:{name}"] = value
    models = [dataclasses.replace(fit, parameters={
        name: dataclasses.replace(par, calibration_std=cal_of(f"model:{fit.model}:{name}"))
        for name, par in fit.parameters.items()}) for fit in result.models]
    return dataclasses.replace(
        result,
        stiffness=_with(result.stiffness, _key(result.stiffness), inputs, sens),
        damping=_with(result.damping, _key(result.damping), inputs, sens),
        estimates=estimates, spectrum=spectrum, models=models)

