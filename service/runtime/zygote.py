"""The worker zygote: one process imports the solvers once and forks solver workers on request.

``python -P -m service.runtime.zygote FD PARENT`` imports what a worker needs (the endpoints, POT,
casadi, the compiled kernels: about 2 s of CPU, 20 s when numba compiles on a first start),
then forks a worker for every request on the socket ``FD``. A forked worker is up in tens of
milliseconds and shares the zygote's memory until it writes to it; its environment (and
``sys.path``) is the zygote's, fixed when the zygote started. The shape is that of the
standard library's ``multiprocessing.forkserver`` (a selector over the request socket and a
SIGCHLD wake-up pipe; exit codes written back to the client), which cannot serve here because it
is one per process with the environment of its first start, and a worker's thread counts are
fixed by its environment.

Forking is safe because the zygote runs no solver code, so no thread pool exists when it
forks: it only imports. numba's threading layer is ``forksafe`` in it: TBB (the ``tbb`` package,
a dependency on x86-64 Linux, which numba cannot find in a virtual environment on its own: the
zygote loads it by its path), else numba's own work queue. Not GNU OpenMP, numba's default on
Linux: it makes every child of a process that has merely *loaded* a parallel kernel terminate at
its first parallel loop. The work queue is 10–60 % slower than OpenMP on the static engine's
kernels, TBB about as fast (docs/benchmarks.md, "Worker starts"). Each child starts its own
threads with its first solve (:func:`service.runtime.worker.main` runs a tiny one before it says
it is ready).

Frames, one per ``SOCK_SEQPACKET`` message: to the zygote ``(request id, nice, warm)`` with
the worker's socket as ``SCM_RIGHTS``; from it ``("f", request id, pid)`` once forked,
``("x", pid, exit code)`` once that child has exited (negative: killed by that signal), and
``("e", request id, errno)`` when a fork failed. The zygote exits at EOF on ``FD``, and dies with
the service on Linux (``PR_SET_PDEATHSIG``); its workers die with it.

The service's side is :class:`service.runtime.launch.Zygote` (one per thread count), which starts
the zygote at its first request; the frames' layouts are its ``REQUEST`` and ``MESSAGE``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import selectors
import signal
import socket
import sys

from service.runtime import worker
from service.runtime.launch import MESSAGE, REQUEST


def _reap(ctrl: socket.socket) -> None:
    """Report every child that has exited."""
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        with contextlib.suppress(OSError):  # the service has gone: nobody to tell
            ctrl.send(MESSAGE.pack(b"x", pid, os.waitstatus_to_exitcode(status)))


def _child(fd: int, nice: int, warm: bool, zygote: int, close: list, handlers: dict) -> None:
    """In a forked child of ``zygote`` (its pid): drop the zygote's parts, then be a worker on ``fd``."""
    signal.set_wakeup_fd(-1)
    for sig, handler in handlers.items():
        signal.signal(sig, handler)
    for thing in close:
        with contextlib.suppress(OSError):
            thing.close() if hasattr(thing, "close") else os.close(thing)
    code = 1
    try:
        worker.main(fd, nice, warm, parent=zygote)
        code = 0
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        sys.stderr.flush()
        os._exit(code)


def _load_tbb() -> None:
    """Load the ``tbb`` package's library, if installed, so that numba's TBB layer finds it (it
    asks the loader for ``libtbb.so.12``, which a virtual environment's ``lib/`` is not on)."""
    import ctypes
    from importlib import metadata

    try:
        files = metadata.files("tbb") or []
    except metadata.PackageNotFoundError:
        return
    for path in files:
        if path.name == "libtbb.so.12":
            with contextlib.suppress(OSError):  # numba then takes its work queue
                ctypes.CDLL(str(path.locate()), mode=ctypes.RTLD_GLOBAL)
            return


