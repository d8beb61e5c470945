"""Bearer API keys (on: every /v1 route needs one; health stays open) and structured logs."""

from __future__ import annotations

import json

import httpx
import pytest

from tests.conftest import ACCESS_KEYS
from tests.test_jobs import GAUSS
from tests.test_openapi import generated_client

# the module on one xdist worker with the jobs page's tests: one keyed server for both
pytestmark = pytest.mark.xdist_group("keyed")


@pytest.fixture(scope="module")
def guarded(keyed_server):
    return keyed_server


def test_with_keys_on_every_v1_route_needs_one_and_health_stays_open(guarded):
    _, url = guarded
    with httpx.Client(base_url=url) as c:
        r = c.post("/v1/wasserstein", json=GAUSS)
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        assert r.headers["www-authenticate"] == "Bearer" and "API key" in r.json()["detail"]
        r = c.post("/v1/wasserstein", json=GAUSS, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 403 and r.headers["content-type"] == "application/problem+json"
        assert c.get("/v1/jobs", headers={"Authorization": f"Basic {ACCESS_KEYS[0]}"}).status_code == 401
        for key in ACCESS_KEYS:
            r = c.post("/v1/wasserstein", json=GAUSS, headers={"Authorization": f"Bearer {key}"})
            assert r.status_code == 200, r.text
        assert c.get("/v1/jobs").status_code == 401
        # a job's figure too, and the jobs page stays open (it asks for a key)
        job = c.post(
            "/v1/jobs?wait=30",
            json={"kind": "wasserstein", "request": GAUSS},
            headers={"Authorization": f"Bearer {ACCESS_KEYS[0]}"},
        ).json()
        figure = f"/v1/jobs/{job['id']}/figure"
        assert c.get(figure).status_code == 401
        assert c.get(figure, headers={"Authorization": "Bearer wrong"}).status_code == 403
        r = c.get(figure, headers={"Authorization": f"Bearer {ACCESS_KEYS[1]}"}, timeout=120)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert c.get("/ui").status_code == 200
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json", "/docs"):
            assert c.get(path).status_code == 200, path
        spec = c.get("/openapi.json").json()
        assert spec["components"]["securitySchemes"]["HTTPBearer"] == {
            "type": "http",
            "scheme": "bearer",
            "description": "An API key from the server's api_keys_file",
        }
        for path, ops in spec["paths"].items():
            for op in ops.values():
                assert ("security" in op) == path.startswith("/v1"), path
                if path.startswith("/v1"):
                    assert "401" in op["responses"] and "403" in op["responses"], path


@pytest.mark.slow
def test_a_generated_client_sends_the_key(guarded, tmp_path):
    _, url = guarded
    with generated_client(url, tmp_path, "guarded_client") as load:
        pkg, m = load(), load("models")
        wasserstein, submit_job = load("api.transport.wasserstein"), load("api.jobs.submit_job")
        body = m.WassersteinRequest.from_dict(GAUSS)
        assert wasserstein.sync_detailed(client=pkg.Client(base_url=url), body=body).status_code == 401
        authed = pkg.AuthenticatedClient(base_url=url, token=ACCESS_KEYS[1])
        res = wasserstein.sync(client=authed, body=body)
        assert isinstance(res, m.WassersteinResponse) and res.distance > 0
        job = m.WassersteinJob.from_dict({"kind": "wasserstein", "request": GAUSS})
        status = submit_job.sync(client=authed, body=job, wait=10)
        assert isinstance(status, m.JobStatus) and status.state == m.JobState.SUCCEEDED
        assert status.result.to_dict()["distance"] == pytest.approx(res.distance, rel=1e-12)


def test_logs_are_json_lines_with_request_and_job_ids(guarded):
    proc, url = guarded
    headers = {"Authorization": f"Bearer {ACCESS_KEYS[0]}", "X-Request-ID": "trace-42"}
    with httpx.Client(base_url=url, headers=headers) as c:
        r = c.post("/v1/jobs?wait=10", json={"kind": "wasserstein", "request": GAUSS})
        assert r.status_code == 200 and r.headers["x-request-id"] == "trace-42"
        job_id = r.json()["id"]
        assert len(c.get("/healthz", headers={"X-Request-ID": "bad id with spaces"}).headers["x-request-id"]) == 32
    proc.log.seek(0)
    lines = [json.loads(line) for line in proc.log.read().decode().splitlines() if line.strip()]
    assert all({"time", "level", "logger", "message"} <= set(e) for e in lines)
    job_lines = [e for e in lines if e.get("job_id") == job_id]
    assert any("accepted" in e["message"] for e in job_lines) and any("succeeded" in e["message"] for e in job_lines)
    assert all(e["request_id"] == "trace-42" for e in job_lines)
    access = [e for e in lines if e["logger"] == "uvicorn.access" and "/v1/jobs?wait=10" in e["message"]]
    assert access and access[-1]["request_id"] == "trace-42"
