"""An emulator of the tweezers' controller box, serving the line protocol over TCP.

The box runs the device's real-time loop; here a :class:`~instrument.simulator.SimulatedGripper`
stands in for it. A background task advances the simulation with the wall clock (``speed``
times faster if asked) into a bounded ring buffer of samples; ``DATA?`` returns the next
samples, waiting for them as a real device would. Connections are served with asyncio
streams; commands of one connection run in order, except ``ABORt``/``STOP``, which act the
moment their line arrives (even while a ``DATA?`` is waiting) and are answered in order.

One connection controls the device: the one holding its lock (``SYSTem:LOCK``, or the first
to send a command that changes the device while nobody holds it). Every other connection
may query and read samples, and send ``ABORt``; a command that would drive, reset or retune
the device from there is refused with error 204. Every change of the drive (a drive
command, an emergency stop, a reset, a trip) increments the drive sequence number that each
sample block carries, so the host sees at once when its drive is no longer in force.

Like a real box, the emulator stops the drive by itself when the host that commands it
goes away: if the controlling connection closes while the drive is on, it zeroes both
voltages and trips ("link to the host lost"). Faults are injected with
``EMUlate:FAULt`` or from the command line (see :data:`instrument.hardware.faults.FAULT_HELP`); each arms once and fires
after the given seconds of active drive.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..device import TRACE_FIELDS, Drive, InterlockTripped, RegulatorSettings, SampleBlock
from ..params import KelvinVoigt
from ..samples import GeneralizedMaxwell, parse_sample
from ..simulator import SimulatedGripper
from .faults import FaultSchedule, corrupt_line
from .protocol import (
    DEVICE_MAKER,
    DEVICE_MODEL,
    MAX_COMMAND_LINE,
    PROTOCOL_VERSION,
    Command,
    ProtocolError,
    encode_block,
    format_error,
    format_ok,
    params_to_fields,
    parse_command,
    quote,
    readout_to_fields,
)

__all__ = ["ControllerEmulator", "EmulatorThread", "FIRMWARE", "sample_spec"]

log = logging.getLogger(__name__)

FIRMWARE = f"emulator-{PROTOCOL_VERSION}"
ERROR_QUEUE = 16  # SCPI error queue length (overflow replaces the newest with -350)
COMMAND_QUEUE = 64  # pending commands per connection before -350
REPLY_BACKLOG = 4096  # unsent replies after which a connection is closed
TICK = 0.005  # [s] between two advances of the simulation
MAX_CATCH_UP = 0.5  # [s] of samples computed at most in one tick (else the clock is rebased)
DRIVE_HISTORY = 256  # drive changes remembered (to tell the drive in force at a buffered sample)
CONTROL_COMMANDS = frozenset({"*RST", "*CLS", "REG:GAIN", "REG:POS", "DRIV:OFF", "DRIV:TORQ",
                              "DRIV:REG", "DRIV:POS", "DRIV:MULT:LINE", "DRIV:MULT"})


def sample_spec(sample) -> str:
    """The ``name:p=v,...`` text of a sample (what :func:`instrument.samples.parse_sample`
    reads back); a plain :class:`instrument.params.KelvinVoigt` is ``kelvin-voigt``."""
    if not hasattr(sample, "name"):
        return f"kelvin-voigt:k={sample.k!r},c={sample.c!r}"
    if isinstance(sample, GeneralizedMaxwell):
        arms = ";".join(f"{arm.k!r}/{arm.c!r}" for arm in sample.arms)
        return f"{sample.name}:k_inf={sample.k_inf!r},c={sample.c!r},arms={arms}"
    return sample.name + ":" + ",".join(f"{k}={v!r}" for k, v in sample.values().items())


@dataclass(eq=False)
class _Connection:
    """One host connection and the faults aimed at it."""

    ident: int
    writer: asyncio.StreamWriter
    stalled: bool = False
    corrupt_next: bool = False
    cursor: int = 0  # next sample index a DATA? without start returns on this connection

    def drop(self) -> None:
        self.writer.transport.abort()


class _LineTooLong(Exception):
    pass


async def _read_line(reader: asyncio.StreamReader, limit: int) -> bytes | None:
    """The next ``\\n``-terminated line, None at end of stream; too long: discard, raise."""
    try:
        return await reader.readuntil(b"\n")
    except asyncio.IncompleteReadError as exc:
        return exc.partial if exc.partial else None
    except asyncio.LimitOverrunError as exc:
        await reader.readexactly(exc.consumed)
        while True:  # discard up to and including the next terminator
            try:
                await reader.readuntil(b"\n")
                break
            except asyncio.LimitOverrunError as more:
                await reader.readexactly(more.consumed)
            except asyncio.IncompleteReadError:
                break
        raise _LineTooLong() from None


class ControllerEmulator:
    """The controller box around a simulated gripper.

    Parameters
    ----------
    gripper : SimulatedGripper
        The device model (sample, noise, seed and rate are set on it).
    latency : float
        Delay of every reply [s] (network and controller stack).
    faults : sequence of (name, delay)
        Faults armed from the start; each fires after ``delay`` seconds of active drive.
    speed : float
        Device seconds per wall-clock second (1: real time).
    buffer_seconds : float
        Depth of the sample ring buffer [s of samples].
    drift_rate, drift_limit : float
        Offset drift of the readout under the ``drift`` fault [rad/s], and the offset at which
        the readout's self-check trips [rad].
    clock : callable
        Wall clock [s] that paces the simulation.
    serial : str
        Serial number reported by ``*IDN?``.
    """

    def __init__(
        self,
        gripper: SimulatedGripper,
        *,
        latency: float = 0.0,
        faults: tuple[tuple[str, float], ...] | list[tuple[str, float]] = (),
        speed: float = 1.0,
        buffer_seconds: float = 10.0,
        drift_rate: float = 2e-4,
        drift_limit: float = 5e-5,
        clock: Callable[[], float] = time.monotonic,
        serial: str = "EMU-0001",
    ):
        for name, value in (("latency", latency), ("speed", speed),
                            ("buffer_seconds", buffer_seconds), ("drift_rate", drift_rate),
                            ("drift_limit", drift_limit)):
            if not math.isfinite(value) or value < 0 or (value == 0 and name != "latency"):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        self._sim = gripper
        self._rate = gripper.info.rate_hz
        self._latency = float(latency)
        self._speed = float(speed)
        self._cap = max(int(buffer_seconds * self._rate), 1)
        self._ring = np.zeros((len(TRACE_FIELDS), self._cap))
        self._produced = 0  # samples computed so far (index of the next one)
        self._drive_seq = 0  # drive sequence number: +1 at every change of the drive
        # (first sample index, sequence number, what changed it) of the recent drive changes
        self._drive_log: deque[tuple[int, int, str]] = deque([(0, 0, "device started")],
                                                            maxlen=DRIVE_HISTORY)
        self._trip: str | None = None
        self._trip_index: int | None = None  # index of the sample at which the trip happened
        self._drive = Drive("off")
        self._t0 = 0.0
        self._staged: dict[int, tuple[float, float, float]] = {}  # multisine lines by index
        self._gains = RegulatorSettings()
        self._errors: deque[tuple[int, str]] = deque()
        self._faults = FaultSchedule()
        for name, delay in faults:
            self.arm_fault(name, delay)
        self._drift_from: int | None = None
        self._drift_rate = drift_rate
        self._drift_limit = drift_limit
        self._clock = clock
        self._serial = serial
        self._controller: _Connection | None = None
        self._connections: set[_Connection] = set()
        self._next_ident = 0
        self._new_data: asyncio.Event | None = None
        self._server: asyncio.base_events.Server | None = None
        self._ticker: asyncio.Task | None = None

    # -- the device model ------------------------------------------------------------------
    @property
    def rate_hz(self) -> float:
        return self._rate

    @property
    def voltages(self) -> tuple[float, float]:
        """Drive voltages (v2, v4) applied now [V]."""
        return self._sim.voltages

    @property
    def tripped(self) -> str | None:
        return self._trip

    def arm_fault(self, name: str, delay: float = 0.0) -> None:
        """Arm a fault (see :data:`~instrument.hardware.faults.FAULT_HELP`) to fire after
        ``delay`` s of active drive; ``"none"`` disarms them all."""
        self._faults.arm(name, delay)

    def _driving(self) -> bool:
        return self._drive.mode != "off" and self._trip is None

    def _set_trip(self, reason: str, index: int) -> None:
        if self._trip is not None:
            return
        self._sim.stop()
        self._trip = reason
        self._trip_index = index
        self._drive = Drive("off")
        self._drive_changed(index + 1, f"interlock tripped: {reason}")
        log.warning("interlock tripped: %s", reason)

    def _drive_changed(self, index: int, what: str) -> int:
        """Record a change of the drive acting from sample ``index``; the new sequence number."""
        index = max(index, self._drive_log[-1][0])
        self._drive_seq += 1
        self._drive_log.append((index, self._drive_seq, f"{what} at t = {index / self._rate:.4f} s"))
        return self._drive_seq

    def _drive_at(self, index: int) -> tuple[int, str]:
        """Drive sequence number and the change that started it, in force at sample ``index``."""
        for first, seq, what in reversed(self._drive_log):
            if first <= index:
                return seq, what
        first, seq, what = self._drive_log[0]  # older than the history: the oldest known
        return seq, what

    def _stop(self, what: str = "drive stopped") -> float:
        """Both voltages to zero from the next sample on; the device time of that sample."""
        self._sim.stop()
        self._drive = Drive("off")
        self._drive_changed(self._produced, what)
        return self._produced / self._rate

    def _clear(self, what: str = "device cleared") -> None:
        self._sim.reset()
        self._drive_changed(self._produced, what)
        self._drive = Drive("off")
        self._trip = None
        self._trip_index = None
        self._drift_from = None
        self._errors.clear()

    def _push_error(self, code: int, message: str) -> None:
        if len(self._errors) >= ERROR_QUEUE:
            self._errors[-1] = (-350, "Queue overflow")
        else:
            self._errors.append((code, message))

    def _advance(self, n: int) -> None:
        """Compute the next ``n`` samples of the device loop into the ring buffer."""
        remaining = n
        while remaining > 0:
            block = self._sim.read(remaining)
            got = len(block)
            if got == 0:
                break
            data = np.stack([getattr(block, name) for name in TRACE_FIELDS])
            first = self._produced
            if self._drift_from is not None:
                offset = self._drift_rate * (first + np.arange(got) - self._drift_from) / self._rate
                data[1] += offset
                data[2] += offset
            idx = (first + np.arange(got)) % self._cap
            self._ring[:, idx] = data
            self._produced += got
            remaining -= got
            if block.trip is not None:
                self._set_trip(block.trip, self._produced - 1)
        if self._drift_from is not None and self._trip is None:
            offset = self._drift_rate * (self._produced - self._drift_from) / self._rate
            if offset >= self._drift_limit:
                self._set_trip(
                    f"capacitive readout self-check at t = {self._produced / self._rate:.3f} s: "
                    f"the angle offset drifted by {offset:.1e} rad (limit "
                    f"{self._drift_limit:.1e} rad); recalibrate the readout", self._produced,
                )
        if self._driving():
            for name in self._faults.advance(n / self._rate):
                self._fire(name)

    def _fill_dead(self, n: int) -> None:
        """Time goes on without the loop: ``n`` samples of zeros (time stamps kept)."""
        index = self._produced + np.arange(n)
        self._ring[:, index % self._cap] = 0.0
        self._ring[0, index % self._cap] = index / self._rate
        self._produced += n

    def _fire(self, name: str) -> None:
        log.warning("injecting fault %r", name)
        conn = self._controller
        if name == "trip":
            self._set_trip(
                f"over-voltage interlock at t = {self._produced / self._rate:.3f} s: the "
                "high-voltage driver of comb drive 2 reported a fault (injected)",
                self._produced,
            )
        elif name == "drift":
            self._drift_from = self._produced
        elif conn is not None and name == "drop":
            self._disconnected(conn)
            conn.drop()
        elif conn is not None and name == "stall":
            conn.stalled = True
        elif conn is not None and name == "corrupt":
            conn.corrupt_next = True

    def _disconnected(self, conn: _Connection) -> None:
        self._connections.discard(conn)
        if conn is not self._controller:
            return
        self._controller = None  # the lock goes with the connection
        if self._driving():
            self._set_trip(
                f"link to the host lost at t = {self._produced / self._rate:.3f} s while "
                "driving: the controller's watchdog stopped the drive", self._produced,
            )

    # -- commands --------------------------------------------------------------------------
    def _take_control(self, conn: _Connection) -> None:
        """Give ``conn`` the lock if nobody holds it; refuse (204) if another connection does."""
        if self._controller is None:
            self._controller = conn
        elif self._controller is not conn:
            raise ProtocolError(
                204, f"locked by another connection (connection {self._controller.ident} "
                "controls the device; this one may only query, read and ABORt)")

    def _lock_state(self, conn: _Connection) -> str:
        if self._controller is None:
            return "free"
        return "this" if self._controller is conn else "other"

    async def _execute(self, cmd: Command, conn: _Connection) -> str:
        h, a = cmd.header, cmd.args
        if h in CONTROL_COMMANDS:
            self._take_control(conn)
        if h == "*IDN?":
            return format_ok(DEVICE_MAKER, f"{DEVICE_MODEL} controller (emulated)", self._serial,
                             FIRMWARE)
        if h == "SYST:LOCK":
            self._take_control(conn)
            return format_ok()
        if h == "SYST:LOCK?":
            return format_ok(self._lock_state(conn))
        if h == "SYST:LOCK:REL":
            if self._controller is conn:
                if self._drive.mode != "off":
                    self._stop(f"control released by connection {conn.ident}")
                self._controller = None
            elif self._controller is not None:
                self._take_control(conn)  # raises: another connection holds the lock
            return format_ok()
        if h == "*RST":
            self._clear(f"*RST from connection {conn.ident}")
            self._staged.clear()
            self._gains = RegulatorSettings()
            self._sim.configure(self._gains)
            return format_ok()
        if h == "*CLS":
            self._clear(f"*CLS from connection {conn.ident}")
            return format_ok()
        if h == "SYST:VERS?":
            return format_ok(PROTOCOL_VERSION)
        if h == "SYST:ERR?":
            code, message = self._errors.popleft() if self._errors else (0, "No error")
            return format_ok(code, quote(message))
        if h == "SYST:RATE?":
            return format_ok(self._rate)
        if h == "SYST:PAR?":
            return format_ok(*params_to_fields(self._sim.info.params))
        if h == "SYST:READ?":
            return format_ok(*readout_to_fields(self._sim.info.readout))
        if h == "REG:GAIN":
            cutoff = a[3] if len(a) > 3 else self._gains.derivative_cutoff_hz
            gains = dataclasses.replace(self._gains, ki=a[0], kp=a[1], kd=a[2],
                                        derivative_cutoff_hz=cutoff)
            self._sim.configure(gains)
            self._gains = gains
            return format_ok()
        if h == "REG:GAIN?":
            g = self._gains
            return format_ok(g.ki, g.kp, g.kd, g.derivative_cutoff_hz)
        if h == "REG:POS":
            gains = dataclasses.replace(self._gains, position_ki=a[0], position_kp=a[1],
                                        position_kd=a[2])
            self._sim.configure(gains)
            self._gains = gains
            return format_ok()
        if h == "REG:POS?":
            g = self._gains
            return format_ok(g.position_ki, g.position_kp, g.position_kd)
        if h in ("DRIV:OFF", "DRIV:TORQ", "DRIV:REG", "DRIV:POS", "DRIV:MULT"):
            return self._drive_command(cmd, conn)
        if h == "DRIV:MULT:LINE":
            self._staged[int(a[0])] = (float(a[1]), float(a[2]), float(a[3]))
            return format_ok()
        if h == "DRIV?":
            d = self._drive
            return format_ok(d.mode, d.offset, d.amplitude, d.omega, d.ramp, self._t0,
                             self._drive_seq)
        if h == "DATA?":
            return await self._data(conn, int(a[0]), None if len(a) < 2 else int(a[1]))
        if h == "DATA:IND?":
            return format_ok(self._produced)
        if h == "STAT:TRIP?":
            return format_ok(0) if self._trip is None else format_ok(1, quote(self._trip))
        if h == "EMU:SAMP":
            self._sim.set_sample(KelvinVoigt(k=a[0], c=a[1]))
            return format_ok()
        if h == "EMU:SAMP?":
            sample = self._sim.sample
            if not isinstance(sample, KelvinVoigt):
                raise ProtocolError(-224, f"the sample is a {sample.name} body, not "
                                          "Kelvin-Voigt; ask EMUlate:SAMPle:MODel?")
            return format_ok(sample.k, sample.c)
        if h == "EMU:SAMP:MOD":
            try:
                sample = parse_sample(str(a[0]))
                self._sim.set_sample(sample)
            except ValueError as exc:
                raise ProtocolError(-224, str(exc)) from None
            return format_ok()
        if h == "EMU:SAMP:MOD?":
            return format_ok(quote(sample_spec(self._sim.sample)))
        if h == "EMU:FAUL":
            self.arm_fault(str(a[0]), float(a[1]) if len(a) > 1 else 0.0)
            return format_ok()
        if h == "EMU:FAUL?":
            first = self._faults.first()
            return format_ok("none") if first is None else format_ok(first[0], first[1])
        if h == "EMU:VOLT?":
            return format_ok(*self.voltages)
        if h == "EMU:LAT":
            self._latency = float(a[0]) / 1000.0
            return format_ok()
        if h == "EMU:LAT?":
            return format_ok(self._latency * 1000.0)
        raise ProtocolError(-113, f"{h} is not served here")  # pragma: no cover

    def _drive_command(self, cmd: Command, conn: _Connection) -> str:
        """A drive command of the controlling connection (the caller checked the lock)."""
        if cmd.header == "DRIV:OFF":
            self._t0 = self._stop(f"DRIV:OFF from connection {conn.ident}")
            return format_ok(self._t0, self._drive_seq)
        if self._trip is not None:
            raise InterlockTripped(self._trip)
        if cmd.header == "DRIV:MULT":
            mode, offset, ramp, count = cmd.args
            missing = [i for i in range(int(count)) if i not in self._staged]
            if missing:
                raise ProtocolError(-224, f"multisine line {missing[0]} is not staged "
                                    "(DRIVe:MULTisine:LINE)")
            if mode == "torque" and not -1e-6 <= offset <= 1e-6:
                raise ProtocolError(-222, "offset is outside [-1e-06, 1e-06] N m")
            drive = Drive(mode, float(offset), ramp=float(ramp),
                          lines=tuple(self._staged[i] for i in range(int(count))))
        else:
            mode = {"DRIV:TORQ": "torque", "DRIV:REG": "regulate",
                    "DRIV:POS": "position"}[cmd.header]
            offset, amplitude, omega, ramp = (float(v) for v in cmd.args)
            drive = Drive(mode, offset, amplitude, omega, ramp)
        self._t0 = self._sim.drive(drive)
        self._drive = drive
        seq = self._drive_changed(int(round(self._t0 * self._rate)),
                                  f"{cmd.header} from connection {conn.ident}")
        return format_ok(self._t0, seq)

    async def _data(self, conn: _Connection, count: int, start: int | None) -> str:
        if start is None:
            start = conn.cursor
        if start < self._produced - self._cap:
            raise ProtocolError(
                202, f"samples from index {start} are no longer buffered (the device keeps "
                f"the last {self._cap / self._rate:g} s; the host read too slowly)")
        if start > self._produced + 60 * self._rate:
            raise ProtocolError(-222, f"start index {start} is more than 60 s ahead")
        end, trip = start + count, None
        while True:
            ti = self._trip_index
            if ti is not None and start <= ti < end and self._produced > ti:
                end, trip = ti + 1, self._trip
                break
            if self._produced >= end:
                break
            event = self._new_data
            assert event is not None
            await event.wait()
        idx = np.arange(start, end) % self._cap
        data = self._ring[:, idx]
        conn.cursor = max(conn.cursor, end)
        seq, event = self._drive_at(end - 1)
        return encode_block(start, SampleBlock(*data, trip=trip), seq, event)

    # -- connections -----------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        self._next_ident += 1
        conn = _Connection(self._next_ident, writer)
        self._connections.add(conn)
        replies: asyncio.Queue = asyncio.Queue()
        commands: asyncio.Queue = asyncio.Queue()
        tasks = [asyncio.create_task(self._write_replies(conn, replies)),
                 asyncio.create_task(self._run_commands(conn, commands))]

        def answer_now(text: str) -> None:
            fut = loop.create_future()
            fut.set_result(text)
            replies.put_nowait((loop.time(), fut))

        try:
            while True:
                try:
                    line = await _read_line(reader, MAX_COMMAND_LINE)
                except _LineTooLong:
                    if not conn.stalled:
                        self._push_error(-363, "input line too long")
                        answer_now(format_error(-363, f"line exceeds {MAX_COMMAND_LINE} bytes"))
                    continue
                if line is None:
                    break
                if conn.stalled:
                    continue
                if replies.qsize() >= REPLY_BACKLOG:  # a host that sends but never reads
                    log.warning("connection %d does not read its replies; closing it", conn.ident)
                    break
                try:
                    cmd = parse_command(line)
                except ProtocolError as exc:
                    self._push_error(exc.code, exc.message)
                    answer_now(format_error(exc.code, exc.message))
                    continue
                if cmd.header in ("ABOR", "STOP"):  # acts at once, answered in order
                    t = self._stop(f"{cmd.header} from connection {conn.ident}")
                    answer_now(format_ok(t, self._drive_seq))
                elif commands.qsize() >= COMMAND_QUEUE:
                    self._push_error(-350, "Queue overflow")
                    answer_now(format_error(-350, "too many pending commands"))
                else:
                    fut = loop.create_future()
                    replies.put_nowait((loop.time(), fut))
                    commands.put_nowait((cmd, fut))
        except (ConnectionError, OSError):
            pass
        finally:
            for task in tasks:
                task.cancel()
            self._disconnected(conn)
            with contextlib.suppress(Exception):
                writer.close()

    async def _run_commands(self, conn: _Connection, commands: asyncio.Queue) -> None:
        while True:
            cmd, fut = await commands.get()
            try:
                reply = await self._execute(cmd, conn)
            except ProtocolError as exc:
                self._push_error(exc.code, exc.message)
                reply = format_error(exc.code, exc.message)
            except InterlockTripped as exc:
                self._push_error(201, exc.reason)
                reply = format_error(201, exc.reason)
            except ValueError as exc:
                self._push_error(-224, str(exc))
                reply = format_error(-224, str(exc))
            except Exception as exc:  # noqa: BLE001 - a device fault is reported, not fatal
                log.exception("device fault while executing %s", cmd.header)
                self._stop(f"device fault while executing {cmd.header}")
                self._push_error(203, f"device fault: {exc}")
                reply = format_error(203, f"device fault: {exc}")
            fut.set_result(reply)

    async def _write_replies(self, conn: _Connection, replies: asyncio.Queue) -> None:
        loop = asyncio.get_running_loop()
        try:
            while True:
                arrival, fut = await replies.get()
                text = await fut
                delay = arrival + self._latency - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                if conn.stalled:
                    return
                data = (text + "\n").encode("ascii")
                if conn.corrupt_next:
                    conn.corrupt_next = False
                    data = corrupt_line(data)
                conn.writer.write(data)
                await conn.writer.drain()
        except (ConnectionError, OSError):
            conn.drop()

    async def _tick(self) -> None:
        base = self._clock() - self._produced / (self._rate * self._speed)
        while True:
            await asyncio.sleep(TICK)
            due = int((self._clock() - base) * self._rate * self._speed) - self._produced
            limit = int(MAX_CATCH_UP * self._rate)
            if due > limit:  # the host machine stalled: do not replay the gap at once
                base += (due - limit) / (self._rate * self._speed)
                due = limit
            if due > 0:
                try:
                    self._advance(due)
                except Exception as exc:  # noqa: BLE001 - the box reports it and stays up
                    log.exception("device loop failed")
                    self._set_trip(f"device fault in the real-time loop: {exc}", self._produced)
                    self._fill_dead(due)
                event, self._new_data = self._new_data, asyncio.Event()
                assert event is not None
                event.set()

    # -- serving ---------------------------------------------------------------------------
    async def start(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Start serving; returns the bound address (``port=0`` picks a free port)."""
        self._new_data = asyncio.Event()
        self._advance(1)  # compiles the device loop before the clock starts
        self._server = await asyncio.start_server(
            self._handle, host, port, limit=MAX_COMMAND_LINE
        )
        self._ticker = asyncio.create_task(self._tick())
        sock = self._server.sockets[0].getsockname()
        return sock[0], sock[1]

    async def stop_serving(self) -> None:
        """Stop the drive, close every connection and the listening socket."""
        self._stop("emulator shut down")
        if self._ticker is not None:
            self._ticker.cancel()
        for conn in list(self._connections):
            conn.drop()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()


class EmulatorThread:
    """Run a :class:`ControllerEmulator` on its own event loop in a daemon thread.

    ``address`` is the bound ``(host, port)``; :meth:`call` runs a function on the
    emulator's loop (thread-safe access to its state); :meth:`close` stops it.
    """

    def __init__(self, emulator: ControllerEmulator, host: str = "127.0.0.1", port: int = 0):
        self.emulator = emulator
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True,
                                        name="tweezers-emulator")
        self._thread.start()
        future = asyncio.run_coroutine_threadsafe(emulator.start(host, port), self._loop)
        self.address: tuple[str, int] = future.result(timeout=120)

    def call(self, fn: Callable, *args):
        """Run ``fn(*args)`` on the emulator's loop and return its result."""

        async def run():
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout=10)

    def close(self) -> None:
        if not self._loop.is_running():
            return
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(
                self.emulator.stop_serving(), self._loop).result(timeout=5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        self._loop.close()

    def __enter__(self) -> EmulatorThread:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
