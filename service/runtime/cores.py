"""The CPUs the running solves share: each gets an equal share of ``cores`` threads (numba's, and
BLAS's and OpenMP's), re-shared whenever a solve starts or ends.

A lone solve on an idle service uses every core; two solves on two cores one each, never three
threads on two cores. The pools (:mod:`service.runtime.pool`) of the lanes whose solves are long
enough to use threads (quick and batch) hold one :class:`CoreShare` between them: a task's call
frame carries its share, and a running task whose share changes is sent ``("threads", task, n)``,
which its worker applies at the solver's next progress report (:mod:`service.progress`).
"""

from __future__ import annotations

from collections.abc import Callable


class CoreShare:
    """``cores`` threads shared equally by the running tasks (at least one each)."""

    def __init__(self, cores: int) -> None:
        self.cores = max(1, cores)
        self._running: dict[int, tuple[int, Callable[[int], None]]] = {}

    def share(self, running: int | None = None) -> int:
        """Threads of each of ``running`` tasks (by default those running now)."""
        n = len(self._running) if running is None else running
        return max(1, self.cores // max(1, n))

    def start(self, key: int, tell: Callable[[int], None]) -> int:
        """A task starts: its threads; the others are told theirs by ``tell`` when they change."""
        threads = self.share(len(self._running) + 1)
        self._running[key] = (threads, tell)
        self._reshare()
        return threads

    def end(self, key: int) -> None:
        """A task has ended (or was abandoned): the others get its threads."""
        if self._running.pop(key, None) is not None:
            self._reshare()

    def _reshare(self) -> None:
        threads = self.share()
        for key, (had, tell) in list(self._running.items()):
            if had != threads:
                self._running[key] = (threads, tell)
                tell(threads)


def apply_threads(threads: int) -> None:
    """In a worker: use ``threads`` threads in numba's parallel kernels and in BLAS/OpenMP (at
    most what the worker was started with)."""
    import sys

    if "numba" in sys.modules:  # (imported by every solver worker; not by a test's bare process)
        from numba import config, set_num_threads

        set_num_threads(max(1, min(threads, int(getattr(config, "NUMBA_NUM_THREADS", 1)))))
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=max(1, threads))


def threads_now() -> tuple[int, int]:
    """This process's thread counts: numba's (for its parallel kernels) and BLAS's (the largest
    of its libraries')."""
    from numba import get_num_threads
    from threadpoolctl import threadpool_info

    blas = [lib["num_threads"] for lib in threadpool_info() if lib.get("user_api") == "blas"]
    return get_num_threads(), max(blas, default=1)
