"""Density steering through a linear system (optimal transport over it), against references
written here: the stacked reachability matrix and its least-norm inputs, POT's LP on the cost it
gives, quadrature of the continuous Gramian, covariance steering's own answer, and Monte-Carlo of
the returned policy."""

from __future__ import annotations

import numpy as np
import ot
import pytest
import scipy.integrate
import scipy.linalg

A2 = [[1.0, 0.1], [0.0, 1.0]]
B2 = [[0.005], [0.1]]


def gaussian(mean, cov):
    return {"kind": "gaussian", "mean": list(mean), "cov": np.asarray(cov).tolist()}


def samples(points, weights=None):
    body = {"kind": "samples", "points": np.asarray(points).tolist()}
    if weights is not None:
        body["weights"] = list(weights)
    return body


def stacked(As, Bs, R):
    """Φ and the metric W = (C R⁻¹ Cᵀ)⁻¹ of x_N = Φ x_0 + C u, u = (u_0 … u_{N−1}) stacked: the
    least-energy transfer costs (x_N − Φx_0)ᵀ W (x_N − Φx_0)."""
    d = As[0].shape[0]
    Phi, blocks = np.eye(d), []
    for A, B in zip(As, Bs, strict=True):
        blocks = [A @ b for b in blocks] + [B]
        Phi = A @ Phi
    C = np.hstack(blocks)
    Rinv = np.kron(np.eye(len(As)), np.linalg.inv(R))
    return Phi, np.linalg.inv(C @ Rinv @ C.T), C


def post(client, body, status=200, path="/v1/control/density-steering"):
    r = client.post(path, json=body)
    assert r.status_code == status, r.text
    return r.json()


def test_gaussians_cost_the_bures_formula_and_agree_with_covariance_steering(client):
    rng = np.random.default_rng(3)
    S0 = np.array([[1.0, 0.3], [0.3, 0.5]])
    Sf = np.array([[0.2, -0.05], [-0.05, 0.1]])
    R = np.array([[2.0]])
    body = {
        "system": {"A": A2, "B": B2},
        "steps": 20,
        "initial": gaussian([1.0, 0.5], S0),
        "target": gaussian([0.0, -0.2], Sf),
        "control_weight": R.tolist(),
    }
    out = post(client, body)
    assert out["method"] == "bures" and out["policy"]["kind"] == "affine"
    cs = client.post(
        "/v1/control/covariance-steering",
        json={
            **{k: body[k] for k in ("system", "steps", "control_weight")},
            "initial": body["initial"],
            "target": body["target"],
            "terminal": "exact",
        },
    )
    assert cs.status_code == 200, cs.text
    np.testing.assert_allclose(out["cost"], cs.json()["cost"], rtol=1e-6)

    # the Bures formula between the pushforwards by W^{1/2}Φ and W^{1/2} (W from the stacked matrix)
    A, B = np.array(A2), np.array(B2)
    Phi, W, _ = stacked([A] * 20, [B] * 20, R)
    root = scipy.linalg.sqrtm(W).real
    m0, m1 = root @ Phi @ np.array([1.0, 0.5]), root @ np.array([0.0, -0.2])
    C0, C1 = root @ Phi @ S0 @ Phi.T @ root, root @ Sf @ root
    r1 = scipy.linalg.sqrtm(C1).real
    bures = np.sum((m0 - m1) ** 2) + np.trace(C0 + C1 - 2 * scipy.linalg.sqrtm(r1 @ C0 @ r1).real)
    np.testing.assert_allclose(out["cost"], bures, rtol=1e-8)

    # Monte-Carlo of the returned feedback from fresh draws: the target's moments, the cost
    p = out["policy"]
    K, v, mu = (np.array(p[k]) for k in ("gains", "feedforward", "means"))
    x = rng.multivariate_normal([1.0, 0.5], S0, size=200_000)
    energy = np.zeros(len(x))
    for k in range(20):
        u = (x - mu[k]) @ K[k].T + v[k]
        energy += np.einsum("ni,ij,nj->n", u, R, u)
        x = x @ A.T + u @ B.T
    np.testing.assert_allclose(x.mean(0), [0.0, -0.2], atol=5e-3)
    np.testing.assert_allclose(np.cov(x.T), Sf, atol=3e-3)
    np.testing.assert_allclose(energy.mean(), out["cost"], rtol=1e-2)
    np.testing.assert_allclose(np.array(p["covariances"][-1]), Sf, atol=1e-10)


