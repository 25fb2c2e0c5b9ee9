"""Mutation run: would the test suite notice a wrong instrument?

Each mutant is one small, plausible defect (a sign, a factor, a dropped term, a check that
lets anything through), written as ``(file, old text, new text, description)`` where the old
text must occur exactly once in the file. For each mutant a scratch copy of the repository
is made in a temporary directory, the edit is applied there (the working tree is never
touched), and the tests most relevant to it run with ``-x``; the first failing test is the
one that caught it. A mutant no test fails is reported as SURVIVED.

Usage::

    python bench/mutation.py                 # every mutant, fast tests only
    python bench/mutation.py --slow          # the slow (statistical) tests too
    python bench/mutation.py --only b40 ws   # mutants whose name contains a word given
    python bench/mutation.py --list          # the mutants, nothing run

The scratch copy keeps the files' modification times, so numba's on-disk cache of the
unmutated modules stays valid and only the mutated module is compiled again. Each mutant's
tests run with the scratch copy first on ``PYTHONPATH``; the run checks that the package
imported is the scratch copy's.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Mutant", "MUTANTS", "apply", "run_mutant", "main"]

ROOT = Path(__file__).resolve().parents[1]
IGNORE = shutil.ignore_patterns(".venv", ".git", "*.sqlite3", "*.sqlite3-*", ".pytest_cache",
                                ".ruff_cache", "figures", "*.egg-info", "build", "dist")


@dataclass(frozen=True)
class Mutant:
    """One defect: replace ``old`` (exactly once in ``file``) by ``new``; run ``tests``."""

    name: str
    file: str
    old: str
    new: str
    description: str
    tests: tuple[str, ...]


PHYSICS = ("tests/test_references.py", "tests/test_reference_values.py")
MUTANTS: list[Mutant] = [
    # -- the five of the issue ------------------------------------------------------------
    Mutant("b40-sign", "instrument/linearization.py",
           "b40=-k * l * gt.s4 * gt.U2 + k * l * gt.u0 * gt.cos4 * gt.T2",
           "b40=-k * l * gt.s4 * gt.U2 - k * l * gt.u0 * gt.cos4 * gt.T2",
           "sign of the u0 cos4 T2 term of b40 (Eq. 38) flipped",
           ("tests/test_references.py", "tests/test_estimators.py", "tests/test_inversion.py")),
    Mutant("sampled-phase", "instrument/readout.py",
           "return complex(sinc * sinc * np.exp(-2j * x))",
           "return complex(sinc * sinc * np.exp(2j * x))",
           "phase sign of sampled_data_factor flipped",
           ("tests/test_references.py", "tests/test_analysis.py")),
    Mutant("direct-weights", "instrument/estimators/direct.py",
           "cov_e = m @ h_cov[j] @ m.T", "cov_e = m.T @ h_cov[j] @ m",
           "the direct fit's weighting transposed",
           ("tests/test_estimators.py", "tests/test_calibration.py")),
    Mutant("ws-any-token", "server/deps.py",
           "return any(_matches(expected, c) for c in candidates)",
           "return any(bool(c) for c in candidates)",
           "the WebSocket accepts any non-empty token",
           ("tests/test_server_e2e.py::test_token_guards_a_real_server",)),
    Mutant("no-strain-interlock", "instrument/simulator.py",
           "if strain > lim[L_STRAIN]:", "if False and strain > lim[L_STRAIN]:",
           "the strain interlock removed",
           ("tests/test_api.py::test_an_interlock_trip_fails_the_session_with_its_reason",)),
    # -- physics ----------------------------------------------------------------------------
    Mutant("udot-sign", "instrument/dynamics.py",
           "udot = x[1] * l * s2 - x[3] * l * s4  # Eq. 13",
           "udot = x[1] * l * s2 + x[3] * l * s4  # Eq. 13",
           "Eq. 13: the sign of jaw 4's rate in the sample's deformation rate",
           (*PHYSICS, "tests/test_dynamics.py")),
    Mutant("no-hinge-damping-4", "instrument/dynamics.py",
           "- p[P_CH] * x[3] - p[P_KH] * x[2]) / p[P_I]  # Eq. 15",
           "- p[P_KH] * x[2]) / p[P_I]  # Eq. 15",
           "Eq. 15: jaw 4's hinge (air) damping dropped",
           (*PHYSICS, "tests/test_dynamics.py")),
    Mutant("a41-sign", "instrument/linearization.py",
           "a41=-c * l * gt.s4 * gt.U4 + c_h", "a41=c * l * gt.s4 * gt.U4 + c_h",
           "Eq. 38: sign of the sample's damping in a41",
           ("tests/test_references.py", "tests/test_estimators.py")),
    Mutant("closure-im", "instrument/kinematics.py",
           "im = -l * np.sin(th2t) + l * np.sin(th4t)  # Eq. 8",
           "im = -l * np.sin(th2t) - l * np.sin(th4t)  # Eq. 8",
           "Eq. 8: sign of jaw 4's term in Im(BC)",
           (*PHYSICS, "tests/test_kinematics.py")),
    Mutant("readout-instantaneous", "instrument/simulator.py",
           '1.0 if readout == "integrating" else 0.0,', "0.0,",
           "the simulator's integrating readout silently instantaneous",
           ("tests/test_references.py", "tests/test_simulator.py")),
    # -- estimators and analysis ------------------------------------------------------------
    Mutant("sampled-magnitude", "instrument/readout.py",
           "return complex(sinc * sinc * np.exp(-2j * x))",
           "return complex(sinc * np.exp(-2j * x))",
           "sampled_data_factor: one sinc instead of two (readout forgotten)",
           ("tests/test_references.py", "tests/test_analysis.py")),
    Mutant("demod-phase", "instrument/demodulation.py",
           "offset=float(x0), phasor=complex(ca, -sb)",
           "offset=float(x0), phasor=complex(ca, sb)",
           "lock-in: the phasor's imaginary part with the wrong sign",
           ("tests/test_demodulation.py", "tests/test_analysis.py")),
    Mutant("batch-std", "instrument/batch_means.py",
           "return mean, slope, scatter / batches, scatter / sxx",
           "return mean, slope, scatter / (2 * batches), scatter / sxx",
           "batch means: the grip's mean-angle covariance halved (k's std / sqrt 2)",
           ("tests/test_analysis.py", "tests/test_calibration.py")),
    Mutant("no-birge", "instrument/estimators/misfit.py",
           "        return chi2 / dof\n    return 1.0", "        return 1.0\n    return 1.0",
           "the direct fit never widens its std for a significant misfit",
           ("tests/test_estimators.py", "tests/test_analysis.py")),
    Mutant("phase-branch", "instrument/inversion.py",
           "best, second = int(order[0]), int(order[1])",
           "best, second = int(order[1]), int(order[0])",
           "phase inversion: the side information picks the far candidate",
           ("tests/test_inversion.py", "tests/test_references.py")),
    Mutant("static-std", "instrument/estimators/static.py",
           "std = math.sqrt(max(float(grad @ cov @ grad), 0.0))",
           "std = math.sqrt(max(float(grad @ cov @ grad), 0.0)) / 2",
           "creep-corrected stiffness: std halved",
           ("tests/test_estimators.py", "tests/test_analysis.py")),
    # -- the token checks -------------------------------------------------------------------
    Mutant("rest-any-x-token", "server/deps.py",
           "if _matches(expected, given) or _matches(expected, x_token):",
           "if _matches(expected, given) or x_token is not None:",
           "REST: any X-Token header passes",
           ("tests/test_server_e2e.py::test_token_guards_a_real_server",)),
    Mutant("ws-any-scheme", "server/deps.py",
           'credentials if scheme.lower() == "bearer" else None,', "credentials,",
           "WebSocket: the token accepted under any Authorization scheme",
           ("tests/test_server_e2e.py::test_token_guards_a_real_server",)),
    Mutant("ws-prefix-token", "server/deps.py",
           "return any(_matches(expected, c) for c in candidates)",
           "return any(c is not None and expected.startswith(c) and c for c in candidates)",
           "WebSocket: a prefix of the token passes",
           ("tests/test_server_e2e.py::test_token_guards_a_real_server",)),
]


def apply(root: Path, mutant: Mutant) -> None:
    """Edit ``mutant.file`` under ``root``; ValueError unless ``old`` occurs exactly once."""
    path = root / mutant.file
    text = path.read_text()
    count = text.count(mutant.old)
    if count != 1:
        raise ValueError(f"{mutant.name}: the old text occurs {count} times in {mutant.file}")
    stat = path.stat()
    path.write_text(text.replace(mutant.old, mutant.new))
    # A new modification time (numba's cache must see the change), never an older one.
    os.utime(path, ns=(stat.st_atime_ns, max(stat.st_mtime_ns + 1_000_000_000, time.time_ns())))


def _first_failure(output: str) -> str:
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", output, flags=re.M)
    return failed[0] if failed else ""


def run_mutant(base: Path, mutant: Mutant, *, slow: bool, timeout: float) -> tuple[str, float]:
    """Run the mutant's tests on a fresh copy of ``base``; ``(caught by or SURVIVED, s)``."""
    with tempfile.TemporaryDirectory(prefix="mutant-") as tmp:
        root = Path(tmp) / "repo"
        shutil.copytree(base, root, copy_function=shutil.copy2)
        apply(root, mutant)
        env = {**os.environ, "PYTHONPATH": str(root), "PYTHONDONTWRITEBYTECODE": "1"}
        env.pop("TWEEZERS_REQUIRE_BROWSER", None)
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-rfE",
               "--timeout", str(int(timeout)), *mutant.tests]
        # -n 0: one process per mutant; -m replaces the default run's "not extended", so
        # --slow runs the 300-seed calibration checks too.
        cmd += ["-n", "0", "-m", "" if slow else "not slow"]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True,
                                  timeout=timeout + 60)
        except subprocess.TimeoutExpired:
            return "timeout (counted as caught: the mutant hangs the tests)", time.monotonic() - t0
        elapsed = time.monotonic() - t0
        out = proc.stdout + proc.stderr
        if proc.returncode == 0:
            return "SURVIVED", elapsed
        if proc.returncode in (3, 4, 5):  # internal/usage error, nothing collected: the
            # selection is wrong, not the code (a collection error of a test module is 2)
            raise RuntimeError(f"{mutant.name}: pytest exit {proc.returncode}\n{out[-2000:]}")
        return _first_failure(out) or f"pytest exit {proc.returncode}", elapsed


