"""Covariance steering against the SDP relaxation, the exact KKT of the mean QP, the paper's
one-step closed form, exact propagation and a Monte-Carlo of the returned policy."""

from __future__ import annotations

import numpy as np
import ot.gaussian as potg
import pytest

from ocp.control.covariance_steering import (
    CERTIFICATE_TOLERANCE,
    CovarianceSteeringProblem,
    StochasticSystem,
    mean_qp,
    solve_covariance,
    solve_mean,
)
from ocp.control.covariance_steering.passes import Pass
from tests.cases import random_stable, spring_chain
from tests.factories import gaussian_json, rng, spd
from tests.references import covariance_sdp


def chain_problem(masses, N, terminal, target_cov=None, seed=0, noise=0.05):
    A, B = spring_chain(masses)
    n = A.shape[0]
    r = rng(seed)
    S0 = spd(r, n, floor=1.0)
    Sf = 0.5 * np.eye(n) if target_cov is None else target_cov
    systems = tuple(StochasticSystem(A, B, noise * np.eye(n)) for _ in range(N))
    return CovarianceSteeringProblem(systems, r.normal(size=n), S0, np.zeros(n), Sf, terminal)


def assert_matches_sdp(problem, method="ipopt"):
    """Cost within 1e-6 relative; the covariances Σ_k and U_k = K_kΣ_k within 1e-4 of their scale
    of the relaxation's variables (measured: within 2.4e-5); and the solution certified by its
    own duality gap (an independent Riccati pass).

    The gains K = UΣ⁻¹ are not compared with the reference's: they carry Clarabel's error (its Σ_f
    missed by up to 5e-6 at its 1e-10 tolerance) times cond(Σ_k), up to 10⁵ on random systems —
    3.5e-3 on gains of 10 (seed 2, on an AMD EPYC; 3e-5 on an Intel Xeon) where Σ_k and U_k are
    within 1.5e-7 of their scale. Σ_k and U_k determine ours exactly (K = UΣ⁻¹), and ours reach
    Σ_f to 1e-11; the gains are compared across our two solvers instead (below)."""
    sdp = covariance_sdp(problem)
    assert sdp.status == "optimal", sdp.status
    sol = solve_covariance(problem, method=method)
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.cost, sdp.cost, rtol=1e-6)
    covariances = [problem.initial_cov]
    for s, K in zip(problem.systems, sol.gains, strict=True):
        M = s.A + s.B @ K
        covariances.append(M @ covariances[-1] @ M.T + s.D @ s.D.T)
    covariances = np.stack(covariances)
    cross = np.einsum("kij,kjl->kil", sol.gains, covariances[:-1])
    np.testing.assert_allclose(covariances, sdp.covariances, rtol=0, atol=1e-4 * np.abs(sdp.covariances).max())
    np.testing.assert_allclose(cross, sdp.cross, rtol=0, atol=1e-4 * max(1.0, np.abs(sdp.cross).max()))
    assert sol.certified and abs(sol.duality_gap) <= CERTIFICATE_TOLERANCE
    return sol


FAST = [(1, 10), (1, 20), (1, 40), (2, 10), (2, 20)]
SLOW = [(2, 40), (4, 10), (4, 20), (4, 40)]  # n = 2·masses: 2, 4, 8


@pytest.mark.parametrize("method", ["ipopt", "dual"])
@pytest.mark.parametrize("terminal", ["exact", "bounded"])
@pytest.mark.parametrize("masses,N", FAST + [pytest.param(*c, marks=pytest.mark.slow) for c in SLOW])
def test_spring_chains_match_the_sdp_relaxation(masses, N, terminal, method):
    sol = assert_matches_sdp(chain_problem(masses, N, terminal, seed=masses * 100 + N), method)
    Sf = 0.5 * np.eye(2 * masses)
    if terminal == "exact":
        np.testing.assert_allclose(sol.covariances[-1], Sf, atol=1e-8)
    else:
        assert np.linalg.eigvalsh(Sf - sol.covariances[-1]).min() > -1e-9


