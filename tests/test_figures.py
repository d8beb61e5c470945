"""Figures of job results: ``GET /v1/jobs/{id}/figure`` (PNG and SVG), decoded and looked at."""

from __future__ import annotations

import io
import re
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from PIL import Image

from service.endpoints import ENDPOINTS
from service.figures import KINDS
from service.figures.common import coarsen, pick
from service.settings import Settings
from tests.test_jobs import finished, geodesic, jobs_client, submit, wait_for


def _job(c, kind: str, request: dict) -> str:
    r = c.post("/v1/jobs?wait=120", json={"kind": kind, "request": request})
    assert r.status_code in (200, 202), r.text
    job = r.json()
    assert job["state"] == "succeeded", job
    return job["id"]


def _example(kind: str, name: str | None = None) -> dict:
    examples = ENDPOINTS[kind].examples
    return (examples[name] if name else next(iter(examples.values())))["value"]


def _png(content: bytes) -> np.ndarray:
    image = Image.open(io.BytesIO(content))
    assert image.format == "PNG"
    return np.asarray(image.convert("RGB"), dtype=float)


def _gaussians(mean: list[float]) -> dict:
    return {
        "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.3], [0.3, 0.5]]},
        "target": {"kind": "gaussian", "mean": mean, "cov": [[0.4, 0.0], [0.0, 1.2]]},
    }


@pytest.fixture(scope="module")
def examples(client) -> dict[tuple[str, str], str]:
    """A succeeded job of every example of every endpoint, by (kind, example name)."""
    return {
        (kind, name): _job(client, kind, _example(kind, name))
        for kind in ENDPOINTS
        for name in ENDPOINTS[kind].examples
    }


def test_every_kind_with_a_figure_draws_its_examples_as_pngs_of_the_size_asked(client, examples):
    seen = 0
    for kind in KINDS:
        for name in ENDPOINTS[kind].examples:
            job = examples[kind, name]
            r = client.get(f"/v1/jobs/{job}/figure", params={"width": 640, "height": 480})
            assert r.status_code == 200, (kind, name, r.text)
            assert r.headers["content-type"] == "image/png"
            pixels = _png(r.content)
            assert pixels.shape == (480, 640, 3), (kind, name)
            # not blank: many distinct colours, and the non-white pixels are a fair share
            colours = len(np.unique(pixels.astype(np.int64) @ [65536, 256, 1]))  # one number per colour
            inked = np.mean(np.any(pixels < 200, axis=2))
            assert colours > 50 and 0.01 < inked < 0.95, (kind, name, colours, inked)
            seen += 1
    assert seen >= 18


def test_different_results_give_different_pictures_and_the_same_result_the_same_bytes(client):
    a = _job(client, "wasserstein", _gaussians([2.0, 0.0]))
    b = _job(client, "wasserstein", _gaussians([0.0, -2.0]))
    pa = client.get(f"/v1/jobs/{a}/figure").content
    pb = client.get(f"/v1/jobs/{b}/figure").content
    assert _png(pa).shape == (600, 800, 3)  # the default size
    assert np.mean(np.any(_png(pa) != _png(pb), axis=2)) > 0.01
    # drawn again (another size first, then this one from the cache) the same bytes
    assert client.get(f"/v1/jobs/{a}/figure", params={"width": 300, "height": 300}).status_code == 200
    assert client.get(f"/v1/jobs/{a}/figure").content == pa
    assert client.app.state.figures.size > 0


def test_an_svg_figure_says_what_and_the_numbers_of_its_result(client):
    request = _gaussians([2.0, 1.0])
    job = _job(client, "wasserstein", request)
    result = client.get(f"/v1/jobs/{job}/result").json()
    r = client.get(f"/v1/jobs/{job}/figure", params={"format": "svg", "width": 640, "height": 480})
    assert r.status_code == 200 and r.headers["content-type"] == "image/svg+xml"
    root = ET.fromstring(r.content)
    assert root.tag.endswith("svg")
    assert (root.get("width"), root.get("height")) == ("460.8pt", "345.6pt")  # 640 × 480 px at 100 dpi
    text = " ".join(t.text or "" for t in root.iter() if t.tag.endswith("text"))
    w2 = float(re.search(r"W2 = ([0-9.]+)", text).group(1))
    np.testing.assert_allclose(w2, result["distance"], rtol=1e-3)
    assert "source" in text and "target" in text and "x₁" in text


def test_a_geodesic_figure_shows_the_mass_moving_where_the_result_moves_it(client, examples):
    """The bright part of the first and the last panel sits where the frames' densities put their
    mass: the picture follows the numbers."""
    job = examples["geodesic", "gaussians_2d"]
    result = client.get(f"/v1/jobs/{job}/result").json()
    svg = client.get(f"/v1/jobs/{job}/figure", params={"format": "svg"}).text
    assert svg.count("<image") == len(result["frames"]) + 1  # one density image per frame, and the colour bar
    grid = result["grid"]
    x = np.linspace(grid["lower"][0], grid["upper"][0], grid["shape"][0], endpoint=False)
    means = [np.sum(np.asarray(f["density"]).sum(axis=1) * x) / np.sum(f["density"]) for f in result["frames"]]
    assert means[-1] - means[0] > 0.5  # the example moves its mass to larger x₁ ...
    png = _png(client.get(f"/v1/jobs/{job}/figure", params={"width": 900, "height": 300}).content)
    # ... and so do the bright (yellow: high red and green) pixels of the first and last panels
    bright = (png[:, :, 0] > 200) & (png[:, :, 1] > 200) & (png[:, :, 2] < 120)
    columns = np.nonzero(bright.any(axis=0))[0]
    first, last = columns[columns < 300], columns[columns >= 600]
    assert first.size and last.size
    assert (last.mean() - 600) - first.mean() > 10


