"""Self-calibrations of the server's device: started, run in a worker thread, stored.

:class:`CalibrationManager` runs :func:`instrument.calibration.run_calibration` on the server's
device (the simulated gripper, fabricated or nominal, or the hardware controller), one at a
time and never beside a session of the same backend (the device is busy:
:class:`DeviceBusy`, answered 409). Each calibration is stored per device with the next
version (:meth:`server.store.Store.create_calibration`); sessions created afterwards use the
device's latest completed one (:func:`server.backends.device_record`). A run that finds a
sample between the jaws, or any other failure, ends ``failed`` with the reason.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from instrument.params import KelvinVoigt

from . import backends
from .schemas import finite_or_none
from .settings import Settings
from .store import Store

__all__ = ["CalibrationManager", "DeviceBusy", "CalibrationNotFound"]

log = logging.getLogger(__name__)


class DeviceBusy(RuntimeError):
    """The device runs a session or another calibration."""


class CalibrationNotFound(LookupError):
    """No calibration has this id."""


class CalibrationManager:
    """Starts, follows and stores calibrations of the server's device.

    Parameters
    ----------
    store : Store
        Where calibrations are kept.
    settings : Settings
        The backend and its device.
    sessions : SessionManager
        Asked whether a session holds the device (:meth:`SessionManager.busy`).
    """

    def __init__(self, store: Store, settings: Settings, sessions):
        self.store, self.settings, self.sessions = store, settings, sessions
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="calibration")
        self._running: dict[str, dict[str, Any]] = {}  # id -> {"progress", "message"}
        self._tasks: set[asyncio.Task] = set()

    def create(self, *, sample: KelvinVoigt | None = None, seed: int | None = None,
               name: str = "") -> dict[str, Any]:
        """Store a new calibration (``running``) and start it; its public dict.

        Raises
        ------
        DeviceBusy
            A session of the server's backend runs or waits, or a calibration runs.
        ValueError
            ``sample`` given with the hardware backend (the device holds what it holds).
        """
        backend = self.settings.backend
        if sample is not None and backend == "hardware":
            raise ValueError("sample: must be absent with backend 'hardware' (the device holds it)")
        if self._running:
            raise DeviceBusy("the device is busy: calibration "
                             f"{next(iter(self._running))} is running")
        if self.sessions.busy(backend):
            raise DeviceBusy(f"the device is busy: a {backend} session runs or waits; calibrate "
                             "when it has ended")
        device = backends.device_record(self.store, self.settings)
        seed = secrets.randbits(32) if seed is None else int(seed)
        config = {"name": name, "backend": backend, "seed": seed, "device": device,
                  "sample": None if sample is None else {"k": sample.k, "c": sample.c}}
        calibration_id = secrets.token_hex(8)
        self.store.create_calibration(calibration_id, device["key"], config)
        self._running[calibration_id] = {"progress": 0.0, "message": "starting"}
        task = asyncio.get_running_loop().create_task(
            self._execute(calibration_id, config, sample, seed), name=f"calibration-{calibration_id}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return self.get(calibration_id)

    async def _execute(self, calibration_id: str, config: dict, sample, seed: int) -> None:
        from instrument.calibration import run_calibration

        live = self._running[calibration_id]

        def progress(fraction: float, message: str) -> None:
            live["progress"], live["message"] = float(fraction), message

        def work():
            gripper = backends.open_calibration_gripper(self.settings, config["device"],
                                                        sample=sample, seed=seed)
            try:
                nominal = backends.SIMULATED_GRIPPER if self.settings.backend == "simulated" \
                    else None
                return run_calibration(gripper, nominal=nominal, progress=progress)
            finally:
                gripper.close()

        status, error, result, flagged = "completed", None, None, False
        try:
            cal = await asyncio.get_running_loop().run_in_executor(self._executor, work)
            result = finite_or_none(cal.to_dict())
            flagged = cal.flagged
        except Exception as exc:  # a failing calibration fails alone; the server carries on
            log.info("calibration %s failed: %s", calibration_id, exc)
            status, error = "failed", f"{type(exc).__name__}: {exc}"
        try:
            self.store.finish_calibration(calibration_id, status, error=error, result=result,
                                          flagged=flagged)
        except Exception:
            log.exception("calibration %s: recording its end failed", calibration_id)
        finally:
            self._running.pop(calibration_id, None)

    def public(self, row: dict[str, Any]) -> dict[str, Any]:
        """A stored row with the live progress of a running calibration."""
        out = dict(row)
        live = self._running.get(row["id"])
        out["progress"] = 1.0 if row["status"] == "completed" else (
            live["progress"] if live is not None else 0.0)
        out["message"] = live["message"] if live is not None else ""
        return out

    def get(self, calibration_id: str) -> dict[str, Any]:
        row = self.store.get_calibration(calibration_id)
        if row is None:
            raise CalibrationNotFound(calibration_id)
        return self.public(row)

    def list(self, *, device: str | None = None, limit: int = 50, offset: int = 0):
        rows, total = self.store.list_calibrations(device, limit, offset)
        return [self.public(r) for r in rows], total

    async def shutdown(self) -> None:
        """Wait briefly for a running calibration, then stop the worker."""
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=5.0)
        self._executor.shutdown(wait=False, cancel_futures=True)
