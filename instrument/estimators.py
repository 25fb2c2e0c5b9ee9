"""Estimators of k and c with propagated uncertainties.

- :func:`static_stiffness` (block B of the paper): k from the mean grip angles by Eq. 18,
  its std propagated from the angles' covariance through a numerical gradient.
- :func:`creep_corrected_stiffness`: the same balance for a grip that still creeps (a slow
  sample: c / k of tens of seconds), with the measured angular rates and a known c.
- :func:`direct_estimate`: the direct estimator. The second linearized equation (Eq. 38)

  .. math:: (b_{41} s + b_{40}) + (a_{42} s^2 + a_{41} s + a_{40})\\,H(s) = 0

  is affine in (k, c) (the coefficients of Eqs. 37-38 are), so with the measured
  H = delta theta4 / delta theta2 at s = i omega it reads k g_k + c g_c = r, two real
  equations per frequency. Several frequencies give a weighted least squares whose weights
  come from the covariance of H mapped through dq/dH = p4(i omega) (errors in variables to
  first order, "effective variance"), iterated because p4 depends on (k, c). The same
  equation at zero frequency, jaw 4's force balance averaged over a block (:class:`Balance`,
  exact for the nonlinear plant), adds one row per block and carries most of the
  information on k. A misfit
  larger than noise explains widens the covariance (:func:`mismatch_scale`).
- :func:`joint_damping`: c at known k from several frequencies at once, by least squares on
  the amplitudes |W21| (the paper's blocks C-E, jointly) or on the phases.

All functions are pure; k in N/m, c in N s/m, omega in rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .equilibrium import OperatingPoint, operating_point_from_angles, stiffness_from_angles
from .inversion import C_BRACKET, Observable, Quantity, response
from .linearization import coefficients, geometry_terms
from .params import GripperParams, KelvinVoigt

__all__ = [
    "StaticStiffness",
    "static_stiffness",
    "creep_corrected_stiffness",
    "DirectTerms",
    "direct_terms",
    "DirectFit",
    "direct_estimate",
    "Balance",
    "static_balance",
    "block_balance",
    "JointFit",
    "joint_damping",
    "complex_matrix",
    "mismatch_scale",
]


def complex_matrix(z: complex) -> np.ndarray:
    """The real 2x2 matrix of multiplication by ``z`` on (Re, Im)."""
    return np.array([[z.real, -z.imag], [z.imag, z.real]])


# --------------------------------------------------------------------------- block B


@dataclass(frozen=True)
class StaticStiffness:
    """k from the grip angles (Eq. 18) with its propagated std."""

    k: float  # [N/m]
    std: float  # [N/m], one sigma
    gradient: tuple[float, float]  # dk/dtheta2, dk/dtheta4 [N/m/rad]


def static_stiffness(params: GripperParams, theta2: float, theta4: float,
                     cov: np.ndarray | None = None) -> StaticStiffness:
    """Block B: k = k4 theta4 / (l sin(theta4~ - theta3) u) (Eq. 18), std by linear propagation.

    Parameters
    ----------
    params : GripperParams
    theta2, theta4 : float
        Mean jaw rotations at the grip [rad].
    cov : array_like, shape (2, 2), optional
        Covariance of (theta2, theta4) means [rad^2]; None means exact angles (std 0).

    Notes
    -----
    When k is far above the jaw's tip stiffness k4/l^2 (0.134 N/m here), both jaws move
    almost rigidly, u is the small difference of two close rotations and the gradient is
    large: the std grows accordingly (it is not clipped).
    """
    for name, v in (("theta2", theta2), ("theta4", theta4)):
        if not isinstance(v, int | float | np.floating) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    k = float(stiffness_from_angles(params, theta2, theta4))  # Eq. 18
    if not math.isfinite(k):
        raise ValueError("k is undefined at these angles: the sample is not deformed")
    grad = []
    for i in range(2):
        x = [float(theta2), float(theta4)]
        h = 1e-5 * abs(x[i]) + 1e-12
        xp, xm = list(x), list(x)
        xp[i] += h
        xm[i] -= h
        grad.append(
            (float(stiffness_from_angles(params, *xp)) - float(stiffness_from_angles(params, *xm)))
            / (2 * h)
        )
    g = np.array(grad)
    if cov is None:
        std = 0.0
    else:
        cov = np.asarray(cov, dtype=float)
        if cov.shape != (2, 2):
            raise ValueError("cov must be the 2x2 covariance of (theta2, theta4)")
        std = math.sqrt(max(float(g @ cov @ g), 0.0))
    return StaticStiffness(k, std, (grad[0], grad[1]))


def creep_corrected_stiffness(params: GripperParams, theta2: float, theta4: float, rate2: float,
                              rate4: float, c: float, cov: np.ndarray | None = None
                              ) -> StaticStiffness:
    r"""k from the jaw-4 balance of a grip that is still creeping (Eqs. 13, 15, quasi-static).

    With tau4 = 0 and the jaw's inertia negligible at the creep's time scale, Eq. 15 gives
    F l sin(theta4~ - theta3) = c4 dtheta4/dt + k4 theta4 with F = k u + c du/dt, so

    .. math::  k = \frac{(c_4 \dot\theta_4 + k_4 \theta_4) / (l \sin(\tilde\theta_4 -
               \theta_3)) - c\,\dot u}{u}, \qquad
               \dot u = \frac{\partial u}{\partial\theta_2}\dot\theta_2
               + \frac{\partial u}{\partial\theta_4}\dot\theta_4

    which is Eq. 18 when the rates vanish. ``cov`` is the 5x5 covariance of
    (theta2, theta4, rate2, rate4, c); the std follows from a numerical gradient.
    """
    x0 = np.array([theta2, theta4, rate2, rate4, c], dtype=float)
    if not np.all(np.isfinite(x0)):
        raise ValueError("angles, rates and c must be finite")

    def k_of(x: np.ndarray) -> float:
        gt = geometry_terms(params, x[0], x[1])
        udot = gt.U2 * x[2] + gt.U4 * x[3]  # Eqs. 13, 33-34
        force = (params.hinge_damping * x[3] + params.hinge_stiffness * x[1]) / (
            gt.l * gt.s4)  # Eq. 15 with tau4 = 0 and I4 theta4'' neglected
        return float((force - x[4] * udot) / gt.u0)

    k = k_of(x0)
    if not math.isfinite(k):
        raise ValueError("k is undefined at these angles: the sample is not deformed")
    grad = np.zeros(5)
    for i in range(5):
        h = 1e-6 * abs(x0[i]) + (1e-12 if i < 2 else 1e-15)
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        grad[i] = (k_of(xp) - k_of(xm)) / (2 * h)
    std = 0.0
    if cov is not None:
        cov = np.asarray(cov, dtype=float)
        if cov.shape != (5, 5):
            raise ValueError("cov must be the 5x5 covariance of (theta2, theta4, rate2, rate4, c)")
        std = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return StaticStiffness(k, std, (float(grad[0]), float(grad[1])))


# --------------------------------------------------------------------------- direct


def mismatch_scale(chi2: float, dof: int) -> float:
    """Variance factor for a fit whose misfit is significant (Birge ratio), else 1.

    ``chi2 / dof`` when chi2 exceeds ``dof + 3 sqrt(2 dof)`` (pure noise does so about 1 % of
    the time): the residuals then say the model does not describe the data to within the
    noise (nonlinearity, drift, a wrong noise model), and the std is widened to match.
    """
    if dof <= 0 or not math.isfinite(chi2):
        return 1.0
    if chi2 > dof + 3.0 * math.sqrt(2.0 * dof):
        return chi2 / dof
    return 1.0


@dataclass(frozen=True)
class DirectTerms:
    """The second row of Eq. 38 split as k g_k + c g_c = r, and p4's parts.

    ``p4 = p0 + k pk + c pc`` is a42 s^2 + a41 s + a40 at s = i omega; every field is a
    complex array over the frequencies.
    """

    gk: np.ndarray
    gc: np.ndarray
    r: np.ndarray
    p0: np.ndarray
    pk: np.ndarray
    pc: np.ndarray

    def p4(self, k: float, c: float) -> np.ndarray:
        """d(residual)/dH = a42 s^2 + a41 s + a40 at (k, c)."""
        return self.p0 + k * self.pk + c * self.pc


def _row_parts(params: GripperParams, op: OperatingPoint, s: np.ndarray):
    """Affine parts of q4 = b41 s + b40 and p4 = a42 s^2 + a41 s + a40 in (k, c) (Eq. 38)."""
    c00 = coefficients(params, KelvinVoigt(0.0, 0.0), op)
    c10 = coefficients(params, KelvinVoigt(1.0, 0.0), op)
    c01 = coefficients(params, KelvinVoigt(0.0, 1.0), op)
    p0 = (c00.a42 * s + c00.a41) * s + c00.a40  # Eq. 38: I4 s^2 + c4 s + k4 at k = c = 0
    pk = c10.a40 - c00.a40  # Eq. 38: d a40 / dk
    pc = (c01.a41 - c00.a41) * s  # Eq. 38: s d a41 / dc
    qk = c10.b40 - c00.b40  # Eq. 38: d b40 / dk (b40 = b41 = 0 at k = c = 0)
    qc = (c01.b41 - c00.b41) * s  # Eq. 38: s d b41 / dc
    return p0, pk, pc, qk, qc


def direct_terms(params: GripperParams, op: OperatingPoint, omega, h) -> DirectTerms:
    """Split (b41 s + b40) + (a42 s^2 + a41 s + a40) H = 0 into k g_k + c g_c = r (Eq. 38)."""
    s = 1j * np.asarray(omega, dtype=float)
    h = np.asarray(h, dtype=complex)
    p0, pk, pc, qk, qc = _row_parts(params, op, s)
    return DirectTerms(gk=qk + pk * h, gc=qc + pc * h, r=-p0 * h, p0=p0 + 0 * h, pk=pk + 0 * h,
                       pc=pc + 0 * h)


@dataclass(frozen=True)
class DirectFit:
    """(k, c) from the direct estimator with their covariance.

    ``cov`` includes the propagated covariance of the operating point if one was given;
    ``chi2`` is the weighted residual sum (``dof`` = 2 n_freq + n_balances - 2 degrees of
    freedom).
    """

    k: float  # [N/m]
    c: float  # [N s/m]
    cov: np.ndarray  # 2x2, [(N/m)^2, N/m N s/m; ..., (N s/m)^2]
    chi2: float
    dof: int
    iterations: int
    scale: float = 1.0  # factor applied to cov for a significant misfit (see mismatch_scale)

    @property
    def k_std(self) -> float:
        return math.sqrt(max(self.cov[0, 0], 0.0))

    @property
    def c_std(self) -> float:
        return math.sqrt(max(self.cov[1, 1], 0.0))


@dataclass(frozen=True)
class Balance:
    """The mean force balance of jaw 4 over one block: k A + c B = R (Eq. 15, averaged).

    With tau4 = 0, Eq. 15 averaged over a block in steady state (whole periods, or a static
    grip) is exactly ``k <u l s4> + c <du/dt l s4> = <k4 theta4 + c4 dtheta4/dt + I4 theta4''>``
    (s4 = sin(theta4~ - theta3)), the nonlinear form of Eq. 18: no linearization, no torque.
    ``a_grad`` is dA/d(mean theta2, mean theta4) [m^2/rad], ``mean_cov`` the covariance of the
    block's mean angles; ``b_grad`` dB/d(rate2, rate4) [m^2/rad], ``rate_cov`` the covariance
    of the block's mean angular rates. The inertia term averages to zero and is left out.
    """

    A: float  # <u l s4> [m^2]
    B: float  # <du/dt l s4> [m^2/s]
    R: float  # <k4 theta4 + c4 dtheta4/dt> [N m]
    a_grad: np.ndarray
    mean_cov: np.ndarray
    b_grad: np.ndarray
    rate_cov: np.ndarray

    def variance(self, params: GripperParams, k: float, c: float) -> float:
        """Variance of the residual k A + c B - R at (k, c) [N^2 m^2]."""
        w_mean = k * self.a_grad - np.array([0.0, params.hinge_stiffness])
        w_rate = c * self.b_grad - np.array([0.0, params.hinge_damping])
        return float(w_mean @ self.mean_cov @ w_mean + w_rate @ self.rate_cov @ w_rate)


def _arm(params: GripperParams, theta2, theta4):
    """u l s4 and its ingredients at rotations (floats or arrays)."""
    gt = geometry_terms(params, theta2, theta4)
    return gt.u0 * gt.l * gt.s4, gt


def _arm_grad(params: GripperParams, theta2: float, theta4: float) -> np.ndarray:
    grad = np.zeros(2)
    for i in range(2):
        x = np.array([theta2, theta4], dtype=float)
        h = 1e-6 * abs(x[i]) + 1e-12
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        grad[i] = (float(_arm(params, *xp)[0]) - float(_arm(params, *xm)[0])) / (2 * h)
    return grad


def static_balance(params: GripperParams, theta2: float, theta4: float, rate2: float, rate4: float,
                   mean_cov: np.ndarray, rate_cov: np.ndarray) -> Balance:
    """:class:`Balance` of a held grip from its mean angles and rates (Eqs. 13, 15, 18)."""
    arm, gt = _arm(params, theta2, theta4)
    b_grad = gt.l * float(gt.s4) * np.array([float(gt.U2), float(gt.U4)])  # Eq. 13
    return Balance(
        A=float(arm), B=float(b_grad @ np.array([rate2, rate4])),
        R=params.hinge_stiffness * theta4 + params.hinge_damping * rate4,
        a_grad=_arm_grad(params, theta2, theta4), mean_cov=np.asarray(mean_cov, float),
        b_grad=b_grad, rate_cov=np.asarray(rate_cov, float),
    )


def block_balance(params: GripperParams, theta2, theta4, fitted2, fitted4, rates2, rates4,
                  mean_cov: np.ndarray, rate_cov: np.ndarray) -> Balance:
    """:class:`Balance` of a block of samples in periodic steady state.

    ``theta2``, ``theta4``: the measured samples (A and R are their exact means);
    ``fitted2``, ``fitted4`` and ``rates2``, ``rates4``: the fitted (noise-free) trajectories
    and their time derivatives, used for B = <du/dt l s4> (a derivative of the raw samples
    would be all noise). Covariances as in :class:`Balance`.
    """
    arm, _ = _arm(params, np.asarray(theta2, float), np.asarray(theta4, float))
    _, gtf = _arm(params, np.asarray(fitted2, float), np.asarray(fitted4, float))
    udot = gtf.U2 * np.asarray(rates2, float) + gtf.U4 * np.asarray(rates4, float)  # Eq. 13
    m2, m4 = float(np.mean(theta2)), float(np.mean(theta4))
    _, gt = _arm(params, m2, m4)
    b_grad = gt.l * float(gt.s4) * np.array([float(gt.U2), float(gt.U4)])
    return Balance(
        A=float(np.mean(arm)), B=float(np.mean(udot * gtf.l * gtf.s4)),
        R=params.hinge_stiffness * m4 + params.hinge_damping * float(np.mean(rates4)),
        a_grad=_arm_grad(params, m2, m4), mean_cov=np.asarray(mean_cov, float),
        b_grad=b_grad, rate_cov=np.asarray(rate_cov, float),
    )


def _solve(terms: DirectTerms, h_cov: np.ndarray, theta: np.ndarray | None,
           balances: tuple = (), params: GripperParams | None = None):
    """One weighted least-squares solve; weights from p4 at ``theta`` (None: unweighted)."""
    n = terms.gk.size
    rows, rhs, whit = [], [], []
    for bal in balances:
        var = bal.variance(params, theta[0], theta[1]) if theta is not None else 0.0
        w = 1.0 / math.sqrt(var) if var > 0 and math.isfinite(var) else 1.0 / max(abs(bal.R), 1e-300)
        rows.append(w * np.array([[bal.A, bal.B]]))
        rhs.append(np.array([w * bal.R]))
    for j in range(n):
        a = np.array([[terms.gk[j].real, terms.gc[j].real], [terms.gk[j].imag, terms.gc[j].imag]])
        b = np.array([terms.r[j].real, terms.r[j].imag])
        if theta is None:
            w = np.eye(2) / max(abs(terms.p0[j]), 1e-300)
        else:
            p4 = complex(terms.p4(theta[0], theta[1])[j])
            m = complex_matrix(p4)
            cov_e = m @ h_cov[j] @ m.T  # errors in variables: de = p4 dH
            scale = np.trace(cov_e)
            if scale <= 0 or not math.isfinite(scale):
                w = np.eye(2) / max(abs(p4), 1e-300)
            else:
                cov_e = cov_e + 1e-12 * scale * np.eye(2)
                w = np.linalg.cholesky(np.linalg.inv(cov_e)).T  # whitening: w^T w = cov_e^-1
        rows.append(w @ a)
        rhs.append(w @ b)
        whit.append(w)
    a_w = np.vstack(rows)
    b_w = np.concatenate(rhs)
    colscale = np.maximum(np.linalg.norm(a_w, axis=0), 1e-300)
    sol, *_ = np.linalg.lstsq(a_w / colscale, b_w, rcond=None)
    theta_new = sol / colscale
    resid = b_w - a_w @ theta_new
    return theta_new, a_w, float(resid @ resid)


def direct_estimate(
    params: GripperParams,
    op: OperatingPoint,
    omega,
    h,
    h_cov,
    *,
    op_cov: np.ndarray | None = None,
    balances: tuple[Balance, ...] = (),
    iterations: int = 3,
) -> DirectFit:
    """k and c jointly from H = delta theta4 / delta theta2 at one or several frequencies.

    Parameters
    ----------
    params, op : GripperParams, OperatingPoint
        The gripper and the grip point (its angles set the geometry of Eq. 38).
    omega : array_like, shape (n,)
        Frequencies [rad/s].
    h : array_like of complex, shape (n,)
        Measured H(i omega).
    h_cov : array_like, shape (n, 2, 2)
        Covariance of (Re H, Im H) at each frequency (zeros for exact data).
    op_cov : array_like, shape (2, 2), optional
        Covariance of the grip angles (theta2, theta4); propagated through a numerical
        Jacobian of the estimate (the H are independent of it).
    balances : sequence of Balance
        Mean force balances of jaw 4 (:func:`static_balance`, :func:`block_balance`): the
        same equation at zero frequency, one more row each, weighted by its own variance.
        They carry most of the information on k; the H rows most of it on c.
    iterations : int
        Reweighting passes after the first unweighted solve.

    Returns
    -------
    DirectFit
    """
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    h = np.atleast_1d(np.asarray(h, dtype=complex))
    h_cov = np.asarray(h_cov, dtype=float).reshape(-1, 2, 2)
    if not (omega.size == h.size == h_cov.shape[0]) or omega.size == 0:
        raise ValueError("omega, h and h_cov must describe the same (non-empty) set of frequencies")
    if not (np.all(np.isfinite(omega)) and np.all(np.isfinite(h)) and np.all(np.isfinite(h_cov))):
        raise ValueError("omega, h and h_cov must be finite")
    if np.any(omega <= 0):
        raise ValueError("omega must be > 0")
    balances = tuple(balances)
    dof = 2 * omega.size + len(balances) - 2
    terms = direct_terms(params, op, omega, h)
    theta, a_w, chi2 = _solve(terms, h_cov, None, balances, params)
    done = 0
    for _ in range(iterations):
        theta, a_w, chi2 = _solve(terms, h_cov, theta, balances, params)
        done += 1
    weighted = bool(np.any(h_cov != 0))
    if weighted:
        cov = np.linalg.pinv(a_w.T @ a_w)
    else:
        cov = np.zeros((2, 2))
        chi2 = 0.0
    scale = mismatch_scale(chi2, dof)
    cov = cov * scale
    if op_cov is not None:
        op_cov = np.asarray(op_cov, dtype=float)
        jac = np.zeros((2, 2))
        angles = np.array([op.theta2, op.theta4])
        for i in range(2):
            dh = 1e-6 * abs(angles[i]) + 1e-12
            est = []
            for sgn in (1, -1):
                x = angles.copy()
                x[i] += sgn * dh
                op_i = operating_point_from_angles(params, x[0], x[1], op.tau2)
                t_i = direct_terms(params, op_i, omega, h)
                est.append(_solve(t_i, h_cov, theta if weighted else None, balances, params)[0])
            jac[:, i] = (est[0] - est[1]) / (2 * dh)
        cov = cov + jac @ op_cov @ jac.T
    return DirectFit(float(theta[0]), float(theta[1]), cov, chi2, dof, done, scale)


# --------------------------------------------------------------------------- joint c


@dataclass(frozen=True)
class JointFit:
    """c from several frequencies at known k; ``std`` includes k's uncertainty."""

    c: float  # [N s/m]
    std: float  # [N s/m]
    chi2: float
    dof: int
    ambiguous: bool
    note: str = ""


