"""The solver worker process: ``python -P -m service.worker FD``.

Reads calls from the socket ``FD`` and answers each with its result or its exception,
as length-prefixed pickle frames (see :mod:`service.workers` for the other side). The
worker's standard output is /dev/null at the file-descriptor level, so nothing a solver
prints (IPOPT's banner, say) can reach the service's output; its standard error is the
service's, for tracebacks.

Frames to the worker: ``(task_id, fn, args)``. Frames from it: ``("ready", pid)`` once,
then per task ``("progress", task_id, data)`` any number of times and one of
``("ok", task_id, result)`` or ``("error", task_id, exception, traceback_text)``.
"""

from __future__ import annotations

import os
import pickle
import socket
import struct
import sys
import traceback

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


_channel: socket.socket | None = None
_task: int | None = None


def report_progress(data: dict) -> None:
    """Send progress of the running task to the service (no-op outside a worker)."""
    if _channel is not None and _task is not None:
        send_frame(_channel, ("progress", _task, data))


def _silence_stdout() -> None:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)
    sys.stdout = open(os.devnull, "w")


def main(fd: int) -> None:
    global _channel, _task
    _silence_stdout()
    sock = socket.socket(fileno=fd)
    _channel = sock
    from service.calls import run_checked  # imports the solvers once, before "ready"

    send_frame(sock, ("ready", os.getpid()))
    while True:
        try:
            frame = recv_frame(sock)
        except (EOFError, ConnectionError):
            return
        task_id = None
        try:
            task_id, fn, args = pickle.loads(frame)
            _task = task_id
            result = run_checked(fn, args)
            reply = ("ok", task_id, result)
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller
            reply = ("error", task_id, exc, traceback.format_exc())
        finally:
            _task = None
        try:
            send_frame(sock, reply)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            send_frame(sock, ("error", task_id, RuntimeError(f"unpicklable reply: {exc!r}"), traceback.format_exc()))


if __name__ == "__main__":
    main(int(sys.argv[1]))
