"""Running a campaign's cells on Dask distributed: the cluster, the futures, the cancellation.

:func:`connect` gives a :class:`distributed.Client`: to an existing scheduler when an address
is given (``tcp://host:8786``, e.g. ``dask scheduler`` / ``dask worker`` or dask-jobqueue),
else to a :class:`distributed.LocalCluster` of worker processes (one thread each: a cell is
CPU-bound Python and numba) sized to the machine's cores, without Dask's malloc trim setting
(:data:`WORKER_ENVIRON`). An unreachable scheduler raises
:class:`ClusterUnavailable` within ``timeout`` seconds.

:class:`CellRun` submits one function per cell (``Client.submit``, a key of its own per
run so that a resumed campaign never meets the futures of an earlier client) and hands each
outcome to a callback as it finishes (``as_completed``); :meth:`CellRun.cancel` cancels the
cells not yet finished (``Client.cancel``). A cell whose function raised, or whose worker
died more often than the scheduler allows (``KilledWorker``), is reported ``failed`` with
the error; a cell cancelled without being asked (the cluster lost) is reported ``lost``
(not run: it runs again on resume).

With ``on_start``, each worker tells the client when it starts a cell (``Worker.log_event``
on a topic of the run's own, ``Client.subscribe_topic``): the count of actual runs of each
cell, a run cut short by a lost client or worker included.

Each worker is warmed once (:meth:`distributed.Client.run` of a warm-up function): numba's
compiled loop is loaded from its on-disk cache (``cache=True``) before the first cell.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from collections.abc import Callable, Iterable, Mapping
from typing import Any

__all__ = ["connect", "probe", "disconnect", "CellRun", "ClusterUnavailable", "dashboard_link", "worker_count",
           "CONNECT_TIMEOUT"]

CONNECT_TIMEOUT = 10.0  # [s] to reach a scheduler

# The local cluster's workers keep glibc's own malloc tuning: Dask's default environment sets
# MALLOC_TRIM_THRESHOLD_=65536, which also pins the mmap threshold, so that every large numpy
# array of a cell is mapped and unmapped afresh (page faults): +6 to +8 % CPU per cell,
# measured (bench/campaign.py). One BLAS thread per worker is kept (Dask's default).
WORKER_ENVIRON = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


class ClusterUnavailable(RuntimeError):
    """The Dask scheduler cannot be reached (or a local cluster cannot start)."""


def connect(address: str | None = None, *, n_workers: int | None = None,
            timeout: float = CONNECT_TIMEOUT, warm: Callable[[], Any] | None = None):
    """A Dask client: to the scheduler at ``address``, or to a new local cluster.

    Parameters
    ----------
    address : str, optional
        Scheduler address (``tcp://host:8786``); None starts a ``LocalCluster`` of
        ``n_workers`` processes (default: the machine's cores), one thread each.
    timeout : float
        Seconds to reach the scheduler [s].
    warm : callable, optional
        Run once on every worker (``Client.run``) before the first cell.

    Raises
    ------
    ClusterUnavailable
        The scheduler did not answer within ``timeout``, or the local cluster did not start.
    """
    import dask
    from distributed import Client, LocalCluster

    try:
        if address:
            _reach(address, timeout)  # before a Client: a failed one lingers, then complains
            client = Client(address, timeout=timeout, set_as_default=False)
        else:
            with dask.config.set(WORKER_ENVIRON):
                cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1,
                                       threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=40)
            client = Client(cluster, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:  # ValueError: not an address
        where = f"the Dask scheduler at {address}" if address else "a local Dask cluster"
        raise ClusterUnavailable(f"cannot reach {where}: {exc}") from None
    if warm is not None:
        try:
            client.wait_for_workers(1, timeout=timeout)
            client.run(warm)
        except (OSError, TimeoutError) as exc:
            client.close()
            raise ClusterUnavailable(f"the Dask cluster has no worker ready: {exc}") from None
    return client


def _reach(address: str, timeout: float) -> None:
    """Open and close one connection to ``address``; OSError/TimeoutError/ValueError if not."""
    import asyncio

    from distributed.comm import connect as open_comm

    async def attempt() -> None:
        comm = await open_comm(address, timeout=timeout)
        await comm.close()

    asyncio.run(attempt())


def probe(address: str, *, timeout: float = CONNECT_TIMEOUT) -> int:
    """Reach the scheduler at ``address`` and leave it; the number of workers it has now.

    Raises
    ------
    ClusterUnavailable
        Not an address, or the scheduler did not answer within ``timeout`` seconds.
    """
    client = connect(address, timeout=timeout)
    try:
        return worker_count(client)
    finally:
        client.close()


def disconnect(client) -> None:
    """Close ``client``, and the local cluster it started (an external one keeps running)."""
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def dashboard_link(client) -> str | None:
    """The scheduler's dashboard URL, when it serves one (bokeh installed there)."""
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # a lost scheduler: no link
        return None
    return client.dashboard_link if "dashboard" in services else None


def worker_count(client) -> int:
    """Workers the scheduler knows now."""
    return len(client.scheduler_info().get("workers", {}))


STARTED_TOPIC = "tweezers-cell-started"  # prefix of the event topics of the cells' starts


def _run_reporting(function: Callable[[Any], dict], topic: str | None, index: int,
                   payload: Any) -> dict:
    """Run ``function(payload)`` in a worker, first telling the client (``topic``) it starts."""
    if topic is not None:
        from distributed import get_worker

        try:
            worker = get_worker()
        except ValueError:  # not in a worker (a synchronous scheduler): nobody to tell
            worker = None
        if worker is not None:
            worker.log_event(topic, {"index": int(index)})
    return function(payload)


def _started_handler(on_start: Callable[[int], None]) -> Callable[[tuple], None]:
    def handler(event: tuple) -> None:  # (timestamp, msg), on the client's event loop
        try:
            on_start(int(event[1]["index"]))
        except Exception:  # a failing callback must not break the client's loop
            logging.getLogger(__name__).exception("recording a cell's start failed")

    return handler


class CellRun:
    """The cells of one campaign run on a Dask client, outcomes reported as they finish.

    Parameters
    ----------
    client : distributed.Client
    function : callable
        A pure function of one payload returning plain data (a dict), importable on the
        workers.
    payloads : mapping of int to object
        The cells to run, by index.
    name : str
        Prefix of the tasks' keys (a campaign id).
    on_start : callable, optional
        ``on_start(index)`` each time a worker starts a cell (a Dask event the worker logs
        before running the function, on a topic of this run's own, received by the client on
        its event loop): how many times a cell actually ran, lost runs included.
    """

    def __init__(self, client, function: Callable[[Any], dict], payloads: Mapping[int, Any],
                 name: str, on_start: Callable[[int], None] | None = None):
        self.client = client
        token = uuid.uuid4().hex[:8]
        self._cancelled = threading.Event()
        self._topic = None
        if on_start is not None:  # subscribed before the first submission (same stream)
            self._topic = f"{STARTED_TOPIC}-{name}-{token}"
            client.subscribe_topic(self._topic, _started_handler(on_start))
        self._futures = {
            client.submit(_run_reporting, function, self._topic, index, payload,
                          key=f"{name}-{index}-{token}", pure=False, retries=0): index
            for index, payload in payloads.items()
        }

    def __len__(self) -> int:
        return len(self._futures)

    def outcomes(self) -> Iterable[tuple[int, dict]]:
        """``(index, outcome)`` as cells finish; ``outcome["status"]`` is that of the cell.

        A function's own dict is passed through; a raised error or a killed worker gives
        ``{"status": "failed", "error": ...}``; a cell cancelled by :meth:`cancel` is not
        reported; one cancelled otherwise (the scheduler lost) gives ``{"status": "lost"}``.
        """
        from distributed import as_completed

        try:
            for future in as_completed(list(self._futures), loop=self.client.loop):
                index = self._futures[future]
                if future.status == "finished":
                    try:
                        yield index, future.result()
                    except Exception as exc:  # the result could not be fetched: cluster lost
                        yield index, {"status": "lost",
                                      "error": f"{type(exc).__name__}: {exc}"}
                elif future.status == "error":
                    exc = future.exception()
                    yield index, {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                                  "result": None}
                elif not self._cancelled.is_set():
                    yield index, {"status": "lost", "error": "the Dask cluster dropped the cell"}
                future.release()
        finally:
            if self._topic is not None and self.client.status == "running":
                self.client.unsubscribe_topic(self._topic)

    def cancel(self) -> None:
        """Cancel every cell not finished yet (running ones finish in their worker)."""
        self._cancelled.set()
        pending = [f for f in self._futures if not f.done()]
        if pending:
            self.client.cancel(pending)
