"""When a fit's misfit says the model does not describe the data: the std is widened."""

from __future__ import annotations

import math

__all__ = ["mismatch_scale"]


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
