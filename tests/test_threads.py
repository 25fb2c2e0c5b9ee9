"""One BLAS thread in the applications' processes."""

import os
import subprocess
import sys

CHECK = ("import json, sys; from threadpoolctl import threadpool_info; "
         "print(json.dumps([(i['internal_api'], i['num_threads']) for i in threadpool_info() "
         "if i['user_api'] == 'blas']))")


THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "GOTO_NUM_THREADS",
                    "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def _blas_threads(code: str, clean: bool = False) -> list:
    import json

    env = {k: v for k, v in os.environ.items() if not (clean and k in THREAD_VARIABLES)}
    out = subprocess.run([sys.executable, "-c", code + "; " + CHECK], check=True, env=env,
                         capture_output=True, text=True, timeout=120).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_every_blas_in_the_process_gets_one_thread():
    # numpy's and scipy's own OpenBLAS (scipy loaded by the call itself)
    libs = _blas_threads("from instrument.threads import single_threaded_blas; "
                         "single_threaded_blas()")
    assert len(libs) >= 1
    assert all(n == 1 for _, n in libs), libs
    if len(os.sched_getaffinity(0)) > 1:
        # the control: left alone (no thread variables), OpenBLAS takes every core
        assert max(n for _, n in _blas_threads("import numpy, scipy.linalg", clean=True)) > 1


def test_the_command_line_runs_with_one_blas_thread():
    # a real command through instrument.cli.main, then the limits it left
    libs = _blas_threads("import contextlib, io; from server.cli import main; "
                         "f = io.StringIO(); c = contextlib.redirect_stdout(f); c.__enter__(); "
                         "main(['advise']); c.__exit__(None, None, None)")
    assert libs and all(n == 1 for _, n in libs), libs
