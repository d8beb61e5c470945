"""The entropic map through the API: /v1/brenier-map and /v1/models/refine with method entropic,
the composed map in /v1/models/outputs, its limits and its bad input."""

from __future__ import annotations

import numpy as np
import ot
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.factories import rng, samples_json


def _barycentre(arrays: dict, eps: float, x: np.ndarray) -> np.ndarray:
    y, w, g = (np.asarray(arrays[k], float) for k in ("points", "weights", "potential"))
    logits = np.log(w)[None, :] + (g[None, :] - 0.5 * ot.dist(x, y)) / eps
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    return (p / p.sum(axis=1, keepdims=True)) @ y


def _evaluate(m: dict, x: np.ndarray) -> np.ndarray:
    """The map object's formula as docs/api.md states it, evaluated here (not by the service)."""
    value = _barycentre(m, m["epsilon"], x)
    return value if "centre" not in m else value - _barycentre(m["centre"], m["epsilon"], x) + x


def test_an_entropic_map_in_five_dimensions_is_evaluable_anywhere_by_its_own_formula(client):
    r = rng(0)
    x = r.normal(size=(300, 5))
    y = x @ np.diag([1.5, 1.0, 0.7, 1.2, 1.0]) + 1.0 + 0.1 * r.normal(size=(300, 5))
    new = r.normal(size=(7, 5))
    out = client.post(
        "/v1/brenier-map",
        json={"source": samples_json(x), "target": samples_json(y), "method": "entropic", "evaluate": new.tolist()},
    )
    assert out.status_code == 200, out.text
    j = out.json()
    assert j["method"] == "entropic" and j["map"]["kind"] == "entropic" and j["sinkhorn"]["converged"]
    np.testing.assert_allclose(j["evaluated"], _evaluate(j["map"], new), rtol=1e-9, atol=1e-9)
    choice = j["epsilon_choice"]
    assert choice["epsilon"] == j["map"]["epsilon"] == choice["ladder"][int(np.argmin(choice["scores"]))]
    # the map moves the samples about as far as the exact LP says they are apart
    exact = ot.emd2([], [], ot.dist(x, y))
    assert 0.9 * exact < j["squared_distance"] < 1.1 * exact
    for entry in j["path"]:
        np.testing.assert_allclose(entry["distance_from_source"], entry["s"] * j["distance"], rtol=1e-12)


def test_a_debiased_map_carries_its_centre_and_keeps_the_targets_spread(client):
    """Debiased, the map is T − C + x with C the source's map onto itself: the client's formula gives
    the service's values, and the pushed source keeps the target's variance, which the plain map
    shrinks."""
    r = rng(3)
    x, y = r.normal(size=(400, 2)), 2.0 * r.normal(size=(400, 2)) + 1.0
    body = {"source": samples_json(x), "target": samples_json(y), "method": "entropic", "epsilon": 0.5}
    new = r.normal(size=(5, 2))
    plain = client.post("/v1/brenier-map", json={**body, "evaluate": new.tolist()}).json()
    debiased = client.post("/v1/brenier-map", json={**body, "debias": True, "evaluate": new.tolist()}).json()
    assert "centre" not in plain["map"] and "centre" in debiased["map"], debiased
    assert debiased["sinkhorn"]["centre_iterations"] > 0
    np.testing.assert_allclose(debiased["evaluated"], _evaluate(debiased["map"], new), rtol=1e-9, atol=1e-9)
    pushed = {k: _evaluate(j["map"], x) for k, j in (("plain", plain), ("debiased", debiased))}
    target = np.var(y, axis=0).sum()
    assert abs(np.var(pushed["debiased"], axis=0).sum() / target - 1) < 0.05  # 0.98 measured
    assert np.var(pushed["plain"], axis=0).sum() / target < 0.85  # 0.77 measured


def test_a_given_epsilon_is_used_and_arrays_may_be_base64(client):
    r = rng(1)
    x, y = r.normal(size=(50, 3)), r.normal(size=(40, 3)) + 2
    body = {"source": samples_json(x), "target": samples_json(y, r.uniform(1, 2, 40)), "method": "entropic"}
    plain = client.post("/v1/brenier-map", json={**body, "epsilon": 0.5}).json()
    assert plain["map"]["epsilon"] == 0.5 and "epsilon_choice" not in plain
    coded = client.post("/v1/brenier-map?arrays=base64", json={**body, "epsilon": 0.5}).json()
    import base64

    g = np.frombuffer(base64.b64decode(coded["map"]["potential"]["data"]), "<f8")
    np.testing.assert_allclose(g, plain["map"]["potential"], rtol=1e-12, atol=1e-12)


