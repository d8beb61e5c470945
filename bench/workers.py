"""Solver workers: forked from the zygote against spawned as fresh interpreters, and numba's
threading layers (what a forked worker may use) on the static engine.

    python bench/workers.py

1. Worker starts: a pool of 3 workers started from nothing (a forked pool's first start includes
   the zygote's imports), then a second pool of 3 in the same process: wall seconds until every
   worker is up, and CPU seconds the starts cost (the workers' own at ready, and the zygote's).
2. The static engine (split and disk → ring at 256², the bench cases) with each threading layer
   at 1 and 2 threads, each in a fresh process: OpenMP (numba's default, which a forked child
   cannot use), TBB (what forked workers take) and numba's work queue (the fallback without TBB).
   The fastest of 5 solves.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time

from _harness import machine, table

from service.runtime.launch import zygote_for
from service.runtime.pool import SolverPool

TICKS = os.sysconf("SC_CLK_TCK")

LAYER_PROBE = """
import json, os, sys, time
if os.environ["NUMBA_THREADING_LAYER"] == "tbb":
    from service.runtime.zygote import _load_tbb
    _load_tbb()
from ocp.static import StaticSolver, StaticTransportProblem, warm_up
from tests.cases import geodesic_case
warm_up()
out = {}
for name in ("split", "disk_ring"):
    problem = StaticTransportProblem(*geodesic_case(name, 256, 2))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        StaticSolver()(problem)
        best = min(best, time.perf_counter() - t0)
    out[name] = best
import numba
out["layer"] = numba.threading_layer()
print(json.dumps(out))
"""


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


async def pool_start(start_method: str) -> tuple[float, float]:
    t0 = time.perf_counter()
    pool = SolverPool(3, start_method=start_method)
    await pool.start()
    wall = time.perf_counter() - t0
    cpu = sum(cpu_seconds(pid) for pid in pool._live)
    await pool.close()
    return wall, cpu


async def starts() -> list[list]:
    rows = []
    for method in ("spawn", "fork"):
        for which in ("first", "second"):
            wall, cpu = await pool_start(method)
            zygote = zygote_for(1)
            extra = f" + zygote {cpu_seconds(zygote.pid):.2f}" if method == "fork" and which == "first" else ""
            rows.append([method, f"{which} pool of 3", f"{wall:.3f}", f"{cpu:.2f}{extra}"])
    return rows


def layers() -> list[list]:
    rows = []
    for threads in (1, 2):
        for layer in ("omp", "tbb", "workqueue"):
            env = {**os.environ, "NUMBA_THREADING_LAYER": layer, "NUMBA_NUM_THREADS": str(threads)}
            env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
            done = subprocess.run(
                [sys.executable, "-c", LAYER_PROBE], env=env, capture_output=True, text=True, check=True
            )
            out = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append([out["layer"], threads, f"{out['split']:.3f}", f"{out['disk_ring']:.3f}"])
    return rows


def main() -> None:
    print(f"machine: {machine()}")
    print(table(["start", "what", "seconds until all up", "CPU seconds of the workers"], asyncio.run(starts())))
    print()
    print(table(["threading layer", "threads", "split 256² s", "disk → ring 256² s"], layers()))


if __name__ == "__main__":
    main()
