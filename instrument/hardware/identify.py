"""Identify the device behind an address without taking control of it.

:func:`identify` opens a connection of its own, asks ``*IDN?``, ``SYSTem:VERSion?``,
``SYSTem:RATE?`` and ``SYSTem:PARameters?`` (queries, which every connection may send, so it
works while a host runs a measurement on the device) and closes it. Whatever else listens on
the port (another service, a device of another maker, a controller of an incompatible
protocol version) is refused with a :class:`~instrument.device.DeviceError` that says so.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..device import DeviceError
from ..params import GripperParams
from .protocol import (
    DEVICE_MAKER,
    DEVICE_MODEL,
    HOST_MINIMUM_VERSION,
    ProtocolError,
    Reply,
    params_from_fields,
    parse_reply,
)

__all__ = ["DeviceIdentity", "identify", "check_identity", "check_version", "IDENTIFY_TIMEOUT"]

IDENTIFY_TIMEOUT = 0.5  # [s] for the connection and for each reply


@dataclass(frozen=True)
class DeviceIdentity:
    """What a tweezers controller says about itself.

    ``rate_hz`` is its real-time loop rate [Hz]; ``params`` the gripper it drives.
    """

    maker: str
    model: str
    serial: str
    firmware: str
    version: str
    rate_hz: float
    params: GripperParams

    @property
    def name(self) -> str:
        """``maker model, serial ...`` for messages."""
        return f"{self.maker} {self.model}, serial {self.serial}"


def check_identity(fields: tuple[str, ...]) -> None:
    """Refuse an ``*IDN?`` reply that is not a tweezers controller's (``ProtocolError``)."""
    maker = fields[0] if fields else ""
    model = fields[1] if len(fields) > 1 else ""
    if maker != DEVICE_MAKER or not model.startswith(DEVICE_MODEL):
        raise ProtocolError(-224, f"*IDN? names {maker[:40]!r} {model[:40]!r}, not a "
                            f"{DEVICE_MAKER} {DEVICE_MODEL} controller")


def check_version(fields: tuple[str, ...]) -> str:
    """The device's protocol version if this host can speak it, else ``ProtocolError``.

    Same major version, and at least the host's minimum minor version (1.1 added the lock and
    the drive sequence number in every sample block, which the host relies on; a 1.1 device
    is driven without the position drive of 1.2, and a device before 1.3 is taken to read
    its angles integrating).
    """
    text = fields[0] if fields else "?"
    major, _, minor = text.partition(".")
    want_major, _, want_minor = HOST_MINIMUM_VERSION.partition(".")
    if not (major.isdigit() and minor.isdigit()) or int(major) != int(want_major) \
            or int(minor) < int(want_minor):
        raise ProtocolError(-224, f"the device speaks protocol version {text[:20]}; this host "
                            f"needs {want_major}.{want_minor} or a later {want_major}.x")
    return text


def _shown(raw: bytes) -> str:
    text = "".join(chr(b) if 0x20 <= b <= 0x7E else "?" for b in raw.rstrip(b"\r\n")[:60])
    return repr(text)


def identify(host: str, port: int, *, timeout: float = IDENTIFY_TIMEOUT) -> DeviceIdentity:
    """Ask the device at ``host:port`` who it is, on a connection of its own.

    Parameters
    ----------
    host, port : str, int
        Address of the controller.
    timeout : float
        Longest wait [s] for the connection and for each of the four replies.

    Raises
    ------
    DeviceError
        Nothing listens there, the service there does not answer like a tweezers controller
        within ``timeout``, or it is one of another protocol version.
    """
    from .backend import LineLink  # the one line transport

    address = f"{host}:{port}"
    try:
        link = LineLink(host, port, timeout)
    except OSError as exc:
        raise DeviceError(f"the device at {address} does not answer: {exc}") from None
    try:
        def ask(line: str) -> Reply:
            link.send(line)
            raw = link.read_line(timeout)
            try:
                reply = parse_reply(raw)
            except ProtocolError:
                raise DeviceError(f"the service at {address} is not a tweezers controller: it "
                                  f"answered {line!r} with {_shown(raw)}") from None
            if not reply.ok:
                raise ProtocolError(reply.code, f"{line} refused: {reply.message}")
            return reply

        idn = ask("*IDN?")
        check_identity(idn.fields)
        version = check_version(ask("SYST:VERS?").fields)
        rate = ask("SYST:RATE?").numbers(1)[0]
        if not 0 < rate <= 1e7:
            raise ProtocolError(-222, f"loop rate {rate} Hz is implausible")
        params = params_from_fields(ask("SYST:PAR?").fields)
    except TimeoutError:
        raise DeviceError(f"the service at {address} does not answer *IDN? like a tweezers "
                          f"controller within {timeout:g} s") from None
    except ConnectionError as exc:
        raise DeviceError(f"the service at {address} closed the connection when asked who it "
                          f"is ({exc}): not a tweezers controller") from None
    except ProtocolError as exc:
        raise DeviceError(f"the device at {address} is not a usable tweezers controller "
                          f"({exc.message})") from None
    except OSError as exc:
        raise DeviceError(f"the device at {address} does not answer: {exc}") from None
    finally:
        link.close()
    fields = list(idn.fields) + ["", "", "", ""]
    return DeviceIdentity(fields[0], fields[1], fields[2], fields[3], version, rate, params)
