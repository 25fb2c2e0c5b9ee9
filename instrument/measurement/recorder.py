"""The measurement's reader of the device: blocks in, events out, progress, abort and trips.

:class:`BlockReader` is the only part of the sequence that reads the gripper: it splits a
read into blocks of ``block_n`` samples, emits each as a :class:`~instrument.events.Frames`
event (so a subscriber that stores them keeps everything up to a failure), keeps the device
time elapsed and the progress over the planned time, checks the abort flag between blocks,
and raises on an interlock trip.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..device import Gripper, InterlockTripped, SampleBlock
from ..events import Event, Frames, Status
from ..results import Phase

__all__ = ["BlockReader", "MeasurementAborted"]


class MeasurementAborted(RuntimeError):
    """The measurement was cancelled; the gripper has been stopped."""


@dataclass
class BlockReader:
    """Reads blocks from the gripper, emits them, tracks progress, checks abort and trips."""

    gripper: Gripper
    emit: Callable[[Event], None]
    cancelled: Callable[[], bool]
    rate_hz: float
    block_n: int
    planned: float  # [s] of device time
    elapsed: float = 0.0  # [s] of device time read so far
    phase: Phase = "grip"
    _last_progress: float = field(default=-1.0)
    _floor: float = field(default=0.0)

    def status(self, phase: Phase, message: str = "") -> None:
        self.phase = phase
        self.emit(Status(phase, self.progress, message))

    @property
    def progress(self) -> float:
        """Fraction of the planned device time done, never decreasing (plans may change)."""
        now = min(0.99, self.elapsed / self.planned) if self.planned > 0 else 0.0
        self._floor = max(self._floor, now)
        return self._floor

    def read(self, n: int) -> SampleBlock:
        """Read ``n`` samples in blocks of at most ``block_n``; return them joined."""
        blocks = []
        left = n
        read, emit, cancelled = self.gripper.read, self.emit, self.cancelled
        while left > 0:
            if cancelled():
                raise MeasurementAborted("measurement aborted")
            block = read(min(left, self.block_n))
            got = len(block)
            left -= got
            self.elapsed += got / self.rate_hz
            emit(Frames(self.phase, block))
            blocks.append(block)
            if block.trip:
                raise InterlockTripped(block.trip)
            if got == 0:
                break
            progress = self.progress
            if progress - self._last_progress >= 0.01:
                self._last_progress = progress
                emit(Status(self.phase, progress))
        return SampleBlock.concatenate(blocks)
