"""The entropic map (ocp.transport.entropic) against references it did not produce: POT's Sinkhorn,
scipy's log-sum-exp, the closed form of the entropic map between Gaussians, a known Brenier map ∇φ,
and the invariants of a gradient of a convex function."""

from __future__ import annotations

import numpy as np
import ot
import pytest
from scipy.linalg import sqrtm
from scipy.special import logsumexp

from ocp.errors import DomainError
from ocp.transport.discrete import Empirical
from ocp.transport.entropic import _lse, choose_epsilon, entropic_map, median_cost, sinkhorn
from ocp.transport.gaussian import brenier_matrix
from tests.factories import rng


def _pair(n: int, m: int, d: int, seed: int = 0, weighted: bool = False):
    r = rng(seed)
    x, y = r.normal(size=(n, d)), 1.3 * r.normal(size=(m, d)) + 0.7
    a = r.uniform(0.2, 1.0, n) if weighted else None
    b = r.uniform(0.2, 1.0, m) if weighted else None
    return Empirical.from_masses(x, a), Empirical.from_masses(y, b)


def test_the_blocked_log_sum_exp_is_scipys():
    r = rng(1)
    x, y, h = r.normal(size=(37, 4)), r.normal(size=(53, 4)), r.normal(size=53)
    exact = logsumexp(x @ y.T / 0.3 + h[None, :], axis=1)
    np.testing.assert_allclose(_lse(x, y, h, 0.3, block=8), exact, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("d, weighted", [(2, False), (5, True)])
def test_potentials_are_pots_sinkhorn_up_to_a_constant(d, weighted):
    source, target = _pair(60, 45, d, seed=d, weighted=weighted)
    eps = 0.2 * median_cost(source.points, target.points)
    ours = sinkhorn(source, target, eps, tolerance=1e-12, max_iterations=100_000)
    assert ours.converged
    cost = ot.dist(source.points, target.points) / 2  # ½|x − y|²
    _, log = ot.sinkhorn(
        source.weights, target.weights, cost, eps, method="sinkhorn_log", log=True, stopThr=1e-14, numItermax=10**6
    )
    # POT's plan is exp(log_u ⊕ log_v − C/ε); ours a ⊗ b · exp((f ⊕ g − C)/ε)
    f = eps * (log["log_u"] - np.log(source.weights))
    g = eps * (log["log_v"] - np.log(target.weights))
    shift = np.mean(ours.f - f)
    np.testing.assert_allclose(ours.f, f + shift, atol=1e-6)
    np.testing.assert_allclose(ours.g, g - shift, atol=1e-6)


def test_the_plans_marginals_meet_the_tolerance():
    source, target = _pair(300, 200, 3, seed=3, weighted=True)
    eps = 0.01 * median_cost(source.points, target.points)  # small: ε-scaling and over-relaxation at work
    s = sinkhorn(source, target, eps, tolerance=1e-6)
    assert s.converged and s.stages > 1
    cost = ot.dist(source.points, target.points) / 2
    plan = np.exp((s.f[:, None] + s.g[None, :] - cost) / eps) * np.outer(source.weights, target.weights)
    assert np.abs(plan.sum(1) - source.weights).sum() < 1e-6
    assert np.abs(plan.sum(0) - target.weights).sum() < 1e-6


def _gaussian_entropic_slope(A: np.ndarray, B: np.ndarray, eps: float) -> np.ndarray:
    """The slope of the entropic map between centred N(·, A) and N(·, B) (Janati et al. 2020)."""
    half = np.real(sqrtm(A))
    C = 0.5 * half @ np.real(sqrtm(4 * half @ B @ half + eps**2 * np.eye(len(A)))) @ np.linalg.inv(half)
    return (C - eps / 2 * np.eye(len(A))).T @ np.linalg.inv(A)


def test_the_debiased_gaussian_map_is_the_closed_form_and_nearer_the_bures_map():
    """Debiased, T_μν − T_μμ + I: between Gaussians every term is affine in closed form; its slope
    is nearer the Bures slope than the plain map's (its bias is of higher order in ε)."""
    A, B = np.array([[1.0, 0.3], [0.3, 0.6]]), np.array([[2.0, -0.4], [-0.4, 0.8]])
    m0, m1, eps = np.zeros(2), np.array([1.0, -0.5]), 1.0
    slope = _gaussian_entropic_slope(A, B, eps) - _gaussian_entropic_slope(A, A, eps) + np.eye(2)
    bures = brenier_matrix(A, B)
    assert np.linalg.norm(slope - bures) < 0.5 * np.linalg.norm(_gaussian_entropic_slope(A, B, eps) - bures)
    r = rng(10)
    x, y = r.multivariate_normal(m0, A, 6000), r.multivariate_normal(m1, B, 6000)  # two estimates: more points
    result = entropic_map(Empirical.from_masses(x), Empirical.from_masses(y), eps, tolerance=1e-5, debias=True)
    assert result.centre is not None and result.map.centre is not None
    test = r.multivariate_normal(m0, A, 1000)
    error = result.map.evaluate(test) - (m1 + (test - m0) @ slope.T)
    assert float(np.sqrt(np.mean(np.sum(error**2, axis=1)))) < 0.08


def test_the_gaussian_entropic_map_is_the_closed_form():
    """Between N(m0, A) and N(m1, B), cost ½|x − y|² and regularisation ε, the entropic plan is
    Gaussian with cross-covariance C = ½ A^½ (4 A^½ B A^½ + ε² I)^½ A^-½ − ε/2 I (Janati, Muzellec,
    Peyré & Cuturi, NeurIPS 2020, with their 2σ² = 2ε), so T_ε(x) = m1 + Cᵀ A⁻¹ (x − m0); at fixed ε
    the estimator from n samples converges at n^-½."""
    A, B = np.array([[1.0, 0.3], [0.3, 0.6]]), np.array([[2.0, -0.4], [-0.4, 0.8]])
    m0, m1, eps = np.zeros(2), np.array([1.0, -0.5]), 0.5
    r = rng(0)
    x, y = r.multivariate_normal(m0, A, 4000), r.multivariate_normal(m1, B, 4000)
    s = sinkhorn(Empirical.from_masses(x), Empirical.from_masses(y), eps, tolerance=1e-8)
    half = np.real(sqrtm(A))
    C = 0.5 * half @ np.real(sqrtm(4 * half @ B @ half + eps**2 * np.eye(2))) @ np.linalg.inv(half) - eps / 2 * np.eye(
        2
    )
    slope = C.T @ np.linalg.inv(A)
    test = r.multivariate_normal(m0, A, 1000)
    mapped = s.map.evaluate(test)
    rms = lambda u: float(np.sqrt(np.mean(np.sum(u**2, axis=1))))  # noqa: E731
    assert rms(mapped - (m1 + (test - m0) @ slope.T)) < 0.08
    # and it is not the unregularised (Bures) map, which this ε is far from
    assert rms(mapped - (m1 + (test - m0) @ brenier_matrix(A, B).T)) > 0.2


def test_as_epsilon_falls_the_map_tends_to_the_bures_map():
    A, B = np.array([[1.0, 0.3], [0.3, 0.6]]), np.array([[2.0, -0.4], [-0.4, 0.8]])
    r = rng(4)
    x, y = r.multivariate_normal(np.zeros(2), A, 3000), r.multivariate_normal(np.ones(2), B, 3000)
    test = r.multivariate_normal(np.zeros(2), A / 4, 500)  # the bulk, where n samples resolve the map
    bures = 1.0 + test @ brenier_matrix(A, B).T
    errors = []
    for eps in (1.0, 0.1, 0.03):
        s = sinkhorn(Empirical.from_masses(x), Empirical.from_masses(y), eps)
        errors.append(float(np.sqrt(np.mean(np.sum((s.map.evaluate(test) - bures) ** 2, axis=1)))))
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.1, errors


@pytest.mark.parametrize("debias", [False, True])
def test_the_map_is_the_gradient_of_its_potential(debias):
    """T = ∇ψ and its Jacobian by finite differences; the plain map's ψ is convex (∇T ⪰ 0, T monotone)."""
    source, target = _pair(200, 150, 3, seed=5)
    m = entropic_map(source, target, 0.05 * median_cost(source.points, target.points), debias=debias).map
    r = rng(6)
    x = r.normal(size=(50, 3))
    value, jacobian = m.evaluate_with_jacobian(x)
    np.testing.assert_allclose(value, m.evaluate(x), rtol=1e-10, atol=1e-12)
    h = 1e-5
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        grad = (m.potential_at(x + e) - m.potential_at(x - e)) / (2 * h)
        np.testing.assert_allclose(grad, value[:, k], rtol=1e-6, atol=1e-6)  # T = ∇ψ
        column = (m.evaluate(x + e) - m.evaluate(x - e)) / (2 * h)
        np.testing.assert_allclose(column, jacobian[:, :, k], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jacobian, np.transpose(jacobian, (0, 2, 1)), atol=1e-12)
    if debias:
        return
    assert np.linalg.eigvalsh(jacobian).min() > -1e-10  # ∇T ⪰ 0: monotone
    z = r.normal(size=(50, 3)) * 3  # far from the samples too
    assert np.all(np.einsum("ij,ij->i", m.evaluate(x) - m.evaluate(z), x - z) >= -1e-12)


def test_auto_epsilon_recovers_a_known_brenier_map_better_than_fixed_extremes():
    """A Gaussian-mixture source pushed by T = ∇φ, φ(x) = ½xᵀSx + Σ_k α_k log cosh(w_kᵀx): the
    auto ε's L2-UVP (Korotin et al. 2021) is near the best of the ladder in hindsight."""
    r = rng(7)
    d, n = 2, 1000

    def draw(k):
        centres = np.array([[-1.5, 0.0], [1.5, 0.5]])
        return centres[r.integers(0, 2, k)] + r.normal(size=(k, d)) * 0.6

    S = np.array([[1.2, 0.2], [0.2, 0.8]])
    W = np.array([[1.0, -0.5], [0.3, 1.0]])

    def T(x):
        return x @ S + np.tanh(x @ W.T) @ W

    x, y, test = draw(n), T(draw(n)), draw(2000)
    choice = choose_epsilon(Empirical.from_masses(x), Empirical.from_masses(y))
    variance = np.sum(np.var(T(test), axis=0))

    def uvp(eps):
        s = sinkhorn(Empirical.from_masses(x), Empirical.from_masses(y), eps, tolerance=1e-3)
        return 100 * np.mean(np.sum((s.map.evaluate(test) - T(test)) ** 2, axis=1)) / variance

    chosen = uvp(choice.epsilon)
    ladder = [uvp(e) for e in choice.ladder]
    assert chosen <= 1.25 * min(ladder), (chosen, ladder)
    assert chosen < 0.1 * (100 * np.mean(np.sum((test - T(test)) ** 2, axis=1)) / variance)  # far from not moving
    assert len(choice.scores) == len(choice.ladder) and choice.held_out_points == 250


def test_a_solve_stopped_by_its_limits_returns_its_last_potentials():
    source, target = _pair(400, 400, 2, seed=8)
    eps = 1e-3 * median_cost(source.points, target.points)
    s = entropic_map(source, target, eps, max_iterations=5)
    assert not s.solve.converged and s.solve.report.outcome == "max_iterations" and s.solve.report.iterations == 5
    assert np.all(np.isfinite(s.solve.g)) and np.isfinite(s.squared_distance)
    s = entropic_map(source, target, eps, time_limit=1e-6)
    assert s.solve.report.outcome == "time_limit" and s.solve.report.iterations == 1


def test_progress_is_reported_every_iteration_and_can_stop_the_solve():
    source, target = _pair(100, 100, 2, seed=9)
    seen = []

    class Cancelled(BaseException):
        pass

    def cancel_at_third(p):
        seen.append(p)
        if len(seen) == 3:
            raise Cancelled

    with pytest.raises(Cancelled):
        sinkhorn(source, target, 1e-3, progress=cancel_at_third)
    assert [p["iteration"] for p in seen] == [1, 2, 3]


def test_bad_epsilon_and_dimensions_are_domain_errors():
    source, target = _pair(20, 20, 2)
    for eps in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(DomainError, match="epsilon"):
            sinkhorn(source, target, eps)
    with pytest.raises(DomainError, match="dimensional"):
        entropic_map(source, _pair(20, 20, 3)[1], 0.1)
    with pytest.raises(DomainError, match="at least 16 points"):
        choose_epsilon(*_pair(10, 10, 2))