def serve(fd: int, parent: int) -> None:
    """The zygote's life: import, then fork a worker per request until EOF on ``fd``; ``parent``
    is the service's pid (see :func:`service.runtime.worker.die_with_parent`).

    The first request for a worker that may load the rest on demand (``warm`` false: the
    interactive lane, whose first worker is the service's proof of readiness) is served as soon
    as :data:`~service.runtime.worker.READY` is imported, between the imports of the rest of
    :data:`~service.runtime.worker.PRELOAD`; the others once all of it is. A zygote that has
    served that one only (``densitrack serve`` asks for it before it imports its app) imports
    the rest at its next request, when the service has started its pools."""
    worker.die_with_parent(parent)
    worker.silence_stdout()
    ctrl = socket.socket(fileno=fd)
    sig_r, sig_w = os.pipe()
    os.set_blocking(sig_r, False)
    os.set_blocking(sig_w, False)
    handlers = {
        signal.SIGCHLD: signal.signal(signal.SIGCHLD, lambda *_: None),  # wakes the selector
        signal.SIGINT: signal.signal(signal.SIGINT, signal.SIG_IGN),  # ^C is the service's to handle
    }
    signal.set_wakeup_fd(sig_w)
    selector = selectors.DefaultSelector()
    selector.register(ctrl, selectors.EVENT_READ)
    selector.register(sig_r, selectors.EVENT_READ)
    parts = [selector, ctrl, sig_r, sig_w]  # what a child closes
    # the workers' sockets received and not yet handed to their child: a child forked while the
    # zygote holds another's must close it, or a killed worker's socket stays open in its sibling
    # and the service never reads its end (a batch lane hung so after a cancel-kill)
    held: set[int] = set()

    def receive(block: bool = True) -> tuple[bytes, list[int]] | None:
        """The next request and its descriptors; None at EOF (the service has gone). Not
        blocking: BlockingIOError when there is none (``recv_fds`` drops its ``flags`` before
        Python 3.12, so the socket's mode says it)."""
        ctrl.setblocking(block)
        try:
            data, fds, _, _ = socket.recv_fds(ctrl, REQUEST.size, 1)
        except BlockingIOError:
            raise
        except OSError:
            return None
        held.update(fds)
        return (data, fds) if data else None

    def fork(data: bytes, fds: list[int]) -> None:
        request, nice, warm = REQUEST.unpack(data)
        zygote = os.getpid()
        try:
            if len(fds) != 1:
                raise OSError(errno.EBADF, "a request carries one socket")
            pid = os.fork()
        except OSError as exc:
            for child_fd in fds:
                os.close(child_fd)
                held.discard(child_fd)
            ctrl.send(MESSAGE.pack(b"e", request, exc.errno or 0))
            return
        if pid == 0:
            _child(fds[0], nice, warm, zygote, [*parts, *(held - set(fds))], handlers)
        for child_fd in fds:
            os.close(child_fd)
            held.discard(child_fd)
        ctrl.send(MESSAGE.pack(b"f", request, pid))

    def wait() -> None:
        """Until a request is there to be read, reporting the children that exit meanwhile."""
        while True:
            ready = {key.fileobj for key, _ in selector.select()}
            if sig_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(sig_r, 4096)
                _reap(ctrl)
            if ctrl in ready:
                return

    _load_tbb()
    worker.preload(worker.READY)
    rest = list(worker.PRELOAD[len(worker.READY) :])
    waiting: list[tuple[bytes, list[int]]] = []
    early = False  # one early worker at most: on 2 cores, more would slow the imports of both
    while rest:
        while True:  # the requests so far: the first cold one forked, the others kept
            try:
                got = receive(block=False)
            except BlockingIOError:
                break
            if got is None:
                return
            if early or REQUEST.unpack(got[0])[2]:
                waiting.append(got)
            else:
                fork(*got)
                early = True
        if early and not waiting:
            # the early worker is the service's proof of readiness; the rest is imported at the
            # service's next request, not beside its own imports (a third process on 2 cores)
            wait()
            continue
        worker.preload((rest.pop(0),))

    import gc

    gc.collect()
    gc.freeze()  # what the children inherit stays out of their collector's sweeps (and unwritten)
    for got in waiting:
        fork(*got)
    with selector:
        while True:
            wait()
            got = receive()
            if got is None:
                return
            fork(*got)


if __name__ == "__main__":
    serve(int(sys.argv[1]), int(sys.argv[2]))
