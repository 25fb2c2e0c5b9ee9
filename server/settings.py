"""Configuration of the instrument server, from ``TWEEZERS_*`` environment variables.

One pydantic-settings class; its validators refuse unsafe configurations (a server reachable
from other machines without a token, wildcard CORS). Command-line options of
``tweezers serve`` override the environment.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["Settings", "default_database_path", "is_loopback", "parse_address"]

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


def parse_address(address: str) -> tuple[str, int]:
    """Split ``host:port`` (``[v6]:port`` for IPv6); ``ValueError`` if malformed."""
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"hardware address must be host:port, got {address!r}")
    return host, int(port)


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

    @field_validator("token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value):
        return None if value in ("", None) else value

    @field_validator("cors_origins", mode="before")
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
