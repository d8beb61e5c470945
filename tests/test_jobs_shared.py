"""Several service processes on one PostgreSQL job store: any process answers for any job,
each job runs once, a process killed under its jobs loses none of them, and a database that
is away at start or goes away while the service runs is a 503 that heals."""

from __future__ import annotations

import json
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import psycopg
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.conftest import fresh_database, launch_server, postgres_cluster, start_server, stop_server, wait_started
from tests.postgres import free_port
from tests.test_jobs import GAUSS, finished, geodesic, wait_for

EXE = str(Path(sys.executable).with_name("densitrack"))


@pytest.fixture
def shared_url(postgres_url) -> str:
    return fresh_database(postgres_url)


@contextmanager
def services(url: str, n: int = 2, **env):
    """``n`` service processes on the store ``url``, started together; their processes and base
    URLs."""
    common = {"DENSITRACK_JOBS_URL": url, "DENSITRACK_WORKERS": "1", "DENSITRACK_INTERACTIVE_WORKERS": "1", **env}
    started = []
    try:
        for _ in range(n):
            started.append(launch_server([EXE, "serve"], env=common))
        for proc, base in started:
            wait_started(proc, base)
        yield started
    finally:
        for proc, _ in started:
            if proc.poll() is None:
                stop_server(proc)


def runs(url: str) -> dict[str, tuple[str, int, str]]:
    """Per job in the store: its runner's pid, how many times it was claimed, its state."""
    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT id, runner, runs, state FROM jobs").fetchall()
    return {i: (runner.split(":")[1] if runner else "", n, state) for i, runner, n, state in rows}


@pytest.mark.slow
def test_a_job_accepted_by_one_process_is_followed_cancelled_and_fetched_through_another(shared_url):
    with (
        services(shared_url) as [(proc_a, url_a), (_, url_b)],
        httpx.Client(base_url=url_a, timeout=30) as a,
        httpx.Client(base_url=url_b, timeout=30) as b,
    ):
        job = a.post("/v1/jobs", json={"kind": "geodesic", "request": geodesic(32)}).json()
        with b.stream("GET", f"/v1/jobs/{job['id']}/events") as r:
            events = [json.loads(line[6:]) for line in r.iter_lines() if line.startswith("data: ")]
        assert events[-1]["state"] == "succeeded" and all(e["state"] != "succeeded" for e in events[:-1])
        assert b.get(f"/v1/jobs/{job['id']}").json()["state"] == "succeeded"
        direct = b.post("/v1/transport/geodesic", json=geodesic(32)).json()
        assert b.get(f"/v1/jobs/{job['id']}/result").json()["squared_distance"] == direct["squared_distance"]
        assert job["id"] in {j["id"] for j in b.get("/v1/jobs").json()["items"]}
        # an Idempotency-Key names one job whichever process the retry reaches
        keyed = {"kind": "wasserstein", "request": GAUSS}
        first = a.post("/v1/jobs", json=keyed, headers={"Idempotency-Key": "retry-7"})
        again = b.post("/v1/jobs", json=keyed, headers={"Idempotency-Key": "retry-7"})
        assert (first.status_code, again.status_code) == (202, 200) and again.json()["id"] == first.json()["id"]
        other = {"kind": "wasserstein", "request": {**GAUSS, "target": GAUSS["source"]}}
        assert b.post("/v1/jobs", json=other, headers={"Idempotency-Key": "retry-7"}).status_code == 409

        long = a.post("/v1/jobs", json={"kind": "geodesic", "request": geodesic(128, long=True)}).json()
        running = wait_for(b, long["id"], lambda s: (s.get("progress") or {}).get("iteration"))
        assert running["state"] == "running"  # progress written by the runner, read by the other
        runner_pid = int(runs(shared_url)[long["id"]][0])
        other = b if runner_pid == proc_a.pid else a  # cancel through the process that does not run it
        t0 = time.monotonic()
        r = other.delete(f"/v1/jobs/{long['id']}")
        took = time.monotonic() - t0
        assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
        assert took <= 1.0, f"the cancel took {took:.2f} s"
        for c in (a, b):
            assert c.get(f"/v1/jobs/{long['id']}").json()["state"] == "cancelled"
        assert other.delete(f"/v1/jobs/{long['id']}").status_code == 409
        # the runner's batch worker is free again: a job after it runs at once
        after = other.post("/v1/jobs?wait=20", json={"kind": "geodesic", "request": geodesic(16)})
        assert after.json()["state"] == "succeeded"


@pytest.mark.slow
def test_twenty_jobs_across_two_processes_each_run_exactly_once(shared_url):
    with services(shared_url) as [(proc_a, url_a), (proc_b, url_b)]:
        clients = [httpx.Client(base_url=u, timeout=30) for u in (url_a, url_b)]
        ids = []
        for i in range(20):
            body = {"kind": "wasserstein", "request": GAUSS} if i % 4 else {"kind": "geodesic", "request": geodesic(16)}
            r = clients[i % 2].post("/v1/jobs", json=body)
            assert r.status_code == 202
            ids.append(r.json()["id"])
        for i, job_id in enumerate(ids):
            status = wait_for(clients[(i + 1) % 2], job_id, finished)  # followed through the other process
            assert status["state"] == "succeeded", status
        stored = runs(shared_url)
        assert all(stored[i][1] == 1 and stored[i][2] == "succeeded" for i in ids)  # one run each
        assert {stored[i][0] for i in ids} == {str(proc_a.pid), str(proc_b.pid)}  # both took work
        for c in clients:
            c.close()


