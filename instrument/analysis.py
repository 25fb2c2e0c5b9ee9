"""The measurement pipeline's analysis: what the session calls on each block of samples.

Signatures (stable)::

    analyse_grip(params: GripperParams, block: SampleBlock, *, batches: int = 32)
        -> tuple[Estimate, OperatingPoint, GripData]
    analyse_frequency(params: GripperParams, op: OperatingPoint, block: SampleBlock, omega: float,
                      mode: "torque" | "reference", k_static: float, *,
                      noise: "white" | "local" | "readout" | None = None,
                      settle_periods: int = 0,
                      readout: ReadoutConventions = INTEGRATING, balance: bool = True,
                      inversions: bool = True)
        -> FrequencyData            # FrequencyData.result is the FrequencyResult
    analyse_measurement(params: GripperParams, k_estimate: Estimate, op: OperatingPoint,
                        per_frequency: Sequence[FrequencyData], *, grip: GripData | None = None)
        -> MeasurementResult

- :func:`analyse_grip`: blocks A and B. Means and linear trends of theta2, theta4, tau2 over
  the held grip, their covariances by batch means (:func:`batch_trend`: honest when the
  samples are correlated over less than a batch); k from Eq. 18 with that covariance
  propagated. A significant trend of the sample length marks the grip as still creeping (a
  note; the final result corrects k with the measured c).
- :func:`analyse_frequency`: one excitation frequency, ``block`` holding a whole number of
  periods in steady state. Lock-in phasors of theta2, theta4 and tau2 with their joint
  covariance; the ratios W21 = theta4/tau2 and H = theta4/theta2 with theirs; the paper's
  blocks C-E (M = |theta4| / eps, eps the lock-in amplitude of tau2, inverted for c at
  ``k_static``) and the phase inversion of H (branch picked with the amplitude estimate);
  both are skipped (None, branch "none") if ``k_static`` is not a positive stiffness.
  ``noise``: how the phasor covariance is estimated, "white" (residual variance; exact for
  open-loop sensor noise), "readout" (the readout's own white noise, from the first
  differences of the residuals, and none on the recorded torque: in closed loop the motion the
  PID adds in response to the readout noise obeys the plant's equations and cancels from H,
  W21 and jaw 4's balance, which the readout noise alone disturbs) or "local" (the residual
  spectrum around omega); None picks "white" in torque mode and "readout" in reference mode.
- :func:`with_crb`: the result with the Cramér-Rao bound of the design used on each k and c.
- :func:`analyse_measurement`: the final result. The direct estimator over every frequency
  (k and c jointly from H and from jaw 4's mean force balance over the static block and every
  excitation block, with the grip point's uncertainty propagated); best k is the static
  one unless the direct one is more precise (the method says which), best c the direct one;
  every estimate ("static", "direct", "amplitude", "phase") beside them; a ``note`` where the
  gripper does not resolve the sample.

k in N/m, c in N s/m, angles in rad, torques in N m, omega in rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy import special

from .batch_means import BATCHES, batch_trend, difference_cov, line_fit, residual_cov
from .demodulation import (
    LOCAL_BINS,
    Demodulated,
    demodulate_lines,
    demodulate_many,
    lockin_line_regressors,
    lockin_rate_map,
    peak_amplitude,
    periods_in,
    polar_std,
    rms_amplitude,
)
from .device import SampleBlock
from .equilibrium import OperatingPoint, operating_point_from_angles
from .estimators import (
    MODEL_ERROR_FACTOR,
    Balance,
    DirectFit,
    block_balance,
    complex_matrix,
    creep_corrected_stiffness,
    direct_estimate,
    joint_damping,
    linearisation_error,
    static_balance,
    static_stiffness,
)
from .fisher import cramer_rao
from .inversion import DampingInversion, damping_from_magnitude, damping_from_phase, response
from .linearization import geometry_terms
from .params import GripperParams, KelvinVoigt
from .readout import INTEGRATING, ReadoutConventions, sampled_data_factor
from .results import Estimate, FrequencyResult, MeasurementResult, Ratio, SpectrumPoint
from .spectroscopy import spectrum_points

__all__ = [
    "GripData",
    "FrequencyData",
    "analyse_grip",
    "analyse_frequency",
    "analyse_multisine",
    "analyse_measurement",
    "linearisation_shift",
    "ratio",
    "with_crb",
]

POOR = 0.3  # relative std above which an estimate gets a "poorly resolved" note
CREEP_SIGMA = 4.0  # a static-block drift of du/dt beyond this many std counts as creep
TREND_DEGREE = 3  # lock-in trend polynomial (blocks of >= 4 periods; else linear): slow creep


@dataclass(frozen=True)
class GripData:
    """The settled grip: means and their covariance.

    ``mean`` is (theta2, theta4, tau2) [rad, rad, N m]; ``cov`` the 3x3 covariance of those
    means (from all the residuals about a line, or from ``batches`` batch means); ``n``
    samples.
    """

    mean: tuple[float, float, float]
    cov: np.ndarray
    n: int
    batches: int
    rates: tuple[float, float] = (0.0, 0.0)  # d theta2/dt, d theta4/dt [rad/s], linear trend
    rate_cov: np.ndarray | None = None  # 2x2 covariance of the rates [rad^2/s^2]
    creep_sigma: float = 0.0  # |du/dt| over its std (normal-equivalent): > CREEP_SIGMA = creeps
    # Per-sample variance of the angles' white readout noise [rad^2], mean over theta2 and
    # theta4, from first differences (batch_means.difference_cov): blind to the creep and to a
    # closed loop's slow response, unlike ``cov``, whose batch means count them; nan if unknown.
    noise_var: float = math.nan

    @property
    def angle_cov(self) -> np.ndarray:
        """2x2 covariance of the (theta2, theta4) means [rad^2]."""
        return self.cov[:2, :2]


@dataclass(frozen=True)
class FrequencyData:
    """Everything one frequency gave: the public result and what the final fit needs.

    ``phasors`` are the lock-in results of theta2, theta4, tau2 (in that order), ``cov`` their
    6x6 joint covariance of (Re, Im) pairs; ``h``/``h_cov`` and ``w21``/``w21_cov`` the ratios
    theta4/theta2 and theta4/tau2 with the 2x2 covariance of (Re, Im); ``eps`` the torque
    amplitude [N m]; ``amplitude_peak`` and ``amplitude_rms`` block C's alternatives on theta4;
    ``amplitude_inversion`` and ``phase_inversion`` the block E results.
    """

    omega: float
    mode: str
    result: FrequencyResult
    phasors: tuple[Demodulated, Demodulated, Demodulated]
    cov: np.ndarray
    h: complex
    h_cov: np.ndarray
    w21: complex
    w21_cov: np.ndarray
    eps: float
    amplitude_peak: float
    amplitude_rms: float
    amplitude_inversion: DampingInversion
    phase_inversion: DampingInversion
    extra: dict = field(default_factory=dict)
    balance: Balance | None = None  # mean force balance of jaw 4 over the block (Eq. 15)


# --------------------------------------------------------------------------- ratios






def ratio(num: complex, den: complex, cov: np.ndarray) -> tuple[complex, np.ndarray]:
    """z = num / den and the 2x2 covariance of (Re z, Im z) to first order.

    ``cov`` is the 4x4 joint covariance of (Re num, Im num, Re den, Im den).
    """
    if den == 0:
        raise ValueError("the denominator phasor is zero: no excitation at this frequency")
    z = num / den
    a, b = 1.0 / den, -num / den**2  # dz = a dN + b dD, as real 2x2 blocks (complex_matrix)
    jac = np.array([[a.real, -a.imag, b.real, -b.imag], [a.imag, a.real, b.imag, b.real]])
    return z, jac @ np.asarray(cov, float) @ jac.T


STEP_SAMPLES = 4096  # steps of a block whose median is its sampling step


def _sampling_step(t) -> float:
    """The block's sampling step [s]: the median of its first STEP_SAMPLES steps (a lost
    sample or a late one does not move it; the clock's rate does not change within a block,
    and the median of every step would cost more than the rest of a short block's ratios)."""
    steps = np.diff(np.asarray(t, dtype=float)[:STEP_SAMPLES + 1])
    k = steps.size // 2
    if steps.size % 2:  # np.median's value, by its partition, without its overhead
        return float(np.partition(steps, k)[k])
    middle = np.partition(steps, (k - 1, k))
    return float(0.5 * (middle[k - 1] + middle[k]))


