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

import os
import sys

__all__ = ["single_threaded_blas", "BLAS_THREAD_VARIABLES"]

# read by each BLAS library when it loads (OpenBLAS, its GotoBLAS names, MKL, BLIS)
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "MKL_NUM_THREADS",
                         "BLIS_NUM_THREADS")


def single_threaded_blas() -> None:
    """Limit every BLAS of this process (numpy's and scipy's) to one thread.

    A library not loaded yet reads the variables above when it loads (they are set to 1, and
    child processes inherit them), so a command that has not imported numpy pays nothing at
    start; the libraries already loaded are limited through threadpoolctl.
    """
    for name in BLAS_THREAD_VARIABLES:
        os.environ[name] = "1"
    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1, user_api="blas")
