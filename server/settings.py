"""Configuration of the instrument server, from ``TWEEZERS_*`` environment variables.

One pydantic-settings class; its validators refuse unsafe configurations (a server reachable
from other machines without a token, wildcard CORS). It also holds the bounds of what one
request may ask for (device time, loop rate, samples, queue length, body size) and the
``Host`` header names the server answers to. Command-line options of ``tweezers serve``
override the environment.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = [
    "Settings",
    "default_database_path",
    "is_loopback",
    "is_wildcard",
    "parse_address",
    "LOOPBACK_NAMES",
]

DATABASE_NAME = "tweezers.sqlite3"


def default_database_path() -> Path:
    """``tweezers.sqlite3`` in the user's data directory, else in the working directory.

    The data directory is ``$XDG_DATA_HOME/tweezers`` (``~/.local/share/tweezers`` when the
    variable is unset); if it cannot be created the working directory is used.
    """
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    folder = Path(base) / "tweezers"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return Path.cwd() / DATABASE_NAME
    if not os.access(folder, os.W_OK):
        return Path.cwd() / DATABASE_NAME
    return folder / DATABASE_NAME


def is_loopback(host: str) -> bool:
    """True if ``host`` only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_wildcard(host: str) -> bool:
    """True if ``host`` is an any-address bind (``0.0.0.0``, ``::``, empty)."""
    if host in ("", "*"):
        return True
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return False


# Host header names of this machine seen from itself; "testserver" is the name the in-process
# test client (Starlette's TestClient) sends.
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1", "testserver")


def parse_address(address: str) -> tuple[str, int]:
    """Split ``host:port`` (``[v6]:port`` for IPv6); ``ValueError`` if malformed."""
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"hardware address must be host:port, got {address!r}")
    return host, int(port)


def _machine_names() -> list[str]:
    """This machine's host name, fully qualified name and interface addresses."""
    import socket

    names = {socket.gethostname(), socket.getfqdn()}
    try:
        import psutil

        for addresses in psutil.net_if_addrs().values():
            for address in addresses:
                if address.family in (socket.AF_INET, socket.AF_INET6):
                    names.add(address.address.split("%", 1)[0])
    except Exception:  # no interface list: the names above and an explicit setting remain
        pass
    return [n.lower() for n in names if n]