def _model(params, op, k, omega, c, observable, quantity):
    z = response(params, op, k, omega[:, None], np.atleast_1d(c)[None, :], quantity)
    return np.abs(z) if observable == "magnitude" else np.angle(z)


def _resid(params, op, k, omega, values, sigma, c, observable, quantity):
    model = _model(params, op, k, omega, c, observable, quantity)
    diff = model - values[:, None]
    if observable == "phase":
        diff = np.angle(np.exp(1j * diff))
    return diff / sigma[:, None]


def _gauss_newton(params, op, k, omega, values, sigma, lc0, observable, quantity, lo, hi):
    """Gauss-Newton in log10 c from lc0, kept inside [lo, hi]; returns (lc, jacobian)."""
    lc = lc0
    jac = np.zeros(omega.size)
    for _ in range(30):
        hstep = 1e-6
        r0 = _resid(params, op, k, omega, values, sigma, 10.0**lc, observable, quantity)[:, 0]
        rp = _resid(params, op, k, omega, values, sigma, 10.0 ** (lc + hstep), observable,
                    quantity)[:, 0]
        rm = _resid(params, op, k, omega, values, sigma, 10.0 ** (lc - hstep), observable,
                    quantity)[:, 0]
        jac = (rp - rm) / (2 * hstep)
        jj = float(jac @ jac)
        if jj == 0:
            break
        step = -float(jac @ r0) / jj
        step = max(min(step, 0.5), -0.5)
        new = min(max(lc + step, lo), hi)
        # halve the step while it does not reduce chi2
        f0 = float(r0 @ r0)
        for _ in range(20):
            rn = _resid(params, op, k, omega, values, sigma, 10.0**new, observable, quantity)[:, 0]
            if float(rn @ rn) <= f0:
                break
            new = lc + 0.5 * (new - lc)
        if abs(new - lc) < 1e-14:
            lc = new
            break
        lc = new
    return lc, jac


