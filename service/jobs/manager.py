"""Jobs: any solve kind, accepted durably, run in the background by whichever service
process claims it, cancellable from any of them.

Every process sharing a :class:`~service.jobs.store.JobStore` is a *runner* (the store's docstring
has the protocol). :class:`JobManager` inserts a submitted job as queued, then claims queued
jobs (its own or any other process's) while it has a free slot: at most ``concurrency`` jobs
at a time hand their solves to the batch lane, so synchronous requests are not queued behind
a backlog of jobs, and a busy process leaves the queue to idle ones. It keeps the live part
of the jobs it runs in memory (the asyncio task, the latest progress), renews their leases,
writes their progress to the store at a bounded rate and looks for cancel requests, every
:data:`TICK` seconds. A running job has a wall-time limit (→ ``timed_out``); cancelling its
task cancels its solves (see :class:`service.runtime.pool.SolverPool`).

A job whose process died is found by the others (or by the same service restarted) once its
lease has run out — at once if that process was on this host and is gone — and is marked
``failed`` (``interrupted``), or queued again with ``requeue_interrupted``. A graceful shutdown
puts the jobs it interrupts back to ``queued``. Status, results, events and listing read the
store, so any process answers them for any job.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import os
import socket
import time
import uuid
from dataclasses import dataclass, field

from models.limits import LimitExceeded
from ocp.errors import DomainError
from service.endpoints import Endpoint
from service.errors import InvalidRequest, ServiceUnavailable
from service.jobs import store as st
from service.jobs.schemas import JobError, JobProgress, JobStatus
from service.logs import current_job, current_request
from service.runtime.dispatch import Lanes, dispatch
from service.runtime.pool import RemoteError, WorkerLost

log = logging.getLogger("densitrack")
#: a solver's own time limit inside a job: past the job's wall limit, as a backstop only
SOLVER_BACKSTOP = 5.0
#: seconds between a runner's renewals of its leases (and looks at cancel requests)
TICK = 0.25
#: seconds between two writes of a running job's progress to the store
PROGRESS_INTERVAL = 0.5
#: seconds between looks at the queue when nothing woke the runner (jobs another process queued)
CLAIM_POLL = 0.5
#: seconds between looks at a job another process runs, while waiting for it
WAIT_POLL = 0.1
#: seconds between looks for orphaned jobs (and refreshes of the job counts)
MAINTAIN_INTERVAL = 1.0


class JobsFull(ServiceUnavailable):
    pass


class KeyConflict(Exception):
    """An Idempotency-Key reused with a different request."""


@dataclass
class _Live:
    kind: str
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
    #: the store no longer has the job as ours (our lease ran out and another process took it)
    lost: bool = False
    #: the progress last written to the store, and when (monotonic)
    written: dict | None = None
    progress_written: float = 0.0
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process now: alive, but not ours (the lease decides)
        return True
    return True


class JobManager:
    def __init__(
        self, store: st.JobStore, lanes: Lanes, settings, concurrency: int, endpoints: dict[str, Endpoint]
    ) -> None:
        self.store, self.lanes, self.settings, self.endpoints = store, lanes, settings, endpoints
        #: this process among the store's runners (recorded on each job it claims)
        self.runner = st.runner_name()
        self._slots = asyncio.Semaphore(concurrency)
        self._wake = asyncio.Event()
        self._live: dict[str, _Live] = {}
        self._loops: list[asyncio.Task] = []
        self._background: set[asyncio.Task] = set()
        self._counts = {st.QUEUED: 0, st.RUNNING: 0}
        #: jobs this process accepted since the last count
        self._accepted = 0
        self._last_purge = 0.0
        self._complaints: dict[str, float] = {}
        #: observers called with (kind, final state, seconds running) for metrics
        self.observers: list = []

    # -- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        await self.store.open()
        with contextlib.suppress(st.StoreUnavailable):  # a store still down: the loops retry
            await self._maintain()
        self._loops = [
            asyncio.create_task(self._loop("claim", self._claim, 0.0)),
            asyncio.create_task(self._loop("renew", self._renew, TICK)),
            asyncio.create_task(self._loop("maintain", self._maintain, MAINTAIN_INTERVAL)),
        ]

    async def close(self) -> None:
        for loop in self._loops:
            loop.cancel()
        await asyncio.gather(*self._loops, return_exceptions=True)
        for live in self._live.values():
            live.shutting_down = True
            if live.task is not None and not live.finishing:
                live.task.cancel()
        tasks = [live.task for live in self._live.values() if live.task is not None]
        await asyncio.gather(*tasks, return_exceptions=True)
        await asyncio.gather(*self._background, return_exceptions=True)
        await self.store.close()

    async def _loop(self, name: str, step, interval: float) -> None:
        """``step`` every ``interval`` seconds, surviving a store out of reach (said once a minute)."""
        while True:
            try:
                await step()
            except st.StoreUnavailable as exc:
                self._complain(name, str(exc))
                await asyncio.sleep(max(interval, 1.0))
            except Exception:
                log.exception("job %s loop failed; going on", name)
                await asyncio.sleep(max(interval, 1.0))
            if interval:
                await asyncio.sleep(interval)

    def _complain(self, what: str, message: str) -> None:
        now = time.monotonic()
        if now - self._complaints.get(what, -1e9) >= 60.0:
            self._complaints[what] = now
            log.warning("%s (job %s loop; retrying)", message, what)

    async def _claim(self) -> None:
        """Wait for a free slot, then take the oldest queued job; with none, wait to be woken."""
        await self._slots.acquire()
        launched = False
        try:
            self._wake.clear()
            rec = await self.store.claim(self.runner, time.time() + self.settings.job_lease)
            if rec is not None:
                # the request is validated again in the worker when the job runs
                raw = await self.store.request(rec.id)
                assert raw is not None  # an unfinished job's request is kept until it ends
                self._launch(rec, raw)
                launched = True
        finally:
            if not launched:
                self._slots.release()
        if rec is None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), CLAIM_POLL)

    async def _renew(self) -> None:
        """Renew the leases of the jobs this process runs, write their progress, carry out the
        cancels asked for through other processes, and stop those the store no longer has as ours."""
        if not self._live:
            return
        ids = list(self._live)
        progress = {}
        now = time.monotonic()
        for job_id in ids:
            running = self._live[job_id]
            current = self._progress(running)
            if (
                current is not None
                and current != running.written
                and now - running.progress_written >= PROGRESS_INTERVAL
            ):
                progress[job_id], running.written, running.progress_written = current, current, now
        held = await self.store.renew(self.runner, time.time() + self.settings.job_lease, ids, progress)
        for job_id in ids:
            live = self._live.get(job_id)
            if live is None or live.finishing or live.task is None:
                continue
            if job_id not in held:
                log.warning("job %s is no longer held by this process (its lease ran out): stopping it", job_id)
                live.lost = True
                live.task.cancel()
            elif held[job_id]:
                log.info("job %s cancelled through another process", job_id)
                live.task.cancel()

    async def _maintain(self) -> None:
        """Orphans (ours if this process restarted, or another's that died), job counts, expiry."""
        host = socket.gethostname()
        for runner in await self.store.runners():
            name, _, pid = runner.rpartition(":")[0].rpartition(":")
            if name == host and runner != self.runner and pid.isdigit() and not _pid_alive(int(pid)):
                await self.store.expire(runner)  # a process of this host that is gone: no need to wait
        orphans = await self.store.recover(time.time(), self.settings.job_retention, self.settings.requeue_interrupted)
        for job_id, what in orphans.items():
            if what == st.FAILED:
                log.warning("job %s was running when its process stopped: marked failed", job_id)
            else:
                log.info("job %s of a process that stopped: %s", job_id, what)
        if orphans:
            self._wake.set()
        await self._count()
        if time.monotonic() - self._last_purge >= min(60.0, self.settings.job_retention):
            self._last_purge = time.monotonic()
            n = await self.store.purge_expired()
            if n:
                log.info("purged %d expired jobs", n)

    async def _count(self) -> None:
        accepted = self._accepted
        self._counts = await self.store.counts()
        self._accepted -= accepted  # those are in the count now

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
        # the store-wide count of the last look (at most MAINTAIN_INTERVAL old) and what this
        # process accepted since; counted afresh only near the limit (a query per submission
        # would cost every submission a round trip)
        unfinished = sum(self._counts.values()) + self._accepted
        if unfinished >= self.settings.max_queued_jobs:
            await self._count()
            unfinished = sum(self._counts.values()) + self._accepted
        if unfinished >= self.settings.max_queued_jobs:
            raise JobsFull(
                f"{unfinished} jobs are queued or running (limit max_queued_jobs = "
                f"{self.settings.max_queued_jobs}); retry later",
                retry_after=5,
            )
        job_id = uuid.uuid4().hex
        try:
            rec = await self.store.insert(
                job_id, kind, request, limit, idempotency_key, digest, request_id=current_request.get()
            )
        except st.DuplicateKey:  # a concurrent request with the same key won
            assert idempotency_key is not None
            other = await self.store.by_key(idempotency_key)
            assert other is not None
            return self._same(other, digest), False
        token = current_job.set(job_id)
        log.info("job %s accepted (%s)", job_id, kind)
        current_job.reset(token)
        self._accepted += 1
        self._wake.set()
        return rec, True

    @staticmethod
    def _same(rec: st.JobRecord, digest: str) -> st.JobRecord:
        if rec.request_hash != digest:
            raise KeyConflict(f"the Idempotency-Key already names job {rec.id}, submitted with a different request")
        return rec

    def _launch(self, rec: st.JobRecord, request: bytes) -> None:
        live = _Live(rec.kind)
        self._live[rec.id] = live
        # the task copies the context: its log lines carry the job's id and its submission's
        tokens = current_job.set(rec.id), current_request.set(rec.request_id)
        try:
            live.task = asyncio.create_task(self._run(rec.id, rec.kind, request, rec.time_limit, live))
            log.info("job %s claimed by %s (run %d)", rec.id, self.runner, rec.runs)
        finally:
            current_job.reset(tokens[0])
            current_request.reset(tokens[1])

    # -- running ---------------------------------------------------------------------------
    async def _run(self, job_id: str, kind: str, request: bytes, time_limit: float, live: _Live) -> None:
        loop = asyncio.get_running_loop()
        timer: asyncio.TimerHandle | None = None

        def on_start() -> None:
            nonlocal timer
            if live.started is None:
                live.started = time.time()
                live.recorded = asyncio.ensure_future(self.store.started(job_id, live.started, self.runner))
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
            self._slots.release()
            self._wake.set()
            live.done.set()

    async def _settle(self, job_id: str, kind: str, live: _Live, state: str, result, error) -> None:
        """Store how the job ended (or queue it again after a shutdown), then tell the observers.
        A store out of reach is tried again until the lease would have run out: after that the
        job is another process's to recover."""
        if live.recorded is not None:  # the start is stored before the end, however quick the solve
            await asyncio.gather(live.recorded, return_exceptions=True)
        if live.lost:
            log.warning("job %s: not stored as %s, another process holds it now", job_id, state)
            return
        deadline = time.monotonic() + self.settings.job_lease
        while True:
            try:
                if live.shutting_down and state == st.CANCELLED:
                    await self.store.requeue(job_id, self.runner)  # not the job's fault: run it after the restart
                    log.info("job %s interrupted by the shutdown; queued again", job_id)
                    return
                stored = await self.store.finish(
                    job_id,
                    state,
                    self.settings.job_retention,
                    runner=self.runner,
                    result=result,
                    error=error,
                    progress=self._progress(live),
                )
                break
            except st.StoreUnavailable as exc:
                if time.monotonic() >= deadline:
                    log.error("job %s ended %s but the store stayed out of reach: %s", job_id, state, exc)
                    return
                await asyncio.sleep(0.5)
        if not stored:
            log.warning("job %s: not stored as %s, another process holds it now", job_id, state)
            return
        log.info("job %s %s", job_id, state)
        self._observe(kind, state, 0.0 if live.started is None else time.time() - live.started)

    def _observe(self, kind: str, state: str, seconds: float) -> None:
        for observe in self.observers:
            observe(kind, state, seconds)

    def _time_out(self, live: _Live) -> None:
        if live.finishing:
            return
        live.timed_out = True
        if live.task is not None:
            live.task.cancel()

    @staticmethod
    def _progress(live: _Live) -> dict | None:
        if live.started is None:
            return None
        return {**(live.progress or {}), "elapsed": time.time() - live.started}

    # -- queries ---------------------------------------------------------------------------
    def status(self, rec: st.JobRecord) -> JobStatus:
        """The stored record, with the live state and progress of a job this process runs."""
        live = self._live.get(rec.id)
        state, started, progress = rec.state, rec.started, rec.progress
        if live is not None:
            if live.started is not None:
                state, started = st.RUNNING, live.started
            progress = self._progress(live)
        elif state == st.RUNNING and started is not None:  # another process runs it: elapsed till now
            progress = {**(progress or {}), "elapsed": time.time() - started}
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
        """Until the job has finished (or is gone), at most ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            live = self._live.get(job_id)
            if live is not None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.shield(live.done.wait()), remaining)
                return
            rec = await self.store.get(job_id)
            if rec is None or rec.state in st.FINAL:
                return
            await asyncio.sleep(min(WAIT_POLL, remaining))

    async def cancel(self, job_id: str) -> bool:
        """Cancel an unfinished job, wherever it runs; False if it has already finished."""
        live = self._live.get(job_id)
        if live is not None and live.task is not None:
            if live.finishing:  # it ended on its own just now: wait for its end to be stored
                await asyncio.shield(live.done.wait())
                return False
            live.task.cancel()
            await asyncio.shield(live.done.wait())
            return True
        if await self.store.cancel_queued(job_id, self.settings.job_retention):
            rec = await self.store.get(job_id)
            log.info("job %s cancelled before it ran", job_id)
            self._observe("" if rec is None else rec.kind, st.CANCELLED, 0.0)
            return True
        if not await self.store.request_cancel(job_id):
            return False
        # a runner holds it (another process, or this one a moment ago): it stops at its next renewal
        await self.wait(job_id, self.settings.job_lease + 2 * MAINTAIN_INTERVAL)
        rec = await self.store.get(job_id)
        return rec is None or rec.state not in st.FINAL or rec.state == st.CANCELLED

    def counts(self) -> dict[str, int]:
        """Jobs queued and running in the whole store (as of the last look, at most a second ago)."""
        return dict(self._counts)
