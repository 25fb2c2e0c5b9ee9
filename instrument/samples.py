"""Linear viscoelastic sample models: one definition each, for the simulator and the fitter.

A sample between the jaws is a one-dimensional element along BC whose force responds
linearly to the change of its length u. Each model knows

- its complex stiffness :math:`K^*(\\omega) = K'(\\omega) + i K''(\\omega)` [N/m], the force on
  the jaws per unit change of the sample's length at angular frequency omega [rad/s]
  (a Kelvin-Voigt sample has K' = k, K'' = omega c);
- its relaxation function G(t) [N/m], the force per unit length step for t > 0 (the impulse
  c delta(t) of a parallel dashpot is left out);
- its equilibrium stiffness G(t -> infinity) [N/m], None for a fluid or a creeping body;
- its parameters with units and bounds, validated on construction (``ValueError`` naming
  the parameter);
- a :class:`Realisation` for the simulator: a spring, a parallel dashpot and Maxwell arms
  (a generalized-Maxwell or Prony form), exact for the spring-and-dashpot models and a
  fitted Prony approximation of the springpots over a stated band.

The formulas are the standard ones of linear viscoelasticity (Tschoegl, *The Phenomenological
Theory of Linear Viscoelastic Behavior*, Springer 1989, ch. 3-4; the fractional elements
after Schiessel et al., J. Phys. A 28, 6567, 1995; the model set of RHEOS.jl, Kaplan et al.,
JOSS 2019). Equation numbers [T*] refer to ``docs/samples.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from scipy.special import gamma

from . import params as _params
from .solvers import nonnegative_least_squares

__all__ = [
    "Parameter",
    "Realisation",
    "KelvinVoigt",
    "Maxwell",
    "Zener",
    "MaxwellArm",
    "GeneralizedMaxwell",
    "FractionalKelvinVoigt",
    "PowerLaw",
    "SampleModel",
    "MODELS",
    "DEFAULT_BAND",
    "MAX_ARMS",
    "make_sample",
    "sample_from_dict",
    "parse_sample",
    "springpot_prony",
    "realisation_error",
]

DEFAULT_BAND = (1e-2, 1e4)  # [rad/s], band of the springpots' Prony realisation
MAX_ARMS = 64  # largest arm list a generalized-Maxwell sample may carry
PRONY_PER_DECADE = 3  # relaxation times per decade of the Prony fit (error table: docs/samples.md)
PRONY_MARGIN = 1.0  # [decades] the relaxation times extend this far beyond the band each side
FIT_POINTS_PER_DECADE = 20  # frequencies per decade of the NNLS fit
CHECK_POINTS_PER_DECADE = 100  # frequencies per decade of the error check


@dataclass(frozen=True)
class Parameter:
    """A model parameter: name, unit, bounds and a one-line meaning.

    ``lower`` is excluded unless ``lower_inclusive``; ``upper`` is excluded.
    """

    name: str
    unit: str
    lower: float
    upper: float
    description: str
    lower_inclusive: bool = False

    def check(self, owner: str, value: object) -> float:
        """``value`` as a float, or ``ValueError`` naming ``owner.name`` and the bound."""
        if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
            raise ValueError(f"{owner}.{self.name} must be a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"{owner}.{self.name} must be finite, got {value!r}")
        low_ok = v >= self.lower if self.lower_inclusive else v > self.lower
        if not low_ok or v >= self.upper:
            lo = "[" if self.lower_inclusive else "("
            hi = "inf)" if math.isinf(self.upper) else f"{self.upper:g})"
            raise ValueError(
                f"{owner}.{self.name} must be in {lo}{self.lower:g}, {hi}, got {value!r}")
        return v


def _stiffness(name: str, desc: str, zero: bool = False) -> Parameter:
    return Parameter(name, "N/m", 0.0, math.inf, desc, lower_inclusive=zero)


def _damping(name: str, desc: str, zero: bool = False) -> Parameter:
    return Parameter(name, "N s/m", 0.0, math.inf, desc, lower_inclusive=zero)


_ALPHA = Parameter("alpha", "1", 0.0, 1.0, "springpot exponent, 0 < alpha < 1")


def _omega(omega) -> np.ndarray:
    return np.asarray(omega, dtype=float)


# --------------------------------------------------------------------------- realisation


@dataclass(frozen=True)
class Realisation:
    """State-space form of a sample: spring ``k_inf``, parallel dashpot ``c``, Maxwell arms.

    .. math:: K^*(\\omega) = k_\\infty + i\\omega c
              + \\sum_i k_i \\frac{i\\omega\\tau_i}{1 + i\\omega\\tau_i},
              \\qquad \\tau_i = c_i / k_i                                     \\quad [T6]

    In the time domain each arm carries one internal state, its dashpot's extension e_i:
    the force is F = k_inf u + c du/dt + sum_i k_i (u - e_i) with
    c_i de_i/dt = k_i (u - e_i), a linear ODE that an exponential-Euler step integrates
    exactly for piecewise-constant du/dt. ``magnitude_error`` and ``phase_error`` are the
    worst relative error of |K*| and the worst phase error [rad] against the exact model
    inside ``band`` [rad/s] (zero where ``exact``).
    """

    k_inf: float  # [N/m]
    c: float  # [N s/m]
    arms: tuple[tuple[float, float], ...]  # (k_i [N/m], c_i [N s/m])
    band: tuple[float, float]  # [rad/s]
    exact: bool
    magnitude_error: float = 0.0  # [-]
    phase_error: float = 0.0  # [rad]

    @property
    def relaxation_times(self) -> np.ndarray:
        """tau_i = c_i / k_i [s]."""
        return np.array([ci / ki for ki, ci in self.arms], dtype=float)

    def complex_stiffness(self, omega) -> np.ndarray:
        """K*(omega) [N/m] of the realisation (Eq. T6), complex, shape of ``omega``."""
        w = _omega(omega)
        out = self.k_inf + 1j * w * self.c
        for ki, ci in self.arms:
            z = 1j * w * (ci / ki)
            out = out + ki * z / (1.0 + z)  # [T6]
        return out

    def relaxation(self, t) -> np.ndarray:
        """G(t) = k_inf + sum_i k_i exp(-t/tau_i) [N/m] for t > 0 (Eq. T7)."""
        t = np.asarray(t, dtype=float)
        out = self.k_inf + 0.0 * t
        for ki, ci in self.arms:
            out = out + ki * np.exp(-t * ki / ci)  # [T7]
        return out

    @property
    def equilibrium_stiffness(self) -> float | None:
        """k_inf [N/m], None when it is zero (a fluid)."""
        return self.k_inf if self.k_inf > 0 else None


def realisation_error(exact, realisation: Realisation, band: tuple[float, float] | None = None,
                      points_per_decade: int = CHECK_POINTS_PER_DECADE) -> tuple[float, float]:
    """Worst relative |K*| error and worst phase error [rad] of ``realisation`` in ``band``.

    ``exact`` is a callable omega -> K*(omega); the check grid is log-spaced with
    ``points_per_decade`` points (100 by default, ten times denser than the arms).
    """
    lo, hi = band if band is not None else realisation.band
    n = int(math.ceil(points_per_decade * math.log10(hi / lo))) + 1
    w = np.logspace(math.log10(lo), math.log10(hi), n)
    ke, kr = exact(w), realisation.complex_stiffness(w)
    mag = float(np.max(np.abs(np.abs(kr) / np.abs(ke) - 1.0)))
    phase = float(np.max(np.abs(np.angle(kr / ke))))
    return mag, phase


def _check_band(band) -> tuple[float, float]:
    try:
        lo, hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise ValueError(f"band must be a pair (low, high) in rad/s, got {band!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"band must satisfy 0 < low < high (rad/s), got {band!r}")
    return lo, hi


def springpot_prony(c_alpha: float, alpha: float, band=DEFAULT_BAND, *,
                    per_decade: int = PRONY_PER_DECADE, margin: float = PRONY_MARGIN
                    ) -> tuple[tuple[tuple[float, float], ...], float]:
    """Maxwell arms and a parallel dashpot approximating the springpot c_alpha (i omega)^alpha.

    The springpot's relaxation spectrum is (Eq. T10)

    .. math:: H(\\tau) = c_\\alpha \\frac{\\sin \\pi\\alpha}{\\pi} \\tau^{-\\alpha},
              \\qquad c_\\alpha (i\\omega)^\\alpha
              = \\int_0^\\infty H(\\tau) \\frac{i\\omega\\tau}{1 + i\\omega\\tau}\\, d\\ln\\tau

    Relaxation times are log-spaced, ``per_decade`` a decade, from 10^-margin / high to
    10^margin / low; the non-negative arm weights and dashpot solve a non-negative least
    squares fit (Lawson-Hanson, :func:`~instrument.solvers.nonnegative_least_squares`) of K*
    relative to |K*| on a grid of 20 frequencies a decade over the band. If NNLS fails, the closed-form quadrature of
    Eq. T10 (midpoint rule in ln tau, tails lumped into one long arm and the dashpot) is
    used. The arms carry no spring in parallel: the result is a fluid, like the springpot.

    Returns
    -------
    arms : tuple of (k_i [N/m], c_i [N s/m])
    c : float
        Parallel dashpot [N s/m].
    """
    lo, hi = _check_band(band)
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if per_decade < 1:
        raise ValueError(f"per_decade must be >= 1, got {per_decade!r}")
    step = math.log(10.0) / per_decade
    u_lo = math.log(1.0 / hi) - margin * math.log(10.0)
    u_hi = math.log(1.0 / lo) + margin * math.log(10.0)
    n = int(math.ceil((u_hi - u_lo) / step)) + 1
    u = u_lo + step * np.arange(n)
    pref = c_alpha * math.sin(math.pi * alpha) / math.pi  # [T10]
    # closed-form quadrature: midpoint rule, tails lumped (docs/samples.md)
    k_q = pref * np.exp(-alpha * u) * step  # [T10] H(tau_j) d ln tau
    u_end = u[-1] + step / 2
    k_tail = pref * math.exp(-alpha * u_end) / alpha  # long times: one arm at the centroid
    taus = np.append(np.exp(u), math.exp(u_end + 1.0 / alpha))
    k_q = np.append(k_q, k_tail)
    u_start = u[0] - step / 2
    c_q = pref * math.exp((1.0 - alpha) * u_start) / (1.0 - alpha)  # short times: a dashpot
    # NNLS refinement on the band
    m = int(math.ceil(FIT_POINTS_PER_DECADE * math.log10(hi / lo))) + 1
    w = np.logspace(math.log10(lo), math.log10(hi), m)
    target = c_alpha * (1j * w) ** alpha
    z = 1j * w[:, None] * taus[None, :]
    cols = np.hstack([z / (1.0 + z), 1j * w[:, None]]) / np.abs(target)[:, None]
    a_mat = np.vstack([cols.real, cols.imag])
    b_vec = np.concatenate([(target / np.abs(target)).real, (target / np.abs(target)).imag])
    scale = np.append(np.full(taus.size, c_alpha), c_alpha)  # column scaling
    try:
        x, _ = nonnegative_least_squares(a_mat * scale, b_vec / 1.0, maxiter=50 * a_mat.shape[1])
        x = x * scale
        k_w, c_w = x[:-1], float(x[-1])
    except RuntimeError:
        k_w, c_w = k_q, c_q
    arms = tuple((float(k), float(k * t)) for k, t in zip(k_w, taus, strict=True) if k > 0)
    return arms, c_w


# --------------------------------------------------------------------------- models


class _Model:
    """Shared behaviour of the sample models (each a frozen dataclass)."""

    name: ClassVar[str]
    parameters: ClassVar[tuple[Parameter, ...]]

    def _validate(self) -> None:
        owner = type(self).__name__
        for p in self.parameters:
            object.__setattr__(self, p.name, p.check(owner, getattr(self, p.name)))

    def values(self) -> dict[str, float]:
        """Parameter values by name, in the units of :attr:`parameters`."""
        return {p.name: getattr(self, p.name) for p in self.parameters}

    def to_dict(self) -> dict:
        """``{"model": name, <parameter>: value, ...}``."""
        return {"model": self.name, **self.values()}

    def storage(self, omega) -> np.ndarray:
        """K'(omega) = Re K* [N/m]."""
        return np.real(self.complex_stiffness(omega))

    def loss(self, omega) -> np.ndarray:
        """K''(omega) = Im K* [N/m]."""
        return np.imag(self.complex_stiffness(omega))

    def tan_delta(self, omega) -> np.ndarray:
        """Loss tangent K'' / K' [-]."""
        k = self.complex_stiffness(omega)
        return np.imag(k) / np.real(k)

    def _exact_realisation(self, band) -> Realisation:
        k_inf, c, arms = self._prony()
        return Realisation(k_inf, c, arms, _check_band(band), exact=True)