def test_samples_cost_the_exact_lp_and_each_path_obeys_the_dynamics(client):
    rng = np.random.default_rng(5)
    n, N = 60, 12
    A = np.array([[1.0, 0.2], [-0.1, 0.95]])
    B = np.array([[0.0], [0.2]])
    x0 = rng.normal(size=(n, 2))
    xN = rng.normal(size=(n, 2)) * 0.5 + [3.0, 0.0]
    out = post(
        client,
        {"system": {"A": A.tolist(), "B": B.tolist()}, "steps": N, "initial": samples(x0), "target": samples(xN)},
    )
    Phi, W, _ = stacked([A] * N, [B] * N, np.eye(1))
    gap = xN[None, :, :] - (x0 @ Phi.T)[:, None, :]
    cost = np.einsum("ija,ab,ijb->ij", gap, W, gap)
    lp = ot.emd2(np.full(n, 1 / n), np.full(n, 1 / n), cost, numItermax=10**7)
    np.testing.assert_allclose(out["cost"], lp, rtol=1e-6)
    states, controls = np.array(out["policy"]["states"]), np.array(out["policy"]["controls"])
    np.testing.assert_allclose(states[0], x0, atol=1e-12)
    for k in range(N):
        np.testing.assert_allclose(states[k + 1], states[k] @ A.T + controls[k] @ B.T, atol=1e-8)
    # equal counts and weights: a permutation, every path ends on a target point
    ends = np.argmin(((states[-1][:, None] - xN[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_allclose(states[-1], xN[ends], atol=1e-8)
    assert len(set(ends.tolist())) == n
    np.testing.assert_allclose((controls**2).sum() / n, out["cost"], rtol=1e-8)


def test_continuous_time_against_quadrature_of_the_gramian(client):
    A = np.array([[0.0, 1.0], [-1.0, -0.3]])
    B = np.array([[0.0], [1.0]])
    T = 1.5
    G = scipy.integrate.quad_vec(
        lambda s: scipy.linalg.expm(A * (T - s)) @ B @ B.T @ scipy.linalg.expm(A.T * (T - s)), 0, T, epsabs=1e-13
    )[0]
    Phi = scipy.linalg.expm(A * T)
    x0 = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    xT = np.array([[2.0, 0.0], [2.0, 1.0], [3.0, 0.0]])
    cost = np.array([[(b - Phi @ a) @ np.linalg.solve(G, b - Phi @ a) for b in xT] for a in x0])
    out = post(
        client,
        {
            "system": {"A": A.tolist(), "B": B.tolist()},
            "steps": 400,
            "dynamics": "continuous",
            "horizon": T,
            "initial": samples(x0),
            "target": samples(xT),
            "evaluate": [{"step": 0, "states": x0.tolist()}],
        },
    )
    np.testing.assert_allclose(out["cost"], ot.emd2([], [], cost), rtol=1e-8)
    np.testing.assert_allclose(out["times"][-1], T)
    states, u = np.array(out["policy"]["states"]), np.array(out["policy"]["controls"])
    dt = T / 400
    # the paths solve ẋ = Ax + Bu (the trapezoid rule on the reported samples: O(dt²))
    u_end = np.array(out["evaluated"][0]["controls"])  # at step 0 the controls of the initial points
    np.testing.assert_allclose(u_end, u[0], atol=1e-12)
    rhs = states[:-1] @ A.T + u @ B.T
    np.testing.assert_allclose((states[1:] - states[:-1]) / dt, rhs, atol=0.05)
    np.testing.assert_allclose((u**2).sum(axis=(0, 2)).sum() * dt / 3, out["cost"], rtol=5e-3)


def test_continuous_gaussians_are_the_limit_of_fine_discretisations(client):
    """Zero-order-hold discretisations restrict the input to steps, so they cost more, by O(dt²)."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    T = 2.0
    body = {"initial": gaussian([1.0, 0.0], np.eye(2)), "target": gaussian([0.0, 0.0], 0.3 * np.eye(2))}
    sys_c = {"A": A.tolist(), "B": B.tolist()}
    cont = post(client, {**body, "system": sys_c, "steps": 10, "dynamics": "continuous", "horizon": T})
    np.testing.assert_allclose(np.array(cont["policy"]["covariances"][-1]), 0.3 * np.eye(2), atol=1e-10)
    gaps = []
    for N in (100, 200, 400):
        dt = T / N
        Ad = scipy.linalg.expm(A * dt)
        Bd = scipy.integrate.quad_vec(lambda s: scipy.linalg.expm(A * s) @ B, 0, dt)[0]
        # the energy Σ u_k² dt: R = dt
        disc = post(
            client, {**body, "system": {"A": Ad.tolist(), "B": Bd.tolist()}, "steps": N, "control_weight": [[dt]]}
        )
        gaps.append(disc["cost"] / cont["cost"] - 1)
    assert all(g > 0 for g in gaps) and gaps[-1] < 1e-5, gaps
    np.testing.assert_allclose(np.array(gaps[:-1]) / np.array(gaps[1:]), 4.0, rtol=0.05)


def test_unequal_weights_split_mass_and_paths_end_at_barycentres(client):
    x0 = [[0.0, 0.0]]
    xN = [[1.0, 0.0], [-1.0, 0.0]]
    out = post(
        client,
        {
            "system": {"A": np.eye(2).tolist(), "B": np.eye(2).tolist()},
            "steps": 4,
            "initial": samples(x0),
            "target": samples(xN, [1.0, 3.0]),
        },
    )
    np.testing.assert_allclose(out["cost"], 1.0 / 4, rtol=1e-12)  # the Gramian is 4 I: |Δ|²/4
    np.testing.assert_allclose(out["policy"]["states"][-1], [[-0.5, 0.0]], atol=1e-12)


@pytest.mark.parametrize(
    ("change", "where", "says"),
    [
        ({"system": {"A": np.eye(2).tolist(), "B": [[0.0], [1.0]]}}, "system", "cannot be steered"),
        ({"noise": 0.1}, "noise", "continuous"),
        ({"noise": -0.1}, "noise", "greater than or equal"),
        ({"dynamics": "continuous"}, "horizon", "horizon"),
        ({"target": gaussian([0.0], [[1.0]])}, "target", "1-dimensional"),
        ({"target": samples([[0.0, 0.0]])}, "target", "one kind"),
        ({"method": "lp"}, "method", "does not apply"),
        ({"control_weight": [[-1.0]]}, "control_weight", "positive definite"),
        ({"evaluate": [{"step": 20, "states": [[0.0, 0.0]]}]}, "evaluate", "past the last step"),
    ],
)
def test_bad_requests_are_422_saying_what_and_where(client, change, where, says):
    body = {
        "system": {"A": A2, "B": B2},
        "steps": 20,
        "initial": gaussian([1.0, 0.0], np.eye(2)),
        "target": gaussian([0.0, 0.0], 0.1 * np.eye(2)),
        **change,
    }
    r = client.post("/v1/control/density-steering", json=body)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert says in r.text
    assert any(where in map(str, e["loc"]) for e in r.json().get("errors", [{"loc": [where]}])), r.text


def test_sizes_are_bounded_by_the_settings(client):
    body = {
        "system": {"A": A2, "B": B2},
        "steps": 10**6,
        "initial": gaussian([1.0, 0.0], np.eye(2)),
        "target": gaussian([0.0, 0.0], 0.1 * np.eye(2)),
    }
    r = client.post("/v1/control/density-steering", json=body)
    assert r.status_code == 413 and "max_steering_steps" in r.json()["detail"], r.text


def test_non_finite_numbers_are_refused(client):
    r = client.post(
        "/v1/control/density-steering",
        content=b'{"system": {"A": [[NaN]], "B": [[1.0]]}, "steps": 2, "initial": {"kind": "gaussian", "mean": [0.0],'
        b' "cov": [[1.0]]}, "target": {"kind": "gaussian", "mean": [1.0], "cov": [[1.0]]}}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"


def test_density_steering_is_a_job_kind(client):
    body = {
        "system": {"A": A2, "B": B2},
        "steps": 5,
        "initial": gaussian([1.0, 0.0], np.eye(2)),
        "target": gaussian([0.0, 0.0], 0.5 * np.eye(2)),
    }
    r = client.post("/v1/jobs?wait=30", json={"kind": "density_steering", "request": body})
    assert r.status_code in (200, 201, 202), r.text
    job = r.json()
    assert job["state"] == "succeeded", job
    np.testing.assert_allclose(
        client.get(f"/v1/jobs/{job['id']}/result").json()["cost"], post(client, body)["cost"], rtol=1e-12
    )


# -- grids and noise ------------------------------------------------------------------------------


def grid_density(lower, upper, shape, pdf):
    """A grid density of ``pdf`` (a function of (n, d) points) at the cell centres, and the centres."""
    axes = [lo + (np.arange(n) + 0.5) * (hi - lo) / n for lo, hi, n in zip(lower, upper, shape, strict=True)]
    centres = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=1)
    values = pdf(centres).reshape(shape)
    return {
        "kind": "grid",
        "grid": {"lower": lower, "upper": upper, "shape": shape},
        "values": values.tolist(),
    }, centres


def bumps(centres, sd):
    return lambda x: sum(np.exp(-((x - np.array(c)) ** 2).sum(axis=1) / (2 * sd**2)) for c in centres)


def gaussian_pdf(mean, cov):
    P = np.linalg.inv(cov)
    return lambda x: np.exp(-0.5 * np.einsum("ij,jk,ik->i", x - mean, P, x - mean))


def draw(density, k, rng):
    """k fresh draws of a grid density: a cell by its mass, then uniform in the cell."""
    g = density["grid"]
    lower, upper, shape = (np.array(g[key], float) for key in ("lower", "upper", "shape"))
    h = (upper - lower) / shape
    values = np.asarray(density["values"]).ravel()
    cell = rng.choice(values.size, size=k, p=values / values.sum())
    idx = np.stack(np.unravel_index(cell, tuple(shape.astype(int))), axis=1)
    return lower + (idx + rng.random((k, len(shape)))) * h


def feedback(policy):
    """The grid policy as the contract states it: multilinear between the centres, the nearest
    centre's value outside them (scipy's interpolator on clamped points)."""
    from scipy.interpolate import RegularGridInterpolator

    g = policy["grid"]
    lower, upper, shape = (np.array(g[key], float) for key in ("lower", "upper", "shape"))
    axes = [
        lo + (np.arange(n) + 0.5) * (hi - lo) / n for lo, hi, n in zip(lower, upper, shape.astype(int), strict=True)
    ]
    steps = [[RegularGridInterpolator(axes, np.asarray(c)) for c in u] for u in policy["controls"]]

    def u(k, x):
        x = np.clip(x, [a[0] for a in axes], [a[-1] for a in axes])
        return np.stack([f(x) for f in steps[k]], axis=1)

    return u


def w2(x, y):
    return float(np.sqrt(ot.emd2([], [], ot.dist(x, y))))


DRIFT = {"A": [[1.0, 0.02], [0.0, 1.0]], "B": [[0.02, 0.0], [0.0, 0.02]]}
SQUARE = ([-2.0, -2.0], [2.0, 2.0])


@pytest.mark.parametrize(("method", "n"), [("lp", 32), ("static", 64)])
def test_a_grid_policy_lands_on_the_target_as_closely_as_a_fresh_draw(client, method, n):
    """One bump onto two that touch, 50 steps of a drifting system: the closed loop from fresh draws
    of the initial density, the feedback evaluated as the contract says, ends as close (W₂) to a
    draw of the target as another draw of the target is."""
    initial, _ = grid_density(*SQUARE, [n, n], bumps([(-1.0, 0.0)], 0.35))
    target, _ = grid_density(*SQUARE, [n, n], bumps([(0.8, 0.4), (0.8, -0.4)], 0.35))
    at = np.array([[-1.0, 0.0], [-0.7, 0.3], [5.0, -5.0]])  # the last outside every grid
    out = post(
        client,
        {
            "system": DRIFT,
            "steps": 50,
            "initial": initial,
            "target": target,
            "method": method,
            "evaluate": [{"step": 0, "states": at.tolist()}, {"step": 30, "states": at.tolist()}],
        },
    )
    assert out["method"] == method and out["policy"]["kind"] == "grid"
    u = feedback(out["policy"])
    for e in out["evaluated"]:
        np.testing.assert_allclose(e["controls"], u(e["step"], at), atol=1e-9)
    A, B = np.array(DRIFT["A"]), np.array(DRIFT["B"])
    rng = np.random.default_rng(11)
    x = draw(initial, 1000, rng)
    for k in range(50):
        x = x @ A.T + u(k, x) @ B.T
    y, fresh = draw(target, 1000, rng), draw(target, 1000, rng)
    assert w2(x, y) <= 1.5 * w2(fresh, y), (w2(x, y), w2(fresh, y))


def test_grid_costs_the_exact_lp_on_cell_masses_and_static_within_three_percent(client):
    n = 32
    initial, x0 = grid_density(*SQUARE, [n, n], bumps([(-1.0, 0.0)], 0.35))
    target, x1 = grid_density(*SQUARE, [n, n], bumps([(0.8, 0.4), (0.8, -0.4)], 0.35))
    A, B = np.array(DRIFT["A"]), np.array(DRIFT["B"])
    Phi, W, _ = stacked([A] * 50, [B] * 50, np.eye(2))
    gap = x1[None, :, :] - (x0 @ Phi.T)[:, None, :]
    a, b = (np.asarray(d["values"]).ravel() for d in (initial, target))
    cost = np.einsum("ijk,kl,ijl->ij", gap, W, gap)
    exact = ot.emd2(a / a.sum(), b / b.sum(), cost, numItermax=10**7)
    # the cells with mass: at least 1e-6 of the heaviest cell's
    i, j = a >= 1e-6 * a.max(), b >= 1e-6 * b.max()
    assert 0 < i.sum() < a.size and 0 < j.sum() < b.size
    on_mass = ot.emd2(a[i] / a[i].sum(), b[j] / b[j].sum(), cost[np.ix_(i, j)], numItermax=10**7)
    body = {"system": DRIFT, "steps": 50, "initial": initial, "target": target}
    lp = post(client, {**body, "method": "lp"})
    np.testing.assert_allclose(lp["cost"], on_mass, rtol=1e-8)
    np.testing.assert_allclose(lp["cost"], exact, rtol=1e-5)
    assert post(client, body)["method"] == "lp"  # auto: at most 1024 cells with mass
    np.testing.assert_allclose(post(client, {**body, "method": "static"})["cost"], exact, rtol=0.03)


def test_a_grid_policy_lands_on_a_target_thinner_than_a_cell(client):
    """Two bumps onto an elliptic ring (its width 0.06, a cell 0.083) through a double integrator
    with one input, 10 steps: ``auto`` takes the LP (1126 and 556 cells with mass, the tails' other
    1178 and 1748 below 1e-6 of the peak), and the closed loop from fresh draws lands as close (W²)
    to a draw of the ring as another draw does, within 2× (1.4× with this seed; a feedback that
    averages the paths' ends instead of their inputs: 4.6×)."""
    n, N = 48, 10
    dt = 1.0 / N
    initial, _ = grid_density(*SQUARE, [n, n], bumps([(-1.0, 0.6), (-1.0, -0.6)], 0.25))
    target, _ = grid_density(
        *SQUARE, [n, n], lambda x: np.exp(-((np.hypot(x[:, 0] / 1.2, x[:, 1] / 0.8) - 1.0) ** 2) / (2 * 0.06**2))
    )
    A, B = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt * dt], [dt]])
    out = post(
        client,
        {"system": {"A": A.tolist(), "B": B.tolist()}, "steps": N, "initial": initial, "target": target},
    )
    assert out["method"] == "lp" and out["policy"]["kind"] == "grid"
    u = feedback(out["policy"])
    rng = np.random.default_rng(3)
    x = draw(initial, 2000, rng)
    for k in range(N):
        x = x @ A.T + u(k, x) @ B.T
    loop, floor = [], []
    for _ in range(5):
        y, fresh = draw(target, 2000, rng), draw(target, 2000, rng)
        loop.append(w2(x, y) ** 2)
        floor.append(w2(fresh, y) ** 2)
    assert np.mean(loop) <= 2.0 * np.mean(floor), (np.mean(loop), np.mean(floor))


CONTINUOUS = {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]]}
M0, S0 = np.array([1.0, 0.0]), np.array([[0.5, 0.1], [0.1, 0.4]])
M1, S1 = np.array([0.0, 0.5]), np.array([[0.2, 0.0], [0.0, 0.3]])


