"""From a session's stored configuration to a gripper that the pipeline can drive.

``simulated``: :class:`instrument.simulator.SimulatedGripper` with the request's virtual
sample, loop rate, readout noise, seeded generator and pacing. ``hardware``: the device at
the configured address, :class:`instrument.hardware.backend.HardwareGripper` (imported only
when a hardware session starts, so the server runs without it).
"""

from __future__ import annotations

import importlib.util
import socket
from collections.abc import Mapping
from typing import Any

import numpy as np

from instrument.config import NoiseConfig
from instrument.device import Gripper
from instrument.params import KelvinVoigt

from .settings import Settings

__all__ = ["open_gripper", "backend_ready", "warm_up", "HARDWARE_PROBE_TIMEOUT"]

HARDWARE_PROBE_TIMEOUT = 0.5  # [s], TCP connect of the health check


def open_gripper(settings: Settings, config: Mapping[str, Any]) -> Gripper:
    """Open the gripper a session's ``config`` (the stored, normalised request) asks for.

    Raises
    ------
    ValueError
        If the configuration names an unknown backend or lacks the simulated sample.
    instrument.device.DeviceError
        If the hardware cannot be reached.
    """
    backend = config["backend"]
    rate_hz = float(config["controller"]["rate_hz"])
    if backend == "simulated":
        from instrument.simulator import SimulatedGripper

        sample = config.get("sample")
        if not sample:
            raise ValueError("sample: required with backend 'simulated'")
        noise = config.get("noise")
        return SimulatedGripper(
            KelvinVoigt(float(sample["k"]), float(sample["c"])),
            rate_hz=rate_hz,
            noise=None if noise is None else NoiseConfig(**noise),
            rng=np.random.default_rng(int(config["seed"])),
            pace=config.get("pace", "fast"),
        )
    if backend == "hardware":
        from instrument.hardware.backend import HardwareGripper

        host, port = settings.hardware_host_port
        return HardwareGripper(host, port)
    raise ValueError(f"backend must be 'simulated' or 'hardware', got {backend!r}")


def backend_ready(settings: Settings, *, hardware_busy: bool = False) -> tuple[bool, str]:
    """Whether the configured backend can take a session, and why not.

    The simulated backend is ready when its module imports; the hardware one when its
    module exists and its address accepts a TCP connection (or it is running a session).
    """
    if settings.backend == "simulated":
        if importlib.util.find_spec("instrument.simulator") is None:
            return False, "the simulator is not installed"
        return True, ""
    if importlib.util.find_spec("instrument.hardware") is None:
        return False, "the hardware backend is not installed"
    if hardware_busy:
        return True, "busy with a session"
    host, port = settings.hardware_host_port
    try:
        with socket.create_connection((host, port), timeout=HARDWARE_PROBE_TIMEOUT):
            return True, ""
    except OSError as exc:
        return False, f"the device at {settings.hardware_address} does not answer: {exc}"


def warm_up(settings: Settings) -> None:
    """Load the measurement pipeline and run the simulator for a few samples.

    The simulator's loop is compiled by numba (cached on disk after the first run: about
    1 s to load, 20 s or more to compile); doing it once at start-up, in a worker thread,
    keeps that out of the first session and its API requests.
    """
    import instrument.measurement  # noqa: F401  (the pipeline and its analysis)
    from instrument.device import Drive
    from instrument.simulator import SimulatedGripper

    gripper = SimulatedGripper(KelvinVoigt(0.01, 0.001), noise=None)
    try:
        gripper.drive(Drive("torque", offset=-1e-9))
        gripper.read(10)
    finally:
        gripper.close()
