"""How a solver worker process starts: forked from the zygote, or a fresh interpreter.

:func:`launch` starts one for a pool and gives the pool's end of its socket and the process:

- ``"fork"`` (the default on Linux) asks this process's :mod:`zygote <service.runtime.zygote>`
  for it: up in tens of milliseconds, sharing the zygote's imports, once the zygote has imported
  them (about 2 s, once per service process and thread count);
- ``"spawn"`` runs ``python -P -m service.runtime.worker FD NICE WARM PARENT``: a fresh interpreter
  that imports the solvers itself (about 2 s of CPU per worker);
- a worker :func:`prestart` began before the service imported its app is adopted first.

:class:`Zygote` is the service's side of a zygote: it starts the process at its first request and
learns the exits of the workers it forked (they are not this process's children).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Awaitable, Callable
from concurrent.futures import Future
from itertools import count
from typing import Any

#: the thread counts a worker's libraries take from the environment: BLAS and OpenMP, and numba's
#: parallel loops (the static engine's Legendre transforms and push-forwards)
BLAS_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMBA_NUM_THREADS",
)


def environment(blas_threads: int) -> dict[str, str]:
    """The environment of a worker (or zygote) whose libraries use ``blas_threads`` threads."""
    env = dict(os.environ)
    env.update({name: str(blas_threads) for name in BLAS_ENV})
    return env


def exit_text(code: int) -> str:
    """A process's exit status in words: ``exit 1``, or the signal that ended it."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit {code}"


#: a request to the zygote: request id, niceness, warm (see :func:`service.runtime.worker.main`)
REQUEST = struct.Struct("!qi?")
#: a message from it: kind (b"f", b"x" or b"e"), then two numbers
MESSAGE = struct.Struct("!cqq")


#: how workers start by default: forked from the zygote on Linux, fresh interpreters elsewhere
DEFAULT_START = "fork" if sys.platform.startswith("linux") else "spawn"


def worker_command(fd: int, nice: int, warm: bool) -> list[str]:
    """A spawned worker's command line, serving on the socket ``fd``; this process is its parent."""
    return [sys.executable, "-P", "-m", "service.runtime.worker", str(fd), str(nice), str(int(warm)), str(os.getpid())]


#: workers :func:`prestart` began, waiting for a pool of their settings to adopt them: a spawned
#: worker's process, or the zygote's future of a forked one, each with the pool's end of its socket
_prestarted: dict[tuple[int, int, bool], list[tuple[subprocess.Popen | Future, socket.socket]]] = {}


def prestart(
    count: int, blas_threads: int = 1, *, nice: int = 0, warm: bool = True, start_method: str = DEFAULT_START
) -> None:
    """Begin ``count`` workers now, before the service imports its app: their imports (a second
    or two) then run beside the service's own instead of after them. The first pool started
    with the same ``blas_threads``, ``nice`` and ``warm`` adopts them (``densitrack serve``
    prestarts the interactive lane, whose first worker is the proof of readiness).

    Forked, the zygote is started now and asked for them at once: it forks a worker that is not
    ``warm`` as soon as it has imported what a worker needs to be ready, before the rest of what
    it imports (see :func:`service.runtime.zygote.serve`)."""
    for _ in range(count):
        parent, child = socket.socketpair()
        try:
            process: subprocess.Popen | Future
            if start_method == "fork":
                process = zygote_for(blas_threads).fork(child, nice, warm)
            else:
                process = subprocess.Popen(
                    worker_command(child.fileno(), nice, warm),
                    pass_fds=(child.fileno(),),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    env=environment(blas_threads),
                )
        finally:
            child.close()
        _prestarted.setdefault((blas_threads, nice, warm), []).append((process, parent))


class Process:
    """A worker process asyncio did not start (one :func:`prestart` started, or one the zygote
    forked) behind the part of asyncio's ``Process`` the pool uses: ``exited`` is settled with its
    exit code, by another thread."""

    def __init__(self, pid: int, exited: Future) -> None:
        self.pid, self._exited = pid, exited
        self._waited: asyncio.Future | None = None

    @classmethod
    def of(cls, popen: subprocess.Popen) -> Process:
        exited: Future = Future()
        threading.Thread(target=lambda: exited.set_result(popen.wait()), name=f"reap {popen.pid}", daemon=True).start()
        return cls(popen.pid, exited)

    @property
    def returncode(self) -> int | None:
        return self._exited.result() if self._exited.done() else None

    def kill(self) -> None:
        if not self._exited.done():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)

    async def wait(self) -> int:
        if self._waited is None:
            self._waited = on_loop(self._exited)
        return await asyncio.shield(self._waited)


def on_loop(settled_elsewhere: Future) -> asyncio.Future:
    """A future of the running loop that takes the outcome of ``settled_elsewhere`` (a future
    another thread settles), once it has one."""
    loop = asyncio.get_running_loop()
    ours = loop.create_future()

    def settle() -> None:
        if not ours.done():
            exc = settled_elsewhere.exception()
            ours.set_exception(exc) if exc is not None else ours.set_result(settled_elsewhere.result())

    def relay(_: Future) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is waiting
            loop.call_soon_threadsafe(settle)

    settled_elsewhere.add_done_callback(relay)
    return ours


def zygote_command(fd: int) -> list[str]:
    """The zygote's command line, serving on the socket ``fd``; this process is its parent."""
    return [sys.executable, "-P", "-m", "service.runtime.zygote", str(fd), str(os.getpid())]


class ZygoteGone(RuntimeError):
    """The zygote exited (or could not fork): the worker asked for was not started."""