def bridge_body(noise, steps=10, **extra):
    return {
        "system": CONTINUOUS,
        "steps": steps,
        "dynamics": "continuous",
        "horizon": 1.0,
        "noise": noise,
        "initial": gaussian(M0, S0),
        "target": gaussian(M1, S1),
        **extra,
    }


def test_the_gaussian_bridge_is_the_limit_of_covariance_steering_with_process_noise(client):
    """dx = (Ax + Bu) dt + √ε B dw sampled exactly at N steps (zero-order-hold input, the noise's
    exact covariance over a step): covariance steering's cost tends to the bridge's."""
    eps, A, B = 0.2, np.array(CONTINUOUS["A"]), np.array(CONTINUOUS["B"])
    bridge = post(client, bridge_body(eps))
    gaps = []
    for N in (100, 400):
        dt = 1.0 / N
        Ad = scipy.linalg.expm(A * dt)
        Bd = scipy.integrate.quad_vec(lambda s: scipy.linalg.expm(A * s) @ B, 0, dt)[0]
        Qd = eps * scipy.integrate.quad_vec(lambda s: (e := scipy.linalg.expm(A * s)) @ B @ B.T @ e.T, 0, dt)[0]
        r = client.post(
            "/v1/control/covariance-steering",
            json={
                "system": {"A": Ad.tolist(), "B": Bd.tolist(), "D": np.linalg.cholesky(Qd).tolist()},
                "steps": N,
                "initial": {"mean": M0.tolist(), "cov": S0.tolist()},
                "target": {"mean": M1.tolist(), "cov": S1.tolist()},
                "terminal": "exact",
                "control_weight": [[dt]],
            },
        )
        assert r.status_code == 200, r.text
        gaps.append(r.json()["cost"] / bridge["cost"] - 1)
    assert 0 < gaps[1] < gaps[0] / 3 and gaps[1] < 5e-5, gaps


