"""Solver worker processes: every solve runs here, never on the event loop.

A :class:`SolverPool` owns a spawn-started :class:`~concurrent.futures.ProcessPoolExecutor`
(CasADi and BLAS state are not fork-safe). BLAS/OpenMP threads per worker are bounded by
environment variables the children inherit. A crashed worker breaks the executor; the pool
replaces it and the request that met the crash gets 503 with ``Retry-After``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import glob
import logging
import math
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

import numpy as np

from ocp.errors import DomainError

from .problems import ServiceUnavailable

log = logging.getLogger("densitrack")

BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def _all_finite(value: Any) -> bool:
    if isinstance(value, np.ndarray):
        return bool(np.all(np.isfinite(value))) if value.dtype.kind in "fc" else True
    if isinstance(value, float):
        return math.isfinite(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return all(_all_finite(getattr(value, f.name)) for f in dataclasses.fields(value))
    if isinstance(value, (list, tuple)):
        return all(_all_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_all_finite(v) for v in value.values())
    return True


OVERFLOW = (
    "the computation overflowed or lost all precision (non-finite intermediate or result); "
    "the input's magnitudes are too extreme, rescale them"
)


def run_checked(fn: Callable[..., Any], args: tuple) -> Any:
    """Run ``fn(*args)`` in a worker; results with NaN or ∞ become a :class:`DomainError`.

    Floating-point overflow comes from input of extreme magnitude (coordinates of 1e200,
    say), which the schema cannot refuse on its own; saying so beats returning NaN.
    """
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            result = fn(*args)
    except np.linalg.LinAlgError as exc:  # eigen/SVD routines meet inf or NaN from an overflow
        raise DomainError(f"{OVERFLOW} ({exc})") from None
    if not _all_finite(result):
        raise DomainError(OVERFLOW)
    return result


def _ping() -> int:
    import ocp.distances  # noqa: F401  (warm the imports)
    import ocp.feedback  # noqa: F401

    return os.getpid()


def solver_versions() -> dict[str, str]:
    """Versions of the numerical back ends, as installed in the worker processes."""
    import casadi
    import osqp
    import ot
    import scipy

    libs = sorted(glob.glob(os.path.join(os.path.dirname(casadi.__file__), "libipopt.so.*.*.*")))
    ipopt = libs[-1].rsplit("libipopt.so.", 1)[1] if libs else ("bundled" if casadi.has_nlpsol("ipopt") else "missing")
    return {
        "casadi": casadi.__version__,
        "ipopt": ipopt,
        "osqp": osqp.__version__,
        "pot": ot.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }


class SolverPool:
    def __init__(self, workers: int, blas_threads: int) -> None:
        self.workers, self.blas_threads = workers, blas_threads
        self._executor: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def _make(self) -> ProcessPoolExecutor:
        for name in BLAS_ENV:  # inherited by the spawned children
            os.environ[name] = str(self.blas_threads)
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))

    def executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._executor is None:
                self._executor = self._make()
            return self._executor

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._executor is broken:
                log.warning("a solver worker died; replacing the pool")
                broken.shutdown(wait=False, cancel_futures=True)
                self._executor = self._make()

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        executor = self.executor()
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(executor, run_checked, fn, args)
        except BrokenProcessPool:
            self._replace(executor)
            raise ServiceUnavailable("a solver worker stopped unexpectedly and is being replaced; retry") from None

    async def warm_up(self) -> None:
        """Start every worker and import the solvers, so the first requests are not slow."""
        await asyncio.gather(*(self.run(_ping) for _ in range(self.workers)))

    def close(self) -> None:
        with self._lock:
            if self._executor is not None:
                self._executor.shutdown(wait=True, cancel_futures=True)
                self._executor = None
