"""Shared fixtures: a real instrument server (uvicorn in a subprocess) on a free port.

``server_factory(**settings)`` starts one with a temporary SQLite store; every keyword is a
setting (``token="t"``, ``max_simulated_sessions=2``, ``backend="hardware"``, ...) passed as
its ``TWEEZERS_*`` environment variable, exactly as a deployment would configure it. The
returned :class:`LiveServer` has ``url`` (``http://127.0.0.1:<port>``), ``ws_url``,
``database``, and ``kill()`` (SIGKILL, as a crash), ``stop()`` and ``start()`` (again, on
the same database). ``live_server`` is one default server; ``server_url`` its base URL.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
STARTUP_TIMEOUT = 60.0  # [s], first start compiles nothing but imports numpy, scipy, numba


def pytest_configure(config) -> None:
    """Byte-compile the project's own modules once, before any worker or server starts.

    The suite starts a hundred Python processes (servers, command-line calls, Dask and pool
    workers), each importing ``instrument`` and ``server``. Where ``PYTHONDONTWRITEBYTECODE``
    is set no process writes a ``.pyc``, and each would compile every module from source
    again; ``compileall`` writes them regardless (the installed packages' are written by
    ``uv pip install --compile-bytecode``, the README's command). Up-to-date files are left.
    """
    import compileall

    from instrument.threads import single_threaded_blas

    single_threaded_blas()  # as the applications run: each worker, the controller
    if os.environ.get("PYTEST_XDIST_WORKER") is not None:
        return  # a worker: the controller (or a plain run) did it
    for package in ("instrument", "server"):
        compileall.compile_dir(ROOT / package, quiet=1)
    if config.getoption("numprocesses", None):
        # numba's compiled code (cached on disk) too, once here: in a fresh clone the workers
        # would otherwise each compile it at the same time (20-50 s apiece), and a server
        # started meanwhile would miss its start-up deadline. (A run in one process, -n 0,
        # compiles it once where first needed.)
        from server.backends import warm_up
        from server.settings import Settings

        warm_up(Settings(viewer=False))


# The files that take longest (measured in a fresh clone on 2 cores, 40 to 390 s each),
# longest first. pytest-xdist hands out whole files (``--dist loadfile``) in collection
# order; these go first so that the run does not end on one worker finishing a long file
# while the others idle. Only the order changes; a file not named here comes after them.
LONGEST_FILES = (
    "test_calibration", "test_fitting", "test_server_e2e", "test_browser",
    "test_campaign_server", "test_export_server", "test_uncertainty_typea",
    "test_openapi_fuzz", "test_client", "test_hw_server_e2e", "test_api",
    "test_calibrations_api", "test_target", "test_campaign_dask", "test_hw_backend",
    "test_spectroscopy", "test_hw_device_e2e", "test_cli_spectrum", "test_figures",
    "test_session", "test_hw_position", "test_analysis", "test_cli", "test_campaign_browser",
)


def pytest_collection_modifyitems(config, items) -> None:
    """The longest files first (:data:`LONGEST_FILES`), the tests of a file in their order."""
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))


CHROMIUM = "/usr/bin/chromium"  # Debian's package (never `playwright install`)
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def chromium_or_skip() -> str:
    """Path of headless Chromium; without it the browser test skips saying why, or fails
    under ``TWEEZERS_REQUIRE_BROWSER=1`` (set by ``.ci/run``, which installs it)."""
    found = CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")
    if found:
        return found
    message = ("headless Chromium not found at /usr/bin/chromium: install Debian's package "
               "with `apt-get install chromium` (never `playwright install`)")
    if os.environ.get("TWEEZERS_REQUIRE_BROWSER") == "1":
        pytest.fail(message + "; TWEEZERS_REQUIRE_BROWSER=1 requires it")
    pytest.skip(message)



def pool_workers(most: int = 2) -> int:
    """Processes a test's own pool may use: the cores left to this pytest worker (pytest-xdist
    runs ``PYTEST_XDIST_WORKER_COUNT`` of them side by side), at most ``most``, at least 1."""
    share = (os.cpu_count() or 1) // max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    return max(1, min(most, share))


def measure_statistics_only(gripper, config):
    """``run_measurement`` without its two last steps, the sample-model fits
    (``spectroscopy.with_model_fits``) and the uncertainty budget (``uncertainty.with_budget``,
    some thirty re-analyses of the recorded data). They only add the fitted models and the
    type B terms to the result and cost four times the rest of a short run; k and c, their
    statistical stds and their CRBs are the same either way
    (``test_calibration.test_leaving_out_the_fits_and_the_budget_leaves_k_and_c_alone``)."""
    from unittest import mock

    from instrument.measurement import run_measurement, sequence

    with mock.patch.object(sequence, "with_model_fits", lambda result, **_: result), \
            mock.patch.object(sequence, "with_budget", lambda result, *_, **__: result):
        return run_measurement(gripper, config)


def free_port() -> int:
    """A TCP port that was free on the loopback interface a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class LiveServer:
    """A uvicorn process serving ``server.main:app`` configured through the environment."""

    def __init__(self, database: Path, log_path: Path, settings: dict | None = None):
        self.database = Path(database)
        self.log_path = Path(log_path)
        self.settings = {"viewer": False, **(settings or {})}
        self.port = int(self.settings.pop("port", 0)) or free_port()
        self.host = "127.0.0.1"
        self.process: subprocess.Popen | None = None
        self._log = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def __str__(self) -> str:
        return self.url

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("TWEEZERS_")}
        env["XDG_DATA_HOME"] = str(self.database.parent)
        env["TWEEZERS_DATABASE"] = str(self.database)
        env["TWEEZERS_HOST"] = self.host
        env["TWEEZERS_PORT"] = str(self.port)
        for name, value in self.settings.items():
            if isinstance(value, bool):
                value = "true" if value else "false"
            elif isinstance(value, list | tuple):
                value = ",".join(map(str, value))
            env[f"TWEEZERS_{name.upper()}"] = str(value)
        return env

    def start(self) -> LiveServer:
        """Start the process and wait until it answers HTTP and has warmed up."""
        if self.process is not None and self.process.poll() is None:
            raise RuntimeError("the server is already running")
        self._log = open(self.log_path, "ab")  # noqa: SIM115 (kept open while it runs)
        cmd = [sys.executable, "-m", "uvicorn", "server.main:app", "--host", self.host,
               "--port", str(self.port), "--log-level", "warning"]
        self.process = subprocess.Popen(cmd, cwd=ROOT, env=self.env(), stdout=self._log,
                                        stderr=subprocess.STDOUT)
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"the server exited with {self.process.returncode}:\n{self.log()}")
            try:
                health = httpx.get(f"{self.url}/api/health", timeout=1.0).json()
                if not health.get("detail", "").startswith("warming up"):
                    return self  # answering, and done loading the pipeline
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"the server did not answer within {STARTUP_TIMEOUT} s:\n{self.log()}")

    def log(self) -> str:
        """What the server printed so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def kill(self) -> None:
        """SIGKILL: the server dies at once, as in a crash or power cut of the host process."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=10)
        self._close_log()

    def stop(self, timeout: float = 15.0) -> None:
        """SIGTERM, a graceful shutdown (SIGKILL if it takes longer than ``timeout``)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        self._close_log()

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


@pytest.fixture
def server_factory(tmp_path_factory):
    """``make(**settings) -> LiveServer`` (started); every server is stopped at the end."""
    servers: list[LiveServer] = []

    def make(*, database: Path | None = None, **settings) -> LiveServer:
        folder = tmp_path_factory.mktemp("server")
        server = LiveServer(database or folder / "tweezers.sqlite3", folder / "server.log",
                            settings)
        servers.append(server)
        return server.start()

    yield make
    for server in servers:
        server.stop()


@pytest.fixture
def live_server(server_factory) -> LiveServer:
    """One started server with the default settings (simulated backend, no token)."""
    return server_factory()


@pytest.fixture
def server_url(live_server) -> str:
    """Base URL of ``live_server``, e.g. ``http://127.0.0.1:54321``."""
    return live_server.url


def same_result(a, b, rel: float = 1e-9, path: str = "result") -> None:
    """Assert two JSON results are the same: equal structure and text, numbers to ``rel``.

    The same seed gives the same measurement; a Dask worker runs its numpy with one BLAS
    thread, whose sums round differently in the last bits from a multi-threaded process, so
    numbers are compared to 1e-9 relative rather than bit for bit.
    """
    if isinstance(a, dict) and isinstance(b, dict):
        assert set(a) == set(b), f"{path}: keys {sorted(set(a) ^ set(b))}"
        for key in a:
            same_result(a[key], b[key], rel, f"{path}.{key}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), f"{path}: {len(a)} items against {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            same_result(x, y, rel, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=rel, abs_tol=1e-300), f"{path}: {a!r} != {b!r}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"
