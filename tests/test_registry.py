"""The endpoint registry: routes, schemas, jobs and dispatch all follow from it.

The trivial ``echo`` endpoint below is declared here and nowhere else: the app built with it
serves it synchronously and as a job, documents it, and its workers (fresh interpreters) import
its functions from this module.
"""

from __future__ import annotations

import inspect
import math
import os
import pickle

import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel, ConfigDict, Field

from service.app import create_app
from service.endpoints import ENDPOINTS, Endpoint
from service.errors import InvalidRequest
from service.runtime.dispatch import Prepared, prepare
from service.runtime.parsing import parse
from service.settings import Settings
from tests.conftest import ROOT, api_routes, job_db


def test_every_endpoint_has_its_route_and_every_solve_route_an_endpoint(app):
    routes = {r.path: r for r in api_routes(app.routes) if getattr(r, "methods", None) and "POST" in r.methods}
    for kind, ep in ENDPOINTS.items():
        assert ep.kind == kind
        route = routes[ep.path]
        assert route.name == kind and route.response_model == ep.response_type and route.tags == [ep.tag]
        assert route.summary == ep.summary and route.description == ep.description
    solve_paths = {p for p in routes if p != "/v1/jobs"}
    assert solve_paths == {ep.path for ep in ENDPOINTS.values()}


def test_the_openapi_document_follows_the_registry(app):
    spec = app.openapi()
    kinds = set(ENDPOINTS)
    for ep in ENDPOINTS.values():
        op = spec["paths"][ep.path]["post"]
        assert op["operationId"] == ep.kind and op["tags"] == [ep.tag]
        body = op["requestBody"]["content"]["application/json"]
        assert body["schema"] == {"$ref": f"#/components/schemas/{ep.request.__name__}"}
        assert set(body["examples"]) == set(ep.examples)
        ok = op["responses"]["200"]["content"]["application/json"]["schema"]
        refs = [{"$ref": f"#/components/schemas/{model.__name__}"} for model in ep.responses]
        assert (ok["anyOf"] if len(refs) > 1 else [ok]) == refs
    submission = spec["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert set(submission["discriminator"]["mapping"]) == kinds
    result = spec["paths"]["/v1/jobs/{job_id}/result"]["get"]["responses"]["200"]["content"]["application/json"]
    assert {r["$ref"].rsplit("/", 1)[1] for r in result["schema"]["anyOf"]} == {
        model.__name__ for ep in ENDPOINTS.values() for model in ep.responses
    }


@pytest.mark.parametrize("kind", sorted(ENDPOINTS))
def test_each_entry_is_whole_and_travels_to_workers(kind):
    ep = ENDPOINTS[kind]
    assert pickle.loads(pickle.dumps(ep)) == ep  # module-level functions only: workers receive it
    params = list(inspect.signature(ep.solve).parameters)
    assert params[0] == "body" and params[-1] == "time_limit"
    assert len(params) == 2 + (ep.inputs is not None)
    for name, example in ep.examples.items():
        body = parse(ep.request, ep.request.model_validate(example["value"]).model_dump_json().encode())
        cost = ep.cost(body)
        assert math.isfinite(cost) and cost > 0, (name, cost)
        if ep.split is not None:
            parts = ep.split.parts(body)
            assert parts and all(isinstance(p, ep.request) for p in parts)


def test_a_request_is_validated_once_and_a_part_carries_only_its_horizon():
    from service.endpoints.modelling import IDENTIFY

    ep = ENDPOINTS["identify"]
    raw = ep.request.model_validate(next(iter(IDENTIFY.values()))["value"]).model_dump_json().encode()
    prep = prepare(ep, raw, Settings().limits, 0.0, 10.0)
    assert isinstance(prep, Prepared)
    parts = [pickle.loads(p) for p in prep.parts]
    body = parse(ep.request, raw)
    assert len(parts) == body.horizons >= 2
    for j, part in enumerate(parts):  # the validated model itself, cut to its two observations
        assert part.observations == body.observations[j : j + 2] and part._first == j
    with pytest.raises(InvalidRequest):
        prepare(ep, raw.replace(b'"grid"', b'"grd"', 1), Settings().limits, 0.0, 10.0)


def test_cheap_requests_are_solved_in_the_validating_worker_and_costly_ones_cut():
    from service.endpoints.transport import GEODESIC, WASSERSTEIN

    limits = Settings().limits
    w = ENDPOINTS["wasserstein"]
    closed = prepare(w, pickle_free_json(WASSERSTEIN["gaussians"]["value"]), limits, 0.02, 10.0)
    assert isinstance(closed, bytes) and b"squared_distance" in closed
    g = ENDPOINTS["geodesic"]
    cut = prepare(g, pickle_free_json(GEODESIC["gaussians_2d"]["value"]), limits, 0.02, 10.0)
    assert isinstance(cut, Prepared) and len(cut.parts) == 1 and cut.cost > 0.02


def pickle_free_json(value) -> bytes:
    import json

    return json.dumps(value).encode()


# -- a trivial endpoint, declared only here -----------------------------------------------------


class EchoRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    values: list[float] = Field(min_length=1)


class EchoResponse(BaseModel):
    total: float
    pid: int


def echo_json(body: EchoRequest, time_limit: float) -> bytes:
    return EchoResponse(total=sum(body.values), pid=os.getpid()).model_dump_json().encode()


def echo_cost(body: EchoRequest) -> float:
    return 1e-5 * len(body.values)


ECHO = Endpoint(
    "echo",
    "/v1/echo",
    "transport",
    "Sum of the values",
    "The sum, from a worker process.",
    EchoRequest,
    EchoResponse,
    echo_json,
    {"two": {"summary": "Two values", "value": {"values": [1.0, 2.0]}}},
    echo_cost,
)


def test_an_endpoint_declared_in_one_place_is_served_documented_and_run_as_a_job(monkeypatch):
    # the workers import this module to unpickle the entry: spawned ones, fresh interpreters, find
    # it on the PYTHONPATH set here (forked ones have the path of their zygote's start)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    settings = Settings(jobs_db=job_db(), workers=1, worker_start="spawn")
    app = create_app(settings, endpoints={**ENDPOINTS, "echo": ECHO})
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.post("/v1/echo", json={"values": [1.0, 2.5]})
        assert r.status_code == 200, r.text
        assert r.json()["total"] == 3.5 and r.json()["pid"] != os.getpid()
        bad = c.post("/v1/echo", json={"values": []})
        assert bad.status_code == 422 and bad.json()["errors"][0]["loc"] == ["body", "values"]
        spec = c.get("/openapi.json").json()
        assert spec["paths"]["/v1/echo"]["post"]["operationId"] == "echo"
        job = c.post("/v1/jobs?wait=10", json={"kind": "echo", "request": {"values": [4.0]}})
        assert job.status_code == 200 and job.json()["kind"] == "echo" and job.json()["result"]["total"] == 4.0
        unknown = c.post("/v1/jobs", json={"kind": "ecko", "request": {}})
        assert unknown.status_code == 422 and "echo" in unknown.text
