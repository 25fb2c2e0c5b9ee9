"""Means, trends and their covariances: from all residuals, or by batch means.

Two estimates of the noise behind a linear regression's residuals:

- white noise (open loop, the readout's own noise): the residual (cross-)covariance per
  sample with the regression's degrees of freedom, ``resid resid^T / (n - p)``
  (:func:`residual_cov` with ``noise="white"``, :func:`line_fit`);
- correlated noise (closed loop): batch means. A block of samples is cut into contiguous
  batches; the scatter of the batch means gives the covariance of the mean (and of a trend's
  slope), which stays right when the samples are correlated over less than a batch
  (:func:`batch_trend`, :func:`batch_mean_cov`, and :func:`residual_cov` with
  ``noise="batch"``, which counts the degrees of freedom the regression took from the
  batch means).

And the readout's own noise under a closed loop (:func:`difference_cov`): the first
differences of the residuals. The motion a loop adds in response to the readout noise is
smooth at the sampling rate and drops out of them; the readout's white noise does not.
"""

from __future__ import annotations

import numpy as np

__all__ = ["batch_trend", "batch_mean_cov", "difference_cov", "line_fit", "residual_cov", "BATCHES"]

BATCHES = 32  # default number of batches


def batch_trend(t, data: np.ndarray, batches: int = 32):
    """Means, linear-trend slopes and their covariances by batch means.

    ``data`` has shape (m, n), ``t`` shape (n,). The block is cut into ``batches`` contiguous
    batches (the oldest samples that do not fill one are dropped); a straight line is fitted to
    the batch means, and the scatter of the batch means about it (``batches - 2`` degrees of
    freedom) gives the covariances: honest when the samples are correlated over less than a
    batch, and not inflated by a slow drift.

    Returns
    -------
    mean, slope : numpy.ndarray, shape (m,)
        The means (at the batches' mean time) and the slopes [unit/s].
    mean_cov, slope_cov : numpy.ndarray, shape (m, m)
    """
    data = np.atleast_2d(np.asarray(data, dtype=float))
    t = np.asarray(t, dtype=float)
    n = data.shape[1]
    if batches < 3 or n < 2 * batches:
        raise ValueError(f"need at least {2 * batches} samples for {batches} batches, got {n}")
    size = n // batches
    start = n - size * batches
    means = data[:, start:].reshape(data.shape[0], batches, size).mean(axis=2)
    tb = t[start:].reshape(batches, size).mean(axis=1)
    dtb = tb - tb.mean()
    sxx = float(dtb @ dtb)
    mean = means.mean(axis=1)
    slope = means @ dtb / sxx
    resid = means - mean[:, None] - slope[:, None] * dtb[None, :]
    scatter = np.atleast_2d(resid @ resid.T) / (batches - 2)
    return mean, slope, scatter / batches, scatter / sxx


def batch_mean_cov(data: np.ndarray, batches: int = 32) -> np.ndarray:
    """Covariance of the means of the rows of ``data`` (shape (m, n)) by batch means."""
    data = np.atleast_2d(np.asarray(data, dtype=float))
    n = data.shape[1]
    if batches < 2 or n < 2 * batches:
        raise ValueError(f"need at least {2 * batches} samples for {batches} batches, got {n}")
    size = n // batches
    trimmed = data[:, n - size * batches:]  # drop the oldest samples that do not fill a batch
    means = trimmed.reshape(data.shape[0], batches, size).mean(axis=2)
    return np.atleast_2d(np.cov(means, ddof=1)) / batches


