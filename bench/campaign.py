"""Throughput of campaigns on Dask: virtual measurements per minute on 1 and 2 workers.

Runs the same cells (simulated sessions, the short test protocol by default: frequencies
10 and 20 rad/s, 4 periods, default noise, seeds 0..N-1) three ways and prints:

- **bare**: one after another in this process (``server.campaigns.cell.run_cell``), the
  reference cost of a measurement;
- **1 worker** and **2 workers**: a ``LocalCluster`` of worker processes (one thread
  each), warmed once (``Client.run``), every cell submitted (``Client.submit``) and
  gathered (``as_completed``); wall time from the first submission to the last result.

Figures: throughput [measurements/min]; the scaling efficiency T1 / (n Tn); the per-cell
overhead of the distribution (T1 - bare) / bare; the scheduler's cost of one task (1000
no-op tasks); and an *extrapolation* to a 100-worker cluster: 100 x the per-worker
throughput x the measured efficiency, valid while the scheduler's task rate stays far above
what the workers ask of it (stated with the numbers). The same cells run in every pass, so
the comparison is fair even though a cell's cost varies with its seed (the model fits).
"Workers busy" is the cells' own time over n x the wall time: what the distribution
controls, whatever else loads the machine (other processes slow each cell, not Dask).

    python bench/campaign.py [--cells 12] [--workers 1,2] [--default-protocol]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# Run as a script, this folder comes first on sys.path, and bench/server.py would shadow the
# server package (the Dask workers, spawned, inherit the path).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from instrument.campaigns.run import CellRun, connect, disconnect  # noqa: E402
from server.campaigns.cell import run_cell, warm_worker  # noqa: E402
from server.campaigns.spec import CampaignCreate, plan_campaign  # noqa: E402
from server.spec import SessionLimits  # noqa: E402

SHORT = {"sample": {"k": 0.01, "c": 0.001},
         "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4}}}
DEFAULT = {"sample": {"k": 0.01, "c": 0.001}}


def _noop(i: int) -> int:
    return i


def _load() -> str:
    """The 1, 5 and 15 minute load averages (runnable processes; this machine's cores are
    shared, so a load above the core count means every process here runs slower)."""
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def cells(n: int, base: dict) -> dict[int, dict]:
    plan = plan_campaign(CampaignCreate.model_validate(
        {"base": base, "axes": [{"path": "seed", "range": {"stop": n}}]}), limits=SessionLimits())
    return {c["index"]: c["config"] for c in plan.cells}


def on_cluster(payloads: dict[int, dict], workers: int) -> tuple[float, list[float], float]:
    """Wall time of the campaign [s], the cells' own wall times [s], per-task cost [s]."""
    client = connect(None, n_workers=workers, warm=warm_worker, timeout=120)
    try:
        start = time.perf_counter()
        outcomes = dict(CellRun(client, run_cell, payloads, f"bench{workers}").outcomes())
        elapsed = time.perf_counter() - start
        assert all(o["status"] == "completed" for o in outcomes.values()), outcomes
        t0 = time.perf_counter()
        futures = client.map(_noop, range(1000), pure=False)
        client.gather(futures)
        per_task = (time.perf_counter() - t0) / 1000
    finally:
        disconnect(client)
    return elapsed, [o["wall_seconds"] for o in outcomes.values()], per_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=int, default=12)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--default-protocol", action="store_true",
                    help="the default (adaptive) protocol instead of the short one")
    args = ap.parse_args()
    payloads = cells(args.cells, DEFAULT if args.default_protocol else SHORT)
    print(f"{args.cells} cells, {'default' if args.default_protocol else 'short'} protocol, "
          f"{os.cpu_count()} cores, load average {_load()} at start (a load above the "
          "cores slows every cell: compare 'workers busy', which Dask controls)")

    warm_worker()
    run_cell(payloads[0])  # this process warm too
    t0 = time.perf_counter()
    bare_cells = [run_cell(p)["wall_seconds"] for p in payloads.values()]
    bare = time.perf_counter() - t0
    print(f"{'bare':>10s}: {bare:7.1f} s  {60 * args.cells / bare:6.1f} /min  "
          f"(cells {min(bare_cells):.1f}..{max(bare_cells):.1f} s)")

    timings = {}
    for n in (int(w) for w in args.workers.split(",")):
        elapsed, own, per_task = on_cluster(payloads, n)
        timings[n] = elapsed
        busy = sum(own) / (n * elapsed)
        print(f"{f'{n} worker' + ('s' if n > 1 else ''):>10s}: {elapsed:7.1f} s  "
              f"{60 * args.cells / elapsed:6.1f} /min  (cells in workers {sum(own):.1f} s, "
              f"workers busy {busy:.0%} of the time; scheduler {1e3 * per_task:.2f} ms/task)")
    if 1 in timings:
        t1 = timings[1]
        print(f"overhead of the distribution per cell (1 worker vs bare): "
              f"{(t1 - bare) / bare:+.1%}")
        for n, tn in timings.items():
            if n > 1:
                print(f"scaling efficiency on {n} workers: T1/({n} T{n}) = {t1 / (n * tn):.2f}")
        best = max((n for n in timings if n > 1), default=1)
        efficiency = t1 / (best * timings[best]) if best > 1 else 1.0
        per_worker = 60 * args.cells / t1
        rate_needed = 100 / (bare / args.cells)  # tasks/s 100 workers ask of the scheduler
        print(f"extrapolation to 100 workers (not measured): {100 * per_worker * busy:.0f} "
              f"measurements/min with a core per worker, at {per_worker:.1f}/min per worker "
              f"and the workers busy {busy:.0%} of the time; {100 * per_worker * efficiency:.0f}"
              f"/min at this machine's scaling {efficiency:.2f}; the workers ask "
              f"{rate_needed:.0f} tasks/s of a scheduler that took {1e3 * per_task:.2f} ms "
              "per task here")
    print(f"load average {_load()} at the end (1/5/15 min)")

if __name__ == "__main__":
    main()
