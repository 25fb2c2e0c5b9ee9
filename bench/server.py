"""Benchmark of the instrument server under load, against its own idle figures.

Starts a real uvicorn server (a subprocess on a free loopback port, a temporary SQLite
store), then measures, side by side:

1. **idle**: ``--readers`` concurrent REST clients (default 100), each reading a session,
   the session list or the health endpoint in a loop with ``--think`` seconds between two
   requests (default 1 s: a hundred dashboards polling every second), for ``--duration``
   seconds: requests per second, p50 and p99 latency, the server's CPU use; then the same
   clients without think time for the server's capacity;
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
import re
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from urllib.parse import urlsplit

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
    server_cpu: float = float("nan")  # server CPU time over the run [s]
    by_path: dict[str, list[float]] = field(default_factory=dict)  # latencies per path [s]
    client_lag: list[float] = field(default_factory=list)  # the load generator's own lag [s]
    sent_at: list[float] = field(default_factory=list)  # perf_counter() of each request [s]

    @property
    def rps(self) -> float:
        return self.requests / self.seconds if self.seconds else 0.0

    @property
    def cpu_share(self) -> float:
        """Server CPU time per wall second (1.0 = one core busy)."""
        return self.server_cpu / self.seconds if self.seconds else float("nan")

    def percentile(self, q: float, path: str | None = None, *, lag: bool = False) -> float:
        if lag:
            data = sorted(self.client_lag)
        else:
            data = sorted(self.latencies if path is None else self.by_path.get(path, []))
        if not data:
            return float("nan")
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
    created_at: float = 0.0  # perf_counter() when the sessions were created [s]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process [s] (Linux ``/proc``; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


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
           "--port", str(port), "--log-level", "warning", "--no-access-log",
           "--ws-per-message-deflate", "false"]  # as `tweezers serve` runs it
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


class RawHTTP:
    """A minimal HTTP/1.1 keep-alive GET client on one connection.

    The load generator shares the cores with the server, so it must cost far less per
    request than the server does: httpx's async client tops out near 100 requests/s with a
    hundred concurrent connections here, below what the server answers.
    """

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def get(self, path: str) -> int:
        """Send ``GET path``; return the status code once the whole body has arrived."""
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\n\r\n".encode())
        await self.writer.drain()
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {k.strip().lower(): v.strip() for k, _, v in
                   (line.partition(":") for line in lines[1:] if line)}
        if "content-length" in headers:
            await self.reader.readexactly(int(headers["content-length"]))
        elif headers.get("transfer-encoding") == "chunked":
            while True:
                size = int((await self.reader.readuntil(b"\r\n")).strip(), 16)
                await self.reader.readexactly(size + 2)
                if size == 0:
                    break
        if headers.get("connection", "").lower() == "close":
            await self.close()
        return status

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


async def rest_load(base: str, readers: int, stop: asyncio.Event, paths: list[str],
                    think: float) -> LoadFigures:
    """``readers`` clients, one connection each, in a loop (request, think) until ``stop``."""
    figures = LoadFigures()
    parts = urlsplit(base)

    async def reader(i: int) -> None:
        client = RawHTTP(parts.hostname, parts.port)
        n = i
        await asyncio.sleep(think * i / readers)  # spread the start
        try:
            while not stop.is_set():
                path = paths[n % len(paths)]
                n += 1
                t0 = time.perf_counter()
                try:
                    ok = await client.get(path) == 200
                except (OSError, asyncio.IncompleteReadError, ValueError):
                    ok = False
                    await client.close()
                latency = time.perf_counter() - t0
                figures.latencies.append(latency)
                figures.sent_at.append(t0)
                figures.by_path.setdefault(path, []).append(latency)
                figures.requests += 1
                figures.errors += 0 if ok else 1
                if think:
                    await asyncio.sleep(think)
                else:
                    await asyncio.sleep(0)
        finally:
            await client.close()

    async def probe() -> None:
        """This process's own scheduling lag: how late a 10 ms sleep wakes up."""
        while not stop.is_set():
            t0 = time.perf_counter()
            await asyncio.sleep(0.010)
            figures.client_lag.append(time.perf_counter() - t0 - 0.010)

    start = time.perf_counter()
    tasks = [asyncio.create_task(reader(i)) for i in range(readers)]
    tasks.append(asyncio.create_task(probe()))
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


