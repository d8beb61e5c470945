"""``method: "static"`` over HTTP: geodesic (same response shape as proximal), identify (and
simulate on its model), brenier-map with a GridMap and ``evaluate``, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from ocp.core.grid import Grid
from ocp.transport import gaussian as og
from tests.cases import geodesic_case
from tests.factories import gaussian_json
from tests.references import grid_lp

GRID = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [32, 32]}
G0 = og.Gaussian(np.array([-0.7, -0.5]), np.array([[0.1, 0.02], [0.02, 0.08]]))
G1 = og.Gaussian(np.array([0.6, 0.7]), np.array([[0.15, -0.03], [-0.03, 0.1]]))


def _grid_json(grid) -> dict:
    return {"lower": list(grid.lower), "upper": list(grid.upper), "shape": list(grid.shape)}


def _keys(d):
    """The nested key structure of a JSON object (values aside)."""
    if isinstance(d, dict):
        return {k: _keys(v) for k, v in d.items()}
    if isinstance(d, list) and d and isinstance(d[0], dict):
        return [_keys(d[0])]
    return None


def test_static_geodesic_has_the_proximal_shape_and_the_lp_distance(client):
    grid, a, b = geodesic_case("split", 32)
    g = _grid_json(grid)
    body = {
        "source": {"kind": "grid", "grid": g, "values": a.tolist()},
        "target": {"kind": "grid", "grid": g, "values": b.tolist()},
        "time_steps": 8,
        "frames": [0, 0.5, 1],
    }
    dynamic = client.post("/v1/transport/geodesic", json=body)
    static = client.post("/v1/transport/geodesic", json={**body, "method": "static"})
    assert dynamic.status_code == static.status_code == 200, static.text
    d, s = dynamic.json(), static.json()
    assert _keys(d) == _keys(s)
    assert s["method"] == "static" and s["time_steps"] is None and s["density_floor"] == 0.0
    assert s["convergence"]["converged"]
    np.testing.assert_allclose(s["squared_distance"], grid_lp(grid, a, b), rtol=5e-3)
    for f in s["frames"]:
        rho, v = np.array(f["density"]), np.array(f["velocity"])
        assert rho.shape == (32, 32) and v.shape == (2, 32, 32)
        np.testing.assert_allclose(rho.sum() * grid.cell_volume, 1.0, atol=1e-9)
        assert np.all(v[:, rho == 0] == 0)


def test_static_identify_and_simulate_on_its_model(client):
    """Gaussians translated at unequal time steps: each horizon's W² is the closed form's, the
    velocities are in physical time (the mean moves at Δμ/Δt), and simulate takes points along."""
    times = [0.0, 0.5, 2.0]
    means = [np.array([-0.8, 0.0]), np.array([0.0, 0.2]), np.array([0.7, -0.2])]
    cov = np.array([[0.08, 0.01], [0.01, 0.06]])
    obs = [{"time": t, "density": gaussian_json(m, cov)} for t, m in zip(times, means, strict=True)]
    r = client.post(
        "/v1/models/identify", json={"observations": obs, "grid": GRID, "method": "static", "frames_per_horizon": 5}
    )
    assert r.status_code == 200, r.text
    model = r.json()
    x = Grid(tuple(GRID["lower"]), tuple(GRID["upper"]), tuple(GRID["shape"])).centres
    for j, h in enumerate(model["horizons"]):
        w2 = float(np.sum((means[j + 1] - means[j]) ** 2))
        np.testing.assert_allclose(h["squared_distance"], w2, rtol=2e-2)
        mid = h["frames"][2]
        rho = np.array(mid["density"]).ravel()
        v = np.array(mid["velocity"]).reshape(2, -1)
        mean_velocity = (v * rho).sum(axis=1) / rho.sum()
        np.testing.assert_allclose(mean_velocity, (means[j + 1] - means[j]) / (times[j + 1] - times[j]), atol=0.05)
        np.testing.assert_allclose(rho @ x / rho.sum(), (means[j] + means[j + 1]) / 2, atol=0.02)
    sim = client.post("/v1/models/simulate", json={"model": model, "points": [means[0].tolist()], "times": [2.0]})
    assert sim.status_code == 200, sim.text
    np.testing.assert_allclose(sim.json()["times"][0]["points"][0], means[2], atol=0.1)


def test_static_brenier_map_is_a_grid_map_and_evaluates_like_the_affine_one(client):
    body = {
        "source": gaussian_json(G0.mean, G0.cov),
        "target": gaussian_json(G1.mean, G1.cov),
        "method": "static",
        "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [96, 96]},
        "evaluate": [[-0.7, -0.5], [-0.5, -0.3], [-0.9, -0.6]],
        "steps": [0.0, 0.5, 1.0],
    }
    r = client.post("/v1/brenier-map", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["method"] == "static" and out["map"]["kind"] == "grid"
    assert np.array(out["map"]["images"]).shape == (2, 96, 96)
    assert np.array(out["map"]["potential"]).shape == (96, 96)
    affine = og.brenier_map(G0, G1)
    exact = np.array(body["evaluate"]) @ affine.matrix.T + affine.offset
    np.testing.assert_allclose(out["evaluated"], exact, atol=6 / 96)  # within a cell
    np.testing.assert_allclose(out["squared_distance"], og.bures_squared(G0, G1), rtol=1e-2)
    assert [p["distance_from_source"] for p in out["path"]] == pytest.approx([0, out["distance"] / 2, out["distance"]])
    closed = client.post("/v1/brenier-map", json={k: v for k, v in body.items() if k not in ("method", "grid")})
    assert closed.status_code == 200
    np.testing.assert_allclose(closed.json()["evaluated"], exact, atol=1e-12)


@pytest.mark.parametrize(
    "body, field",
    [
        ({"method": "static"}, "grid"),  # Gaussians need a grid to be put on
        ({"method": "static", "grid": {"lower": [-3, -3], "upper": [3, 3], "shape": [16, 1]}}, "grid"),
        (
            {
                "evaluate": [[0.0, 0.0, 1.0]],
                "method": "static",
                "grid": {"lower": [-3, -3], "upper": [3, 3], "shape": [8, 8]},
            },
            "evaluate",
        ),
        ({"grid": {"lower": [-3, -3], "upper": [3, 3], "shape": [8, 8]}}, "grid"),
        ({"method": "monge"}, "method"),
    ],
)
def test_static_brenier_map_bad_input_is_a_422(client, body, field):
    base = {"source": gaussian_json(G0.mean, G0.cov), "target": gaussian_json(G1.mean, G1.cov)}
    r = client.post("/v1/brenier-map", json={**base, **body})
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    if field is not None:
        assert field in r.text


def test_evaluate_of_a_sample_map_is_refused(client):
    pts = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    r = client.post(
        "/v1/brenier-map",
        json={
            "source": {"kind": "samples", "points": pts},
            "target": {"kind": "samples", "points": pts},
            "evaluate": [[0.0, 0.0]],
        },
    )
    assert r.status_code == 422 and "evaluate" in r.text