@dataclass(frozen=True)
class KelvinVoigt(_params.KelvinVoigt, _Model):
    """Spring k in parallel with a dashpot c (the paper's sample, Section 3).

    .. math:: K^* = k + i\\omega c, \\qquad G(t) = k \\;(+\\, c\\,\\delta(t))   \\quad [T1]

    A subclass of :class:`instrument.params.KelvinVoigt`: wherever that one is taken,
    this one is too.
    """

    name: ClassVar[str] = "kelvin-voigt"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        _stiffness("k", "spring", zero=True), _damping("c", "dashpot", zero=True))

    def __post_init__(self) -> None:
        self._validate()

    def complex_stiffness(self, omega) -> np.ndarray:
        """K* = k + i omega c [N/m] (Eq. T1)."""
        w = _omega(omega)
        return self.k + 1j * w * self.c  # [T1]

    def relaxation(self, t) -> np.ndarray:
        """G(t) = k [N/m] for t > 0 (Eq. T1; the impulse c delta(t) left out)."""
        return self.k + 0.0 * np.asarray(t, dtype=float)

    @property
    def equilibrium_stiffness(self) -> float | None:
        """k [N/m]."""
        return self.k

    def _prony(self):
        return self.k, self.c, ()

    def realisation(self, band=DEFAULT_BAND) -> Realisation:
        """Exact: spring k, dashpot c, no arm."""
        return self._exact_realisation(band)


