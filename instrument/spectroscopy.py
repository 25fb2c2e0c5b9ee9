"""The result's spectrum and model fits: K*(omega) model-free, then every sample model fitted.

- :func:`spectrum_points`: the measured theta4/theta2 of each frequency through jaw 4's
  balance (:func:`instrument.spectrum.complex_stiffness_from_ratio`) gives K*(omega) with its
  covariance, the grip angles' uncertainty and the linearization's model error included; as
  the result's
  :class:`~instrument.results.SpectrumPoint` list (moduli in Pa when a geometry is known).
- :func:`with_model_fits`: the sample models of :mod:`instrument.fitting` fitted to that
  spectrum (and to the static stiffness where the grip has an equilibrium), the one chosen
  by BIC among those not rejected, and the verdict in words, added to a result.

omega in rad/s, K* in N/m, moduli in Pa.
"""

from __future__ import annotations

import cmath
import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from .equilibrium import operating_point_from_angles
from .estimators.model_error import MODEL_ERROR_FACTOR, linearisation_error
from .fitting import MeasuredSpectrum, fit_models
from .moduli import moduli
from .results import Estimate, MeasurementResult, ModelFitResult, Parameter, SpectrumPoint
from .spectrum import complex_stiffness_from_ratio, k_star, static_force, stiffness_spectrum

__all__ = [
    "spectrum_points",
    "block_operating_point",
    "measured_spectrum",
    "with_model_fits",
    "MIN_FIT_FREQUENCIES",
    "FLOOR_REL",
    "STATIC_FLOOR_REL",
    "FLUID_MODELS",
    "flows",
    "without_equilibrium_stiffness",
]

MIN_FIT_FREQUENCIES = 2  # fewer frequencies cannot tell any two-parameter models apart
# Type B floor of every K* point, relative to |K*|, in
# quadrature: what a noise-free run still leaves beyond the model-error term (the transient's
# residue after the settle periods, a slow relaxation of the grip the creep test does not
# see, the simulator's springpot realisation, <= 5.4e-6): noise-free runs of every model stay
# below 5e-6 |K*|, while the statistical std at the default noise is 4e-5 to 2e-4 |K*|.
FLOOR_REL = 1e-5
# The static point's own floor, on the scale of static_point: noise-free the equilibrium
# stiffness comes back to 2e-15 relative (Kelvin-Voigt, Zener, generalized Maxwell), and its
# statistical std at the default noise is about 5e-6 k, so FLOOR_REL there would double it
# (the z-scores of k_inf had std 0.73 over seeds 31-90 with it). This only keeps the std > 0.
STATIC_FLOOR_REL = 1e-7
CURVE_POINTS = 40  # samples of each fitted model's K*(omega) in the result


def spectrum_points(params, op, per_frequency: Sequence, angle_cov=None,
                    geometry=None, *, values_only: bool = False,
                    known: Sequence[SpectrumPoint] = ()) -> list[SpectrumPoint]:
    """K*(omega) at each measured frequency (``FrequencyData`` items); [] if undefined.

    Each frequency is read about its own block's mean state (:func:`block_operating_point`):
    a sample that still relaxes (a fluid held by jaw 2's position, a springpot) moves the
    jaws between the grip and the block, and jaw 4's balance about the grip's angles would be
    off by that much (6e-5 |K*| on a power law after 3.7e-5 rad of drift of theta4); ``op``,
    the grip, is used where a block's mean is not known. ``angle_cov`` is the 2x2 covariance
    of the grip angles (theta2, theta4) [rad^2], used with ``op``; ``geometry`` (an
    :mod:`instrument.moduli` geometry) adds E', E'' in Pa (a sphere's indentation is the
    grip's compression). ``values_only``: K', K'' and tan delta alone, every std and
    covariance nan and no moduli (the uncertainty budget's re-analyses read only the values;
    the operating point's propagation and the model-error term are most of a point's cost).
    ``known``: the points of an earlier full (not values-only) call on the first frequencies
    of the same record with the same ``params``, ``op``, ``angle_cov`` and ``geometry`` (each
    point depends on its own frequency's data alone), kept as given while their frequencies
    match (nothing else is checked); the rest are computed.
    """
    per = list(per_frequency)
    if not per:
        return []
    omega = np.array([fd.omega for fd in per])
    if values_only:
        return _point_values(params, op, per, omega)
    reuse = 0
    while reuse < min(len(known), len(per)) and known[reuse].omega == per[reuse].omega:
        reuse += 1
    if reuse == len(per):
        return list(known[:reuse])
    new = _points(params, op, per[reuse:], omega[reuse:], angle_cov, geometry)
    return list(known[:reuse]) + new if new else []


