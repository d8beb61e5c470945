"""The solver pool: results, errors, and recovery from a worker killed mid-task."""

from __future__ import annotations

import asyncio
import math
import operator
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ocp.errors import DomainError
from service.runtime.pool import RemoteError, SolverPool, WorkerLost
from tests.conftest import start_bound


def run(coro):
    return asyncio.run(coro)


def test_results_errors_and_overflow_guard():
    async def scenario():
        pool = SolverPool(2)
        try:
            assert await pool.run(operator.add, 2, 3) == 5
            results = await asyncio.gather(*(pool.run(math.factorial, n) for n in range(20)))
            assert results == [math.factorial(n) for n in range(20)]
            with pytest.raises(RemoteError, match="ZeroDivisionError"):
                await pool.run(operator.truediv, 1, 0)
            with pytest.raises(DomainError, match="rescale"):
                await pool.run(np.exp, np.array([1e3]))  # overflows to inf
            with pytest.raises(RemoteError, match="pickle"):
                await pool.run(operator.add, lambda: 0, 1)  # a lambda cannot be sent
            assert await pool.run(operator.add, 1, 1) == 2
            await pool.start()  # the second worker may still have been starting (the pool serves meanwhile)
            assert pool.alive == 2 and pool.restarts == 0
        finally:
            await pool.close()

    run(scenario())


CRASH = [sys.executable, "-c", "import os; os.kill(os.getpid(), 11)"]


@pytest.mark.parametrize(
    ("command", "stands_in", "pool", "last"),
    [
        (
            "worker_command",
            lambda fd, nice, warm: CRASH,
            {"start_method": "spawn"},
            r"batch worker \d+ exited while starting",
        ),
        # a thread count of its own: a zygote never started before in this process
        (
            "zygote_command",
            lambda fd: CRASH,
            {"start_method": "fork", "blas_threads": 4},
            r"the worker zygote \d+ exited",
        ),
    ],
    ids=["spawned", "zygote"],
)
def test_a_start_that_dies_is_retried_and_said_in_warming(monkeypatch, command, stands_in, pool, last):
    """/readyz's ``warming`` says how many starts failed and why (a worker, or the zygote, killed
    by a signal as it loads, as a corrupt compiled cache once did): a start that cannot succeed
    is told, not only waited for."""
    from service.runtime import launch

    monkeypatch.setattr(launch, command, stands_in)

    async def scenario():
        lane = SolverPool(1, name="batch", **pool)
        lane.begin()
        try:
            t0 = time.monotonic()
            while lane.failed_starts < 2 and time.monotonic() - t0 < start_bound():
                await asyncio.sleep(0.02)
            assert lane.failed_starts >= 2 and not lane.started
            assert lane.warming is not None and lane.warming.startswith("batch: 0 of 1 workers up; ")
            assert re.search(rf"\d+ starts failed, the last: {last} \(killed by SIGSEGV\)$", lane.warming)
        finally:
            await lane.close()

    run(scenario())


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_a_worker_killed_mid_task_fails_that_task_and_is_replaced(start_method):
    async def scenario():
        pool = SolverPool(1, start_method=start_method)
        try:
            await pool.start()
            (pid,) = pool._live
            task = asyncio.create_task(pool.run(time.sleep, 30))
            await asyncio.sleep(0.5)
            os.kill(pid, signal.SIGKILL)
            with pytest.raises(WorkerLost, match="exit code -9"):
                await asyncio.wait_for(task, 10)
            assert await asyncio.wait_for(pool.run(operator.mul, 6, 7), 60) == 42
            assert pool.restarts == 1 and pool.alive == 1 and pid not in pool._live
        finally:
            await pool.close()

    run(scenario())


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_workers_print_nothing_to_the_services_stdout(capfd, start_method):
    async def scenario():
        pool = SolverPool(1, start_method=start_method)
        try:
            await pool.run(os.system, "echo from-a-worker")  # a child writing to fd 1
            await pool.run(print, "printed-in-a-worker")
        finally:
            await pool.close()

    run(scenario())
    out = capfd.readouterr().out
    assert "from-a-worker" not in out and "printed-in-a-worker" not in out


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_blas_threads_are_bounded_in_workers(start_method):
    async def scenario():
        pool = SolverPool(1, blas_threads=2, start_method=start_method)  # not the tests' own 1: the pool sets it
        try:
            return await pool.run(os.getenv, "OPENBLAS_NUM_THREADS"), await pool.run(os.getenv, "NUMBA_NUM_THREADS")
        finally:
            await pool.close()

    assert run(scenario()) == ("2", "2")


