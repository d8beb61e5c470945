"""POST /v1/transport/geodesic over HTTP: the contract's fields, rasterisation of each kind
of density, both methods, and the unconverged case."""

from __future__ import annotations

import numpy as np
import ot

from ocp.core.grid import SUPPORT_EDGE_FACTOR, Grid, samples_on_grid, scattered_pdf_on_grid
from ocp.transport import gaussian as og
from tests.factories import gaussian_json, rng

GRID = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [24, 24]}


def _post(client, body):
    r = client.post("/v1/transport/geodesic", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_gaussians_geodesic_matches_the_closed_form(client):
    g0 = og.Gaussian(np.array([-0.7, -0.5]), np.array([[0.1, 0.02], [0.02, 0.08]]))
    g1 = og.Gaussian(np.array([0.6, 0.7]), np.array([[0.15, -0.03], [-0.03, 0.1]]))
    body = {
        "source": gaussian_json(g0.mean, g0.cov),
        "target": gaussian_json(g1.mean, g1.cov),
        "grid": GRID,
        "time_steps": 16,
        "frames": [0.0, 0.5, 1.0],
    }
    out = _post(client, body)
    assert out["method"] == "proximal" and out["grid"] == GRID and out["time_steps"] == 16
    assert out["convergence"]["converged"] and out["convergence"]["iterations"] > 0
    np.testing.assert_allclose(out["squared_distance"], og.bures_squared(g0, g1), rtol=1e-2)
    np.testing.assert_allclose(out["distance"] ** 2, out["squared_distance"], rtol=1e-12)
    assert [f["s"] for f in out["frames"]] == [0.0, 0.5, 1.0]
    cell = (4.0 / 24) ** 2
    for f in out["frames"]:
        rho, v = np.array(f["density"]), np.array(f["velocity"])
        assert rho.shape == (24, 24) and v.shape == (2, 24, 24)
        np.testing.assert_allclose(rho.sum() * cell, 1.0, atol=1e-9)
    # the midpoint's mean is McCann's
    x = Grid(tuple(GRID["lower"]), tuple(GRID["upper"]), tuple(GRID["shape"])).centres
    mid = np.array(out["frames"][1]["density"]).ravel()
    np.testing.assert_allclose((mid[:, None] * x).sum(axis=0) * cell, 0.5 * (g0.mean + g1.mean), atol=5e-3)


def test_samples_are_binned_and_pdf_values_interpolated(client):
    r = rng(7)
    points = r.normal(scale=0.4, size=(400, 2)) - 0.5
    weights = r.random(400)
    scattered = r.uniform(-1.5, 1.5, size=(300, 2))
    pdf = np.exp(-np.sum((scattered - 0.5) ** 2, axis=1) / 0.3)
    body = {
        "source": {"kind": "samples", "points": points.tolist(), "weights": weights.tolist()},
        "target": {"kind": "samples", "points": scattered.tolist(), "density": pdf.tolist()},
        "grid": GRID,
        "time_steps": 8,
        "frames": [0.0, 1.0],
    }
    out = _post(client, body)
    grid = Grid(tuple(GRID["lower"]), tuple(GRID["upper"]), tuple(GRID["shape"]))
    binned = samples_on_grid(points, weights / weights.sum(), grid).values
    # independent binning: numpy's histogram
    hist, *_ = np.histogram2d(points[:, 0], points[:, 1], bins=24, range=[[-2, 2], [-2, 2]], weights=weights)
    np.testing.assert_allclose(binned, hist / (hist.sum() * grid.cell_volume), rtol=1e-12)
    np.testing.assert_allclose(out["frames"][0]["density"], binned, rtol=1e-9, atol=1e-12)
    # independent interpolation: scipy's griddata (linear on the Delaunay triangulation), 0 in
    # the simplices whose longest edge is over SUPPORT_EDGE_FACTOR × the median one
    from scipy.interpolate import griddata
    from scipy.spatial import Delaunay

    values = griddata(scattered, pdf, grid.centres, method="linear", fill_value=0.0)
    tri = Delaunay(scattered)
    longest = np.array([max(np.linalg.norm(scattered[i] - scattered[j]) for i in s for j in s) for s in tri.simplices])
    dropped = np.flatnonzero(longest > SUPPORT_EDGE_FACTOR * np.median(longest))
    values[np.isin(tri.find_simplex(grid.centres), dropped)] = 0.0
    values = values.reshape(grid.shape)
    np.testing.assert_allclose(
        out["frames"][1]["density"], values / (values.sum() * grid.cell_volume), rtol=1e-9, atol=1e-12
    )


def test_pdf_values_are_interpolated_on_the_samples_support_not_their_hull():
    """A ring of samples with its true PDF (uniform on the annulus 0.7 ≤ |x| ≤ 1): the hole gets
    no mass — the plain interpolation over the convex hull gives it some — and the gridded
    density is the true one away from the edges."""
    r = rng(3)
    grid = Grid((-1.2, -1.2), (1.2, 1.2), (48, 48))
    radius, angle = np.sqrt(r.uniform(0.49, 1.0, 4000)), r.uniform(0, 2 * np.pi, 4000)
    points = np.c_[radius * np.cos(angle), radius * np.sin(angle)]
    truth = 1 / (np.pi * (1 - 0.49))
    pdf = np.full(len(points), truth)
    values = scattered_pdf_on_grid(points, pdf, grid).values.ravel()
    dist = np.linalg.norm(grid.centres, axis=1)
    assert np.all(values[dist < 0.6] == 0.0)  # the hole
    interior = (dist > 0.75) & (dist < 0.95)
    np.testing.assert_allclose(values[interior], truth, rtol=0.1)
    from scipy.interpolate import griddata

    hull = griddata(points, pdf, grid.centres, method="linear", fill_value=0.0)
    assert hull[dist < 0.6].min() > 0


def test_ipopt_1d_geodesic_is_exact(client):
    grid = {"lower": [0.0], "upper": [1.0], "shape": [32]}
    x = (np.arange(32) + 0.5) / 32
    a, b = np.exp(-(((x - 0.3) / 0.1) ** 2)), np.exp(-(((x - 0.7) / 0.05) ** 2))
    body = {
        "source": {"kind": "grid", "grid": grid, "values": a.tolist()},
        "target": {"kind": "grid", "grid": grid, "values": b.tolist()},
        "time_steps": 16,
        "method": "ipopt",
    }
    out = _post(client, body)
    assert out["method"] == "ipopt" and out["convergence"]["converged"]
    exact = ot.wasserstein_1d(x, x, a / a.sum(), b / b.sum(), p=2)
    np.testing.assert_allclose(out["squared_distance"], exact, rtol=5e-3)
    prox = _post(client, {**body, "method": "proximal", "tolerance": 1e-5})
    np.testing.assert_allclose(prox["squared_distance"], out["squared_distance"], rtol=2e-3)


def test_iteration_limit_is_a_result_not_an_error(client):
    body = {
        "source": gaussian_json([-1.0, 0.0], np.eye(2) * 0.1),
        "target": gaussian_json([1.0, 0.0], np.eye(2) * 0.1),
        "grid": GRID,
        "max_iterations": 3,
    }
    out = _post(client, body)
    assert out["convergence"]["converged"] is False
    assert out["convergence"]["status"] == "max_iterations"
    assert np.isfinite(out["squared_distance"])