def test_the_gaussian_bridge_policy_by_monte_carlo_and_its_noiseless_limit(client):
    eps, N = 0.2, 400
    out = post(client, bridge_body(eps, steps=N))
    p = out["policy"]
    K, v, mu = (np.array(p[key]) for key in ("gains", "feedforward", "means"))
    A, B = np.array(CONTINUOUS["A"]), np.array(CONTINUOUS["B"])
    rng = np.random.default_rng(5)
    x = rng.multivariate_normal(M0, S0, size=20_000)
    dt, energy = 1.0 / N, 0.0
    for k in range(N):  # Euler–Maruyama with the returned affine feedback
        u = (x - mu[k]) @ K[k].T + v[k]
        energy += float((u**2).sum(axis=1).mean()) * dt
        x = x + (x @ A.T + u @ B.T) * dt + np.sqrt(eps * dt) * rng.standard_normal((len(x), 1)) @ B.T
    np.testing.assert_allclose(x.mean(axis=0), M1, atol=0.02)
    np.testing.assert_allclose(np.cov(x.T), S1, atol=0.02)
    np.testing.assert_allclose(energy, out["cost"], rtol=0.03)
    costs = [post(client, bridge_body(e))["cost"] for e in (1e-2, 1e-3)]
    noiseless = post(client, {**bridge_body(0.0)})["cost"]
    gaps = [c - noiseless for c in costs]
    assert 0 < gaps[1] < gaps[0] / 5, gaps