def _points(params, op, per, omega, angle_cov, geometry) -> list[SpectrumPoint]:
    """:func:`spectrum_points` of ``per`` (each point from its own frequency's data)."""
    value = np.empty(omega.size, dtype=complex)
    cov = np.empty((omega.size, 2, 2))
    for j, fd in enumerate(per):
        op_j, op_cov = block_operating_point(params, fd)
        if op_j is None:
            op_j, op_cov = op, angle_cov
        try:
            sp = complex_stiffness_from_ratio(params, op_j, [fd.omega], [fd.h], [fd.h_cov],
                                              op_cov=op_cov)
        except ValueError:
            return []
        value[j] = sp.value[0]
        cov[j] = (sp.cov[0] + _model_error_cov(params, op_j, fd, sp.value[0])
                  + (FLOOR_REL * abs(sp.value[0])) ** 2 * np.eye(2))
    sp = stiffness_spectrum(omega, value, cov)  # tan delta from the whole covariance
    e = None
    if geometry is not None:  # a sphere's indentation is the grip's compression
        e = moduli(geometry, sp.value, sp.cov, indentation=abs(op.u))
    points = []
    for j in range(omega.size):
        extra = {}
        if e is not None:
            extra = dict(storage_modulus=float(e.storage[j]), loss_modulus=float(e.loss[j]),
                         storage_modulus_std=float(e.storage_std[j]),
                         loss_modulus_std=float(e.loss_std[j]))
        points.append(SpectrumPoint(
            omega=float(omega[j]), storage=float(sp.storage[j]), loss=float(sp.loss[j]),
            storage_std=float(sp.storage_std[j]), loss_std=float(sp.loss_std[j]),
            storage_loss_cov=float(sp.storage_loss_cov[j]), tan_delta=float(sp.tan_delta[j]),
            tan_delta_std=float(sp.tan_delta_std[j]), **extra))
    return points


def _point_values(params, op, per, omega) -> list[SpectrumPoint]:
    """:func:`spectrum_points`' values alone (K', K'', tan delta; every std nan): the same
    K* as :func:`~instrument.spectrum.complex_stiffness_from_ratio`, without its checks and
    covariance."""
    points = []
    for fd, w in zip(per, omega, strict=True):
        op_j = _block_state(params, fd)
        if op_j is None:
            op_j = op
        if not (math.isfinite(w) and w > 0 and cmath.isfinite(fd.h)):
            return []
        k, _ = k_star(params, op_j, 1j * np.atleast_1d(w), np.atleast_1d(fd.h),
                      static_force(params, op_j))
        k = complex(k[0])
        if not cmath.isfinite(k):
            return []
        with np.errstate(divide="ignore", invalid="ignore"):
            tan = np.float64(k.imag) / np.float64(k.real)
        points.append(SpectrumPoint(
            omega=float(w), storage=k.real, loss=k.imag, storage_std=math.nan,
            loss_std=math.nan, storage_loss_cov=math.nan, tan_delta=float(tan),
            tan_delta_std=math.nan))
    return points


