"""From a session's :class:`~server.spec.SessionSpec` to a gripper that the pipeline can drive.

``simulated``: :class:`instrument.simulator.SimulatedGripper` with the request's virtual
sample, loop rate, readout noise, seeded generator and pacing. ``hardware``: the device at
the configured address, :class:`instrument.hardware.backend.HardwareGripper` (imported only
when a hardware session starts, so the server runs without it).

What the device is: :func:`describe_device` gives the gripper a backend drives (the simulated
gripper's parameters, or those the hardware controller reports with ``SYSTem:PARameters?``),
for ``/api/device`` and ``/api/model``; :func:`backend_ready` identifies a hardware device
(``*IDN?``) for ``/api/health``, so that another service on its port is not taken for it.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from instrument.config import NoiseConfig
from instrument.device import DeviceInfo, Gripper
from instrument.params import DEFAULT_GRIPPER, GripperParams, KelvinVoigt

from .settings import Settings
from .spec import SessionSpec

__all__ = ["open_gripper", "open_calibration_gripper", "device_key", "device_record",
           "simulated_device", "known_device", "backend_ready", "warm_up", "describe_device", "DeviceDescription",
           "DeviceCache", "HARDWARE_PROBE_TIMEOUT", "SIMULATED_GRIPPER", "SIMULATED_MODEL"]

HARDWARE_PROBE_TIMEOUT = 0.5  # [s], connection and each reply of the device's identification
SIMULATED_GRIPPER = DEFAULT_GRIPPER  # the gripper of the simulated backend (Table 1)
SIMULATED_MODEL = "MEMS tweezers (simulated)"


def device_key(settings: Settings, backend: str | None = None) -> str:
    """The name calibrations of the server's device are stored under.

    ``simulated:nominal`` or ``simulated:seed-N`` (a fabricated device,
    ``TWEEZERS_SIM_DEVICE_SEED``), ``hardware:HOST:PORT``.
    """
    backend = backend or settings.backend
    if backend == "hardware":
        return f"hardware:{settings.hardware_address}"
    seed = settings.sim_device_seed
    return "simulated:nominal" if seed is None else f"simulated:seed-{seed}"


def device_record(store, settings: Settings, backend: str | None = None) -> dict[str, Any]:
    """What a session records of its device: the key and the latest calibration it uses."""
    key = device_key(settings, backend)
    row = store.latest_calibration(key)
    return {"key": key, "calibration_id": None if row is None else row["id"],
            "calibration_version": None if row is None else row["version"],
            "calibration": None if row is None else row["result"]}


def simulated_device(settings: Settings) -> GripperParams:
    """The true parameters of the simulated gripper (fabricated from the device seed)."""
    if settings.sim_device_seed is None:
        return SIMULATED_GRIPPER
    from instrument.fabrication import fabricate

    return fabricate(settings.sim_device_seed, SIMULATED_GRIPPER).true


def known_device(info: DeviceInfo, calibration: Mapping[str, Any] | None,
                 calibration_id: str | None = None) -> DeviceInfo:
    """``info`` as the host knows the device: its drawing, or the calibration's values."""
    if not calibration:
        return info
    from instrument.calibration import Calibration

    cal = Calibration.from_dict(dict(calibration))
    return dataclasses.replace(info, params=cal.params(info.params), calibration=cal.uncertainty,
                               calibration_id=calibration_id or "")


def _simulated(settings: Settings, sample: KelvinVoigt, device: Mapping[str, Any] | None, *,
               rate_hz: float, noise, seed: int, pace: str) -> Gripper:
    """The simulated gripper (its true parameters) behind what the host knows of it."""
    from instrument.fabrication import HostView
    from instrument.simulator import SimulatedGripper

    device = device or {}
    nominal = DeviceInfo("simulated", SIMULATED_MODEL, float(rate_hz), SIMULATED_GRIPPER)
    known = known_device(nominal, device.get("calibration"), device.get("calibration_id"))
    true = simulated_device(settings)
    sim = SimulatedGripper(
        sample, rate_hz=rate_hz, noise=noise, rng=np.random.default_rng(seed), params=true,
        pace=pace, torque_constant=known.params.comb.torque_constant)  # the firmware's K_T
    if known is nominal and true is SIMULATED_GRIPPER:
        return sim
    return HostView(sim, dataclasses.replace(known, readout=sim.info.readout))


def open_gripper(settings: Settings, spec: SessionSpec) -> Gripper:
    """Open the gripper a session's spec asks for (with its device's latest calibration).

    Raises
    ------
    instrument.device.DeviceError
        If the hardware cannot be reached.
    """
    if spec.backend == "simulated":
        assert spec.sample is not None  # SessionSpec's rule: a simulated session has one
        return _simulated(settings, spec.sample, spec.device, rate_hz=spec.rate_hz,
                          noise=spec.noise, seed=spec.seed, pace=spec.pace)
    return _hardware(settings, spec.device)


