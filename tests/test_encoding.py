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


# -- encoded arrays in requests ----------------------------------------------------------------


def encode(a, dtype: str = "float64") -> dict:
    a = np.ascontiguousarray(a, dtype={"float64": "<f8", "float32": "<f4"}[dtype])
    return {"dtype": dtype, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode("ascii")}


def _bumps(n: int):
    x = (np.arange(n) + 0.5) / n
    X, Y = np.meshgrid(x, x, indexing="ij")
    return np.exp(-((X - 0.3) ** 2 + (Y - 0.5) ** 2) / 0.01), np.exp(-((X - 0.7) ** 2 + (Y - 0.4) ** 2) / 0.02)


def _grids(a, b, n: int) -> dict:
    grid = {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "shape": [n, n]}
    return {
        "source": {"kind": "grid", "grid": grid, "values": a},
        "target": {"kind": "grid", "grid": grid, "values": b},
    }


def test_requests_take_encoded_arrays_and_answer_as_for_the_lists(client):
    n = 24
    a, b = _bumps(n)
    plain = client.post("/v1/transport/geodesic", json={**_grids(a.tolist(), b.tolist(), n), "method": "static"}).json()
    exact = client.post("/v1/transport/geodesic", json={**_grids(encode(a), encode(b), n), "method": "static"})
    assert exact.status_code == 200, exact.text
    timeless = {k: v for k, v in exact.json().items() if k != "convergence"}
    assert timeless == {k: v for k, v in plain.items() if k != "convergence"}  # float64 is exact
    half = client.post(
        "/v1/transport/geodesic", json={**_grids(encode(a, "float32"), encode(b, "float32"), n), "method": "static"}
    ).json()
    np.testing.assert_allclose(half["squared_distance"], plain["squared_distance"], rtol=1e-5)
    # samples: points and weights; evaluation points; as a job, stored and run again from the store
    rng = np.random.default_rng(4)
    x, y, w = rng.normal(size=(40, 2)), rng.normal(1.0, 0.5, size=(30, 2)), rng.random(40)
    lists = {
        "source": {"kind": "samples", "points": x.tolist(), "weights": w.tolist()},
        "target": {"kind": "samples", "points": y.tolist()},
    }
    coded = {
        "source": {"kind": "samples", "points": encode(x), "weights": encode(w)},
        "target": {"kind": "samples", "points": encode(y, "float32")},
    }
    r1, r2 = client.post("/v1/wasserstein", json=lists).json(), client.post("/v1/wasserstein", json=coded).json()
    np.testing.assert_allclose(r2["squared_distance"], r1["squared_distance"], rtol=1e-6)
    points = rng.normal(size=(5, 2))
    body = {
        "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
        "target": {"kind": "gaussian", "mean": [1.0, 0.0], "cov": [[2.0, 0.0], [0.0, 1.0]]},
    }
    m1 = client.post("/v1/brenier-map", json={**body, "evaluate": points.tolist()}).json()["evaluated"]
    m2 = client.post("/v1/brenier-map", json={**body, "evaluate": encode(points)}).json()["evaluated"]
    assert m1 == m2
    job = client.post(
        "/v1/jobs?wait=60",
        json={"kind": "geodesic", "request": {**_grids(encode(a), encode(b), n), "method": "static"}},
    ).json()
    assert job["state"] == "succeeded" and job["result"]["squared_distance"] == plain["squared_distance"]


def test_an_encoded_obstacle_is_the_boolean_one(client):
    n = 16
    a, b = _bumps(n)
    wall = np.zeros((n, n))
    wall[0:2, 12:16] = 1  # a corner without mass
    body = {**_grids(a.tolist(), b.tolist(), n), "time_steps": 8, "max_iterations": 200}
    r1 = client.post("/v1/transport/geodesic", json={**body, "obstacle": (wall > 0).tolist()})
    r2 = client.post("/v1/transport/geodesic", json={**body, "obstacle": encode(wall)})
    assert r1.status_code == r2.status_code == 200, r2.text
    assert r1.json()["squared_distance"] == r2.json()["squared_distance"]


def test_a_bad_encoded_array_is_a_422_at_its_field(client):
    n = 8
    a, b = _bumps(n)
    good = encode(a)
    nan = a.copy()
    nan[2, 3] = np.nan
    cases = [
        ({**good, "data": "not base64!"}, "base64"),
        ({**good, "shape": [n, n + 1]}, "holds 64 numbers"),
        ({**good, "dtype": "int16"}, "dtype float64 or float32"),
        (encode(nan), "values[2][3] = nan"),
        (encode(np.full((n, n), np.inf)), "not finite"),
        (encode(a[:, :4]), "shape [8, 4] where grid.shape is [8, 8]"),
    ]
    for value, words in cases:
        r = client.post("/v1/transport/geodesic", json={**_grids(value, b.tolist(), n), "method": "static"})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
        errors = r.json()["errors"]
        assert any(e["loc"] == ["body", "source", "values"] and words in e["msg"] for e in errors), (words, errors)
    r = client.post(
        "/v1/wasserstein",
        json={
            "source": {"kind": "samples", "points": encode(np.full((3, 2), np.nan))},
            "target": {"kind": "samples", "points": [[0.0, 0.0]]},
        },
    )
    assert r.status_code == 422 and r.json()["errors"][0]["loc"][:4] == ["body", "source", "points", 0]


def test_the_openapi_document_offers_the_encoded_form_of_every_large_request_array(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    encoded = {"$ref": "#/components/schemas/EncodedArray"}
    fields = [
        ("GridDensity", "values"),
        ("SamplesDensity", "points"),
        ("SamplesDensity", "weights"),
        ("SamplesDensity", "density"),
        ("GeodesicRequest", "obstacle"),
        ("GeodesicRequest", "potential"),
        ("BrenierMapRequest", "evaluate"),
        ("SimulateRequest", "points"),
        ("OutputsRequest", "states"),
    ]
    for model, field in fields:
        assert encoded in schemas[model]["properties"][field]["anyOf"], (model, field)
    assert schemas["EncodedArray"]["properties"]["dtype"]["enum"] == ["float64", "float32"]