def _to_ratio(z: complex, cov: np.ndarray) -> Ratio:
    mag_std, ph_std = polar_std(z, cov)
    return Ratio(float(abs(z)), float(math.atan2(z.imag, z.real)), float(mag_std), float(ph_std))


def _check_block(block: SampleBlock, name: str) -> None:
    if len(block) == 0:
        raise ValueError(f"{name}: the block is empty")
    for f in ("theta2", "theta4", "tau2"):
        if not np.all(np.isfinite(getattr(block, f))):
            raise ValueError(f"{name}: block.{f} has non-finite samples")


# --------------------------------------------------------------------------- grip


def analyse_grip(params: GripperParams, block: SampleBlock, *, batches: int = BATCHES,
                 noise: Literal["white", "batch"] = "white"):
    """Blocks A and B: the grip point and k from the settled static block.

    ``noise``: "white" (the default: the static block is held open loop, where the noise is
    the readout's own, white) takes the covariances from all the residuals about a straight
    line (n - 2 degrees of freedom); "batch" from ``batches`` batch means (correlated noise,
    ``batches - 2`` degrees of freedom, the creep test then uses the t quantile).

    Returns
    -------
    estimate : Estimate
        k [N/m] by Eq. 18, method "static".
    op : OperatingPoint
        At the mean angles, with the mean torque.
    grip : GripData
        Means and their covariance, for :func:`analyse_measurement`.
    """
    _check_block(block, "analyse_grip")
    if len(block) < 2 * batches:
        raise ValueError(f"analyse_grip: need at least {2 * batches} samples, got {len(block)}")
    if noise not in ("white", "batch"):
        raise ValueError(f"noise must be 'white' or 'batch', got {noise!r}")
    data = np.vstack([block.theta2, block.theta4, block.tau2])
    # Block A: averaging filter, with a linear trend to see whether the grip still creeps.
    mean, slope, cov, slope_cov, creep, dof = _static_trend(params, block, data, noise, batches)
    if noise == "white" and creep > CREEP_SIGMA:
        # A creeping grip's residuals about the line are the creep's curvature, not noise:
        # batch means count it as correlated noise (conservative for the corrected k).
        mean, slope, cov, slope_cov, creep, dof = _static_trend(params, block, data, "batch",
                                                                batches)
    op = operating_point_from_angles(params, mean[0], mean[1], mean[2])
    st = static_stiffness(params, mean[0], mean[1], cov[:2, :2])  # block B, Eq. 18
    udot = _udot(params, mean, slope)
    note = _k_note(params, st.k, st.std)
    if creep > CREEP_SIGMA:
        note = _join(note, f"the grip still creeps (du/dt = {udot:.3g} m/s, {creep:.0f} std): "
                     "Eq. 18 is biased; the final result corrects it with the measured c")
    estimate = Estimate("stiffness", st.k, st.std, "static", note)
    white, _ = difference_cov(data[:2])
    grip = GripData((float(mean[0]), float(mean[1]), float(mean[2])), cov, data.shape[1], batches,
                    (float(slope[0]), float(slope[1])), slope_cov[:2, :2].copy(), float(creep),
                    float(np.mean(np.diag(white))))
    return estimate, op, grip


