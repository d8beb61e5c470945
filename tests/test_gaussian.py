"""Gaussian closed forms (ocp.transport.gaussian) against POT's independent implementation and invariants."""

from __future__ import annotations

import numpy as np
import ot.gaussian as potg
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ocp.errors import NoBrenierMap
from ocp.transport.gaussian import Gaussian, brenier_map, bures_squared, geodesic
from tests.factories import rng, spd


def random_gaussian(r, d):
    return Gaussian(r.normal(size=d), spd(r, d))


@pytest.mark.parametrize("d", [1, 2, 3, 10])
def test_brenier_map_matches_pot(d):
    r = rng(d)
    g0, g1 = random_gaussian(r, d), random_gaussian(r, d)
    m = brenier_map(g0, g1)
    A, b = potg.bures_wasserstein_mapping(g0.mean, g1.mean, g0.cov, g1.cov)
    np.testing.assert_allclose(m.matrix, A, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(m.offset, b, rtol=1e-9, atol=1e-10)
    w_pot = potg.bures_wasserstein_distance(g0.mean, g1.mean, g0.cov, g1.cov)
    np.testing.assert_allclose(np.sqrt(bures_squared(g0, g1)), w_pot, rtol=1e-10)
    np.testing.assert_allclose(m.squared_distance, w_pot**2, rtol=1e-10)


def test_offset_is_mu1_minus_gamma_mu0_not_the_papers_mu1_minus_mu0():
    r = rng(5)
    g0 = Gaussian(np.array([3.0, -1.0]), spd(r, 2))
    g1 = Gaussian(np.array([0.5, 2.0]), spd(r, 2))
    m = brenier_map(g0, g1)
    # the map sends the source mean to the target mean
    np.testing.assert_allclose(m(g0.mean[None, :])[0], g1.mean, atol=1e-12)
    assert not np.allclose(m.offset, g1.mean - g0.mean)


def test_singular_target_is_covered_by_the_theory():
    """Σ0 ≻ 0 and Σ1 singular: ker Σ0 = {0}, so the map exists and is exact."""
    r = rng(2)
    g0 = Gaussian(np.zeros(3), spd(r, 3))
    v = r.normal(size=(3, 1))
    g1 = Gaussian(np.ones(3), v @ v.T)  # rank 1
    m = brenier_map(g0, g1)
    np.testing.assert_allclose(m.matrix @ g0.cov @ m.matrix, g1.cov, atol=1e-12)
    # for Σ1 = v vᵀ: tr(Σ1½ Σ0 Σ1½)½ = √(vᵀ Σ0 v)   (POT's sqrtm returns NaN here)
    v = v[:, 0]
    expected = np.sum((g1.mean - g0.mean) ** 2) + np.trace(g0.cov) + v @ v - 2 * np.sqrt(v @ g0.cov @ v)
    np.testing.assert_allclose(m.squared_distance, expected, rtol=1e-10)
    np.testing.assert_allclose(bures_squared(g0, g1), expected, rtol=1e-10)


def test_degenerate_source_onto_spread_target_has_no_map():
    g0 = Gaussian(np.zeros(2), np.diag([1.0, 0.0]))
    g1 = Gaussian(np.zeros(2), np.eye(2))
    with pytest.raises(NoBrenierMap, match="ker"):
        brenier_map(g0, g1)
    # the distance is still defined: W² = tr Σ0 + tr Σ1 − 2 tr (Σ1½ Σ0 Σ1½)½ = 1 + 2 − 2
    np.testing.assert_allclose(bures_squared(g0, g1), 1.0, rtol=1e-12)


def test_same_rank_degenerate_pair_maps_within_the_plane():
    g0 = Gaussian(np.zeros(2), np.diag([2.0, 0.0]))
    g1 = Gaussian(np.array([1.0, 0.0]), np.diag([8.0, 0.0]))
    m = brenier_map(g0, g1)
    np.testing.assert_allclose(m.matrix @ g0.cov @ m.matrix, g1.cov, atol=1e-12)
    np.testing.assert_allclose(m.squared_distance, 1.0 + (np.sqrt(8) - np.sqrt(2)) ** 2, rtol=1e-12)


def test_mccann_path_is_a_constant_speed_geodesic():
    r = rng(7)
    g0, g1 = random_gaussian(r, 3), random_gaussian(r, 3)
    steps = [0.0, 0.1, 0.3, 0.5, 0.9, 1.0]
    bmap, path = geodesic(g0, g1, steps)
    w = np.sqrt(bmap.squared_distance)
    for p in path:
        # distances from the independent Bures formula of POT
        np.testing.assert_allclose(
            potg.bures_wasserstein_distance(g0.mean, p.gaussian.mean, g0.cov, p.gaussian.cov), p.s * w, atol=2e-7
        )
        np.testing.assert_allclose(p.distance_from_source, p.s * w, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(p.distance_to_target, (1 - p.s) * w, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(path[0].gaussian.cov, g0.cov, atol=1e-12)
    np.testing.assert_allclose(path[-1].gaussian.cov, g1.cov, atol=1e-10)


# ---- properties (hypothesis) -------------------------------------------------------------

dims = st.integers(1, 4)


@st.composite
def gaussians(draw, d):
    mean = draw(arrays(float, d, elements=st.floats(-5, 5)))
    factor = draw(arrays(float, (d, d), elements=st.floats(-2, 2)))
    return Gaussian(mean, factor @ factor.T + 0.05 * np.eye(d))


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_bures_is_symmetric_and_satisfies_the_triangle_inequality(data):
    d = data.draw(dims)
    a, b, c = (data.draw(gaussians(d)) for _ in range(3))
    ab, ba = np.sqrt(bures_squared(a, b)), np.sqrt(bures_squared(b, a))
    np.testing.assert_allclose(ab, ba, rtol=1e-9, atol=1e-7)
    ac, bc = np.sqrt(bures_squared(a, c)), np.sqrt(bures_squared(b, c))
    assert ac <= ab + bc + 1e-7


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_brenier_map_pushes_mean_and_covariance_exactly(data):
    d = data.draw(dims)
    a, b = data.draw(gaussians(d)), data.draw(gaussians(d))
    m = brenier_map(a, b)
    pushed = a.pushforward(m.matrix, m.offset)
    np.testing.assert_allclose(pushed.mean, b.mean, atol=1e-9 * (1 + np.abs(b.mean).max()))
    np.testing.assert_allclose(pushed.cov, b.cov, atol=1e-8 * (1 + np.abs(b.cov).max()))
    # Γ is symmetric positive semidefinite (the gradient of a convex quadratic)
    np.testing.assert_allclose(m.matrix, m.matrix.T, atol=1e-12)
    assert np.linalg.eigvalsh(m.matrix).min() > -1e-10
    # its transport cost equals W² (optimality)
    diff = m.matrix - np.eye(d)
    cost = np.trace(diff @ a.cov @ diff.T) + np.sum((b.mean - a.mean) ** 2)
    np.testing.assert_allclose(cost, bures_squared(a, b), rtol=1e-7, atol=1e-8)
