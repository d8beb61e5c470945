"""Workers forked from the zygote: one process imports the solvers, forks them, reports their exits."""

from __future__ import annotations

import asyncio
import contextlib
import operator
import os
import signal
import time

import numba
import numpy as np
import pytest

from ocp.static import kernels
from ocp.static.bfm import _Grid
from service.runtime.launch import zygote_for
from service.runtime.pool import SolverPool, WorkerLost
from tests.cases import geodesic_case
from tests.conftest import start_bound


def run(coro):
    return asyncio.run(coro)


def parent_of(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def threads_of(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def test_the_workers_of_two_pools_are_children_of_one_zygote_that_forks_with_no_thread():
    """A thread of the zygote's would be missing in its children (a lock it held stays held): the
    zygote only imports, and every pool of the process (of one thread count) forks from it."""

    async def scenario():
        pools = [SolverPool(2, name="batch"), SolverPool(1, name="quick", nice=3)]
        try:
            for pool in pools:
                await pool.start()
            zygote = zygote_for(1)
            pids = [pid for pool in pools for pid in pool._live]
            assert len(pids) == 3 and {parent_of(pid) for pid in pids} == {zygote.pid}
            assert threads_of(zygote.pid) == 1
            assert parent_of(zygote.pid) == os.getpid()
            assert await pools[1].run(os.getpriority, os.PRIO_PROCESS, 0) == os.getpriority(os.PRIO_PROCESS, 0) + 3
            # numba's fork-safe layer (TBB, a dependency here): GNU OpenMP would end the child
            assert await pools[0].run(numba.threading_layer) == "tbb"
            assert await pools[0].run(operator.add, 2, 3) == 5
        finally:
            for pool in pools:
                await pool.close()

    run(scenario())


def loaded(pid: int, library: str) -> bool:
    with open(f"/proc/{pid}/maps") as f:
        return library in f.read()


def test_the_zygote_forks_its_first_cold_worker_before_it_imports_the_rest():
    """The proof of readiness (a worker that is not warm, which ``densitrack serve`` asks for
    before it imports its app) is forked once the zygote has imported what a worker needs to be
    ready; the rest (numba's LLVM among it) the zygote imports at its next request, before it
    forks a warm worker."""

    async def scenario():
        cold, warm = SolverPool(1, blas_threads=5, warm=False), SolverPool(1, blas_threads=5)
        try:
            await cold.start()  # a zygote of its own (thread count 5), started by this request
            zygote = zygote_for(5)
            (early,) = cold._live
            assert parent_of(early) == zygote.pid
            assert not loaded(zygote.pid, "llvmlite") and not loaded(early, "llvmlite")
            assert await cold.run(operator.add, 2, 3) == 5
            await warm.start()
            assert loaded(zygote.pid, "llvmlite") and threads_of(zygote.pid) == 1
            assert await warm.run(numba.threading_layer) == "tbb"
        finally:
            for pool in (cold, warm):
                await pool.close()

    run(scenario())


def test_a_forked_worker_runs_a_parallel_kernel_on_two_threads_as_a_spawned_one_does():
    """With two threads a forked worker runs the static engine's parallel Legendre transform (on
    TBB; a spawned one on OpenMP) and gets what the test's own process gets."""
    g = _Grid(geodesic_case("split", 128, 2)[0])
    u = np.random.default_rng(7).normal(size=g.shape) + g.half_sq  # convex plus noise
    args = (u.ravel(), g.shape_arr, g.axes_flat, g.offsets)
    here = kernels.legendre(*args, 1)

    async def scenario(start_method: str):
        pool = SolverPool(1, blas_threads=2, start_method=start_method)
        try:
            conjugate = await pool.run(kernels.legendre, *args, 2)
            return await pool.run(numba.threading_layer), await pool.run(numba.get_num_threads), conjugate
        finally:
            await pool.close()

    forked, spawned = run(scenario("fork")), run(scenario("spawn"))
    assert forked[:2] == ("tbb", 2) and spawned[:2] == ("omp", 2)
    np.testing.assert_allclose(forked[2], here, rtol=1e-14)
    np.testing.assert_allclose(spawned[2], here, rtol=1e-14)


def test_a_zygote_killed_takes_its_workers_and_the_pool_starts_a_new_one():
    async def scenario():
        pool = SolverPool(1, blas_threads=3)  # a zygote of its own (thread count 3)
        try:
            await pool.start()
            zygote = zygote_for(3)
            first, starts = zygote.pid, zygote.starts
            (worker,) = pool._live
            task = asyncio.create_task(pool.run(time.sleep, 30))
            await asyncio.sleep(0.2)
            os.kill(first, signal.SIGKILL)
            with pytest.raises(WorkerLost, match="exit code -9"):
                await asyncio.wait_for(task, start_bound())
            assert await asyncio.wait_for(pool.run(os.getppid), start_bound()) == zygote.pid
            assert zygote.pid != first and zygote.starts == starts + 1
            assert worker not in pool._live and pool.restarts == 1
        finally:
            await pool.close()

    run(scenario())


def _sockets_of(pid: int) -> set[str]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:"):
                out.add(target)
    return out


def test_no_worker_holds_a_siblings_socket_and_a_killed_one_is_seen_dead():
    """Workers asked for while the zygote imports are forked together: each closes the sockets
    the zygote holds for the others. (One that kept a sibling's open kept that sibling's socket
    alive after it was killed: the pool never read the end of its answer, and its lane hung.)"""

    async def scenario():
        pool = SolverPool(3, blas_threads=5)  # a zygote of its own, asked for three workers at once
        try:
            await pool.start()
            pids = list(pool._live)
            held = [_sockets_of(pid) for pid in pids]
            for i in range(len(held)):
                for j in range(i + 1, len(held)):
                    assert not held[i] & held[j], (pids[i], pids[j], held[i] & held[j])
            task = asyncio.create_task(pool.run(time.sleep, 30))
            t0 = time.monotonic()
            while not any(w.current is not None for w in pool._live.values()):
                assert time.monotonic() - t0 < start_bound()
                await asyncio.sleep(0.01)
            busy = next(w for w in pool._live.values() if w.current is not None)
            os.kill(busy.pid, signal.SIGKILL)
            with pytest.raises(WorkerLost, match="exit code -9"):
                await asyncio.wait_for(task, start_bound())
        finally:
            await pool.close()

    run(scenario())