def _hardware(settings: Settings, device: Mapping[str, Any] | None) -> Gripper:
    from instrument.fabrication import HostView
    from instrument.hardware.backend import HardwareGripper

    host, port = settings.hardware_host_port
    gripper = HardwareGripper(host, port)
    device = device or {}
    if not device.get("calibration"):
        return gripper
    known = known_device(gripper.info, device["calibration"], device.get("calibration_id"))
    # the controller's firmware keeps its own K_T: the host rescales its torques
    scale = known.params.comb.torque_constant / gripper.info.params.comb.torque_constant
    return HostView(gripper, known, torque_scale=scale)


def open_calibration_gripper(settings: Settings, device: Mapping[str, Any], *,
                             sample: KelvinVoigt | None = None, seed: int = 0) -> Gripper:
    """The server's device for a calibration: empty (or with the simulated ``sample`` a
    request left between the jaws), as the host knows it (its last calibration)."""
    if settings.backend == "hardware":
        return _hardware(settings, device)
    return _simulated(settings, sample or KelvinVoigt(0.0, 0.0), device, rate_hz=10_000.0,
                      noise=NoiseConfig(), seed=seed, pace="fast")


def backend_ready(settings: Settings, *, hardware_busy: bool = False) -> tuple[bool, str]:
    """Whether the configured backend can take a session, and why not.

    The simulated backend is ready when its module imports; the hardware one when its
    module exists and the device at its address identifies itself as a tweezers controller
    of a protocol version this host speaks (or it is running a session). Another service
    listening there is reported as such.
    """
    if settings.backend == "simulated":
        if importlib.util.find_spec("instrument.simulator") is None:
            return False, "the simulator is not installed"
        return True, ""
    if importlib.util.find_spec("instrument.hardware") is None:
        return False, "the hardware backend is not installed"
    if hardware_busy:
        return True, "busy with a session"
    from instrument.device import DeviceError
    from instrument.hardware.identify import identify

    host, port = settings.hardware_host_port
    try:
        identity = identify(host, port, timeout=HARDWARE_PROBE_TIMEOUT)
    except DeviceError as exc:
        return False, str(exc)
    return True, identity.name


@dataclass(frozen=True)
class DeviceDescription:
    """The gripper a backend drives: its model name and parameters.

    ``params`` is None when the hardware device cannot tell (``detail`` says why).
    """

    backend: str
    model: str
    params: GripperParams | None
    detail: str | None = None


def describe_device(settings: Settings) -> DeviceDescription:
    """The gripper the configured backend drives (a hardware device is asked over the link).

    Blocking (up to a few :data:`HARDWARE_PROBE_TIMEOUT` for a hardware device): call it from
    a worker thread.
    """
    if settings.backend != "hardware":
        return DeviceDescription(settings.backend, SIMULATED_MODEL, SIMULATED_GRIPPER)
    from instrument.device import DeviceError
    from instrument.hardware.identify import identify

    host, port = settings.hardware_host_port
    try:
        identity = identify(host, port, timeout=HARDWARE_PROBE_TIMEOUT)
    except DeviceError as exc:
        return DeviceDescription("hardware", "MEMS tweezers", None, str(exc))
    return DeviceDescription("hardware", f"{identity.maker} {identity.model}", identity.params)


class DeviceCache:
    """:func:`describe_device`, asked at most once per ``ttl`` seconds (a failure: retried).

    Parameters
    ----------
    ttl : float
        Seconds a description is reused [s].
    clock : callable
        Monotonic clock [s].
    """

    def __init__(self, ttl: float = 10.0, clock=time.monotonic):
        self._ttl = float(ttl)
        self._clock = clock
        self._lock = threading.Lock()
        self._entry: tuple[float, str, DeviceDescription] | None = None

    def get(self, settings: Settings) -> DeviceDescription:
        key = f"{settings.backend}|{settings.hardware_address}"
        with self._lock:
            entry = self._entry
            if entry is not None and entry[1] == key and self._clock() - entry[0] < self._ttl:
                return entry[2]
        found = describe_device(settings)
        with self._lock:
            self._entry = (self._clock(), key, found) if found.params is not None else None
        return found


def warm_up(settings: Settings) -> None:
    """Load the measurement pipeline and run the simulator for a few samples.

    The simulator's loop is compiled by numba (cached on disk after the first run: about
    1 s to load, 20 s or more to compile), and so is the block balance's kernel of the
    analysis; doing it once at start-up, in a worker thread, keeps that out of the first
    session and its API requests.
    """
    import instrument.measurement  # noqa: F401  (the pipeline and its analysis)
    from instrument.device import Drive
    from instrument.estimators.direct import balance_terms
    from instrument.simulator import SimulatedGripper

    gripper = SimulatedGripper(KelvinVoigt(0.01, 0.001), noise=None)
    try:
        gripper.drive(Drive("torque", offset=-1e-9))
        gripper.read(10)
    finally:
        gripper.close()
    zeros = np.zeros(2)
    balance_terms(DEFAULT_GRIPPER, zeros, zeros, zeros, zeros)  # the block balance's kernel