def test_figure_requests_that_cannot_be_answered_say_why(client, examples):
    r = client.get("/v1/jobs/0123456789abcdef0123456789abcdef/figure")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    outputs = examples["outputs", "expression"]
    r = client.get(f"/v1/jobs/{outputs}/figure")
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert "outputs" in r.json()["detail"] and all(k in r.json()["detail"] for k in KINDS)
    job = _job(client, "wasserstein", _gaussians([1.0, 0.0]))
    side = Settings().max_figure_side
    for params, name in (
        ({"format": "gif"}, "format"),
        ({"width": 50}, "width"),
        ({"height": side + 1}, "height"),
        ({"width": "wide"}, "width"),
        ({"height": "1e3"}, "height"),
    ):
        r = client.get(f"/v1/jobs/{job}/figure", params=params)
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", params
        assert any(e["loc"][-1] == name for e in r.json()["errors"]), r.json()


def test_a_figure_of_an_unfinished_or_cancelled_job_is_a_conflict(client):
    job = submit(client, "geodesic", geodesic(32, long=True))["id"]
    r = client.get(f"/v1/jobs/{job}/figure")  # queued or running: minutes of work
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
    assert r.headers["retry-after"] == "1" and "succeeded" in r.json()["detail"]
    assert client.delete(f"/v1/jobs/{job}").status_code == 200
    wait_for(client, job, finished)
    r = client.get(f"/v1/jobs/{job}/figure")
    assert r.status_code == 409 and "cancelled" in r.json()["detail"] and "retry-after" not in r.headers


def test_a_figure_over_its_time_limit_is_a_503_and_the_service_goes_on():
    with jobs_client(figure_time_limit=0.001) as c:
        job = _job(c, "wasserstein", _gaussians([1.0, 0.0]))
        r = c.get(f"/v1/jobs/{job}/figure")
        assert r.status_code == 503 and "figure_time_limit" in r.json()["detail"]
        assert c.get(f"/v1/jobs/{job}/result").status_code == 200
        assert _job(c, "wasserstein", _gaussians([0.0, 1.0]))


def test_large_densities_are_averaged_down_before_they_are_drawn():
    rng = np.random.default_rng(3)
    a = rng.random((1000, 7))
    small = coarsen(a, 256)
    assert small.shape == (250, 7)
    np.testing.assert_allclose(small, a.reshape(250, 4, 7).mean(axis=1))
    b = rng.random(1027)
    c = coarsen(b, 256)  # blocks of 5, the last two cells a block of their own
    assert c.shape == (206,)
    np.testing.assert_allclose(c[:-1], b[:1025].reshape(205, 5).mean(axis=1))
    np.testing.assert_allclose(c[-1], b[1025:].mean())
    assert pick(range(100), 6) == [0, 20, 40, 59, 79, 99] and pick(range(3), 6) == [0, 1, 2]


def test_chance_constraints_are_drawn_with_their_lines_and_margins(client):
    from tests.test_chance_steering import request_body

    detour = {"on": "state", "a": [0.0, -1.0, 0.0, 0.0], "b": -0.15, "risk": 0.05, "steps": list(range(8, 13))}
    job = _job(client, "covariance_steering", request_body([detour]))
    svg = client.get(f"/v1/jobs/{job}/figure", params={"format": "svg"}).text
    assert "aᵀx = b" in svg and "chance constraints" in svg and "constraint 0" in svg
    plain = _job(client, "covariance_steering", request_body([]))
    svg = client.get(f"/v1/jobs/{plain}/figure", params={"format": "svg"}).text
    assert "aᵀx = b" not in svg and "chance constraints" not in svg


def test_a_deleted_result_is_gone_and_a_large_result_is_drawn_while_the_service_answers(client):
    job = _job(client, "wasserstein", _gaussians([3.0, 0.0]))
    store = client.app.state.jobs.store
    client.portal.call(store._rows, "UPDATE payloads SET result = NULL WHERE id = ?", (job,))
    r = client.get(f"/v1/jobs/{job}/figure")
    assert r.status_code == 410 and "deleted" in r.json()["detail"]
    # a 256² geodesic with 9 frames: its figure is drawn in a worker while the loop answers
    n = 256
    body = {
        "source": {"kind": "gaussian", "mean": [-0.8, -0.5], "cov": [[0.1, 0.0], [0.0, 0.1]]},
        "target": {"kind": "gaussian", "mean": [0.8, 0.5], "cov": [[0.2, 0.05], [0.05, 0.1]]},
        "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [n, n]},
        "method": "static",
        "frames": [i / 8 for i in range(9)],
    }
    big = _job(client, "geodesic", body)
    with ThreadPoolExecutor(1) as pool:
        drawing = pool.submit(client.get, f"/v1/jobs/{big}/figure")
        answers = 0
        while not drawing.done():
            assert client.get("/healthz").status_code == 200
            answers += 1
        r = drawing.result()
    assert r.status_code == 200 and _png(r.content).shape == (600, 800, 3)
    # the loop answered while the worker drew (a loop busy drawing would answer once, after it):
    # a count, not a wall-clock bound, so a loaded machine slows both sides alike
    assert answers >= 2, answers


def test_an_identify_on_samples_is_drawn_in_its_principal_directions(client):
    """More than two dimensions: the frames' two principal directions, which the figure names."""
    job = _job(client, "identify", _example("identify", "snapshots"))
    r = client.get(f"/v1/jobs/{job}/figure", params={"format": "svg"})
    assert r.status_code == 200
    root = ET.fromstring(r.content)
    text = " ".join(t.text or "" for t in root.iter() if t.tag.endswith("text"))
    assert "principal directions" in text and "3-D" in text and "time" in text
