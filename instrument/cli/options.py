"""Options shared by the commands: one name, one type and one help text each, with units.

``tweezers measure`` (the simulated gripper in this process) and ``tweezers run`` (a session
on a server) describe the same measurement with the same options; ``emulate`` takes the same
virtual sample and noise. Units in help texts are written as the API writes them: N/m,
N s/m, rad, rad/s, N m.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping

__all__ = [
    "frequencies",
    "noise",
    "positive",
    "non_negative",
    "add_sample",
    "chosen_sample",
    "sample_spec",
    "add_protocol",
    "add_noise",
    "add_seed",
]


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive(text: str) -> float:
    """A finite number > 0."""
    value = _number(text, "a number > 0")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text, "a number >= 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def frequencies(text: str) -> list[float]:
    """Comma-separated excitation frequencies [rad/s], at least one, each > 0."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"frequencies must be comma-separated numbers in rad/s, like 2,5,10: got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("frequencies must list at least one value in rad/s")
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"frequencies must be > 0 rad/s: got {text!r}")
    return values


def noise(text: str) -> float | None:
    """An angle readout noise std [rad] per sample, or None for ``none``/``off``/``0``."""
    if text.strip().lower() in ("none", "off", "0"):
        return None
    value = _number(text, "an angle std in rad (like 1e-6) or 'none'")
    if value < 0:
        raise argparse.ArgumentTypeError(f"noise must be >= 0 rad, got {text!r}")
    return value or None


def add_sample(p: argparse.ArgumentParser, *, required: bool, default_k=None,
               default_c=None) -> None:
    """``--k`` [N/m] and ``--c`` [N s/m] (a Kelvin-Voigt solid), or ``--sample MODEL:P=V,...``.

    ``required`` is checked by :func:`chosen_sample` (argparse cannot say "one of two ways").
    """
    tail = "" if default_k is None else f" (default {default_k:g})"
    p.set_defaults(_default_k=default_k)
    p.add_argument("--k", type=positive, required=False, default=default_k,
                   help=f"stiffness of the virtual sample [N/m]{tail}")
    tail = "" if default_c is None else f" (default {default_c:g})"
    p.add_argument("--c", type=non_negative, required=False, default=default_c,
                   help=f"damping of the virtual sample [N s/m]{tail}")
    p.add_argument("--sample", type=sample_spec, default=None, metavar="MODEL:P=V,...",
                   help="any sample model instead of --k/--c, e.g. "
                   "zener:k_inf=0.008,k1=0.012,c1=6e-4 or power-law:k0=0.01,alpha=0.2 "
                   "(models and parameters: docs/samples.md)")


def sample_spec(text: str):
    """A sample model from ``MODEL:p=v,...`` (argparse type; a clear message when wrong)."""
    from ..samples import parse_sample

    try:
        return parse_sample(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def chosen_sample(args, *, required: bool):
    """The sample the options describe: ``--sample``, or ``--k`` with ``--c``; None if neither.

    Raises ``ValueError`` (a message for the command line) when they are mixed or incomplete.
    """
    from ..samples import KelvinVoigt

    if args.sample is not None:
        if args.k is not None and args.k != getattr(args, "_default_k", None):
            raise ValueError("give --sample or --k/--c, not both")
        return args.sample
    if args.k is None and args.c is None:
        if required:
            raise ValueError("the virtual sample: give --k [N/m] and --c [N s/m], or --sample")
        return None
    if args.k is None or args.c is None:
        raise ValueError("a Kelvin-Voigt sample needs both --k [N/m] and --c [N s/m]")
    return KelvinVoigt(args.k, args.c)


def add_protocol(p: argparse.ArgumentParser, *, defaults: str | Mapping[str, str]) -> None:
    """``--frequencies --mode --amplitude --periods --pace``: the excitation and its pace.

    ``defaults`` says in the help what options not given take: one text for all (e.g.
    "the server's") or one per option name (``mode``, ``amplitude``, ``periods``, ``pace``).
    """
    if isinstance(defaults, str):
        defaults = dict.fromkeys(("mode", "amplitude", "periods", "pace"), defaults)
    p.add_argument("--frequencies", type=frequencies, default=None, metavar="W1,W2,...",
                   help="excitation frequencies [rad/s], comma-separated (default: chosen by "
                   "the protocol from the static k and a probe sweep)")
    p.add_argument("--mode", choices=("torque", "reference"), default=None,
                   help="excite the torque tau2 or the theta4 reference "
                   f"(default: {defaults['mode']})")
    p.add_argument("--amplitude", type=positive, default=None,
                   help="relative excitation amplitude, in (0, 1) "
                   f"(default: {defaults['amplitude']})")
    p.add_argument("--periods", type=int, default=None,
                   help=f"periods acquired per frequency (default: {defaults['periods']})")
    p.add_argument("--pace", choices=("fast", "realtime"), default=None,
                   help="fast, or simulated time running with the wall clock "
                   f"(default: {defaults['pace']})")


def add_noise(p: argparse.ArgumentParser, *, default=argparse.SUPPRESS, shown: str) -> None:
    """``--noise STD|none``: angle readout noise std per sample [rad]."""
    p.add_argument("--noise", type=noise, default=default, metavar="STD|none",
                   help=f"angle readout noise std per sample [rad], or 'none' (default: {shown})")


def add_seed(p: argparse.ArgumentParser, *, shown: str) -> None:
    """``--seed N``: the seed of the simulated noise."""
    p.add_argument("--seed", type=int, default=None,
                   help=f"seed of the simulated noise (default: {shown}; the seed used is "
                   "reported, so the run can be replayed)")
