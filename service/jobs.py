"""Jobs: any solve kind, accepted durably, run in the background, cancellable.

:class:`JobManager` keeps the live part of each unfinished job in memory (its asyncio task,
latest progress) and everything else in the :class:`~service.store.JobStore`. At most
``concurrency`` jobs hand their solves to the batch lane at a time, so synchronous requests
are not queued behind a backlog of jobs. A running job has a wall-time limit (→ ``timed_out``);
cancelling its task cancels its solves (see :class:`service.workers.SolverPool`).

On start, jobs the store has as ``queued`` are queued again; ``running`` ones (the service
died under them) are marked ``failed`` — or queued again with ``requeue_interrupted``. A
graceful shutdown puts the jobs it interrupts back to ``queued``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import time
import uuid
from dataclasses import dataclass, field

from models.limits import LimitExceeded
from ocp.errors import DomainError

from . import store as st
from .dispatch import Lanes, dispatch
from .endpoints import Endpoint
from .logs import current_job
from .problems import ServiceUnavailable
from .requests import InvalidRequest
from .schemas import JobError, JobProgress, JobStatus
from .workers import RemoteError, WorkerLost

log = logging.getLogger("densitrack")
#: a solver's own time limit inside a job: past the job's wall limit, as a backstop only
SOLVER_BACKSTOP = 5.0


class JobsFull(ServiceUnavailable):
    pass


class KeyConflict(Exception):
    """An Idempotency-Key reused with a different request."""


@dataclass
class _Live:
    task: asyncio.Task | None = None
    started: float | None = None
    progress: dict | None = None
    timed_out: bool = False
    #: the solve is over and its end is being stored: nothing left to cancel
    finishing: bool = False
    #: per part of the request, the share of its work done (as far as its solver can tell)
    shares: list[float] = field(default_factory=list)
    #: the store's write of the start
    recorded: asyncio.Future | None = None
    shutting_down: bool = False
    done: asyncio.Event = field(default_factory=asyncio.Event)


def _hash(kind: str, request: bytes, time_limit: float) -> str:
    return hashlib.sha256(json.dumps([kind, time_limit]).encode() + b"\0" + request).hexdigest()


def _error(exc: BaseException) -> dict:
    """The problem details a job's failure is reported with."""
    if isinstance(exc, InvalidRequest):  # a stored request that no longer validates (limits lowered)
        return {
            "type": "urn:densitrack:problem:validation-error",
            "title": "Invalid request",
            "status": 422,
            "detail": "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors[:5]),
        }
    if isinstance(exc, DomainError):
        return {"type": "urn:densitrack:problem:no-solution", "title": exc.title, "status": 422, "detail": exc.detail}
    if isinstance(exc, LimitExceeded):
        return {
            "type": "urn:densitrack:problem:limit-exceeded",
            "title": "Request over a server limit",
            "status": 413,
            "detail": str(exc),
        }
    if isinstance(exc, WorkerLost):
        return {
            "type": "urn:densitrack:problem:worker-lost",
            "title": "Solver worker lost",
            "status": 503,
            "detail": str(exc),
        }
    incident = uuid.uuid4().hex
    log.error(
        "unexpected error %s in job %s: %s%s",
        incident,
        current_job.get(),
        exc,
        f"\nin the worker:\n{exc.remote_traceback}" if isinstance(exc, RemoteError) else "",
        exc_info=exc,
    )
    return {
        "type": "urn:densitrack:problem:internal",
        "title": "Internal Server Error",
        "status": 500,
        "detail": f"an unexpected error occurred; quote incident {incident} when reporting it",
        "id": incident,
    }


