"""Jobs: submission, progress, results, paging, idempotency, cancellation, time limits,
back-pressure, a worker killed under a job, and a service killed under a dozen."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.endpoints import ENDPOINTS
from service.endpoints import modelling as examples
from service.settings import Settings
from tests.conftest import fresh_database, job_db, start_bound, start_server, stop_server, wait_warm

GAUSS = {
    "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.2], [0.2, 1.0]]},
    "target": {"kind": "gaussian", "mean": [1.0, 0.0], "cov": [[2.0, 0.0], [0.0, 1.0]]},
}


def geodesic(n: int, long: bool = False) -> dict:
    """A geodesic between Gaussians on an n² grid; ``long``: a tolerance it takes minutes to reach."""
    body = {
        "source": {"kind": "gaussian", "mean": [-0.8, -0.8], "cov": [[0.05, 0.0], [0.0, 0.05]]},
        "target": {"kind": "gaussian", "mean": [0.8, 0.6], "cov": [[0.1, 0.0], [0.0, 0.1]]},
        "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [n, n]},
        "time_steps": 16,
        "frames": [0.5],
    }
    if long:
        body.update(tolerance=1e-9, max_iterations=100_000)
    return body


@contextmanager
def jobs_client(**settings):
    """An app on a fresh job store with one batch and one quick worker (these tests are about the
    jobs' lifecycle; each worker more is a second of the suite's two cores at every start)."""
    app = create_app(Settings(jobs_db=job_db(), **{"workers": 1, "interactive_workers": 1, **settings}))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield wait_warm(c)


def submit(c, kind: str, request: dict, **extra) -> dict:
    r = c.post("/v1/jobs", json={"kind": kind, "request": request, **extra})
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/v1/jobs/{r.json()['id']}" and r.headers["retry-after"]
    return r.json()


def wait_for(c, job_id: str, predicate, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = c.get(f"/v1/jobs/{job_id}").json()
        if predicate(status):
            return status
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never got there: {status}")


def finished(status: dict) -> bool:
    return status["state"] in ("succeeded", "failed", "cancelled", "timed_out")


def test_a_job_gives_the_endpoints_result_and_is_listed_in_pages():
    with jobs_client() as c:
        direct = c.post("/v1/wasserstein", json=GAUSS).json()
        waited = c.post("/v1/jobs?wait=10", json={"kind": "wasserstein", "request": GAUSS})
        assert waited.status_code == 200 and waited.json()["state"] == "succeeded"
        assert waited.json()["result"] == direct

        ids = [submit(c, "geodesic", geodesic(16))["id"] for _ in range(4)] + [waited.json()["id"]]
        for job_id in ids[:4]:
            status = wait_for(c, job_id, finished)
            assert status["state"] == "succeeded", status
            assert status["progress"]["iteration"] > 0 and status["progress"]["objective"] > 0
            result = c.get(f"/v1/jobs/{job_id}/result")
            assert result.status_code == 200 and result.json()["convergence"]["converged"]
        # one reference geodesic through the endpoint: the job ran the same solve
        np.testing.assert_allclose(
            c.get(f"/v1/jobs/{ids[0]}/result").json()["squared_distance"],
            c.post("/v1/transport/geodesic", json=geodesic(16)).json()["squared_distance"],
            rtol=1e-12,
        )

        seen, cursor = [], None
        while True:
            page = c.get("/v1/jobs", params={"limit": 2, **({"before": cursor} if cursor else {})}).json()
            assert len(page["items"]) <= 2
            seen += [j["id"] for j in page["items"]]
            cursor = page.get("next")
            if cursor is None:
                break
        created_order = [ids[4], *ids[:4]]  # the waited job was submitted first
        assert seen == created_order[::-1]  # newest first, each once
        only = c.get("/v1/jobs", params={"state": "succeeded"}).json()["items"]
        assert {j["id"] for j in only} == set(ids)
        assert c.get("/v1/jobs", params={"state": "running"}).json()["items"] == []


def test_results_before_success_unknown_jobs_and_bad_submissions():
    with jobs_client() as c:
        job = submit(c, "geodesic", geodesic(128, long=True))
        r = c.get(f"/v1/jobs/{job['id']}/result")
        assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
        assert "has no result" in r.json()["detail"]
        assert c.delete(f"/v1/jobs/{job['id']}").json()["state"] == "cancelled"
        r = c.delete(f"/v1/jobs/{job['id']}")
        assert r.status_code == 409 and "already finished" in r.json()["detail"]
        assert "cancelled" in c.get(f"/v1/jobs/{job['id']}/result").json()["detail"]
        for path in ("/v1/jobs/nope", "/v1/jobs/nope/result"):
            r = c.get(path)
            assert r.status_code == 404 and r.json()["type"] == "urn:densitrack:problem:no-such-job"
        assert c.delete("/v1/jobs/nope").status_code == 404
        bad = [
            {"kind": "no_such_kind", "request": {}},
            {"kind": "wasserstein", "request": {"source": GAUSS["source"]}},
            {"kind": "wasserstein", "request": GAUSS, "time_limit": -1},
            {"kind": "geodesic", "request": {**geodesic(16), "time_steps": 1}},
        ]
        for body in bad:
            r = c.post("/v1/jobs", json=body)
            assert r.status_code == 422 and r.json()["errors"], (body, r.text)
        assert c.get("/v1/jobs", params={"limit": 0}).status_code == 422
        assert c.get("/v1/jobs", params={"before": "x"}).status_code == 422


def test_an_idempotency_key_returns_the_existing_job():
    with jobs_client() as c:
        body = {"kind": "wasserstein", "request": GAUSS}
        first = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-1"})
        again = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-1"})
        assert first.status_code == 202 and again.status_code == 200
        assert again.json()["id"] == first.json()["id"]
        other = c.post("/v1/jobs", json={**body, "time_limit": 5}, headers={"Idempotency-Key": "k-1"})
        assert other.status_code == 409 and first.json()["id"] in other.json()["detail"]
        fresh = c.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k-2"})
        assert fresh.status_code == 202 and fresh.json()["id"] != first.json()["id"]
        assert len(c.get("/v1/jobs").json()["items"]) == 2


def test_cancelling_a_running_solve_frees_its_worker_within_a_second():
    with jobs_client() as c:
        long = submit(c, "geodesic", geodesic(128, long=True))
        queued = submit(c, "geodesic", geodesic(128, long=True))
        running = wait_for(c, long["id"], lambda s: (s.get("progress") or {}).get("iteration"))
        assert running["state"] == "running" and running["progress"]["residual"] > 0
        assert c.get(f"/v1/jobs/{queued['id']}").json()["state"] == "queued"

        t0, wall0 = time.monotonic(), time.time()
        r = c.delete(f"/v1/jobs/{queued['id']}")  # queued: at once, never started
        assert r.status_code == 200 and r.json()["state"] == "cancelled" and "started" not in r.json()
        r = c.delete(f"/v1/jobs/{long['id']}")
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
        assert time.monotonic() - t0 < 1.0
        after = submit(c, "wasserstein", GAUSS)
        done = wait_for(c, after["id"], finished, timeout=5)
        assert done["state"] == "succeeded"
        assert done["started"] - wall0 < 1.0  # the batch worker took it within a second
        assert c.app.state.lanes.batch.kills == 0  # it stopped at its next progress report


def test_a_cancelled_entropic_map_stops_at_its_next_sinkhorn_iteration():
    """Sinkhorn reports progress every iteration (each at most a fraction of a second), so a cancel
    ends it there: the worker is not killed, and takes the next job."""
    r = np.random.default_rng(0)
    samples = lambda: {"kind": "samples", "points": r.normal(size=(3000, 10)).tolist()}  # noqa: E731
    body = {"source": samples(), "target": samples(), "method": "entropic", "epsilon": 1e-3, "tolerance": 1e-9}
    with jobs_client() as c:
        job = submit(c, "brenier_map", body)
        running = wait_for(c, job["id"], lambda s: (s.get("progress") or {}).get("residual"))
        assert running["state"] == "running" and running["progress"]["iteration"] >= 2
        assert c.delete(f"/v1/jobs/{job['id']}").json()["state"] == "cancelled"
        after = wait_for(c, submit(c, "wasserstein", GAUSS)["id"], finished)
        assert after["state"] == "succeeded"
        assert c.app.state.lanes.batch.kills == 0  # it stopped at a progress report


def test_a_solve_that_ignores_cancellation_loses_its_worker_which_is_replaced():
    with jobs_client(cancel_grace=0.3) as c:
        pool = c.app.state.lanes.batch
        (pid,) = pool._live
        # a 1-D IPOPT solve reports per iteration, but a 16-mass covariance-steering build
        # does not report at all: the pool must kill it
        n = 24
        steering = {
            "system": {"A": np.eye(n).tolist(), "B": np.eye(n).tolist()},
            "steps": 128,
            "initial": {"mean": [1.0] * n, "cov": np.eye(n).tolist()},
            "target": {"mean": [0.0] * n, "cov": (0.5 * np.eye(n)).tolist()},
            "method": "ipopt",
        }
        job = submit(c, "covariance_steering", steering)
        wait_for(c, job["id"], lambda s: s["state"] == "running")
        t0 = time.monotonic()
        assert c.delete(f"/v1/jobs/{job['id']}").json()["state"] == "cancelled"
        assert time.monotonic() - t0 < 1.0
        deadline = time.monotonic() + 10
        while pid in pool._live and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pid not in pool._live and pool.kills == 1 and pool.restarts == 0
        assert wait_for(c, submit(c, "wasserstein", GAUSS)["id"], finished)["state"] == "succeeded"


def test_a_job_over_its_wall_time_limit_ends_timed_out():
    with jobs_client() as c:
        job = submit(c, "geodesic", geodesic(128, long=True), time_limit=1.0)
        status = wait_for(c, job["id"], finished, timeout=10)
        assert status["state"] == "timed_out", status
        assert 1.0 <= status["finished"] - status["started"] < 2.0
        assert "wall-time limit of 1 s" in status["error"]["detail"]
        assert wait_for(c, submit(c, "wasserstein", GAUSS)["id"], finished)["state"] == "succeeded"


def test_a_worker_killed_mid_job_fails_the_job_clearly_and_the_pool_recovers():
    with jobs_client() as c:
        pool = c.app.state.lanes.batch
        job = submit(c, "geodesic", geodesic(128, long=True))
        wait_for(c, job["id"], lambda s: s["state"] == "running")
        (pid,) = pool._live
        os.kill(pid, signal.SIGKILL)
        status = wait_for(c, job["id"], finished)
        assert status["state"] == "failed"
        assert status["error"]["type"] == "urn:densitrack:problem:worker-lost"
        assert "exit code -9" in status["error"]["detail"]
        later = wait_for(c, submit(c, "geodesic", geodesic(16))["id"], finished)
        assert later["state"] == "succeeded" and pool.restarts == 1


def test_a_full_queue_answers_503_with_retry_after():
    with jobs_client(max_queued_jobs=2) as c:
        jobs = [submit(c, "geodesic", geodesic(128, long=True)) for _ in range(2)]
        r = c.post("/v1/jobs", json={"kind": "wasserstein", "request": GAUSS})
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert int(r.headers["retry-after"]) >= 1 and "max_queued_jobs" in r.json()["detail"]
        assert c.post("/v1/wasserstein", json=GAUSS).status_code == 200  # the service still serves
        c.delete(f"/v1/jobs/{jobs[1]['id']}")
        assert c.post("/v1/jobs", json={"kind": "wasserstein", "request": GAUSS}).status_code == 202
        c.delete(f"/v1/jobs/{jobs[0]['id']}")


@pytest.mark.slow
@pytest.mark.parametrize("store", ["sqlite", "postgresql"])
def test_a_service_killed_under_a_dozen_jobs_loses_none(tmp_path, store, request):
    exe = Path(sys.executable).with_name("densitrack")
    if store == "sqlite":  # the embedded default
        env = {"DENSITRACK_JOBS_DB": str(tmp_path / "jobs.sqlite3"), "DENSITRACK_WORKERS": "1"}
    else:
        url = fresh_database(request.getfixturevalue("postgres_url"))
        env = {"DENSITRACK_JOBS_URL": url, "DENSITRACK_WORKERS": "1"}
    env["DENSITRACK_INTERACTIVE_WORKERS"] = "1"
    proc, url = start_server([str(exe), "serve"], env=env)
    ids = []
    try:
        with httpx.Client(base_url=url, timeout=30) as c:
            for i in range(12):
                body = (
                    {"kind": "wasserstein", "request": GAUSS}
                    if i % 2 == 0
                    else {"kind": "geodesic", "request": geodesic(32)}
                )
                r = c.post("/v1/jobs", json=body)
                assert r.status_code == 202
                ids.append(r.json()["id"])
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                states = [c.get(f"/v1/jobs/{i}").json()["state"] for i in ids]
                if states.count("succeeded") >= 4 and "running" in states and "queued" in states:
                    break
                time.sleep(0.05)
            children = _children(proc.pid)
            assert children
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in children), "solver workers outlived the killed service"

    proc, url = start_server([str(exe), "serve"], env=env)
    try:
        with httpx.Client(base_url=url, timeout=30) as c:
            before = dict(zip(ids, states, strict=True))
            listed = {j["id"]: j for j in c.get("/v1/jobs", params={"limit": 100}).json()["items"]}
            assert set(listed) == set(ids)  # every accepted job is still there
            for i in ids:
                if before[i] == "succeeded":  # finished before the kill: result still served
                    assert listed[i]["state"] == "succeeded"
                    assert c.get(f"/v1/jobs/{i}/result").status_code == 200
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                final = {i: c.get(f"/v1/jobs/{i}").json() for i in ids}
                if all(finished(s) for s in final.values()):
                    break
                time.sleep(0.2)
            for i, s in final.items():
                if s["state"] == "failed":  # only the one that was running when the service died
                    # (`before` is a snapshot taken up to a poll before the kill: the job may have
                    # been claimed after it, so it was running, or queued and then started)
                    assert before[i] in ("running", "queued") and s.get("started") is not None
                    assert s["error"]["type"] == "urn:densitrack:problem:interrupted"
                else:
                    assert s["state"] == "succeeded", s
                    assert c.get(f"/v1/jobs/{i}/result").status_code == 200
            assert sum(s["state"] == "failed" for s in final.values()) <= 1
    finally:
        stop_server(proc)


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (task / "children").read_text().split()]
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_simulate_takes_the_model_of_an_identify_job():
    from service.endpoints.modelling import IDENTIFY

    identify = IDENTIFY["gaussians"]["value"]
    with jobs_client() as c:
        job = c.post("/v1/jobs?wait=30", json={"kind": "identify", "request": identify}).json()
        assert job["state"] == "succeeded", job
        model = job["result"]
        request = {
            "points": [[-0.8, 0.0], [-0.6, 0.1]],
            "times": [0.25, 0.5, 1.5],
            "queries": [{"time": 0.7, "point": [0.1, 0.2]}],
        }
        inline = c.post("/v1/models/simulate", json={**request, "model": model})
        by_id = c.post("/v1/models/simulate", json={**request, "model_job": job["id"]})
        assert inline.status_code == 200 and by_id.status_code == 200, by_id.text
        assert by_id.json() == inline.json()
        as_job = c.post("/v1/jobs?wait=30", json={"kind": "simulate", "request": {**request, "model_job": job["id"]}})
        assert as_job.json()["result"] == inline.json()

        other = c.post("/v1/jobs?wait=10", json={"kind": "wasserstein", "request": GAUSS}).json()["id"]
        slow = {
            **identify,
            "grid": {**identify["grid"], "shape": [128, 128]},
            "tolerance": 1e-9,
            "max_iterations": 100_000,
        }
        running = submit(c, "identify", slow)["id"]
        for job_id, says in ((other, "of another kind"), ("0" * 32, "unknown"), (running, "it has no model")):
            r = c.post("/v1/models/simulate", json={**request, "model_job": job_id})
            assert r.status_code == 422 and says in r.json()["detail"], r.text
            assert r.json()["errors"][0]["loc"] == ["body", "model_job"]
        c.delete(f"/v1/jobs/{running}")
        for bad in ({**request}, {**request, "model": model, "model_job": job["id"]}):
            r = c.post("/v1/models/simulate", json=bad)
            assert r.status_code == 422 and "either model or model_job" in r.text
        r = c.post("/v1/models/simulate", json={**request, "points": [[0.0]], "model_job": job["id"]})
        assert r.status_code == 422 and "2-dimensional" in r.json()["detail"]


def test_finished_jobs_expire_after_the_retention_time():
    with jobs_client(job_retention=0.5) as c:
        job = c.post("/v1/jobs?wait=10", json={"kind": "wasserstein", "request": GAUSS}).json()
        assert job["state"] == "succeeded"
        running = submit(c, "geodesic", geodesic(128, long=True))["id"]
        wait_for(c, running, lambda s: s["state"] == "running")
        t0 = time.monotonic()  # the purge runs every min(60 s, retention): within a few of them
        while c.get(f"/v1/jobs/{job['id']}").status_code != 404 and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        assert c.get(f"/v1/jobs/{job['id']}").status_code == 404
        assert c.get(f"/v1/jobs/{job['id']}/result").status_code == 404
        assert c.get(f"/v1/jobs/{running}").json()["state"] == "running"  # unfinished jobs never expire
        c.delete(f"/v1/jobs/{running}")


def test_a_bad_request_is_refused_at_once_while_the_batch_lane_is_busy():
    with jobs_client() as c:
        long = submit(c, "geodesic", geodesic(128, long=True))["id"]
        wait_for(c, long, lambda s: s["state"] == "running")
        t0 = time.monotonic()
        r = c.post("/v1/transport/geodesic", json={**geodesic(16), "time_steps": 1})
        assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "time_steps"]
        r = c.post("/v1/transport/geodesic", content=b'{"source": ')
        assert r.status_code == 422 and "not valid JSON" in r.json()["detail"]
        assert c.post("/v1/wasserstein", json=GAUSS).status_code == 200
        assert time.monotonic() - t0 < 1.0  # none of them waited for the batch worker
        c.delete(f"/v1/jobs/{long}")


def test_readiness_fails_while_a_lane_has_no_worker():
    # spawned: its replacement takes seconds (a forked one is up in about 20 ms, between two probes)
    with jobs_client(worker_start="spawn") as c:
        assert c.get("/readyz").status_code == 200
        (pid,) = c.app.state.lanes.batch._live
        os.kill(pid, signal.SIGKILL)
        codes, deadline = [], time.monotonic() + start_bound()  # until the replacement is up
        while time.monotonic() < deadline:
            r = c.get("/readyz")
            codes.append(r.status_code)
            if r.status_code == 503:
                assert r.headers["retry-after"] and "no batch solver worker" in r.json()["detail"]
            if 503 in codes and r.status_code == 200:
                break
            time.sleep(0.02)
        assert 503 in codes and codes[-1] == 200  # unready while the worker was replaced, then ready
        # the idle worker's death was noticed and repaired before any request needed it
        assert c.app.state.lanes.batch.restarts == 1
        assert c.post("/v1/transport/geodesic", json=geodesic(16)).status_code == 200


@pytest.mark.parametrize("requeue", [False, True])
def test_a_job_running_when_the_service_died_is_failed_or_run_again(requeue):
    import asyncio
    import json

    from service.jobs.store import SqliteJobStore as JobStore

    db = job_db()

    async def crashed_while_running() -> str:  # the store as a killed service left it
        store = JobStore(db)
        await store.open()
        rec = await store.insert("a" * 32, "wasserstein", json.dumps(GAUSS).encode(), 60.0, None, "h")
        await store.started(rec.id, time.time())
        await store.close()
        return rec.id

    job_id = asyncio.run(crashed_while_running())
    app = create_app(Settings(jobs_db=db, workers=1, requeue_interrupted=requeue))
    with TestClient(app, raise_server_exceptions=False) as c:
        status = wait_for(c, job_id, finished, timeout=30)
        if requeue:
            assert status["state"] == "succeeded"
            assert c.get(f"/v1/jobs/{job_id}/result").json() == c.post("/v1/wasserstein", json=GAUSS).json()
        else:
            assert status["state"] == "failed" and status["error"]["type"] == "urn:densitrack:problem:interrupted"


def test_small_solves_do_not_wait_behind_long_ones_and_a_long_wait_is_refused_with_advice():
    with jobs_client(max_sync_wait=1.0) as c:
        job = submit(c, "geodesic", geodesic(128, long=True))  # hours of estimated work: the batch lane
        wait_for(c, job["id"], lambda s: s["state"] == "running")
        small = c.post("/v1/transport/geodesic", json=geodesic(16))  # the quick lane
        assert small.status_code == 200 and small.json()["convergence"]["converged"]
        propagate = c.post("/v1/models/propagate", json={**examples.PROPAGATE["duffing"]["value"], "count": 100})
        assert propagate.status_code == 200
        assert c.get(f"/v1/jobs/{job['id']}").json()["state"] == "running"  # neither waited for it
        assert c.app.state.lanes.quick.busy == 0 and c.app.state.lanes.batch.busy == 1
        # a long synchronous request behind it would wait longer than max_sync_wait: refused, with advice
        r = c.post("/v1/transport/geodesic", json=geodesic(128, long=True))
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert int(r.headers["retry-after"]) > 1 and "POST /v1/jobs" in r.json()["detail"]
        c.delete(f"/v1/jobs/{job['id']}")


def test_events_stream_a_jobs_progress_until_its_final_state():
    with jobs_client() as c:
        job = submit(c, "geodesic", geodesic(32))
        with c.stream("GET", f"/v1/jobs/{job['id']}/events") as r:
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
            events = [json.loads(line[len("data: ") :]) for line in r.iter_lines() if line.startswith("data: ")]
        assert events and all(e["id"] == job["id"] for e in events)
        assert events[-1]["state"] == "succeeded" and all(e["state"] != "succeeded" for e in events[:-1])
        # a finished job gives its final state at once; an unknown one is a 404 problem
        with c.stream("GET", f"/v1/jobs/{job['id']}/events") as r:
            again = [line for line in r.iter_lines() if line.startswith("data: ")]
        assert len(again) == 1 and json.loads(again[0][6:])["state"] == "succeeded"
        missing = c.get("/v1/jobs/" + "0" * 32 + "/events")
        assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"


def test_a_client_that_leaves_stops_its_solve_and_frees_the_worker():
    # a live server: the in-process client cannot hang up
    # every geodesic in the batch lane (a quick cost of 0.05 s), so that the next one, a second's
    # solve, needs the batch worker the abandoned one held
    proc, url = start_server(
        [str(Path(sys.executable).with_name("densitrack")), "serve"],
        env={"DENSITRACK_WORKERS": "1", "DENSITRACK_QUICK_COST": "0.05"},
    )
    try:
        with pytest.raises(httpx.ReadTimeout):  # a long solve, given up after a second
            httpx.post(f"{url}/v1/transport/geodesic", json=geodesic(128, long=True), timeout=1.0)
        # the one batch worker is free again: the next batch solve runs once the abandoned one,
        # which had minutes to go, has been stopped — not after it has run to its end
        body = geodesic(32)
        endpoint = ENDPOINTS["geodesic"]
        assert endpoint.cost(endpoint.request.model_validate(body)) > 0.05  # the batch lane's (0.36 s)
        # (no bound on the wall time: on a busy machine the niced batch worker yields the CPU to
        # everything else, and a 120 s bound failed beside two busy loops; a hang is for
        # pytest-timeout to report, and the metrics below say whether the abandoned solve stopped)
        r = httpx.post(f"{url}/v1/transport/geodesic", json=body, timeout=None)
        assert r.status_code == 200, r.text
        metrics = httpx.get(f"{url}/metrics").text
        # stopped, not finished: had the second solve waited for the first to end, its outcome
        # would be "ok" and no solve "cancelled"
        assert 'densitrack_solve_seconds_count{kind="geodesic",outcome="cancelled"} 1.0' in metrics
        assert 'densitrack_solve_seconds_count{kind="geodesic",outcome="ok"} 1.0' in metrics
    finally:
        stop_server(proc)


def test_progress_reports_a_lower_bound_on_the_share_done():
    with jobs_client(workers=2) as c:
        identify = submit(c, "identify", examples.IDENTIFY["gaussians"]["value"])
        long = submit(c, "geodesic", geodesic(128, long=True))
        running = wait_for(c, long["id"], lambda s: (s.get("progress") or {}).get("iteration"))
        share = running["progress"]["fraction"]
        assert 0.0 < share < 0.5 and running["progress"]["parts"] == 1  # 100 000 iterations bound it
        done = wait_for(c, identify["id"], finished)
        assert done["state"] == "succeeded"
        assert done["progress"]["parts"] == 2 and done["progress"]["fraction"] == 1.0
        later = c.get(f"/v1/jobs/{long['id']}").json()["progress"]["fraction"]
        assert later >= share  # it never goes back
        c.delete(f"/v1/jobs/{long['id']}")


@pytest.mark.timeout(60)  # before the fix the DELETE never answered
def test_a_cancel_that_meets_a_job_storing_its_end_waits_for_it_and_says_it_finished():
    with jobs_client() as c:
        store = c.app.state.jobs.store
        real_finish = store.finish

        storing = threading.Event()

        async def slow_finish(*args, **kwargs):  # the end takes a while to store
            import asyncio

            storing.set()
            await asyncio.sleep(1.0)
            return await real_finish(*args, **kwargs)

        store.finish = slow_finish
        job = submit(c, "wasserstein", GAUSS)
        assert storing.wait(start_bound())  # solved in a few ms: it is storing its end now
        t0 = time.monotonic()
        r = c.delete(f"/v1/jobs/{job['id']}")
        assert time.monotonic() - t0 < 5.0
        assert r.status_code == 409 and "already finished" in r.json()["detail"]
        assert c.get(f"/v1/jobs/{job['id']}").json()["state"] == "succeeded"


def test_a_wait_that_is_not_a_plain_number_is_refused():
    """Schemathesis found ``?wait=2+`` (a space) accepted: pydantic's lax float took "2 "."""
    with jobs_client() as c:
        job = submit(c, "wasserstein", GAUSS)
        for path in (f"/v1/jobs/{job['id']}?wait=2+", "/v1/jobs?wait=%202"):
            r = c.request("GET" if "?wait=2+" in path else "POST", path, json={"kind": "wasserstein", "request": GAUSS})
            assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["query", "wait"], r.text
        assert c.get(f"/v1/jobs/{job['id']}?wait=2").status_code == 200
