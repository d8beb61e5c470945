"""Problem 1.1 over HTTP: equations, Monte-Carlo of the closed loop, existence and uniqueness."""

from __future__ import annotations

import numpy as np
import ot.gaussian as potg
import pytest
from scipy.linalg import sqrtm
from scipy.stats import ortho_group

from tests.factories import gaussian_json, rng, spd


def feedback(client, systems, targets, objective=None):
    body = {
        "systems": [{"A": np.asarray(A).tolist(), "B": np.asarray(B).tolist()} for A, B in systems],
        "targets": [gaussian_json(m, S, kind=False) for m, S in targets],
    }
    if objective:
        body["objective"] = objective
    r = client.post("/v1/control/density-feedback", json=body)
    assert r.status_code == 200, r.text
    return r.json()["horizons"]


def energy(K, kappa, mu, S):
    u = K @ mu + kappa
    return float(np.trace(K @ S @ K.T) + u @ u)


@pytest.mark.parametrize("d,horizons", [(2, 1), (3, 3), (5, 2)])
def test_full_rank_feedback_solves_the_corrected_equations(client, d, horizons):
    r = rng(10 * d + horizons)
    targets = [(r.normal(size=d), spd(r, d)) for _ in range(horizons + 1)]
    systems = [(r.normal(size=(d, d)), r.normal(size=(d, d)) + 2 * np.eye(d)) for _ in range(horizons)]
    out = feedback(client, systems, targets)
    assert len(out) == horizons
    for j, h in enumerate(out):
        (A, B), (mu, S), (mu1, S1) = systems[j], targets[j], targets[j + 1]
        gamma, _offset = potg.bures_wasserstein_mapping(mu, mu1, S, S1)  # independent Γ, μ1 − Γμ
        K, kappa = np.asarray(h["gain"]), np.asarray(h["feedforward"])
        assert h["exists"] and h["unique"] and h["index"] == j
        np.testing.assert_allclose(A + B @ K, gamma, atol=1e-8)
        np.testing.assert_allclose(B @ kappa, mu1 - gamma @ mu, atol=1e-8)
        np.testing.assert_allclose(h["transport_map"]["matrix"], gamma, atol=1e-8)
        assert h["residual"] < 1e-6
        w2 = potg.bures_wasserstein_distance(mu, mu1, S, S1) ** 2
        np.testing.assert_allclose(h["cost"], w2, rtol=1e-8)  # the closed loop moves states by W² exactly
        np.testing.assert_allclose(h["control_energy"], energy(K, kappa, mu, S), rtol=1e-10)


def test_closed_loop_monte_carlo_lands_on_the_target(client):
    r = rng(42)
    d = 3
    (mu, S), (mu1, S1) = (r.normal(size=d), spd(r, d)), (r.normal(size=d) + 2, spd(r, d))
    A, B = r.normal(size=(d, d)), r.normal(size=(d, d)) + 3 * np.eye(d)
    h = feedback(client, [(A, B)], [(mu, S), (mu1, S1)])[0]
    K, kappa = np.asarray(h["gain"]), np.asarray(h["feedforward"])
    n = 100_000
    x = r.multivariate_normal(mu, S, size=n)
    x_next = x @ A.T + (x @ K.T + kappa) @ B.T
    mean_se = np.sqrt(np.diag(S1) / n)
    np.testing.assert_array_less(np.abs(x_next.mean(0) - mu1), 5 * mean_se)
    cov_se = np.sqrt((np.outer(np.diag(S1), np.diag(S1)) + S1**2) / n)
    np.testing.assert_array_less(np.abs(np.cov(x_next.T) - S1), 5 * cov_se)
    # the realised transport cost E‖x⁺ − x‖² is W² (within sampling error)
    w2 = potg.bures_wasserstein_distance(mu, mu1, S, S1) ** 2
    sq = ((x_next - x) ** 2).sum(1)
    assert abs(sq.mean() - w2) < 5 * sq.std() / np.sqrt(n)


def feasible_rank_deficient(r, d=3, m=1):
    """A target the under-actuated system can reach: pick Γ ≻ 0 and K0, set A = Γ − B K0."""
    B = r.normal(size=(d, m))
    gamma = spd(r, d, floor=0.5)
    K0, k0 = r.normal(size=(m, d)), r.normal(size=m)
    A = gamma - B @ K0
    mu, S = r.normal(size=d), spd(r, d)
    return A, B, (mu, S), (gamma @ mu + B @ k0, gamma @ S @ gamma)


