"""The batch lane on Ray (``DENSITRACK_EXECUTOR=ray``, extra ``densitrack[ray]``).

Every batch solve — a synchronous one, a job, each horizon of an identify request — becomes
a Ray task reserving ``task_cpus`` CPUs, so Ray's scheduler spreads them over the cluster's
nodes. The service joins the cluster at ``address`` (``ray://head:10001``, ``auto``), or
starts a local Ray instance with ``local_cpus`` CPUs when none is given. Every node needs
densitrack installed (the same image): tasks import ``service``, ``ocp`` and ``models``.

Progress: the task sends its solver's reports to a small actor the executor polls.
Cancellation is Ray's forced cancel (the worker process running the task is killed; Ray
starts another). A task "starts" when it is submitted (Ray does not say when it is placed).
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import logging
import os
import time
from collections.abc import Callable
from typing import Any

from service.runtime.launch import BLAS_ENV
from service.runtime.pool import QueueFull, RemoteError, WorkerLost, _is_expected

log = logging.getLogger("densitrack")
POLL_SECONDS = 0.25
#: tries to join a cluster at a ray:// address in one start (a call waits for them all)
CONNECT_ATTEMPTS = 3
#: the first and the longest pause between two starts of the background join
JOIN_PAUSE, MAX_JOIN_PAUSE = 5.0, 60.0


def _reason(exc: BaseException) -> str:
    """An exception's last non-empty line (a Ray Client error carries the head's traceback)."""
    return next((line.strip() for line in reversed(str(exc).splitlines()) if line.strip()), type(exc).__name__)


def _run_task(fn, args, key, board):
    """Runs in a Ray worker: the call, with progress relayed to ``board``."""
    import traceback

    from service import progress
    from service.runtime.calls import run_checked

    progress.sink = None if board is None else (lambda data: board.report.remote(key, data))
    progress.last_sent = 0.0
    started = time.time()
    try:
        return "ok", run_checked(fn, args), os.getpid(), started, time.time()
    except Exception as exc:
        return "error", (exc, traceback.format_exc()), os.getpid(), started, time.time()
    finally:
        progress.sink = None


class _Board:
    """A Ray actor holding the latest progress report of each running task."""

    def __init__(self) -> None:
        self.latest: dict[str, dict] = {}

    def report(self, key: str, data: dict) -> None:
        self.latest[key] = data

    def take(self, keys: list[str]) -> dict[str, dict]:
        return {k: self.latest.pop(k) for k in keys if k in self.latest}


class RayExecutor:
    def __init__(
        self, address: str | None, task_cpus: float, local_cpus: int, *, blas_threads: int = 1, max_pending: int = 0
    ) -> None:
        self.address, self.task_cpus, self.local_cpus = address, task_cpus, local_cpus
        self.blas_threads, self.max_pending = blas_threads, max_pending
        self.workers = local_cpus
        self.restarts = 0
        self.observers: list[Callable[[str, float, str], None]] = []
        #: (label, pid, start, end) of the latest tasks, newest last
        self.recent: collections.deque = collections.deque(maxlen=256)
        self._ray: Any = None
        self._remote: Any = None
        self._board: Any = None
        self._inflight: dict[str, Callable[[dict], None] | None] = {}
        #: estimated seconds of each call in flight (for :meth:`backlog`)
        self._costs: dict[str, float] = {}
        self._keys = itertools.count()
        self._poller: asyncio.Task | None = None
        self._starting: asyncio.Future | None = None
        self._joining: asyncio.Task | None = None
        #: background joins that failed, and the last one's reason (for /readyz's warming)
        self.failed_joins = 0
        self.last_join_failure: str | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def _init(self) -> None:
        import ray

        env = {name: str(self.blas_threads) for name in BLAS_ENV}
        kwargs: dict[str, Any] = {
            "runtime_env": {"env_vars": env},
            "log_to_driver": False,
            "include_dashboard": False,
            "ignore_reinit_error": True,
            "configure_logging": False,
        }
        if self.address:
            for attempt in range(CONNECT_ATTEMPTS):
                try:
                    ray.init(address=self.address, **kwargs)
                    break
                except ConnectionError as exc:  # Ray Client's per-client server failed to start
                    # (seen in CI at a replica's first connection to a head started seconds before;
                    # the second attempt joined); the next attempt gets a fresh one, as a restart would
                    if attempt == CONNECT_ATTEMPTS - 1:
                        raise
                    log.warning("joining the Ray cluster at %s failed (%s); trying again", self.address, _reason(exc))
                    time.sleep(2.0 * (attempt + 1))
        else:
            ray.init(num_cpus=self.local_cpus, **kwargs)
        self._ray = ray
        self._remote = ray.remote(num_cpus=self.task_cpus, max_retries=0)(_run_task)
        self._board = ray.remote(num_cpus=0)(_Board).remote()
        self.workers = max(1, int(ray.cluster_resources().get("CPU", self.local_cpus) // self.task_cpus))

    async def start(self) -> None:
        if self._starting is None:
            self._starting = asyncio.get_running_loop().create_future()
            try:
                await asyncio.to_thread(self._init)
            except BaseException as exc:
                self._starting.set_exception(exc)
                self._starting = None
                raise
            self._poller = asyncio.create_task(self._poll())
            self._starting.set_result(None)
            log.info("batch lane on Ray: %d task slots of %g CPU", self.workers, self.task_cpus)
        await asyncio.shield(self._starting)

    def begin(self) -> None:
        """Join (or start) Ray in the background; calls wait for it."""
        if self._starting is None and self._joining is None:
            self._joining = asyncio.create_task(self._join())

    async def _join(self) -> None:
        """Start until it succeeds, pausing longer after each failure: a replica whose first joins
        failed (Ray Client's per-client server can fail to start while another client connects)
        joins later by itself, rather than at its next batch call."""
        pause = JOIN_PAUSE
        try:
            while not self.started:
                try:
                    await self.start()
                except Exception as exc:
                    self.failed_joins += 1
                    self.last_join_failure = _reason(exc)
                    log.error("could not join Ray (%s); trying again in %.0f s", self.last_join_failure, pause)
                    await asyncio.sleep(pause)
                    pause = min(2 * pause, MAX_JOIN_PAUSE)
        finally:
            self._joining = None

    @property
    def warming(self) -> str | None:
        if self.started:
            return None
        if self.failed_joins:
            return f"batch: joining Ray; {self.failed_joins} joins failed, the last: {self.last_join_failure}"
        return "batch: joining Ray"

    async def close(self) -> None:
        if self._joining is not None:
            self._joining.cancel()
            self._joining = None
        if self._poller is not None:
            self._poller.cancel()
        if self._ray is not None:
            await asyncio.to_thread(self._ray.shutdown)
        self._ray, self._starting = None, None

    @property
    def started(self) -> bool:
        return self._starting is not None and self._starting.done()

    @property
    def alive(self) -> int:
        if self._ray is None or not self._ray.is_initialized():
            return 0
        return int(self._ray.available_resources().get("CPU", 0) // self.task_cpus) + self.busy

    @property
    def busy(self) -> int:
        return len(self._inflight)

    def queue_depth(self) -> int:
        return max(0, len(self._inflight) - self.workers)

    async def _poll(self) -> None:
        while True:
            await asyncio.sleep(POLL_SECONDS)
            watched = [k for k, cb in self._inflight.items() if cb is not None]
            if not watched:
                continue
            try:
                reports = await self._board.take.remote(watched)
            except Exception:
                log.exception("could not read progress from Ray")
                continue
            for key, data in reports.items():
                callback = self._inflight.get(key)
                if callback is not None:
                    callback(data)

    # -- calls -----------------------------------------------------------------------------
    def idle(self) -> int:
        """Task slots free now, as far as this service's own calls tell."""
        return max(0, self.workers - len(self._inflight))

    def backlog(self) -> float:
        """Estimated seconds until a slot is free: Ray's own queue is not visible here, so the
        estimated work in flight over the slots."""
        return sum(self._costs.values()) / max(self.workers, 1)

    async def run(
        self,
        fn: Callable[..., Any],
        *args: Any,
        on_progress=None,
        on_start=None,
        bounded=True,
        label: Any = None,
        cost: float = 0.0,
    ) -> Any:
        await self.start()
        if bounded and self.max_pending and self.queue_depth() >= self.max_pending:
            raise QueueFull(
                f"{self.queue_depth()} solves are waiting for a Ray task slot (limit {self.max_pending}); retry later"
            )
        key = str(next(self._keys))
        ref = self._remote.remote(fn, args, key, self._board if on_progress is not None else None)
        self._inflight[key] = on_progress
        self._costs[key] = cost
        if on_start is not None:
            on_start()
        t0, outcome, value = time.perf_counter(), "error", None
        name = None
        try:
            status, value, pid, started, ended = await ref
            name = label(value) if callable(label) else label
            self.recent.append((name or getattr(fn, "__name__", "call"), pid, started, ended))
            if status == "error":
                exc, tb = value
                raise exc if _is_expected(exc) else RemoteError(exc, tb)
            outcome = "ok"
            return value
        except asyncio.CancelledError:
            outcome = "cancelled"
            self._ray.cancel(ref, force=True)
            raise
        except self._ray.exceptions.RayError as exc:
            outcome = "lost"
            raise WorkerLost(f"the Ray task failed: {type(exc).__name__}: {exc}") from None
        finally:
            self._inflight.pop(key, None)
            self._costs.pop(key, None)
            if name is None and not callable(label):
                name = label
            for observe in self.observers:
                observe(str(name or getattr(fn, "__name__", "call")), time.perf_counter() - t0, outcome)