@pytest.mark.parametrize("method", ["ipopt", "dual"])
def test_bounded_target_active_in_some_directions_only_matches_the_sdp(method):
    problem = chain_problem(2, 20, "bounded", target_cov=np.diag([0.3, 0.4, 30.0, 50.0]), seed=3)
    sol = assert_matches_sdp(problem, method)
    gap = np.linalg.eigvalsh(problem.target_cov - sol.covariances[-1])
    assert gap.min() > -1e-9 and gap.max() > 1.0  # PSD, and inactive in some direction
    assert sol.passes == 2  # the exact terminal first (its multiplier is not PSD), then the bounded form


def test_the_default_method_answers_n16_n128_by_the_dual_and_certified():
    """``auto``: the dual, whose answer certifies here, so IPOPT (minutes of build at this size)
    never runs; the answer is the dual method's own."""
    problem = chain_problem(8, 128, "exact", seed=8 * 100 + 128)
    default = solve_covariance(problem)
    dual = solve_covariance(problem, method="dual")
    assert default.certified and default.solver == "dual_newton" and default.build_seconds == 0
    np.testing.assert_allclose(default.cost, dual.cost, rtol=1e-12)


def test_the_default_method_falls_back_to_ipopt_when_the_dual_does_not_certify(monkeypatch):
    import ocp.control.covariance_steering.solve as solve_module

    problem = chain_problem(1, 10, "exact", seed=1)

    def stalled(p, terminal="exact"):  # a dual pass that gives up at once: gains 0, multiplier 0
        n, m = p.n, p.systems[0].B.shape[1]
        return Pass(np.zeros((p.steps, m, n)), np.zeros((n, n)), "Dual_Newton_Stalled", False, 1, 0.0)

    monkeypatch.setattr(solve_module, "dual_pass", stalled)
    sol = solve_covariance(problem)
    reference = solve_covariance(problem, method="ipopt")
    assert sol.certified and sol.solver == "ipopt" and sol.passes == reference.passes + 1
    np.testing.assert_allclose(sol.cost, reference.cost, rtol=1e-9)


@pytest.mark.parametrize("terminal", ["exact", "bounded"])
def test_a_solve_stopped_early_is_not_certified(terminal):
    """IPOPT stopped by its wall-time limit returns a point that misses Σ_f; without feedback
    it costs nothing and its multiplier is 0, so its "gap" is 0 — weak duality bounds feasible
    costs only, and such a point must not be reported as a certified optimum."""
    problem = chain_problem(1, 10, terminal, seed=5)
    sol = solve_covariance(problem, time_limit=1e-9, method="ipopt")
    assert not sol.success, sol.status
    assert np.abs(sol.covariances[-1] - problem.target_cov).max() > 1e-3
    assert not sol.certified
    assert sol.status == "Maximum_WallTime_Exceeded"


def test_a_build_is_reported_as_such_when_the_cache_is_full():
    """``cached`` must not be read off the cache's size, which stops growing once full."""
    from ocp.control.covariance_steering import transcription as cs

    cs.build.cache_clear()
    for N in range(2, 2 + cs.build.cache_info().maxsize):
        cs.build(2, 1, 2, N, "exact", False)
    sol = solve_covariance(chain_problem(1, 1, "exact", seed=4))  # N = 1: not among them
    assert not sol.cached and sol.build_seconds > 0


