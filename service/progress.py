"""How a running solve reports progress, and learns that it was cancelled.

A solver calls :func:`report_progress` now and then; in a worker process
(:mod:`service.runtime.worker`) that sends a progress frame to the service at most every
``PROGRESS_INTERVAL`` seconds and raises :class:`TaskCancelled` if the service has cancelled the
task; in a Ray task it goes to the task's sink; anywhere else it does nothing. A leaf: the
endpoints' solve functions import it, and so do the worker that sets its channel and the pool on
the other end of it, which speak its frames.

Frames are length-prefixed pickles. To the worker: ``("call", task_id, fn, args, threads)`` and
``("cancel", task_id)``. From it: ``("ready", pid)`` once, then per task ``("progress", task_id,
data)`` any number of times and one of ``("ok", task_id, result)`` or ``("error", task_id,
exception, traceback_text)``.
"""

from __future__ import annotations

import os
import pickle
import select
import socket
import struct
import time
from collections.abc import Callable

HEADER = struct.Struct("!I")


def send_frame(sock: socket.socket, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    sock.sendall(HEADER.pack(len(data)) + data)


def recv_exactly(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            raise EOFError
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def recv_frame(sock: socket.socket) -> bytes:
    (size,) = HEADER.unpack(recv_exactly(sock, HEADER.size))
    return recv_exactly(sock, size)


#: least seconds between two progress frames of one task (the cancel check runs every call)
PROGRESS_INTERVAL = 0.2


class TaskCancelled(BaseException):
    """The service cancelled the running task (raised at a progress report)."""


#: the worker's socket to the service, set by the worker at its start
channel: socket.socket | None = None
#: the id of the task running now
task: int | None = None
last_sent = 0.0
#: tasks the service has cancelled (read from the channel at each report)
cancelled: set[int] = set()
#: the threads the running task may use (its share of the cores; what the worker last applied)
threads = 0
#: where progress goes when the task runs elsewhere than in a pool worker (a Ray task)
sink: Callable[[dict], None] | None = None


def _poll_cancel() -> None:
    """Read every frame waiting on the channel (while a task runs only cancels and new shares of
    the cores arrive; a share is applied here, between two of the solver's steps)."""
    global threads  # noqa: PLW0603 (the worker's one thread count)
    assert channel is not None
    while select.select([channel], [], [], 0)[0]:
        frame = pickle.loads(recv_frame(channel))
        if frame[0] == "cancel":
            cancelled.add(frame[1])
        elif frame[0] == "threads" and frame[1] == task and frame[2] != threads:
            from service.runtime.cores import apply_threads

            apply_threads(frame[2])
            threads = frame[2]
    if task in cancelled:
        raise TaskCancelled(f"task {task} cancelled")


def report_progress(data: dict) -> None:
    """Send progress of the running task to the service (at most every
    ``PROGRESS_INTERVAL`` seconds) and raise :class:`TaskCancelled` if the service has
    cancelled it. A no-op outside a worker."""
    global last_sent  # noqa: PLW0603 (a worker process's one task state: module globals by design)
    now = time.monotonic()
    if sink is not None:
        if now - last_sent >= PROGRESS_INTERVAL:
            sink(data)
            last_sent = now
        return
    if channel is None or task is None:
        return
    try:
        if now - last_sent >= PROGRESS_INTERVAL:
            send_frame(channel, ("progress", task, data))
            last_sent = now
        _poll_cancel()
    except (BrokenPipeError, ConnectionError, EOFError):
        os._exit(0)  # the service closed the channel (shut down): nobody waits for the result