def _udot(params: GripperParams, mean, slope) -> float:
    gt = geometry_terms(params, mean[0], mean[1])
    return float(gt.U2) * float(slope[0]) + float(gt.U4) * float(slope[1])  # Eqs. 33-34


def _static_trend(params: GripperParams, block: SampleBlock, data: np.ndarray, noise: str,
                  batches: int):
    """Means, slopes, their covariances, the creep statistic and its dof of the static block."""
    if noise == "white":
        mean, slope, cov, slope_cov = line_fit(block.t, data)
        dof = float(data.shape[1] - 2)
    else:
        mean, slope, cov, slope_cov = batch_trend(block.t, data, batches)
        dof = float(batches - 2)
    gt = geometry_terms(params, mean[0], mean[1])
    du = np.array([float(gt.U2), float(gt.U4)])  # Eqs. 33-34: du/dt = U2 w2 + U4 w4
    udot = float(du @ slope[:2])
    udot_std = math.sqrt(max(float(du @ slope_cov[:2, :2] @ du), 0.0))
    duration = float(block.t[-1] - block.t[0])
    op = operating_point_from_angles(params, mean[0], mean[1], mean[2])
    floor = 1e-9 * abs(op.u) / duration if duration > 0 else math.inf  # round-off level
    creep = _normal_equivalent(abs(udot) / max(udot_std, floor), dof)
    return mean, slope, cov, slope_cov, creep, dof


def _normal_equivalent(t_value: float, dof: float) -> float:
    """The normal deviate with the same two-sided p-value as ``t_value`` with ``dof`` dof."""
    if not math.isfinite(t_value) or dof > 1e4:
        return t_value
    # norm.isf(t.sf(t, dof)) by the special functions behind scipy.stats (the same values,
    # without importing scipy.stats)
    return float(-special.ndtri(special.stdtr(dof, -t_value)))


def _k_note(params: GripperParams, k: float, std: float) -> str:
    tip = params.tip_stiffness
    notes = []
    if k > 2 * tip:
        notes.append(
            f"k is above the jaw's tip stiffness k4/l^2 = {tip:.3g} N/m: both jaws move almost "
            "rigidly and k is hard to resolve"
        )
    if not math.isfinite(std) or std > POOR * abs(k):
        notes.append("k is not resolved: its std exceeds 30 % of the value")
    return "; ".join(notes)


# --------------------------------------------------------------------------- frequency


def analyse_frequency(
    params: GripperParams,
    op: OperatingPoint,
    block: SampleBlock,
    omega: float,
    mode: Literal["torque", "reference"],
    k_static: float,
    *,
    noise: Literal["white", "local", "readout"] | None = None,
    settle_periods: int = 0,
    readout: ReadoutConventions = INTEGRATING,
    balance: bool = True,
    inversions: bool = True,
) -> FrequencyData:
    """Lock-in, ratios and the paper's blocks C-E at one frequency (see the module docstring).

    ``readout``: the device's conventions (:mod:`instrument.readout`), which undo the
    sampled-data factor of theta4/tau2. ``balance=False`` leaves out jaw 4's block balance
    (``FrequencyData.balance`` None) and ``inversions=False`` the amplitude and phase
    inversions for c (None, branch "none") and block C's peak and rms amplitudes of theta4
    (nan): what the settling test's one-period estimates, which compare the ratios alone,
    do not need.
    """
    noise = _checked_noise(block, mode, k_static, noise, "analyse_frequency")
    # A cubic trend over a window of a few periods would be confounded with the sinusoid.
    degree = TREND_DEGREE if len(block) > 1 and periods_in(block.t, omega) >= 4 else 1
    # the balance's too; a block too short for a lock-in is refused by demodulate_many
    design = lockin_line_regressors(block.t, [omega], degree) if len(block) > 1 else None
    resid = np.empty((3, len(block)))  # the balance's noise comes from them
    gram = np.empty((3 + degree, 3 + degree))  # and its weights' projection from this
    phasors, cov = demodulate_many(
        block.t, [block.theta2, block.theta4, block.tau2], omega, drift=degree, noise=noise,
        regressors=design, residuals=resid, gram=gram,
    )
    if noise == "readout":
        phasors, cov = _exact_torque(phasors, cov)
    x2, x4, _ = phasors
    return _frequency_data(
        params, op, block, omega, mode, k_static, phasors, cov, noise=noise, degree=degree,
        readout=readout, settle_periods=settle_periods,
        balance=(_block_balance(params, block, [omega], [x2], [x4], noise, design, resid[:2],
                                gram) if balance else None),
        inversions=inversions,
        amplitude_peak=peak_amplitude(block.theta4) if inversions else math.nan,
        amplitude_rms=rms_amplitude(block.t, block.theta4, omega) if inversions else math.nan,
    )


