"""A whole virtual measurement against the simulator's own time, side by side; a fresh process.

In one warm process (the state of a running server after its first session) every seed runs a
full measurement at fast pace, and the time spent inside the simulated gripper's ``read``
(the compiled loop and its noise) is accounted apart from the rest: the pipeline (settling,
demodulation, analysis, events), the model fits and the uncertainty budget. Prints, per
seed, the device seconds, the simulator's own CPU time for them, the whole measurement's CPU
time and their ratio (the aim: at most 2), then the medians. CPU time of this process is what
a loaded, shared machine does not inflate; wall time is printed beside it.

Then the fresh process: the wall and CPU time of ``python -m server.cli measure`` (the
``tweezers measure`` command) with the same sample and each seed, and of importing what it
imports.

    python bench/pipeline.py [--seeds 3] [--k 0.01] [--c 0.001] [--frequencies 3,30]
    python bench/pipeline.py --no-fresh      # the warm process only
    python bench/pipeline.py --fresh-only
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

from instrument import spectroscopy, uncertainty
from instrument.config import ExcitationConfig, NoiseConfig, ProtocolConfig
from instrument.measurement import run_measurement, sequence
from instrument.params import KelvinVoigt
from instrument.simulator import SimulatedGripper


class Timed:
    """Wraps a callable and sums the CPU and wall time spent in it."""

    def __init__(self, fn):
        self.fn, self.cpu, self.wall = fn, 0.0, 0.0

    def __call__(self, *args, **kwargs):
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.cpu += time.process_time() - c0
            self.wall += time.perf_counter() - w0


def one(sample, config, seed):
    gripper = SimulatedGripper(sample, noise=NoiseConfig(), rng=np.random.default_rng(seed))
    read = Timed(gripper.read)
    gripper.read = read
    fits = sequence.with_model_fits = Timed(spectroscopy.with_model_fits)
    budget = sequence.with_budget = Timed(uncertainty.with_budget)
    c0, w0 = time.process_time(), time.perf_counter()
    result = run_measurement(gripper, config, lambda event: None)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return result.device_seconds, read.cpu, cpu, wall, fits.cpu, budget.cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--k", type=float, default=0.01)
    ap.add_argument("--c", type=float, default=0.001)
    ap.add_argument("--frequencies", default="",
                    help="comma-separated [rad/s]; default: the protocol chooses")
    ap.add_argument("--no-fresh", action="store_true", help="skip the fresh-process runs")
    ap.add_argument("--fresh-only", action="store_true", help="only the fresh-process runs")
    args = ap.parse_args()
    sample = KelvinVoigt(args.k, args.c)
    freqs = tuple(float(w) for w in args.frequencies.split(",") if w)
    if not args.fresh_only:
        warm(sample, freqs, args.seeds)
    if not args.no_fresh:
        fresh(args, freqs)


def warm(sample, freqs, seeds) -> None:
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=freqs or None))
    one(sample, config, 0)  # warm up: numba's cache, the imports, the advisor's cache

    print(f"sample {sample}; frequencies {freqs or 'chosen by the protocol'}; CPU seconds of "
          "this process")
    print(f"{'seed':>5s}{'device s':>10s}{'simulator':>11s}{'measurement':>13s}{'ratio':>8s}"
          f"{'fits':>8s}{'budget':>8s}{'rest':>8s}{'wall':>8s}")
    rows = []
    for seed in range(1, seeds + 1):
        dev, sim, cpu, wall, fits, budget = one(sample, config, seed)
        rows.append((dev, sim, cpu, wall, fits, budget))
        print(f"{seed:5d}{dev:10.2f}{sim:11.3f}{cpu:13.3f}{cpu / sim:8.1f}{fits:8.3f}"
              f"{budget:8.3f}{cpu - sim - fits - budget:8.3f}{wall:8.2f}")
    med = [statistics.median(col) for col in zip(*rows, strict=True)]
    dev, sim, cpu, wall, fits, budget = med
    print(f"{'med':>5s}{dev:10.2f}{sim:11.3f}{cpu:13.3f}{cpu / sim:8.1f}{fits:8.3f}"
          f"{budget:8.3f}{cpu - sim - fits - budget:8.3f}{wall:8.2f}")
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
