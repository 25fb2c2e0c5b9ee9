"""One BLAS thread in the applications' processes."""

import os
import subprocess
import sys

import pytest

from instrument.threads import BLAS_THREAD_VARIABLES

CHECK = ("import json, sys; from threadpoolctl import threadpool_info; "
         "print(json.dumps([(i['internal_api'], i['num_threads']) for i in threadpool_info() "
         "if i['user_api'] == 'blas']))")


THREAD_VARIABLES = (*BLAS_THREAD_VARIABLES, "OMP_NUM_THREADS")
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _blas_threads(code: str) -> list:
    """The BLAS libraries and their threads after ``code``, in a process that inherits no
    thread variables (this one's, set by the suite's own single_threaded_blas, would decide
    every answer)."""
    import json

    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    out = subprocess.run([sys.executable, "-c", code + "; " + CHECK], check=True, env=env,
                         capture_output=True, text=True, timeout=120).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.parametrize("order", ["before numpy", "after numpy"])
def test_every_blas_in_the_process_gets_one_thread(order):
    # numpy's and scipy's own OpenBLAS, whether loaded after the call (the variables) or
    # before it (threadpoolctl); scipy's is loaded after it in both cases
    call = "from instrument.threads import single_threaded_blas; single_threaded_blas()"
    code = (f"{call}; import numpy, scipy.linalg" if order == "before numpy"
            else f"import numpy; {call}; import scipy.linalg")
    libs = _blas_threads(code)
    assert len(libs) >= 1
    assert all(n == 1 for _, n in libs), libs


@pytest.mark.skipif(CORES < 2, reason="one core: OpenBLAS takes one thread left alone too, "
                    "so the control cannot tell the limit from the default")
def test_left_alone_openblas_takes_every_core():
    # the control of the test above: no thread variables, no limit
    assert max(n for _, n in _blas_threads("import numpy, scipy.linalg")) > 1


def test_the_command_line_runs_with_one_blas_thread():
    # a real command through instrument.cli.main, then the limits it left
    libs = _blas_threads("import contextlib, io; from server.cli import main; "
                         "f = io.StringIO(); c = contextlib.redirect_stdout(f); c.__enter__(); "
                         "main(['advise']); c.__exit__(None, None, None); import scipy.linalg")
    assert libs and all(n == 1 for _, n in libs), libs