def test_workers_are_recycled_after_max_tasks_and_the_queue_is_bounded():
    from service.runtime.pool import QueueFull

    async def scenario():
        pool = SolverPool(1, max_tasks=2, max_pending=1)
        try:
            await pool.start()
            (first,) = pool._live
            pids, slowest = [], 0.0
            deadline = time.monotonic() + 30
            while len(set(pids)) < 3 and time.monotonic() < deadline:  # the third worker has served
                t0 = time.perf_counter()
                pids.append(await pool.run(os.getpid))
                slowest = max(slowest, time.perf_counter() - t0)
                await asyncio.sleep(0.01)
            # the old worker serves on while its successor starts: no task waits for it
            assert pool.recycled == 2 and len(set(pids)) == 3 and pids[:2] == [first, first]
            assert slowest < 0.5 and pool.restarts == 0 and pool.alive >= 1
            running = asyncio.create_task(pool.run(time.sleep, 0.5))
            await asyncio.sleep(0.1)  # the worker has taken it
            waiting = asyncio.create_task(pool.run(operator.add, 1, 2))
            await asyncio.sleep(0)
            with pytest.raises(QueueFull, match="limit 1"):
                await pool.run(operator.add, 2, 2)
            assert await pool.run(operator.add, 3, 3, bounded=False) == 6  # accepted work is not refused
            assert await waiting == 3 and await running is None
        finally:
            await pool.close()

    run(scenario())


def test_a_cancelled_queued_task_never_runs():
    async def scenario():
        pool = SolverPool(1)
        try:
            await pool.start()
            first = asyncio.create_task(pool.run(time.sleep, 0.5))
            await asyncio.sleep(0.1)
            second = asyncio.create_task(pool.run(os.getpid))
            started = []
            third = asyncio.create_task(pool.run(operator.add, 1, 1, on_start=lambda: started.append(1)))
            await asyncio.sleep(0)
            third.cancel()
            with pytest.raises(asyncio.CancelledError):
                await third
            await first, await second
            assert started == [] and pool.kills == 0
        finally:
            await pool.close()

    run(scenario())


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_a_niced_worker_serves_at_its_lower_priority(start_method):
    """(It lowers it once ready: its start is not starved by busy processes beside it.)"""

    async def scenario():
        pool = SolverPool(1, nice=7, start_method=start_method)
        try:
            await pool.start()
            (pid,) = pool._live
            assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0) + 7
            assert await pool.run(operator.add, 1, 2) == 3
        finally:
            await pool.close()

    run(scenario())


PID_1 = """
import asyncio, operator, os, sys
from service.runtime.pool import SolverPool

async def main():
    pool = SolverPool(1, start_method=sys.argv[1])
    try:
        answer = asyncio.ensure_future(pool.run(operator.add, 1, 2))
        while not answer.done() and not pool.failed_starts:  # a failed start says why at once
            await asyncio.sleep(0.02)
        print(os.getpid(), answer.result() if answer.done() else pool.warming)
    finally:
        await pool.close()

asyncio.run(main())
"""


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_workers_start_under_a_service_that_is_pid_1_as_in_a_container(start_method):
    """The image runs ``densitrack serve`` as pid 1: a worker whose parent is pid 1 has not lost
    its parent (it once took that for its parent's death and exited: no worker ever started)."""
    unshare = shutil.which("unshare")
    namespace = [unshare, "-pf", "--mount-proc"] if unshare else []
    if not namespace or subprocess.run([*namespace, "true"], check=False, capture_output=True).returncode:
        pytest.skip("no new PID namespace here (unshare needs root or user namespaces)")
    done = subprocess.run(
        [*namespace, sys.executable, "-c", PID_1, start_method],
        check=False,
        capture_output=True,
        text=True,
        timeout=start_bound(),
    )
    assert done.stdout.split() == ["1", "3"], done.stdout + done.stderr[-3000:]


