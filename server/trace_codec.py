"""Lossless compact encoding of one block of raw traces (the store's on-disk format).

A block is consecutive samples of one phase: the six float64 traces of
:data:`instrument.device.TRACE_FIELDS` (``t, theta2, theta4, tau2, v2, v4``). It is kept as
one binary blob:

- the time ``t`` is not stored when it is exactly the device's sample clock
  ``t = (i0 + k) * h`` (``k = 0 .. n-1``, ``h = 1 / rate_hz``; :mod:`instrument.device`):
  only ``i0`` (the first sample's index) and ``h`` [s] are kept. Otherwise (irregular stamps,
  a single sample) ``t`` is stored with the other traces;
- the stored traces, stacked as an ``(m, n)`` array of their IEEE-754 bit patterns, each
  XOR-ed with the previous sample of the same trace, byte-shuffled (all first bytes, then all
  second bytes, ...) and zlib-compressed.

Every step is exactly invertible on the bit patterns, so :func:`decode` returns the very
doubles that were recorded (NaN payloads and signed zeros included). A simulated session's
traces shrink about threefold (the angle noise is incompressible; ``t`` and the held
voltages nearly vanish).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from instrument.device import TRACE_FIELDS

__all__ = ["EncodedBlock", "encode", "decode", "CODEC", "ZLIB_LEVEL"]

CODEC = "xor-shuffle-zlib"  # name recorded beside each block
ZLIB_LEVEL = 1  # 3x smaller at ~2 M samples/s on one core (level 6: 5 % smaller, 2.4x slower)
_F8 = np.dtype("<f8")
_U8 = np.dtype("<u8")


@dataclass(frozen=True)
class EncodedBlock:
    """One block as stored.

    ``n``: samples; ``t_index0``, ``t_step``: the first sample's index and the sample period
    [s] when ``t = (t_index0 + k) * t_step`` exactly (else both None and ``t`` is in
    ``data``); ``data``: the compressed traces.
    """

    n: int
    t_index0: int | None
    t_step: float | None
    data: bytes


def _clock(t: np.ndarray) -> tuple[int, float] | None:
    """``(i0, h)`` with ``t == (i0 + arange(n)) * h`` bit for bit, or None."""
    n = len(t)
    if n < 2 or not np.isfinite(t[0]) or not np.isfinite(t[-1]) or t[-1] <= t[0]:
        return None
    rate = round((n - 1) / (t[-1] - t[0]))  # [Hz] the device's loop rate, a whole number
    if rate < 1:
        return None
    h = 1.0 / rate
    i0 = round(t[0] / h)
    if abs(i0) >= 2**53 - n:
        return None
    candidate = (i0 + np.arange(n, dtype=np.int64)) * h
    if np.array_equal(candidate.view(_U8), t.view(_U8)):
        return i0, h
    return None


def encode(arrays: Mapping[str, np.ndarray]) -> EncodedBlock:
    """Encode one block.

    Parameters
    ----------
    arrays : mapping of str to array_like
        The six traces of :data:`TRACE_FIELDS`, 1-D, all of one length ``n >= 1``; ``t`` [s].

    Returns
    -------
    EncodedBlock
    """
    columns = [np.ascontiguousarray(arrays[f], dtype=_F8) for f in TRACE_FIELDS]
    n = len(columns[0])
    if n == 0 or any(c.ndim != 1 or len(c) != n for c in columns):
        raise ValueError("a block needs six 1-D traces of one positive length")
    clock = _clock(columns[0])
    if clock is not None:
        columns = columns[1:]
    bits = np.stack(columns).view(_U8)
    delta = bits.copy()
    delta[:, 1:] ^= bits[:, :-1]
    shuffled = delta.view(np.uint8).reshape(len(columns), n, 8).transpose(0, 2, 1)
    data = zlib.compress(np.ascontiguousarray(shuffled).tobytes(), ZLIB_LEVEL)
    if clock is None:
        return EncodedBlock(n, None, None, data)
    return EncodedBlock(n, clock[0], clock[1], data)


def decode(block: EncodedBlock) -> dict[str, np.ndarray]:
    """The six traces of an :class:`EncodedBlock`, float64 arrays keyed by field name."""
    n = block.n
    derived_t = block.t_index0 is not None and block.t_step is not None
    stored = TRACE_FIELDS[1:] if derived_t else TRACE_FIELDS
    raw = np.frombuffer(zlib.decompress(block.data), dtype=np.uint8)
    if raw.size != len(stored) * n * 8:
        raise ValueError(f"a stored block of {n} samples has {raw.size} bytes: corrupt")
    delta = np.ascontiguousarray(raw.reshape(len(stored), 8, n).transpose(0, 2, 1))
    bits = np.bitwise_xor.accumulate(delta.view(_U8).reshape(len(stored), n), axis=1)
    values = bits.view(_F8)
    out = {f: values[i] for i, f in enumerate(stored)}
    if derived_t:
        out = {"t": (block.t_index0 + np.arange(n, dtype=np.int64)) * block.t_step, **out}
    return out
