"""Compact responses: ``?arrays=base64`` (float64 exact, float32 half) and gzip."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from service.endpoints.modelling import IDENTIFY
from service.endpoints.transport import GEODESIC


def decode(a: dict) -> np.ndarray:
    dtype = {"float64": "<f8", "float32": "<f4"}[a["dtype"]]
    return np.frombuffer(base64.b64decode(a["data"]), dtype=dtype).reshape(a["shape"])


def geodesic_64() -> dict:
    body = dict(GEODESIC["gaussians_2d"]["value"], frames=[0.0, 0.25, 0.5, 0.75, 1.0])
    body["grid"] = dict(body["grid"], shape=[64, 64])
    return body


@pytest.fixture(scope="module")
def responses(client):
    out = {}
    for q in ("json", "base64", "base64_float32"):
        for enc in ("identity", "gzip"):
            r = client.post(f"/v1/transport/geodesic?arrays={q}", json=geodesic_64(), headers={"Accept-Encoding": enc})
            assert r.status_code == 200, r.text
            out[q, enc] = r
    return out


def test_base64_arrays_decode_to_the_json_lists(responses):
    plain = responses["json", "identity"].json()
    for q, dtype in (("base64", np.float64), ("base64_float32", np.float32)):
        enc = responses[q, "identity"].json()
        assert enc["squared_distance"] == plain["squared_distance"]
        for fp, fe in zip(plain["frames"], enc["frames"], strict=True):
            for key in ("density", "velocity"):
                decoded = decode(fe[key])
                assert decoded.dtype == dtype and list(decoded.shape) == list(np.shape(fp[key]))
                np.testing.assert_array_equal(decoded, np.asarray(fp[key], dtype=dtype))  # bit for bit


def test_compact_responses_are_smaller_by_what_the_encoding_allows(responses):
    size = {k: r.num_bytes_downloaded for k, r in responses.items()}
    assert responses["json", "gzip"].headers["content-encoding"] == "gzip"
    assert "content-encoding" not in responses["json", "identity"].headers
    # float64 costs 8 bytes · 4/3 a number, the JSON ≈ 13 characters here: 1.2× at best, 3× with gzip
    assert size["json", "identity"] / size["base64", "identity"] > 1.15
    assert size["json", "identity"] / size["base64", "gzip"] > 2.9
    assert size["json", "identity"] / size["base64_float32", "identity"] > 2.0
    assert size["json", "identity"] / size["base64_float32", "gzip"] > 3.0


def test_a_grid_map_and_a_job_result_are_encoded_too(client):
    grid = {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "shape": [8, 8]}
    body = {
        "source": {"kind": "gaussian", "mean": [0.4, 0.4], "cov": [[0.02, 0.0], [0.0, 0.02]]},
        "target": {"kind": "gaussian", "mean": [0.6, 0.5], "cov": [[0.03, 0.0], [0.0, 0.02]]},
        "method": "static",
        "grid": grid,
    }
    plain = client.post("/v1/brenier-map", json=body).json()["map"]
    enc = client.post("/v1/brenier-map?arrays=base64", json=body).json()["map"]
    np.testing.assert_array_equal(decode(enc["images"]), np.asarray(plain["images"]))
    np.testing.assert_array_equal(decode(enc["potential"]), np.asarray(plain["potential"]))
    job = client.post(
        "/v1/jobs?wait=30", json={"kind": "geodesic", "request": GEODESIC["gaussians_2d"]["value"]}
    ).json()
    assert job["state"] == "succeeded"
    stored = client.get(f"/v1/jobs/{job['id']}/result").json()
    encoded = client.get(f"/v1/jobs/{job['id']}/result?arrays=base64").json()
    for fs, fe in zip(stored["frames"], encoded["frames"], strict=True):
        np.testing.assert_array_equal(decode(fe["velocity"]), np.asarray(fs["velocity"]))
    assert client.get(f"/v1/jobs/{job['id']}/result?arrays=hex").status_code == 422
    bad = client.post("/v1/transport/geodesic?arrays=hex", json=GEODESIC["gaussians_2d"]["value"])
    assert bad.status_code == 422 and bad.json()["errors"][0]["loc"] == ["query", "arrays"]
    assert bad.headers["content-type"] == "application/problem+json"


def test_an_encoded_identify_result_simulates_as_the_plain_one(client):
    body = IDENTIFY[next(iter(IDENTIFY))]["value"]
    plain = client.post("/v1/models/identify", json=body).json()
    enc = client.post("/v1/models/identify?arrays=base64", json=body).json()
    assert isinstance(enc["horizons"][0]["frames"][0]["velocity"], dict)
    start = plain["horizons"][0]["start"]
    sim = {
        "points": [[0.1, -0.2], [0.5, 0.3]],
        "times": [start + 0.1],
        "queries": [{"time": start, "point": [0.0, 0.0]}],
    }
    a = client.post("/v1/models/simulate", json={**sim, "model": plain})
    b = client.post("/v1/models/simulate", json={**sim, "model": enc})
    assert a.status_code == b.status_code == 200, b.text
    assert a.json() == b.json()
    bad = json.loads(json.dumps(enc))
    bad["horizons"][0]["frames"][0]["velocity"]["data"] = "!!"
    r = client.post("/v1/models/simulate", json={**sim, "model": bad})
    assert r.status_code == 422 and "base64" in r.text


def test_gzip_is_not_applied_to_small_answers(client):
    r = client.get("/healthz", headers={"Accept-Encoding": "gzip"})
    assert "content-encoding" not in r.headers
