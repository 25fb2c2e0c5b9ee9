"""The line protocol between the host and the tweezers' controller box (version 1.4).

SCPI-style ASCII over TCP, in the manner of instrument vendors' raw-socket interfaces and
PyVISA's message-based resources: one command per line, terminated by ``\\n``, headers made
of colon-separated mnemonics (``SYSTem:ERRor?`` may be sent as ``SYST:ERR?`` or in full, in
any case), arguments separated by commas. Unlike plain SCPI, *every* line gets exactly one
reply line, in order: ``OK`` (optionally followed by comma-separated fields) or
``ERR <code>,"<message>"``. A lock-step exchange gives every command a definite outcome and
lets the host resynchronise after any fault without ``*OPC?`` polling.

Sample blocks travel as one reply line,
``OK <start>,<count>,<crc32>,"<trip>",<base64>,<drive>,"<event>"``: the six traces of
:data:`instrument.device.TRACE_FIELDS` as little-endian float64, channel after channel,
base64-encoded, then the drive sequence number in force at the block's last sample and the
drive change that started it; the CRC-32 covers the binary payload followed by the trip
text, the drive number and the event text. float64 keeps the readout bit-exact
(the hardware backend then returns exactly what the device measured, like the simulated
one), base64 costs 4/3 of the binary size where decimal text would cost about 3 times and
need rounding rules, and the line stays 7-bit ASCII, so a corrupted or truncated block is
caught by the length and checksum tests instead of desynchronising a binary stream.

Parsing is strict on both sides: bounded line length, printable ASCII only, numbers in the
grammar below and inside each parameter's range; anything else raises
:class:`ProtocolError` (never another exception), which carries an SCPI-style error code.
``docs/protocol.md`` documents every command, reply and code.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import math
import re
import zlib
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..device import TRACE_FIELDS, SampleBlock
from ..params import GripperParams

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_MULTISINE_LINES",
    "HOST_MINIMUM_VERSION",
    "readout_to_fields",
    "readout_from_fields",
    "DEFAULT_PORT",
    "MAX_COMMAND_LINE",
    "MAX_REPLY_LINE",
    "MAX_BLOCK_SAMPLES",
    "ERRORS",
    "ProtocolError",
    "Param",
    "CommandSpec",
    "COMMANDS",
    "Command",
    "Reply",
    "parse_command",
    "format_command",
    "format_number",
    "format_ok",
    "format_error",
    "parse_reply",
    "quote",
    "encode_block",
    "decode_block",
    "params_to_fields",
    "params_from_fields",
    "DataReply",
    "decode_data",
    "DEVICE_MAKER",
    "DEVICE_MODEL",
    "LOCK_STATES",
    "MAX_TEXT",
]

# 1.1: lock, drive numbers; 1.2: position drive, any emulated sample; 1.3: SYSTem:READout?;
# 1.4: multisine drive (DRIVe:MULTisine, its lines staged by DRIVe:MULTisine:LINE)
PROTOCOL_VERSION = "1.4"
HOST_MINIMUM_VERSION = "1.1"  # the oldest device this host drives (1.1 without the position
# drive; before 1.3 the readout is taken as integrating, zero-order hold, no latency; before
# 1.4 no multisine drive)
DEVICE_MAKER = "TWEEZERS"  # first field of *IDN? on every controller box of the instrument
DEVICE_MODEL = "CB-1"  # the second field of *IDN? starts with this
LOCK_STATES = ("free", "this", "other")  # SYSTem:LOCK? replies
DEFAULT_PORT = 5025  # the customary port of SCPI raw sockets
MAX_COMMAND_LINE = 256  # bytes, terminator included
MAX_BLOCK_SAMPLES = 10_000  # per DATA? request (1 s at 10 kHz)
_BLOCK_BYTES = MAX_BLOCK_SAMPLES * len(TRACE_FIELDS) * 8
MAX_REPLY_LINE = 4 * (_BLOCK_BYTES // 3 + 1) + 512  # a full data block and its header
MAX_TEXT = 200  # characters of a trip reason or drive event in a data block (the header fits 512 B)
_UINT53 = 2**53  # largest sample index (exact in float64)

# Error codes: negative ones are SCPI's standard codes, positive ones the device's own.
ERRORS: dict[int, str] = {
    0: "No error",
    -101: "Invalid character",
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
    -363: "Input buffer overrun",
    201: "Interlock tripped",
    202: "Data overrun",
    203: "Device fault",
    204: "Locked",
}


class ProtocolError(ValueError):
    """A line that breaks the protocol; ``code`` is one of :data:`ERRORS`."""

    def __init__(self, code: int, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


# ---- grammar -----------------------------------------------------------------------------
_HEADER_RE = re.compile(r"\*?[A-Za-z]+(?::[A-Za-z]+)*\??")
_NUMBER_RE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d{1,3})?")
_INT_RE = re.compile(r"\+?\d{1,16}")
_NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,31}")
_PRINTABLE = bytes(range(0x20, 0x7F))  # what a line may hold (its terminator stripped)


@dataclass(frozen=True)
class Param:
    """One argument of a command: its kind and the range the device accepts."""

    name: str
    kind: Literal["float", "int", "name", "string"] = "float"
    low: float = -math.inf
    high: float = math.inf
    choices: tuple[str, ...] = ()
    optional: bool = False
    unit: str = ""


@dataclass(frozen=True)
class CommandSpec:
    """A command of the protocol: its mnemonic (short form in capitals) and arguments."""

    mnemonic: str  # e.g. "DRIVe:TORQue"; "?" ends a query
    params: tuple[Param, ...] = ()
    summary: str = ""

    @property
    def header(self) -> str:
        """Canonical short form, e.g. ``DRIV:TORQ``."""
        return ":".join(_short(node) for node in self.mnemonic.rstrip("?").split(":")) + (
            "?" if self.query else ""
        )

    @property
    def query(self) -> bool:
        return self.mnemonic.endswith("?")


def _short(node: str) -> str:
    return node if node.startswith("*") else "".join(ch for ch in node if not ch.islower())


_OFFSET_T = Param("offset", low=-1e-6, high=1e-6, unit="N m")
_AMP_T = Param("amplitude", low=0.0, high=1e-6, unit="N m")
_OFFSET_R = Param("offset", low=-0.5, high=0.5, unit="rad")
_AMP_R = Param("amplitude", low=0.0, high=0.5, unit="rad")
_OMEGA = Param("omega", low=0.0, high=1e5, unit="rad/s")
_RAMP = Param("ramp", low=0.0, high=3600.0, unit="s")
FAULTS = ("drop", "stall", "corrupt", "trip", "drift", "none")
MAX_STRING = 200  # characters of a quoted string argument
MAX_MULTISINE_LINES = 16  # lines of the staged multisine (instrument.device.MAX_DRIVE_LINES)
_GAINS = (
    Param("ki", low=0.0, high=1.0, unit="N m/(rad s)"),
    Param("kp", low=0.0, high=1.0, unit="N m/rad"),
    Param("kd", low=0.0, high=1.0, unit="N m s/rad"),
)

COMMANDS: tuple[CommandSpec, ...] = (
    CommandSpec("*IDN?", summary="identity: maker, model, serial, firmware"),
    CommandSpec("*RST", summary="drive off, default gains, trip and errors cleared"),
    CommandSpec("*CLS", summary="clear the error queue and a trip (voltages stay at zero)"),
    CommandSpec("SYSTem:VERSion?", summary="protocol version"),
    CommandSpec("SYSTem:ERRor?", summary="oldest queued error, or 0,\"No error\""),
    CommandSpec("SYSTem:RATE?", summary="real-time loop rate [Hz]"),
    CommandSpec("SYSTem:PARameters?", summary="gripper parameters as name=value fields"),
    CommandSpec("SYSTem:READout?", summary="readout conventions: sampling (integrating or "
                "instantaneous), hold (zero-order), latency [s] (since 1.3)"),
    CommandSpec("SYSTem:LOCK", summary="take control of the device (refused while another "
                "connection holds it)"),
    CommandSpec("SYSTem:LOCK?", summary="who controls the device: free, this or other"),
    CommandSpec("SYSTem:LOCK:RELease", summary="give up control (the drive goes off first)"),
    CommandSpec(
        "REGulator:GAIN",
        (*_GAINS, Param("cutoff", low=0.1, high=1e5, optional=True, unit="Hz")),
        "regulator gains and derivative filter cutoff",
    ),
    CommandSpec("REGulator:GAIN?", summary="ki,kp,kd,cutoff"),
    CommandSpec("REGulator:POSition", _GAINS,
                "gains of the PID on theta2 (position drive), since 1.2"),
    CommandSpec("REGulator:POSition?", summary="ki,kp,kd of the position PID, since 1.2"),
    CommandSpec("DRIVe:OFF", summary="both voltages to zero; reply: t0,drive"),
    CommandSpec("DRIVe:TORQue", (_OFFSET_T, _AMP_T, _OMEGA, _RAMP),
                "open-loop torque waveform on jaw 2; reply: t0,drive"),
    CommandSpec("DRIVe:REGulate", (_OFFSET_R, _AMP_R, _OMEGA, _RAMP),
                "PID on theta4 with a reference waveform; reply: t0,drive"),
    CommandSpec("DRIVe:POSition", (_OFFSET_R, _AMP_R, _OMEGA, _RAMP),
                "PID on theta2 (jaw 2 holds its angle) with a reference waveform; "
                "reply: t0,drive; since 1.2"),
    CommandSpec("DRIVe?", summary="mode,offset,amplitude,omega,ramp,t0,drive"),
    CommandSpec("DRIVe:MULTisine:LINE",
                (Param("index", "int", 0, MAX_MULTISINE_LINES - 1), _OMEGA,
                 Param("amplitude", low=0.0, high=0.5, unit="N m or rad"),
                 Param("phase", low=-2 * math.pi, high=2 * math.pi, unit="rad")),
                "stage line index of the multisine: amplitude sin(omega (t - t0) + phase); "
                "since 1.4"),
    CommandSpec("DRIVe:MULTisine",
                (Param("mode", "name", choices=("torque", "regulate", "position")),
                 Param("offset", low=-0.5, high=0.5, unit="N m or rad"), _RAMP,
                 Param("count", "int", 1, MAX_MULTISINE_LINES)),
                "play the staged lines 0..count-1 around offset in that mode (torque: the "
                "offset within DRIVe:TORQue's range); reply: t0,drive; since 1.4"),
    CommandSpec(
        "DATA?",
        (
            Param("count", "int", 1, MAX_BLOCK_SAMPLES),
            Param("start", "int", 0, _UINT53, optional=True),
        ),
        "the next count samples (from sample index start if given), waiting for them",
    ),
    CommandSpec("DATA:INDex?", summary="index of the next sample the device will produce"),
    CommandSpec("STATus:TRIP?", summary="0, or 1,\"reason\" while tripped"),
    CommandSpec("ABORt", summary="emergency stop: both voltages to zero at once; reply: t,drive"),
    CommandSpec("STOP", summary="same as ABORt"),
    CommandSpec("EMUlate:SAMPle", (Param("k", low=0.0, high=1e3, unit="N/m"),
                                   Param("c", low=0.0, high=1e3, unit="N s/m")),
                "emulator only: the virtual sample between the jaws"),
    CommandSpec("EMUlate:SAMPle?", summary="emulator only: k,c"),
    CommandSpec("EMUlate:SAMPle:MODel", (Param("spec", "string"),),
                "emulator only: any sample model, \"name:p=v,...\"; since 1.2"),
    CommandSpec("EMUlate:SAMPle:MODel?", summary="emulator only: the sample as a spec"),
    CommandSpec("EMUlate:FAULt", (Param("name", "name", choices=FAULTS),
                                  Param("delay", low=0.0, high=3600.0, optional=True, unit="s")),
                "emulator only: inject a fault after delay seconds of active drive"),
    CommandSpec("EMUlate:FAULt?", summary="emulator only: armed fault and its delay, or none"),
    CommandSpec("EMUlate:VOLTage?", summary="emulator only: drive voltages v2,v4 now [V]"),
    CommandSpec("EMUlate:LATency", (Param("latency", low=0.0, high=10_000.0, unit="ms"),),
                "emulator only: reply latency"),
    CommandSpec("EMUlate:LATency?", summary="emulator only: reply latency [ms]"),
)

_BY_HEADER = {spec.header: spec for spec in COMMANDS}


def _match_node(node: str, pattern: str) -> bool:
    """SCPI mnemonic match: the short form (capitals) or the long form, any case."""
    node = node.upper()
    return node == _short(pattern).upper() or node == pattern.upper()


def _lookup(header: str) -> CommandSpec:
    query = header.endswith("?")
    nodes = header.rstrip("?").split(":")
    for spec in COMMANDS:
        if spec.query != query:
            continue
        pattern = spec.mnemonic.rstrip("?").split(":")
        if len(pattern) == len(nodes) and all(map(_match_node, nodes, pattern)):
            return spec
    raise ProtocolError(-113, f"undefined header {header[:40]!r}")


@dataclass(frozen=True)
class Command:
    """A parsed command line: canonical header and typed arguments."""

    header: str  # canonical short form, e.g. "DRIV:TORQ"
    args: tuple[float | int | str, ...] = ()

    @property
    def query(self) -> bool:
        return self.header.endswith("?")

    def line(self) -> str:
        """The command as a protocol line (without the terminator)."""
        return format_command(self.header, *self.args)


def _ascii(line: bytes | str, limit: int) -> str:
    """Check length and character set of one line and strip its terminator."""
    if isinstance(line, str):
        try:
            line = line.encode("ascii")
        except UnicodeEncodeError:
            raise ProtocolError(-101, "non-ASCII character in line") from None
    if len(line) > limit:
        raise ProtocolError(-363, f"line of {len(line)} bytes exceeds the {limit}-byte limit")
    if line.endswith(b"\n"):
        line = line[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    bad = line.translate(None, _PRINTABLE)  # the characters outside it, in order
    if bad:
        raise ProtocolError(-101, f"invalid character 0x{bad[0]:02x} in line")
    return line.decode("ascii")


def _split_fields(text: str) -> list[str]:
    """Split on commas outside double-quoted strings ("" escapes a quote)."""
    if '"' not in text:
        return [f.strip() for f in text.split(",")]
    parts = text.split('"')  # odd-numbered parts are inside quotes ("" gives an empty even one)
    if len(parts) % 2 == 0:
        raise ProtocolError(-102, "unterminated string")
    fields: list[str] = []
    current: list[str] = []
    for i, part in enumerate(parts):
        if i % 2:
            current.append('"' + part + '"')
            continue
        pieces = part.split(",")
        current.append(pieces[0])
        for piece in pieces[1:]:
            fields.append("".join(current).strip())
            current = [piece]
    fields.append("".join(current).strip())
    return fields


def _number(text: str, param: Param) -> float | int | str:
    if param.kind == "string":
        value = _unquote(text)
        if len(value) > MAX_STRING:
            raise ProtocolError(-222, f"{param.name} is longer than {MAX_STRING} characters")
        return value
    if param.kind == "name":
        if not _NAME_RE.fullmatch(text) or text.lower() not in param.choices:
            raise ProtocolError(-224, f"{param.name} must be one of {', '.join(param.choices)}")
        return text.lower()
    if param.kind == "int":
        if not _INT_RE.fullmatch(text):
            raise ProtocolError(-104, f"{param.name} must be a whole number, got {text[:20]!r}")
        value: float | int = int(text)
    else:
        if not _NUMBER_RE.fullmatch(text):
            raise ProtocolError(-104, f"{param.name} must be a number, got {text[:20]!r}")
        value = float(text)
        if not math.isfinite(value):
            raise ProtocolError(-222, f"{param.name} is out of range")
    if not param.low <= value <= param.high:
        raise ProtocolError(
            -222, f"{param.name} = {text[:20]} is outside [{param.low:g}, {param.high:g}]"
            + (f" {param.unit}" if param.unit else "")
        )
    return value


def parse_command(line: bytes | str) -> Command:
    """Parse one command line (host to device); raise :class:`ProtocolError` if malformed."""
    text = _ascii(line, MAX_COMMAND_LINE).strip(" ")
    if not text:
        raise ProtocolError(-102, "empty line")
    header, _, rest = text.partition(" ")
    if not _HEADER_RE.fullmatch(header):
        raise ProtocolError(-102, f"malformed header {header[:40]!r}")
    spec = _lookup(header)
    rest = rest.strip(" ")
    raw = _split_fields(rest) if rest else []
    if len(raw) > len(spec.params):
        raise ProtocolError(-108, f"{spec.header} takes at most {len(spec.params)} parameter(s)")
    args = []
    for i, param in enumerate(spec.params):
        if i >= len(raw) or raw[i] == "":
            if i < len(raw) or not param.optional:
                raise ProtocolError(-109, f"{spec.header} needs {param.name}")
            break
        args.append(_number(raw[i], param))
    return Command(spec.header, tuple(args))


def format_number(value: float | int) -> str:
    """Shortest text that reads back to the same float (or the integer as is)."""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, int | np.integer):
        return str(int(value))
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"cannot send a non-finite number {value!r}")
    return repr(value)


def format_command(header: str, *args: float | int | str) -> str:
    """A command line (without terminator); checks it against the grammar.

    Arguments of kind ``string`` are quoted here; names and numbers are sent as they are.
    """
    kinds = [p.kind for p in _lookup(header).params]
    parts = [
        (quote(a) if i < len(kinds) and kinds[i] == "string" else a) if isinstance(a, str)
        else format_number(a)
        for i, a in enumerate(args)
    ]
    line = header + (" " + ",".join(parts) if parts else "")
    parse_command(line)  # never send what the device would reject as malformed
    return line


def quote(text: str) -> str:
    """SCPI string: double quotes, inner quotes doubled, printable ASCII only."""
    return '"' + _printable(text).replace('"', '""') + '"'


def _printable(text: str) -> str:
    return "".join(ch if 0x20 <= ord(ch) <= 0x7E else "?" for ch in text)


def _unquote(field: str) -> str:
    if len(field) < 2 or not (field.startswith('"') and field.endswith('"')):
        raise ProtocolError(-102, "expected a quoted string")
    inner = field[1:-1]
    if '"' in inner.replace('""', ""):
        raise ProtocolError(-102, "stray quote in string")
    return inner.replace('""', '"')


def format_ok(*fields: float | int | str) -> str:
    """A success reply; strings are sent as they are (quote them with :func:`quote`)."""
    parts = [f if isinstance(f, str) else format_number(f) for f in fields]
    return "OK" + (" " + ",".join(parts) if parts else "")


def format_error(code: int, message: str) -> str:
    """An error reply ``ERR <code>,"<message>"``."""
    return f"ERR {int(code)},{quote(message)}"


@dataclass(frozen=True)
class Reply:
    """A parsed reply line: ``ok`` with its fields, or an error code and message."""

    ok: bool
    fields: tuple[str, ...] = ()
    code: int = 0
    message: str = ""

    def numbers(self, count: int | None = None) -> tuple[float, ...]:
        """The fields as finite floats (exactly ``count`` of them if given)."""
        if count is not None and len(self.fields) != count:
            raise ProtocolError(-102, f"expected {count} field(s), got {len(self.fields)}")
        out = []
        for f in self.fields:
            if not _NUMBER_RE.fullmatch(f):
                raise ProtocolError(-104, f"expected a number, got {f[:20]!r}")
            out.append(float(f))
        if not all(math.isfinite(v) for v in out):
            raise ProtocolError(-222, "number out of range")
        return tuple(out)

    def string(self, index: int) -> str:
        """Field ``index`` as an unquoted string."""
        if index >= len(self.fields):
            raise ProtocolError(-109, "missing field")
        return _unquote(self.fields[index])


def parse_reply(line: bytes | str, limit: int = MAX_REPLY_LINE) -> Reply:
    """Parse one reply line (device to host); raise :class:`ProtocolError` if malformed."""
    text = _ascii(line, limit)
    if text == "OK":
        return Reply(True)
    if text.startswith("OK "):
        return Reply(True, tuple(_split_fields(text[3:])))
    if text.startswith("ERR "):
        fields = _split_fields(text[4:])
        if len(fields) != 2 or not re.fullmatch(r"[+-]?\d{1,4}", fields[0]):
            raise ProtocolError(-102, "malformed error reply")
        return Reply(False, code=int(fields[0]), message=_unquote(fields[1]))
    raise ProtocolError(-102, f"reply neither OK nor ERR: {text[:40]!r}")


# ---- sample blocks -----------------------------------------------------------------------
_N_CH = len(TRACE_FIELDS)
# Bounds a plausible block must satisfy (far outside anything the interlocks allow).
_BOUNDS = {"theta2": 1.0, "theta4": 1.0, "tau2": 1e-3, "v2": 1e4, "v4": 1e4}


def _block_crc(data: bytes, trip: str, drive: int, event: str) -> int:
    """CRC-32 of a block: the payload, then the trip text, the drive number and the event."""
    return zlib.crc32(data + trip.encode("ascii") + str(int(drive)).encode("ascii")
                      + event.encode("ascii"))


def encode_block(start: int, block: SampleBlock, drive: int = 0, event: str = "") -> str:
    """The ``DATA?`` reply carrying ``block``, whose first sample has index ``start``.

    ``drive`` is the drive sequence number in force at the block's last sample and ``event``
    the drive change that started it (who changed the drive, how and when).
    """
    data = np.ascontiguousarray(
        np.stack([np.asarray(getattr(block, n), dtype="<f8") for n in TRACE_FIELDS])
    ).tobytes()
    trip = _printable(block.trip or "")[:MAX_TEXT]
    event = _printable(event)[:MAX_TEXT]
    crc = _block_crc(data, trip, drive, event)
    payload = base64.b64encode(data).decode("ascii")
    return format_ok(int(start), len(block), f"{crc:08x}", quote(trip), payload, int(drive),
                     quote(event))


@dataclass(frozen=True)
class DataReply:
    """A checked ``DATA?`` reply: the samples and the drive state they were taken under.

    ``drive`` is the drive sequence number in force at the last sample of ``block`` (every
    drive change on the device, from any connection or from an interlock, increments it);
    ``event`` describes the change that started it.
    """

    start: int
    block: SampleBlock
    drive: int
    event: str


def decode_block(
    reply: Reply, *, rate_hz: float, start: int | None = None, max_count: int = MAX_BLOCK_SAMPLES
) -> tuple[int, SampleBlock]:
    """Check and decode a ``DATA?`` reply into ``(start index, block)``.

    The same checks as :func:`decode_data`, which also returns the drive state.
    """
    data = decode_data(reply, rate_hz=rate_hz, start=start, max_count=max_count)
    return data.start, data.block


def decode_data(
    reply: Reply, *, rate_hz: float, start: int | None = None, max_count: int = MAX_BLOCK_SAMPLES
) -> DataReply:
    """Check and decode a ``DATA?`` reply.

    The count, checksum, payload size, value ranges and time stamps (``t = n / rate_hz``)
    are all verified; ``start`` if given is the index the host asked for.
    """
    if not reply.ok:
        raise ProtocolError(-102, "not a data reply")
    if len(reply.fields) != 7:
        raise ProtocolError(-102, f"data reply needs 7 fields, got {len(reply.fields)}")
    first, count, crc_text, trip_field, payload, drive_text, event_field = reply.fields
    if not (_INT_RE.fullmatch(first) and _INT_RE.fullmatch(count)
            and _INT_RE.fullmatch(drive_text)):
        raise ProtocolError(-104, "data reply: start, count and drive must be whole numbers")
    first_i, count_i, drive = int(first), int(count), int(drive_text)
    if start is not None and first_i != start:
        raise ProtocolError(-222, f"data reply starts at sample {first_i}, asked for {start}")
    if not 0 <= count_i <= max_count:
        raise ProtocolError(-222, f"data reply has {count_i} samples, at most {max_count} asked")
    if not re.fullmatch(r"[0-9a-f]{8}", crc_text):
        raise ProtocolError(-104, "data reply: malformed checksum")
    trip = _unquote(trip_field) or None
    event = _unquote(event_field)
    if len(payload) != 4 * -(-count_i * _N_CH * 8 // 3):
        raise ProtocolError(-102, "data reply: payload length does not match the count")
    try:
        data = base64.b64decode(payload, validate=True)  # the alphabet and padding checked
    except (binascii.Error, ValueError):
        raise ProtocolError(-102, "data reply: payload is not valid base64") from None
    if len(data) != count_i * _N_CH * 8:
        raise ProtocolError(-102, "data reply: payload length does not match the count")
    if _block_crc(data, trip or "", drive, event) != int(crc_text, 16):
        raise ProtocolError(-102, "data reply: checksum mismatch (corrupted in transit)")
    arrays = np.frombuffer(data, dtype="<f8").reshape(_N_CH, count_i).astype(float)
    if not np.all(np.isfinite(arrays)):
        raise ProtocolError(-222, "data reply: non-finite sample values")
    channels = dict(zip(TRACE_FIELDS, arrays, strict=True))
    for name, bound in _BOUNDS.items():
        if count_i and np.max(np.abs(channels[name])) > bound:
            raise ProtocolError(-222, f"data reply: {name} outside the plausible range")
    expected_t = (first_i + np.arange(count_i)) / rate_hz
    if count_i and np.max(np.abs(channels["t"] - expected_t)) > 1e-6 / rate_hz + 1e-12 * (
        first_i + count_i
    ) / rate_hz:
        raise ProtocolError(-222, "data reply: time stamps do not match the sample indices")
    block = SampleBlock(*(channels[n].copy() for n in TRACE_FIELDS), trip=trip)
    return DataReply(first_i, block, drive, event)


# ---- gripper parameters ------------------------------------------------------------------
def readout_to_fields(readout) -> list[str]:
    """``SYSTem:READout?``'s reply fields: sampling, hold, latency [s]."""
    return [readout.sampling, readout.hold, format_number(readout.latency)]