def analyse_multisine(
    params: GripperParams,
    op: OperatingPoint,
    block: SampleBlock,
    omegas: Sequence[float],
    mode: Literal["torque", "reference"],
    k_static: float,
    *,
    noise: Literal["white", "local", "readout"] | None = None,
    settle_periods: int = 0,
    readout: ReadoutConventions = INTEGRATING,
) -> list[FrequencyData]:
    """:func:`analyse_frequency` for every line of a multisine block, in one lock-in.

    ``block`` holds a whole number of periods of the lines' common fundamental in steady
    state; the lines are demodulated together (:func:`demodulate_lines`), and each gives the
    same :class:`FrequencyData` as a stepped sine at its frequency would, in the order of
    ``omegas``. Block C's peak and rms amplitudes of theta4 mean nothing for one line of a
    sum: both are the line's lock-in amplitude. Jaw 4's mean force balance over the block is
    carried by the first line only (it is one equation of the block, not one per line).
    """
    noise = _checked_noise(block, mode, k_static, noise, "analyse_multisine")
    omegas = [float(w) for w in omegas]
    degree = TREND_DEGREE if len(block) > 1 and periods_in(block.t, min(omegas)) >= 4 else 1
    # the balance's too; a block too short for a lock-in is refused by demodulate_lines
    design = lockin_line_regressors(block.t, omegas, degree) if len(block) > 1 else None
    resid = np.empty((3, len(block)))  # the balance's noise comes from them
    p = 1 + 2 * len(omegas) + degree
    gram = np.empty((p, p))  # and its weights' projection from this
    lines, covs = demodulate_lines(
        block.t, [block.theta2, block.theta4, block.tau2], omegas, drift=degree, noise=noise,
        regressors=design, residuals=resid, gram=gram,
    )
    if noise == "readout":
        lines, covs = (list(v) for v in zip(*(_exact_torque(ln, cv)
                                               for ln, cv in zip(lines, covs, strict=True)),
                                             strict=True))
    balance = _block_balance(params, block, omegas, [ln[0] for ln in lines],
                             [ln[1] for ln in lines], noise, design, resid[:2], gram)
    out = []
    for j, (w, phasors, cov) in enumerate(zip(omegas, lines, covs, strict=True)):
        amp = phasors[1].amplitude
        out.append(_frequency_data(
            params, op, block, w, mode, k_static, phasors, cov, noise=noise,
            degree=degree + 2 * (len(omegas) - 1), readout=readout,
            settle_periods=settle_periods, balance=balance if j == 0 else None,
            amplitude_peak=amp, amplitude_rms=amp, extra={"multisine_line": j},
        ))
    return out


def _checked_noise(block: SampleBlock, mode: str, k_static, noise, where: str) -> str:
    """Refuse a bad block, mode or static k of an excitation's analysis; the noise model
    (by default "white" in torque mode, open loop, and "readout" in closed loop)."""
    _check_block(block, where)
    if mode not in ("torque", "reference"):
        raise ValueError(f"mode must be 'torque' or 'reference', got {mode!r}")
    if not isinstance(k_static, int | float | np.floating):
        raise ValueError(f"k_static must be a number [N/m], got {k_static!r}")
    if noise is None:
        return "white" if mode == "torque" else "readout"
    return noise


def _exact_torque(phasors, cov):
    """The lock-in results with no noise on the torque (rows 4-5 of ``cov``): under the
    readout noise model the recorded tau2 is the command the drive applied, and its residual
    is the loop's response to the readout noise, not an error of the record."""
    cov = np.array(cov, dtype=float)
    cov[4:6, :] = 0.0
    cov[:, 4:6] = 0.0
    x2, x4, xt = phasors
    return [x2, x4, replace(xt, cov=np.zeros((2, 2)))], cov


def _noise_dof(noise: str, n: int, p: int) -> float:
    """Degrees of freedom of the noise variance behind the phasors' covariance."""
    if noise == "white":
        return float(n - p)
    if noise == "readout":
        return 2.0 * (n - 1) / 3.0  # first differences (batch_means.difference_cov)
    return float(2 * LOCAL_BINS)


