"""Threads that follow the load: the static engine's 1024² cases through the service, alone and two
at once, at the default (the running solves share the cores) and as before (one thread a solve).

    python bench/threads.py

One table from one run (a TestClient app with 2 batch workers, densities sent as base64): the
solve's own seconds (``convergence.seconds``) of split and disk → ring alone, then of two splits
submitted together, for ``DENSITRACK_BLAS_THREADS`` 0 (the default: all cores, shared) and 1.
"""

from __future__ import annotations

import base64
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import machine, table
from static import large_cases


def encoded(a: np.ndarray) -> dict:
    data = np.ascontiguousarray(a, dtype="<f8")
    return {"dtype": "float64", "shape": list(a.shape), "data": base64.b64encode(data.tobytes()).decode()}


def main() -> None:
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    g = {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "shape": [1024, 1024]}
    bodies = {
        name: {
            "source": {"kind": "grid", "grid": g, "values": encoded(a)},
            "target": {"kind": "grid", "grid": g, "values": encoded(b)},
            "method": "static",
            "frames": [0.5],
        }
        for name, _, a, b in large_cases(1024)
    }
    rows = []
    for threads in (0, 1):
        with TestClient(create_app(Settings(workers=2, blas_threads=threads))) as c:

            def solve(name: str) -> float:
                r = c.post("/v1/transport/geodesic", json=bodies[name])
                r.raise_for_status()
                return r.json()["convergence"]["seconds"]

            solve("disk → ring")  # the workers' first solve compiles nothing, but warms their caches
            alone = {name: solve(name) for name in bodies}
            together: list[float] = []
            calls = [threading.Thread(target=lambda out=together: out.append(solve("split"))) for _ in range(2)]
            t0 = time.perf_counter()
            for t in calls:
                t.start()
            for t in calls:
                t.join()
            label = "0 (default: all cores, shared)" if threads == 0 else "1 (before: one a solve)"
            rows.append(
                [
                    label,
                    f"{alone['split']:.2f}",
                    f"{alone['disk → ring']:.2f}",
                    " and ".join(f"{s:.2f}" for s in sorted(together)),
                    f"{time.perf_counter() - t0:.1f}",
                ]
            )
    print(machine())
    print(
        table(
            [
                "DENSITRACK_BLAS_THREADS",
                "split alone, s",
                "disk → ring alone, s",
                "two splits at once, s each",
                "wall, s",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