class Settings(BaseSettings):
    """Server configuration; every field can be set as ``TWEEZERS_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="TWEEZERS_", extra="ignore")

    host: str = Field("127.0.0.1", description="Address to bind; non-loopback needs a token")
    port: int = Field(8000, ge=1, le=65535, description="HTTP port")
    database: Path = Field(
        default_factory=default_database_path, description="SQLite file of the session store"
    )
    backend: Literal["simulated", "hardware"] = Field(
        "simulated", description="Backend of sessions that do not name one, shown by /api/device"
    )
    hardware_address: str = Field("127.0.0.1:5025", description="host:port of the device link")
    max_simulated_sessions: int = Field(
        4, ge=1, le=64, description="Simulated sessions run at once (others queue)"
    )
    token: SecretStr | None = Field(
        None, description="Required on mutating requests and WebSockets when set"
    )
    viewer: bool = Field(True, description="Serve the live 3D view (viser)")
    viewer_port: int = Field(8080, ge=1, le=65535, description="Port of the 3D view")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Allowed browser origins, comma-separated; no '*'"
    )
    stream_rate: float = Field(
        1000.0, ge=10, le=1e6,
        description="Samples per second a session's live stream carries per trace (decimated "
        "beyond; the store keeps every sample)",
    )
    flush_interval: float = Field(
        0.25, gt=0, le=0.5, description="Seconds between writes of raw traces to the store [s]"
    )
    retention_days: float | None = Field(
        None, gt=0, le=36_500,
        description="Finished sessions older than this many days are deleted (checked at start "
        "and every few minutes); unset keeps every session",
    )
    max_stored_samples: int | None = Field(
        None, ge=1, le=2**62,
        description="The oldest finished sessions are deleted while all sessions together hold "
        "more samples than this; unset keeps every session",
    )
    min_free_disk_mb: float = Field(
        64.0, ge=0, le=1e9,
        description="Free space [MB] the store's disk must keep: below it /api/health answers "
        "503 (the disk is nearly full)",
    )
    max_device_seconds: float = Field(
        600.0, gt=0, le=86_400,
        description="Longest planned device time of one session [s]; a running session is "
        "stopped (failed, data kept) when its device time reaches it",
    )
    max_rate_hz: float = Field(
        20_000.0, ge=100, le=1e6, description="Highest controller.rate_hz a session may ask [Hz]"
    )
    max_samples: int = Field(
        12_000_000, ge=1000, le=10**10,
        description="Most raw samples one session may store (planned, and enforced while it runs)",
    )
    max_queued: int = Field(
        100, ge=0, le=100_000,
        description="Sessions waiting for a backend, at most; more answer 503 with Retry-After",
    )
    sim_device_seed: int | None = Field(
        None, ge=0, le=2**63 - 1,
        description="The simulated backend runs a fabricated gripper drawn from the tolerances "
        "with this device seed (instrument.fabrication); unset: the nominal gripper. The "
        "pipeline knows only the nominal values or the device's last calibration",
    )
    max_body_bytes: int = Field(
        1_000_000, ge=1000, le=100_000_000, description="Largest request body [bytes] (413 beyond)"
    )
    dask_scheduler: str | None = Field(
        None, max_length=500,
        description="Address of the Dask scheduler campaigns run on (tcp://host:8786); unset: "
        "a local cluster of worker processes, started on the first campaign",
    )
    dask_workers: int | None = Field(
        None, ge=1, le=1024, description="Workers of the local Dask cluster (default: the cores)"
    )
    dask_connect_timeout: float = Field(
        10.0, gt=0, le=300, description="Seconds to reach the Dask scheduler [s]"
    )
    max_campaign_cells: int = Field(
        10_000, ge=1, le=1_000_000, description="Most cells (sessions) one campaign may have"
    )
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Host header names the server answers to, comma-separated ('*': any); "
        "empty: localhost, 127.0.0.1, ::1, the bound host and, on an any-address bind, this "
        "machine's names and addresses. Others get a 400 (DNS rebinding)",
    )

    @field_validator("token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value):
        return None if value in ("", None) else value

    @field_validator("cors_origins", "allowed_hosts", mode="before")
    @classmethod
    def _split_origins(cls, value):
        if isinstance(value, str):
            return [o.strip() for o in value.split(",") if o.strip()]
        return value

    @field_validator("cors_origins")
    @classmethod
    def _no_wildcard(cls, value: list[str]) -> list[str]:
        for origin in value:
            if "*" in origin:
                raise ValueError("cors_origins: wildcard origins are not allowed, list them")
            if not origin.startswith(("http://", "https://")):
                raise ValueError(f"cors_origins: {origin!r} is not an http(s) origin")
        return value

    @field_validator("hardware_address")
    @classmethod
    def _address(cls, value: str) -> str:
        parse_address(value)
        return value

    @model_validator(mode="after")
    def _token_off_loopback(self) -> Settings:
        if not is_loopback(self.host) and self.token is None:
            raise ValueError(
                f"host {self.host!r} is reachable from other machines: set a token "
                "(TWEEZERS_TOKEN or --token) to bind it"
            )
        return self

    @property
    def session_limits(self):
        """The bounds of one session, as :class:`server.spec.SessionLimits`."""
        from .spec import SessionLimits

        return SessionLimits(max_device_seconds=self.max_device_seconds,
                             max_rate_hz=self.max_rate_hz, max_samples=self.max_samples)

    def host_names(self) -> list[str] | None:
        """The Host header names accepted (lower case, no port); None: any."""
        if self.allowed_hosts:
            names = [h.strip().lower().strip("[]") for h in self.allowed_hosts]
            return None if "*" in names else names
        names = list(LOOPBACK_NAMES)
        if not is_wildcard(self.host):
            names.append(self.host.lower().strip("[]"))
        else:
            names.extend(_machine_names())
        return sorted(set(names))

    @property
    def hardware_configured(self) -> bool:
        """Whether hardware sessions have a device: the hardware backend, or an address given."""
        return self.backend == "hardware" or "hardware_address" in self.model_fields_set

    @property
    def hardware_host_port(self) -> tuple[str, int]:
        """The device link's (host, port)."""
        return parse_address(self.hardware_address)

    def token_value(self) -> str | None:
        """The token in clear, or None when the server is open."""
        return None if self.token is None else self.token.get_secret_value()
