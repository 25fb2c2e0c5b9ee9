"""Multisine excitation: several frequencies at once on a common fundamental.

A multisine is

.. math::

    u(t) = \\sum_l a_l \\sin(n_l \\omega_0 t + \\varphi_l)

with integer harmonic numbers :math:`n_l` of the fundamental :math:`\\omega_0`: over any whole
number of fundamental periods :math:`T_0 = 2\\pi/\\omega_0` every line completes a whole number
of its own periods, so the lines are orthogonal there and a least-squares lock-in separates
them without leakage (:func:`instrument.demodulation.demodulate_lines`). The phases are
Schroeder's (M. R. Schroeder, "Synthesis of low-peak-factor signals and binary sequences with
low autocorrelation", IEEE Trans. Inf. Theory 16 (1970) 85-89, Eq. 11), which keep the peak of
the sum, for a given power, near that of a single sine; the amplitudes are then scaled so that
the peak of the sum is the amplitude asked for (the one-sided torque range and the voltage
limit bound the peak, not each line).

Pure functions: frequencies in rad/s, times in s, amplitudes in the drive's unit (N m for a
torque, rad for a theta4 reference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

__all__ = [
    "MAX_HARMONIC",
    "MAX_LINES",
    "LINE_HARMONICS",
    "Multisine",
    "common_fundamental",
    "schroeder_phases",
    "lower_crest_phases",
    "design_multisine",
    "spread_lines",
]

MAX_HARMONIC = 200  # the highest harmonic number of the fundamental a line may have
MAX_LINES = 16  # lines per multisine (the device's drive command carries at most these)
PEAK_SAMPLES = 4096  # samples per fundamental period on which the peak is evaluated
CREST_ITERATIONS = 100  # clipping iterations of lower_crest_phases
CREST_CLIP = 0.9  # clip level of each iteration, relative to the peak
# Harmonic numbers of the adaptive multisine: no line is a sum, a difference or a double of
# others (2+5=7, 5-2=3, 11-5=6, 2*11=22, ...), so the second-order distortion products of the
# gripper's nonlinearity fall between the lines. Spread like the stepped sine's frequencies.
LINE_HARMONICS = (2, 5, 11, 23)


@dataclass(frozen=True)
class Multisine:
    """A sum of sines on a common fundamental.

    Attributes
    ----------
    fundamental : float
        omega_0 [rad/s]; every line is at ``n * fundamental``.
    harmonics : tuple of int
        The harmonic numbers n_l, increasing.
    amplitudes : tuple of float
        a_l, in the drive's unit.
    phases : tuple of float
        phi_l [rad] of each ``a_l sin(n_l omega_0 t + phi_l)``.
    """

    fundamental: float
    harmonics: tuple[int, ...]
    amplitudes: tuple[float, ...]
    phases: tuple[float, ...]

    @property
    def omegas(self) -> tuple[float, ...]:
        """The lines' frequencies [rad/s]."""
        return tuple(n * self.fundamental for n in self.harmonics)

    @property
    def period(self) -> float:
        """The fundamental period T_0 = 2 pi / omega_0 [s]: every line's whole periods."""
        return 2 * math.pi / self.fundamental

    @property
    def lines(self) -> tuple[tuple[float, float, float], ...]:
        """(omega [rad/s], amplitude, phase [rad]) of each line, as a drive command takes them."""
        return tuple(zip(self.omegas, self.amplitudes, self.phases, strict=True))

    def __call__(self, t) -> np.ndarray:
        """The waveform at times ``t`` [s] (without any offset)."""
        t = np.asarray(t, float)
        out = np.zeros_like(t)
        for w, a, p in self.lines:
            out += a * np.sin(w * t + p)
        return out

    def peak(self) -> float:
        """max |u(t)| over a fundamental period (on PEAK_SAMPLES points per period) [unit]."""
        n = max(PEAK_SAMPLES, 16 * max(self.harmonics))
        return float(np.max(np.abs(self(np.arange(n) * self.period / n))))

    def rms(self) -> float:
        """Root mean square over whole fundamental periods: sqrt(sum a_l^2 / 2) [unit]."""
        return math.sqrt(sum(a * a for a in self.amplitudes) / 2)

    def crest_factor(self) -> float:
        """peak / rms [-]; sqrt(2) for a single sine."""
        return self.peak() / self.rms()


