"""/v1/wasserstein and /v1/brenier-map over HTTP, against independent references."""

from __future__ import annotations

import numpy as np
import ot
import ot.gaussian as potg
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import linear_sum_assignment

from tests.factories import gaussian_json, rng, samples_json, spd


def post_ok(client, path, body):
    r = client.post(path, json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_gaussian_distance_is_closed_form(client):
    r = rng(1)
    m0, m1, S0, S1 = r.normal(size=4), r.normal(size=4), spd(r, 4), spd(r, 4)
    out = post_ok(client, "/v1/wasserstein", {"source": gaussian_json(m0, S0), "target": gaussian_json(m1, S1)})
    assert out["method"] == "gaussian_closed_form"
    np.testing.assert_allclose(out["distance"], potg.bures_wasserstein_distance(m0, m1, S0, S1), rtol=1e-10)
    np.testing.assert_allclose(out["squared_distance"], out["distance"] ** 2, rtol=1e-12)


@pytest.mark.parametrize("d,n,m", [(2, 60, 45), (3, 200, 150), (5, 300, 300)])
def test_weighted_samples_match_pot_emd2(client, d, n, m):
    r = rng(d * 100 + n)
    x, y = r.normal(size=(n, d)), r.normal(size=(m, d)) * 1.5 + 0.7
    a, b = r.random(n) + 0.01, r.random(m) + 0.01
    out = post_ok(client, "/v1/wasserstein", {"source": samples_json(x, a), "target": samples_json(y, b)})
    assert out["method"] == "exact_lp"
    ref = ot.emd2(a / a.sum(), b / b.sum(), ot.dist(x, y), numItermax=10**8)
    np.testing.assert_allclose(out["squared_distance"], ref, rtol=1e-9)


def test_equal_weight_samples_match_the_assignment_problem(client):
    """Uniform n-vs-n: the LP optimum is a permutation, found independently by the Hungarian method."""
    r = rng(3)
    x, y = r.normal(size=(80, 2)), r.uniform(-1, 2, size=(80, 2))
    out = post_ok(client, "/v1/wasserstein", {"source": samples_json(x), "target": samples_json(y)})
    C = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(C)
    np.testing.assert_allclose(out["squared_distance"], C[rows, cols].mean(), rtol=1e-10)


def test_one_dimensional_samples_use_quantiles(client):
    r = rng(4)
    x, y = r.normal(size=(300, 1)), r.exponential(size=(200, 1))
    a, b = r.random(300), r.random(200)
    out = post_ok(client, "/v1/wasserstein", {"source": samples_json(x, a), "target": samples_json(y, b)})
    assert out["method"] == "quantile_1d"
    ref = ot.emd2(a / a.sum(), b / b.sum(), ot.dist(x, y), numItermax=10**8)  # the LP, independently
    np.testing.assert_allclose(out["squared_distance"], ref, rtol=1e-9)


def test_grid_densities_are_weighted_cell_centres(client):
    r = rng(5)
    grid = {"lower": [-1.0, 0.0], "upper": [1.0, 3.0], "shape": [6, 5]}
    u, v = r.random((6, 5)), r.random((6, 5))
    u[0, :] = 0.0  # zero cells are allowed
    out = post_ok(
        client,
        "/v1/wasserstein",
        {
            "source": {"kind": "grid", "grid": grid, "values": u.tolist()},
            "target": {"kind": "grid", "grid": grid, "values": v.tolist()},
        },
    )
    assert out["method"] == "grid"
    xs = -1 + (np.arange(6) + 0.5) * (2 / 6)
    ys = 0 + (np.arange(5) + 0.5) * (3 / 5)
    centres = np.array([[a, b] for a in xs for b in ys])
    ref = ot.emd2(u.ravel() / u.sum(), v.ravel() / v.sum(), ot.dist(centres, centres))
    np.testing.assert_allclose(out["squared_distance"], ref, rtol=1e-9)


def test_gaussian_against_samples_is_refused_with_a_reason(client):
    out = client.post(
        "/v1/wasserstein",
        json={"source": gaussian_json([0.0], [[1.0]]), "target": samples_json([[0.0], [1.0]])},
    )
    assert out.status_code == 422
    assert out.headers["content-type"] == "application/problem+json"
    assert "no exact method" in out.json()["detail"]


def test_gaussian_brenier_map_and_path(client):
    r = rng(6)
    m0, m1, S0, S1 = r.normal(size=3), r.normal(size=3), spd(r, 3), spd(r, 3)
    steps = [0.0, 0.2, 0.5, 1.0]
    out = post_ok(
        client, "/v1/brenier-map", {"source": gaussian_json(m0, S0), "target": gaussian_json(m1, S1), "steps": steps}
    )
    A, b = potg.bures_wasserstein_mapping(m0, m1, S0, S1)
    assert out["map"]["kind"] == "affine"
    np.testing.assert_allclose(out["map"]["matrix"], A, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(out["map"]["offset"], b, rtol=1e-9, atol=1e-11)
    w = potg.bures_wasserstein_distance(m0, m1, S0, S1)
    np.testing.assert_allclose(out["distance"], w, rtol=1e-10)
    for entry, s in zip(out["path"], steps, strict=True):
        T = (1 - s) * np.eye(3) + s * A
        np.testing.assert_allclose(entry["mean"], (1 - s) * m0 + s * m1, atol=1e-12)
        np.testing.assert_allclose(entry["cov"], T @ S0 @ T, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(entry["distance_from_source"], s * w, rtol=1e-9, atol=1e-12)


def test_discrete_map_and_its_displacement_interpolation(client):
    """The barycentric map of a permutation plan is that permutation; the interpolant of the
    plan at s is at LP distance s·W from the source (checked by an independent LP)."""
    r = rng(8)
    x, y = r.normal(size=(40, 2)), r.normal(size=(40, 2)) + [3.0, 0.0]  # noqa: RUF005 (a numpy shift)
    out = post_ok(
        client, "/v1/brenier-map", {"source": samples_json(x), "target": samples_json(y), "steps": [0.0, 0.3, 1.0]}
    )
    C = ot.dist(x, y)
    rows, cols = linear_sum_assignment(C)
    dmap = out["map"]
    assert dmap["kind"] == "discrete"
    np.testing.assert_allclose(dmap["points"], x)
    np.testing.assert_allclose(np.asarray(dmap["images"])[rows], y[cols], atol=1e-12)
    w = np.sqrt(C[rows, cols].mean())
    np.testing.assert_allclose(out["distance"], w, rtol=1e-10)
    s = 0.3
    xs = (1 - s) * x + s * np.asarray(dmap["images"])
    w_s = np.sqrt(ot.emd2(np.full(40, 1 / 40), np.full(40, 1 / 40), ot.dist(x, xs)))
    np.testing.assert_allclose(out["path"][1]["distance_from_source"], w_s, rtol=1e-9)
    np.testing.assert_allclose(out["path"][1]["distance_to_target"], (1 - s) * w, rtol=1e-9)


# ---- properties of the discrete distance (hypothesis, against the service's ocp layer) -----


from ocp.transport.discrete import Empirical  # noqa: E402
from ocp.transport.distances import wasserstein  # noqa: E402


@st.composite
def clouds(draw, d):
    n = draw(st.integers(1, 12))
    pts = draw(arrays(float, (n, d), elements=st.floats(-10, 10)))
    w = draw(arrays(float, n, elements=st.floats(0.01, 1.0)))
    return Empirical.from_masses(pts, w)


@settings(max_examples=80, deadline=None)
@given(st.data())
def test_discrete_w2_is_a_metric(data):
    d = data.draw(st.integers(1, 3))
    a, b, c = (data.draw(clouds(d)) for _ in range(3))
    ab, ba = wasserstein(a, b).distance, wasserstein(b, a).distance
    np.testing.assert_allclose(ab, ba, rtol=1e-9, atol=1e-9)
    assert wasserstein(a, a).distance < 1e-6
    assert wasserstein(a, c).distance <= ab + wasserstein(b, c).distance + 1e-7


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_translating_samples_moves_w2_by_exactly_the_shift(data):
    d = data.draw(st.integers(1, 3))
    a = data.draw(clouds(d))
    shift = data.draw(arrays(float, d, elements=st.floats(-5, 5)))
    moved = Empirical(a.points + shift, a.weights)
    np.testing.assert_allclose(wasserstein(a, moved).squared_distance, shift @ shift, rtol=1e-7, atol=1e-9)