@dataclass(frozen=True)
class Maxwell(_Model):
    """Spring k in series with a dashpot c: a fluid (no equilibrium stiffness).

    .. math:: K^* = k \\frac{i\\omega\\tau}{1 + i\\omega\\tau},\\quad \\tau = c/k, \\qquad
              G(t) = k\\, e^{-t/\\tau}                                          \\quad [T2]
    """

    k: float  # [N/m]
    c: float  # [N s/m]
    name: ClassVar[str] = "maxwell"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        _stiffness("k", "series spring"), _damping("c", "series dashpot"))

    def __post_init__(self) -> None:
        self._validate()

    @property
    def tau(self) -> float:
        """Relaxation time c / k [s]."""
        return self.c / self.k

    def complex_stiffness(self, omega) -> np.ndarray:
        """K* = k i omega tau / (1 + i omega tau) [N/m] (Eq. T2)."""
        z = 1j * _omega(omega) * self.tau
        return self.k * z / (1.0 + z)  # [T2]

    def relaxation(self, t) -> np.ndarray:
        """G(t) = k exp(-t / tau) [N/m] (Eq. T2)."""
        return self.k * np.exp(-np.asarray(t, dtype=float) / self.tau)  # [T2]

    @property
    def equilibrium_stiffness(self) -> float | None:
        """None: a Maxwell body flows under a constant force."""
        return None

    def _prony(self):
        return 0.0, 0.0, ((self.k, self.c),)

    def realisation(self, band=DEFAULT_BAND) -> Realisation:
        """Exact: one arm."""
        return self._exact_realisation(band)