def common_fundamental(omegas, *, max_harmonic: int = MAX_HARMONIC,
                       rtol: float = 1e-9) -> tuple[float, tuple[int, ...]]:
    """The largest omega_0 of which every frequency is an integer multiple.

    Parameters
    ----------
    omegas : sequence of float
        Distinct positive frequencies [rad/s].
    max_harmonic : int
        The highest harmonic number allowed: bounds the fundamental period (the shortest block
        that is whole for every line) to ``max_harmonic`` periods of the highest line.
    rtol : float
        Relative tolerance of "an integer multiple".

    Returns
    -------
    fundamental : float
        omega_0 [rad/s].
    harmonics : tuple of int
        n_l = omega_l / omega_0 for each frequency, in the order given.

    Raises
    ------
    ValueError
        No common fundamental with harmonics up to ``max_harmonic`` (e.g. 1 and sqrt(2)), or
        frequencies not positive and distinct.
    """
    ws = [float(w) for w in omegas]
    if not ws or any(not (math.isfinite(w) and w > 0) for w in ws):
        raise ValueError("the frequencies must be finite and > 0 rad/s")
    if len(set(ws)) != len(ws):
        raise ValueError("the frequencies must be distinct")
    lo = min(ws)
    # Ratios to the lowest line as small fractions; omega_0 = lowest / lcm of denominators.
    ratios = [Fraction(w / lo).limit_denominator(max_harmonic) for w in ws]
    den = math.lcm(*(r.denominator for r in ratios))
    harmonics = tuple(int(r * den) for r in ratios)
    fundamental = lo / den
    bad = [w for w, n in zip(ws, harmonics, strict=True)
           if abs(n * fundamental - w) > rtol * w]
    if bad or max(harmonics) > max_harmonic:
        shown = ", ".join(f"{w:g}" for w in ws)
        raise ValueError(
            f"{shown} rad/s are not integer multiples of a common fundamental with at most "
            f"{max_harmonic} harmonics (every line must complete whole periods together)"
        )
    g = math.gcd(*harmonics)  # the largest fundamental
    return fundamental * g, tuple(n // g for n in harmonics)


def schroeder_phases(amplitudes) -> tuple[float, ...]:
    """Schroeder's low-crest-factor phases for lines of the given amplitudes [rad].

    phi_l = -2 pi sum_{j<l} (l - j) p_j with p_j = a_j^2 / sum a^2 the power share of line j
    (Schroeder 1970, Eq. 11; lines numbered in order, as for consecutive harmonics). Expressed
    for ``sin``; a single line gets phase 0.
    """
    a = np.asarray(amplitudes, float)
    p = a**2 / np.sum(a**2)
    out = []
    for line in range(len(a)):
        out.append(float(-2 * math.pi * sum((line - j) * p[j] for j in range(line))))
    return tuple(math.remainder(v, 2 * math.pi) for v in out)


def lower_crest_phases(harmonics, amplitudes, phases, *, iterations: int = CREST_ITERATIONS
                       ) -> tuple[float, ...]:
    """Phases of a lower crest factor, from ``phases`` by iterated clipping (amplitudes kept).

    Each iteration clips the waveform over one fundamental period at CREST_CLIP of its peak
    and keeps the phases of the clipped waveform's lines (E. Van der Ouderaa, J. Schoukens,
    J. Renneboog, "Peak factor minimization using a time-frequency domain swapping
    algorithm", IEEE Trans. Instrum. Meas. 37 (1988) 145-147); the best phases met are
    returned, so the crest factor is never above that of ``phases``.
    """
    n_idx = np.asarray(harmonics, int)
    a = np.asarray(amplitudes, float)
    n = max(PEAK_SAMPLES, 16 * int(n_idx.max()))  # samples of one fundamental period

    def wave(ph):  # sum a sin(2 pi n t + ph) on the period's samples, by one inverse FFT
        spectrum = np.zeros(n, complex)
        spectrum[n_idx] = a * np.exp(1j * ph)
        return np.imag(np.fft.ifft(spectrum)) * n

    ph = np.asarray(phases, float)
    best, best_peak = ph.copy(), np.max(np.abs(wave(ph)))
    for _ in range(iterations):
        u = wave(ph)
        peak = np.max(np.abs(u))
        if peak < best_peak:
            best, best_peak = ph.copy(), peak
        clipped = np.clip(u, -CREST_CLIP * peak, CREST_CLIP * peak)
        # Line l of the clipped waveform: its phase for sin (the projection on e^{i 2 pi n t}).
        proj = np.fft.fft(clipped)[n_idx]  # = (n / 2i) a e^{i ph} for a pure sine
        ph = np.angle(proj * 1j)
    return tuple(math.remainder(float(v), 2 * math.pi) for v in best)


def design_multisine(omegas, peak: float, *, weights=None,
                     max_harmonic: int = MAX_HARMONIC) -> Multisine:
    """A multisine on ``omegas`` whose sum peaks at ``peak`` [unit].

    Parameters
    ----------
    omegas : sequence of float
        Line frequencies [rad/s], on a common fundamental (:func:`common_fundamental`).
    peak : float
        max |u(t)| (> 0): the room the drive leaves around its offset.
    weights : sequence of float, optional
        Relative amplitudes of the lines (e.g. by the information each carries); equal by
        default.
    """
    if not (math.isfinite(peak) and peak > 0):
        raise ValueError(f"peak must be a finite positive amplitude, got {peak!r}")
    if len(omegas) > MAX_LINES:
        raise ValueError(f"a multisine has at most {MAX_LINES} lines, got {len(omegas)}")
    order = np.argsort(np.asarray(omegas, float))
    ws = [float(omegas[i]) for i in order]
    fundamental, harmonics = common_fundamental(ws, max_harmonic=max_harmonic)
    w = np.ones(len(ws)) if weights is None else np.asarray(weights, float)[order]
    if w.shape != (len(ws),) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError("weights must be one positive number per frequency")
    phases = lower_crest_phases(harmonics, w, schroeder_phases(w))
    unit = Multisine(fundamental, harmonics, tuple(float(v) for v in w), phases)
    scale = peak / unit.peak()
    return Multisine(fundamental, harmonics, tuple(float(v * scale) for v in w), phases)


def spread_lines(best: float, lo: float, hi: float) -> tuple[float, ...]:
    """Adaptive lines [rad/s] around the most informative frequency ``best``.

    The fundamental is best * 2^-0.5 / 2 (so the lines at LINE_HARMONICS sit from 0.71 to 8.1
    times ``best``: the fundamental period, the shortest whole block, stays about two periods
    of ``best``), shifted so that every line lies in [lo, hi].
    """
    w0 = best * 2**-0.5 / LINE_HARMONICS[0]
    w0 = min(max(w0, lo / LINE_HARMONICS[0]), hi / LINE_HARMONICS[-1])
    scale = 10.0 ** (2 - math.floor(math.log10(w0)))  # three significant digits
    w0 = math.floor(w0 * scale * (1 + 1e-12)) / scale  # rounded down: the top line stays <= hi
    if w0 * LINE_HARMONICS[0] < lo:
        w0 = math.ceil(lo / LINE_HARMONICS[0] * scale) / scale
    return tuple(n * w0 for n in LINE_HARMONICS)