def test_grids_with_noise_cost_the_gaussian_bridge_and_tend_to_the_noiseless_cost(client):
    """Gaussians given on a grid: the discrete bridge (Sinkhorn on the cell masses) costs the
    closed form's within 0.3 % at each noise, and tends to the noiseless closed form as ε → 0."""
    n = 24
    lower, upper = [-2.5, -3.0], [3.5, 3.0]
    initial, _ = grid_density(lower, upper, [n, n], gaussian_pdf(M0, S0))
    target, _ = grid_density(lower, upper, [n, n], gaussian_pdf(M1, S1))
    noiseless = post(client, bridge_body(0.0))["cost"]
    gaps = []
    for eps in (0.5, 0.2, 0.05):
        grid = post(client, bridge_body(eps, initial=initial, target=target))
        assert grid["method"] == "sinkhorn" and grid["policy"]["kind"] == "grid"
        np.testing.assert_allclose(grid["cost"], post(client, bridge_body(eps))["cost"], rtol=3e-3)
        gaps.append(grid["cost"] / noiseless - 1)
    assert gaps[0] > gaps[1] > gaps[2] > 0 and gaps[2] < 2e-3, gaps


def test_the_grid_bridge_policy_by_monte_carlo_ends_where_the_gaussian_bridges_does(client):
    """Gaussians given on a grid, ε = 0.2: Euler–Maruyama of dx = (Ax + Bu) dt + √ε B dw with the
    returned grid feedback ends with the moments that the closed form's affine policy, simulated
    the same way (its own time discretisation's bias included), ends with: within 0.021 at 48²
    (the ends' covariance was 32 off when the feedback averaged the ends, not the inputs)."""
    eps, N, sub, n = 0.2, 50, 8, 48
    lower, upper = [-2.5, -3.0], [3.5, 3.0]
    initial, _ = grid_density(lower, upper, [n, n], gaussian_pdf(M0, S0))
    target, _ = grid_density(lower, upper, [n, n], gaussian_pdf(M1, S1))
    grid = post(client, bridge_body(eps, steps=N, initial=initial, target=target))
    affine = post(client, bridge_body(eps, steps=N))["policy"]
    K, v, mu = (np.array(affine[key]) for key in ("gains", "feedforward", "means"))
    policies = {"grid": feedback(grid["policy"]), "affine": lambda k, x: (x - mu[k]) @ K[k].T + v[k]}
    A, B = np.array(CONTINUOUS["A"]), np.array(CONTINUOUS["B"])
    ends = {}
    for name, u in policies.items():
        rng = np.random.default_rng(6)
        x = rng.multivariate_normal(M0, S0, size=5000)
        dt = 1.0 / (N * sub)
        for k in range(N):
            for _ in range(sub):
                x = x + (x @ A.T + u(k, x) @ B.T) * dt + np.sqrt(eps * dt) * rng.standard_normal((len(x), 1)) @ B.T
        ends[name] = x
    np.testing.assert_allclose(ends["grid"].mean(axis=0), ends["affine"].mean(axis=0), atol=0.03)
    np.testing.assert_allclose(np.cov(ends["grid"].T), np.cov(ends["affine"].T), atol=0.05)


