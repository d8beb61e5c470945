"""The solver worker process: ``python -P -m service.runtime.worker FD [NICE [WARM [PARENT]]]``.

Reads calls from the socket ``FD`` and answers each with its result or its exception,
as length-prefixed pickle frames (see :mod:`service.runtime.pool` for the other side). The
worker's standard output is /dev/null at the file-descriptor level, so nothing a solver
prints (IPOPT's banner, say) can reach the service's output; its standard error is the
service's, for tracebacks. On Linux the worker dies with the service (``PR_SET_PDEATHSIG``),
so a service killed with SIGKILL leaves no solver running (and one whose parent ``PARENT``, a
pid, is no longer its parent once that is set exits at once: the parent died while it started); ``NICE`` lowers its CPU priority once
it is ready (batch workers yield the CPU to the service and the interactive lane; their start,
at normal priority, is not starved by busy processes beside the service); ``WARM`` 1 (the default)
loads POT and the compiled kernels before the worker says it is ready; 0 says ready at once and
imports POT in a background thread while it waits for its first call (a call that needs POT
sooner waits on the import lock; the compiled kernels load at the first call that needs one:
the interactive lane's closed forms do not).

Frames to the worker: ``("call", task_id, fn, args, threads)``, ``("cancel", task_id)`` and
``("threads", task_id, threads)`` (the task's new share of the cores, :mod:`service.runtime.cores`). Frames
from it: ``("ready", pid)`` once, then per task ``("progress", task_id, data)`` any number
of times and one of ``("ok", task_id, result)`` or ``("error", task_id, exception,
traceback_text)``.

Cancellation is cooperative first: a solver that reports progress calls
:func:`report_progress`, which also looks for a cancel frame and raises
:class:`TaskCancelled` (a ``BaseException``, so no ``except Exception`` in a solver swallows
it); the worker then answers and takes the next call at once. The pool kills a worker whose
task does not stop within its grace time.
"""

from __future__ import annotations

import gc
import importlib
import os
import pickle
import signal
import socket
import sys
import threading
import traceback

from service import progress
from service.progress import recv_frame, send_frame


def silence_stdout() -> None:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)
    sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (open for the process's life)


def die_with_parent(parent: int | None) -> None:
    """Be killed when the parent dies, and exit now if ``parent`` (its pid; None: not checked) is
    already gone. (Not "the parent is pid 1": in a container the service itself is pid 1.)"""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if parent is not None and os.getppid() != parent:  # reparented: the parent died while we started
        os._exit(1)


#: what a worker imports before it says it is ready: the endpoints and parsers a call's pickle
#: names, and the solvers
READY = ("service.runtime.dispatch", "service.runtime.calls")

#: what a worker's calls need: :data:`READY`, POT (1.5 s of imports, 0.8 s of them scipy.stats),
#: the compiled kernels (loading them, or compiling, is their import: numba first) and the static
#: engine's sub-cell probe (scipy.interpolate: 0.17 s at its first use). In steps of under a
#: second: the zygote serves its first request between two
PRELOAD = (*READY, "scipy.stats", "ot", "numba", "ocp.geodesic.kernels", "ocp.static.bfm", "scipy.interpolate")


def preload(names: tuple[str, ...] = PRELOAD) -> None:
    """Import ``names``, running none of them (what the zygote does before it forks: no thread
    may exist then)."""
    for name in names:
        importlib.import_module(name)


def _import_pot() -> None:
    import ot  # noqa: F401

    gc.freeze()  # its objects too, out of the collector's sweeps


def main(fd: int, nice: int = 0, warm: bool = True, parent: int | None = None) -> None:
    die_with_parent(parent)
    silence_stdout()
    sock = socket.socket(fileno=fd)
    progress.channel = sock
    preload(READY)  # what a call's pickle names (0.3 s at its first call otherwise), and the solvers
    from service.runtime.calls import run_checked
    from service.runtime.cores import apply_threads

    if warm:
        preload()  # POT and the compiled kernels too, before "ready" (forked: already imported)
        from ocp import warm_up

        warm_up()  # a tiny solve: what a first solve starts (numba's threads) is started
    else:
        threading.Thread(target=_import_pot, name="import POT", daemon=True).start()

    # the imported solvers (casadi, scipy, POT: ~10⁶ objects) live as long as the worker: keep
    # them out of the cyclic collector's full sweeps, which otherwise pause a call for 10s of ms
    gc.collect()
    gc.freeze()
    if nice:  # only now: a start at low priority beside busy processes would take minutes
        os.nice(nice)
    try:
        send_frame(sock, ("ready", os.getpid()))
    except ConnectionError:  # the pool stopped waiting for this start (the service stops)
        return
    while True:
        try:
            data = recv_frame(sock)
        except (EOFError, ConnectionError):
            return
        task_id = None
        try:
            frame = pickle.loads(data)
            if frame[0] == "cancel":  # for a task that has already ended
                progress.cancelled.discard(frame[1])
                continue
            if frame[0] == "threads":  # a new share of the cores for a task that has already ended
                continue
            _, task_id, fn, args, threads = frame
            if threads != progress.threads:
                apply_threads(threads)
                progress.threads = threads
            progress.task, progress.last_sent = task_id, 0.0
            result = run_checked(fn, args)
            reply: tuple = ("ok", task_id, result)
        except BaseException as exc:
            reply = ("error", task_id, exc, traceback.format_exc())
        finally:
            progress.task = None
            progress.cancelled.discard(task_id)
        try:
            send_frame(sock, reply)
        except ConnectionError:  # the pool has gone (the service stops): nobody to answer
            return
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            send_frame(sock, ("error", task_id, RuntimeError(f"unpicklable reply: {exc!r}"), traceback.format_exc()))


if __name__ == "__main__":
    main(
        int(sys.argv[1]),
        int(sys.argv[2]) if len(sys.argv) > 2 else 0,
        sys.argv[3:4] != ["0"],
        int(sys.argv[4]) if len(sys.argv) > 4 else None,
    )
