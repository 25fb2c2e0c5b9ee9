"""``tweezers measure``: one simulated measurement in this process, with a progress bar.

The simulated gripper holds a virtual Kelvin-Voigt sample (``--k`` [N/m], ``--c`` [N s/m]);
the default protocol grips it, measures k from the static equilibrium and c from the
excitation, and the command prints k and c with their one-sigma uncertainties beside the
true values. ``--json`` prints instead one JSON object: the ``result`` (as the API writes
it: null for a value that could not be resolved), the ``seed`` used, the full ``config``
(protocol, noise, pace, loop rate), the ``software_version`` and the ``truth`` (the virtual
sample), so the run can be replayed.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import sys

from .options import add_noise, add_protocol, add_sample, add_seed, positive

__all__ = ["register", "run", "SEED_BITS", "strict_json"]

SEED_BITS = 32  # seeds drawn when --seed is not given (as the server draws them)
DEFAULT_NOISE = 1e-6  # [rad], angle readout noise std per sample
# configuration fields set by an option of the same name (a refusal names the option)
OPTION_FIELDS = ("waveform", "target", "time_limit", "frequencies", "amplitude", "mode",
                 "periods")


def register(sub) -> None:
    p = sub.add_parser(
        "measure",
        help="one simulated measurement of k and c in the terminal",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_sample(p, required=True)
    add_protocol(p, defaults={"mode": "torque", "amplitude": "0.2", "periods": "20",
                              "pace": "fast"})
    p.add_argument("--theta4-ref", type=float, default=None,
                   help="grip by the PID straight to this theta4 [rad] (default: torque ramp)")
    p.add_argument("--tau2", type=float, default=None,
                   help="grip torque [N m] (default -2e-9)")
    p.add_argument("--waveform", choices=("sine", "multisine"), default=None,
                   help="the frequencies one after another, or all at once (default: sine; "
                   "multisine with --target)")
    p.add_argument("--target", type=target_spec, default=None, metavar="k|c:REL",
                   help="acquire until the relative std of k or c reaches REL, like c:1e-3 "
                   "(an information-weighted multisine; default: a fixed protocol)")
    p.add_argument("--time-limit", type=positive, default=None, metavar="S",
                   help="the longest device time of a --target measurement [s] (default 60)")
    add_noise(p, default=DEFAULT_NOISE, shown=f"{DEFAULT_NOISE:g} rad")
    add_seed(p, shown="drawn at random")
    p.add_argument("--json", action="store_true",
                   help="print the result, seed, configuration, version and truth as JSON")
    p.set_defaults(func=run)


def target_spec(text: str) -> tuple[str, float]:
    """``k:REL`` or ``c:REL`` (also ``stiffness:``/``damping:``): the quantity and its relative
    std to reach, in (0, 1)."""
    names = {"k": "stiffness", "stiffness": "stiffness", "c": "damping", "damping": "damping"}
    name, _, rel = text.partition(":")
    quantity = names.get(name.strip().lower())
    try:
        value = float(rel)
    except ValueError:
        value = math.nan
    if quantity is None or not 0 < value < 1:
        raise argparse.ArgumentTypeError(
            f"expected k:REL or c:REL with REL in (0, 1), like c:1e-3: got {text!r}")
    return quantity, value


def strict_json(value):
    """``value`` with every non-finite float replaced by None (strict JSON, as the API)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def run(args) -> int:
    import numpy as np
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .. import __version__
    from ..config import (
        ConfigError,
        ExcitationConfig,
        GripConfig,
        NoiseConfig,
        ProtocolConfig,
        TargetConfig,
    )
    from ..events import Status
    from ..formatting import estimate_line, format_estimate
    from ..measurement import run_measurement
    from ..simulator import SimulatedGripper
    from .options import chosen_sample

    try:
        sample = chosen_sample(args, required=True)
    except ValueError as exc:
        print(f"tweezers measure: {exc}", file=sys.stderr)
        return 2
    seed = secrets.randbits(SEED_BITS) if args.seed is None else args.seed
    noise = None if args.noise is None else NoiseConfig(float(args.noise))
    if args.time_limit is not None and args.target is None:
        print("tweezers measure: --time-limit bounds a --target measurement: give --target",
              file=sys.stderr)
        return 2
    waveform = args.waveform or ("multisine" if args.target is not None else None)
    given = {"mode": args.mode, "amplitude": args.amplitude, "periods": args.periods,
             "frequencies": tuple(args.frequencies) if args.frequencies else None,
             "waveform": waveform}
    target = None if args.target is None else TargetConfig(
        *args.target, *(() if args.time_limit is None else (args.time_limit,)))
    try:
        excitation = ExcitationConfig(**{k: v for k, v in given.items() if v is not None})
        config = ProtocolConfig(grip=GripConfig(theta4_ref=args.theta4_ref, tau2=args.tau2),
                                excitation=excitation, target=target)
        config.validate()
    except ConfigError as exc:  # e.g. a target with --waveform sine, a multisine's peak
        field = str(exc.loc[-1])
        option = f"--{field.replace('_', '-')}: " if field in OPTION_FIELDS else ""
        print(f"tweezers measure: {option}{exc}", file=sys.stderr)
        return 2
    pace = args.pace or "fast"
    gripper = SimulatedGripper(sample, noise=noise,
                               rng=np.random.default_rng(seed), pace=pace)
    console = Console(stderr=True)
    with Progress(TextColumn("{task.description:<44}"), BarColumn(),
                  TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), console=console,
                  transient=not console.is_terminal) as bar:
        task = bar.add_task("starting", total=1.0)

        def emit(event) -> None:
            if isinstance(event, Status):
                bar.update(task, completed=event.progress,
                           description=f"{event.phase}: {event.message}" if event.message
                           else event.phase)

        result = run_measurement(gripper, config, emit)
    if args.json:
        record = {
            "result": result.to_dict(),
            "seed": seed,
            "config": {"protocol": config.to_dict(),
                       "noise": None if noise is None else {"angle_std": noise.angle_std,
                                                            "resolution": noise.resolution},
                       "pace": pace, "backend": "simulated"},
            "software_version": __version__,
            "truth": sample.to_dict(),
        }
        json.dump(strict_json(record), sys.stdout, indent=2, allow_nan=False)
        print()
        return 0
    out = Console(soft_wrap=True)
    truth = {"stiffness": getattr(sample, "k", None), "damping": getattr(sample, "c", None)}
    if sample.name != "kelvin-voigt":
        truth = {}
        out.print(f"virtual sample: {sample.name} "
                  + ", ".join(f"{k} = {v:g}" for k, v in sample.values().items()), markup=False)
    for quantity, est in (("stiffness", result.stiffness), ("damping", result.damping)):
        true = f"   true {truth[quantity]:g}" if truth.get(quantity) is not None else ""
        out.print(f"{estimate_line(quantity, est, unicode=True)}{true}", markup=False)
    if result.target is not None:
        t, symbol = result.target, "k" if result.target.quantity == "stiffness" else "c"
        out.print(f"target std({symbol})/{symbol} <= {t.relative_std:g}: "
                  f"{'met' if t.met else 'NOT met'}, {t.reached:.3g} in {result.device_seconds:.2f}"
                  f" device s ({t.stages} stage{'s' if t.stages != 1 else ''}, lines "
                  f"{', '.join(f'{w:g}' for w in t.lines) or 'none'} rad/s): {t.note}",
                  markup=False)
    out.print(f"seed {seed} (--seed {seed} replays this run)", markup=False)
    out.print("every estimate:", markup=False)
    for e in result.estimates:
        out.print(f"  {e.symbol} {e.method:>10s}: {format_estimate(e, method=False, unicode=True)}",
                  markup=False)
    print_spectrum(out, result)
    return 0