_FRAME = '{"type":"frame"'
_DECIMATION = re.compile(r'"decimation":(\d+)')


def frame_samples(text: str) -> tuple[int, int] | None:
    """(samples, decimation) of a ``frame`` message, None for another message.

    Counted in the text (commas of the ``t`` array) rather than by parsing the JSON: twenty
    clients parsing every frame would cost this process more CPU than the server spends
    sending them, on the same cores.
    """
    if not text.startswith(_FRAME):
        return None
    start = text.find('"t":[')
    if start < 0:
        msg = json.loads(text)
        return len(msg.get("t", ())), int(msg.get("decimation", 1))
    start += 5
    end = text.index("]", start)
    n = 0 if end == start else text.count(",", start, end) + 1
    m = _DECIMATION.search(text, 0, start)
    return n, int(m[1]) if m else 1


async def ws_follow(url: str, figures: StreamFigures) -> None:
    """Receive a session's stream until the server closes it."""
    try:
        async with websockets.connect(url, max_size=None, open_timeout=10) as ws:
            async for text in ws:
                figures.messages += 1
                frame = frame_samples(text)
                if frame is not None:
                    figures.frames += 1
                    figures.samples += frame[0]
                    figures.represented += frame[0] * frame[1]
                elif '"type":"result"' in text and json.loads(text).get("final"):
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


async def run_loaded(base: str, pid: int, requests: list[dict], ws_clients: int, readers: int,
                     paths: list[str], think: float, timeout: float):
    ws_base = base.replace("http://", "ws://")
    stream = StreamFigures()
    stop = asyncio.Event()
    cpu0 = cpu_seconds(pid)
    load = asyncio.create_task(rest_load(base, readers, stop, paths, think))
    await asyncio.sleep(0.5)  # the REST load is running before the sessions start
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
        ids = []
        stream.created_at = time.perf_counter()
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
        if followers:
            await asyncio.wait(followers, timeout=5.0)
    stop.set()
    figures = await load
    figures.server_cpu = cpu_seconds(pid) - cpu0
    return figures, stream, sessions


def stalls(figures: LoadFigures, origin: float, threshold: float = 0.050) -> str:
    """When the slow requests were sent, relative to ``origin`` [s], grouped by 0.1 s."""
    slots: dict[float, int] = {}
    for t, latency in zip(figures.sent_at, figures.latencies, strict=True):
        if latency > threshold:
            slot = round(t - origin, 1)
            slots[slot] = slots.get(slot, 0) + 1
    if not slots:
        return "none"
    return ", ".join(f"{n} at {t:+.1f} s" for t, n in sorted(slots.items()))