@dataclass(frozen=True)
class Zener(_Model):
    """Standard linear solid: spring k_inf in parallel with a Maxwell arm k1-c1.

    .. math:: K^* = k_\\infty + k_1 \\frac{i\\omega\\tau_1}{1 + i\\omega\\tau_1},\\quad
              \\tau_1 = c_1/k_1, \\qquad G(t) = k_\\infty + k_1 e^{-t/\\tau_1}     \\quad [T3]
    """

    k_inf: float  # [N/m]
    k1: float  # [N/m]
    c1: float  # [N s/m]
    name: ClassVar[str] = "zener"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        _stiffness("k_inf", "equilibrium spring"), _stiffness("k1", "arm spring"),
        _damping("c1", "arm dashpot"))

    def __post_init__(self) -> None:
        self._validate()

    @property
    def tau(self) -> float:
        """Relaxation time c1 / k1 [s]."""
        return self.c1 / self.k1

    def complex_stiffness(self, omega) -> np.ndarray:
        """K* [N/m] (Eq. T3)."""
        z = 1j * _omega(omega) * self.tau
        return self.k_inf + self.k1 * z / (1.0 + z)  # [T3]

    def relaxation(self, t) -> np.ndarray:
        """G(t) = k_inf + k1 exp(-t / tau1) [N/m] (Eq. T3)."""
        return self.k_inf + self.k1 * np.exp(-np.asarray(t, dtype=float) / self.tau)  # [T3]

    @property
    def equilibrium_stiffness(self) -> float | None:
        """k_inf [N/m]."""
        return self.k_inf

    def _prony(self):
        return self.k_inf, 0.0, ((self.k1, self.c1),)

    def realisation(self, band=DEFAULT_BAND) -> Realisation:
        """Exact: spring k_inf and one arm."""
        return self._exact_realisation(band)