@pytest.mark.parametrize(
    ("change", "where", "says"),
    [
        (
            {"noise": 0.1, "initial": samples([[0.0, 0.0]]), "target": samples([[1.0, 0.0]])},
            "noise",
            "gaussian and grid",
        ),
        ({"method": "static"}, "method", "sinkhorn"),
        (
            {
                "grid": {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "shape": [4, 4]},
                "noise": 0.0,
                "initial": gaussian(M0, S0),
                "target": gaussian(M1, S1),
            },
            "grid",
            "grid densities only",
        ),
        (
            {"initial": gaussian(M0, S0), "target": gaussian(M1, [[1.0, 0.0], [0.0, 0.0]])},
            "target",
            "positive definite",
        ),
    ],
)
def test_bad_noise_and_grid_requests_are_422(client, change, where, says):
    initial, _ = grid_density([-2.0, -2.0], [2.0, 2.0], [8, 8], gaussian_pdf(M0, S0))
    target, _ = grid_density([-2.0, -2.0], [2.0, 2.0], [8, 8], gaussian_pdf(M1, S1))
    body = {**bridge_body(0.1, initial=initial, target=target), **change}
    r = client.post("/v1/control/density-steering", json=body)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert says in r.text, r.text
    assert any(where in map(str, e["loc"]) for e in r.json().get("errors", [{"loc": [where]}])), r.text