def block_operating_point(params, fd):
    """The mean state of one frequency's block, and the 2x2 covariance of its mean angles.

    The lock-in offsets of theta2, theta4 and tau2 (``fd.phasors``), the covariance from
    their white-noise variance per sample over the block's length; (None, None) if the
    offsets are not finite or do not make an operating point.
    """
    op = _block_state(params, fd)
    if op is None:
        return None, None
    th2, th4, _ = fd.phasors
    op_cov = np.diag([th2.noise_var / max(th2.n, 1), th4.noise_var / max(th4.n, 1)])
    return op, op_cov


def _block_state(params, fd):
    """:func:`block_operating_point`'s operating point alone (None where it has none)."""
    th2, th4, tau = fd.phasors
    if not all(math.isfinite(x.offset) for x in (th2, th4, tau)):
        return None
    try:
        return operating_point_from_angles(params, th2.offset, th4.offset, tau.offset)
    except ValueError:
        return None


def _model_error_cov(params, op, fd, k_star: complex) -> np.ndarray:
    """The 2x2 model-error covariance of (K', K'') at one frequency.

    The change of K* when H is corrected by the linearization's O(eps^2) error at the
    measured orbit (:func:`instrument.estimators.linearisation_error`, evaluated with the
    measured K* itself: at one frequency only K* enters H), times MODEL_ERROR_FACTOR, as a
    fully correlated (K', K'') error: the same model-error term the direct (k, c) fit carries.
    Unlike the direct fit, the spectrum point is not corrected by it (the point's value is the
    measured K*; the spectrum's z-scores were calibrated so, docs/samples.md): the term is
    only its std. Zero where it cannot be evaluated.
    """
    zero = np.zeros((2, 2))
    try:
        dh = linearisation_error(params, op, k_star.real, k_star.imag / fd.omega, fd.omega,
                                 fd.phasors[0].phasor, fd.phasors[1].phasor)[0]
        if not np.isfinite(dh):
            return zero
        shifted = complex_stiffness_from_ratio(params, op, [fd.omega], [fd.h - dh], [fd.h_cov])
    except (ValueError, FloatingPointError):
        return zero
    d = MODEL_ERROR_FACTOR * (complex(shifted.value[0]) - k_star)
    if not np.isfinite(d):
        return zero
    vec = np.array([d.real, d.imag])
    return np.outer(vec, vec)


def static_point(value: float, std: float,
                 points: Sequence[SpectrumPoint]) -> tuple[float, float] | None:
    """The equilibrium stiffness (value, std) [N/m] as the fit's static point, or None.

    Its std gets :data:`STATIC_FLOOR_REL` in quadrature, on the scale of the spectrum at its
    lowest frequency (the static point is the omega -> 0 end of it) or of the value itself,
    whichever is larger: a relaxed fluid's static k is numerically zero with a numerically
    zero std (1e-17 +- 4e-19 N/m noise-free), which must not outweigh the spectrum it ends.
    """
    if not (math.isfinite(value) and math.isfinite(std)) or not points:
        return None
    lowest = min(points, key=lambda p: p.omega)
    scale = max(abs(value), math.hypot(lowest.storage, lowest.loss))
    std = math.hypot(std, STATIC_FLOOR_REL * scale)
    return (value, std) if std > 0 else None


def measured_spectrum(points: Sequence[SpectrumPoint],
                      static: tuple[float, float] | None = None) -> MeasuredSpectrum:
    """The result's spectrum as the fitter's input, with an optional static point [N/m]:
    ``static`` is the equilibrium stiffness as measured (value, std); its floor is added here
    (:func:`static_point`)."""
    omega = np.array([p.omega for p in points])
    cov = np.array([[[p.storage_std**2, p.storage_loss_cov], [p.storage_loss_cov, p.loss_std**2]]
                    for p in points])
    if static is not None:
        static = static_point(*static, points)
    return MeasuredSpectrum(omega, np.array([p.storage for p in points]),
                            np.array([p.loss for p in points]), cov, static)