def joint_damping(
    params: GripperParams,
    op: OperatingPoint,
    k: float,
    omega,
    values,
    stds,
    *,
    observable: Observable = "magnitude",
    quantity: Quantity = "w21",
    k_std: float = 0.0,
    hint: float | None = None,
    bracket: tuple[float, float] = C_BRACKET,
) -> JointFit:
    """c minimising sum_j ((f_j(c) - values_j) / stds_j)^2 at known k (Eqs. 41-42).

    ``f_j`` is |W21| (default), |H|, or their phase, at ``omega[j]``. The minimum is located on
    a log grid over ``bracket`` and refined by Gauss-Newton in log c; its std comes from the
    Gauss-Newton curvature, plus ``(dc/dk) k_std`` from re-fitting at k +- a step. If another
    local minimum is within one unit of chi2 of the best, the fit is ``ambiguous``; ``hint``
    (another estimate of c) then picks the basin nearest to it in log c.
    """
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    values = np.atleast_1d(np.asarray(values, dtype=float))
    stds = np.atleast_1d(np.asarray(stds, dtype=float))
    if not (omega.size == values.size == stds.size) or omega.size == 0:
        raise ValueError("omega, values and stds must have the same non-zero length")
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(omega)) and k > 0):
        raise ValueError("omega and values must be finite and k > 0")
    floor = 1e-12 * np.maximum(np.abs(values), 1e-300) if observable == "magnitude" else 1e-12
    sigma = np.maximum(np.nan_to_num(stds, nan=np.inf), floor)
    lo, hi = math.log10(bracket[0]), math.log10(bracket[1])
    grid = np.linspace(lo, hi, int(40 * (hi - lo)) + 1)
    r = _resid(params, op, k, omega, values, sigma, 10.0**grid, observable, quantity)
    chi = np.sum(r * r, axis=0)
    minima = [i for i in range(grid.size)
              if (i == 0 or chi[i] <= chi[i - 1]) and (i == grid.size - 1 or chi[i] <= chi[i + 1])]
    fits = []
    for i in minima:
        lc, jac = _gauss_newton(params, op, k, omega, values, sigma, grid[i], observable,
                                quantity, lo, hi)
        rr = _resid(params, op, k, omega, values, sigma, 10.0**lc, observable, quantity)[:, 0]
        fits.append((float(rr @ rr), lc, jac))
    fits.sort(key=lambda f: f[0])
    # merge minima that converged to the same point
    distinct = [fits[0]]
    for f in fits[1:]:
        if all(abs(f[1] - d[1]) > 1e-6 for d in distinct):
            distinct.append(f)
    near = [f for f in distinct if f[0] <= distinct[0][0] + 1.0]
    ambiguous = len(near) > 1
    best = near[0]
    note = ""
    if ambiguous:
        if hint is not None and hint > 0:
            best = min(near, key=lambda f: abs(f[1] - math.log10(hint)))
            note = f"{len(near)} minima of chi2 within 1; the one nearest {hint:.3g} N s/m taken"
        else:
            note = f"{len(near)} minima of chi2 within 1: c is ambiguous"
    chi2, lc, jac = best
    c = 10.0**lc
    jj = float(jac @ jac)
    var_lc = 1.0 / jj if jj > 0 else math.inf
    scale = mismatch_scale(chi2, omega.size - 1)
    var = (c * math.log(10)) ** 2 * var_lc * scale
    if scale > 1:
        note = (note + "; " if note else "") + (
            f"misfit chi2/dof = {chi2 / (omega.size - 1):.3g}: std widened accordingly")
    if k_std > 0:
        dk = 1e-4 * k
        shifted = []
        for kk in (k + dk, k - dk):
            lck, _ = _gauss_newton(params, op, kk, omega, values, sigma, lc, observable, quantity,
                                   lo, hi)
            shifted.append(10.0**lck)
        dcdk = (shifted[0] - shifted[1]) / (2 * dk)
        var += (dcdk * k_std) ** 2
    if lc <= lo + 1e-9 or lc >= hi - 1e-9:
        note = (note + "; " if note else "") + "the best c is at the edge of the searched range"
        var = math.inf
    return JointFit(c, math.sqrt(var), chi2, omega.size - 1, ambiguous, note)
