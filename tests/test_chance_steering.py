"""Covariance steering with chance constraints, against an independent reference: the lossless
convex relaxation in (Σ_k, U_k = K_kΣ_k, Y_k ⪰ U_kΣ_k⁻¹U_kᵀ) by cvxpy and Clarabel, with the
concave √(aᵀΣa) linearised at the last iterate and iterated (each step is a convex inner
approximation, so every iterate is feasible). The returned policy is checked by Monte Carlo
(10⁵ closed-loop trajectories): violation frequencies, terminal mean and covariance."""

from __future__ import annotations

import numpy as np
import pytest

from ocp.control.covariance_steering import ChanceConstraint, CovarianceSteeringProblem, StochasticSystem, steer
from ocp.control.covariance_steering.chance import margins
from ocp.errors import DomainError
from tests.references import chance_steering_sdp

DT, N = 0.2, 20


def double_integrator(chance=(), terminal="exact") -> CovarianceSteeringProblem:
    """A planar double integrator (position, velocity), steered from the origin to (1, 0) at rest."""
    eye = np.eye(2)
    A = np.block([[eye, DT * eye], [np.zeros((2, 2)), eye]])
    B = np.vstack([0.5 * DT**2 * eye, DT * eye])
    D = 0.01 * np.eye(4)
    return CovarianceSteeringProblem(
        (StochasticSystem(A, B, D),) * N,
        np.zeros(4),
        0.01 * np.eye(4),
        np.array([1.0, 0.0, 0.0, 0.0]),
        0.02 * np.eye(4),
        terminal,
        chance_constraints=tuple(chance),
    )


#: y ≥ 0.15 over steps 8–12 with 95 %: the straight path (y = 0) must detour
DETOUR = ChanceConstraint("state", np.array([0.0, -1.0, 0.0, 0.0]), -0.15, 0.05, tuple(range(8, 13)))
#: the x-acceleration below 0.33 at every step with 95 % (the unconstrained policy starts at 0.357 ± 0.029)
THROTTLE = ChanceConstraint("input", np.array([1.0, 0.0]), 0.33, 0.05, tuple(range(N)))


def reference(problem: CovarianceSteeringProblem, free) -> float:
    """The chance-constrained optimum's cost by the iterated convex relaxation, started at the
    spreads of ``free``, the unconstrained optimum."""
    return chance_steering_sdp(problem, free)[0]


def monte_carlo(problem: CovarianceSteeringProblem, result, count: int = 100_000, seed: int = 7):
    """States (N+1, count, n) and inputs (N, count, m) of the returned policy in closed loop."""
    rng = np.random.default_rng(seed)
    x = rng.multivariate_normal(problem.initial_mean, problem.initial_cov, size=count)
    xs, us = [x], []
    for k, s in enumerate(problem.systems):
        u = (x - result.means[k]) @ result.gains[k].T + result.feedforward[k]
        x = x @ s.A.T + u @ s.B.T + rng.standard_normal((count, s.D.shape[1])) @ s.D.T
        xs.append(x)
        us.append(u)
    return np.stack(xs), np.stack(us)


@pytest.mark.parametrize("constraint", [DETOUR, THROTTLE], ids=["state", "input"])
def test_chance_constrained_policy_meets_its_risks_and_the_reference_cost(constraint):
    problem = double_integrator([constraint])
    result = steer(problem)
    free = steer(double_integrator())
    assert result.converged, result.status
    # the constraint matters: the unconstrained policy violates it
    assert margins((constraint,), free.means, free.covariances, free.feedforward, free.gains)[0].min() < -0.01
    (margin,) = result.chance_margins
    assert margin.min() >= 0 and margin.min() <= 1e-4  # met, and active somewhere (held 3e-5 inside)
    # Monte Carlo of the returned policy
    xs, us = monte_carlo(problem, result)
    values = xs if constraint.on == "state" else us
    for k in constraint.steps:
        violated = float(np.mean(values[k] @ constraint.a > constraint.b))
        assert violated <= constraint.risk + 0.005, (k, violated)
    np.testing.assert_allclose(xs[N].mean(axis=0), problem.target_mean, atol=5 * np.sqrt(0.02 / 1e5) * 2)
    np.testing.assert_allclose(np.cov(xs[N].T), problem.target_cov, atol=6 * 0.02 * np.sqrt(2 / 1e5))
    np.testing.assert_allclose(result.covariances[N], problem.target_cov, atol=1e-8)
    np.testing.assert_allclose(result.means[N], problem.target_mean, atol=1e-8)
    # the cost: within 1 % of the independent reference, never below the unconstrained optimum
    ref = reference(problem, free)
    assert result.cost >= free.cost - 1e-9 * free.cost
    assert abs(result.cost - ref) <= 0.01 * ref, (result.cost, ref)
    assert result.cost > free.cost * (1 + 1e-6)  # the constraint costs something
    assert not result.covariance.certified and result.covariance.duality_gap > 0


