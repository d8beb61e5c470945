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
import types
from collections.abc import Callable, Iterator

import numpy as np
from numba import config, njit

try:
    import fcntl
except ImportError:  # not POSIX: numba's cache is used unlocked
    fcntl = None  # type: ignore[assignment]

__all__ = ["CACHE", "compile_threaded", "kernel", "threaded_kernel"]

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


#: the threaded builds not compiled yet (:func:`compile_threaded`)
_PENDING: list[Callable[[], object]] = []


def threaded_kernel(signatures: list[str], threaded: list[str], **options) -> Callable[[Callable], Callable]:
    """A kernel whose last argument is its thread count, compiled sequentially (prange as range)
    for ``signatures`` now, and with numba's ``parallel=True`` (its prange loops shared among
    threads) for ``threaded`` — those a solver's iterations call (not float64, the precision of a
    solver's returned iterate) — at its first call with more than one thread, or by
    :func:`compile_threaded` (the image's build does it). A call with one thread, or of float64
    arrays, takes the sequential build: a parallel region costs microseconds to start even on one
    thread. A parallel signature takes several times a sequential one to compile (the geodesic
    kernels' threaded builds: 19 s on 2 cores), which an environment that never runs a solve on
    several threads — the test suite, a fresh virtualenv's smoke test — need not pay. Returns a
    function that picks by its first argument's dtype and the thread count; ``.dispatchers()``
    gives both builds (compiling the threaded one)."""

    def compile_now(fn: Callable) -> Callable:
        sequential = kernel(signatures, **options)(fn)
        built: list[Callable] = []

        def parallel() -> Callable:
            if not built:
                # a twin of its own name: numba's cache keys a build by name and signature, not by
                # its flags, and the sequential build's float32 code would be loaded for this one
                twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
                twin.__qualname__ = f"{fn.__qualname__}.threaded"
                built.append(kernel(threaded, parallel=True, **options)(twin))
            return built[0]

        def call(first, *args):
            build = parallel() if args[-1] > 1 and first.dtype != np.float64 else sequential
            return build(first, *args)

        call.__name__, call.__qualname__, call.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
        call.__module__ = fn.__module__
        call.dispatchers = lambda: (parallel(), sequential)  # type: ignore[attr-defined]
        _PENDING.append(parallel)
        return call

    return compile_now


def compile_threaded() -> None:
    """Compile (or load from the cache) every threaded build declared so far."""
    for build in _PENDING:
        build()
