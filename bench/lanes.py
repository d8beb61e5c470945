"""Small solves while long ones run: scheduling by estimated work (the lanes).

    python bench/lanes.py [--grid 128] [--repeat 3] [--single-lane]

One served densitrack with 2 batch workers. Two long geodesics (``--grid``², proximal, run as
synchronous requests, as any client may send them) occupy the batch lane; while both run, each
small request is sent ``--repeat`` times and timed from send to the end of its response:
a 100-sample Duffing propagate, a 16² geodesic and a Gaussian W₂, each kind on its own
connection at the same time, so each request meets the long ones. The same small requests are
timed first on the idle service: the reference. ``--single-lane`` sets the quick lane's cost
threshold to 0, so every solve that is not inline goes to the batch lane — the service as it was
before the lanes, measured in the same run.
"""

from __future__ import annotations

import argparse
import threading
import time

import httpx
from _harness import machine, served, table

from service.endpoints.modelling import DUFFING

SMALL = {
    "propagate, 100 samples": (
        "/v1/models/propagate",
        {
            "system": DUFFING,
            "initial": {"kind": "uniform", "lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
            "count": 100,
            "seed": 0,
            "times": [0.5 * j for j in range(1, 11)],
        },
    ),
    "geodesic 16²": (
        "/v1/transport/geodesic",
        {
            "source": {"kind": "gaussian", "mean": [-0.8, -0.8], "cov": [[0.1, 0.0], [0.0, 0.1]]},
            "target": {"kind": "gaussian", "mean": [0.8, 0.6], "cov": [[0.2, 0.05], [0.05, 0.1]]},
            "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [16, 16]},
            "frames": [0.5],
        },
    ),
    "Gaussian W₂": (
        "/v1/wasserstein",
        {
            "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
            "target": {"kind": "gaussian", "mean": [1.0, 2.0], "cov": [[2.0, 0.5], [0.5, 1.0]]},
        },
    ),
}


def long_geodesic(n: int) -> dict:
    return {
        "source": {"kind": "gaussian", "mean": [-0.8, -0.8], "cov": [[0.05, 0.0], [0.0, 0.05]]},
        "target": {"kind": "gaussian", "mean": [0.8, 0.6], "cov": [[0.1, 0.0], [0.0, 0.1]]},
        "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [n, n]},
        "frames": [0.5],
        "tolerance": 1e-6,
        "max_iterations": 3000,
    }


def timed(client: httpx.Client, path: str, body: dict) -> tuple[float, int]:
    t0 = time.perf_counter()
    r = client.post(path, json=body)
    return time.perf_counter() - t0, r.status_code


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--single-lane", action="store_true")
    args = ap.parse_args()
    env = {"DENSITRACK_QUICK_COST": 0} if args.single_lane else {}
    rows = []
    with served(workers=2, **env) as url, httpx.Client(base_url=url, timeout=600) as client:
        for path, body in SMALL.values():  # warm: the first call of a kind loads its code
            timed(client, path, body)
        idle = {
            name: min(timed(client, path, body)[0] for _ in range(args.repeat)) for name, (path, body) in SMALL.items()
        }
        long_results: list = []

        def run_long() -> None:
            with httpx.Client(base_url=url, timeout=1200) as c:
                long_results.append(timed(c, "/v1/transport/geodesic", long_geodesic(args.grid)))

        threads = [threading.Thread(target=run_long) for _ in range(2)]
        t_long = time.perf_counter()
        for t in threads:
            t.start()
        time.sleep(2.0)  # both long ones have reached their workers
        busy: dict[str, list] = {name: [] for name in SMALL}

        def run_small(name: str) -> None:  # each kind on its own connection, all at once
            path, body = SMALL[name]
            with httpx.Client(base_url=url, timeout=1200) as c:
                for _ in range(args.repeat):
                    busy[name].append(timed(c, path, body))

        smalls = [threading.Thread(target=run_small, args=(name,)) for name in SMALL]
        for t in smalls:
            t.start()
        for t in smalls:
            t.join()
        small_done = time.perf_counter() - t_long
        for t in threads:
            t.join()
        for name in SMALL:
            seconds = [s for s, _ in busy[name]]
            rows.append(
                [
                    name,
                    f"{idle[name]:.3f}",
                    f"{max(seconds):.3f}",
                    f"{sum(seconds) / len(seconds):.3f}",
                    ",".join(str(c) for _, c in busy[name]),
                ]
            )
    print(
        f"# {machine()}; 2 batch workers{' (quick lane off)' if args.single_lane else ''}; two {args.grid}² "
        f"geodesics running (synchronous): they answered {', '.join(f'{s:.1f} s ({c})' for s, c in long_results)} "
        f"after they were sent, the small ones were all answered {small_done:.1f} s after"
    )
    print(table(["request", "idle (s)", "while busy: max (s)", "mean (s)", "statuses"], rows))


if __name__ == "__main__":
    main()
