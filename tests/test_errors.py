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
