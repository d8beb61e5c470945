"""Solver worker processes: every solve runs in one, never on the event loop.

A worker is forked from the service's zygote (:mod:`service.runtime.zygote`: it imported the
solvers once) or started as a fresh interpreter, ``python -P -m service.runtime.worker FD NICE
WARM PARENT`` (see :mod:`service.runtime.launch`): never a fork of the service itself. It is
connected by a socket pair carrying pickle frames and runs one task at a time.
BLAS/OpenMP threads per worker are bounded by environment variables given to the child. A
worker that dies is replaced; the task it was running fails with :class:`WorkerLost` (the
service answers 503 with ``Retry-After``). Workers are recycled after ``max_tasks`` tasks.

Workers start in the background (:meth:`SolverPool.begin`): each slot serves as soon as its own
worker is up, and a start is waited for however long it takes on a loaded machine — never killed
for being slow (a worker that dies while starting is started again).

Cancelling the coroutine awaiting :meth:`SolverPool.run` cancels the task: a queued one is
dropped at once; a running one is asked to stop (solvers check at each progress report, see
:func:`service.progress.report_progress`) and its worker is killed and replaced if it has not
stopped after ``cancel_grace`` seconds.

The event loop only pickles, writes and reads frames: the handshake costs tens of
microseconds, so even closed forms that take 50 µs are worth sending to a worker.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import pickle
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from service.errors import ServiceUnavailable
from service.progress import HEADER
from service.runtime.cores import CoreShare
from service.runtime.launch import DEFAULT_START, exit_text, launch

log = logging.getLogger("densitrack")

#: seconds between the log lines that say a worker is still starting
START_NOTICE = 30.0


class WorkerLost(ServiceUnavailable):
    """The worker running the task died (killed, out of memory, crashed in native code)."""


class QueueFull(ServiceUnavailable):
    """More solves are waiting than the pool's ``max_pending``."""


class Busy(ServiceUnavailable):
    """A synchronous request would wait longer than ``max_sync_wait`` for its lane."""


class RemoteError(Exception):
    """An unexpected exception in a worker; carries the worker's traceback for the log."""

    def __init__(self, exc: BaseException, remote_traceback: str) -> None:
        super().__init__(f"{type(exc).__name__}: {exc}")
        self.original, self.remote_traceback = exc, remote_traceback


@dataclass
class _Task:
    fn: Callable[..., Any]
    args: tuple
    future: asyncio.Future
    on_progress: Callable[[dict], None] | None = None
    on_start: Callable[[], None] | None = None
    worker: _Worker | None = field(default=None, repr=False)
    #: estimated seconds (:mod:`service.endpoints`), and when a worker took it
    cost: float = 0.0
    started: float | None = None


@dataclass
class _Worker:
    process: Any  # asyncio's Process, or a :class:`service.runtime.launch.Process`
    reader: asyncio.StreamReader
    writer: asyncio.StreamWriter
    pid: int
    tasks_done: int = 0
    current: _Task | None = field(default=None, repr=False)
    killed_by_pool: bool = False
    #: the worker starting to take this one's place once it has done ``max_tasks``
    successor: asyncio.Task | None = field(default=None, repr=False)
    #: done when the process has exited
    exited: asyncio.Future | None = field(default=None, repr=False)

    async def read(self):
        header = await self.reader.readexactly(HEADER.size)
        (size,) = HEADER.unpack(header)
        return pickle.loads(await self.reader.readexactly(size))

    def send_nowait(self, obj) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self.writer.write(HEADER.pack(len(data)) + data)

    def kill(self) -> None:
        if self.process.returncode is None:
            self.process.kill()


def _teller(worker: _Worker, task_id: int) -> Callable[[int], None]:
    """Tells ``worker`` its running task's new share of the cores (applied at its next report)."""

    def tell(threads: int) -> None:
        if worker.process.returncode is None and not worker.writer.is_closing():
            worker.send_nowait(("threads", task_id, threads))

    return tell


