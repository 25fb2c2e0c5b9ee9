"""One cell of a campaign: a simulated session run in a Dask worker, as a pure function.

:func:`run_cell` takes the cell's stored session configuration (``SessionSpec.to_config()``,
plain JSON data) and returns plain data: the status, the session result (the same dict a
session of ``POST /api/sessions`` stores: ``finite_or_none(result.to_dict())``), the error,
the wall time the worker spent [s] and the simulated device time [s]. The gripper is opened
by :func:`server.backends.open_gripper`, as for a session: the same seed gives the same
result, bit for bit, whichever worker runs it.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any

from instrument.device import DeviceError, InterlockTripped

from ..backends import SIMULATED_GRIPPER, open_gripper
from ..schemas.common import finite_or_none
from ..settings import Settings
from ..spec import SessionSpec

__all__ = ["run_cell", "cell_crb", "warm_worker"]

# open_gripper reads the settings for the hardware backend only; a cell is simulated.
_SIMULATED = Settings.model_construct(backend="simulated")


def run_cell(config: dict[str, Any]) -> dict[str, Any]:
    """Run the simulated session of ``config``; never raises for a failing measurement.

    Returns
    -------
    dict
        ``status`` ("completed" or "failed"), ``result`` (dict or None), ``error`` (str or
        None), ``wall_seconds`` [s], ``device_seconds`` [s], ``worker`` (host:pid).
    """
    from instrument.events import Frames
    from instrument.measurement import run_measurement

    start = time.perf_counter()
    spec = SessionSpec.from_config(config)
    samples = 0

    def emit(event: object) -> None:
        nonlocal samples
        if isinstance(event, Frames):
            samples += len(event.block)

    status, error, result = "completed", None, None
    gripper = None
    try:
        gripper = open_gripper(_SIMULATED, spec)
        result = finite_or_none(run_measurement(gripper, spec.protocol, emit).to_dict())
    except InterlockTripped as exc:
        status, error = "failed", f"interlock tripped: {exc.reason}"
    except DeviceError as exc:
        status, error = "failed", f"device error: {exc}"
    except Exception as exc:  # a failing cell fails alone, with its error
        status, error = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        if gripper is not None:
            gripper.close()
    return {
        "status": status,
        "result": result,
        "crb": cell_crb(spec, result),
        "error": error,
        "wall_seconds": time.perf_counter() - start,
        "device_seconds": samples / spec.rate_hz,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }


def cell_crb(spec: SessionSpec, result: dict[str, Any] | None) -> dict[str, float] | None:
    """The Cramér-Rao bounds of k and c [N/m, N s/m] for the design the cell used.

    From :func:`instrument.fisher.cramer_rao` at the virtual sample, the readout noise, the
    grip torque and the frequencies the measurement used (the adaptive protocol's probes
    with their :data:`~instrument.measurement.PROBE_PERIODS`), the torque amplitudes
    unknown (what an estimator from the angles alone can reach). None without a result,
    without noise, or for a sample model other than Kelvin-Voigt.
    """
    import math

    from instrument.fisher import cramer_rao
    from instrument.measurement import PROBE_PERIODS
    from instrument.params import KelvinVoigt

    if result is None or spec.noise is None or spec.noise.angle_std <= 0 \
            or not isinstance(spec.sample, KelvinVoigt):  # the bound is of (k, c)
        return None
    omegas = [f["omega"] for f in result.get("per_frequency") or []]
    tau2 = (result.get("operating_point") or {}).get("tau2")
    if not omegas or tau2 is None or not math.isfinite(tau2):
        return None
    ex = spec.protocol.excitation
    planned = len(ex.frequencies) if ex.frequencies is not None else len(omegas)
    periods = [PROBE_PERIODS] * (len(omegas) - planned) + [ex.periods] * planned
    try:
        cov = cramer_rao(SIMULATED_GRIPPER, spec.sample, spec.protocol, spec.noise.angle_std,
                         rate_hz=spec.rate_hz, grip_torque=tau2, frequencies=omegas,
                         periods=periods)
    except (ValueError, ArithmeticError):  # a degenerate design: no bound
        return None
    return {"k": float(math.sqrt(cov[0, 0])), "c": float(math.sqrt(cov[1, 1]))}


def warm_worker() -> str:
    """Load the pipeline and the simulator's compiled loop in this worker (numba cache)."""
    from ..backends import warm_up

    warm_up(_SIMULATED)
    return f"{socket.gethostname()}:{os.getpid()}"