def with_model_fits(result: MeasurementResult, *, static: tuple[float, float] | None = None,
                    models: Sequence[str] | None = None) -> MeasurementResult:
    """``result`` with every model (or ``models``) fitted to its spectrum, one selected.

    ``static`` is the equilibrium stiffness (value, std) [N/m] where the grip has one. The
    result comes back unchanged when its spectrum has fewer than
    :data:`MIN_FIT_FREQUENCIES` resolved points.
    """
    points = [p for p in result.spectrum
              if all(math.isfinite(v) for v in (p.storage, p.loss, p.storage_std, p.loss_std))
              and p.storage_std > 0 and p.loss_std > 0]
    if len(points) < MIN_FIT_FREQUENCIES:
        return result
    try:
        fits = fit_models(measured_spectrum(points, static), models)
    except ValueError as exc:
        return dataclasses.replace(result, model_summary=f"no model could be fitted: {exc}")
    lo, hi = min(p.omega for p in points), max(p.omega for p in points)
    grid = np.geomspace(lo / 2, hi * 2, CURVE_POINTS)
    out = []
    for f in fits.fits:
        curve = np.asarray(f.sample.complex_stiffness(grid), dtype=complex)
        out.append(ModelFitResult(
            model=f.model,
            parameters={name: Parameter(float(v), float(s), unit)
                        for name, (v, s, unit) in f.parameters.items()},
            chi2=float(f.chi2), dof=int(f.dof), p_value=float(f.p_value), aic=float(f.aic),
            bic=float(f.bic), selected=bool(f.selected), rejected=bool(f.rejected),
            curve_omega=[float(w) for w in grid], curve_storage=[float(z.real) for z in curve],
            curve_loss=[float(z.imag) for z in curve]))
    result = dataclasses.replace(result, models=out, selected_model=fits.selected_model,
                                 model_summary=fits.summary)
    return without_equilibrium_stiffness(result)


FLUID_MODELS = ("maxwell", "power-law")  # models that carry no static force at all
# the parameter that holds a static force, in the models that may carry one
EQUILIBRIUM_SPRING = {"zener": "k_inf", "generalized-maxwell": "k_inf",
                      "fractional-kelvin-voigt": "k"}


def flows(fit: ModelFitResult) -> bool:
    """True when the fitted model has no equilibrium stiffness (a fluid or a creeping solid).

    Maxwell and power-law samples never hold a static force; a generalized Maxwell body or a
    Zener whose equilibrium spring ``k_inf`` is not resolved from zero (below 2 of its stds),
    or a fractional Kelvin-Voigt whose spring ``k`` is not (a springpot alone, i.e. a power
    law), does not either. A spring at its bound 0 has no std (nan): it is not resolved.
    """
    if fit.model in FLUID_MODELS:
        return True
    spring = fit.parameters.get(EQUILIBRIUM_SPRING.get(fit.model, ""))
    return spring is not None and not spring.value > 2 * spring.std


def without_equilibrium_stiffness(result: MeasurementResult) -> MeasurementResult:
    """The headline stiffness replaced by "no equilibrium stiffness" when the sample flows.

    The static k of Eq. 18 assumes a force that stays; a fluid sample's grip relaxes, so its
    value would depend on how long the grip was held. The Kelvin-Voigt estimates stay among
    ``estimates``; K*(omega) is in the spectrum.
    """
    chosen = next((m for m in result.models if m.selected), None)
    if chosen is None or not flows(chosen):
        return result
    stiffness = Estimate(
        "stiffness", math.nan, math.inf, "static",
        f"no equilibrium stiffness: the spectrum is a fluid's ({chosen.model} selected), so "
        "the sample holds no static force; K*(omega) is in the spectrum")
    return dataclasses.replace(result, stiffness=stiffness)
