"""Compiled kernels: numba functions declared with their signatures, compiled once per machine.

numba's on-disk cache (``cache=True``) keeps, per function, an index of its compiled signatures
and one data file per signature. Two processes that compile *different* signatures of one function
at the same time can both take the same data file for their own; a later process then loads one
signature's machine code for the other's arguments and dies of a segmentation fault. (Seen on a
fresh clone: the suite's two workers and their solver processes compiling at once, a kernel called
with and without its optional argument.) So every kernel here is declared by :func:`kernel` with
its signatures: numba compiles them when the kernel's module is imported and nothing later
(arguments of other types are a ``TypeError``, never a new specialisation), under a lock held
across the machine's processes, so that one process compiles while the others wait for it and
then load what it cached.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator

import numpy as np
from numba import config, njit

try:
    import fcntl
except ImportError:  # not POSIX: numba's cache is used unlocked
    fcntl = None  # type: ignore[assignment]

__all__ = ["CACHE", "kernel", "threaded_kernel"]

CACHE = True  # compiled once per machine (numba's on-disk cache beside the module, or NUMBA_CACHE_DIR)


@contextlib.contextmanager
def _machine_lock() -> Iterator[None]:
    """An exclusive lock on a file in the cache's directory (or the temporary one), for this
    user; released when the block ends or the process dies."""
    directory = getattr(config, "CACHE_DIR", "") or tempfile.gettempdir()
    try:
        os.makedirs(directory, exist_ok=True)  # NUMBA_CACHE_DIR, before numba's first write makes it
        fd = os.open(os.path.join(directory, f"densitrack-numba-{os.getuid()}.lock"), os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:  # no such place to write: compile unlocked, as numba alone would
        yield
        return
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def kernel(signatures: list[str], **options) -> Callable[[Callable], Callable]:
    """``njit(signatures, cache=True, nogil=True, **options)``, compiled (or loaded from the cache)
    now, under the machine-wide lock."""

    def compile_now(fn: Callable) -> Callable:
        with _machine_lock():
            return njit(signatures, cache=CACHE, nogil=True, **options)(fn)

    return compile_now


def threaded_kernel(signatures: list[str], threaded: list[str], **options) -> Callable[[Callable], Callable]:
    """A kernel whose last argument is its thread count, compiled sequentially (prange as range)
    for ``signatures`` and with numba's ``parallel=True`` (its prange loops shared among threads)
    for ``threaded``, those of them a solver's iterations call (not float64, the precision of a
    solver's returned iterate). A call with one thread, or of float64 arrays, takes the
    sequential one: a parallel region costs microseconds to
    start even on one thread, and a parallel signature several times a sequential one to compile
    (the geodesic kernels: 72 s with both precisions parallel on a fresh machine's first import).
    Returns a function that picks by its first argument's dtype and the thread count;
    ``.dispatchers`` holds both."""

    def compile_now(fn: Callable) -> Callable:
        parallel = kernel(threaded, parallel=True, **options)(fn)
        sequential = kernel(signatures, **options)(fn)

        def call(first, *args):
            return (parallel if args[-1] > 1 and first.dtype != np.float64 else sequential)(first, *args)

        call.__name__, call.__qualname__, call.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
        call.__module__ = fn.__module__
        call.dispatchers = (parallel, sequential)  # type: ignore[attr-defined]
        return call

    return compile_now
