"""The error format itself: unknown routes and methods, and the unexpected (500 with an incident id)."""

from __future__ import annotations

import logging

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings


def test_unknown_route_and_method_are_problems(client):
    r = client.get("/v1/nowhere")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert "/v1/nowhere" in r.json()["detail"]
    r = client.get("/v1/wasserstein")
    assert r.status_code == 405 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["status"] == 405 and "GET" in r.json()["detail"]
    assert r.headers["allow"] == "POST"
    r = client.request("OPTIONS", "/v1/jobs")  # two routes share the path: both methods are allowed
    assert r.status_code == 405 and r.headers["allow"] == "GET, POST"
    assert client.request("PUT", "/v1/jobs/" + "0" * 32).headers["allow"] == "DELETE, GET"


def test_an_unexpected_error_is_a_500_problem_whose_id_is_logged(caplog):
    app = create_app(Settings(workers=1))

    @app.get("/boom")
    async def boom():
        raise RuntimeError("deliberate")

    with TestClient(app, raise_server_exceptions=False) as c, caplog.at_level(logging.ERROR, "densitrack"):
        r = c.get("/boom")
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    incident = r.json()["id"]
    assert len(incident) == 32 and incident in r.json()["detail"]
    assert "deliberate" not in r.text  # internals stay in the log
    assert any(incident in rec.getMessage() and "deliberate" in rec.getMessage() for rec in caplog.records)


GAUSS = {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}
GEO = {
    "source": GAUSS,
    "target": {**GAUSS, "mean": [1.0, 0.0]},
    "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]},
    "time_steps": 4,
}


def errors_of(r) -> list[tuple[list, str]]:
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    return [(e["loc"], e["msg"]) for e in r.json()["errors"]]


def test_an_error_is_located_by_the_path_in_the_requests_own_json(client):
    bad = {**GAUSS, "cov": [[1.0, 2.0], [0.0, 1.0]]}
    ((loc, msg),) = errors_of(client.post("/v1/wasserstein", json={"source": bad, "target": GAUSS}))
    assert loc == ["body", "source", "cov"] and "symmetric" in msg  # no union tag ("gaussian") in it
    grid = {"kind": "grid", "grid": {"lower": [0.0], "upper": [1.0], "shape": [2]}, "values": [1.0, -1.0]}
    good = {**grid, "values": [1.0, 1.0]}
    ((loc, msg),) = errors_of(client.post("/v1/wasserstein", json={"source": grid, "target": good}))
    # the member's check, at the field it checks
    assert loc == ["body", "source", "values"] and msg.startswith("values[1] must be finite and ≥ 0")
    job = {"kind": "wasserstein", "request": {"source": bad, "target": GAUSS}}
    ((loc, _),) = errors_of(client.post("/v1/jobs", json=job))
    assert loc == ["body", "request", "source", "cov"]  # nor the job's kind


def test_an_unknown_field_names_the_closest_valid_one(client):
    ((loc, msg),) = errors_of(client.post("/v1/transport/geodesic", json={**GEO, "time_step": 4}))
    assert loc == ["body", "time_step"] and "did you mean 'time_steps'?" in msg
    ((loc, msg),) = errors_of(
        client.post("/v1/wasserstein", json={"source": {**GAUSS, "covariance": 1}, "target": GAUSS})
    )
    assert loc == ["body", "source", "covariance"] and "allowed here: cov, kind, mean" in msg


def test_a_missing_or_unknown_kind_lists_the_kinds(client):
    plain = {k: v for k, v in GAUSS.items() if k != "kind"}
    ((loc, msg),) = errors_of(client.post("/v1/wasserstein", json={"source": plain, "target": GAUSS}))
    assert loc == ["body", "source"] and msg == "kind is required: one of 'gaussian', 'grid', 'samples'"
    ((loc, msg),) = errors_of(
        client.post("/v1/wasserstein", json={"source": {**GAUSS, "kind": "gauss"}, "target": GAUSS})
    )
    assert msg.startswith("unknown kind 'gauss': one of") and "'samples'" in msg
    ((loc, msg),) = errors_of(client.post("/v1/jobs", json={"request": {}}))
    assert loc == ["body"] and "'covariance_steering'" in msg and "'identify'" in msg


def test_one_gaussian_shape_everywhere(client):
    system = {"A": [[1.0]], "B": [[1.0]]}
    one = {"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]}
    for initial in (one, {"mean": [0.0], "cov": [[1.0]]}):  # kind optional where the context fixes it
        r = client.post(
            "/v1/control/covariance-steering",
            json={"system": system, "steps": 2, "initial": initial, "target": {**one, "cov": [[0.5]]}},
        )
        assert r.status_code == 200, r.text
    ((loc, _msg),) = errors_of(
        client.post(
            "/v1/control/covariance-steering",
            json={"system": system, "steps": 2, "initial": {**one, "kind": "samples"}, "target": one},
        )
    )
    assert loc == ["body", "initial", "kind"]


def test_parameter_errors_of_the_jobs_api_are_declared_and_sent_as_problems(client):
    r = client.get("/v1/jobs/abc?wait=-1")
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["errors"][0]["loc"] == ["query", "wait"]
    spec = client.get("/openapi.json").json()
    for path, method in (
        ("/v1/jobs", "get"),
        ("/v1/jobs/{job_id}", "get"),
        ("/v1/jobs/{job_id}", "delete"),
        ("/v1/jobs/{job_id}/result", "get"),
    ):
        declared = spec["paths"][path][method]["responses"]["422"]["content"]
        assert declared == {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    from service.endpoints import ENDPOINTS

    assert spec["components"]["schemas"]["JobKind"]["enum"] == list(ENDPOINTS)
    assert spec["components"]["schemas"]["JobStatus"]["properties"]["kind"] == {"$ref": "#/components/schemas/JobKind"}
