"""Jobs on a shared store: two service processes, SQLite and PostgreSQL side by side.

    python bench/jobs.py [--jobs 1000] [--clients 20] [--stores sqlite,postgresql]

For each store, two ``densitrack serve`` processes (1 batch worker each) share it: SQLite as
one file of this machine, PostgreSQL as a throwaway server of this machine
(``DENSITRACK_BENCH_POSTGRES_URL`` for one of your own). ``--clients`` concurrent clients
submit ``--jobs`` short jobs (a 1-D Gaussian W₂, solved inline), alternating between the two
processes, on keep-alive connections of a raw HTTP/1.1 client: submissions per second and the latency of a submission (send to 202). Then until
every job has succeeded (each looked at through the process that did not take it), and the
store is asked how often each was run. Last, the visibility lag: a job submitted to one
process with ``?wait=``, its final state polled through the other every 5 ms; the lag is the
time from the first process's answer to the other's seeing it (negative: seen first there).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
from _harness import http_request, machine, read_response, served, table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

JOB = {
    "kind": "wasserstein",
    "request": {
        "source": {"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]},
        "target": {"kind": "gaussian", "mean": [1.0], "cov": [[2.0]]},
    },
}


async def submit_all(urls: list[str], jobs: int, clients: int) -> tuple[list[str], list[float], float, dict]:
    """``clients`` keep-alive connections, alternating between the processes, each sending its
    next submission when the last is answered (a raw HTTP/1.1 client: httpx would cost a core)."""
    latencies: list[float] = []
    ids: list[str] = [""] * jobs
    statuses: dict[int, int] = {}
    queue = iter(range(jobs))

    async def client(k: int) -> None:
        parts = urlsplit(urls[k % len(urls)])
        request = http_request(parts.netloc, "POST", "/v1/jobs", JOB)
        reader, writer = await asyncio.open_connection(parts.hostname, parts.port)
        try:
            for i in queue:
                t0 = time.perf_counter()
                writer.write(request)
                status, body = await read_response(reader)
                latencies.append(time.perf_counter() - t0)
                statuses[status] = statuses.get(status, 0) + 1
                if status == 202:
                    ids[i] = json.loads(body)["id"]
        finally:
            writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(client(k) for k in range(clients)))
    return ids, latencies, time.perf_counter() - t0, statuses


def drain(urls: list[str], ids: list[str], timeout: float = 600.0) -> tuple[float, dict[str, int]]:
    """Seconds until every job has succeeded (looked at through the other process), and the states."""
    t0 = time.perf_counter()
    clients = [httpx.Client(base_url=u, timeout=30) for u in urls]
    pending = {i: n for n, i in enumerate(ids) if i}
    states: dict[str, str] = {}
    while pending and time.perf_counter() - t0 < timeout:
        for job_id, n in list(pending.items()):
            state = clients[(n + 1) % len(clients)].get(f"/v1/jobs/{job_id}").json()["state"]
            if state in ("succeeded", "failed", "cancelled", "timed_out"):
                states[job_id] = state
                del pending[job_id]
        time.sleep(0.05)
    for c in clients:
        c.close()
    counts: dict[str, int] = {}
    for s in states.values():
        counts[s] = counts.get(s, 0) + 1
    counts["unfinished"] = len(pending)
    return time.perf_counter() - t0, counts


async def _lag(urls: list[str]) -> float:
    """One job submitted to the first process, waited for there; its final state watched through
    the second: the second's first sight of it less the first's answer."""
    async with (
        httpx.AsyncClient(base_url=urls[0], timeout=30) as a,
        httpx.AsyncClient(base_url=urls[1], timeout=30) as b,
    ):
        job_id = (await a.post("/v1/jobs", json=JOB)).json()["id"]

        async def answered() -> float:
            await a.get(f"/v1/jobs/{job_id}?wait=10")
            return time.perf_counter()

        async def seen() -> float:
            while (await b.get(f"/v1/jobs/{job_id}")).json()["state"] != "succeeded":
                await asyncio.sleep(0.005)
            return time.perf_counter()

        there, here = await asyncio.gather(answered(), seen())
        return here - there


def visibility(urls: list[str], samples: int = 20) -> list[float]:
    return [asyncio.run(_lag(urls)) for _ in range(samples)]


def runs_per_job(store: str, where: str, ids: list[str]) -> dict[int, int]:
    """How many jobs were claimed once, twice, …, as the store records it."""
    if store == "sqlite":
        with sqlite3.connect(where) as db:
            rows = db.execute("SELECT id, runs FROM jobs").fetchall()
    else:
        import psycopg

        with psycopg.connect(where) as conn:
            rows = conn.execute("SELECT id, runs FROM jobs").fetchall()
    wanted = set(ids)
    hist: dict[int, int] = {}
    for job_id, n in rows:
        if job_id in wanted:
            hist[n] = hist.get(n, 0) + 1
    return hist


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--stores", default="sqlite,postgresql")
    args = ap.parse_args()
    rows = []
    for store in args.stores.split(","):
        cluster = None
        if store == "sqlite":
            where = str(Path(tempfile.mkdtemp(prefix="bench-jobs-")) / "jobs.sqlite3")
            env = {"DENSITRACK_JOBS_DB": where}
        else:
            where = os.environ.get("DENSITRACK_BENCH_POSTGRES_URL", "")
            if not where:
                from tests.postgres import Cluster

                cluster = Cluster().start()
                where = cluster.url
            env = {"DENSITRACK_JOBS_URL": where}
        env["DENSITRACK_MAX_QUEUED_JOBS"] = str(2 * args.jobs)  # the backlog of the burst is the point
        try:
            with served(workers=1, **env) as url_a, served(workers=1, **env) as url_b:
                urls = [url_a, url_b]
                ids, latencies, elapsed, statuses = asyncio.run(submit_all(urls, args.jobs, args.clients))
                drained, states = drain(urls, ids)
                hist = runs_per_job(store, where, ids)
                lags = visibility(urls)
            lat = np.asarray(latencies) * 1e3
            rows.append(
                [
                    store,
                    args.jobs / elapsed,
                    float(np.percentile(lat, 50)),
                    float(np.percentile(lat, 99)),
                    " ".join(f"{k}:{v}" for k, v in sorted(statuses.items())),
                    drained,
                    " ".join(f"{k}:{v}" for k, v in states.items() if v),
                    " ".join(f"{n}×:{c}" for n, c in sorted(hist.items())),
                    1e3 * max(lags),
                ]
            )
        finally:
            if cluster is not None:
                cluster.remove()
    print(f"# jobs: {args.jobs} short jobs from {args.clients} concurrent clients, two service processes\n")
    print(f"machine: {machine()}\n")
    print(
        table(
            [
                "store",
                "submissions/s",
                "submit p50 ms",
                "submit p99 ms",
                "statuses",
                "all done after s",
                "final states",
                "runs per job",
                "visibility lag max ms",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
