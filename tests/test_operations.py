"""Operations endpoints: health, readiness, Prometheus metrics."""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.conftest import job_db, start_bound, wait_warm, zygote_stopped


def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["workers"] == 2 and ready["warming"] == []
    assert re.fullmatch(r"\d+\.\d+\.\d+", ready["solvers"]["ipopt"])
    assert {"casadi", "osqp", "pot", "numpy", "scipy"} <= set(ready["solvers"])


def test_the_service_serves_while_its_workers_start_and_readiness_says_what_is_warming():
    gauss = {
        "source": {"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]},
        "target": {"kind": "gaussian", "mean": [2.0], "cov": [[1.0]]},
    }
    # no worker can start while the zygote is stopped (a fork is otherwise up in 20 ms); it goes
    # on once the first request is queued
    with zygote_stopped() as zygote:
        settings = Settings(jobs_db=job_db(), workers=1)
        with TestClient(create_app(settings), raise_server_exceptions=False) as c:
            try:
                first = c.get("/readyz")  # the start did not wait for the workers
                assert first.status_code == 503, first.text
                assert "warming up" in first.json()["detail"] and first.headers["retry-after"]
                assert c.get("/healthz").status_code == 200  # alive all along
                # a request sent while workers start waits for one, then is answered
                answer: list = []
                sent = threading.Thread(target=lambda: answer.append(c.post("/v1/wasserstein", json=gauss)))
                sent.start()
                lane, deadline = c.app.state.lanes.interactive, time.monotonic() + start_bound()
                while lane.queue_depth() == 0 and sent.is_alive() and time.monotonic() < deadline:
                    time.sleep(0.01)
                assert lane.queue_depth() == 1 and not answer  # it waits, queued for a worker
                os.kill(zygote.pid, signal.SIGCONT)
                sent.join(start_bound())
                (r,) = answer
                assert r.status_code == 200 and abs(r.json()["distance"] - 2.0) < 1e-12
                wait_warm(c)
                ready = c.get("/readyz").json()
                assert ready["status"] == "ready" and ready["warming"] == []
            finally:
                os.kill(zygote.pid, signal.SIGCONT)  # before the app stops its pools


def metric(text: str, name: str, **labels) -> float:
    for line in text.splitlines():
        if not line.startswith(name + "{") and not line.startswith(name + " "):
            continue
        if all(f'{k}="{v}"' in line for k, v in labels.items()):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


@pytest.fixture(scope="module")
def own_client():
    """An app of its own: the session's may still be finishing an earlier test's solve, which its
    counters would count here (seen once: 4 wasserstein solves for this test's 3)."""
    with TestClient(create_app(Settings(workers=2))) as c:
        yield wait_warm(c)


def test_metrics_count_requests_by_route_template_and_solves_by_kind(own_client):
    client = own_client
    before = client.get("/metrics").text
    body = {
        "source": {"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]},
        "target": {"kind": "gaussian", "mean": [2.0], "cov": [[1.0]]},
    }
    for _ in range(3):
        assert client.post("/v1/wasserstein", json=body).status_code == 200
    client.post("/v1/wasserstein", json={"source": {}})  # a 422
    client.get("/no/such/path")
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    after = r.text
    d = lambda name, **labels: metric(after, name, **labels) - metric(before, name, **labels)  # noqa: E731
    assert d("densitrack_http_requests_total", route="/v1/wasserstein", method="POST", status="200") == 3
    assert d("densitrack_http_requests_total", route="/v1/wasserstein", method="POST", status="422") == 1
    assert d("densitrack_http_requests_total", route="unmatched", method="GET", status="404") == 1
    assert d("densitrack_solve_seconds_count", kind="wasserstein", outcome="ok") == 3
    assert d("densitrack_http_request_duration_seconds_count", route="/v1/wasserstein", method="POST") == 4
    assert metric(after, "densitrack_solver_workers_alive", lane="batch") == 2
    assert metric(after, "densitrack_solver_workers_alive", lane="interactive") == 2
    for name in (
        "densitrack_solver_queue_depth",
        "densitrack_solver_worker_restarts",
        "densitrack_solver_workers_busy",
    ):
        assert f'{name}{{lane="interactive"}}' in after and f'{name}{{lane="batch"}}' in after
    assert 'densitrack_jobs{state="queued"}' in after and 'densitrack_jobs{state="running"}' in after


def test_version_and_cors():
    import subprocess
    import sys
    from pathlib import Path

    from fastapi.testclient import TestClient

    from service import __version__
    from service.app import create_app
    from service.settings import Settings

    exe = Path(sys.executable).with_name("densitrack")
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0 and out.stdout.strip() == f"densitrack {__version__}"
    app = create_app(Settings(workers=1, cors_origins=["https://app.example.org"]))
    with TestClient(app) as c:
        pre = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "content-type"}
        ok = c.options("/v1/wasserstein", headers={"Origin": "https://app.example.org", **pre})
        assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == "https://app.example.org"
        other = c.options("/v1/wasserstein", headers={"Origin": "https://elsewhere.example", **pre})
        assert other.status_code == 400 and "access-control-allow-origin" not in other.headers
        assert (
            c.get("/healthz", headers={"Origin": "https://app.example.org"}).headers["access-control-allow-origin"]
            == "https://app.example.org"
        )
    with TestClient(create_app(Settings(workers=1))) as c:  # by default: no CORS headers at all
        assert (
            "access-control-allow-origin"
            not in c.get("/healthz", headers={"Origin": "https://app.example.org"}).headers
        )