def _frequency_data(params, op, block, omega, mode, k_static, phasors, cov, *, noise, degree,
                    readout, settle_periods, balance, amplitude_peak, amplitude_rms,
                    extra=None, inversions: bool = True) -> FrequencyData:
    """Ratios and blocks C-E from the lock-in phasors of one frequency."""
    x2, x4, xt = phasors
    idx_h = [2, 3, 0, 1]  # (theta4, theta2)
    idx_w = [2, 3, 4, 5]  # (theta4, tau2)
    h, h_cov = ratio(x4.phasor, x2.phasor, cov[np.ix_(idx_h, idx_h)])
    w, w_cov = ratio(x4.phasor, xt.phasor, cov[np.ix_(idx_w, idx_w)])
    if len(block) > 1:  # back to the continuous-time W21 (H needs no correction)
        dt = _sampling_step(block.t)
        undo = complex_matrix(1.0 / sampled_data_factor(omega, dt, readout))
        w = complex(np.array([w.real, w.imag]) @ undo.T @ np.array([1.0, 1j]))
        w_cov = undo @ w_cov @ undo.T
    eps = xt.amplitude  # torque amplitude (exactly eps in torque mode)
    w_ratio, h_ratio = _to_ratio(w, w_cov), _to_ratio(h, h_cov)
    hint_std = None
    if not inversions:
        amp = ph = DampingInversion(None, (), (), "none", False, (),
                                    "no inversion: a one-period estimate of the ratios")
    elif math.isfinite(k_static) and k_static > 0 and math.isfinite(w_ratio.magnitude):
        # Blocks C-D: M(omega) = |theta4| / eps = |W21| (Eq. 49); block E at k_static.
        amp = damping_from_magnitude(params, op, k_static, omega, w_ratio.magnitude)
        if amp.value is not None:
            slope = _magnitude_slope(params, op, k_static, omega, amp.value)
            hint_std = w_ratio.magnitude_std / abs(slope) if slope != 0 else math.inf
        ph = damping_from_phase(params, op, k_static, omega, h_ratio.phase, quantity="h",
                                hint=amp.value, hint_std=hint_std)
    else:  # no usable static k: the inversions need one, the direct estimator does not
        why = f"no inversion: the static k ({k_static!r} N/m) is not a positive stiffness"
        amp = ph = DampingInversion(None, (), (), "none", False, (), why)
    result = FrequencyResult(
        omega=float(omega),
        theta4_over_tau2=w_ratio,
        theta4_over_theta2=h_ratio,
        damping_from_amplitude=amp.value,
        damping_from_phase=ph.value,
        phase_branch=ph.branch,
        amplitude_theta4=float(x4.amplitude),
        settle_periods=int(settle_periods),
    )
    return FrequencyData(
        balance=balance,
        omega=float(omega), mode=mode, result=result, phasors=(x2, x4, xt), cov=cov,
        h=complex(h), h_cov=h_cov, w21=complex(w), w21_cov=w_cov, eps=float(eps),
        amplitude_peak=float(amplitude_peak), amplitude_rms=float(amplitude_rms),
        amplitude_inversion=amp, phase_inversion=ph,
        extra={"noise": noise, "damping_from_amplitude_std": hint_std,
               "noise_dof": _noise_dof(noise, len(block), 3 + degree), **(extra or {})},
    )


def _block_balance(params: GripperParams, block: SampleBlock, omegas: Sequence[float],
                   x2s: Sequence[Demodulated], x4s: Sequence[Demodulated], noise: str,
                   design: np.ndarray, resid: np.ndarray, gram: np.ndarray | None = None,
                   batches: int = BATCHES) -> Balance | None:
    """Jaw 4's mean force balance over the block; None if the block is too short for it.

    ``omegas`` are the excited lines (one for a stepped sine), ``x2s``/``x4s`` their lock-in
    results of theta2 and theta4 (sharing the offset and the trend). The noise behind it is
    estimated from all the lock-in residuals (``noise="white"``: open loop), from their first
    differences (``"readout"``: closed loop, where the balance holds for the motion the loop
    adds and only the readout noise disturbs it) or from their batch means with the degrees
    of freedom the lock-in left them (``"local"``); :func:`block_balance` propagates it.
    ``design`` holds the lock-in's regressors (:func:`lockin_line_regressors` of the block),
    ``resid`` the lock-in's residuals of theta2 and theta4 (2, n), ``gram`` its
    ``design @ design.T`` if at hand.
    """
    t = np.asarray(block.t, float)
    if t.size < 2 * batches:
        return None
    degree = len(x2s[0].trend)
    rate_map = lockin_rate_map(omegas, degree, 0.5 * (t[-1] - t[0]))
    coefs = [np.array([ds[0].offset, *(v for d in ds for v in (d.phasor.real, -d.phasor.imag)),
                       *ds[0].trend]) for ds in (x2s, x4s)]
    if noise == "readout":
        noise_cov, _ = difference_cov(resid)
    else:
        noise_cov, _ = residual_cov(resid, design, "white" if noise == "white" else "batch",
                                    batches)
    return block_balance(params, block.theta2, block.theta4, coefs[0], coefs[1], design,
                         rate_map, noise_cov, gram=gram)


def _magnitude_slope(params, op, k, omega, c) -> float:
    """d|W21|/dc at c (central difference in log c)."""
    hrel = 1e-5
    zp = abs(complex(response(params, op, k, omega, c * (1 + hrel))))
    zm = abs(complex(response(params, op, k, omega, c * (1 - hrel))))
    return (zp - zm) / (2 * hrel * c)


# --------------------------------------------------------------------------- result