def print_spectrum(out, result) -> None:
    """The spectrum K*(omega) and the fitted models, the selected one marked."""
    from rich.table import Table

    if not result.spectrum:
        return
    table = Table(title="Spectrum K*(ω) = K′ + i K″ [N/m]")
    for col in ("ω [rad/s]", "K′", "± std", "K″", "± std", "tan δ"):
        table.add_column(col, justify="right")
    for p in result.spectrum:
        table.add_row(f"{p.omega:.4g}", f"{p.storage:.5g}", f"{p.storage_std:.2g}",
                      f"{p.loss:.5g}", f"{p.loss_std:.2g}", f"{p.tan_delta:.4g}")
    out.print(table)
    if result.models:
        models = Table(title="Sample models fitted to the spectrum")
        for col in ("model", "parameters", "χ²/dof", "p", "BIC", ""):
            models.add_column(col)
        for m in sorted(result.models, key=lambda m: m.bic):
            params = ", ".join(f"{k} = {v.value:.4g} ± {v.std:.2g} {v.unit}"
                               for k, v in m.parameters.items())
            chi = f"{m.chi2 / m.dof:.3g}" if m.dof > 0 else "—"
            verdict = "selected" if m.selected else "rejected" if m.rejected else ""
            models.add_row(m.model, params, chi, f"{m.p_value:.2g}", f"{m.bic:.5g}", verdict)
        out.print(models)
    if result.model_summary:
        out.print(result.model_summary, markup=False)
