"""A whole virtual measurement against the simulator's own time, side by side; a fresh process.

In one warm process (the state of a running server after its first session) every seed runs a
full measurement at fast pace, and the time spent inside the simulated gripper's ``read``
(the compiled loop and its noise) is accounted apart from the rest, and so is the pipeline's
own work by phase: the model fits, the uncertainty budget, the final blocks' analysis
(demodulation, ratios, inversions, force balance), the settling test's one-period estimates,
the analysis after each frequency (the live result, the last one the final result's; also the
multisine probe's), and the rest (grip, planning, events). Each phase's time leaves out the phases called inside it (the
fits and the budget keep all of theirs). Prints, per seed, the device seconds, the simulator's
own CPU time for them, the whole measurement's CPU time and their ratio (the aim: at most 2),
the phases, then the medians. CPU time of this process is what a loaded, shared machine does
not inflate; wall time is printed beside it.

Then the fresh process: the wall and CPU time of ``python -m server.cli measure`` (the
``tweezers measure`` command) with the same sample and each seed, and of importing what it
imports.

    python bench/pipeline.py [--seeds 3] [--k 0.01] [--c 0.001] [--frequencies 3,30]
    python bench/pipeline.py --no-fresh      # the warm process only
    python bench/pipeline.py --fresh-only
    python bench/pipeline.py --blas-threads  # BLAS's default threads, not the server's one
"""

from __future__ import annotations

import argparse
import collections
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

from instrument import analysis, spectroscopy, uncertainty
from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig
from instrument.measurement import run_measurement, sequence
from instrument.params import KelvinVoigt
from instrument.simulator import SimulatedGripper
from instrument.threads import single_threaded_blas

PHASES = ("fits", "budget", "blocks", "settling", "interim")


class Accounts:
    """CPU seconds by phase, exclusive: a phase leaves out the phases called inside it, except
    the fits and the budget, which keep everything inside them."""

    def __init__(self) -> None:
        self.cpu: collections.Counter = collections.Counter()
        self.stack: list[list] = []

    def wrap(self, fn, label):
        """``fn`` accounted under ``label`` (a name, or a function of the call's kwargs)."""

        def timed(*args, **kwargs):
            if self.stack and self.stack[-1][0] in ("fits", "budget"):
                return fn(*args, **kwargs)
            name = label(kwargs) if callable(label) else label
            c0 = time.process_time()
            self.stack.append([name, 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                _, inner = self.stack.pop()
                dt = time.process_time() - c0
                self.cpu[name] += dt - inner
                if self.stack:
                    self.stack[-1][1] += dt

        return timed


ACCOUNTS = Accounts()
sequence.with_model_fits = ACCOUNTS.wrap(spectroscopy.with_model_fits, "fits")
sequence.with_budget = ACCOUNTS.wrap(uncertainty.with_budget, "budget")
# the settling test's one-period estimates are the analyses without a force balance
analysis.analyse_frequency = ACCOUNTS.wrap(
    analysis.analyse_frequency, lambda kw: "blocks" if kw.get("balance", True) else "settling")
analysis.analyse_multisine = ACCOUNTS.wrap(analysis.analyse_multisine, "blocks")
analysis.analyse_measurement = ACCOUNTS.wrap(analysis.analyse_measurement, "interim")


def one(sample, config, seed):
    gripper = SimulatedGripper(sample, noise=NoiseConfig(), rng=np.random.default_rng(seed))
    gripper.read = ACCOUNTS.wrap(gripper.read, "simulator")
    ACCOUNTS.cpu.clear()
    c0, w0 = time.process_time(), time.perf_counter()
    result = run_measurement(gripper, config, lambda event: None)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    phases = [ACCOUNTS.cpu[name] for name in PHASES]
    rest = cpu - ACCOUNTS.cpu["simulator"] - sum(phases)
    return (result.device_seconds, ACCOUNTS.cpu["simulator"], cpu, wall, *phases, rest)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--k", type=float, default=0.01)
    ap.add_argument("--c", type=float, default=0.001)
    ap.add_argument("--frequencies", default="",
                    help="comma-separated [rad/s]; default: the protocol chooses")
    ap.add_argument("--no-fresh", action="store_true", help="skip the fresh-process runs")
    ap.add_argument("--fresh-only", action="store_true", help="only the fresh-process runs")
    ap.add_argument("--blas-threads", action="store_true",
                    help="leave BLAS its default threads in the warm process (the server "
                    "and the commands run with one)")
    args = ap.parse_args()
    sample = KelvinVoigt(args.k, args.c)
    freqs = tuple(float(w) for w in args.frequencies.split(",") if w)
    if not args.fresh_only:
        warm(sample, freqs, args.seeds, args.blas_threads)
    if not args.no_fresh:
        fresh(args, freqs)


def warm(sample, freqs, seeds, blas_threads: bool = False) -> None:
    if not blas_threads:
        single_threaded_blas()  # as the server and the commands run
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=freqs or None))
    one(sample, config, 0)  # warm up: numba's cache, the imports, the advisor's cache

    print(f"sample {sample}; frequencies {freqs or 'chosen by the protocol'}; CPU seconds of "
          "this process")
    names = (*PHASES, "rest")
    print(f"{'seed':>5s}{'device s':>10s}{'simulator':>11s}{'measurement':>13s}{'ratio':>8s}"
          + "".join(f"{n:>10s}" for n in names) + f"{'wall':>8s}")

    def row(label, dev, sim, cpu, wall, *parts):
        print(f"{label:>5s}{dev:10.2f}{sim:11.3f}{cpu:13.3f}{cpu / sim:8.1f}"
              + "".join(f"{v:10.3f}" for v in parts) + f"{wall:8.2f}")

    rows = []
    for seed in range(1, seeds + 1):
        rows.append(one(sample, config, seed))
        row(str(seed), *rows[-1])
    med = [statistics.median(col) for col in zip(*rows, strict=True)]
    row("med", *med)
    dev, sim, cpu = med[:3]
    print(f"simulator: {dev / sim:.0f}x real time (CPU); the whole measurement: "
          f"{dev / cpu:.0f}x real time, {cpu / sim:.1f}x the simulator's own time")


def fresh(args, freqs) -> None:
    imports = [sys.executable, "-c", "import server.cli, rich.progress; "
               "from instrument.measurement import run_measurement; "
               "from instrument.simulator import SimulatedGripper"]
    runs = [("import only", imports)]
    for seed in range(1, args.seeds + 1):
        cmd = [sys.executable, "-m", "server.cli", "measure", "--k", str(args.k), "--c",
               str(args.c), "--seed", str(seed)]
        if freqs:
            cmd += ["--frequencies", args.frequencies]
        runs.append((f"tweezers measure --seed {seed}", cmd))
    subprocess.run(runs[1][1], check=True, capture_output=True)  # numba's cache written
    before = children_cpu()
    for name, argv in runs:
        w0 = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True)
        wall = time.perf_counter() - w0
        after = children_cpu()
        print(f"fresh process, {name:30s}: {wall:5.2f} s wall, {after - before:5.2f} s CPU")
        before = after


def children_cpu() -> float:
    """CPU seconds (user + system) of the finished child processes so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


if __name__ == "__main__":
    main()
