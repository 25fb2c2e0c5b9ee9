"""The spectrum figure: K'(omega) and K''(omega) with error bars, the fitted models' curves.

:func:`draw_spectrum` draws a :class:`~instrument.results.MeasurementResult`'s model-free
spectrum (``result.spectrum``: K' and K'' [N/m] with their one-sigma error bars, on log-log
axes) and the curves of the sample models fitted to it (``result.models``: each model's
``curve_omega``, ``curve_storage``, ``curve_loss``; the selected one drawn bold, rejected ones
faint), with tan delta = K''/K' and its std in a panel below; it writes one image (PNG at a
given resolution, or vector SVG or PDF) of the size asked. Points and curves that are not
positive cannot sit on a log axis and are left out (a K'' below zero is noise about zero).

Drawing uses matplotlib's object API on the Agg canvas (no pyplot, no global state), as
:mod:`instrument.figures` does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import DEFAULT_DPI, FORMATS, MAX_DPI
from .results import MeasurementResult

__all__ = ["draw_spectrum", "check_output", "DEFAULT_SIZE", "MAX_INCHES", "figure_format"]

DEFAULT_SIZE = (8.0, 5.6)  # [inches] width, height
MAX_INCHES = 40.0  # largest side of the figure [inches]


def figure_format(path: str | Path) -> str:
    """The image format a file name asks for: ``.png``, ``.svg`` or ``.pdf``."""
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"--out {str(path)!r}: the extension must be one of "
                         f"{', '.join('.' + f for f in FORMATS)} (it chooses the format)")
    return fmt


def check_output(path: str | Path, dpi: float, size: tuple[float, float]) -> str:
    """The format of ``path``; ``ValueError`` for a bad extension, resolution or size."""
    fmt = figure_format(path)
    if not 0 < dpi <= MAX_DPI:
        raise ValueError(f"--dpi must be in (0, {MAX_DPI:g}], got {dpi!r}")
    if len(size) != 2 or not all(0 < float(s) <= MAX_INCHES for s in size):
        raise ValueError(f"--size must be two sides in (0, {MAX_INCHES:g}] inches, got {size!r}")
    return fmt


def _positive(x, y, err=None):
    """The points of (x, y[, err]) with finite x > 0 and y > 0 (a log axis holds only those)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    keep = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if err is None:
        return x[keep], y[keep]
    e = np.asarray(err, dtype=float)
    e = np.where(np.isfinite(e), e, 0.0)
    # The lower bar stops short of zero: a log axis cannot reach it.
    lower = np.minimum(e[keep], 0.999 * y[keep])
    return x[keep], y[keep], np.vstack([lower, e[keep]])


def draw_spectrum(result: MeasurementResult, path: str | Path, *, dpi: float = DEFAULT_DPI,
                  size: tuple[float, float] = DEFAULT_SIZE, title: str | None = None) -> Path:
    """Draw ``result``'s spectrum and fitted models into ``path`` (format from its extension).

    ``size`` is (width, height) in inches; a PNG is ``round(width * dpi)`` by
    ``round(height * dpi)`` pixels. Raises ``ValueError`` for a result without a spectrum, an
    unknown extension, or a size or resolution out of range.
    """
    import matplotlib  # on first use: the command line starts without it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fmt = check_output(path, dpi, size)
    width, height = (float(s) for s in size)
    points = result.spectrum
    if not points:
        raise ValueError("the result has no spectrum (K*(omega)) to draw")

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    fig.suptitle(title or "Complex stiffness K*(ω) = K′ + i K″ of the sample")
    omega = [p.omega for p in points]
    for values, errs, marker, label in (
            ([p.storage for p in points], [p.storage_std for p in points], "o", "K′ measured"),
            ([p.loss for p in points], [p.loss_std for p in points], "s", "K″ measured")):
        x, y, yerr = _positive(omega, values, errs)
        top.errorbar(x, y, yerr=yerr, fmt=marker, color="black", capsize=3, ms=5,
                     mfc="black" if marker == "o" else "white", label=label, zorder=3)
    colours = matplotlib.colormaps["tab10"]
    for i, m in enumerate(sorted(result.models, key=lambda m: (not m.selected, m.bic))):
        if not m.curve_omega:
            continue
        style = {"lw": 2.2, "alpha": 1.0, "zorder": 2.5} if m.selected else \
            {"lw": 1.0, "alpha": 0.35 if m.rejected else 0.8, "zorder": 1}
        verdict = " (selected)" if m.selected else " (rejected)" if m.rejected else ""
        colour = colours(i % 10)
        top.plot(*_positive(m.curve_omega, m.curve_storage), "-", color=colour,
                 label=f"{m.model}{verdict}", **style)
        top.plot(*_positive(m.curve_omega, m.curve_loss), "--", color=colour, **style)
    top.set_xscale("log")
    top.set_yscale("log")
    measured = _positive(omega * 2, [p.storage for p in points] + [p.loss for p in points])[1]
    if measured.size:  # the data decide the range, not a rejected model's far tail
        top.set_ylim(measured.min() / 4, measured.max() * 4)
    top.set_ylabel("K′ (solid), K″ (dashed) [N/m]")
    top.grid(True, which="both", alpha=0.3)
    top.legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    x, y, yerr = _positive(omega, [p.tan_delta for p in points],
                           [p.tan_delta_std for p in points])
    bottom.errorbar(x, y, yerr=yerr, fmt="o", color="black", capsize=3, ms=4)
    bottom.set_yscale("log")
    bottom.set_xlabel("ω [rad/s]")
    bottom.set_ylabel("tan δ = K″/K′")
    bottom.grid(True, which="both", alpha=0.3)
    out = Path(path)
    metadata = {"Date": None} if fmt in ("svg", "pdf") else None  # the same result, same file
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig.savefig(out, dpi=dpi, format=fmt, metadata=metadata)
    return out