def residual_cov(resid: np.ndarray, design: np.ndarray, noise: str = "white",
                 batches: int = BATCHES) -> tuple[np.ndarray, float]:
    """Per-sample (long-run) covariance of the noise behind a regression's residuals.

    Parameters
    ----------
    resid : numpy.ndarray, shape (m, n)
        Residuals of m signals fitted by least squares on the same regressors.
    design : numpy.ndarray, shape (p, n)
        The regressors as rows (the residuals are orthogonal to them).
    noise : {"white", "batch"}
        "white": ``resid resid^T / (n - p)``, exact for white noise. "batch": the long-run
        covariance (the sum of the noise's autocovariances, what the variance of a mean over
        n samples is 1/n of) from the means of ``batches`` contiguous batches of the
        residuals, ``size * sum_b m_b m_b^T / dof``, with ``dof = batches - size tr(B H B^T)``
        (B the batch-mean operator, H the regression's hat matrix): the degrees of freedom the
        regression left to the batch means (about ``batches - p``), so that the estimate is
        unbiased on white noise too.

    Returns
    -------
    cov : numpy.ndarray, shape (m, m)
        [unit^2] per sample.
    dof : float
        Its degrees of freedom (for a t or F quantile).
    """
    resid = np.atleast_2d(np.asarray(resid, dtype=float))
    design = np.atleast_2d(np.asarray(design, dtype=float))
    p, n = design.shape
    if resid.shape[1] != n or n <= p:
        raise ValueError(f"need more samples than the {p} regressors and one per residual")
    if noise == "white":
        return np.atleast_2d(resid @ resid.T) / (n - p), float(n - p)
    if noise != "batch":
        raise ValueError(f"noise must be 'white' or 'batch', got {noise!r}")
    if batches < 3 or n < 2 * batches:
        raise ValueError(f"need at least {2 * batches} samples for {batches} batches, got {n}")
    size = n // batches
    start = n - size * batches
    means = resid[:, start:].reshape(resid.shape[0], batches, size).mean(axis=2)
    ab = design[:, start:].reshape(p, batches, size).mean(axis=2)  # B A^T, shape (p, batches)
    gram = design @ design.T
    lost = size * float(np.trace(np.linalg.solve(gram, ab @ ab.T)))  # size tr(B H B^T)
    dof = batches - lost
    if dof < 2:
        raise ValueError(f"{batches} batches leave {dof:.1f} degrees of freedom: use more")
    return size * np.atleast_2d(means @ means.T) / dof, float(dof)


def difference_cov(resid: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-sample covariance of the white (readout) noise in ``resid`` from its first differences.

    ``resid`` has shape (m, n): residuals of m signals sampled together. For white noise e,
    the difference d_t = e_t - e_(t-1) has covariance 2 S, so ``S = d d^T / (2 (n - 1))``;
    a smooth component (a closed loop's response to the noise, a fit's leftover) adds
    (its rate x dt)^2 per difference, negligible at the sampling rate. Consecutive differences
    are correlated (lag 1, coefficient -1/2): the estimate has 2 (n - 1) / 3 degrees of
    freedom.

    Returns
    -------
    cov : numpy.ndarray, shape (m, m)
        [unit^2] per sample.
    dof : float
    """
    resid = np.atleast_2d(np.asarray(resid, dtype=float))
    n = resid.shape[1]
    if n < 3:
        raise ValueError(f"need at least 3 samples for first differences, got {n}")
    d = np.diff(resid, axis=1)
    return np.atleast_2d(d @ d.T) / (2.0 * (n - 1)), 2.0 * (n - 1) / 3.0


def line_fit(t, data: np.ndarray):
    """Means, straight-line slopes and their covariances from all residuals (white noise).

    The same returns as :func:`batch_trend` (means at the samples' mean time), with the
    covariances ``S / n`` and ``S / sum (t - t_mean)^2``, S the residual covariance per sample
    with ``n - 2`` degrees of freedom: exact for white noise and far less scattered than batch
    means (n - 2 degrees of freedom instead of batches - 2).

    Returns
    -------
    mean, slope : numpy.ndarray, shape (m,)
    mean_cov, slope_cov : numpy.ndarray, shape (m, m)
    """
    data = np.atleast_2d(np.asarray(data, dtype=float))
    t = np.asarray(t, dtype=float)
    n = data.shape[1]
    if n < 3:
        raise ValueError(f"need at least 3 samples for a line, got {n}")
    dt = t - t.mean()
    sxx = float(dt @ dt)
    mean = data.mean(axis=1)
    slope = (data - mean[:, None]) @ dt / sxx
    resid = data - mean[:, None] - slope[:, None] * dt[None, :]
    s, _ = residual_cov(resid, np.vstack([np.ones(n), dt]), "white")
    return mean, slope, s / n, s / sxx
