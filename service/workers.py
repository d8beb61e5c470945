"""Solver worker processes: every solve runs in one, never on the event loop.

Each worker is ``python -P -m service.worker FD`` (see :mod:`service.worker`), started as a
fresh interpreter — no fork of the service's state, no re-import of its ``__main__`` — and
connected by a socket pair carrying pickle frames. A worker runs one task at a time, so a
task can be stopped by killing its process. BLAS/OpenMP threads per worker are bounded by
environment variables given to the child. A worker that dies is replaced; the task it was
running fails with :class:`WorkerLost` (the service answers 503 with ``Retry-After``).

The event loop only pickles, writes and reads frames: the handshake costs tens of
microseconds, so even closed forms that take 50 µs are worth sending to a worker.
"""

from __future__ import annotations

import asyncio
import logging
import os
import pickle
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from .problems import ServiceUnavailable
from .worker import HEADER

log = logging.getLogger("densitrack")

BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


class WorkerLost(ServiceUnavailable):
    """The worker running the task died (killed, out of memory, crashed in native code)."""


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


@dataclass
class _Worker:
    process: asyncio.subprocess.Process
    reader: asyncio.StreamReader
    writer: asyncio.StreamWriter
    pid: int
    tasks_done: int = 0
    current: _Task | None = field(default=None, repr=False)

    async def read(self):
        header = await self.reader.readexactly(HEADER.size)
        (size,) = HEADER.unpack(header)
        return pickle.loads(await self.reader.readexactly(size))

    async def send(self, obj) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self.writer.write(HEADER.pack(len(data)) + data)
        await self.writer.drain()

    def kill(self) -> None:
        if self.process.returncode is None:
            self.process.kill()


class SolverPool:
    """``workers`` solver processes fed from one queue; ``await pool.run(fn, *args)``."""

    def __init__(self, workers: int, blas_threads: int = 1, start_timeout: float = 120.0) -> None:
        self.workers, self.blas_threads, self.start_timeout = workers, blas_threads, start_timeout
        self._queue: asyncio.Queue[_Task] | None = None
        self._slots: list[asyncio.Task] = []
        self._live: dict[int, _Worker] = {}
        self._starting: asyncio.Future | None = None
        self.restarts = 0
        #: called with (kind, seconds, outcome) after every task: "ok", "error" or "lost"
        self.observers: list[Callable[[str, float, str], None]] = []

    # -- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        """Start every worker and wait until each has imported the solvers."""
        if self._starting is None:
            self._starting = asyncio.get_running_loop().create_future()
            self._queue = asyncio.Queue()
            try:
                ready = await asyncio.gather(*(self._spawn() for _ in range(self.workers)))
            except BaseException as exc:
                self._starting.set_exception(exc)
                self._starting = None
                raise
            self._slots = [asyncio.create_task(self._serve(w)) for w in ready]
            self._starting.set_result(None)
        await asyncio.shield(self._starting)

    warm_up = start

    async def close(self) -> None:
        for slot in self._slots:
            slot.cancel()
        await asyncio.gather(*self._slots, return_exceptions=True)
        for w in list(self._live.values()):
            w.writer.close()
            try:
                await asyncio.wait_for(w.process.wait(), 5)
            except asyncio.TimeoutError:
                w.kill()
                await w.process.wait()
        self._live.clear()
        self._slots, self._starting, self._queue = [], None, None

    @property
    def started(self) -> bool:
        return self._starting is not None and self._starting.done()

    def queue_depth(self) -> int:
        return self._queue.qsize() if self._queue is not None else 0

    @property
    def alive(self) -> int:
        return sum(1 for w in self._live.values() if w.process.returncode is None)

    def _child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update({name: str(self.blas_threads) for name in BLAS_ENV})
        return env

    async def _spawn(self) -> _Worker:
        parent, child = socket.socketpair()
        try:
            process = await asyncio.create_subprocess_exec(
                sys.executable, "-P", "-m", "service.worker", str(child.fileno()),
                pass_fds=(child.fileno(),), stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.DEVNULL, env=self._child_env(),
            )
        finally:
            child.close()
        reader, writer = await asyncio.open_connection(sock=parent, limit=1 << 20)
        worker = _Worker(process, reader, writer, process.pid)
        try:
            hello = await asyncio.wait_for(worker.read(), self.start_timeout)
        except (asyncio.TimeoutError, asyncio.IncompleteReadError, ConnectionError) as exc:
            worker.kill()
            raise RuntimeError(f"solver worker {process.pid} did not start: {exc!r}") from None
        assert hello[0] == "ready"
        self._live[worker.pid] = worker
        return worker

    # -- scheduling ------------------------------------------------------------------------
    async def _serve(self, worker: _Worker) -> None:
        """One slot: feed tasks to its worker one at a time; replace the worker if it dies."""
        assert self._queue is not None
        while True:
            task = await self._queue.get()
            if task.future.done():  # the caller gave up while it was queued
                continue
            try:
                await self._run_on(worker, task)
                worker.tasks_done += 1
            except (pickle.PicklingError, TypeError, AttributeError) as exc:  # the call would not pickle
                if not task.future.done():
                    task.future.set_exception(RemoteError(exc, "(while sending the call to a worker)"))
            except (asyncio.IncompleteReadError, ConnectionError, BrokenPipeError):
                code = await worker.process.wait()
                log.warning("solver worker %s died (exit %s); starting a new one", worker.pid, code)
                self._live.pop(worker.pid, None)
                if not task.future.done():
                    task.future.set_exception(
                        WorkerLost(f"the solver worker stopped unexpectedly (exit code {code}); retry")
                    )
                self.restarts += 1
                worker = await self._respawn()
            except Exception as exc:  # a fault of the pool itself: fail the task, renew the worker
                log.exception("solver pool fault on worker %s", worker.pid)
                if not task.future.done():
                    task.future.set_exception(exc)
                worker.kill()
                await worker.process.wait()
                self._live.pop(worker.pid, None)
                worker = await self._respawn()

    async def _respawn(self) -> _Worker:
        delay = 0.1
        while True:
            try:
                return await self._spawn()
            except RuntimeError:
                log.exception("could not start a solver worker; retrying in %.1fs", delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 10.0)

    async def _run_on(self, worker: _Worker, task: _Task) -> None:
        worker.current = task
        try:
            await worker.send((id(task), task.fn, task.args))
            while True:
                message = await worker.read()
                kind = message[0]
                if kind == "progress":
                    if task.on_progress is not None:
                        task.on_progress(message[2])
                    continue
                if task.future.done():
                    return
                if kind == "ok":
                    task.future.set_result(message[2])
                else:
                    _, _, exc, tb = message
                    task.future.set_exception(exc if _is_expected(exc) else RemoteError(exc, tb))
                return
        finally:
            worker.current = None

    async def run(self, fn: Callable[..., Any], *args: Any, on_progress: Callable[[dict], None] | None = None) -> Any:
        """Run ``fn(*args)`` in a worker and return its result (or raise its exception)."""
        await self.start()
        assert self._queue is not None
        future = asyncio.get_running_loop().create_future()
        self._queue.put_nowait(_Task(fn, args, future, on_progress))
        t0, outcome = time.perf_counter(), "error"
        try:
            result = await future
            outcome = "ok"
            return result
        except WorkerLost:
            outcome = "lost"
            raise
        finally:
            for observe in self.observers:
                observe(getattr(fn, "__name__", "call"), time.perf_counter() - t0, outcome)


def _is_expected(exc: BaseException) -> bool:
    from models.limits import LimitExceeded
    from ocp.errors import DomainError

    return isinstance(exc, (DomainError, LimitExceeded))