def test_the_lp_on_grids_is_bounded_by_max_samples(client):
    # every one of the 6400 cells holds more than 1e-6 of the peak's mass (the limit counts those)
    initial, _ = grid_density(*SQUARE, [80, 80], bumps([(0.0, 0.0)], 1.0))
    body = {"system": DRIFT, "steps": 5, "initial": initial, "target": initial, "method": "lp"}
    r = client.post("/v1/control/density-steering", json=body)
    assert r.status_code == 413 and "max_samples" in r.json()["detail"], r.text


# -- density feedback for any targets -------------------------------------------------------------


def feedback_post(client, body):
    return post(client, body, path="/v1/control/density-feedback")


def test_density_feedback_between_samples_realises_the_lp_map_where_b_reaches_it(client):
    rng = np.random.default_rng(2)
    x0, x1 = rng.normal(size=(40, 2)), rng.normal(size=(40, 2)) * [0.5, 1.5] + [2.0, 0.0]
    A = np.array([[1.0, 0.1], [0.0, 0.9]])
    plan = ot.emd([], [], ot.dist(x0, x1))
    images = plan @ x1 / plan.sum(axis=1, keepdims=True)
    body = {"targets": [samples(x0), samples(x1)]}
    full = feedback_post(client, {**body, "systems": [{"A": A.tolist(), "B": np.eye(2).tolist()}]})["horizons"][0]
    assert full["exists"] and full["unique"] and full["policy"]["kind"] == "samples" and "gain" not in full
    np.testing.assert_allclose(full["policy"]["states"][1], images, atol=1e-10)
    np.testing.assert_allclose(full["policy"]["controls"][0], images - x0 @ A.T, atol=1e-10)
    np.testing.assert_allclose(full["cost"], ot.emd2([], [], ot.dist(x0, x1)), rtol=1e-9)
    assert full["residual"] < 1e-6

    B = np.array([[0.0], [1.0]])  # only the second coordinate: least squares
    part = feedback_post(client, {**body, "systems": [{"A": A.tolist(), "B": B.tolist()}]})["horizons"][0]
    u = (images - x0 @ A.T) @ np.linalg.pinv(B).T
    moved = x0 @ A.T + u @ B.T
    assert not part["exists"] and part["leftover"] > 0.1
    np.testing.assert_allclose(part["policy"]["controls"][0], u, atol=1e-10)
    np.testing.assert_allclose(part["residual"], np.sqrt(ot.emd2([], [], ot.dist(moved, x1))), rtol=1e-8)
    np.testing.assert_allclose(part["control_energy"], np.mean(u**2) * 1, rtol=1e-9)