@dataclass(frozen=True)
class MaxwellArm:
    """One arm of a generalized Maxwell body: spring k [N/m] in series with dashpot c [N s/m]."""

    k: float
    c: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "k", _stiffness("k", "").check("MaxwellArm", self.k))
        object.__setattr__(self, "c", _damping("c", "").check("MaxwellArm", self.c))


def _arm(value, i: int) -> MaxwellArm:
    if isinstance(value, MaxwellArm):
        return value
    try:
        if isinstance(value, dict):
            unknown = set(value) - {"k", "c"}
            if unknown:
                raise ValueError(f"GeneralizedMaxwell.arms[{i}]: unknown field {sorted(unknown)[0]!r}")
            return MaxwellArm(value["k"], value["c"])
        k, c = value
        return MaxwellArm(k, c)
    except KeyError as exc:
        raise ValueError(f"GeneralizedMaxwell.arms[{i}].{exc.args[0]} is missing") from None
    except ValueError as exc:
        msg = str(exc).replace("MaxwellArm.", f"GeneralizedMaxwell.arms[{i}].")
        raise ValueError(msg) from None
    except TypeError:
        raise ValueError(
            f"GeneralizedMaxwell.arms[{i}] must be {{k, c}} or a pair, got {value!r}") from None


@dataclass(frozen=True)
class GeneralizedMaxwell(_Model):
    """Spring k_inf, parallel dashpot c and Maxwell arms (k_i, c_i) side by side.

    .. math:: K^* = k_\\infty + i\\omega c
              + \\sum_i k_i \\frac{i\\omega\\tau_i}{1 + i\\omega\\tau_i}, \\qquad
              G(t) = k_\\infty + \\sum_i k_i e^{-t/\\tau_i}                      \\quad [T4]

    ``arms`` is a non-empty sequence of :class:`MaxwellArm`, ``{"k", "c"}`` dicts or pairs
    (at most :data:`MAX_ARMS`); k_inf = 0 makes it a fluid.
    """

    k_inf: float = 0.0  # [N/m]
    c: float = 0.0  # [N s/m]
    arms: tuple[MaxwellArm, ...] = field(default=())
    name: ClassVar[str] = "generalized-maxwell"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        _stiffness("k_inf", "equilibrium spring", zero=True),
        _damping("c", "parallel dashpot", zero=True))

    def __post_init__(self) -> None:
        self._validate()
        arms = self.arms
        if isinstance(arms, dict | str) or not hasattr(arms, "__len__"):
            raise ValueError("GeneralizedMaxwell.arms must be a list of {k, c}")
        if len(arms) == 0:
            raise ValueError("GeneralizedMaxwell.arms must hold at least one arm")
        if len(arms) > MAX_ARMS:
            raise ValueError(f"GeneralizedMaxwell.arms holds at most {MAX_ARMS} arms, got {len(arms)}")
        object.__setattr__(self, "arms", tuple(_arm(a, i) for i, a in enumerate(arms)))

    def values(self) -> dict[str, float]:
        """k_inf, c, then k_1, c_1, k_2, c_2, ... (arms numbered from 1)."""
        out = {"k_inf": self.k_inf, "c": self.c}
        for i, arm in enumerate(self.arms, start=1):
            out[f"k_{i}"] = arm.k
            out[f"c_{i}"] = arm.c
        return out

    def to_dict(self) -> dict:
        """``{"model", "k_inf", "c", "arms": [{"k", "c"}, ...]}``."""
        return {"model": self.name, "k_inf": self.k_inf, "c": self.c,
                "arms": [{"k": a.k, "c": a.c} for a in self.arms]}

    def complex_stiffness(self, omega) -> np.ndarray:
        """K* [N/m] (Eq. T4)."""
        w = _omega(omega)
        out = self.k_inf + 1j * w * self.c
        for arm in self.arms:
            z = 1j * w * (arm.c / arm.k)
            out = out + arm.k * z / (1.0 + z)  # [T4]
        return out

    def relaxation(self, t) -> np.ndarray:
        """G(t) [N/m] for t > 0 (Eq. T4; the impulse c delta(t) left out)."""
        t = np.asarray(t, dtype=float)
        out = self.k_inf + 0.0 * t
        for arm in self.arms:
            out = out + arm.k * np.exp(-t * arm.k / arm.c)  # [T4]
        return out

    @property
    def equilibrium_stiffness(self) -> float | None:
        """k_inf [N/m], None when k_inf = 0 (the body flows)."""
        return self.k_inf if self.k_inf > 0 else None

    def _prony(self):
        return self.k_inf, self.c, tuple((a.k, a.c) for a in self.arms)

    def realisation(self, band=DEFAULT_BAND) -> Realisation:
        """Exact: the body itself."""
        return self._exact_realisation(band)


