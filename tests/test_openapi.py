"""The OpenAPI document suits generated clients, and the docs work with no internet."""

from __future__ import annotations

import importlib
import json
import re
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import ot.gaussian as potg
import pytest


@pytest.fixture(scope="module")
def spec(client):
    return client.get("/openapi.json").json()


def operations(spec):
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            yield path, method, op


def test_every_operation_has_a_snake_case_id_a_tag_and_a_summary(spec, app):
    from tests.conftest import api_routes

    route_names = {r.name for r in api_routes(app.routes) if getattr(r, "include_in_schema", False)}
    ids = []
    for _path, _method, op in operations(spec):
        assert re.fullmatch(r"[a-z][a-z0-9_]*", op["operationId"]), op["operationId"]
        assert len(op["tags"]) == 1 and op["summary"]
        ids.append(op["operationId"])
    assert sorted(ids) == sorted(route_names)
    assert len(set(ids)) == len(ids)
    assert {"wasserstein", "brenier_map", "density_feedback", "refine", "healthz", "readyz"} <= set(ids)


def test_every_request_body_has_examples_that_the_service_accepts(spec, client):
    for path, method, op in operations(spec):
        if "requestBody" not in op:
            continue
        examples = op["requestBody"]["content"]["application/json"]["examples"]
        assert examples
        for name, ex in examples.items():
            r = client.request(method, path, json=ex["value"])
            assert r.status_code == (202 if path == "/v1/jobs" else 200), (path, name, r.text)


def test_schemas_are_shared_and_enums_named(spec):
    names = set(spec["components"]["schemas"])
    assert not any(n.endswith(("-Input", "-Output")) for n in names)
    assert {"Objective", "WassersteinMethod", "Problem", "Gaussian", "Grid"} <= names
    assert spec["components"]["schemas"]["Objective"]["enum"] == ["transport", "control_energy"]


def test_error_responses_are_declared_as_problem_json(spec):
    for path, _method, op in operations(spec):
        for status, response in op["responses"].items():
            if status.startswith(("4", "5")):
                assert list(response["content"]) == ["application/problem+json"], (path, status)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_are_served_with_no_internet(client, page):
    html = client.get(page)
    assert html.status_code == 200
    urls = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", html.text)
    urls += re.findall(r"""url:\s*['"]([^'"]+)['"]""", html.text)
    assert urls
    for url in urls:
        assert not url.startswith(("http:", "https:", "//")), f"{page} loads {url} from outside"
    for url in urls:
        r = client.get(url)
        assert r.status_code == 200, url
    assert "fonts.googleapis" not in html.text
    assert (
        client.get("/static/vendor/swagger-ui-bundle.js")
        .headers["content-type"]
        .startswith(("application/javascript", "text/javascript"))
    )


@contextmanager
def generated_client(url: str, where: Path, package: str):
    """``openapi-python-client`` on the live ``/openapi.json``, as package ``package`` in
    ``where``; yields ``load(module)`` importing ``package.module`` (``""``: the package), with
    ``load.output`` the generator's words."""
    spec_file = where / "openapi.json"
    spec_file.write_text(httpx.get(f"{url}/openapi.json").text)
    config = where / "config.json"
    config.write_text(json.dumps({"post_hooks": [], "package_name_override": package}))
    exe = Path(sys.executable).with_name("openapi-python-client")
    done = subprocess.run(
        [
            str(exe),
            "generate",
            "--path",
            str(spec_file),
            "--meta",
            "none",
            "--config",
            str(config),
            "--output-path",
            str(where / package),
        ],
        check=True,
        capture_output=True,
    )
    sys.path.insert(0, str(where))

    def load(module=""):
        return importlib.import_module(f"{package}.{module}" if module else package)

    load.output = done.stdout.decode() + done.stderr.decode()  # type: ignore[attr-defined]
    try:
        yield load
    finally:
        sys.path.remove(str(where))


