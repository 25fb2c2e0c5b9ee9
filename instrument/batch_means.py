"""Means, trends and their covariances by batch means: honest for correlated samples.

A block of samples is cut into contiguous batches; the scatter of the batch means gives the
covariance of the mean (and of a trend's slope), which stays right when the samples are
correlated over less than a batch (closed-loop noise, a slow creep).
"""

from __future__ import annotations

import numpy as np

__all__ = ["batch_trend", "batch_mean_cov"]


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
