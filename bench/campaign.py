"""Throughput of campaigns on Dask: virtual measurements per minute on 1 and 2 workers.

Runs the same cells (simulated sessions, the short test protocol by default: frequencies
10 and 20 rad/s, 4 periods, default noise, seeds 0..N-1) three ways and prints:

- **bare**: one after another in this process (``server.campaigns.cell.run_cell``), the
  reference cost of a measurement;
- **1 worker** and **2 workers**: a ``LocalCluster`` of worker processes (one thread
  each), warmed once (``Client.run`` of the warm-up, then of the first cell, as the bare
  pass warms this process), every cell submitted (``Client.submit``) and
  gathered (``as_completed``); wall time from the first submission to the last result.

Figures: throughput [measurements/min]; the scaling efficiency T1 / (n Tn); the per-cell
overhead of the distribution (T1 - bare) / bare; the scheduler's cost of one task (1000
no-op tasks); and an *extrapolation* to a 100-worker cluster: 100 x the per-worker
throughput x the measured efficiency, valid while the scheduler's task rate stays far above
what the workers ask of it (stated with the numbers). The same cells run in every pass, so
the comparison is fair even though a cell's cost varies with its seed (the model fits).
"Workers busy" is the cells' own time over n x the wall time: what the distribution
controls, whatever else loads the machine (other processes slow each cell, not Dask). Each
cell's CPU time (its thread's) is measured beside its wall time: on a shared machine a
cell that takes more wall time for the same CPU time waited for a core (the load average,
printed before every pass and at the end, says how busy the cores were), while more CPU
time per cell would be a cost of running two at once. Every pass, the bare one included,
runs numpy with one BLAS thread, as Dask's workers do.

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

# One BLAS thread here too, as in Dask's workers (distributed.nanny.pre-spawn-environ): the
# bare pass then does the same arithmetic the same way, and takes one core like a worker.
for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

from instrument.campaigns.run import CellRun, connect, disconnect  # noqa: E402
from server.campaigns.cell import run_cell, warm_worker  # noqa: E402
from server.campaigns.spec import CampaignCreate, plan_campaign  # noqa: E402
from server.spec import SessionLimits  # noqa: E402

SHORT = {"sample": {"k": 0.01, "c": 0.001},
         "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4}}}
DEFAULT = {"sample": {"k": 0.01, "c": 0.001}}


def _noop(i: int) -> int:
    return i


def timed_cell(config: dict) -> dict:
    """``run_cell`` with the CPU seconds its thread spent [s] (``cpu_seconds``)."""
    start = time.thread_time()
    outcome = run_cell(config)
    outcome["cpu_seconds"] = time.thread_time() - start
    return outcome


def _load() -> str:
    """The 1, 5 and 15 minute load averages (runnable processes; this machine's cores are
    shared, so a load above the core count means every process here runs slower)."""
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def cells(n: int, base: dict) -> dict[int, dict]:
    plan = plan_campaign(CampaignCreate.model_validate(
        {"base": base, "axes": [{"path": "seed", "range": {"stop": n}}]}), limits=SessionLimits())
    return {c["index"]: c["config"] for c in plan.cells}


def on_cluster(payloads: dict[int, dict], workers: int):
    """Wall time of the campaign [s], the cells' outcomes, per-task cost [s], and the CPU
    seconds this process (client and scheduler) spent during the campaign [s]."""
    client = connect(None, n_workers=workers, warm=warm_worker, timeout=120)
    try:
        # every worker runs one cell first, as the bare pass does in this process: the first
        # measurement of a process pays its first calls (about 0.6 s CPU, once per worker)
        client.run(run_cell, payloads[min(payloads)])
        start, cpu = time.perf_counter(), time.process_time()
        outcomes = dict(CellRun(client, timed_cell, payloads, f"bench{workers}").outcomes())
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        assert all(o["status"] == "completed" for o in outcomes.values()), outcomes
        t0 = time.perf_counter()
        futures = client.map(_noop, range(1000), pure=False)
        client.gather(futures)
        per_task = (time.perf_counter() - t0) / 1000
    finally:
        disconnect(client)
    return elapsed, list(outcomes.values()), per_task, cpu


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
    bare_out = [timed_cell(p) for p in payloads.values()]
    bare = time.perf_counter() - t0
    bare_cpu = sum(o["cpu_seconds"] for o in bare_out)
    print(f"{'bare':>10s}: {bare:7.1f} s  {60 * args.cells / bare:6.1f} /min  "
          f"(cells {min(o['wall_seconds'] for o in bare_out):.1f}.."
          f"{max(o['wall_seconds'] for o in bare_out):.1f} s; CPU {bare_cpu:.1f} s, "
          f"{bare_cpu / bare:.0%} of the wall time)")

    timings, walls, cpus, client_cpus, busy_of = {}, {}, {}, {}, {}
    for n in (int(w) for w in args.workers.split(",")):
        load = _load()
        elapsed, outcomes, per_task, client_cpu = on_cluster(payloads, n)
        timings[n] = elapsed
        own = sum(o["wall_seconds"] for o in outcomes)
        walls[n], cpus[n] = own, sum(o["cpu_seconds"] for o in outcomes)
        client_cpus[n] = client_cpu
        busy = busy_of[n] = own / (n * elapsed)
        print(f"{f'{n} worker' + ('s' if n > 1 else ''):>10s}: {elapsed:7.1f} s  "
              f"{60 * args.cells / elapsed:6.1f} /min  (load {load} before; cells in workers "
              f"{own:.1f} s wall, {cpus[n]:.1f} s CPU ({cpus[n] / own:.0%}); workers busy "
              f"{busy:.0%} of the time; client and scheduler {client_cpu:.1f} s CPU; "
              f"scheduler {1e3 * per_task:.2f} ms/task)")
    if 1 in timings:
        t1 = timings[1]
        print(f"overhead of the distribution per cell (1 worker vs bare): "
              f"{(t1 - bare) / bare:+.1%} in wall time, {cpus[1] / bare_cpu - 1:+.1%} in the "
              f"cells' CPU time (+{client_cpus[1] / bare_cpu:.1%} more in the client and "
              "scheduler); the wall time follows the share of a core each pass got")
        for n, tn in timings.items():
            if n > 1:
                wall, cpu = walls[n] / walls[1] - 1, cpus[n] / cpus[1] - 1
                why = ("the cells did more work each: a structural cost" if cpu > 0.1 else
                       "same CPU, more wall: the cells waited for a core (the machine's load)"
                       if wall > 0.1 else "the cells ran as fast as on 1 worker")
                print(f"scaling efficiency on {n} workers: T1/({n} T{n}) = {t1 / (n * tn):.2f}; "
                      f"a cell took {wall:+.0%} wall time and {cpu:+.0%} CPU time against "
                      f"1 worker: {why}")
                # with a core per worker a cell's wall time is its CPU time: T_n = CPU_n /
                # (n busy_n), so T1/(n T_n) = (CPU_1 / CPU_n) (busy_n / busy_1)
                dedicated = (cpus[1] / cpus[n]) * (busy_of[n] / busy_of[1])
                print(f"  estimated with a core per worker (not measured: CPU_1/CPU_{n} x "
                      f"busy_{n}/busy_1, what Dask and the cells control): {dedicated:.2f}")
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