def test_density_feedback_on_a_grid_lands_as_closely_as_a_fresh_draw(client):
    n = 32
    eta0, x = grid_density(*SQUARE, [n, n], bumps([(-0.8, 0.0)], 0.35))
    eta1, _ = grid_density(*SQUARE, [n, n], bumps([(0.6, 0.5), (0.6, -0.5)], 0.3))
    A = np.array([[1.0, 0.05], [0.0, 1.0]])
    out = feedback_post(client, {"systems": [{"A": A.tolist(), "B": np.eye(2).tolist()}], "targets": [eta0, eta1]})
    h = out["horizons"][0]
    assert h["exists"] and h["method"] == "lp" and h["policy"]["kind"] == "grid"
    a, b = (np.asarray(d["values"]).ravel() for d in (eta0, eta1))
    exact = ot.emd2(a / a.sum(), b / b.sum(), ot.dist(x, x), numItermax=10**7)
    np.testing.assert_allclose(h["transport_cost"], exact, rtol=0.03)
    u = feedback(h["policy"])
    rng = np.random.default_rng(4)
    start = draw(eta0, 1000, rng)
    end = start @ A.T + u(0, start)
    y, fresh = draw(eta1, 1000, rng), draw(eta1, 1000, rng)
    assert w2(end, y) <= 1.5 * w2(fresh, y), (w2(end, y), w2(fresh, y))


@pytest.mark.parametrize(
    ("targets", "extra", "says"),
    [
        ([samples([[0.0, 0.0]]), gaussian([0.0, 0.0], np.eye(2))], {}, "one kind"),
        ([samples([[0.0, 0.0]]), samples([[1.0, 0.0]])], {"objective": "control_energy"}, "density-steering"),
        (
            [
                grid_density(*SQUARE, [8, 8], bumps([(0.0, 0.0)], 0.5))[0],
                grid_density([-2.0, -2.0], [3.0, 3.0], [8, 8], bumps([(0.0, 0.0)], 0.5))[0],
            ],
            {},
            "one grid",
        ),
    ],
)
def test_density_feedback_refuses_mixed_or_unserved_targets(client, targets, extra, says):
    body = {"systems": [{"A": np.eye(2).tolist(), "B": np.eye(2).tolist()}], "targets": targets, **extra}
    r = client.post("/v1/control/density-feedback", json=body)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert says in r.text, r.text
