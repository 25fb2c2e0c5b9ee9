"""Faults the controller emulator can inject, and when they fire.

Each fault is armed once, with a delay counted in seconds of *active drive* (so a fault armed
before a measurement fires during it, not while the device idles), and then consumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .protocol import FAULTS

__all__ = ["FAULT_HELP", "FaultSchedule", "corrupt_line"]

FAULT_HELP = {
    "drop": "close the commanding connection (the box then stops the drive: link lost)",
    "stall": "stop answering the commanding connection (the host times out)",
    "corrupt": "send one corrupted reply line (bad checksum or binary bytes)",
    "trip": "trip an interlock at once (emulated over-voltage on comb drive 2)",
    "drift": "drift the capacitive readout's offset until its self-check trips",
}
assert set(FAULT_HELP) | {"none"} == set(FAULTS)


@dataclass
class FaultSchedule:
    """Armed faults, each with the seconds of active drive left before it fires."""

    pending: list[tuple[str, float]] = field(default_factory=list)

    def arm(self, name: str, delay: float = 0.0) -> None:
        """Arm ``name`` (``"none"`` disarms every fault); ``ValueError`` if unknown."""
        if name == "none":
            self.pending.clear()
            return
        if name not in FAULT_HELP:
            raise ValueError(f"unknown fault {name!r}; choose from {', '.join(FAULT_HELP)}")
        if not (isinstance(delay, int | float) and math.isfinite(delay) and delay >= 0):
            raise ValueError(f"fault delay must be >= 0 s, got {delay!r}")
        self.pending.append((name, float(delay)))

    def advance(self, seconds: float) -> list[str]:
        """Count ``seconds`` of active drive; return the faults that fire, in arming order."""
        fired: list[str] = []
        left: list[tuple[str, float]] = []
        for name, delay in self.pending:
            if delay - seconds <= 0:
                fired.append(name)
            else:
                left.append((name, delay - seconds))
        self.pending = left
        return fired

    def first(self) -> tuple[str, float] | None:
        """The next armed fault and its delay left [s], or None."""
        return self.pending[0] if self.pending else None


def corrupt_line(data: bytes) -> bytes:
    """A reply line damaged in transit: one payload character changed, or binary bytes."""
    if len(data) > 64:
        i = len(data) - 8
        swapped = b"B" if data[i : i + 1] != b"B" else b"C"
        return data[:i] + swapped + data[i + 1 :]
    return b"OK \x00\xff\xfe" + data[3:]
