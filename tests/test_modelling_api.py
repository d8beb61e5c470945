"""Problem 1.2 over HTTP: propagation with exact PDF values, identification from observed
densities at unequal times, and simulation through the identified model."""

from __future__ import annotations

import numpy as np
import ot
from scipy.linalg import expm
from scipy.stats import multivariate_normal

from ocp.core.grid import Grid, gaussian_on_grid, kernel_on_grid
from ocp.transport import gaussian as og
from service.endpoints.modelling import DUFFING
from tests.factories import gaussian_json, rng
from tests.references import grid_lp


def _post(client, path, body):
    r = client.post(path, json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_linear_gaussian_propagation_has_the_exact_pdf(client):
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    C = np.array([[1.0, 0.5]])
    m0, P0 = np.array([1.0, -0.5]), np.array([[0.2, 0.05], [0.05, 0.1]])
    body = {
        "system": {"kind": "linear", "A": A.tolist(), "C": C.tolist()},
        "initial": gaussian_json(m0, P0),
        "count": 300,
        "seed": 3,
        "times": [0.0, 0.4, 1.3],
    }
    out = _post(client, "/v1/models/propagate", body)
    for snap in out["times"]:
        Phi = expm(A * snap["time"])
        pts = np.array(snap["points"])
        exact = multivariate_normal(Phi @ m0, Phi @ P0 @ Phi.T).pdf(pts)
        np.testing.assert_allclose(snap["density"], exact, rtol=1e-8)
        np.testing.assert_allclose(snap["outputs"], pts @ C.T, rtol=1e-12, atol=1e-12)


def test_duffing_pdf_grows_as_exp_delta_t_along_characteristics(client):
    body = {
        "system": DUFFING,
        "initial": {"kind": "uniform", "lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
        "count": 500,
        "seed": 0,
        "times": [0.5 * j for j in range(1, 11)],
    }
    out = _post(client, "/v1/models/propagate", body)
    assert len(out["times"]) == 10 and len(out["times"][0]["points"]) == 500
    for snap in out["times"]:
        np.testing.assert_allclose(snap["density"], np.exp(0.5 * snap["time"]) / 16.0, rtol=1e-8)
    # the same draws: the points at t are the flow of the points at 0 (spot-check one by hand)
    from scipy.integrate import solve_ivp

    x0 = np.random.default_rng(0).random((500, 2)) * 4 - 2
    sol = solve_ivp(lambda t, x: [x[1], -(x[0] ** 3) + x[0] - 0.5 * x[1]], (0, 5), x0[7], rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(out["times"][-1]["points"][7], sol.y[:, -1], rtol=1e-6, atol=1e-8)


def test_propagated_samples_carry_their_given_pdf(client):
    pts = rng(1).normal(size=(50, 1))
    body = {
        "system": {"kind": "ode", "states": ["x"], "rhs": ["-x"]},
        "initial": {"kind": "samples", "points": pts.tolist(), "density": np.exp(-(pts[:, 0] ** 2) / 2).tolist()},
        "times": [1.0],
    }
    snap = _post(client, "/v1/models/propagate", body)["times"][0]
    # ẋ = −x: x(1) = x0/e and ∇·f = −1, so ξ(1) = ξ0 · e
    np.testing.assert_allclose(np.array(snap["points"])[:, 0], pts[:, 0] / np.e, rtol=1e-9)
    np.testing.assert_allclose(snap["density"], np.e * np.exp(-(pts[:, 0] ** 2) / 2), rtol=1e-8)


GRID = {"lower": [-2.5, -2.5], "upper": [2.5, 2.5], "shape": [40, 40]}
GAUSSIANS = [
    (0.0, og.Gaussian(np.array([-1.0, -0.4]), np.array([[0.12, 0.02], [0.02, 0.1]]))),
    (0.3, og.Gaussian(np.array([0.0, 0.6]), np.array([[0.2, -0.04], [-0.04, 0.1]]))),
    (1.1, og.Gaussian(np.array([1.0, -0.3]), np.array([[0.1, 0.0], [0.0, 0.18]]))),
]


def _identify(client, **over):
    body = {
        "observations": [{"time": t, "density": gaussian_json(g.mean, g.cov)} for t, g in GAUSSIANS],
        "grid": GRID,
        "time_steps": 16,
        "frames_per_horizon": 5,
        **over,
    }
    return _post(client, "/v1/models/identify", body)


def test_identify_at_unequal_times(client):
    out = _identify(client)
    assert out["grid"] == GRID and len(out["horizons"]) == 2
    grid = Grid(tuple(GRID["lower"]), tuple(GRID["upper"]), tuple(GRID["shape"]))
    for j, h in enumerate(out["horizons"]):
        (t0, g0), (t1, g1) = GAUSSIANS[j], GAUSSIANS[j + 1]
        assert (h["start"], h["end"]) == (t0, t1) and h["convergence"]["converged"]
        np.testing.assert_allclose([f["time"] for f in h["frames"]], np.linspace(t0, t1, 5), rtol=1e-12)
        a, b = gaussian_on_grid(g0.mean, g0.cov, grid).values, gaussian_on_grid(g1.mean, g1.cov, grid).values
        np.testing.assert_allclose(h["squared_distance"], grid_lp(grid, a, b), rtol=1e-2)
        # velocity in physical time: the mean moves at (μ1 − μ0)/Δt
        vol = grid.cell_volume
        mid = h["frames"][2]
        rho, v = np.array(mid["density"]).ravel(), np.array(mid["velocity"]).reshape(2, -1)
        np.testing.assert_allclose((rho * v).sum(axis=1) * vol, (g1.mean - g0.mean) / (t1 - t0), rtol=2e-2, atol=2e-2)


def test_simulate_pushes_samples_of_each_observation_onto_the_next(client):
    out = _identify(client)
    r = rng(5)
    for j, h in enumerate(out["horizons"]):
        (t0, g0), (t1, g1) = GAUSSIANS[j], GAUSSIANS[j + 1]
        x0 = r.multivariate_normal(g0.mean, g0.cov, size=400)
        body = {"model": out, "points": x0.tolist(), "t0": t0, "times": [t1]}
        pushed = np.array(_post(client, "/v1/models/simulate", body)["times"][0]["points"])
        target = r.multivariate_normal(g1.mean, g1.cov, size=400)
        moved = ot.emd2(np.full(400, 1 / 400), np.full(400, 1 / 400), ot.dist(pushed, target))
        floor = ot.emd2(
            np.full(400, 1 / 400),
            np.full(400, 1 / 400),
            ot.dist(r.multivariate_normal(g1.mean, g1.cov, size=400), target),
        )
        assert moved < 0.25 * h["squared_distance"] + 2 * floor, (moved, h["squared_distance"], floor)


def test_simulate_through_a_known_field_is_exact(client):
    from service.endpoints.modelling import SIMULATE

    out = _post(client, "/v1/models/simulate", SIMULATE["constant_field"]["value"])
    np.testing.assert_allclose(out["times"][0]["points"], [[0.3], [0.6]], rtol=1e-12)
    np.testing.assert_allclose(out["times"][1]["points"], [[0.4], [0.7]], rtol=1e-12)
    np.testing.assert_allclose(out["velocities"], [[0.2]], rtol=1e-12)


def test_kernel_rasterisation_is_scipys_kde(client):
    pts = rng(2).normal(scale=0.5, size=(200, 2))
    obs = [{"time": t, "density": {"kind": "samples", "points": (pts + t).tolist()}} for t in (0.0, 1.0)]
    out = _post(
        client,
        "/v1/models/identify",
        {
            "observations": obs,
            "grid": GRID,
            "time_steps": 8,
            "frames_per_horizon": 2,
            "rasterise": "kernel",
            "bandwidth": 0.3,
        },
    )
    grid = Grid(tuple(GRID["lower"]), tuple(GRID["upper"]), tuple(GRID["shape"]))
    from scipy.stats import gaussian_kde

    kde = gaussian_kde(pts.T, bw_method=0.3)(grid.centres.T).reshape(grid.shape)
    np.testing.assert_allclose(
        out["horizons"][0]["frames"][0]["density"], kde / (kde.sum() * grid.cell_volume), rtol=1e-9
    )
    np.testing.assert_allclose(
        kernel_on_grid(pts, np.full(200, 1 / 200), grid, 0.3).values, kde / (kde.sum() * grid.cell_volume), rtol=1e-12
    )
