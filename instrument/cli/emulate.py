"""``tweezers emulate``: serve the controller box's line protocol with a simulated gripper.

The emulated device holds a virtual sample (``--k``, ``--c``, or ``EMUlate:SAMPle`` on the
link) and runs in real time at its loop rate, with sensor noise, reply latency and faults
injected from the command line (``--fault drop@2`` fires 2 s into the first drive) or with
``EMUlate:FAULt`` on the link. The hardware-backed gripper and the server with
``backend=hardware`` connect to it like to the real box. ``--params FILE`` runs another
gripper than the paper's (a JSON object of GripperParams fields, nested ones as objects, as in
the ``params`` of ``/api/device``); the emulator reports it with ``SYSTem:PARameters?``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import secrets
from pathlib import Path

from .options import add_noise, add_sample, add_seed, non_negative, positive

__all__ = ["register", "parse_fault", "load_params", "run", "emulated_gripper"]

MAX_PARAMS_FILE = 65_536  # [bytes]


def load_params(path: str | Path):
    """The GripperParams of a JSON file (``derived`` values are ignored); ``ValueError``."""
    from ..hardware.protocol import ProtocolError, format_number, params_from_fields

    path = Path(path)
    try:
        if path.stat().st_size > MAX_PARAMS_FILE:
            raise ValueError(f"--params {path}: larger than {MAX_PARAMS_FILE} bytes")
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"--params {path}: cannot read a JSON object ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--params {path}: expected a JSON object of gripper parameters")

    def text(name: str, value) -> str:
        if value is None:
            return f"{name}=none"
        if not isinstance(value, int | float):  # bool is an int: sent as 1 or 0
            raise ValueError(f"--params {path}: {name} must be a number, got {value!r}")
        return f"{name}={format_number(value)}"

    fields = []
    for name, value in data.items():
        if name == "derived":
            continue
        if isinstance(value, dict):
            fields += [text(f"{name}.{inner}", v) for inner, v in value.items()]
        else:
            fields.append(text(name, value))
    try:
        return params_from_fields(fields)
    except ProtocolError as exc:
        raise ValueError(f"--params {path}: {exc.message}") from None


def parse_fault(text: str) -> tuple[str, float]:
    """``NAME`` or ``NAME@SECONDS`` (seconds of active drive before it fires)."""
    from ..hardware.faults import FAULT_HELP

    name, _, delay = text.partition("@")
    if name not in FAULT_HELP:
        raise argparse.ArgumentTypeError(
            f"unknown fault {name!r}; choose from {', '.join(FAULT_HELP)}")
    try:
        seconds = float(delay) if delay else 1.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"fault delay must be seconds, got {delay!r}") from None
    if not math.isfinite(seconds) or seconds < 0:
        raise argparse.ArgumentTypeError(f"fault delay must be >= 0 s, got {delay!r}")
    return name, seconds


def register(subparsers) -> None:
    from ..hardware.protocol import DEFAULT_PORT

    p = subparsers.add_parser(
        "emulate",
        help="serve the controller protocol with a simulated gripper (no hardware needed)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"TCP port (default {DEFAULT_PORT}; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    add_sample(p, required=False, default_k=0.01, default_c=0.001)
    add_noise(p, default=1e-6, shown="1e-06 rad")
    add_seed(p, shown="drawn at random")
    p.add_argument("--latency", type=non_negative, default=0.0,
                   help="reply latency [ms] (default 0)")
    p.add_argument("--rate", type=positive, default=10_000.0,
                   help="device loop rate [Hz] (default 10000)")
    p.add_argument("--speed", type=positive, default=1.0,
                   help="device seconds per wall-clock second (default 1: real time)")
    p.add_argument("--fault", type=parse_fault, action="append", default=[],
                   metavar="NAME[@S]",
                   help="inject a fault S seconds (default 1) into the drive: drop, stall, "
                   "corrupt, trip or drift; repeatable")
    p.add_argument("--params", metavar="FILE", default=None,
                   help="gripper parameters as JSON (default: the paper's gripper, Table 1)")
    p.add_argument("--device-seed", type=int, default=None, metavar="N",
                   help="emulate a fabricated gripper drawn from the tolerances with this seed "
                   "(instrument.fabrication); SYSTem:PARameters? still reports the drawing")
    p.add_argument("--quiet", action="store_true", help="do not log faults and trips")
    p.set_defaults(func=run)


def emulated_gripper(params, sample, *, rate_hz, noise, rng, device_seed=None):
    """The emulator's simulated gripper: ``params``, or a device fabricated from them.

    A fabricated device (``device_seed``) runs its true parameters while the controller
    reports the drawing (its firmware's K_T is the drawing's too), as a real box would.
    """
    import dataclasses

    from ..fabrication import HostView, fabricate
    from ..simulator import SimulatedGripper

    true = params if device_seed is None else fabricate(device_seed, params).true
    sim = SimulatedGripper(sample, params=true, rate_hz=rate_hz, noise=noise, rng=rng,
                           pace="fast", torque_constant=params.comb.torque_constant)
    if device_seed is None:
        return sim
    return HostView(sim, dataclasses.replace(sim.info, params=params))


def run(args: argparse.Namespace) -> int:
    import asyncio  # here: `tweezers measure` starts without it

    import numpy as np

    from ..config import NoiseConfig
    from ..hardware.emulator import ControllerEmulator
    from ..params import DEFAULT_GRIPPER, KelvinVoigt

    if not 0 <= args.port < 65536:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    if not (math.isfinite(args.speed) and 0 < args.speed <= 100):
        raise ValueError(f"--speed must be in (0, 100], got {args.speed}")
    params = DEFAULT_GRIPPER if args.params is None else load_params(args.params)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING,
                        format="%(asctime)s %(message)s")
    seed = secrets.randbits(32) if args.seed is None else args.seed
    gripper = emulated_gripper(
        params, KelvinVoigt(k=args.k, c=args.c), rate_hz=args.rate,
        noise=None if args.noise is None else NoiseConfig(angle_std=args.noise),
        rng=np.random.default_rng(seed), device_seed=args.device_seed)
    emulator = ControllerEmulator(gripper, latency=args.latency / 1000.0, faults=args.fault,
                                  speed=args.speed)

    async def main() -> None:
        host, port = await emulator.start(args.host, args.port)
        gripper_name = "the paper's gripper" if params == DEFAULT_GRIPPER else args.params
        print(f"emulated tweezers controller listening on {host}:{port} "
              f"(k = {args.k:g} N/m, c = {args.c:g} N s/m, {args.rate:g} Hz, "
              f"{gripper_name}, seed {seed})", flush=True)
        try:
            await asyncio.Event().wait()
        finally:
            await emulator.stop_serving()

    try:
        asyncio.run(main())
    except OSError as exc:
        raise ValueError(f"cannot listen on {args.host}:{args.port}: {exc}") from None
    return 0
