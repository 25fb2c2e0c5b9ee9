"""Benchmark of the instrument server under load, against its own idle figures.

Starts a real uvicorn server (a subprocess on a free loopback port, a temporary SQLite
store), then measures, side by side:

1. **idle**: ``--readers`` concurrent REST clients (default 100), each reading a session,
   the session list or the health endpoint in a loop with a short think time, for
   ``--duration`` seconds: requests per second, p50 and p99 latency;
2. **alone**: each of ``--sessions`` simulated sessions (default 4) run on its own, one
   after the other: its wall time (server timestamps, started to finished);
3. **loaded**: the same sessions run at once, ``--ws`` WebSocket clients (default 20)
   following them, and the same REST load: requests per second, latency, frames and samples
   per second delivered over the WebSockets, and each session's wall time.

It prints a table with the loaded/idle ratios. Aims: p99 below 50 ms under load, and no
session slowed by more than 20 % against itself alone. With ``--pace realtime`` (the
default) simulated time runs with the wall clock as on hardware, so a slowdown means the
server fell behind; with ``--pace fast`` the sessions are CPU-bound and the slowdown
mostly measures how many cores the machine has for them.

Run ``python bench/server.py`` from the project's root (about a minute). Loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import httpx
import websockets

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class LoadFigures:
    """What one REST load run measured."""

    requests: int = 0
    errors: int = 0
    seconds: float = 0.0
    latencies: list[float] = field(default_factory=list)  # [s]

    @property
    def rps(self) -> float:
        return self.requests / self.seconds if self.seconds else 0.0

    def percentile(self, q: float) -> float:
        if not self.latencies:
            return float("nan")
        data = sorted(self.latencies)
        return data[min(len(data) - 1, int(q / 100 * len(data)))]


@dataclass
class StreamFigures:
    """What the WebSocket clients received."""

    frames: int = 0
    samples: int = 0  # samples carried in the frames (after decimation)
    represented: int = 0  # device samples they stand for (samples x decimation)
    messages: int = 0
    results: int = 0
    seconds: float = 0.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, database: Path, max_sessions: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TWEEZERS_")}
    env.update(
        TWEEZERS_DATABASE=str(database),
        TWEEZERS_HOST="127.0.0.1",
        TWEEZERS_PORT=str(port),
        TWEEZERS_VIEWER="false",
        TWEEZERS_MAX_SIMULATED_SESSIONS=str(max_sessions),
    )
    cmd = [sys.executable, "-m", "uvicorn", "server.main:app", "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning", "--no-access-log"]
    return subprocess.Popen(cmd, cwd=ROOT, env=env)


def wait_ready(base: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the server exited with status {proc.returncode}")
        try:
            if httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise SystemExit(f"the server did not become ready within {timeout} s")


def session_request(index: int, pace: str, frequencies: list[float], periods: int) -> dict:
    """Four different virtual samples, each a short measurement."""
    samples = [(0.01, 0.001), (0.003, 0.0005), (0.03, 0.002), (0.1, 0.01)]
    k, c = samples[index % len(samples)]
    return {
        "name": f"bench-{index}",
        "backend": "simulated",
        "sample": {"k": k, "c": c},
        "protocol": {"excitation": {"frequencies": frequencies, "periods": periods,
                                    "settle_periods": 3}},
        "seed": 100 + index,
        "pace": pace,
    }


def _seconds(a: str | None, b: str | None) -> float:
    if not a or not b:
        return float("nan")
    return (datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds()


async def wait_done(client: httpx.AsyncClient, ids: list[str], timeout: float) -> list[dict]:
    deadline = time.monotonic() + timeout
    done: dict[str, dict] = {}
    while len(done) < len(ids):
        if time.monotonic() > deadline:
            raise SystemExit(f"sessions not finished after {timeout} s")
        for sid in ids:
            if sid in done:
                continue
            s = (await client.get(f"/api/sessions/{sid}")).json()
            if s["status"] in ("completed", "failed", "aborted", "interrupted"):
                done[sid] = s
        await asyncio.sleep(0.05)
    return [done[sid] for sid in ids]


async def rest_load(base: str, readers: int, stop: asyncio.Event, paths: list[str],
                    think: float) -> LoadFigures:
    """``readers`` clients in a loop (request, think) until ``stop`` is set."""
    figures = LoadFigures()
    limits = httpx.Limits(max_connections=readers, max_keepalive_connections=readers)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=10.0) as client:

        async def reader(i: int) -> None:
            n = i
            await asyncio.sleep(think * i / readers)  # spread the start
            while not stop.is_set():
                path = paths[n % len(paths)]
                n += 1
                t0 = time.perf_counter()
                try:
                    r = await client.get(path)
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                figures.latencies.append(time.perf_counter() - t0)
                figures.requests += 1
                figures.errors += 0 if ok else 1
                await asyncio.sleep(think)

        start = time.perf_counter()
        tasks = [asyncio.create_task(reader(i)) for i in range(readers)]
        await stop.wait()
        await asyncio.gather(*tasks)
        figures.seconds = time.perf_counter() - start
    return figures


async def timed_load(base: str, readers: int, seconds: float, paths: list[str],
                     think: float) -> LoadFigures:
    stop = asyncio.Event()
    task = asyncio.create_task(rest_load(base, readers, stop, paths, think))
    await asyncio.sleep(seconds)
    stop.set()
    return await task


async def ws_follow(url: str, figures: StreamFigures) -> None:
    """Receive a session's stream until the server closes it."""
    try:
        async with websockets.connect(url, max_size=None, open_timeout=10) as ws:
            async for text in ws:
                msg = json.loads(text)
                figures.messages += 1
                if msg.get("type") == "frame":
                    n = len(msg.get("t", ()))
                    figures.frames += 1
                    figures.samples += n
                    figures.represented += n * int(msg.get("decimation", 1))
                elif msg.get("type") == "result" and msg.get("final"):
                    figures.results += 1
    except (OSError, websockets.exceptions.WebSocketException) as exc:
        print(f"  WebSocket {url}: {type(exc).__name__}: {exc}", file=sys.stderr)