class JobManager:
    def __init__(
        self, store: st.JobStore, lanes: Lanes, settings, concurrency: int, endpoints: dict[str, Endpoint]
    ) -> None:
        self.store, self.lanes, self.settings, self.endpoints = store, lanes, settings, endpoints
        self._gate = asyncio.Semaphore(concurrency)
        self._live: dict[str, _Live] = {}
        self._background: set[asyncio.Task] = set()
        self._purger: asyncio.Task | None = None
        #: observers called with (kind, final state, seconds running) for metrics
        self.observers: list = []

    # -- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        await self.store.open()
        await self.store.purge_expired()
        for rec in await self.store.unfinished():
            if rec.state == st.RUNNING and not self.settings.requeue_interrupted:
                await self.store.finish(
                    rec.id,
                    st.FAILED,
                    self.settings.job_retention,
                    error={
                        "type": "urn:densitrack:problem:interrupted",
                        "title": "Interrupted",
                        "status": 503,
                        "detail": "the service stopped while the job was running; submit it again",
                    },
                )
                log.warning("job %s was running when the service stopped: marked failed", rec.id)
                continue
            if rec.state == st.RUNNING:
                await self.store.requeue(rec.id)
            # the stored request is validated again in the worker when the job runs
            raw = await self.store.request(rec.id)
            assert raw is not None  # an unfinished job's request is kept until it ends
            self._launch(rec.id, rec.kind, raw, rec.time_limit, f"job {rec.id} queued again after a restart")
        self._purger = asyncio.create_task(self._purge_periodically())

    async def close(self) -> None:
        if self._purger is not None:
            self._purger.cancel()
        for live in self._live.values():
            live.shutting_down = True
            if live.task is not None and not live.finishing:
                live.task.cancel()
        tasks = [live.task for live in self._live.values() if live.task is not None]
        await asyncio.gather(*tasks, return_exceptions=True)
        await asyncio.gather(*self._background, return_exceptions=True)
        await self.store.close()

    async def _purge_periodically(self) -> None:
        while True:
            await asyncio.sleep(min(60.0, self.settings.job_retention))
            try:
                n = await self.store.purge_expired()
                if n:
                    log.info("purged %d expired jobs", n)
            except Exception:
                log.exception("could not purge expired jobs")

    # -- submission ------------------------------------------------------------------------
    async def submit(
        self, kind: str, request: bytes, time_limit: float | None, idempotency_key: str | None
    ) -> tuple[st.JobRecord, bool]:
        """The job (new, or the one ``idempotency_key`` names) and whether it is new;
        ``request``: the validated request as normalised JSON."""
        limit = min(time_limit or self.settings.job_time_limit, self.settings.job_time_limit)
        digest = _hash(kind, request, limit)
        if idempotency_key is not None:
            existing = await self.store.by_key(idempotency_key)
            if existing is not None:
                return self._same(existing, digest), False
        if len(self._live) >= self.settings.max_queued_jobs:
            raise JobsFull(
                f"{len(self._live)} jobs are queued or running (limit max_queued_jobs = "
                f"{self.settings.max_queued_jobs}); retry later",
                retry_after=5,
            )
        job_id = uuid.uuid4().hex
        try:
            rec = await self.store.insert(job_id, kind, request, limit, idempotency_key, digest)
        except st.DuplicateKey:  # a concurrent request with the same key won
            assert idempotency_key is not None
            other = await self.store.by_key(idempotency_key)
            assert other is not None
            return self._same(other, digest), False
        self._launch(job_id, kind, request, limit, f"job {job_id} accepted ({kind})")
        return rec, True

    @staticmethod
    def _same(rec: st.JobRecord, digest: str) -> st.JobRecord:
        if rec.request_hash != digest:
            raise KeyConflict(f"the Idempotency-Key already names job {rec.id}, submitted with a different request")
        return rec

    def _launch(self, job_id: str, kind: str, request: bytes, time_limit: float, message: str) -> None:
        live = _Live()
        self._live[job_id] = live
        token = current_job.set(job_id)  # the task copies the context: its log lines carry the job id
        try:
            live.task = asyncio.create_task(self._run(job_id, kind, request, time_limit, live))
            log.info(message)
        finally:
            current_job.reset(token)

    # -- running ---------------------------------------------------------------------------
    async def _run(self, job_id: str, kind: str, request: bytes, time_limit: float, live: _Live) -> None:
        loop = asyncio.get_running_loop()
        timer: asyncio.TimerHandle | None = None

        def on_start() -> None:
            nonlocal timer
            if live.started is None:
                live.started = time.time()
                live.recorded = asyncio.ensure_future(self.store.started(job_id, live.started))
                timer = loop.call_later(time_limit, self._time_out, live)

        def on_progress(part: int, parts: int, data: dict | None) -> None:
            if len(live.shares) != parts:
                live.shares = [0.0] * parts
            if data is None:  # the part has finished
                live.shares[part] = 1.0
            else:
                bound, iteration = data.get("bound"), data.get("iteration")
                if bound and iteration is not None:  # iterations of the bound: a lower bound on the share done
                    live.shares[part] = max(live.shares[part], min(1.0, iteration / bound))
                live.progress = {
                    "iteration": iteration,
                    "residual": data.get("residual"),
                    "objective": data.get("objective", data.get("squared_distance")),
                    "part": part if endpoint is not None and endpoint.split is not None else None,
                }
            live.progress = {**(live.progress or {}), "fraction": sum(live.shares) / parts, "parts": parts}

        endpoint = self.endpoints.get(kind)
        state, result, error = st.FAILED, None, None
        try:
            if endpoint is None:  # stored by a version of the service that had this kind
                raise DomainError(f"this service has no solve kind {kind!r}; submit the job again")
            async with self._gate:
                result = await dispatch(
                    endpoint,
                    request,
                    self.lanes,
                    time_limit + SOLVER_BACKSTOP,
                    self.settings.limits,
                    on_progress,
                    on_start,
                    bounded=False,
                    store=self.store,
                )
            state = st.SUCCEEDED
        except asyncio.CancelledError:
            state = st.TIMED_OUT if live.timed_out else st.CANCELLED
            if state == st.TIMED_OUT:
                error = {
                    "type": "urn:densitrack:problem:timed-out",
                    "title": "Timed out",
                    "status": 504,
                    "detail": f"the job ran past its wall-time limit of {time_limit:g} s and was stopped",
                }
        except Exception as exc:
            error = _error(exc)
        finally:
            if timer is not None:
                timer.cancel()
        # from here a cancel has nothing left to stop: the bookkeeping runs to its end (a cancel
        # arriving now used to interrupt the store's write, leaving the job running forever and
        # its DELETE waiting)
        live.finishing = True
        try:
            await asyncio.shield(self._settle(job_id, kind, live, state, result, error))
        finally:
            self._live.pop(job_id, None)
            live.done.set()

    async def _settle(self, job_id: str, kind: str, live: _Live, state: str, result, error) -> None:
        """Store how the job ended (or queue it again after a shutdown), then tell the observers."""
        if live.recorded is not None:  # the start is stored before the end, however quick the solve
            await asyncio.gather(live.recorded, return_exceptions=True)
        if live.shutting_down and state == st.CANCELLED:
            await self.store.requeue(job_id)  # not the job's fault: run it after the restart
            log.info("job %s interrupted by the shutdown; queued again", job_id)
            return
        await self.store.finish(
            job_id, state, self.settings.job_retention, result=result, error=error, progress=self._progress(live)
        )
        log.info("job %s %s", job_id, state)
        for observe in self.observers:
            observe(kind, state, 0.0 if live.started is None else time.time() - live.started)

    def _time_out(self, live: _Live) -> None:
        if live.finishing:
            return
        live.timed_out = True
        if live.task is not None:
            live.task.cancel()

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    @staticmethod
    def _progress(live: _Live) -> dict | None:
        if live.started is None:
            return None
        return {**(live.progress or {}), "elapsed": time.time() - live.started}

    # -- queries ---------------------------------------------------------------------------
    def status(self, rec: st.JobRecord) -> JobStatus:
        """The stored record, with the live state and progress of a job still running."""
        live = self._live.get(rec.id)
        state, started, progress = rec.state, rec.started, rec.progress
        if live is not None:
            if live.started is not None:
                state, started = st.RUNNING, live.started
            progress = self._progress(live)
        return JobStatus(
            id=rec.id,
            kind=rec.kind,
            state=state,
            created=rec.created,
            started=started,
            finished=rec.finished,
            time_limit=rec.time_limit,
            progress=None if progress is None else JobProgress(**progress),
            error=None if rec.error is None else JobError(**rec.error),
        )

    async def get(self, job_id: str) -> st.JobRecord | None:
        return await self.store.get(job_id)

    async def wait(self, job_id: str, timeout: float) -> None:
        live = self._live.get(job_id)
        if live is not None and timeout > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(live.done.wait()), timeout)

    async def cancel(self, job_id: str) -> bool:
        """Cancel an unfinished job; False if it has already finished."""
        live = self._live.get(job_id)
        if live is None or live.task is None:
            return False
        if live.finishing:  # it ended on its own just now: wait for its end to be stored
            await asyncio.shield(live.done.wait())
            return False
        live.task.cancel()
        await asyncio.shield(live.done.wait())
        return True

    def counts(self) -> dict[str, int]:
        running = sum(1 for live in self._live.values() if live.started is not None)
        return {st.QUEUED: len(self._live) - running, st.RUNNING: running}
