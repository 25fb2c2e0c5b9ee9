"""Moduli in Pa from the sample's complex stiffness and its geometry.

- A prism of length L along BC and cross-section A, in uniaxial strain-free tension or
  compression (its lateral faces free):

  .. math:: E^*(\\omega) = K^*(\\omega)\\,\\frac{L}{A}                            \\quad [M1]

- A sphere of radius R and Poisson ratio nu squeezed between the two flat jaws (taken rigid:
  silicon is some 10^5 times stiffer than a soft sample), with a total approach d (the
  diameter's compression, -u at the grip). Each of the two contacts is a Hertz contact of a
  sphere on a flat (Johnson, *Contact Mechanics*, CUP 1985, Eq. 4.22),
  F = (4/3) E/(1 - nu^2) sqrt(R) delta^(3/2), and by symmetry each indents delta = d/2. The
  two contacts act in series, so the grip's linearised stiffness is
  dF/dd = (1/2) dF/ddelta = E/(1 - nu^2) sqrt(R d / 2), and for small oscillations about the
  held indentation the correspondence principle gives (as for one contact, Mahaffy et al.,
  PRL 85, 880, 2000)

  .. math:: E^*(\\omega) = K^*(\\omega)\\,\\frac{1 - \\nu^2}{\\sqrt{R d / 2}}          \\quad [M2]

Both are E* = g K* with a real factor g [1/m]; E' and E'' in Pa. A geometry's own relative
uncertainty (``*_std`` fields) scales E' and E'' together and is added to the covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spectrum import ComplexSpectrum

__all__ = ["Prism", "Sphere", "Moduli", "moduli"]


def _positive(owner: str, name: str, value: object, zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise ValueError(f"{owner}.{name} must be {'>= 0' if zero else '> 0'}, got {value!r}")
    return v


@dataclass(frozen=True)
class Prism:
    """A prism along BC: ``length`` [m] (the unstressed length between the jaws) and
    cross-section ``area`` [m^2], with optional stds [m], [m^2]."""

    length: float
    area: float
    length_std: float = 0.0
    area_std: float = 0.0
    name = "prism"

    def __post_init__(self) -> None:
        for f in ("length", "area"):
            object.__setattr__(self, f, _positive("Prism", f, getattr(self, f)))
        for f in ("length_std", "area_std"):
            object.__setattr__(self, f, _positive("Prism", f, getattr(self, f), zero=True))

    def factor(self, indentation: float | None = None) -> tuple[float, float]:
        """(g = L / A [1/m], relative std of g) (Eq. M1); ``indentation`` is not used."""
        g = self.length / self.area  # [M1]
        rel = math.hypot(self.length_std / self.length, self.area_std / self.area)
        return g, rel


@dataclass(frozen=True)
class Sphere:
    """A sphere of ``radius`` [m] and Poisson ratio ``poisson`` in [0, 0.5] between flat jaws."""

    radius: float
    poisson: float = 0.5
    radius_std: float = 0.0
    name = "sphere"

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", _positive("Sphere", "radius", self.radius))
        object.__setattr__(self, "radius_std",
                           _positive("Sphere", "radius_std", self.radius_std, zero=True))
        nu = _positive("Sphere", "poisson", self.poisson, zero=True)
        if nu > 0.5:
            raise ValueError(f"Sphere.poisson must be in [0, 0.5], got {self.poisson!r}")
        object.__setattr__(self, "poisson", nu)

    def factor(self, indentation: float | None = None,
               indentation_std: float = 0.0) -> tuple[float, float]:
        """(g = (1 - nu^2) / sqrt(R d / 2) [1/m], relative std of g) (Eq. M2).

        ``indentation`` d [m] is the total approach of the jaws (the diameter's compression,
        > 0); Hertz holds for d much smaller than R (d > R/2 is refused).
        """
        if indentation is None:
            raise ValueError("indentation: a sphere's modulus needs the grip's indentation")
        d = _positive("Sphere", "indentation", indentation)
        if d > self.radius / 2:
            raise ValueError(
                f"indentation {d:.3g} m exceeds half the radius ({self.radius:.3g} m): "
                "Hertz contact does not apply")
        g = (1.0 - self.poisson**2) / math.sqrt(self.radius * d / 2.0)  # [M2]
        rel = 0.5 * math.hypot(self.radius_std / self.radius, indentation_std / d)
        return g, rel


@dataclass(frozen=True, eq=False)
class Moduli(ComplexSpectrum):
    """E*(omega) = E' + i E'' [Pa] with the 2x2 covariance of (E', E'') [Pa^2]."""

    factor: float = 1.0  # g [1/m]


def moduli(geometry: Prism | Sphere, k_star, k_cov, *, indentation: float | None = None,
           indentation_std: float = 0.0) -> Moduli:
    """E* = g K* and its covariance g^2 C_K + rel_g^2 (E' E'')^T (E' E'') (Eqs. M1, M2).

    ``k_star`` [N/m] complex, shape (n,); ``k_cov`` (n, 2, 2) [(N/m)^2]; ``indentation`` [m]
    (the sphere's total approach) with its std.
    """
    k_star = np.atleast_1d(np.asarray(k_star, dtype=complex))
    k_cov = np.asarray(k_cov, dtype=float).reshape(-1, 2, 2)
    if k_cov.shape[0] != k_star.size:
        raise ValueError("k_cov must hold one 2x2 covariance per value of k_star")
    if isinstance(geometry, Sphere):
        g, rel = geometry.factor(indentation, indentation_std)
    elif isinstance(geometry, Prism):
        g, rel = geometry.factor()
    else:
        raise ValueError("geometry must be a Prism or a Sphere")
    e = g * k_star
    vec = np.stack([e.real, e.imag], axis=1)
    cov = g**2 * k_cov + rel**2 * np.einsum("ni,nj->nij", vec, vec)
    return Moduli(e, cov, g)