def test_refine_by_an_entropic_map_in_six_dimensions_composes_with_the_output_map(client):
    """β ∘ h with h an expression map: /v1/models/outputs gives β(h(x)), as the map's own formula
    does; the refined prediction is far closer to the measurement than the unrefined one."""
    r = rng(2)
    states = r.normal(size=(600, 6))
    outputs = [f"x{i + 1} + 0.2*x{(i + 1) % 6 + 1}**2" for i in range(6)]

    def h(x):
        return x + 0.2 * np.roll(x, -1, axis=1) ** 2

    measured = 1.5 * h(r.normal(size=(600, 6))) - 3.0
    out = client.post(
        "/v1/models/refine",
        json={
            "prediction": samples_json(h(states)),
            "measurement": samples_json(measured),
            "output_map": {"kind": "expression", "states": [f"x{i + 1}" for i in range(6)], "outputs": outputs},
            "method": "entropic",
            "debias": True,
        },
    )
    assert out.status_code == 200, out.text
    j = out.json()
    assert j["refined_output_map"]["kind"] == "composed"
    assert j["refined_output_map"]["correction"]["kind"] == "entropic" and "centre" in j["map"]
    # the floor: W₂ between the measurement and a fresh draw of its law, as many points
    floor = np.sqrt(ot.emd2([], [], ot.dist(measured, 1.5 * h(r.normal(size=(600, 6))) - 3.0)))
    assert j["distance_after"] < 1.25 * floor < 0.4 * j["distance_before"], (j["distance_after"], floor)
    fresh = r.normal(size=(20, 6))
    got = client.post("/v1/models/outputs", json={"output_map": j["refined_output_map"], "states": fresh.tolist()})
    assert got.status_code == 200, got.text
    np.testing.assert_allclose(got.json()["outputs"], _evaluate(j["map"], h(fresh)), rtol=1e-9, atol=1e-9)


S1 = {"kind": "samples", "points": [[0.0], [1.0]]}
S2 = {"kind": "samples", "points": [[0.0, 1.0], [1.0, 0.0]]}


@pytest.mark.parametrize(
    "body, loc, words",
    [
        ({"source": S1, "target": S1, "method": "entropic", "epsilon": 0}, "epsilon", "positive finite"),
        ({"source": S1, "target": S1, "method": "entropic", "epsilon": "big"}, "epsilon", "positive finite"),
        ({"source": S1, "target": S1, "epsilon": 0.1}, "epsilon", "method entropic"),
        ({"source": S1, "target": S1, "debias": True}, "debias", "method entropic"),
        ({"source": S1, "target": S2, "method": "entropic"}, "body", "dimensional"),
        (
            {"source": {"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]}, "target": S1, "method": "entropic"},
            "source",
            "samples onto samples",
        ),
        (
            {"source": S1, "target": S1, "method": "entropic", "grid": {"lower": [0], "upper": [1], "shape": [4]}},
            "grid",
            "leave out grid",
        ),
        (
            {"source": {**S1, "weights": [0.0, 0.0]}, "target": S1, "method": "entropic"},
            "source",
            "all values are zero",
        ),
        ({"source": S1, "target": S1, "method": "entropic", "evaluate": [[0.0, 1.0]]}, "evaluate", "coordinates"),
    ],
)
def test_bad_entropic_input_is_a_422_naming_the_field(client, body, loc, words):
    r = client.post("/v1/brenier-map", json=body)
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json"), r.text
    assert loc in [str(p) for p in r.json()["errors"][0]["loc"]] and words in r.text, r.text


def test_the_entropic_sample_limit_is_its_own_setting():
    app = create_app(Settings(workers=1, interactive_workers=1, max_samples=10, max_entropic_samples=40))
    points = {"kind": "samples", "points": [[float(i)] for i in range(30)]}
    with TestClient(app, raise_server_exceptions=False) as c:
        ok = c.post("/v1/brenier-map", json={"source": points, "target": points, "method": "entropic", "epsilon": 1.0})
        assert ok.status_code == 200, ok.text
        lp = c.post("/v1/brenier-map", json={"source": points, "target": points})
        assert lp.status_code == 413 and "max_samples" in lp.json()["detail"]
        big = {"kind": "samples", "points": [[float(i)] for i in range(41)]}
        over = c.post("/v1/brenier-map", json={"source": big, "target": points, "method": "entropic"})
        assert over.status_code == 413 and "DENSITRACK_MAX_ENTROPIC_SAMPLES" in over.json()["detail"]
