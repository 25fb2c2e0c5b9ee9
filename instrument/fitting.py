"""Fitting sample models to a measured complex-stiffness spectrum, and choosing among them.

Each model of :mod:`instrument.samples` is fitted to the measured K*(omega) (and an optional
static point, the equilibrium stiffness) by weighted nonlinear least squares,

.. math:: \\chi^2(p) = \\sum_j r_j^T C_j^{-1} r_j + \\left(\\frac{K_{eq}(p) - k_s}{\\sigma_s}
          \\right)^2, \\qquad r_j = (K'(\\omega_j; p) - K'_j,\\; K''(\\omega_j; p) - K''_j)

with C_j the measured 2x2 covariance of (K', K'') at omega_j (Levenberg-Marquardt in a box,
:mod:`instrument.bounded_lm`, on the whitened residuals, parameters as logarithms, alpha as a logit, several starts from a
grid of relaxation times or exponents at which the model is linear in its stiffnesses,
solved by NNLS; an analytic Jacobian; a start ends when chi2 stops improving, see
:func:`_minimise`). The covariance of the parameters is (J^T J)^-1 at the optimum (Gauss-Newton);
chi2 has ``dof`` = n_data - n_parameters degrees of freedom (n_data = 2 per frequency, plus
one for the static point), its p-value is the chi2 survival function;
AIC = chi2 + 2 p and BIC = chi2 + p ln n_data (Schwarz 1978, for Gaussian errors of known
covariance, up to a constant common to every model). The selected model has the least BIC
among those not rejected (p-value >= :data:`REJECT_P`), a simpler model kept unless a richer
one lowers BIC by more than :data:`BIC_MARGIN`. See ``docs/samples.md``.

Units: omega in rad/s, stiffnesses in N/m, dampings in N s/m.
"""

from __future__ import annotations

import cmath
import functools
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.special import chdtrc

from .bounded_lm import levenberg_marquardt
from .samples import (
    FractionalKelvinVoigt,
    GeneralizedMaxwell,
    KelvinVoigt,
    Maxwell,
    PowerLaw,
    Zener,
)
from .solvers import nonnegative_least_squares_on_columns

__all__ = [
    "REJECT_P",
    "BIC_MARGIN",
    "MAX_POINTS",
    "MeasuredSpectrum",
    "ModelFit",
    "SpectrumFits",
    "FIT_MODELS",
    "fit_model",
    "fit_models",
    "kelvin_voigt_verdict",
]

REJECT_P = 1e-3  # a model whose chi2 p-value is below this is rejected
BIC_MARGIN = 2.0  # a model with more parameters must lower BIC by more than this to be chosen
MAX_POINTS = 1000  # largest spectrum accepted (frequencies)
FIT_MODELS = ("kelvin-voigt", "maxwell", "zener", "generalized-maxwell",
              "fractional-kelvin-voigt", "power-law")
TAU_PER_DECADE = 3  # relaxation times a decade in the grid of starts
TAU_MARGIN = 1.0  # [decades] the grid of starts extends this far beyond 1/omega's range
ALPHA_GRID = (0.05, 0.15, 0.3, 0.5, 0.7, 0.85, 0.95)  # exponents of the grid of starts
N_STARTS = 3  # best grid points refined by least squares
LOG_SPAN = 12.0  # [decades] log-parameters are searched this far either side of the data's scale
FTOL = 1e-12  # a start has converged when a step changes chi2 by less than this fraction of it
XTOL = 1e-10  # ... or the log-parameters by less than this fraction of their norm
CHUNK_NFEV = 10  # residual evaluations per parameter between two checks of a start's progress
STALL_REL = 1e-4  # a start ends when a chunk lowers chi2 by less than this fraction of it
MAX_NFEV = 200  # most evaluations per parameter and start (residuals and Jacobians)
UNRESOLVED_REL_STD = 1.0  # a parameter whose std exceeds this fraction of it is unresolved