class Zygote:
    """The service's side of a zygote whose workers have ``blas_threads`` threads.

    :meth:`fork` asks for a worker and returns futures (concurrent ones: the zygote serves every
    event loop of the process, as the tests' apps have one each) of its pid and of its exit code.
    The zygote is started at the first request, by a thread of its own that then reads the
    zygote's messages for as long as it lives: Linux's parent-death signal follows the *thread*
    that started a child, so the zygote must not be started by a loop's thread that ends before
    it. A zygote that exits is started again at the next request; the workers it had die with it
    (their exits are reported as SIGKILL).
    """

    def __init__(self, blas_threads: int) -> None:
        self.blas_threads = blas_threads
        self.pid: int | None = None
        #: times the zygote was started (more than once: it exited and was started again)
        self.starts = 0
        self._lock = threading.Lock()
        self._ctrl: socket.socket | None = None
        self._ids = count()
        self._forks: dict[int, Future] = {}
        self._exits: dict[int, Future] = {}

    def fork(self, sock: socket.socket, nice: int, warm: bool) -> Future:
        """A worker on ``sock`` (the child's end, which the caller may close once this returns):
        a future of ``(pid, exit future)``, or of :class:`ZygoteGone`."""
        forked: Future = Future()
        with self._lock:
            if self._ctrl is None:
                self._start()
            assert self._ctrl is not None
            request = next(self._ids)
            self._forks[request] = forked
            try:
                socket.send_fds(self._ctrl, [REQUEST.pack(request, nice, warm)], [sock.fileno()])
            except OSError as exc:
                del self._forks[request]
                forked.set_exception(ZygoteGone(f"the worker zygote cannot be reached ({exc})"))
        return forked

    def _start(self) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        started = threading.Event()
        env = environment(self.blas_threads)
        env["NUMBA_THREADING_LAYER"] = "forksafe"  # see service.runtime.zygote

        def run() -> None:
            try:
                proc = subprocess.Popen(
                    zygote_command(theirs.fileno()),
                    pass_fds=(theirs.fileno(),),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    env=env,
                )
            except OSError as exc:
                started.set()  # first: the request waiting for the start holds the lock _gone takes
                self._gone(ours, f"the worker zygote could not start ({exc})")
                return
            finally:
                theirs.close()
            self.pid, self.starts = proc.pid, self.starts + 1
            started.set()
            self._listen(ours)
            self._gone(ours, f"the worker zygote {proc.pid} exited ({exit_text(proc.wait())})")

        self._ctrl = ours
        threading.Thread(target=run, name="worker zygote", daemon=True).start()
        started.wait()

    def _listen(self, ours: socket.socket) -> None:
        while True:
            try:
                data = ours.recv(MESSAGE.size)
            except OSError:
                return
            if not data:
                return
            kind, a, b = MESSAGE.unpack(data)
            forked: Future | None = None
            exited: Future | None = None
            with self._lock:
                if kind == b"f":
                    exited = self._exits[b] = Future()
                    forked = self._forks.pop(a, None)
                elif kind == b"e":
                    forked = self._forks.pop(a, None)
                else:
                    exited = self._exits.pop(a, None)
            if kind == b"f" and forked is not None:
                forked.set_result((b, exited))
            elif kind == b"e" and forked is not None:
                forked.set_exception(ZygoteGone(f"the worker zygote could not fork ({os.strerror(b)})"))
            elif kind == b"x" and exited is not None:
                exited.set_result(b)

    def _gone(self, ours: socket.socket, why: str) -> None:
        with self._lock:
            if self._ctrl is ours:
                self._ctrl = None
            forks, self._forks = self._forks, {}
            exits, self._exits = self._exits, {}
        ours.close()
        for forked in forks.values():
            forked.set_exception(ZygoteGone(why))
        for exited in exits.values():  # killed with the zygote (their parent-death signal)
            exited.set_result(-signal.SIGKILL)


_zygotes: dict[int, Zygote] = {}
_zygotes_lock = threading.Lock()


def zygote_for(blas_threads: int) -> Zygote:
    """This process's zygote for workers of ``blas_threads`` threads (one per thread count)."""
    with _zygotes_lock:
        if blas_threads not in _zygotes:
            _zygotes[blas_threads] = Zygote(blas_threads)
        return _zygotes[blas_threads]


async def launch(
    blas_threads: int,
    nice: int,
    warm: bool,
    start_method: str,
    waiting: Callable[[asyncio.Future, str], Awaitable[Any]],
) -> tuple[socket.socket, Any]:
    """A worker process being started (asyncio's ``Process`` or a :class:`Process`), and the
    pool's end of its socket; ``waiting(future, what)`` awaits what may take long (the zygote's
    imports before its first fork)."""
    adopted = _prestarted.get((blas_threads, nice, warm))
    if adopted:
        begun, parent = adopted.pop(0)
        if isinstance(begun, subprocess.Popen):
            return parent, Process.of(begun)
        pid, exited = await waiting(on_loop(begun), "the worker zygote")
        return parent, Process(pid, exited)
    parent, child = socket.socketpair()
    try:
        if start_method == "fork":
            forked = zygote_for(blas_threads).fork(child, nice, warm)
            child.close()  # the zygote holds its own copy once it has been sent
            pid, exited = await waiting(on_loop(forked), "the worker zygote")
            return parent, Process(pid, exited)
        process = await asyncio.create_subprocess_exec(
            *worker_command(child.fileno(), nice, warm),
            pass_fds=(child.fileno(),),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            env=environment(blas_threads),
        )
        return parent, process
    except BaseException:
        parent.close()
        raise
    finally:
        child.close()