def print_table(idle: LoadFigures, capacity: LoadFigures, loaded: LoadFigures,
                stream: StreamFigures, alone: list[float], together: list[dict], args) -> bool:
    def ratio(a: float, b: float) -> str:
        return f"{b / a:.2f}" if a and a == a and b == b else "-"

    def ms(figures: LoadFigures, q: float) -> str:
        return f"{figures.percentile(q) * 1e3:.1f}"

    offered = args.readers / args.think if args.think > 0 else float("inf")
    rows = [
        (f"REST requests/s ({args.readers} clients)", f"{idle.rps:.0f}", f"{loaded.rps:.0f}",
         ratio(idle.rps, loaded.rps)),
        ("REST p50 latency [ms]", ms(idle, 50), ms(loaded, 50),
         ratio(idle.percentile(50), loaded.percentile(50))),
        ("REST p99 latency [ms]", ms(idle, 99), ms(loaded, 99),
         ratio(idle.percentile(99), loaded.percentile(99))),
        ("REST errors", f"{idle.errors}", f"{loaded.errors}", ""),
        ("load generator's own p99 lag [ms]", f"{idle.percentile(99, lag=True) * 1e3:.1f}",
         f"{loaded.percentile(99, lag=True) * 1e3:.1f}", ""),
        ("server CPU [cores]", f"{idle.cpu_share:.2f}", f"{loaded.cpu_share:.2f}",
         ratio(idle.cpu_share, loaded.cpu_share)),
        ("WS frames/s (all clients)", "-", f"{stream.frames / stream.seconds:.0f}", ""),
        ("WS samples/s delivered", "-", f"{stream.samples / stream.seconds:.0f}", ""),
        ("WS device samples/s represented", "-", f"{stream.represented / stream.seconds:.0f}", ""),
        ("WS final results received", "-", f"{stream.results}/{args.ws}", ""),
    ]
    print()
    print(f"REST load: {args.readers} clients, each a request then {args.think} s of think "
          f"time (up to {offered:.0f} requests/s offered); capacity idle with no think time: "
          f"{capacity.rps:.0f} requests/s, p50 {ms(capacity, 50)} ms")
    print()
    print(f"{'':38s} {'idle':>10s} {'loaded':>10s} {'ratio':>8s}")
    for name, a, b, r in rows:
        print(f"{name:38s} {a:>10s} {b:>10s} {r:>8s}")
    for path in sorted(idle.by_path):
        name = "  p99 " + re.sub(r"^/api/sessions/[^/?]+$", "/api/sessions/{id}", path)
        print(f"{name:38s} {idle.percentile(99, path) * 1e3:10.1f} "
              f"{loaded.percentile(99, path) * 1e3:10.1f} "
              f"{ratio(idle.percentile(99, path), loaded.percentile(99, path)):>8s}")
    print()
    print(f"{'session':12s} {'alone [s]':>10s} {'together [s]':>13s} {'ratio':>8s}  status")
    worst = 0.0
    for t_alone, s in zip(alone, together, strict=True):
        t_loaded = _seconds(s.get("started_at"), s.get("finished_at"))
        worst = max(worst, t_loaded / t_alone)
        print(f"{s['name']:12s} {t_alone:10.2f} {t_loaded:13.2f} {t_loaded / t_alone:8.2f}  "
              f"{s['status']}")
    print()
    print("requests slower than 50 ms under load, by send time from the sessions' creation: "
          + stalls(loaded, stream.created_at))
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
    load1, _, _ = os.getloadavg()
    print(f"{os.cpu_count()} CPUs, load average {load1:.1f} at start "
          "(other processes on the same cores skew every figure)")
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
            cpu0 = cpu_seconds(proc.pid)
            idle = await timed_load(base, args.readers, args.duration, paths, args.think)
            idle.server_cpu = cpu_seconds(proc.pid) - cpu0
            capacity = await timed_load(base, args.readers, min(args.duration, 3.0), paths, 0.0)
            print(f"alone: {args.sessions} sessions one after the other (pace {args.pace})")
            alone = await run_sessions_alone(base, requests, args.timeout)
            print(f"loaded: {args.sessions} sessions at once, {args.ws} WebSocket clients, "
                  f"{args.readers} REST clients")
            loaded, stream, together = await run_loaded(
                base, proc.pid, requests, args.ws, args.readers, paths, args.think, args.timeout)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    ok = print_table(idle, capacity, loaded, stream, alone, together, args)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=4, help="simulated sessions at once")
    parser.add_argument("--ws", type=int, default=20, help="WebSocket clients")
    parser.add_argument("--readers", type=int, default=100, help="concurrent REST clients")
    parser.add_argument("--think", type=float, default=1.0,
                        help="pause of each REST client between two requests [s]")
    parser.add_argument("--duration", type=float, default=5.0, help="idle load duration [s]")
    parser.add_argument("--pace", choices=("realtime", "fast"), default="realtime")
    parser.add_argument("--frequencies", type=lambda s: [float(v) for v in s.split(",")],
                        default=[40.0], help="excitation frequencies [rad/s]")
    parser.add_argument("--periods", type=int, default=8, help="periods acquired per frequency")
    parser.add_argument("--timeout", type=float, default=90.0, help="longest wait per phase [s]")
    args = parser.parse_args(argv)
    if args.sessions < 1 or args.ws < 0 or args.readers < 1 or args.think < 0:
        parser.error("--sessions and --readers must be >= 1, --ws and --think >= 0")
    return asyncio.run(main_async(args))


if __name__ == "__main__":
    sys.exit(main())