def readout_from_fields(fields):
    """The :class:`~instrument.readout.ReadoutConventions` of a ``SYSTem:READout?`` reply."""
    from ..readout import ReadoutConventions

    if len(fields) != 3:
        raise ProtocolError(-109, f"SYST:READ? gave {len(fields)} fields, expected 3")
    try:
        latency = float(fields[2])
        return ReadoutConventions(fields[0], fields[1], latency)
    except ValueError as exc:
        raise ProtocolError(-222, f"SYST:READ?: {exc}") from None


def params_to_fields(params: GripperParams) -> list[str]:
    """``name=value`` fields of every scalar parameter (nested ones as ``comb.fingers``)."""
    out = []
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value):
            for g in dataclasses.fields(value):
                out.append(f"{f.name}.{g.name}={_param_text(getattr(value, g.name))}")
        else:
            out.append(f"{f.name}={_param_text(value)}")
    return out


def _param_text(value: object) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool | int | float):
        return format_number(value)
    raise ValueError(f"parameter of type {type(value).__name__} cannot be sent")


def params_from_fields(fields: tuple[str, ...] | list[str]) -> GripperParams:
    """Rebuild the gripper parameters from :func:`params_to_fields`; unknown names refused."""
    base = GripperParams()
    top: dict[str, object] = {}
    nested: dict[str, dict[str, object]] = {}
    for item in fields:
        name, sep, text = item.partition("=")
        if not sep or not re.fullmatch(r"[a-z_0-9]+(\.[a-z_0-9]+)?", name):
            raise ProtocolError(-102, f"malformed parameter field {item[:40]!r}")
        outer, _, inner = name.partition(".")
        if not hasattr(base, outer) or (inner and not hasattr(getattr(base, outer), inner)):
            raise ProtocolError(-224, f"unknown parameter {name!r}")
        current = getattr(getattr(base, outer), inner) if inner else getattr(base, outer)
        if text == "none":
            value: object = None
        elif not _NUMBER_RE.fullmatch(text):
            raise ProtocolError(-104, f"parameter {name} is not a number")
        elif isinstance(current, bool):
            value = bool(int(float(text)))
        elif isinstance(current, int):
            value = int(float(text))
        else:
            value = float(text)
        if inner:
            nested.setdefault(outer, {})[inner] = value
        else:
            top[outer] = value
    try:
        for outer, values in nested.items():
            top[outer] = dataclasses.replace(getattr(base, outer), **values)
        return dataclasses.replace(base, **top)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(-224, f"device parameters rejected: {exc}") from None