def _springpot(c_alpha: float, alpha: float, omega) -> np.ndarray:
    return c_alpha * (1j * _omega(omega)) ** alpha  # [T5] principal branch: phase alpha pi/2


def _springpot_relaxation(c_alpha: float, alpha: float, t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    with np.errstate(divide="ignore"):
        return c_alpha * t ** (-alpha) / gamma(1.0 - alpha)  # [T8]


def _prony_realisation(model, c_alpha: float, alpha: float, k_inf: float, band) -> Realisation:
    band = _check_band(band)
    arms, c = springpot_prony(c_alpha, alpha, band)
    draft = Realisation(k_inf, c, arms, band, exact=False)
    mag, phase = realisation_error(model.complex_stiffness, draft)
    return Realisation(k_inf, c, arms, band, exact=False, magnitude_error=mag, phase_error=phase)


@dataclass(frozen=True)
class FractionalKelvinVoigt(_Model):
    """Spring k beside a springpot (c_alpha, alpha).

    .. math:: K^* = k + c_\\alpha (i\\omega)^\\alpha, \\qquad
              G(t) = k + \\frac{c_\\alpha t^{-\\alpha}}{\\Gamma(1 - \\alpha)}      \\quad [T5, T8]

    c_alpha in N s^alpha / m, 0 < alpha < 1 (alpha -> 1 is Kelvin-Voigt, alpha -> 0 a spring).
    """

    k: float  # [N/m]
    c_alpha: float  # [N s^alpha/m]
    alpha: float  # [-]
    name: ClassVar[str] = "fractional-kelvin-voigt"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        _stiffness("k", "spring", zero=True),
        Parameter("c_alpha", "N s^alpha/m", 0.0, math.inf, "springpot coefficient"), _ALPHA)

    def __post_init__(self) -> None:
        self._validate()

    def complex_stiffness(self, omega) -> np.ndarray:
        """K* = k + c_alpha (i omega)^alpha [N/m] (Eq. T5)."""
        return self.k + _springpot(self.c_alpha, self.alpha, omega)  # [T5]

    def relaxation(self, t) -> np.ndarray:
        """G(t) = k + c_alpha t^-alpha / Gamma(1 - alpha) [N/m] (Eq. T8)."""
        return self.k + _springpot_relaxation(self.c_alpha, self.alpha, t)  # [T8]

    @property
    def equilibrium_stiffness(self) -> float | None:
        """k [N/m], None when k = 0 (a pure springpot creeps forever)."""
        return self.k if self.k > 0 else None

    def realisation(self, band=DEFAULT_BAND) -> Realisation:
        """Spring k exact, the springpot by a Prony fit over ``band`` (:func:`springpot_prony`)."""
        return _prony_realisation(self, self.c_alpha, self.alpha, self.k, band)