async def run_sessions_alone(base: str, requests: list[dict], timeout: float) -> list[float]:
    walls = []
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
        for body in requests:
            r = await client.post("/api/sessions", json=body)
            r.raise_for_status()
            (s,) = await wait_done(client, [r.json()["id"]], timeout)
            if s["status"] != "completed":
                raise SystemExit(f"session {s['name']} {s['status']}: {s.get('error')}")
            walls.append(_seconds(s.get("started_at"), s.get("finished_at")))
    return walls


async def run_loaded(base: str, requests: list[dict], ws_clients: int, readers: int,
                     paths: list[str], think: float, timeout: float):
    ws_base = base.replace("http://", "ws://")
    stream = StreamFigures()
    stop = asyncio.Event()
    load = asyncio.create_task(rest_load(base, readers, stop, paths, think))
    await asyncio.sleep(0.5)  # the REST load is running before the sessions start
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
        ids = []
        for body in requests:
            r = await client.post("/api/sessions", json=body)
            r.raise_for_status()
            ids.append(r.json()["id"])
        t0 = time.perf_counter()
        followers = [
            asyncio.create_task(ws_follow(f"{ws_base}/api/sessions/{ids[i % len(ids)]}/stream",
                                          stream))
            for i in range(ws_clients)
        ]
        sessions = await wait_done(client, ids, timeout)
        stream.seconds = time.perf_counter() - t0
        await asyncio.wait(followers, timeout=5.0)
    stop.set()
    figures = await load
    return figures, stream, sessions