def _check_isolation(base: Path) -> None:
    """The scratch copy's package is the one imported (not the installed working tree)."""
    env = {**os.environ, "PYTHONPATH": str(base)}
    code = "import instrument, server; print(instrument.__file__); print(server.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=base, env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    if not all(Path(p).resolve().is_relative_to(base.resolve()) for p in out):
        raise RuntimeError(f"the scratch copy is not what gets imported: {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", default=(), help="mutants whose name contains one")
    parser.add_argument("--slow", action="store_true", help="run the slow tests too")
    parser.add_argument("--list", action="store_true", help="list the mutants and stop")
    parser.add_argument("--timeout", type=float, default=900.0, help="per mutant [s]")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or any(w in m.name for w in args.only)]
    if args.list:
        for m in chosen:
            print(f"{m.name:24s} {m.file:30s} {m.description}")
        return 0
    with tempfile.TemporaryDirectory(prefix="mutation-base-") as tmp:
        base = Path(tmp) / "repo"
        shutil.copytree(ROOT, base, ignore=IGNORE, copy_function=shutil.copy2)
        for m in chosen:  # every mutant applies to the unmutated tree (fail before running)
            scratch = Path(tmp) / "check"
            shutil.copytree(base / Path(m.file).parent, scratch / Path(m.file).parent)
            apply(scratch, m)
            shutil.rmtree(scratch)
        _check_isolation(base)
        # Warm numba's cache in the base copy once, so each mutant compiles only its module.
        subprocess.run([sys.executable, "-c", "import instrument.simulator as s; "
                        "from instrument.params import KelvinVoigt; "
                        "s.SimulatedGripper(KelvinVoigt(0.01, 0.001)).read(10)"],
                       cwd=base, env={**os.environ, "PYTHONPATH": str(base)}, check=True)
        rows = []
        for m in chosen:
            caught, seconds = run_mutant(base, m, slow=args.slow, timeout=args.timeout)
            rows.append((m, caught, seconds))
            print(f"{m.name:24s} {seconds:6.0f} s  {caught}", flush=True)
    survived = [m for m, caught, _ in rows if caught == "SURVIVED"]
    print()
    print("| mutant | file | caught by | s |\n|---|---|---|---|")
    for m, caught, seconds in rows:
        print(f"| {m.name}: {m.description} | `{m.file}` | {caught} | {seconds:.0f} |")
    print(f"\n{len(rows)} mutants, {len(rows) - len(survived)} caught, {len(survived)} survived"
          + (": " + ", ".join(m.name for m in survived) if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
