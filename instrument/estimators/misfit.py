"""When a fit's misfit says the model does not describe the data: the std is widened."""

from __future__ import annotations

import math

from scipy import special

__all__ = ["MISFIT_LEVEL", "misfit_p_value", "mismatch_scale"]

MISFIT_LEVEL = 0.01  # p-value below which the misfit is significant


def misfit_p_value(chi2: float, dof: int, noise_dof: float = math.inf) -> float:
    """p-value of a weighted residual sum ``chi2`` with ``dof`` degrees of freedom.

    With weights from known variances chi2 follows the chi-square law with ``dof`` degrees of
    freedom; with variances estimated on ``noise_dof`` degrees of freedom, chi2 / dof follows
    the F law F(dof, noise_dof) (which tends to the former as ``noise_dof`` grows).
    """
    if dof <= 0 or not math.isfinite(chi2):
        return math.nan
    if math.isfinite(noise_dof) and noise_dof < 1e6:
        return float(special.fdtrc(dof, noise_dof, chi2 / dof))  # scipy.stats.f.sf
    return float(special.chdtrc(dof, chi2))  # scipy.stats.chi2.sf


def mismatch_scale(chi2: float, dof: int, noise_dof: float = math.inf,
                   level: float = MISFIT_LEVEL) -> float:
    """Variance factor for a fit whose misfit is significant (Birge ratio), else 1.

    ``chi2 / dof`` when the misfit's p-value (:func:`misfit_p_value`) is below ``level``
    (pure noise does so a fraction ``level`` of the time): the residuals then say the model
    does not describe the data to within the noise (nonlinearity, drift, a wrong noise model),
    and the std is widened to match. Never with ``dof <= 2``: so few residuals cannot tell a
    misfit from noise (chi2 / dof of a 2-dof fit is above 4.6 one time in a hundred by chance,
    and would inflate the variance of the std itself).
    """
    if dof <= 2 or not math.isfinite(chi2):
        return 1.0
    if misfit_p_value(chi2, dof, noise_dof) < level:
        return max(chi2 / dof, 1.0)
    return 1.0