def analyse_measurement(
    params: GripperParams,
    k_estimate: Estimate,
    op: OperatingPoint,
    per_frequency: Sequence[FrequencyData],
    *,
    grip: GripData | None = None,
    geometry=None,
    finite_amplitude: bool = True,
    values_only: bool = False,
    known_spectrum: Sequence[SpectrumPoint] = (),
    joint_starts: Mapping[str, float] | None = None,
    h_shift: np.ndarray | None = None,
) -> MeasurementResult:
    """Best k and c with their std and method, every estimate beside them, the spectrum.

    ``grip`` (from :func:`analyse_grip`) propagates the grip point's uncertainty into the
    direct fit; without it the grip angles are taken as exact. ``finite_amplitude``: the
    blocks were recorded on the gripper itself (simulated or real: the nonlinear plant at a
    finite excitation), so the direct fit's H is corrected for the linearization's error
    (:func:`_with_model_error`); False for data generated from the linearized model, which has
    no such error (the model-error std is added either way). ``values_only``: every value is
    the same, but only the stds that the values depend on are computed (the direct fit leaves
    out the grip angles' propagation, the joint fits k's, the spectrum points carry nan stds,
    :func:`spectrum_points`); which estimate is the best one may then differ, so callers read
    estimates by their method. For callers that read only values (the uncertainty budget's
    re-analyses). ``known_spectrum``: the spectrum of an earlier analysis of the same record
    with fewer frequencies (a stepped sine's after its previous frequency), whose points are
    kept (:func:`spectrum_points`' ``known``). ``joint_starts``: by method ("amplitude",
    "phase"), a c [N s/m] at which that joint fit starts instead of searching its grid
    (:func:`~instrument.estimators.joint_damping`'s ``start``): the budget's re-analyses
    stay in the basin the measurement found. ``h_shift``: per frequency, the linearization's
    error by which the direct fit's H is corrected, held as given instead of estimated at
    this analysis' own uncorrected fit (:func:`linearisation_shift`); with ``values_only``
    only the corrected fit is made. The budget's re-analyses hold the measurement's: its
    change with the device's parameters is of second order (docs/uncertainty.md).
    """
    per = list(per_frequency)
    if not per:
        return MeasurementResult(k_estimate, None, op, [], [k_estimate])
    if h_shift is not None:
        h_shift = np.asarray(h_shift, dtype=complex)
        if h_shift.shape != (len(per),) or not np.all(np.isfinite(h_shift)):
            raise ValueError(f"h_shift must be {len(per)} finite complex numbers, one per "
                             f"frequency, got shape {h_shift.shape}")
    spectrum = spectrum_points(params, op, per, grip.angle_cov if grip is not None else None,
                               geometry, values_only=values_only, known=known_spectrum)
    omega = np.array([fd.omega for fd in per])
    balances = _balances(params, per, grip)
    fit = None
    if values_only and h_shift is not None and finite_amplitude:  # the corrected fit alone
        fit = _direct(params, op, per, grip, balances, h_shift=h_shift, op_std=False)
    if fit is None:
        # the grip angles' propagation only in the fit whose covariance is kept
        fit = _direct(params, op, per, grip, balances, op_std=False)
        if fit is not None:
            fit = _with_model_error(params, op, per, grip, balances, fit,
                                    correct=finite_amplitude, op_std=not values_only,
                                    h_shift=h_shift)
    if fit is not None and grip is not None and grip.creep_sigma > CREEP_SIGMA:
        k_estimate = _creep_corrected(params, grip, fit, k_estimate)
    estimates = [k_estimate]
    best_k = k_estimate
    c_best = None
    if fit is not None:
        k_dir = Estimate("stiffness", fit.k, fit.k_std, "direct", _k_note(params, fit.k, fit.k_std))
        misfit = (f"misfit chi2/dof = {fit.chi2 / fit.dof:.3g}: std widened accordingly"
                  if fit.scale > 1 else "")
        k_dir = Estimate("stiffness", fit.k, fit.k_std, "direct",
                         _join(k_dir.note, misfit))
        c_dir = Estimate("damping", fit.c, fit.c_std, "direct",
                         _join(_c_note(fit.k, fit.c, fit.c_std, omega), misfit))
        estimates += [k_dir, c_dir]
        static_ok = math.isfinite(k_estimate.value) and k_estimate.value > 0
        if not static_ok or (math.isfinite(fit.k_std) and fit.k_std < k_estimate.std):
            why = "more precise than" if static_ok else "taken instead of"
            best_k = Estimate("stiffness", fit.k, fit.k_std, "direct",
                              _join(k_dir.note, f"{why} the static estimate "
                                    f"({k_estimate.value:.4g} ± {k_estimate.std:.2g} N/m)"))
        c_best = c_dir
    hint = fit.c if fit is not None and fit.c > 0 else None
    k_std = k_estimate.std if math.isfinite(k_estimate.std) and not values_only else 0.0
    for observable in ("magnitude", "phase"):
        start = (joint_starts or {}).get(_method(observable))
        estimates.append(joint_estimate(params, op, k_estimate, per, observable, k_std=k_std,
                                        hint=hint, start=start))
    if c_best is None:
        c_best = next((e for e in estimates if e.method == "amplitude"), None)
    return MeasurementResult(best_k, c_best, op, [fd.result for fd in per], estimates,
                             spectrum=spectrum)