def test_rank_deficient_but_feasible_exists_and_is_not_unique(client):
    r = rng(11)
    A, B2, eta0, eta1 = feasible_rank_deficient(r, d=3, m=1)
    B = np.hstack([B2, 2 * B2])  # rank 1 with m = 2: a free direction (I − B⁺B)R ≠ 0
    h = feedback(client, [(A, B)], [eta0, eta1])[0]
    assert h["exists"] is True and h["unique"] is False
    K, kappa = np.asarray(h["gain"]), np.asarray(h["feedforward"])
    gamma, _ = potg.bures_wasserstein_mapping(eta0[0], eta1[0], eta0[1], eta1[1])
    np.testing.assert_allclose(A + B @ K, gamma, atol=1e-8)
    np.testing.assert_allclose(B @ kappa, eta1[0] - gamma @ eta0[0], atol=1e-8)
    # minimum norm: the returned gain has no component in ker B
    null = np.eye(2) - np.linalg.pinv(B) @ B
    np.testing.assert_allclose(null @ K, 0, atol=1e-10)
    # another solution from the free part also works
    K2 = K + null @ r.normal(size=(2, 3))
    np.testing.assert_allclose(A + B @ K2, gamma, atol=1e-8)


def test_perturbed_target_is_reported_infeasible_with_its_residual(client):
    r = rng(12)
    A, B, eta0, (mu1, S1) = feasible_rank_deficient(r, d=3, m=1)
    S1_bad = S1 + 0.5 * np.eye(3)
    h = feedback(client, [(A, B)], [eta0, (mu1, S1_bad)])[0]
    assert h["exists"] is False
    K, kappa = np.asarray(h["gain"]), np.asarray(h["feedforward"])
    gamma, _offset = potg.bures_wasserstein_mapping(eta0[0], mu1, eta0[1], S1_bad)
    # least squares: K = B⁺(Γ − A)
    np.testing.assert_allclose(K, np.linalg.pinv(B) @ (gamma - A), atol=1e-10)
    # the residual is the W₂ miss of the closed loop, recomputed independently
    M = A + B @ K
    reached = (M @ eta0[0] + B @ kappa, M @ eta0[1] @ M.T)
    miss = potg.bures_wasserstein_distance(reached[0], mu1, reached[1], S1_bad)
    np.testing.assert_allclose(h["residual"], miss, rtol=1e-6)
    assert h["residual"] > 1e-2
    P = np.eye(3) - B @ np.linalg.pinv(B)
    np.testing.assert_allclose(h["gain_residual"], np.linalg.norm(P @ (gamma - A)), rtol=1e-8)


@pytest.mark.parametrize("square_b", [True, False])
def test_control_energy_objective_costs_no_more_control_energy(client, square_b):
    r = rng(13 + square_b)
    d = 3
    (mu, S), (mu1, S1) = (r.normal(size=d), spd(r, d)), (r.normal(size=d), spd(r, d))
    A = r.normal(size=(d, d))
    B = r.normal(size=(d, d)) + 2 * np.eye(d) if square_b else r.normal(size=(d, 5))
    tr = feedback(client, [(A, B)], [(mu, S), (mu1, S1)], "transport")[0]
    ce = feedback(client, [(A, B)], [(mu, S), (mu1, S1)], "control_energy")[0]
    assert ce["exists"] and tr["exists"]
    e_tr = energy(np.asarray(tr["gain"]), np.asarray(tr["feedforward"]), mu, S)
    e_ce = energy(np.asarray(ce["gain"]), np.asarray(ce["feedforward"]), mu, S)
    assert e_ce <= e_tr + 1e-9
    np.testing.assert_allclose(ce["cost"], e_ce, rtol=1e-10)
    # and no more than any other affine map pushing η0 onto η1: G = Σ1½ Q Σ0^-½, Q orthogonal
    K_ce = np.asarray(ce["gain"])
    G = A + B @ K_ce
    np.testing.assert_allclose(G @ S @ G.T, S1, atol=1e-8)  # it is a push-forward
    Bp = np.linalg.pinv(B)
    for Q in ortho_group.rvs(d, size=300, random_state=5):
        Gq = np.real(sqrtm(S1)) @ Q @ np.linalg.inv(np.real(sqrtm(S)))
        Kq = Bp @ (Gq - A)
        kq = Bp @ (mu1 - Gq @ mu)
        assert e_ce <= energy(Kq, kq, mu, S) + 1e-9


def test_control_energy_with_identity_input_is_the_drift_then_transport_map(client):
    """B = I: the map is T_{AΣAᵀ→Σ'}·A (computed here with POT)."""
    r = rng(14)
    d = 2
    (mu, S), (mu1, S1) = (r.normal(size=d), spd(r, d)), (r.normal(size=d), spd(r, d))
    A = r.normal(size=(d, d)) + np.eye(d)
    h = feedback(client, [(A, np.eye(d))], [(mu, S), (mu1, S1)], "control_energy")[0]
    T, _ = potg.bures_wasserstein_mapping(A @ mu, mu1, A @ S @ A.T, S1)
    np.testing.assert_allclose(h["transport_map"]["matrix"], T @ A, atol=1e-9)
    np.testing.assert_allclose(h["transport_map"]["offset"], mu1 - T @ A @ mu, atol=1e-9)


def test_one_system_serves_all_horizons(client):
    r = rng(15)
    d = 2
    targets = [(r.normal(size=d), spd(r, d)) for _ in range(4)]
    A, B = r.normal(size=(d, d)), np.eye(d)
    out = feedback(client, [(A, B)], targets)
    assert [h["index"] for h in out] == [0, 1, 2]
    assert all(h["exists"] for h in out)
