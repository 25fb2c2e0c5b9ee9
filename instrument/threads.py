"""The process's BLAS threads: one.

The analysis multiplies matrices of a few rows by a block's 10^4-10^6 samples (the lock-in's
Gram matrices, the balance's sums). OpenBLAS splits each such product over every core and its
threads then spin-wait for the next one: on two cores that made a virtual measurement cost
about 1.5x the CPU time, and more wall time, than one thread does (``bench/pipeline.py``;
the simulator's own time was inflated as much, since the spinning goes on while it runs). The
applications, the ``tweezers`` commands and the server, call :func:`single_threaded_blas` at
start; a campaign's Dask workers get one thread from Dask's own default
(``distributed.nanny.pre-spawn-environ`` sets ``OPENBLAS_NUM_THREADS=1``).
"""

from __future__ import annotations

__all__ = ["single_threaded_blas"]


def single_threaded_blas() -> None:
    """Limit every BLAS loaded in this process (numpy's and scipy's) to one thread."""
    import scipy.linalg  # noqa: F401  (loads scipy's own BLAS, so that the limit reaches it)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