@pytest.mark.slow
def test_a_generated_python_client_calls_the_live_service(live_server, tmp_path):
    with generated_client(live_server, tmp_path, "densitrack_client") as load:
        pkg = load()
        wasserstein = load("api.transport.wasserstein")
        density_feedback = load("api.control.density_feedback")
        m = load("models")
        client = pkg.Client(base_url=live_server)

        mu0, mu1, S0, S1 = np.zeros(2), np.array([1.0, 2.0]), np.eye(2), np.array([[2.0, 0.5], [0.5, 1.0]])
        body = m.WassersteinRequest.from_dict(
            {
                "source": {"kind": "gaussian", "mean": mu0.tolist(), "cov": S0.tolist()},
                "target": {"kind": "gaussian", "mean": mu1.tolist(), "cov": S1.tolist()},
            }
        )
        res = wasserstein.sync(client=client, body=body)
        assert isinstance(res, m.WassersteinResponse)
        assert res.method == m.WassersteinMethod.GAUSSIAN_CLOSED_FORM
        np.testing.assert_allclose(res.distance, potg.bures_wasserstein_distance(mu0, mu1, S0, S1), rtol=1e-10)

        fb = m.DensityFeedbackRequest.from_dict(
            {
                "systems": [{"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[1.0, 0.0], [0.0, 1.0]]}],
                "targets": [{"mean": mu0.tolist(), "cov": S0.tolist()}, {"mean": mu1.tolist(), "cov": S1.tolist()}],
                "objective": "control_energy",
            }
        )
        out = density_feedback.sync(client=client, body=fb)
        assert isinstance(out, m.DensityFeedbackResponse)
        h = out.horizons[0]
        assert h.exists and h.unique
        G = np.array([[1.0, 0.1], [0.0, 1.0]]) + np.asarray(h.gain)
        np.testing.assert_allclose(G @ S0 @ G.T, S1, atol=1e-9)

        # errors come back typed as Problem
        bad = m.WassersteinRequest.from_dict(
            {
                "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 2.0], [2.0, 1.0]]},
                "target": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
            }
        )
        problem = wasserstein.sync(client=client, body=bad)
        assert isinstance(problem, m.Problem) and problem.status == 422


def test_a_generated_client_gets_a_typed_result_for_a_job_of_each_kind_and_every_4xx_as_a_problem(
    live_server, tmp_path
):
    from service.endpoints import ENDPOINTS

    with generated_client(live_server, tmp_path, "typed_client") as load:
        pkg, m = load(), load("models")
        submit, get_job = load("api.jobs.submit_job"), load("api.jobs.get_job")
        get_result, cancel = load("api.jobs.get_job_result"), load("api.jobs.cancel_job")
        client = pkg.Client(base_url=live_server, timeout=httpx.Timeout(120))
        for kind, ep in ENDPOINTS.items():
            example = next(iter(ep.examples.values()))["value"]
            job_model = getattr(m, "".join(w.capitalize() for w in kind.split("_")) + "Job")
            status = submit.sync(client=client, body=job_model.from_dict({"kind": kind, "request": example}), wait=60)
            assert isinstance(status, m.JobStatus) and status.kind == m.JobKind(kind), (kind, status)
            assert status.state == m.JobState.SUCCEEDED, (kind, status)
            result = get_result.sync(client=client, job_id=status.id)
            assert type(result).__name__ == ep.response.__name__, (kind, type(result))
        # every 4xx of the jobs API comes back as a Problem
        missing = "0" * 32
        for problem in (
            get_job.sync(client=client, job_id="abc", wait=-1),  # 422
            get_job.sync(client=client, job_id=missing),  # 404
            get_result.sync(client=client, job_id=missing),  # 404
            cancel.sync(client=client, job_id=status.id),  # 409: finished
            cancel.sync(client=client, job_id=missing),  # 404
        ):
            assert isinstance(problem, m.Problem) and 400 <= problem.status < 500, problem


def test_a_generated_client_has_every_operation_and_fetches_a_figure_as_bytes(live_server, tmp_path):
    """Every operation is generated, none with a warning (the figure route's binary responses
    among them), and the figure comes back as the PNG's bytes."""
    with generated_client(live_server, tmp_path, "figure_client") as load:
        assert "Warning" not in load.output and "Unsupported" not in load.output, load.output
        pkg, m = load(), load("models")
        submit, figure = load("api.jobs.submit_job"), load("api.jobs.job_figure")
        client = pkg.Client(base_url=live_server, timeout=httpx.Timeout(120))
        request = {
            "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
            "target": {"kind": "gaussian", "mean": [1.0, 2.0], "cov": [[2.0, 0.5], [0.5, 1.0]]},
        }
        status = submit.sync(
            client=client, body=m.BrenierMapJob.from_dict({"kind": "brenier_map", "request": request}), wait=60
        )
        assert status.state == m.JobState.SUCCEEDED, status
        png = figure.sync(client=client, job_id=status.id)
        assert isinstance(png, pkg.types.File), png
        data = png.payload.read()
        assert data.startswith(b"\x89PNG\r\n\x1a\n")
        url = f"{live_server}/v1/jobs/{status.id}/figure"
        raw = httpx.get(url, headers={"Accept": "application/octet-stream"})
        assert raw.headers["content-type"] == "application/octet-stream" and raw.content == data
        assert httpx.get(url, headers={"Accept": "image/png, */*"}).headers["content-type"] == "image/png"