def test_the_answer_does_not_turn_on_the_last_digits_of_the_request():
    """The API's chance example (a double integrator, y ≤ 1.3 at every step): an initial
    covariance changed in its 13th digit once sent IPOPT to another local optimum (cost 139.781
    against 139.605, gains 0.13 % apart) — a mirror image of a Cholesky factor (L and L·diag(±1)
    are the same Σ) on its path; the factors' diagonals are now bounded below by 0."""
    A, B, D = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]]), 0.01 * np.eye(2)
    y_cap = ChanceConstraint("state", np.array([0.0, 1.0]), 1.3, 0.05, tuple(range(11)))
    answers = []
    for change in (0.0, 1e-13, -1e-13, 1e-12, -1e-12):
        start = np.diag([0.01 * (1 + change), 0.01])
        problem = CovarianceSteeringProblem(
            (StochasticSystem(A, B, D),) * 10,
            np.zeros(2),
            start,
            np.array([1.0, 0.0]),
            0.02 * np.eye(2),
            "exact",
            chance_constraints=(y_cap,),
        )
        answers.append(steer(problem))
    for r in answers[1:]:
        np.testing.assert_allclose(r.cost, answers[0].cost, rtol=1e-9)
        np.testing.assert_allclose(r.gains, answers[0].gains, rtol=1e-7, atol=1e-9)


def test_constraints_the_unconstrained_optimum_meets_leave_it_certified():
    loose = ChanceConstraint("state", np.array([0.0, -1.0, 0.0, 0.0]), 0.5, 0.05, tuple(range(1, N + 1)))
    result, free = steer(double_integrator([loose])), steer(double_integrator())
    assert result.converged and result.covariance.certified
    np.testing.assert_allclose(result.cost, free.cost, rtol=1e-12)
    assert result.chance_margins[0].min() > 0.2  # far inside: b − q√(aᵀΣa) with |μ_y| = 0


def test_a_constraint_the_initial_density_violates_or_the_noise_forbids_is_refused():
    at_start = ChanceConstraint("state", np.array([1.0, 0.0, 0.0, 0.0]), -0.1, 0.05, (0, 5))
    with pytest.raises(DomainError, match=r"chance_constraints\[0\].*step 0.*initial density violates it by"):
        steer(double_integrator([at_start]))
    # the spread of y cannot fall below the noise of one step (0.01): |y| ≤ 0.005 with
    # 1 − 10⁻⁶ on both sides needs Φ⁻¹(1 − 10⁻⁶)·√(aᵀΣa) ≈ 4.75·√(aᵀΣa) ≤ 0.005 − |μ_y|
    up = ChanceConstraint("state", np.array([0.0, 1.0, 0.0, 0.0]), 0.005, 1e-6, (10,))
    down = ChanceConstraint("state", np.array([0.0, -1.0, 0.0, 0.0]), 0.005, 1e-6, (10,))
    with pytest.raises(DomainError, match=r"chance_constraints\[[01]\] at step 10"):
        steer(double_integrator([up, down]))


def request_body(chance: list[dict], **extra) -> dict:
    p = double_integrator()
    s = p.systems[0]
    return {
        "system": {"A": s.A.tolist(), "B": s.B.tolist(), "D": s.D.tolist()},
        "steps": N,
        "initial": {"kind": "gaussian", "mean": p.initial_mean.tolist(), "cov": p.initial_cov.tolist()},
        "target": {"kind": "gaussian", "mean": p.target_mean.tolist(), "cov": p.target_cov.tolist()},
        "chance_constraints": chance,
        **extra,
    }


def test_the_endpoint_returns_the_margins_and_refuses_what_cannot_hold(client):
    detour = {"on": "state", "a": [0.0, -1.0, 0.0, 0.0], "b": -0.15, "risk": 0.05, "steps": list(range(8, 13))}
    r = client.post("/v1/control/covariance-steering", json=request_body([detour]))
    assert r.status_code == 200, r.text
    body = r.json()
    (margins_,) = body["chance_margins"]
    assert margins_["steps"] == list(range(8, 13)) and 0 <= min(margins_["margins"]) <= 1e-4
    direct = steer(double_integrator([DETOUR]))
    np.testing.assert_allclose(body["cost"], direct.cost, rtol=1e-9)
    assert body["converged"] and body["solver"]["certified"] is False and body["solver"]["duality_gap"] > 0
    # without chance constraints the response has no margins at all
    plain = client.post("/v1/control/covariance-steering", json=request_body([]))
    assert plain.status_code == 200 and "chance_margins" not in plain.json()
    bad = [
        ({**detour, "a": [0.0, 1.0]}, ("chance_constraints", 0, "a"), "length 4"),
        ({**detour, "on": "input"}, ("chance_constraints", 0, "a"), "length 2"),
        ({**detour, "risk": 0.5}, ("chance_constraints", 0, "risk"), "less than 0.5"),
        ({**detour, "risk": 0.0}, ("chance_constraints", 0, "risk"), "greater than 0"),
        ({**detour, "steps": [21]}, ("chance_constraints", 0, "steps"), "past the last state step 20"),
        ({**detour, "a": [0.0, 0.0, 0.0, 0.0]}, ("chance_constraints", 0, "a"), "zero"),
    ]
    for constraint, loc, words in bad:
        r = client.post("/v1/control/covariance-steering", json=request_body([constraint]))
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
        assert any(tuple(e["loc"][1 : 1 + len(loc)]) == loc and words in e["msg"] for e in r.json()["errors"]), r.json()
    r = client.post("/v1/control/covariance-steering", json=request_body([detour], method="dual"))
    assert r.status_code == 422 and "method dual does not apply" in r.text
    at_start = {"on": "state", "a": [1.0, 0.0, 0.0, 0.0], "b": -0.1, "risk": 0.05, "steps": [0, 5]}
    r = client.post("/v1/control/covariance-steering", json=request_body([at_start]))
    assert r.status_code == 422 and "initial density violates it by" in r.json()["detail"]