@dataclass(frozen=True, eq=False)
class MeasuredSpectrum:
    """K*(omega) at n frequencies with the 2x2 covariance of (K', K'') at each.

    ``static`` is an optional measured equilibrium stiffness ``(value, std)`` [N/m]; None
    when there is none (a fluid, or not measured). Arrays are sorted by frequency.
    """

    omega: np.ndarray  # (n,) [rad/s]
    storage: np.ndarray  # (n,) K' [N/m]
    loss: np.ndarray  # (n,) K'' [N/m]
    cov: np.ndarray  # (n, 2, 2) [(N/m)^2]
    static: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        omega = np.atleast_1d(np.asarray(self.omega, dtype=float))
        n = omega.size
        if n == 0 or n > MAX_POINTS:
            raise ValueError(f"omega must hold 1 to {MAX_POINTS} frequencies, got {n}")
        storage = np.atleast_1d(np.asarray(self.storage, dtype=float))
        loss = np.atleast_1d(np.asarray(self.loss, dtype=float))
        cov = np.asarray(self.cov, dtype=float)
        for name, arr in (("storage", storage), ("loss", loss)):
            if arr.shape != (n,):
                raise ValueError(f"{name} must have one value per frequency ({n}), got {arr.shape}")
        if cov.shape != (n, 2, 2):
            raise ValueError(f"cov must have shape ({n}, 2, 2), got {cov.shape}")
        for name, arr in (("omega", omega), ("storage", storage), ("loss", loss), ("cov", cov)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be finite")
        if np.any(omega <= 0):
            raise ValueError("omega must be > 0")
        if np.any(np.abs(cov[:, 0, 1] - cov[:, 1, 0]) > 1e-9 * (cov[:, 0, 0] + cov[:, 1, 1])):
            raise ValueError("cov must be symmetric")
        det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
        if np.any(cov[:, 0, 0] <= 0) or np.any(det <= 0):
            raise ValueError("cov must be positive definite at every frequency")
        order = np.argsort(omega)
        object.__setattr__(self, "omega", omega[order])
        object.__setattr__(self, "storage", storage[order])
        object.__setattr__(self, "loss", loss[order])
        object.__setattr__(self, "cov", cov[order])
        if self.static is not None:
            value, std = (float(v) for v in self.static)
            if not (math.isfinite(value) and math.isfinite(std) and std > 0):
                raise ValueError("static must be (value, std) with a finite value and std > 0")
            object.__setattr__(self, "static", (value, std))

    @functools.cached_property
    def values(self) -> np.ndarray:
        """K* = K' + i K'' [N/m], complex (computed once; read-only)."""
        z = self.storage + 1j * self.loss
        z.flags.writeable = False
        return z

    @functools.cached_property
    def scales(self) -> tuple[float, float]:
        """The spectrum's typical stiffness [N/m] and damping [N s/m] (computed once): the
        median |K*| and that over the frequencies' geometric mean."""
        k_scale = float(np.median(np.abs(self.values)))
        c_scale = k_scale / float(np.exp(np.mean(np.log(self.omega))))
        return max(k_scale, 1e-300), max(c_scale, 1e-300)

    @property
    def n_data(self) -> int:
        """Real data points: 2 per frequency, plus the static point."""
        return 2 * self.omega.size + (self.static is not None)

    def whitening(self) -> np.ndarray:
        """(n, 2, 2) matrices W_j with W_j^T W_j = C_j^-1 (computed once; read-only)."""
        w = self.__dict__.get("_whitening")
        if w is None:
            w = np.linalg.inv(np.linalg.cholesky(self.cov))  # C = L L^T, W = L^-1
            w.flags.writeable = False
            object.__setattr__(self, "_whitening", w)
        return w


@dataclass(frozen=True, eq=False)
class ModelFit:
    """One model fitted to a spectrum.

    ``parameters`` maps each parameter name to ``(value, std, unit)``; ``names`` orders the
    rows and columns of ``correlation``. A parameter held ``fixed`` has std 0; one whose
    optimum lies on its search bound (``at_bound``) has std nan. ``sample`` is the fitted
    model (its ``complex_stiffness`` draws the fitted curve). ``p_value`` is nan when
    dof = 0. ``unresolved`` names the parameters the spectrum does not determine (in a null
    direction of the Jacobian, or a std above :data:`UNRESOLVED_REL_STD` of the value: not
    even its order of magnitude known); their std is nan, their value only one point of a
    flat valley of chi2.
    ``converged`` is False when the fit was cut short (see :func:`_minimise`) after
    ``evaluations`` residual evaluations; ``note`` says so in words, and names the
    unresolved parameters.
    """

    model: str
    parameters: dict[str, tuple[float, float, str]]
    names: tuple[str, ...]
    correlation: np.ndarray
    chi2: float
    dof: int
    p_value: float
    aic: float
    bic: float
    selected: bool
    sample: object
    fixed: tuple[str, ...] = ()
    at_bound: tuple[str, ...] = ()
    unresolved: tuple[str, ...] = ()
    converged: bool = True
    evaluations: int = 0
    note: str = ""

    @property
    def rejected(self) -> bool:
        """p-value below :data:`REJECT_P`."""
        return bool(self.p_value < REJECT_P)

    def value(self, name: str) -> float:
        return self.parameters[name][0]

    def std(self, name: str) -> float:
        return self.parameters[name][1]


@dataclass(frozen=True, eq=False)
class SpectrumFits:
    """Every model fitted, the one selected (None if all are rejected), the verdict in words."""

    fits: tuple[ModelFit, ...]
    selected_model: str | None
    summary: str
    reject_p: float = REJECT_P
    skipped: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, model: str) -> ModelFit:
        for f in self.fits:
            if f.model == model:
                return f
        raise KeyError(model)

    @property
    def selected(self) -> ModelFit | None:
        return self[self.selected_model] if self.selected_model else None


# --------------------------------------------------------------------------- model specs