def joint_estimate(params: GripperParams, op: OperatingPoint, k_estimate: Estimate,
                   per_frequency: Sequence[FrequencyData], observable: str, *,
                   k_std: float = 0.0, hint: float | None = None,
                   start: float | None = None) -> Estimate:
    """The amplitude (``observable="magnitude"``: |W21|) or phase (arg H) estimate of c over
    every frequency at the static k (:func:`~instrument.estimators.joint_damping`), as
    :func:`analyse_measurement` reports it; nan with a note where it cannot be had."""
    per = list(per_frequency)
    method = _method(observable)
    if not (math.isfinite(k_estimate.value) and k_estimate.value > 0):
        return Estimate("damping", math.nan, math.inf, method, "needs a positive static k")
    if observable == "magnitude":
        quantity = "w21"
        values = [fd.result.theta4_over_tau2.magnitude for fd in per]
        stds = [fd.result.theta4_over_tau2.magnitude_std for fd in per]
    else:
        quantity = "h"
        values = [fd.result.theta4_over_theta2.phase for fd in per]
        stds = [fd.result.theta4_over_theta2.phase_std for fd in per]
    omega = np.array([fd.omega for fd in per])
    try:
        jf = joint_damping(params, op, k_estimate.value, omega, values, stds,
                           observable=observable, quantity=quantity, k_std=k_std, hint=hint,
                           start=start)
    except ValueError as exc:
        return Estimate("damping", math.nan, math.inf, method, str(exc))
    note = _join(jf.note, _c_note(k_estimate.value, jf.c, jf.std, omega))
    return Estimate("damping", float(jf.c), float(jf.std), method, note)


def with_crb(result: MeasurementResult, params: GripperParams, config,
             per_frequency: Sequence[FrequencyData], grip: GripData | None, rate_hz: float
             ) -> MeasurementResult:
    """``result`` with the Cramér-Rao bound of the design actually used on each k and c.

    The bound (:func:`instrument.fisher.cramer_rao`, torque amplitudes unknown) is computed at
    the estimated (k, c), for the frequencies, whole periods and torque amplitudes measured,
    the lines of one multisine record sharing its means (``extra["multisine_line"]`` 0 opens
    a record), the static block's length, and the readout noise per sample estimated from the static
    block's residuals (held open loop: the readout's own white noise) — the same for a
    simulated and a hardware device. Without an estimate of c, a positive k, a static block or
    any noise (an ideal, noise-free device) the result is returned unchanged (``crb`` None).
    """
    k, c = result.stiffness, result.damping
    per = list(per_frequency)
    if (grip is None or c is None or not per or not (k.resolved and c.resolved)
            or k.value <= 0 or c.value <= 0):
        return result
    noise_var = grip.noise_var  # per sample [rad^2]
    if not math.isfinite(noise_var):  # a GripData built without it: the means' covariance
        noise_var = float(np.mean(np.diag(grip.angle_cov))) * grip.n
    if not (math.isfinite(noise_var) and noise_var > 0):
        return result
    omega = [fd.omega for fd in per]
    # The lines of one multisine record (line 0 opens it) share its means.
    records = list(np.cumsum([fd.extra.get("multisine_line", 0) == 0 for fd in per]))
    periods = [fd.phasors[0].n * fd.omega / (2 * math.pi * rate_hz) for fd in per]
    try:
        bound = cramer_rao(params, KelvinVoigt(k.value, c.value), config, math.sqrt(noise_var),
                           rate_hz=rate_hz, grip_torque=result.operating_point.tau2,
                           frequencies=omega, periods=periods,
                           amplitudes=[fd.eps for fd in per], static_samples=grip.n,
                           records=records)
    except (ValueError, np.linalg.LinAlgError):
        return result
    crb = {"stiffness": float(math.sqrt(max(bound[0, 0], 0.0))),
           "damping": float(math.sqrt(max(bound[1, 1], 0.0)))}

    def fill(e: Estimate | None) -> Estimate | None:
        return None if e is None else replace(e, crb=crb[e.quantity])

    return replace(result, stiffness=fill(k), damping=fill(c),
                   estimates=[fill(e) for e in result.estimates])


def _creep_corrected(params: GripperParams, grip: GripData, fit: DirectFit, k_estimate: Estimate
                     ) -> Estimate:
    """The static k of a creeping grip, corrected with the direct c (Eqs. 13, 15)."""
    cov = np.zeros((5, 5))
    cov[:2, :2] = grip.angle_cov
    cov[2:4, 2:4] = grip.rate_cov
    cov[4, 4] = fit.c_std**2
    try:
        st = creep_corrected_stiffness(params, grip.mean[0], grip.mean[1], grip.rates[0],
                                       grip.rates[1], fit.c, cov)
    except ValueError:
        return k_estimate
    note = _join(_k_note(params, st.k, st.std),
                 f"corrected for the creep of the grip with c = {fit.c:.3g} N s/m "
                 f"(Eq. 18 alone gave {k_estimate.value:.4g} N/m)")
    return Estimate("stiffness", st.k, st.std, "static", note)


def _method(observable: str) -> str:
    return "amplitude" if observable == "magnitude" else "phase"