class SolverPool:
    """``workers`` solver processes fed from one queue; ``await pool.run(fn, *args)``.

    ``nice`` lowers the workers' CPU priority; ``max_pending`` (0: unbounded) bounds the
    solves waiting for a worker — beyond it :meth:`run` raises :class:`QueueFull`;
    ``max_tasks`` (0: never) recycles a worker after that many tasks; ``pipeline`` > 1 sends
    up to that many waiting tasks to a worker at once (for short tasks: the worker need not
    wait for the loop between two of them); ``cores`` (a :class:`~service.runtime.cores.CoreShare`)
    gives each running task its share of the cores, ``call_threads`` the threads of each call of a
    pool without; ``start_method`` is ``"fork"`` (from the zygote) or
    ``"spawn"`` (see :mod:`service.runtime.launch`); ``warm`` has each worker load the compiled kernels
    before it says it is ready (not worth it for a lane of closed forms).
    """

    def __init__(
        self,
        workers: int,
        blas_threads: int = 1,
        *,
        name: str = "solver",
        nice: int = 0,
        max_pending: int = 0,
        max_tasks: int = 0,
        cancel_grace: float = 0.5,
        pipeline: int = 1,
        warm: bool = True,
        start_method: str = DEFAULT_START,
        cores: CoreShare | None = None,
        call_threads: int | None = None,
    ) -> None:
        self.workers, self.blas_threads = workers, blas_threads
        if cores is not None and pipeline != 1:
            raise ValueError("a pool whose tasks share cores sends one call at a time (pipeline 1)")
        #: the cores this pool's running tasks share with other pools'; without, each call uses
        #: ``call_threads`` (by default ``blas_threads``, what the workers start with)
        self.cores, self.call_threads = cores, call_threads or blas_threads
        self.name, self.nice, self.max_pending, self.max_tasks = name, nice, max_pending, max_tasks
        self.cancel_grace, self.pipeline, self.warm = cancel_grace, pipeline, warm
        if start_method not in ("fork", "spawn"):
            raise ValueError(f"start_method must be 'fork' or 'spawn', not {start_method!r}")
        self.start_method = start_method
        self._queue: asyncio.Queue[_Task] | None = None
        self._slots: list[asyncio.Task] = []
        self._live: dict[int, _Worker] = {}
        #: workers that have come up since :meth:`begin`; set when the first, and when all, have
        self._up = 0
        self._first_up: asyncio.Event | None = None
        self._all_up: asyncio.Event | None = None
        #: workers replaced after dying on their own; ``kills``: stopped by the pool (cancel)
        self.restarts = 0
        self.kills = 0
        self.recycled = 0
        #: starts that failed (the worker exited before it was ready), and the last one's reason
        self.failed_starts = 0
        self.last_start_failure: str | None = None
        #: called with (kind, seconds, outcome) after every task: "ok", "error" or "lost"
        self.observers: list[Callable[[str, float, str], None]] = []

    # -- lifecycle -------------------------------------------------------------------------
    def begin(self) -> None:
        """Start the workers in the background (once): tasks queue at once and each slot serves
        as soon as its worker is up."""
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._up, self._first_up, self._all_up = 0, asyncio.Event(), asyncio.Event()
            self._slots = [asyncio.create_task(self._slot()) for _ in range(self.workers)]

    async def _slot(self) -> None:
        worker = await self._respawn()
        assert self._first_up is not None and self._all_up is not None
        self._up += 1
        self._first_up.set()
        if self._up >= self.workers:
            self._all_up.set()
        await self._serve(worker)

    async def start(self) -> None:
        """Start the workers (:meth:`begin`) and wait until every one has imported the solvers."""
        self.begin()
        assert self._all_up is not None
        await self._all_up.wait()

    async def first_ready(self) -> None:
        """Wait until at least one worker is up."""
        self.begin()
        assert self._first_up is not None
        await self._first_up.wait()

    async def close(self) -> None:
        for slot in self._slots:
            slot.cancel()
        await asyncio.gather(*self._slots, return_exceptions=True)
        successors = [w.successor for w in self._live.values() if w.successor is not None]
        for w in await asyncio.gather(*successors, return_exceptions=True):
            if isinstance(w, _Worker):
                self._live[w.pid] = w
        for w in list(self._live.values()):
            w.writer.close()
            try:
                await asyncio.wait_for(w.process.wait(), 5)
            except TimeoutError:
                w.kill()
                await w.process.wait()
        self._live.clear()
        self._slots, self._queue, self._first_up, self._all_up = [], None, None, None

    @property
    def started(self) -> bool:
        """Every worker has come up once (since then a lane without a live worker is restarting)."""
        return self._all_up is not None and self._all_up.is_set()

    @property
    def warming(self) -> str | None:
        """What is still starting, for ``/readyz``; None once every worker has come up."""
        if self.started:
            return None
        text = f"{self.name}: {self._up} of {self.workers} workers up"
        if self.failed_starts:
            text += f"; {self.failed_starts} starts failed, the last: {self.last_start_failure}"
        return text

    def queue_depth(self) -> int:
        """Tasks waiting for a worker (abandoned ones, still in the queue until a slot skips
        them, no longer count)."""
        return len(self._waiting())

    def _waiting(self) -> list[_Task]:
        """The queued tasks whose callers still wait."""
        if self._queue is None:
            return []
        queued: Iterable[_Task] = self._queue._queue  # type: ignore[attr-defined]
        return [t for t in queued if not t.future.done()]

    def idle(self) -> int:
        """Workers free for a new task now (none taken, none promised to a queued task)."""
        return max(0, self.alive - self.busy - self.queue_depth())

    def backlog(self) -> float:
        """Estimated seconds until a worker is free for a new task: the estimated work queued,
        plus what remains of the running tasks' estimates, spread over the workers."""
        now = time.monotonic()
        queued = sum(t.cost for t in self._waiting())
        running = sum(
            max(0.0, w.current.cost - (now - (w.current.started or now)))
            for w in self._live.values()
            if w.current is not None and not w.current.future.done()  # an abandoned one is stopping
        )
        return (queued + running) / max(self.workers, 1)

    @property
    def alive(self) -> int:
        return sum(1 for w in self._live.values() if w.process.returncode is None)

    @property
    def busy(self) -> int:
        return sum(1 for w in self._live.values() if w.current is not None)

    async def _noting(self, awaited: asyncio.Future, what: str) -> Any:
        """``awaited``'s result, however long it takes, saying every ``START_NOTICE`` seconds that
        ``what`` is still starting (cancelled with the caller)."""
        t0 = time.monotonic()
        try:
            while not (await asyncio.wait({awaited}, timeout=START_NOTICE))[0]:
                log.warning(
                    "%s: %s still starting after %.0f s (a loaded machine; waiting for it)",
                    self.name,
                    what,
                    time.monotonic() - t0,
                )
        except BaseException:
            awaited.cancel()
            raise
        return awaited.result()

    async def _spawn(self) -> _Worker:
        parent, process = await launch(self.blas_threads, self.nice, self.warm, self.start_method, self._noting)
        reader, writer = await asyncio.open_connection(sock=parent, limit=1 << 20)
        worker = _Worker(process, reader, writer, process.pid)
        worker.exited = asyncio.ensure_future(process.wait())
        try:
            hello = await self._noting(asyncio.ensure_future(worker.read()), f"worker {process.pid}")
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            code = await process.wait()
            raise RuntimeError(f"{self.name} worker {process.pid} exited while starting ({exit_text(code)})") from exc
        except BaseException:  # cancelled (the service stops while it starts)
            worker.kill()
            writer.close()
            raise
        assert hello[0] == "ready"
        self._live[worker.pid] = worker
        return worker

    # -- scheduling ------------------------------------------------------------------------
    def _take_batch(self, first: _Task) -> list[_Task]:
        """``first`` and up to ``pipeline − 1`` more tasks waiting now, minus abandoned ones."""
        assert self._queue is not None
        batch = [first]
        while len(batch) < self.pipeline and not self._queue.empty():
            batch.append(self._queue.get_nowait())
        return [t for t in batch if not t.future.done()]

    async def _next_batch(self, worker: _Worker) -> list[_Task] | None:
        """The next batch of tasks, or None if the idle worker died while we waited."""
        assert self._queue is not None
        if self._queue.empty():
            getting = asyncio.ensure_future(self._queue.get())
            assert worker.exited is not None
            await asyncio.wait({getting, worker.exited}, return_when=asyncio.FIRST_COMPLETED)
            if not getting.done():
                getting.cancel()
                return None
            first = getting.result()
        else:
            first = self._queue.get_nowait()
        return self._take_batch(first)

    async def _replace(self, worker: _Worker) -> _Worker:
        """The worker died (or was killed by the pool): log it, count it, start another."""
        code = await worker.process.wait()
        self._live.pop(worker.pid, None)
        if worker.killed_by_pool:
            log.info("%s worker %s stopped for a cancelled task; starting a new one", self.name, worker.pid)
            self.kills += 1
        else:
            log.warning("%s worker %s died (exit %s); starting a new one", self.name, worker.pid, code)
            self.restarts += 1
        return await (worker.successor or self._respawn())

    async def _serve(self, worker: _Worker) -> None:
        """One slot: feed tasks to its worker (``pipeline`` at a time, in one write: the
        worker runs them in order while the loop serves HTTP); replace it if it dies, busy
        or idle."""
        while True:
            batch = await self._next_batch(worker)
            assert worker.exited is not None
            if batch is None or worker.exited.done():  # died idle: the batch goes to its replacement
                worker = await self._replace(worker)
                if batch is None:
                    continue
            if not batch:  # the callers gave up while they were queued
                continue
            try:
                await self._run_on(worker, batch)
                worker.tasks_done += len(batch)
                if self.max_tasks and worker.tasks_done >= self.max_tasks:
                    worker = await self._recycle(worker)
            except (asyncio.IncompleteReadError, ConnectionError, BrokenPipeError):
                code = await worker.process.wait()
                for task in batch:
                    if not task.future.done():
                        task.future.set_exception(
                            WorkerLost(f"the solver worker stopped unexpectedly (exit code {code}); retry")
                        )
                worker = await self._replace(worker)
            except Exception as exc:  # a fault of the pool itself: fail the tasks, renew the worker
                log.exception("solver pool fault on worker %s", worker.pid)
                for task in batch:
                    if not task.future.done():
                        task.future.set_exception(exc)
                worker.kill()
                await worker.process.wait()
                self._live.pop(worker.pid, None)
                worker = await self._respawn()

    async def _recycle(self, worker: _Worker) -> _Worker:
        """Replace a worker that has done ``max_tasks`` tasks (bounds leaks in native code).
        The successor starts in the background while the old worker goes on serving; the
        swap happens once it is ready, so the slot never waits for a start."""
        if worker.successor is None:
            worker.successor = asyncio.create_task(self._respawn())
        if not worker.successor.done():
            return worker
        fresh = worker.successor.result()
        self._live.pop(worker.pid, None)
        worker.writer.close()  # the worker exits on EOF
        try:
            await asyncio.wait_for(worker.process.wait(), 5)
        except TimeoutError:
            worker.kill()
        self.recycled += 1
        return fresh

    async def _respawn(self) -> _Worker:
        delay = 0.1
        while True:
            try:
                return await self._spawn()
            except RuntimeError as exc:
                self.failed_starts += 1
                self.last_start_failure = str(exc)
                log.error("could not start a solver worker (%s); retrying in %.1fs", exc, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 10.0)

    async def _run_on(self, worker: _Worker, batch: list[_Task]) -> None:
        """Send the calls of ``batch`` in one write, then read their answers: the worker
        answers in order, each call's progress frames before its result."""
        frames, sent = [], []
        for task in batch:
            threads = self.call_threads
            if self.cores is not None:  # (a batch of one: see __init__)
                threads = self.cores.start(id(task), _teller(worker, id(task)))
            try:
                call = ("call", id(task), task.fn, task.args, threads)
                data = pickle.dumps(call, protocol=pickle.HIGHEST_PROTOCOL)
            except (pickle.PicklingError, TypeError, AttributeError) as exc:  # the call would not pickle
                if self.cores is not None:
                    self.cores.end(id(task))
                task.future.set_exception(RemoteError(exc, "(while sending the call to a worker)"))
                continue
            frames.append(HEADER.pack(len(data)) + data)
            sent.append(task)
        if not sent:
            return
        worker.writer.write(b"".join(frames))
        # the answers are read while the later calls are still being written: a worker answering
        # a large first call blocks until its answer is read, and would never read the rest
        draining = asyncio.ensure_future(worker.writer.drain())
        try:
            await self._answers(worker, sent)
        finally:
            if not draining.done():
                draining.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError):
                await draining

    async def _answers(self, worker: _Worker, sent: list[_Task]) -> None:
        """Read the answers of ``sent`` (each call's progress frames before its result)."""
        for task in sent:
            worker.current, task.worker, task.started = task, worker, time.monotonic()
            if task.on_start is not None and not task.future.done():
                task.on_start()
            try:
                while True:
                    message = await worker.read()
                    if message[0] == "progress":
                        if task.on_progress is not None and not task.future.done():
                            task.on_progress(message[2])
                        continue
                    if task.future.done():
                        break
                    if message[0] == "ok":
                        task.future.set_result(message[2])
                    else:
                        _, _, error, tb = message
                        task.future.set_exception(error if _is_expected(error) else RemoteError(error, tb))
                    break
            finally:
                worker.current, task.worker = None, None
                if self.cores is not None:
                    self.cores.end(id(task))

    def _abandon(self, task: _Task) -> None:
        """The caller stopped waiting: stop the task if a worker is running it."""
        worker = task.worker
        if worker is None:
            return  # still queued: ``_serve`` skips tasks whose future is done
        with contextlib.suppress(ConnectionError, RuntimeError):
            worker.send_nowait(("cancel", id(task)))

        def kill_if_still_running() -> None:
            if worker.current is task:
                log.info(
                    "%s worker %s did not stop within %.1fs of a cancel; killing it",
                    self.name,
                    worker.pid,
                    self.cancel_grace,
                )
                worker.killed_by_pool = True
                worker.kill()

        asyncio.get_running_loop().call_later(self.cancel_grace, kill_if_still_running)

    async def run(
        self,
        fn: Callable[..., Any],
        *args: Any,
        on_progress: Callable[[dict], None] | None = None,
        on_start: Callable[[], None] | None = None,
        bounded: bool = True,
        label: str | Callable[[Any], str] | None = None,
        cost: float = 0.0,
    ) -> Any:
        """Run ``fn(*args)`` in a worker and return its result (or raise its exception): queued at
        once, run when a worker is free (or up: see :meth:`begin`);
        ``on_start()`` when a worker takes it, ``on_progress(data)`` as the solver reports.
        ``bounded=False`` skips the ``max_pending`` check (for work already accepted: jobs);
        ``label`` names the call in the metrics (default: the function's name; a callable: of
        the result, or of None if there is none); ``cost``: its estimated seconds (:meth:`backlog`)."""
        self.begin()
        assert self._queue is not None
        if bounded and self.max_pending and self._queue.qsize() >= self.max_pending:
            raise QueueFull(
                f"{self._queue.qsize()} solves are waiting for a {self.name} worker (limit "
                f"{self.max_pending}); retry later"
            )
        future = asyncio.get_running_loop().create_future()
        task = _Task(fn, args, future, on_progress, on_start, cost=cost)
        self._queue.put_nowait(task)
        t0, outcome, result = time.perf_counter(), "error", None
        try:
            result = await future
            outcome = "ok"
            return result
        except WorkerLost:
            outcome = "lost"
            raise
        except asyncio.CancelledError:
            outcome = "cancelled"
            self._abandon(task)
            raise
        finally:
            name = str((label(result) if callable(label) else label) or getattr(fn, "__name__", "call"))
            for observe in self.observers:
                observe(name, time.perf_counter() - t0, outcome)


def _is_expected(exc: BaseException) -> bool:
    """Errors that are answers (422, 413), not faults: passed on as they are."""
    from models.limits import LimitExceeded
    from ocp.errors import DomainError
    from service.errors import InvalidRequest

    return isinstance(exc, (DomainError, LimitExceeded, InvalidRequest))
