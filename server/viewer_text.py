"""The 3D view's panel text: results and per-frequency estimates as markdown.

Estimates are written by :func:`instrument.formatting.format_estimate` (value ± std, digits
set by the std, units with a middle dot), the same formatter as ``tweezers measure`` and
``tweezers run``. Results stored as JSON are read back with :func:`instrument.results.from_dict`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from instrument.formatting import estimate_line, format_estimate
from instrument.results import FrequencyResult, MeasurementResult, from_dict

__all__ = ["estimate_md", "stored_md", "result_md", "stiffness_md", "as_result"]


def _num(x: float | None, spec: str) -> str:
    return "—" if x is None else format(x, spec)


def estimate_md(r: FrequencyResult, converged: bool) -> str:
    """Markdown of one frequency's result: |θ4/θ2|, |θ4/τ2| and their phases."""
    a, b = r.theta4_over_theta2, r.theta4_over_tau2
    state = "converged" if converged else "converging…"
    lines = [
        f"**ω = {r.omega:g} rad/s** ({state})",
        "",
        f"|θ4/θ2| = {_num(a.magnitude, '.4g')}, ∠ = {_num(a.phase, '.4f')} rad",
        "",
        f"|θ4/τ2| = {_num(b.magnitude, '.4g')} rad/(N·m), ∠ = {_num(b.phase, '.4f')} rad",
    ]
    if r.amplitude_theta4:
        lines += ["", f"θ4 amplitude = {r.amplitude_theta4 * 1e6:.3g} µrad"]
    return "\n".join(lines)


def stored_md(per_frequency: Sequence[FrequencyResult]) -> str:
    """One line per frequency of a stored result: |θ4/θ2| and its phase."""
    lines = [f"ω = {r.omega:g} rad/s: |θ4/θ2| = {r.theta4_over_theta2.magnitude:.4g}, "
             f"∠ = {r.theta4_over_theta2.phase:.4f} rad"
             for r in per_frequency
             if math.isfinite(r.theta4_over_theta2.magnitude)
             and math.isfinite(r.theta4_over_theta2.phase)]
    return ("**Stored result**  \n" + "  \n".join(lines)) if lines else "—"


def as_result(r: MeasurementResult | Mapping | None) -> MeasurementResult | None:
    """A result as the typed class, whether given typed or as its JSON dict."""
    if r is None or isinstance(r, MeasurementResult):
        return r
    return from_dict(MeasurementResult, r)


def stiffness_md(est) -> str:
    """The stiffness line shown as soon as the static estimate is in."""
    return estimate_line("stiffness", est, unicode=True, note=False)


def result_md(r: MeasurementResult, final: bool) -> str:
    """Markdown of a result: best k and c, then every other estimate."""
    best = {(e.quantity, e.method) for e in (r.stiffness, r.damping) if e is not None}
    lines = [("**Final**" if final else "*Partial*"), "",
             estimate_line("stiffness", r.stiffness, unicode=True, note=False), "",
             estimate_line("damping", r.damping, unicode=True, note=False)]
    for e in r.estimates:
        if (e.quantity, e.method) not in best:
            lines += ["", f"{e.symbol} {e.method}: "
                      f"{format_estimate(e, method=False, note=False, unicode=True)}"]
    return "\n".join(lines)