@pytest.mark.slow
def test_a_process_killed_under_its_jobs_loses_none_the_other_finishes_them(shared_url):
    lease = 3.0
    with services(shared_url, DENSITRACK_JOB_LEASE=str(lease)) as [(proc_a, url_a), (_, url_b)]:
        a, b = httpx.Client(base_url=url_a, timeout=30), httpx.Client(base_url=url_b, timeout=30)
        ids = []
        for i in range(12):
            body = (
                {"kind": "wasserstein", "request": GAUSS}
                if i % 2 == 0
                else {"kind": "geodesic", "request": geodesic(32)}
            )
            ids.append((a if i % 2 else b).post("/v1/jobs", json=body).json()["id"])
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # until A runs a geodesic, with work still queued
            stored = runs(shared_url)
            a_running = [i for i in ids if stored[i][0] == str(proc_a.pid) and stored[i][2] == "running"]
            if a_running and any(stored[i][2] == "queued" for i in ids):
                break
            time.sleep(0.02)
        assert a_running, stored
        proc_a.send_signal(signal.SIGKILL)
        proc_a.wait()
        killed = time.monotonic()
        failed_at = None
        deadline = killed + 120
        while time.monotonic() < deadline:
            final = {i: b.get(f"/v1/jobs/{i}").json() for i in ids}
            if failed_at is None and all(finished(final[i]) for i in a_running):
                failed_at = time.monotonic() - killed
            if all(finished(s) for s in final.values()):
                break
            time.sleep(0.1)
        assert failed_at is not None and failed_at <= lease + 5.0, failed_at
        stored = runs(shared_url)
        for i, s in final.items():
            if s["state"] == "failed":  # only what A was running when it died
                assert stored[i][0] == str(proc_a.pid) and s["error"]["type"] == "urn:densitrack:problem:interrupted"
            else:
                assert s["state"] == "succeeded", s
                assert b.get(f"/v1/jobs/{i}/result").status_code == 200
        assert sum(s["state"] == "failed" for s in final.values()) <= 1  # A holds one job at a time
        a.close()
        b.close()


def test_a_job_whose_runner_on_another_host_went_silent_is_ended_after_its_lease(shared_url):
    """The lease, not this host's process table, decides for a runner elsewhere."""
    import asyncio

    from service.jobs.store import open_store

    lease, elsewhere = 8.0, "elsewhere.example:4242:deadbeef"

    async def on_store(step):
        store = open_store(shared_url, Path("/nonexistent"))
        await store.open()
        try:
            return await step(store)
        finally:
            await store.close()

    async def claim(store) -> str:  # held for long enough that this service's start cannot matter
        rec = await store.insert("e" * 32, "wasserstein", json.dumps(GAUSS).encode(), 60.0, None, "h")
        await store.claim(elsewhere, time.time() + 120)
        await store.started(rec.id, time.time(), elsewhere)
        return rec.id

    job_id = asyncio.run(on_store(claim))
    app = create_app(Settings(jobs_url=shared_url, workers=1, job_lease=lease))
    with TestClient(app, raise_server_exceptions=False) as c:
        t0 = time.monotonic()  # the runner's last renewal; then it goes silent
        assert asyncio.run(on_store(lambda store: store.renew(elsewhere, time.time() + lease, [job_id])))
        assert c.get(f"/v1/jobs/{job_id}").json()["state"] == "running"  # its lease still runs
        deadline = time.monotonic() + lease + 5
        while c.get(f"/v1/jobs/{job_id}").json()["state"] == "running" and time.monotonic() < deadline:
            time.sleep(0.1)
        status = c.get(f"/v1/jobs/{job_id}").json()
        assert status["state"] == "failed" and status["error"]["type"] == "urn:densitrack:problem:interrupted"
        assert lease * 0.9 <= time.monotonic() - t0 <= lease + 5


@pytest.mark.slow
def test_a_database_away_at_start_or_lost_mid_run_is_a_503_that_heals():
    port = free_port()
    url = f"postgresql://postgres@127.0.0.1:{port}/densitrack"
    proc, base = start_server([EXE, "serve"], env={"DENSITRACK_JOBS_URL": url}, probe="/healthz")
    cluster = None
    try:
        with httpx.Client(base_url=base, timeout=30) as c:
            ready = c.get("/readyz")
            assert ready.status_code == 503 and ready.headers["content-type"] == "application/problem+json"
            assert "job store" in ready.json()["detail"] and "Connection refused" in ready.json()["detail"]
            for r in (c.post("/v1/jobs", json={"kind": "wasserstein", "request": GAUSS}), c.get("/v1/jobs")):
                assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
                assert r.headers["retry-after"]
            assert c.post("/v1/wasserstein", json=GAUSS).status_code == 200  # solves need no store

            cluster = postgres_cluster(port)  # the database arrives
            deadline = time.monotonic() + 30
            while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert c.get("/readyz").status_code == 200
            job = c.post("/v1/jobs?wait=20", json={"kind": "wasserstein", "request": GAUSS}).json()
            assert job["state"] == "succeeded"

            cluster.stop("immediate")  # and crashes
            for r in (c.get(f"/v1/jobs/{job['id']}"), c.get("/readyz")):
                assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
            cluster.start()
            deadline = time.monotonic() + 30
            while c.get(f"/v1/jobs/{job['id']}").status_code != 200 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert c.get(f"/v1/jobs/{job['id']}").json()["state"] == "succeeded"  # nothing lost
            assert c.post("/v1/jobs?wait=20", json={"kind": "wasserstein", "request": GAUSS}).json()["state"] == (
                "succeeded"
            )
        log = stop_server(proc)
        assert "Traceback" not in log, log[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
        if cluster is not None:
            cluster.remove()