def linearisation_shift(params: GripperParams, op: OperatingPoint,
                        per_frequency: Sequence[FrequencyData], grip: GripData | None = None
                        ) -> np.ndarray | None:
    """The linearization's error of H (complex, per frequency) by which
    :func:`analyse_measurement` corrects the direct fit of these data: estimated at their
    uncorrected direct fit; None where there is none (no direct fit, or no finite error)."""
    per = list(per_frequency)
    if not per:
        return None
    fit = _direct(params, op, per, grip, _balances(params, per, grip), op_std=False)
    return None if fit is None else _linearisation_error(params, op, per, fit)


def _linearisation_error(params, op, per, fit: DirectFit) -> np.ndarray | None:
    """:func:`linearisation_error` at the fit's (k, c) on the measured orbits; None if it is
    not finite or cannot be had."""
    omega = np.array([fd.omega for fd in per])
    try:
        dh = linearisation_error(params, op, fit.k, fit.c, omega,
                                 [fd.phasors[0].phasor for fd in per],
                                 [fd.phasors[1].phasor for fd in per])
    except (ValueError, FloatingPointError):
        return None
    return dh if np.all(np.isfinite(dh)) else None


def _with_model_error(params, op, per, grip, balances, fit: DirectFit, *, correct: bool = True,
                      op_std: bool = True, h_shift: np.ndarray | None = None
                      ) -> DirectFit | None:
    """The fit corrected for the linearization's error, that error's std in its covariance.

    ``fit`` is the uncorrected fit without the grip angles' propagation (its values are the
    same); the returned fit has it if ``op_std``. ``h_shift``: the error held as given
    (:func:`analyse_measurement`), else estimated at ``fit``.

    H is corrected by :func:`linearisation_error` (an O(eps^2) estimate of the describing
    function's departure from the linear H) and the fit redone: with ``correct`` its (k, c)
    are the estimate (docs/estimation.md: uncorrected, the departure biases c). The change
    the correction makes, times MODEL_ERROR_FACTOR, is the model-error std (the estimate is
    good to a factor 0.5-2); its outer product is added to the covariance. Without ``correct`` (data of the linearized model) only the std is
    added.
    """
    def uncorrected() -> DirectFit | None:
        return _direct(params, op, per, grip, balances, op_std=True) if op_std else fit

    dh = _linearisation_error(params, op, per, fit) if h_shift is None else h_shift
    if dh is None:
        return uncorrected()
    shifted = _direct(params, op, per, grip, balances, h_shift=dh, op_std=op_std and correct)
    if shifted is None:
        return uncorrected()
    delta = MODEL_ERROR_FACTOR * np.array([shifted.k - fit.k, shifted.c - fit.c])
    model_cov = np.outer(delta, delta)
    base = shifted if correct else uncorrected()
    if base is None:
        return None
    return replace(base, cov=base.cov + model_cov, model_cov=model_cov)


def _balances(params, per, grip) -> tuple[Balance, ...]:
    """The mean force balances of the direct fit: the static block's (from the grip, if
    any) and every excitation block's."""
    balances = [fd.balance for fd in per if fd.balance is not None]
    if grip is not None:
        rate_cov = grip.rate_cov if grip.rate_cov is not None else np.zeros((2, 2))
        balances.insert(0, static_balance(params, grip.mean[0], grip.mean[1], grip.rates[0],
                                          grip.rates[1], grip.angle_cov, rate_cov))
    return tuple(balances)


def _direct(params, op, per, grip, balances, h_shift=None, *, op_std: bool = True
            ) -> DirectFit | None:
    """The direct fit: jaw 4's equation at every frequency (H) and at zero (``balances``,
    :func:`_balances`). ``h_shift`` is subtracted from the measured H (the linearization's
    error, :func:`_with_model_error`). ``op_std=False`` leaves the grip angles' uncertainty
    out of the covariance (the values are the same)."""
    omega = np.array([fd.omega for fd in per])
    h = np.array([fd.h for fd in per])
    if h_shift is not None:
        h = h - np.asarray(h_shift, dtype=complex)
    noise_dof = min((fd.extra.get("noise_dof", math.inf) for fd in per), default=math.inf)
    h_cov = np.array([fd.h_cov for fd in per])
    try:
        return direct_estimate(params, op, omega, h, h_cov,
                               op_cov=None if grip is None or not op_std else grip.angle_cov,
                               balances=balances, noise_dof=noise_dof)
    except (ValueError, np.linalg.LinAlgError):
        return None


def _c_note(k: float, c: float, std: float, omega: np.ndarray) -> str:
    if math.isfinite(std) and std <= POOR * abs(c):
        return ""
    wc_lo, wc_hi = float(np.min(omega)) * abs(c) / k, float(np.max(omega)) * abs(c) / k
    if wc_hi < 0.05:
        why = (f"the damping force c omega is small next to k at these frequencies "
               f"(omega c / k <= {wc_hi:.2g}); higher frequencies would resolve it")
    elif wc_lo > 20:
        why = (f"the sample is nearly rigid at these frequencies (omega c / k >= {wc_lo:.2g}); "
               "lower frequencies would resolve it")
    else:
        why = "its std exceeds 30 % of the value"
    return f"c is not resolved: {why}"


def _join(*parts: str) -> str:
    return "; ".join(p for p in parts if p)