def print_table(idle: LoadFigures, loaded: LoadFigures, stream: StreamFigures,
                alone: list[float], together: list[dict], args) -> bool:
    def ratio(a: float, b: float) -> str:
        return f"{b / a:.2f}" if a and a == a and b == b else "-"

    rows = [
        ("REST requests/s", f"{idle.rps:.0f}", f"{loaded.rps:.0f}", ratio(idle.rps, loaded.rps)),
        ("REST p50 latency [ms]", f"{idle.percentile(50) * 1e3:.1f}",
         f"{loaded.percentile(50) * 1e3:.1f}", ratio(idle.percentile(50), loaded.percentile(50))),
        ("REST p99 latency [ms]", f"{idle.percentile(99) * 1e3:.1f}",
         f"{loaded.percentile(99) * 1e3:.1f}", ratio(idle.percentile(99), loaded.percentile(99))),
        ("REST errors", f"{idle.errors}", f"{loaded.errors}", ""),
        ("WS frames/s (all clients)", "-", f"{stream.frames / stream.seconds:.0f}", ""),
        ("WS samples/s delivered", "-", f"{stream.samples / stream.seconds:.0f}", ""),
        ("WS device samples/s represented", "-", f"{stream.represented / stream.seconds:.0f}", ""),
        ("WS final results received", "-", f"{stream.results}/{args.ws}", ""),
    ]
    print()
    print(f"{'':34s} {'idle':>10s} {'loaded':>10s} {'ratio':>8s}")
    for name, a, b, r in rows:
        print(f"{name:34s} {a:>10s} {b:>10s} {r:>8s}")
    print()
    print(f"{'session':12s} {'alone [s]':>10s} {'together [s]':>13s} {'ratio':>8s}  status")
    worst = 0.0
    for t_alone, s in zip(alone, together, strict=True):
        t_loaded = _seconds(s.get("started_at"), s.get("finished_at"))
        worst = max(worst, t_loaded / t_alone)
        print(f"{s['name']:12s} {t_alone:10.2f} {t_loaded:13.2f} {t_loaded / t_alone:8.2f}  "
              f"{s['status']}")
    p99_ok = loaded.percentile(99) < 0.050
    slow_ok = worst <= 1.20
    print()
    print(f"aim p99 < 50 ms under load: {'met' if p99_ok else 'NOT met'} "
          f"({loaded.percentile(99) * 1e3:.1f} ms)")
    print(f"aim no session slowed by more than 20 %: {'met' if slow_ok else 'NOT met'} "
          f"(worst {100 * (worst - 1):+.0f} %, pace {args.pace})")
    return p99_ok and slow_ok


async def main_async(args) -> int:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="tweezers-bench-") as tmp:
        proc = start_server(port, Path(tmp) / "bench.sqlite3", max(args.sessions, 1))
        try:
            wait_ready(base, proc)
            requests = [session_request(i, args.pace, args.frequencies, args.periods)
                        for i in range(args.sessions)]
            print(f"server {base} ready; warming up (one fast session compiles the simulator)")
            async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
                r = await client.post("/api/sessions", json={**requests[0], "pace": "fast",
                                                             "name": "warm-up"})
                r.raise_for_status()
                warm_id = r.json()["id"]
                await wait_done(client, [warm_id], args.timeout)
            paths = [f"/api/sessions/{warm_id}", "/api/sessions?limit=10", "/api/health"]

            print(f"idle: {args.readers} REST clients for {args.duration} s")
            idle = await timed_load(base, args.readers, args.duration, paths, args.think)
            print(f"alone: {args.sessions} sessions one after the other (pace {args.pace})")
            alone = await run_sessions_alone(base, requests, args.timeout)
            print(f"loaded: {args.sessions} sessions at once, {args.ws} WebSocket clients, "
                  f"{args.readers} REST clients")
            loaded, stream, together = await run_loaded(
                base, requests, args.ws, args.readers, paths, args.think, args.timeout)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    ok = print_table(idle, loaded, stream, alone, together, args)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=4, help="simulated sessions at once")
    parser.add_argument("--ws", type=int, default=20, help="WebSocket clients")
    parser.add_argument("--readers", type=int, default=100, help="concurrent REST clients")
    parser.add_argument("--think", type=float, default=0.2,
                        help="pause of each REST client between two requests [s]")
    parser.add_argument("--duration", type=float, default=5.0, help="idle load duration [s]")
    parser.add_argument("--pace", choices=("realtime", "fast"), default="realtime")
    parser.add_argument("--frequencies", type=lambda s: [float(v) for v in s.split(",")],
                        default=[40.0], help="excitation frequencies [rad/s]")
    parser.add_argument("--periods", type=int, default=8, help="periods acquired per frequency")
    parser.add_argument("--timeout", type=float, default=90.0, help="longest wait per phase [s]")
    args = parser.parse_args(argv)
    if args.sessions < 1 or args.ws < 0 or args.readers < 1:
        parser.error("--sessions and --readers must be >= 1, --ws >= 0")
    return asyncio.run(main_async(args))


if __name__ == "__main__":
    sys.exit(main())