@dataclass(frozen=True)
class PowerLaw(_Model):
    """A pure springpot written about a reference frequency omega0 (structural damping).

    .. math:: K^* = k_0 \\left(\\frac{i\\omega}{\\omega_0}\\right)^\\alpha, \\qquad
              G(t) = \\frac{k_0 (\\omega_0 t)^{-\\alpha}}{\\Gamma(1 - \\alpha)}      \\quad [T9]

    the springpot c_alpha = k0 omega0^-alpha; tan delta = tan(alpha pi / 2) at every omega
    (the power-law rheology of cells, Fabry et al., PRL 87, 148102, 2001). k0 and omega0 are
    not separately identifiable: a fit holds omega0 fixed. It creeps forever.
    """

    k0: float  # [N/m], |K*| at omega0
    alpha: float  # [-]
    omega0: float = 1.0  # [rad/s]
    name: ClassVar[str] = "power-law"
    parameters: ClassVar[tuple[Parameter, ...]] = (
        _stiffness("k0", "|K*| at omega0"), _ALPHA,
        Parameter("omega0", "rad/s", 0.0, math.inf, "reference frequency"))

    def __post_init__(self) -> None:
        self._validate()

    @property
    def c_alpha(self) -> float:
        """The springpot's coefficient k0 omega0^-alpha [N s^alpha/m]."""
        return self.k0 * self.omega0 ** (-self.alpha)

    def complex_stiffness(self, omega) -> np.ndarray:
        """K* = k0 (i omega / omega0)^alpha [N/m] (Eq. T9)."""
        return self.k0 * (1j * _omega(omega) / self.omega0) ** self.alpha  # [T9]

    def relaxation(self, t) -> np.ndarray:
        """G(t) = k0 (omega0 t)^-alpha / Gamma(1 - alpha) [N/m] (Eq. T9)."""
        return _springpot_relaxation(self.c_alpha, self.alpha, t)  # [T9]

    @property
    def equilibrium_stiffness(self) -> float | None:
        """None: a springpot creeps without end under a constant force."""
        return None

    def realisation(self, band=DEFAULT_BAND) -> Realisation:
        """The springpot by a Prony fit over ``band`` (:func:`springpot_prony`); a fluid."""
        return _prony_realisation(self, self.c_alpha, self.alpha, 0.0, band)


SampleModel = KelvinVoigt | Maxwell | Zener | GeneralizedMaxwell | FractionalKelvinVoigt | PowerLaw

MODELS: dict[str, type] = {
    cls.name: cls
    for cls in (KelvinVoigt, Maxwell, Zener, GeneralizedMaxwell, FractionalKelvinVoigt, PowerLaw)
}


def make_sample(model: str, **values) -> SampleModel:
    """The sample model ``model`` (a name of :data:`MODELS`) with its parameters.

    Raises ``ValueError`` for an unknown model, a missing or unknown parameter, or a value
    out of bounds, naming it.
    """
    cls = MODELS.get(model)
    if cls is None:
        raise ValueError(f"model: unknown sample model {model!r}; known: {', '.join(MODELS)}")
    names = [p.name for p in cls.parameters] + (["arms"] if cls is GeneralizedMaxwell else [])
    unknown = [n for n in values if n not in names]
    if unknown:
        raise ValueError(f"{model}.{unknown[0]}: unknown parameter; expected {', '.join(names)}")
    optional = {"omega0"} if cls is PowerLaw else set(names) - {"arms"} if cls is GeneralizedMaxwell else set()
    missing = [n for n in names if n not in values and n not in optional]
    if missing:
        raise ValueError(f"{model}.{missing[0]} is missing")
    return cls(**values)


def sample_from_dict(data: dict) -> SampleModel:
    """Inverse of ``to_dict``: ``{"model": name, ...}``; a dict without ``model`` is Kelvin-Voigt."""
    data = dict(data)
    return make_sample(data.pop("model", KelvinVoigt.name), **data)


def parse_sample(text: str) -> SampleModel:
    """A sample from ``"name:p=v,p=v"``, e.g. ``"zener:k_inf=0.008,k1=0.012,c1=6e-4"``.

    A generalized-Maxwell body's arms are ``arms=k/c;k/c``:
    ``"generalized-maxwell:k_inf=0.01,arms=0.02/2e-4;0.01/1e-2"``.
    """
    name, _, rest = text.strip().partition(":")
    values: dict = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq:
            raise ValueError(f"{name}.{key}: expected name=value")
        try:
            if key == "arms":
                values[key] = [tuple(float(x) for x in arm.split("/")) for arm in raw.split(";")]
                if any(len(a) != 2 for a in values[key]):
                    raise ValueError
            else:
                values[key] = float(raw)
        except ValueError:
            raise ValueError(f"{name}.{key}: cannot read {raw!r} as a number") from None
    return make_sample(name.strip(), **values)
