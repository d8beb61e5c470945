"""Closed-form latency while long solves run: the service stays responsive.

    python bench/load.py [--concurrent 200] [--bursts 10] [--long 2] [--grid 128]

One run, one served densitrack (``--long`` batch workers, the default interactive ones):

1. idle: ``--bursts`` bursts of ``--concurrent`` Gaussian W₂ requests, each burst sent at
   the same instant on as many open keep-alive connections (a raw asyncio HTTP/1.1 client on
   uvloop, so the load generator — on the same cores — takes little CPU from the service);
   latency from the write of a request to the end of its response;
2. the same while ``--long`` long geodesic jobs (``--grid``², tolerance they do not reach
   before the end) run on the batch workers — their progress is checked before and after
   the bursts, so they ran throughout.

Prints the p50/p99/max latency and the status counts of both phases, for ``/healthz`` (the
HTTP stack alone) and Gaussian W₂, and first the same bursts against the smallest ASGI
application on the same uvicorn (``_floor.py``): the machine's floor. p99 is over all
bursts of a row; "bursts < 100 ms" counts the bursts whose own p99 (its 2nd slowest
request) is below 100 ms — on a shared VM a stall of the host delays a whole burst, and the
floor row shows how often that happens to a server that does nothing. Goal: every request
succeeds and p99 < 100 ms while the long solves run.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
from _harness import free_port, http_request, machine, read_response, running, served, stalls, table

W2 = {
    "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.2], [0.2, 1.0]]},
    "target": {"kind": "gaussian", "mean": [1.0, 0.5], "cov": [[2.0, 0.3], [0.3, 1.0]]},
}


def long_geodesic(n: int) -> dict:
    return {
        "kind": "geodesic",
        "request": {
            "source": {"kind": "gaussian", "mean": [-0.8, -0.8], "cov": [[0.05, 0.0], [0.0, 0.05]]},
            "target": {"kind": "gaussian", "mean": [0.8, 0.6], "cov": [[0.1, 0.0], [0.0, 0.1]]},
            "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [n, n]},
            "time_steps": 32,
            "tolerance": 1e-9,
            "max_iterations": 100000,
            "frames": [0.5],
        },
    }


async def bursts(url: str, path: str, body: dict | None, concurrent: int, count: int) -> tuple[list[float], dict]:
    """``count`` bursts of ``concurrent`` simultaneous requests (POST with ``body``, else
    GET) on pre-opened keep-alive connections."""
    parts = urlsplit(url)
    request = http_request(parts.netloc, "GET" if body is None else "POST", path, body)
    conns = [await asyncio.open_connection(parts.hostname, parts.port) for _ in range(concurrent)]
    latencies: list[list[float]] = []
    statuses: dict[int, int] = {}

    async def one(reader, writer, burst: list[float]):
        t0 = time.perf_counter()
        writer.write(request)
        status, _ = await read_response(reader)
        burst.append(time.perf_counter() - t0)
        statuses[status] = statuses.get(status, 0) + 1

    try:
        await asyncio.gather(*(one(r, w, []) for r, w in conns))  # warm: every connection used once
        statuses.clear()
        for _ in range(count):
            latencies.append([])
            await asyncio.gather(*(one(r, w, latencies[-1]) for r, w in conns))
            await asyncio.sleep(0.05)
    finally:
        for _, w in conns:
            w.close()
    return latencies, statuses


GOAL_MS = 100.0


def row(latencies: list[list[float]], statuses: dict) -> list:
    """count, statuses, p50, p99 and max over all bursts, and the bursts whose p99 < goal."""
    ms = np.concatenate(latencies) * 1e3
    under = sum(np.percentile(np.asarray(b) * 1e3, 99) < GOAL_MS for b in latencies)
    return [
        len(ms),
        " ".join(f"{k}×{v}" for k, v in sorted(statuses.items())),
        float(np.percentile(ms, 50)),
        float(np.percentile(ms, 99)),
        float(ms.max()),
        f"{under}/{len(latencies)}",
    ]


@contextmanager
def floor_server():
    """``_floor.py``'s app under uvicorn with densitrack's server options; yields its URL."""
    port = free_port()
    code = (
        f"import uvicorn; uvicorn.run('_floor:app', host='127.0.0.1', port={port}, "
        "log_level='warning', proxy_headers=True)"
    )
    url = f"http://127.0.0.1:{port}"
    with running([sys.executable, "-c", code], url, cwd=Path(__file__).parent):
        yield url


def main() -> None:
    try:
        import uvloop  # uvicorn's own event loop: the load generator's overhead stays small

        uvloop.install()
    except ImportError:
        pass
    ap = argparse.ArgumentParser()
    ap.add_argument("--concurrent", type=int, default=200)
    ap.add_argument("--bursts", type=int, default=10)
    ap.add_argument("--long", type=int, default=2, help="long solves (and batch workers)")
    ap.add_argument("--grid", type=int, default=128)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    count, longest = stalls()
    print(
        f"a process spinning on one core of this machine, 5 s before the run: {count} pauses over 5 ms, "
        f"the longest {longest:.0f} ms"
    )
    rows = []
    cases = (("GET /healthz", "/healthz", None), ("POST /v1/wasserstein", "/v1/wasserstein", W2))
    with floor_server() as url:
        lat, st = asyncio.run(bursts(url, "/", None, args.concurrent, args.bursts))
        rows.append(["GET, the smallest ASGI app (machine floor)", *row(lat, st)])
    with served(workers=args.long) as url:
        interactive = httpx.get(f"{url}/readyz").json()["interactive_workers"]
        for name, path, body in cases:
            lat, st = asyncio.run(bursts(url, path, body, args.concurrent, args.bursts))
            rows.append([f"{name}, idle", *row(lat, st)])
        with httpx.Client(base_url=url, timeout=30) as c:
            jobs = [c.post("/v1/jobs", json=long_geodesic(args.grid)).json()["id"] for _ in range(args.long)]

            def iterations() -> list[int]:
                return [(c.get(f"/v1/jobs/{j}").json().get("progress") or {}).get("iteration") or 0 for j in jobs]

            deadline = time.monotonic() + 60
            while min(iterations()) == 0 and time.monotonic() < deadline:
                time.sleep(0.2)
            before = iterations()
            for name, path, body in cases:
                lat, st = asyncio.run(bursts(url, path, body, args.concurrent, args.bursts))
                rows.append([f"{name}, {args.long} long {args.grid}² geodesics running", *row(lat, st)])
            after = iterations()
            states = [c.get(f"/v1/jobs/{j}").json()["state"] for j in jobs]
            for j in jobs:
                c.delete(f"/v1/jobs/{j}")
        assert all(s == "running" for s in states) and all(b < a for b, a in zip(before, after, strict=True)), (
            states,
            before,
            after,
        )
    print(
        f"\n{args.bursts} bursts of {args.concurrent} simultaneous requests (W₂ of Gaussians, d = 2; /healthz: "
        f"the floor of the HTTP stack), {args.long} batch workers + {interactive} interactive workers; the long solves "
        f"advanced {[a - b for a, b in zip(after, before, strict=True)]} iterations during their bursts"
    )
    print(table(["requests", "count", "statuses", "p50 ms", "p99 ms", "max ms", f"bursts < {GOAL_MS:.0f} ms"], rows))


if __name__ == "__main__":
    main()