def test_the_time_limit_is_a_per_call_value_not_part_of_the_built_solver():
    """IPOPT's options are fixed at build time: were the limit one of them, every distinct
    limit (a job's own) would build the NLP again."""
    problem = chain_problem(1, 9, "exact", seed=3)
    first = solve_covariance(problem, time_limit=30.0, method="ipopt")
    assert first.success and first.certified
    for limit in (31.0, 1e-9, 45.5):
        again = solve_covariance(problem, time_limit=limit, method="ipopt")
        assert again.cached and again.build_seconds == 0
        assert again.success == (limit > 1)  # the tiny limit still stops the solve
    np.testing.assert_allclose(again.gains, first.gains, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("method", ["ipopt", "dual"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_stable_systems_match_the_sdp(seed, method):
    assert_matches_sdp(random_problem(seed), method)


def random_problem(seed: int) -> CovarianceSteeringProblem:
    r = rng(seed)
    n, m, N = 3, 2, 12
    A, B = random_stable(r, n, m)
    D = 0.1 * r.normal(size=(n, 2))
    Sf = spd(r, n, floor=0.5)
    systems = tuple(StochasticSystem(A, B, D) for _ in range(N))
    return CovarianceSteeringProblem(
        systems,
        r.normal(size=n),
        spd(r, n, floor=0.5),
        r.normal(size=n),
        Sf,
        "exact",
        control_weight=spd(r, m, floor=0.5),
        state_weight=0.1 * spd(r, n),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ipopt_and_the_dual_give_the_same_gains(seed):
    """Two independent solvers of the same convex problem (IPOPT on the NLP in Cholesky factors,
    the dual's Riccati passes), each certified: one optimal policy, to 1e-9 of the gains' scale
    (measured: 5e-12)."""
    problem = random_problem(seed)
    a, b = solve_covariance(problem, method="ipopt"), solve_covariance(problem, method="dual")
    assert a.certified and b.certified
    np.testing.assert_allclose(a.gains, b.gains, rtol=0, atol=1e-9 * max(1.0, float(np.abs(b.gains).max())))


@pytest.mark.parametrize("method", ["ipopt", "dual"])
def test_time_varying_systems_match_the_sdp(method):
    r = rng(9)
    n, m, N = 3, 1, 15
    systems = tuple(StochasticSystem(*random_stable(r, n, m, radius=1.05), 0.05 * np.eye(n)) for _ in range(N))
    problem = CovarianceSteeringProblem(systems, np.zeros(n), np.eye(n), np.ones(n), 0.3 * np.eye(n), "exact")
    assert_matches_sdp(problem, method)


def test_mean_qp_matches_the_exact_kkt_solution():
    r = rng(4)
    n, m, N = 4, 2, 15
    systems = tuple(StochasticSystem(*random_stable(r, n, m, radius=1.1), np.zeros((n, 1))) for _ in range(N))
    problem = CovarianceSteeringProblem(
        systems,
        r.normal(size=n),
        np.eye(n),
        r.normal(size=n),
        np.eye(n),
        "exact",
        control_weight=spd(r, m),
        state_weight=spd(r, n),
    )
    P, E, e = mean_qp(problem)
    P, E = P.toarray(), E.toarray()
    kkt = np.block([[2 * P, E.T], [E, np.zeros((E.shape[0], E.shape[0]))]])
    z = np.linalg.solve(kkt, np.concatenate([np.zeros(P.shape[0]), e]))[: P.shape[0]]
    sol = solve_mean(problem)
    assert sol.status == "solved"
    blocks = z.reshape(N, m + n)
    np.testing.assert_allclose(sol.feedforward, blocks[:, :m], atol=1e-8)
    np.testing.assert_allclose(sol.means[1:], blocks[:, m:], atol=1e-8)
    np.testing.assert_allclose(sol.means[-1], problem.target_mean, atol=1e-9)
    mu0, Q = problem.initial_mean, problem.state_weight
    np.testing.assert_allclose(sol.cost, z @ P @ z + mu0 @ Q @ mu0, rtol=1e-9)  # k = 0 term is constant


def steer_http(client, body):
    r = client.post("/v1/control/covariance-steering", json=body)
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.parametrize("method", ["ipopt", "dual"])
def test_http_policy_propagates_exactly_and_survives_monte_carlo(client, method):
    A, B = spring_chain(2)
    n, N = 4, 20
    D = 0.05 * np.eye(n)
    r = rng(21)
    mu0, S0, muf, Sf = r.normal(size=n), spd(r, n, floor=1.0), np.zeros(n), 0.3 * np.eye(n)
    out = steer_http(
        client,
        {
            "system": {"A": A.tolist(), "B": B.tolist(), "D": D.tolist()},
            "steps": N,
            "initial": gaussian_json(mu0, S0, kind=False),
            "target": gaussian_json(muf, Sf, kind=False),
            "terminal": "exact",
            "method": method,
        },
    )
    assert out["converged"] and out["status"] == "solved"
    assert out["solver"]["certified"] and abs(out["solver"]["duality_gap"]) < 1e-9
    K, v = np.asarray(out["gains"]), np.asarray(out["feedforward"])
    # exact propagation with the returned gains, recomputed here
    S, mu = S0, mu0
    for k in range(N):
        M = A + B @ K[k]
        S, mu = M @ S @ M.T + D @ D.T, A @ mu + B @ v[k]
    np.testing.assert_allclose(S, Sf, atol=1e-8)
    np.testing.assert_allclose(mu, muf, atol=1e-8)
    np.testing.assert_allclose(out["covariances"][-1], Sf, atol=1e-8)
    # the reported cost is the expected control effort Σ E[uᵀu] of the policy
    covs, means = np.asarray(out["covariances"]), np.asarray(out["means"])
    effort = sum(np.trace(K[k] @ covs[k] @ K[k].T) + v[k] @ v[k] for k in range(N))
    np.testing.assert_allclose(out["cost"], effort, rtol=1e-9)
    # Monte-Carlo of the closed loop with noise: 20 000 samples land on N(μf, Σf)
    samples = 20_000
    x = r.multivariate_normal(mu0, S0, size=samples)
    energy = np.zeros(samples)
    for k in range(N):
        u = (x - means[k]) @ K[k].T + v[k]
        energy += (u**2).sum(1)
        x = x @ A.T + u @ B.T + r.normal(size=(samples, n)) @ D.T
    se_mean = np.sqrt(np.diag(Sf) / samples)
    np.testing.assert_array_less(np.abs(x.mean(0) - muf), 5 * se_mean)
    se_cov = np.sqrt((np.outer(np.diag(Sf), np.diag(Sf)) + Sf**2) / samples)
    np.testing.assert_array_less(np.abs(np.cov(x.T) - Sf), 5 * se_cov)
    assert abs(energy.mean() - out["cost"]) < 5 * energy.std() / np.sqrt(samples)


def test_bounded_terminal_over_http_stays_below_the_bound(client):
    out = steer_http(
        client,
        {
            "system": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.005], [0.1]], "D": [[0.02, 0.0], [0.0, 0.02]]},
            "steps": 15,
            "initial": {"mean": [1.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
            "target": {"mean": [0.0, 0.0], "cov": [[0.2, 0.0], [0.0, 5.0]]},
            "terminal": "bounded",
        },
    )
    SN = np.asarray(out["covariances"][-1])
    assert np.linalg.eigvalsh(np.diag([0.2, 5.0]) - SN).min() > -1e-9
    np.testing.assert_allclose(out["means"][-1], [0.0, 0.0], atol=1e-9)


def test_one_step_with_r_equal_btb_is_the_papers_closed_form(client):
    """N = 1, A = I, square full-rank B, R = BᵀB, no noise: E[uᵀRu] = E‖x₁ − x₀‖², so the
    closed loop must be the Brenier map Γ of /v1/control/density-feedback."""
    r = rng(31)
    n = 3
    B = r.normal(size=(n, n)) + 2 * np.eye(n)
    mu0, S0, mu1, S1 = r.normal(size=n), spd(r, n), r.normal(size=n), spd(r, n)
    out = steer_http(
        client,
        {
            "system": {"A": np.eye(n).tolist(), "B": B.tolist()},
            "steps": 1,
            "initial": gaussian_json(mu0, S0, kind=False),
            "target": gaussian_json(mu1, S1, kind=False),
            "control_weight": (B.T @ B).tolist(),
        },
    )
    fb = client.post(
        "/v1/control/density-feedback",
        json={
            "systems": [{"A": np.eye(n).tolist(), "B": B.tolist()}],
            "targets": [gaussian_json(mu0, S0, kind=False), gaussian_json(mu1, S1, kind=False)],
        },
    ).json()["horizons"][0]
    K = np.asarray(out["gains"][0])
    np.testing.assert_allclose(np.eye(n) + B @ K, np.asarray(fb["transport_map"]["matrix"]), atol=1e-6)
    gamma, _ = potg.bures_wasserstein_mapping(mu0, mu1, S0, S1)
    np.testing.assert_allclose(np.eye(n) + B @ K, gamma, atol=1e-6)
    # u = K(x − μ0) + v equals the feedback's Kx + κ
    np.testing.assert_allclose(np.asarray(out["feedforward"][0]) - K @ mu0, fb["feedforward"], atol=1e-6)
    np.testing.assert_allclose(out["cost"], potg.bures_wasserstein_distance(mu0, mu1, S0, S1) ** 2, rtol=1e-6)


def test_the_nlp_is_built_once_per_structure(client):
    body = {
        "system": {"A": [[1.0, 0.2], [0.0, 1.0]], "B": [[0.0], [0.2]]},
        "steps": 7,
        "initial": {"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
        "target": {"mean": [1.0, 0.0], "cov": [[0.5, 0.0], [0.0, 0.5]]},
    }
    steer_http(client, body)  # either worker may take it; after a few calls both have it
    for _ in range(3):
        steer_http(client, body)
    body["target"]["mean"] = [2.0, 0.5]  # other data, same structure
    out = [steer_http(client, body)["solver"] for _ in range(2)]
    assert all(s["cached"] and s["build_seconds"] == 0 for s in out)


G2 = {"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}
DI = {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0], [0.1]]}


@pytest.mark.parametrize(
    "change,status,words",
    [
        ({"system": {"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0], [0.0]]}}, 422, ["not controllable", "rank 1"]),
        ({"control_weight": [[0.0]]}, 422, ["positive definite"]),
        ({"control_weight": [[1.0, 0.0], [0.0, 1.0]]}, 422, ["1×1"]),
        ({"state_weight": [[1.0, 0.0], [0.0, -1.0]]}, 422, ["positive semidefinite"]),
        ({"steps": 0}, 422, ["steps"]),
        ({"steps": 100000}, 413, ["max_steering_steps"]),
        ({"system": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0, 1.0]]}}, 422, ["B has 1 rows"]),
        ({"initial": {"mean": [0.0], "cov": [[1.0]]}}, 422, ["initial"]),
        ({"initial": {"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 0.0]]}}, 422, ["positive definite"]),
        (
            {"system": {**DI, "D": [[1.0, 0.0], [0.0, 1.0]]}, "target": {"mean": [0, 0], "cov": [[0.5, 0], [0, 0.5]]}},
            422,
            ["noise of the last step"],
        ),
        ({"systems": [DI, DI]}, 422, ["either system"]),
        ({"terminal": "loose"}, 422, ["terminal"]),
    ],
)
def test_bad_steering_requests_are_refused_with_reasons(client, change, status, words):
    body = {"system": DI, "steps": 5, "initial": G2, "target": G2, **change}
    if "systems" in change:
        body["system"] = DI
    r = client.post("/v1/control/covariance-steering", json=body)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    for w in words:
        assert w in r.text, r.text


def test_the_mean_qp_is_set_up_once_per_structure_and_updated_with_the_data():
    from ocp.control.covariance_steering import mean as mean_module

    mean_module._SOLVERS.clear()
    r = rng(7)
    n, m, N = 3, 1, 12
    answers = []
    for trial in range(3):  # same structure, new data each time, zeros in different places
        A, B = random_stable(r, n, m, radius=1.05)
        if trial == 1:
            A[0, 1] = 0.0
        systems = tuple(StochasticSystem(A, B, np.zeros((n, 1))) for _ in range(N))
        problem = CovarianceSteeringProblem(systems, r.normal(size=n), np.eye(n), r.normal(size=n), np.eye(n))
        sol = solve_mean(problem)
        assert sol.status == "solved" and sol.cached == (trial > 0)
        P, E, e = mean_qp(problem)
        kkt = np.block([[2 * P.toarray(), E.toarray().T], [E.toarray(), np.zeros((E.shape[0], E.shape[0]))]])
        z = np.linalg.solve(kkt, np.concatenate([np.zeros(P.shape[0]), e]))[: P.shape[0]]
        np.testing.assert_allclose(sol.feedforward, z.reshape(N, m + n)[:, :m], atol=1e-8)
        answers.append(sol.feedforward)
    assert len(mean_module._SOLVERS) == 1
    assert not np.allclose(answers[0], answers[1])  # it solved the new data, not the old