def test_a_ray_join_that_fails_is_tried_again_in_the_background(monkeypatch):
    """The batch lane on Ray joins by itself after failed joins (Ray Client's per-client server
    can fail to start), and /readyz's warming says meanwhile how many failed and why."""
    from service.runtime import ray_executor

    seen: list[str | None] = []

    def init(self):  # Ray's connection, failing twice with a Ray Client error's shape
        seen.append(self.warming)
        if len(seen) <= 2:
            raise ConnectionError(
                "Initialization failure from server:\nTraceback (most recent call last):\n"
                "RuntimeError: Starting Ray client server failed.\n"
            )

    async def no_poll(self):
        await asyncio.Event().wait()

    monkeypatch.setattr(ray_executor.RayExecutor, "_init", init)
    monkeypatch.setattr(ray_executor.RayExecutor, "_poll", no_poll)
    monkeypatch.setattr(ray_executor, "JOIN_PAUSE", 0.01)

    async def scenario():
        executor = ray_executor.RayExecutor("ray://127.0.0.1:1", 1.0, 1)
        executor.begin()
        try:
            t0 = time.monotonic()
            while not executor.started and time.monotonic() - t0 < start_bound():
                await asyncio.sleep(0.01)
            assert executor.started and executor.warming is None
        finally:
            await executor.close()
        return executor

    executor = run(scenario())
    reason = "RuntimeError: Starting Ray client server failed."
    assert executor.failed_joins == 2 and executor.last_join_failure == reason
    assert seen == [
        "batch: joining Ray",
        f"batch: joining Ray; 1 joins failed, the last: {reason}",
        f"batch: joining Ray; 2 joins failed, the last: {reason}",
    ]


def test_the_running_solves_share_the_cores_equally_and_are_told_when_it_changes():
    from service.runtime.cores import CoreShare

    told: dict[str, list[int]] = {"a": [], "b": [], "c": []}
    share = CoreShare(4)
    assert share.start(1, told["a"].append) == 4
    assert share.start(2, told["b"].append) == 2 and told["a"] == [2]
    assert share.start(3, told["c"].append) == 1 and told == {"a": [2, 1], "b": [1], "c": []}
    share.end(2)
    assert told == {"a": [2, 1, 2], "b": [1], "c": [2]}
    share.end(2)  # (an abandoned task ends once)
    share.end(1)
    share.end(3)
    assert share.start(4, told["a"].append) == 4 and CoreShare(1).start(1, print) == 1


def test_a_lone_solve_takes_every_core_and_a_second_one_half():
    """Two pools sharing two cores: a call alone runs on two numba and BLAS threads; one that starts
    while another runs on one (and the running one is told its new share)."""
    from service.runtime.cores import CoreShare, threads_now

    async def scenario():
        cores = CoreShare(2)
        a = SolverPool(1, blas_threads=2, cores=cores, cancel_grace=0.1)
        b = SolverPool(1, blas_threads=2, cores=cores)
        try:
            alone = await b.run(threads_now)
            # a call that runs until it is cancelled (no wall-clock assumption: it holds its share
            # for as long as the other call takes, however busy the machine)
            holding = asyncio.create_task(a.run(time.sleep, 3600))
            while a.busy == 0:
                await asyncio.sleep(0.01)
            beside = await b.run(threads_now)
            holding.cancel()  # time.sleep reports no progress: its worker is killed, its share freed
            while a.busy:
                await asyncio.sleep(0.01)
            after = await b.run(threads_now)
            return alone, beside, after
        finally:
            await a.close()
            await b.close()

    assert run(scenario()) == ((2, 2), (1, 1), (2, 2))


def test_pipelined_calls_with_large_arguments_and_answers_do_not_deadlock():
    """Calls sent to a worker in one write while it answers the first: the pool reads the answers
    while it is still writing the later calls (a 10 MB identify request parsed beside another
    once filled both sockets' buffers: the worker blocked sending, the pool writing)."""

    async def scenario():
        pool = SolverPool(1, pipeline=4, warm=False)
        try:
            payloads = [bytes([k]) * 8_000_000 for k in range(3)]
            return await asyncio.wait_for(asyncio.gather(*(pool.run(bytes.upper, p) for p in payloads)), 60)
        finally:
            await pool.close()

    assert [len(r) for r in run(scenario())] == [8_000_000] * 3