@dataclass(frozen=True)
class _Spec:
    """How to fit one model: names, units, transforms, builder and linear starts."""

    model: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    kinds: tuple[str, ...]  # "k" (stiffness), "c" (damping), "a" (exponent, logit)
    build: Callable[[np.ndarray], object]
    starts: Callable[[MeasuredSpectrum], list[np.ndarray]]
    code: int  # the model in the compiled evaluations (_KV ... _POWER)
    arms: int = 0  # a generalized Maxwell body's arms
    dashpot: bool = False  # ... and its parallel dashpot
    omega0: float = 1.0  # [rad/s] the power law's reference frequency
    fixed: dict[str, tuple[float, str]] = field(default_factory=dict)

    def kstar(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float]:
        """K*(w) at the parameters ``p`` [N/m] and the equilibrium stiffness (0 for none):
        the model's own complex_stiffness and equilibrium_stiffness (T1-T9), compiled, for
        ``p`` inside every parameter's range (:func:`_plain`)."""
        out = np.empty(w.size, dtype=complex)
        k_eq = _kstar_kernel(self.code, w, p, self.arms, self.dashpot, self.omega0, out)
        return out, k_eq

    def grad(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """dK*/dp at (w, p), (n, m) complex, and dK_eq/dp, (m,): the analytic Jacobian."""
        dk = np.empty((w.size, p.size), dtype=complex)
        dk_eq = np.zeros(p.size)
        _grad_kernel(self.code, w, p, self.arms, self.dashpot, self.omega0, dk, dk_eq)
        return dk, dk_eq


_KV, _MAXWELL, _ZENER, _GM, _FKV, _POWER = range(6)  # the models' codes


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _kstar_kernel(code, w, p, arms, dashpot, omega0, out):
    """K*(w) of model ``code`` at ``p`` into ``out``; returns the equilibrium stiffness (0 for
    a fluid): Eqs. T1 (Kelvin-Voigt, k c), T2 (Maxwell, k c), T3 (Zener, k_inf k1 c1), T4
    (generalized Maxwell, k_inf [c] k_i c_i), T5 (fractional Kelvin-Voigt, k c_alpha alpha),
    T9 (power law, k0 alpha about omega0), the operations of the sample models'
    complex_stiffness (``tests/test_fitting.py`` checks the two agree to round-off)."""
    for j in range(w.size):
        iw = 1j * w[j]
        if code == 0:  # _KV
            out[j] = p[0] + iw * p[1]  # [T1]
        elif code == 1:  # _MAXWELL
            z = iw * (p[1] / p[0])
            out[j] = p[0] * z / (1.0 + z)  # [T2]
        elif code == 2:  # _ZENER
            z = iw * (p[2] / p[1])
            out[j] = p[0] + p[1] * z / (1.0 + z)  # [T3]
        elif code == 3:  # _GM
            off = 2 if dashpot else 1
            v = p[0] + iw * (p[1] if dashpot else 0.0)
            for i in range(arms):
                k, c = p[off + 2 * i], p[off + 2 * i + 1]
                z = iw * (c / k)
                v = v + k * z / (1.0 + z)  # [T4]
            out[j] = v
        elif code == 4:  # _FKV
            out[j] = p[0] + p[1] * iw ** p[2]  # [T5]
        else:  # _POWER
            out[j] = p[0] * (iw / omega0) ** p[1]  # [T9]
    if code == 0 or code == 2 or code == 3 or code == 4:
        return p[0]  # k, k_inf (a generalized Maxwell or a springpot with 0 flows: 0)
    return 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _arm_derivatives(iw, k, c):
    """d/dk and d/dc of a Maxwell arm's K* = k i w tau / (1 + i w tau), tau = c / k [T2].

    From 1/K* = 1/k + 1/(i w c): dK*/dk = K*^2 / k^2, dK*/dc = K*^2 / (i w c^2).
    """
    z = iw * (c / k)
    kk = k * (z / (1.0 + z))
    return kk * kk / (k * k), kk * kk / (iw * (c * c))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _grad_kernel(code, w, p, arms, dashpot, omega0, dk, dk_eq):
    """dK*/dp (n, m) into ``dk`` and dK_eq/dp into ``dk_eq`` (zeros on entry) of
    :func:`_kstar_kernel`'s model ``code``."""
    for j in range(w.size):
        iw = 1j * w[j]
        if code == 0:  # K* = k + i w c
            dk[j, 0] = 1.0
            dk[j, 1] = iw
        elif code == 1:
            dk[j, 0], dk[j, 1] = _arm_derivatives(iw, p[0], p[1])
        elif code == 2:  # K* = k_inf + arm(k1, c1)
            dk[j, 0] = 1.0
            dk[j, 1], dk[j, 2] = _arm_derivatives(iw, p[1], p[2])
        elif code == 3:  # K* = k_inf + i w c + sum of arms
            off = 2 if dashpot else 1
            dk[j, 0] = 1.0
            if dashpot:
                dk[j, 1] = iw
            for i in range(arms):
                dk[j, off + 2 * i], dk[j, off + 2 * i + 1] = _arm_derivatives(
                    iw, p[off + 2 * i], p[off + 2 * i + 1])
        elif code == 4:  # K* = k + c_alpha (i w)^alpha
            x = iw ** p[2]
            dk[j, 0] = 1.0
            dk[j, 1] = x
            dk[j, 2] = p[1] * x * cmath.log(iw)
        else:  # K* = k0 (i w / omega0)^alpha
            y = iw / omega0
            x = y ** p[1]
            dk[j, 0] = x
            dk[j, 1] = p[0] * x * cmath.log(y)
    if code == 0 or code == 2 or code == 3 or code == 4:
        dk_eq[0] = 1.0  # the equilibrium stiffness is the first parameter


def _plain(p: np.ndarray, kinds) -> bool:
    """Every parameter finite and strictly inside its range (an exponent in (0, 1), the rest
    > 0): where the compiled evaluations hold; the model classes accept every such ``p``."""
    for v, kind in zip(p, kinds, strict=True):
        if not (math.isfinite(v) and v > 0 and (kind != "a" or v < 1)):
            return False
    return True


def _tau_grid(sp: MeasuredSpectrum) -> np.ndarray:
    lo = math.log10(1.0 / sp.omega[-1]) - TAU_MARGIN
    hi = math.log10(1.0 / sp.omega[0]) + TAU_MARGIN
    n = int(math.ceil((hi - lo) * TAU_PER_DECADE)) + 1
    return np.logspace(lo, hi, n)


def _whitened(sp: MeasuredSpectrum, columns: np.ndarray, static_row: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray]:
    """The whitened system (a, b) of sum_m x_m columns[:, m] = K* (and the static k's row,
    ``static_row``, if the spectrum has one): each column of ``a`` depends on its own column
    of ``columns`` (and entry of ``static_row``) alone, so a solve on some of them may take
    those columns of ``a``."""
    w = sp.whitening()
    re, im = columns.real, columns.imag
    rows = np.einsum("nij,jnm->nim", w, np.stack([re, im]))  # (n, 2, m)
    a = rows.reshape(-1, columns.shape[1])
    b = np.einsum("nij,nj->ni", w, np.stack([sp.storage, sp.loss], axis=1)).reshape(-1)
    if sp.static is not None and static_row is not None:
        a = np.vstack([a, static_row[None, :] / sp.static[1]])
        b = np.append(b, sp.static[0] / sp.static[1])
    return a, b


def _solves(sp: MeasuredSpectrum, columns: np.ndarray, static_row: np.ndarray,
            which) -> list[tuple[np.ndarray, float]]:
    """The NNLS (x >= 0) of :func:`_whitened`'s system on each row of ``which`` (indices of
    ``columns``' columns): (x, chi2) per row, chi2 inf where it did not finish. The columns
    are whitened once (each depends on its own alone) and each is scaled to unit norm, its
    own whatever the row; one compiled loop solves them all."""
    a, b = _whitened(sp, columns, static_row)
    scale = np.maximum(np.linalg.norm(a, axis=0), 1e-300)
    which = np.asarray(which, dtype=np.int64)
    xs, norms, done = nonnegative_least_squares_on_columns(a / scale, b, which,
                                                           maxiter=50 * which.shape[1])
    return [(x / scale[row], float(rnorm**2) if ok else math.inf)
            for row, x, rnorm, ok in zip(which, xs, norms, done, strict=True)]


def _floor(values: np.ndarray, kinds: Sequence[str], sp: MeasuredSpectrum) -> np.ndarray:
    """Replace zeros (NNLS at its bound) by a small positive value for the log transform."""
    k_scale, c_scale = sp.scales
    out = values.astype(float).copy()
    for i, kind in enumerate(kinds):
        if kind in "kc" and out[i] <= 0:
            out[i] = 1e-4 * (k_scale if kind == "k" else c_scale)
    return out


def _best(cands: list[tuple[float, np.ndarray]], kinds, sp) -> list[np.ndarray]:
    """The :data:`N_STARTS` best distinct starts (grid points whose NNLS solutions coincide,
    e.g. with an arm's stiffness at zero, are one start)."""
    cands = [c for c in cands if math.isfinite(c[0])]
    cands.sort(key=lambda c: c[0])
    out: list[np.ndarray] = []
    for _, v in cands:
        p = _floor(v, kinds, sp)
        # np.allclose(p, q, rtol=1e-9, atol=0) on these finite values, without its machinery
        if not any(bool(np.all(np.abs(p - q) <= 1e-9 * np.abs(q))) for q in out):
            out.append(p)
        if len(out) == N_STARTS:
            break
    return out


def _with_spring(sp: MeasuredSpectrum, terms) -> list[tuple[np.ndarray, float]]:
    """:func:`_solves` of K* = x0 + x1 term for each of ``terms`` (arrays over omega): a
    spring (the static k's too) and one more element."""
    cols = np.stack([np.ones_like(sp.omega) + 0j, *terms], axis=1)
    static = np.zeros(cols.shape[1])
    static[0] = 1.0
    which = np.stack([np.zeros(len(terms), dtype=np.int64), np.arange(1, len(terms) + 1)], axis=1)
    return _solves(sp, cols, static, which)


def _arm(w, tau):
    z = 1j * w * tau
    return z / (1.0 + z)


def _kv_spec() -> _Spec:
    def starts(sp):
        return _best([(r, x) for x, r in _with_spring(sp, [1j * sp.omega])], "kc", sp)
    return _Spec("kelvin-voigt", ("k", "c"), ("N/m", "N s/m"), ("k", "c"),
                 lambda p: KelvinVoigt(p[0], p[1]), starts, _KV)


def _maxwell_spec() -> _Spec:
    def starts(sp):
        grid = _tau_grid(sp)
        arms = np.stack([_arm(sp.omega, tau) for tau in grid], axis=1)
        solved = _solves(sp, arms, np.zeros(grid.size), np.arange(grid.size)[:, None])
        return _best([(r, np.array([x[0], x[0] * tau]))
                      for (x, r), tau in zip(solved, grid, strict=True)], "kc", sp)
    return _Spec("maxwell", ("k", "c"), ("N/m", "N s/m"), ("k", "c"),
                 lambda p: Maxwell(p[0], p[1]), starts, _MAXWELL)


def _zener_spec() -> _Spec:
    def starts(sp):
        grid = _tau_grid(sp)
        solved = _with_spring(sp, [_arm(sp.omega, tau) for tau in grid])
        return _best([(r, np.array([x[0], x[1], x[1] * tau]))
                      for (x, r), tau in zip(solved, grid, strict=True)], "kkc", sp)
    return _Spec("zener", ("k_inf", "k1", "c1"), ("N/m", "N/m", "N s/m"), ("k", "k", "c"),
                 lambda p: Zener(p[0], p[1], p[2]), starts, _ZENER)


def _gm_spec(n_arms: int, dashpot: bool) -> _Spec:
    names = ["k_inf"] + (["c"] if dashpot else [])
    for i in range(1, n_arms + 1):
        names += [f"k_{i}", f"c_{i}"]
    kinds = "k" + ("c" if dashpot else "") + "kc" * n_arms
    units = tuple("N/m" if kd == "k" else "N s/m" for kd in kinds)
    off = 2 if dashpot else 1

    def build(p):
        arms = sorted(((p[off + 2 * i], p[off + 2 * i + 1]) for i in range(n_arms)),
                      key=lambda a: a[1] / a[0])
        return GeneralizedMaxwell(p[0], p[1] if dashpot else 0.0, arms)

    def starts(sp):
        cands = []
        grid = _tau_grid(sp)
        # every grid arm's whitened column once; each combination takes its columns
        cols = [np.ones_like(sp.omega) + 0j] + ([1j * sp.omega] if dashpot else [])
        cols += [_arm(sp.omega, tau) for tau in grid]
        static = np.zeros(len(cols))
        static[0] = 1.0
        combos = [taus for taus in itertools.combinations(range(grid.size), n_arms)
                  if all(b - a >= 2 for a, b in itertools.pairwise(taus))]
        which = np.array([list(range(off)) + [off + t for t in taus] for taus in combos],
                         dtype=np.int64).reshape(len(combos), off + n_arms)
        for taus, (x, rnorm2) in zip(combos, _solves(sp, np.stack(cols, axis=1), static, which),
                                     strict=True):
            if not math.isfinite(rnorm2):
                continue
            p = list(x[:off])
            for j, t in enumerate(taus):
                p += [x[off + j], x[off + j] * grid[t]]
            cands.append((rnorm2, np.array(p)))
        return _best(cands, kinds, sp)

    return _Spec("generalized-maxwell", tuple(names), units, tuple(kinds), build, starts, _GM,
                 arms=n_arms, dashpot=dashpot)


def _fkv_spec() -> _Spec:
    def starts(sp):
        solved = _with_spring(sp, [(1j * sp.omega) ** a for a in ALPHA_GRID])
        return _best([(r, np.array([x[0], x[1], a]))
                      for (x, r), a in zip(solved, ALPHA_GRID, strict=True)], "kca", sp)
    return _Spec("fractional-kelvin-voigt", ("k", "c_alpha", "alpha"),
                 ("N/m", "N s^alpha/m", "1"), ("k", "c", "a"),
                 lambda p: FractionalKelvinVoigt(p[0], p[1], p[2]), starts, _FKV)


def _power_spec(omega0: float) -> _Spec:
    def starts(sp):
        cols = np.stack([(1j * sp.omega / omega0) ** a for a in ALPHA_GRID], axis=1)
        single = np.arange(len(ALPHA_GRID))[:, None]  # each power alone
        solved = _solves(sp, cols, np.zeros(len(ALPHA_GRID)), single)
        return _best([(r, np.array([x[0], a]))
                      for (x, r), a in zip(solved, ALPHA_GRID, strict=True)], "ka", sp)
    return _Spec("power-law", ("k0", "alpha"), ("N/m", "1"), ("k", "a"),
                 lambda p: PowerLaw(p[0], p[1], omega0), starts, _POWER, omega0=omega0,
                 fixed={"omega0": (omega0, "rad/s")})


def _spec(model: str, *, gm_arms: int, gm_dashpot: bool, omega0: float) -> _Spec:
    if model == "kelvin-voigt":
        return _kv_spec()
    if model == "maxwell":
        return _maxwell_spec()
    if model == "zener":
        return _zener_spec()
    if model == "generalized-maxwell":
        return _gm_spec(gm_arms, gm_dashpot)
    if model == "fractional-kelvin-voigt":
        return _fkv_spec()
    if model == "power-law":
        return _power_spec(omega0)
    raise ValueError(f"models: unknown model {model!r}; known: {', '.join(FIT_MODELS)}")


# --------------------------------------------------------------------------- fitting


def _to_theta(p: np.ndarray, kinds) -> np.ndarray:
    th = np.empty(p.size)
    for i, kind in enumerate(kinds):
        if kind == "a":
            a = min(max(p[i], 1e-9), 1 - 1e-9)
            th[i] = math.log(a / (1.0 - a))  # logit
        else:
            th[i] = math.log(p[i])
    return th


def _from_theta(th: np.ndarray, kinds) -> np.ndarray:
    p = np.empty(th.size)
    for i, kind in enumerate(kinds):
        p[i] = 1.0 / (1.0 + math.exp(-th[i])) if kind == "a" else math.exp(th[i])
    return p


def _dp_dtheta(p: np.ndarray, kinds) -> np.ndarray:
    return np.array([p[i] * (1 - p[i]) if kd == "a" else p[i] for i, kd in enumerate(kinds)])


def _residuals(spec: _Spec, sp: MeasuredSpectrum, w: np.ndarray, th: np.ndarray) -> np.ndarray:
    """W (K*(p) - K*_measured) by frequency, (Re, Im), then (k_eq(p) - k_static) / std."""
    p = _from_theta(th, spec.kinds)
    if _plain(p, spec.kinds):  # the compiled model
        kstar, k_eq = spec.kstar(sp.omega, p)
    else:  # the model class itself decides (a parameter on its bound, or refused)
        try:
            model = spec.build(p)
        except ValueError:
            return np.full(sp.n_data, 1e150)
        kstar, k_eq = model.complex_stiffness(sp.omega), model.equilibrium_stiffness or 0.0
    diff = np.asarray(kstar - sp.values, dtype=complex)
    static = math.nan
    if sp.static is not None:
        static = (k_eq - sp.static[0]) / sp.static[1]
    return _whitened_residuals(w, diff, static, sp.n_data)


def _jacobian(spec: _Spec, sp: MeasuredSpectrum, w: np.ndarray, th: np.ndarray) -> np.ndarray:
    """d(residuals)/d(theta), (n_data, m): the model's dK*/dp whitened, times dp/dtheta."""
    p = _from_theta(th, spec.kinds)
    dk, dk_eq = spec.grad(sp.omega, p)
    d = _dp_dtheta(p, spec.kinds)
    static = math.nan if sp.static is None else sp.static[1]
    return _whitened_jacobian(w, np.asarray(dk, dtype=complex), np.asarray(dk_eq, dtype=float),
                              static, d, sp.n_data)


@numba.njit(cache=True, nogil=True)
def _whitened_residuals(w, diff, static, n_data):
    """(W_j (Re, Im) of diff_j for each frequency j, then ``static`` if there is a static
    point (n_data odd)): numpy's einsum "nij,nj->ni", the same products and sums."""
    out = np.empty(n_data)
    for j in range(diff.size):
        re, im = diff[j].real, diff[j].imag
        out[2 * j] = w[j, 0, 0] * re + w[j, 0, 1] * im
        out[2 * j + 1] = w[j, 1, 0] * re + w[j, 1, 1] * im
    if n_data > 2 * diff.size:
        out[n_data - 1] = static
    return out


@numba.njit(cache=True, nogil=True)
def _whitened_jacobian(w, dk, dk_eq, static_std, d, n_data):
    """The Jacobian's rows: W_j (Re, Im) of dK*/dp at each frequency (einsum
    "nij,nmj->nim"'s products and sums), then dK_eq/dp / std if there is a static point;
    every column times dp/dtheta ``d``."""
    n, m = dk.shape
    out = np.empty((n_data, m))
    for j in range(n):
        for q in range(m):
            re, im = dk[j, q].real, dk[j, q].imag
            out[2 * j, q] = (w[j, 0, 0] * re + w[j, 0, 1] * im) * d[q]
            out[2 * j + 1, q] = (w[j, 1, 0] * re + w[j, 1, 1] * im) * d[q]
    if n_data > 2 * n:
        for q in range(m):
            out[n_data - 1, q] = (dk_eq[q] / static_std) * d[q]
    return out


def _bounds(spec: _Spec, sp: MeasuredSpectrum) -> tuple[np.ndarray, np.ndarray]:
    k_scale, c_scale = sp.scales
    lo, hi = [], []
    span = LOG_SPAN * math.log(10.0)
    for kind in spec.kinds:
        if kind == "a":
            lo.append(math.log(1e-6 / (1 - 1e-6)))
            hi.append(-lo[-1])
        else:
            s = math.log(k_scale if kind == "k" else c_scale)
            lo.append(s - span)
            hi.append(s + span)
    return np.array(lo), np.array(hi)


def _minimise(fun, jac, th0: np.ndarray, bounds, n_par: int):
    """Least squares from ``th0`` (:func:`~instrument.bounded_lm.levenberg_marquardt`).

    A start ends when the optimiser converges (chi2 changes by less than :data:`FTOL` of
    itself, or the log-parameters by less than :data:`XTOL` of their norm), when
    :data:`CHUNK_NFEV` evaluations per parameter lower chi2 by less than :data:`STALL_REL`
    of itself (a start crawling along a flat valley: more evaluations would not change chi2
    to any meaningful digit), or after :data:`MAX_NFEV` evaluations per parameter. Returns
    the solver's result, the evaluations spent (residuals and analytic Jacobians) and
    whether the optimiser converged. A chunk counts residuals and Jacobians, two per
    parameter and residual evaluation (an accepted step evaluates both).
    """
    lo, hi = bounds
    res = levenberg_marquardt(fun, jac, th0, lo, hi, max_nfev=MAX_NFEV * n_par, ftol=FTOL,
                              xtol=XTOL, stall=(2 * CHUNK_NFEV * n_par, STALL_REL))
    return res, res.nfev + res.njev, res.converged


def _covariance(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J^T J)^-1 by SVD; the second array flags parameters in a null direction."""
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    tol = s[0] * 1e-10 if s.size and s[0] > 0 else 1.0
    keep = s > tol
    cov = (vt[keep].T / s[keep] ** 2) @ vt[keep]
    null = np.zeros(jac.shape[1], dtype=bool)
    for v in vt[~keep]:
        null |= np.abs(v) > 0.1
    return cov, null


def fit_model(spectrum: MeasuredSpectrum, model: str, *, gm_arms: int = 2,
              gm_dashpot: bool = False, omega0: float = 1.0) -> ModelFit:
    """Fit one model (a name of :data:`FIT_MODELS`) to ``spectrum``; ``selected`` is False.

    ``gm_arms`` and ``gm_dashpot`` shape the generalized Maxwell body fitted (two arms and no
    parallel dashpot by default); ``omega0`` [rad/s] is the power law's fixed reference
    frequency. Raises ``ValueError`` if the model has more free parameters than the spectrum
    has data points.
    """
    if not isinstance(spectrum, MeasuredSpectrum):
        raise ValueError("spectrum must be a MeasuredSpectrum")
    if not (isinstance(gm_arms, int) and 1 <= gm_arms <= 4):
        raise ValueError(f"gm_arms must be an integer in [1, 4], got {gm_arms!r}")
    if not (math.isfinite(omega0) and omega0 > 0):
        raise ValueError(f"omega0 must be > 0, got {omega0!r}")
    spec = _spec(model, gm_arms=gm_arms, gm_dashpot=gm_dashpot, omega0=omega0)
    n_par = len(spec.names)
    dof = spectrum.n_data - n_par
    if dof < 0:
        raise ValueError(
            f"{model}: {n_par} parameters but only {spectrum.n_data} data points")
    w = spectrum.whitening()
    lo, hi = _bounds(spec, spectrum)
    best, evals, cut_short = None, 0, ""
    for p0 in spec.starts(spectrum):
        th0 = np.clip(_to_theta(p0, spec.kinds), lo + 1e-9, hi - 1e-9)
        res, nfev, converged = _minimise(lambda th: _residuals(spec, spectrum, w, th),
                                         lambda th: _jacobian(spec, spectrum, w, th), th0,
                                         (lo, hi), n_par)
        evals += nfev
        if math.isfinite(res.cost) and (best is None or res.cost < best.cost):
            best, cut_short = res, "" if converged else res.reason
    if best is None:
        raise ValueError(f"{model}: no starting point gave a finite chi2 for this spectrum")
    th = best.x
    p = _from_theta(th, spec.kinds)
    chi2 = float(2.0 * best.cost)
    cov_th, null = _covariance(best.jac)
    edge = (np.abs(th - lo) < 1e-6) | (np.abs(hi - th) < 1e-6)
    d = _dp_dtheta(p, spec.kinds)
    cov = cov_th * np.outer(d, d)
    loose = np.sqrt(np.maximum(np.diag(cov), 0.0)) > UNRESOLVED_REL_STD * np.abs(p)
    unresolved = null | loose
    bad = null | edge | loose
    if spec.model == "generalized-maxwell":  # report the arms in order of relaxation time
        off = 2 if gm_dashpot else 1
        arms = sorted(range(gm_arms), key=lambda i: p[off + 2 * i + 1] / p[off + 2 * i])
        perm = list(range(off)) + [off + 2 * i + j for i in arms for j in (0, 1)]
        p, cov, bad = p[perm], cov[np.ix_(perm, perm)], bad[perm]
        edge, unresolved, null = edge[perm], unresolved[perm], null[perm]
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std = np.where(bad, np.nan, std)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr[bad, :] = np.nan
    corr[:, bad] = np.nan
    np.fill_diagonal(corr, 1.0)
    sample = spec.build(p)
    params = {name: (float(p[i]), float(std[i]), spec.units[i]) for i, name in enumerate(spec.names)}
    for name, (value, unit) in spec.fixed.items():
        params[name] = (float(value), 0.0, unit)
    p_value = float(chdtrc(dof, chi2)) if dof > 0 else math.nan  # scipy.stats.chi2.sf
    n = spectrum.n_data
    loose_names = tuple(nm for nm, u in zip(spec.names, unresolved, strict=True) if u)
    note = ""
    if cut_short:
        why = ("chi2 no longer improving (a degenerate fit)" if cut_short == "stalled"
               else f"not converged ({cut_short})")
        note = f"{model}: stopped after {evals} evaluations, {why}"
    if loose_names:
        note += ("; " if note else f"{model}: ") + ", ".join(loose_names) + " unresolved"
    return ModelFit(
        model=model, parameters=params, names=spec.names, correlation=corr, chi2=chi2, dof=dof,
        p_value=p_value, aic=chi2 + 2 * n_par, bic=chi2 + n_par * math.log(n), selected=False,
        sample=sample, fixed=tuple(spec.fixed),
        at_bound=tuple(nm for nm, b in zip(spec.names, edge | null, strict=True) if b),
        unresolved=loose_names, converged=not cut_short, evaluations=evals, note=note,
    )


def _change_words(quantity: str, change: float) -> str:
    if change > 1.0:  # more than doubles: a factor reads better than a percentage
        return f"{quantity} rises by a factor {1.0 + change:.2g} over the band"
    verb = "rises" if change > 0 else "falls"
    return f"{quantity} {verb} {abs(change) * 100:.0f} % over the band"


def _format_p(p: float) -> str:
    return "p < 1e-300" if p <= 1e-300 else f"p = {p:.1g}"


def kelvin_voigt_verdict(spectrum: MeasuredSpectrum, kv: ModelFit,
                         reference: ModelFit | None = None) -> str:
    """Words on the Kelvin-Voigt fit: consistent, or rejected with how the spectrum departs.

    A Kelvin-Voigt sample has a flat K' and a flat K''/omega; the changes are read from
    ``reference`` (the selected model's curve) between the band's ends, or from the data
    when there is none.
    """
    if not kv.rejected:
        return f"Kelvin–Voigt consistent with the spectrum, {_format_p(kv.p_value)}"
    w = spectrum.omega[[0, -1]]
    if reference is not None:
        k = reference.sample.complex_stiffness(w)
        k1, k2 = k.real, k.imag / w
    else:
        k1, k2 = spectrum.storage[[0, -1]], spectrum.loss[[0, -1]] / w
    words = [_change_words("K′", float(k1[1] / k1[0] - 1.0))] if k1[0] > 0 else []
    if k2[0] > 0:
        words.append(_change_words("K″/ω", float(k2[1] / k2[0] - 1.0)))
    return f"Kelvin–Voigt rejected, {_format_p(kv.p_value)}: " + "; ".join(words)


def fit_models(spectrum: MeasuredSpectrum, models: Sequence[str] | None = None, *,
               gm_arms: int = 2, gm_dashpot: bool = False, omega0: float = 1.0
               ) -> SpectrumFits:
    """Fit each of ``models`` (default :data:`FIT_MODELS`) and select one by BIC.

    The selected model has the least BIC among the models not rejected (p-value >=
    :data:`REJECT_P`; a model with dof = 0 is not testable and counts as not rejected),
    except that a model with more free parameters must lower BIC by more than
    :data:`BIC_MARGIN` (2: "positive evidence", Kass and Raftery, JASA 90, 773, 1995) to be
    preferred to a simpler one: among the models within that margin of the least BIC the
    one with the fewest parameters is chosen. None if every model is rejected. Models with more parameters than data points are
    skipped (``skipped`` says why). The summary gives the Kelvin-Voigt verdict in words
    when Kelvin-Voigt is among the models.
    """
    names = list(FIT_MODELS if models is None else models)
    if not names:
        raise ValueError("models must name at least one model")
    unknown = [m for m in names if m not in FIT_MODELS]
    if unknown:
        raise ValueError(f"models: unknown model {unknown[0]!r}; known: {', '.join(FIT_MODELS)}")
    fits, skipped = [], {}
    for m in dict.fromkeys(names):
        try:
            fits.append(fit_model(spectrum, m, gm_arms=gm_arms, gm_dashpot=gm_dashpot,
                                  omega0=omega0))
        except ValueError as exc:
            skipped[m] = str(exc)
    if not fits:
        raise ValueError("no model could be fitted: " + "; ".join(skipped.values()))
    candidates = [f for f in fits if not f.rejected]
    chosen = None
    if candidates:
        # the fewest free parameters among the models within BIC_MARGIN of the least BIC
        least = min(f.bic for f in candidates)
        near = [f for f in candidates if f.bic <= least + BIC_MARGIN]
        chosen = min(near, key=lambda f: (len(f.names), f.bic))
    fits = [ModelFit(**{**f.__dict__, "selected": f is chosen}) for f in fits]
    chosen = next((f for f in fits if f.selected), None)
    parts = []
    if chosen is None:
        best = min(fits, key=lambda f: f.bic)
        parts.append(f"every model rejected (best by BIC: {best.model}, {_format_p(best.p_value)})")
    else:
        parts.append(f"selected: {chosen.model} ({_format_p(chosen.p_value)})")
    kv = next((f for f in fits if f.model == "kelvin-voigt"), None)
    if kv is not None:
        parts.append(kelvin_voigt_verdict(spectrum, kv, chosen if chosen is not kv else None))
    parts += [f.note for f in fits if not f.converged]
    return SpectrumFits(tuple(fits), chosen.model if chosen else None, "; ".join(parts),
                        REJECT_P, skipped)
