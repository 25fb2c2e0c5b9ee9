"""The hardware-backed gripper: the :class:`~instrument.device.Gripper` protocol over TCP.

:class:`HardwareGripper` talks to the tweezers' controller box (or its emulator) with the
line protocol of :mod:`instrument.hardware.protocol`, over a blocking socket with timeouts;
the measurement pipeline runs it in a worker thread and cannot tell it from the simulated
gripper except by ``info.backend``.

Robustness:

- every reply is parsed strictly; a malformed, oversized or corrupted reply, or a timeout,
  closes the link (its state is then unknown) and raises :class:`DeviceError`; the box stops
  the drive when it loses its host, so a broken link never leaves voltage on the jaws;
- a dropped connection is reopened (``connect_retries`` attempts) and the device state
  resynchronised (identity, trip, drive); sample reads name the index they start at, so a
  read is repeated after a reconnection without losing or duplicating samples;
- device errors become :class:`DeviceError`, interlock trips :class:`InterlockTripped`, with
  the controller's own explanation;
- the host takes the device's lock when it opens it (``SYSTem:LOCK``): no other connection
  can drive, reset or retune it meanwhile; a device that another connection controls is
  refused at open;
- a drive the host did not order (another connection's emergency stop, a reset on the box,
  any change of the drive sequence number that sample blocks carry) fails the read at once
  with the controller's own account of what changed, instead of leaving the measurement
  running on a drive that is no longer there;
- the device samples all the time, the host reads what it buffered; after a drive command
  the next sample read is the first one the command acts on (samples the host never asked
  for before it are skipped, and ``t`` shows the gap), exactly as on the simulated gripper;
- :meth:`HardwareGripper.stop` never raises and works while another thread is blocked in
  :meth:`HardwareGripper.read`: the ``ABORt`` line goes out at once on the same link (its
  reply is skipped in order) or, if that link is broken, on a fresh connection.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import deque

from ..device import (
    DeviceError,
    DeviceInfo,
    Drive,
    InterlockTripped,
    RegulatorSettings,
    SampleBlock,
)
from ..readout import INTEGRATING
from .identify import check_identity, check_version
from .protocol import (
    MAX_BLOCK_SAMPLES,
    MAX_MULTISINE_LINES,
    MAX_REPLY_LINE,
    ProtocolError,
    Reply,
    decode_data,
    format_command,
    params_from_fields,
    parse_reply,
    readout_from_fields,
)

__all__ = ["HardwareGripper", "LineLink", "DEFAULT_TIMEOUT"]

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT = 2.0  # [s] for a reply, on top of the time the samples asked for take
_ABORT = object()  # marks an in-flight ABORt whose reply nobody waits for


class LineLink:
    """A blocking TCP connection exchanging ``\\n``-terminated ASCII lines."""

    def __init__(self, host: str, port: int, timeout: float):
        self._sock = socket.create_connection((host, port), timeout=timeout)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buffer = bytearray()

    def send(self, line: str) -> None:
        self._sock.sendall(line.encode("ascii") + b"\n")

    def read_line(self, timeout: float, limit: int = MAX_REPLY_LINE) -> bytes:
        """The next line (terminator included); ``TimeoutError``, ``ConnectionError`` or
        :class:`ProtocolError` (line longer than ``limit``)."""
        deadline = time.monotonic() + timeout
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                line = bytes(self._buffer[: end + 1])
                del self._buffer[: end + 1]
                return line
            if len(self._buffer) > limit:
                raise ProtocolError(-363, f"reply longer than {limit} bytes")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError("no complete reply line in time")
            self._sock.settimeout(remaining)
            chunk = self._sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("the controller closed the connection")
            self._buffer += chunk

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass


class HardwareGripper:
    """The tweezers behind their controller box, reached at ``host:port``.

    Parameters
    ----------
    host, port : str, int
        Address of the controller (or of ``tweezers emulate``).
    timeout : float
        Longest wait for a reply [s], on top of the duration of the samples a read asks for.
    connect_retries : int
        Further connection attempts after a failed one (at start and after a dropped link).
    retry_delay : float
        Pause between two connection attempts [s].

    Raises
    ------
    DeviceError
        The controller cannot be reached, or speaks another protocol version.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        timeout: float = DEFAULT_TIMEOUT,
        connect_retries: int = 3,
        retry_delay: float = 0.5,
    ):
        if not (isinstance(port, int) and 0 < port < 65536):
            raise ValueError(f"port must be an integer in 1..65535, got {port!r}")
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}")
        if not (isinstance(connect_retries, int) and connect_retries >= 0):
            raise ValueError(f"connect_retries must be an integer >= 0, got {connect_retries!r}")
        self._host, self._port = host, port
        self._timeout = float(timeout)
        self._retries = connect_retries
        self._retry_delay = float(retry_delay)
        self._io = threading.Lock()  # one transaction at a time
        self._send_lock = threading.Lock()  # guards the link, its writes and the in-flight list
        self._inflight: deque = deque()
        self._link: LineLink | None = None
        self._closed = False
        self._serial = ""
        self._resyncing = False
        self._no_position = False  # set when a controller before 1.2 refuses REG:POS
        self._driving: int | None = None  # drive sequence number of the drive this host runs
        self.device_state: dict = {}  # what opening or the last resynchronisation found
        with self._io:
            self._connect()
            try:
                self._open()
            except ProtocolError as exc:
                self._drop_link()
                raise DeviceError(f"the controller at {self.address} answered the opening "
                                  f"queries wrongly ({exc.message})") from None
            except DeviceError:
                self._drop_link()
                raise

    def _open(self) -> None:
        """Identify the device and bring it to a clean state (io lock held)."""
        self._info = self._identify()
        self._lock()
        # Opening the device starts from a clean state, like a freshly built simulated
        # gripper: nothing driven, a trip left by an earlier run recorded and cleared.
        self._ask("ABOR")
        trip = self._ask("STAT:TRIP?")
        if trip.fields[:1] == ("1",):
            self.device_state["previous_trip"] = trip.string(1)
            log.warning("controller at %s was tripped (%s); clearing it",
                        self.address, trip.string(1))
        self._ask("*CLS")
        self._next = int(self._ask("DATA:IND?").numbers(1)[0])

    def _lock(self) -> None:
        """Take the device's lock (io lock held): this host alone drives it from now on."""
        reply = self._transaction("SYST:LOCK", retry=False)
        if not reply.ok and reply.code == 204:
            self._drop_link()
            raise DeviceError(f"the controller at {self.address} is controlled by another "
                              f"connection ({reply.message}); close that one first")
        self._raise_for(reply, "SYST:LOCK")

    @property
    def address(self) -> str:
        return f"{self._host}:{self._port}"

    # -- the Gripper protocol ------------------------------------------------------------------
    @property
    def info(self) -> DeviceInfo:
        return self._info

    def configure(self, regulator: RegulatorSettings) -> None:
        values = (regulator.ki, regulator.kp, regulator.kd, regulator.derivative_cutoff_hz)
        for name, v in zip(("ki", "kp", "kd", "derivative_cutoff_hz"), values, strict=True):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"regulator.{name} must be finite and >= 0, got {v!r}")
        self._command(self._line("REG:GAIN", *values), retry=True)
        position = (regulator.position_ki, regulator.position_kp, regulator.position_kd)
        for name, v in zip(("position_ki", "position_kp", "position_kd"), position, strict=True):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"regulator.{name} must be finite and >= 0, got {v!r}")
        line = self._line("REG:POS", *position)
        with self._io:
            reply = self._transaction(line, retry=True)
        if not reply.ok and reply.code == -113:
            self._no_position = True  # a controller before 1.2: no position drive
            return
        self._raise_for(reply, line)

    def drive(self, command: Drive) -> float:
        if command.lines and command.mode in ("torque", "regulate", "position"):
            return self._drive_multisine(command)
        if command.mode == "off":
            line = "DRIV:OFF"
        elif command.mode in ("torque", "regulate", "position"):
            if command.mode == "position" and self._no_position:
                raise DeviceError(f"the controller at {self.address} has no position drive "
                                  "(its protocol is older than 1.2, which brought DRIVe:POSition)")
            header = {"torque": "DRIV:TORQ", "regulate": "DRIV:REG",
                      "position": "DRIV:POS"}[command.mode]
            line = self._line(header, command.offset, command.amplitude, command.omega,
                              command.ramp)
        else:
            raise ValueError(f"drive mode must be 'off', 'torque', 'regulate' or 'position', "
                             f"got {command.mode!r}")
        return self._start_drive(line, command.mode)

    def _drive_multisine(self, command: Drive) -> float:
        """Stage the lines (DRIVe:MULTisine:LINE), then play them (DRIVe:MULTisine, since 1.4)."""
        if command.mode == "position" and self._no_position:
            raise DeviceError(f"the controller at {self.address} has no position drive "
                              "(its protocol is older than 1.2, which brought DRIVe:POSition)")
        lines = list(command.lines)
        if command.amplitude != 0:  # the single sine is one more line
            lines.append((command.omega, command.amplitude, 0.0))
        if len(lines) > MAX_MULTISINE_LINES:
            raise ValueError(f"drive.lines: at most {MAX_MULTISINE_LINES} lines")
        for index, (omega, amplitude, phase) in enumerate(lines):
            if amplitude < 0:  # the device takes amplitudes >= 0: a sign is half a turn
                amplitude, phase = -amplitude, phase + math.pi
            line = self._line("DRIV:MULT:LINE", index, omega, amplitude,
                              math.remainder(phase, 2 * math.pi))
            with self._io:
                reply = self._transaction(line, retry=True)  # idempotent: staged by index
                if not reply.ok and reply.code == -113:
                    raise DeviceError(
                        f"the controller at {self.address} has no multisine drive (its "
                        "protocol is older than 1.4, which brought DRIVe:MULTisine)")
                self._raise_for(reply, line)
        line = self._line("DRIV:MULT", command.mode, command.offset, command.ramp, len(lines))
        return self._start_drive(line, command.mode)

    def _start_drive(self, line: str, mode: str) -> float:
        """Send a drive command that starts a waveform; its device time t0 [s]."""
        with self._io:
            self._driving = None
            reply = self._transaction(line, retry=mode == "off")
            self._raise_for(reply, line)
            try:
                t0 = reply.numbers(2)[0]
                if not 0 <= t0 < 2**53 / self._info.rate_hz:
                    raise ProtocolError(-222, f"t0 = {t0} s is not a device time")
                if not reply.fields[1].isdigit() or len(reply.fields[1]) > 16:
                    raise ProtocolError(-104, "the drive sequence number is not a whole number")
                seq = int(reply.fields[1])
            except ProtocolError as exc:
                self._drop_link()
                raise DeviceError(f"the controller at {self.address} answered {line!r} with "
                                  f"a malformed reply ({exc.message}); the link was closed") from None
            # The device kept sampling while the host was busy; like the simulated gripper,
            # the next sample read is the first one the command acts on.
            self._next = max(self._next, int(round(t0 * self._info.rate_hz)))
            self._driving = seq if mode != "off" else None
        return t0

    def read(self, n: int) -> SampleBlock:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"read needs a positive number of samples, got {n!r}")
        blocks: list[SampleBlock] = []
        remaining = n
        rate = self._info.rate_hz
        while remaining > 0:
            count = min(remaining, MAX_BLOCK_SAMPLES)
            with self._io:
                start = self._next
                line = f"DATA? {count},{start}"
                reply = self._transaction(line, wait=count / rate, retry=True)
                self._raise_for(reply, line)
                try:
                    data = decode_data(reply, rate_hz=rate, start=start, max_count=count)
                    block = data.block
                    if len(block) < count and block.trip is None:
                        raise ProtocolError(-222, f"{len(block)} samples sent, {count} asked")
                except ProtocolError as exc:
                    self._drop_link()
                    raise DeviceError(
                        f"the controller at {self.address} sent a corrupt sample block "
                        f"({exc.message}); the link was closed, so the controller stops the "
                        "drive") from None
                self._next = start + len(block)
                driving = self._driving
                if block.trip is None and driving is not None and data.drive != driving:
                    self._driving = None
                    raise DeviceError(
                        f"the drive was lost: the controller at {self.address} no longer runs "
                        f"this host's drive ({data.event}); the measurement cannot go on")
            blocks.append(block)
            remaining -= len(block)
            if block.trip is not None:
                break
        return blocks[0] if len(blocks) == 1 else SampleBlock.concatenate(blocks)

    def stop(self) -> None:
        if self._closed:
            return
        self._driving = None  # from here on a change of the drive is this host's own
        try:
            if self._io.acquire(blocking=False):
                try:
                    if self._link is not None:
                        with self._send_lock:
                            self._link.send("ABOR")
                            self._inflight.append("ABOR")
                        if self._own_reply(min(self._timeout, 1.0)).ok:
                            return
                except Exception:
                    self._drop_link()  # its state is unknown now
                    raise
                finally:
                    self._io.release()
            else:
                with self._send_lock:  # a read is waiting: send now, skip the reply later
                    if self._link is not None:
                        self._link.send("ABOR")
                        self._inflight.append(_ABORT)
                # ... and confirm on a connection of its own, in case this link is stuck
        except Exception as exc:  # noqa: BLE001 - an emergency stop must not raise
            log.warning("ABOR on the link to %s failed (%s); trying a new connection",
                        self.address, exc)
        self._abort_on_new_connection()

    def reset(self) -> None:
        self._driving = None
        self._command("*CLS", retry=True)

    def close(self) -> None:
        if self._closed:
            return
        self.stop()
        self._closed = True
        self._drop_link()

    def __enter__(self) -> HardwareGripper:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- link ----------------------------------------------------------------------------------
    def _line(self, header: str, *args: float) -> str:
        try:
            return format_command(header, *args)
        except ProtocolError as exc:
            raise ValueError(f"{header}: {exc.message} (outside what the controller "
                             "accepts)") from None

    def _connect(self) -> None:
        last: Exception | None = None
        for attempt in range(self._retries + 1):
            if attempt:
                time.sleep(self._retry_delay)
            try:
                link = LineLink(self._host, self._port, self._timeout)
            except OSError as exc:
                last = exc
                continue
            with self._send_lock:
                self._link = link
                self._inflight.clear()
            return
        raise DeviceError(
            f"cannot reach the tweezers controller at {self.address} after "
            f"{self._retries + 1} attempt(s) ({last}); check that it is powered, connected "
            "and listening on that port")

    def _drop_link(self) -> None:
        with self._send_lock:
            link, self._link = self._link, None
            self._inflight.clear()
        if link is not None:
            link.close()

    def _ask(self, line: str) -> Reply:
        """A query during (re)connection, with the io lock held; errors are DeviceError."""
        reply = self._transaction(line, retry=False)
        self._raise_for(reply, line)
        return reply

    def _identify(self) -> DeviceInfo:
        try:
            idn = self._ask("*IDN?")
            check_identity(idn.fields)
            version = check_version(self._ask("SYST:VERS?").fields)
            rate = self._ask("SYST:RATE?").numbers(1)[0]
            if not 0 < rate <= 1e7:
                raise ProtocolError(-222, f"loop rate {rate} Hz is implausible")
            params = params_from_fields(self._ask("SYST:PAR?").fields)
            readout = INTEGRATING  # before 1.3: the documented convention
            if int(version.partition(".")[2]) >= 3:
                readout = readout_from_fields(self._ask("SYST:READ?").fields)
        except ProtocolError as exc:
            self._drop_link()
            raise DeviceError(f"the device at {self.address} does not answer like a tweezers "
                              f"controller ({exc.message})") from None
        fields = list(idn.fields) + ["", "", "", ""]
        if self._serial and fields[2] != self._serial:
            self._drop_link()
            raise DeviceError(f"a different controller (serial {fields[2]!r}, expected "
                              f"{self._serial!r}) answered at {self.address}")
        self._serial = fields[2]
        return DeviceInfo("hardware", f"{fields[0]} {fields[1]}".strip(), rate, params,
                          firmware=fields[3], readout=readout)

    def _resync(self) -> None:
        """After a reconnection: same device, and what state it is in."""
        self._resyncing = True
        try:
            self._identify()
            self._lock()
            trip = self._ask("STAT:TRIP?")
            drive = self._ask("DRIV?")
        finally:
            self._resyncing = False
        self.device_state = {
            "tripped": trip.fields[:1] == ("1",),
            "trip": trip.string(1) if trip.fields[:1] == ("1",) else None,
            "drive": drive.fields[0] if drive.fields else "?",
        }
        log.warning("reconnected to %s: %s", self.address, self.device_state)

    def _transaction(self, line: str, *, wait: float = 0.0, retry: bool) -> Reply:
        """Send one line and return its reply (the io lock is held by the caller)."""
        if self._closed:
            raise DeviceError("the hardware gripper was closed")
        for attempt in range(2):
            try:
                if self._link is None:
                    self._connect()
                    self._resync()
                with self._send_lock:
                    assert self._link is not None
                    self._link.send(line)
                    self._inflight.append(line)
                return self._own_reply(self._timeout + wait)
            except TimeoutError:
                self._drop_link()
                raise DeviceError(
                    f"the controller at {self.address} did not answer {line!r} within "
                    f"{self._timeout + wait:.1f} s; the link was closed, so the controller "
                    "stops the drive") from None
            except ProtocolError as exc:
                self._drop_link()
                raise DeviceError(
                    f"the controller at {self.address} sent a malformed reply to {line!r} "
                    f"({exc.message}); the link was closed, so the controller stops the "
                    "drive") from None
            except (ConnectionError, OSError) as exc:
                self._drop_link()
                if not retry or attempt == 1:
                    raise DeviceError(self._lost_message(line, exc)) from None
                log.warning("link to %s dropped during %r (%s); reconnecting",
                            self.address, line, exc)
        raise AssertionError("unreachable")  # pragma: no cover

    def _lost_message(self, line: str, exc: Exception) -> str:
        message = f"the link to the controller at {self.address} was lost during {line!r} ({exc})"
        if self._resyncing:
            return message
        try:
            self._connect()
            self._resync()
        except (DeviceError, ProtocolError) as again:
            self._drop_link()
            return f"{message}; reconnecting failed: {again}"
        trip = self.device_state.get("trip")
        return f"{message}; the controller reports: {trip}" if trip else message

    def _own_reply(self, timeout: float) -> Reply:
        while True:
            assert self._link is not None
            raw = self._link.read_line(timeout)
            with self._send_lock:
                owner = self._inflight.popleft() if self._inflight else None
            if owner is _ABORT:
                continue  # the reply of an emergency stop sent from another thread
            return parse_reply(raw)

    def _raise_for(self, reply: Reply, line: str) -> None:
        if reply.ok:
            return
        if reply.code == 201:
            raise InterlockTripped(reply.message)
        if reply.code == 202:
            raise DeviceError(f"data overrun: {reply.message}")
        raise DeviceError(f"the controller refused {line!r}: {reply.message} "
                          f"(error {reply.code})")

    def _command(self, line: str, *, retry: bool) -> Reply:
        with self._io:
            reply = self._transaction(line, retry=retry)
        self._raise_for(reply, line)
        return reply

    def _abort_on_new_connection(self) -> None:
        try:
            link = LineLink(self._host, self._port, min(self._timeout, 1.0))
        except OSError as exc:
            log.error("emergency stop: controller at %s unreachable (%s)", self.address, exc)
            return
        try:
            link.send("ABOR")
            link.read_line(min(self._timeout, 1.0))
        except (OSError, ProtocolError) as exc:
            log.error("emergency stop on a new connection to %s failed (%s)", self.address, exc)
        finally:
            link.close()
