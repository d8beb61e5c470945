"""Benamou–Brenier geodesics (ocp.geodesic): the shared discretisation, the proximal solver
against IPOPT on the same discretisation and against the exact LP, and the geodesic's
properties on the returned frames."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import ot
import pytest
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import minimize_scalar

from ocp.core.grid import Grid, gaussian_on_grid
from ocp.geodesic import BenamouBrenierProblem, IpoptSolver, ProximalSolver
from ocp.geodesic.proximal import prox_energy
from ocp.geodesic.staggered import Staggered
from ocp.static import StaticSolver
from ocp.transport import gaussian as og
from tests.cases import GEODESIC_CASES, geodesic_case
from tests.factories import rng
from tests.references import grid_lp


def _problem(name, n, T, d=2):
    grid, a, b = geodesic_case(name, n, d)
    return BenamouBrenierProblem(grid, a, b, T)


@pytest.fixture(scope="module")
def solved32():
    """The proximal solutions at 32²×16, once per module."""
    return {name: ProximalSolver()(_problem(name, 32, 16)) for name in GEODESIC_CASES}


# -- the discretisation -------------------------------------------------------------------


def _random_U(disc, r):
    U = [r.normal(size=(disc.time_steps + 1, *disc.shape))] + [
        r.normal(size=disc.face_shape(i)) for i in range(disc.dim)
    ]
    for i in range(disc.dim):  # no flux through the boundary
        m = np.moveaxis(U[1 + i], i + 1, 0)
        m[0] = m[-1] = 0.0
    return U


@pytest.mark.parametrize("shape,T", [((7,), 5), ((6, 5), 4), ((4, 3, 5), 3)])
def test_sparse_operators_are_the_numpy_operators(shape, T):
    """The IPOPT formulation and the proximal solver discretise the same problem."""
    grid = Grid((0.0,) * len(shape), tuple(1.0 + 0.5 * i for i in range(len(shape))), shape)
    disc = Staggered.of(BenamouBrenierProblem(grid, np.ones(shape), np.ones(shape), T))
    ops = disc.sparse_operators()
    U = _random_U(disc, rng(1))
    f = U[0]
    xf = f[1:-1].ravel()
    xm = np.concatenate([np.take(m, range(1, m.shape[i + 1] - 1), axis=i + 1).ravel() for i, m in enumerate(U[1:])])
    ends = np.r_[f[0].ravel(), f[-1].ravel()]
    V = disc.interpolate(U)
    np.testing.assert_allclose(ops["I_f"] @ xf + ops["E_f"] @ ends, V[0].ravel(), atol=1e-12)
    np.testing.assert_allclose(ops["I_m"] @ xm, V[1:].ravel(), atol=1e-12)
    div = ops["D_f"] @ xf + ops["D_m"] @ xm + ops["E_c"] @ ends
    np.testing.assert_allclose(div, disc.divergence(U).ravel(), atol=1e-9)


@pytest.mark.parametrize("shape,T", [((9,), 6), ((6, 5), 4), ((4, 3, 5), 3)])
def test_projections_are_orthogonal_projections(shape, T):
    r = rng(2)
    a, b = r.random(shape) + 0.1, r.random(shape) + 0.1
    grid = Grid((0.0,) * len(shape), (1.0,) * len(shape), shape)
    problem = BenamouBrenierProblem(grid, a, b, T)
    disc = Staggered.of(problem)
    U = _random_U(disc, r)
    U[0][0], U[0][-1] = disc.normalise(problem.source), disc.normalise(problem.target)
    P = disc.project_continuity(U)
    assert np.abs(disc.divergence(P)).max() < 1e-9 * max(1.0, np.abs(disc.divergence(U)).max())
    np.testing.assert_allclose(P[0][[0, -1]], U[0][[0, -1]])  # ends kept
    # orthogonality: U − P(U) ⟂ (P(U) − Q) for another feasible Q
    Q = [u + 0.3 * v for u, v in zip(U, _random_U(disc, r), strict=True)]
    Q[0][[0, -1]] = U[0][[0, -1]]
    Q = disc.project_continuity(Q)
    inner = sum(float(np.sum((u - p) * (p - q))) for u, p, q in zip(U, P, Q, strict=True))
    assert abs(inner) < 1e-8 * sum(float(np.sum(u**2)) for u in U)
    V = r.normal(size=disc.centred_shape)
    GU, GV = disc.project_graph(U, V)
    np.testing.assert_allclose(GV, disc.interpolate(GU), atol=1e-12)
    np.testing.assert_allclose(GU[0][[0, -1]], U[0][[0, -1]])
    # optimality of the graph projection: perturbing along the graph does not get closer
    dU = _random_U(disc, r)
    dU[0][[0, -1]] = 0.0
    grad = sum(float(np.sum((gu - u) * du)) for gu, u, du in zip(GU, U, dU, strict=True)) + float(
        np.sum((GV - V) * disc.interpolate(dU))
    )
    assert abs(grad) < 1e-8 * (1 + sum(float(np.sum(u**2)) for u in U))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("shape,T", [((70, 9), 5), ((9, 70), 5), ((33,), 40)])
def test_graph_projection_solves_its_tridiagonal_systems(shape, T, dtype):
    """The compiled Thomas sweeps against a dense solve of (Id + I*I) x = I* R on each
    variable's interior faces, with more lines than one block on the last axis (70 = 2 × 32 + 6)
    and in the iterations' float32."""
    r = rng(7)
    grid = Grid((0.0,) * len(shape), (1.0,) * len(shape), shape)
    disc = Staggered.of(BenamouBrenierProblem(grid, np.ones(shape), np.ones(shape), T))
    U = [u.astype(dtype) for u in _random_U(disc, r)]
    V = r.normal(size=disc.centred_shape).astype(dtype)
    GU, _ = disc.project_graph(U, V)
    R = V.astype(float) - disc.interpolate([u.astype(float) for u in U])
    tol = 1e-12 if dtype == np.float64 else 2e-5
    for v in range(1 + disc.dim):
        n = R[v].shape[v]
        A = np.eye(n - 1) * 1.5 + np.eye(n - 1, k=1) * 0.25 + np.eye(n - 1, k=-1) * 0.25
        rhs = 0.5 * (np.take(R[v], range(n - 1), axis=v) + np.take(R[v], range(1, n), axis=v))
        x = np.apply_along_axis(lambda b, A=A: np.linalg.solve(A, b), v, rhs)
        inner = np.take(GU[v].astype(float) - U[v].astype(float), range(1, n), axis=v)
        np.testing.assert_allclose(inner, x, atol=tol * max(1.0, np.abs(x).max()))
        ends = np.take(GU[v], [0, n], axis=v)
        np.testing.assert_array_equal(ends, np.take(U[v], [0, n], axis=v))  # boundary faces kept


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("shape,T", [((70, 9), 5), ((9, 70), 5), ((4, 3, 5), 3), ((33,), 40)])
def test_threaded_kernels_give_what_one_thread_gives(shape, T, dtype, monkeypatch):
    """Every operator of the iteration with its kernels split into 3 bands (rows, or within a row
    where there are fewer rows than threads: the time axis) against 1: the same numbers (the
    residual's sum, added per band, to rounding). The suite's processes run numba on one thread,
    so the bands are what is tested here, not the threads."""
    from ocp.geodesic import kernels

    r = rng(9)
    grid = Grid((0.0,) * len(shape), (1.0,) * len(shape), shape)
    problem = BenamouBrenierProblem(grid, r.random(shape) + 0.1, r.random(shape) + 0.1, T)
    disc = Staggered.of(problem)
    U = [u.astype(dtype) for u in _random_U(disc, r)]
    V = r.normal(size=disc.centred_shape).astype(dtype)
    w, y, z = (r.normal(size=5000).astype(dtype) for _ in range(3))

    def everything():
        GU, GV = disc.project_graph(U, V)
        w1 = w.copy()
        step = kernels.relax(w1, y, z, 1.9, kernels.threads(w1.size))
        out = np.empty_like(w)
        kernels.reflect(z, w, out, kernels.threads(w.size))
        return [*disc.project_continuity(U), *GU, GV, disc.divergence(U), prox_energy(V, 2.0), w1, out], step

    one, step_one = everything()
    monkeypatch.setattr(kernels, "threads", lambda values: 3)
    three, step_three = everything()
    for a, b in zip(one, three, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(step_three, step_one, rtol=1e-12)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_prox_is_the_cubics_largest_root_in_both_precisions(dtype):
    """The compiled prox against the cubic g³ − a g² − c = 0 solved per cell by numpy's
    companion-matrix roots (f = max(g − β, 0) for its largest real root, m = m̃ f/g), on cells
    of both branches (f̃ + β ≥ 0: Cardano; < 0: Newton's method), in float64 and in the
    iterations' float32."""
    r = rng(8)
    V = r.normal(size=(3, 2000)) * np.array([[3.0], [2.0], [2.0]])
    beta = 4.0  # γ = 2
    assert (V[0] + beta < 0).sum() > 100  # the Newton branch is exercised
    expected = np.zeros_like(V)
    for i in range(V.shape[1]):
        a, c = V[0, i] + beta, 0.5 * beta * (V[1, i] ** 2 + V[2, i] ** 2)
        roots = np.roots([1.0, -a, 0.0, -c])
        g = roots[np.abs(roots.imag) < 1e-9 * max(1.0, abs(a))].real.max()
        if g > beta:
            expected[0, i], expected[1:, i] = g - beta, V[1:, i] * (g - beta) / g
    P = prox_energy(V.astype(dtype), 2.0)
    assert P.dtype == dtype
    tol = 1e-9 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(P, expected, rtol=tol, atol=tol)


def test_prox_of_the_energy_minimises_its_objective():
    """Against the objective minimised numerically: for a fixed f > 0 the best m is m̃·f/(f + 2γ)
    (a quadratic in m), which leaves φ(f) = ½(f − f̃)² + γ|m̃|²/(f + 2γ), convex on f ≥ 0 and
    increasing beyond f̃ + |m̃|²/(4γ); bounded Brent on that interval finds its minimum."""
    r = rng(3)
    for _ in range(100):
        V = (r.normal(size=(3, 1)) * r.choice([1e-3, 1.0, 10.0])).astype(float)
        gamma = float(r.choice([0.1, 1.0, 3.0]))
        P = prox_energy(V, gamma)[:, 0]
        v = V[:, 0]

        def objective(z, v=v, gamma=gamma):
            if z[0] > 0:
                return 0.5 * np.sum((z - v) ** 2) + gamma * (z[1] ** 2 + z[2] ** 2) / z[0]
            return 0.5 * np.sum(v**2) if not z[1:].any() and z[0] == 0 else np.inf

        m2 = v[1] ** 2 + v[2] ** 2
        upper = max(v[0], 0.0) + m2 / (4 * gamma) + 1.0
        f = minimize_scalar(
            lambda f, v=v, m2=m2, gamma=gamma: 0.5 * (f - v[0]) ** 2 + gamma * m2 / (f + 2 * gamma),
            bounds=(0.0, upper),
            method="bounded",
            options={"xatol": 1e-13 * upper},
        ).x
        best = min(objective(np.r_[f, v[1:] * f / (f + 2 * gamma)]) if f > 0 else np.inf, objective(np.zeros(3)))
        assert objective(P) <= best + 1e-9 * max(1.0, abs(best))


# -- accuracy -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_proximal_matches_ipopt_on_the_same_discretisation(name):
    """(a): the proximal solver's W₂² within 0.2 % of the exact optimum of the discretisation."""
    problem = _problem(name, 16, 8)
    exact = IpoptSolver()(problem)
    assert exact.converged, exact.status
    prox = ProximalSolver()(problem)
    assert prox.converged
    np.testing.assert_allclose(prox.squared_distance, exact.squared_distance, rtol=2e-3)


@pytest.mark.slow
@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_proximal_at_64_is_within_1_percent_of_the_exact_lp(name):
    """(b): within 1 % of the exact discrete W₂² (POT on the cell centres), 0.3 % for the
    Gaussian cases."""
    problem = _problem(name, 64, 32)
    result = ProximalSolver()(problem)
    assert result.converged
    lp = grid_lp(problem.grid, problem.source, problem.target)
    rtol = 3e-3 if name in ("translate", "rescale") else 1e-2
    np.testing.assert_allclose(result.squared_distance, lp, rtol=rtol)


@pytest.mark.parametrize("name", ["translate", "rescale", "disk_ring"])
def test_ipopt_in_1d_is_within_0_1_percent_of_the_exact_value(name):
    grid, a, b = geodesic_case(name, 256, 1)
    result = IpoptSolver()(BenamouBrenierProblem(grid, a, b, 32))
    x = grid.axes()[0]
    exact = ot.wasserstein_1d(x, x, a / a.sum(), b / b.sum(), p=2)
    np.testing.assert_allclose(result.squared_distance, exact, rtol=1e-3)


@pytest.mark.slow
def test_3d_geodesic_against_the_exact_lp():
    problem = _problem("translate", 16, 8, d=3)
    result = ProximalSolver()(problem)
    assert result.converged
    np.testing.assert_allclose(
        result.squared_distance, grid_lp(problem.grid, problem.source, problem.target), rtol=1e-2
    )


# -- the geodesic's properties on the returned frames -------------------------------------


@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_frames_conserve_mass_and_meet_the_ends(solved32, name):
    r = solved32[name]
    vol = r.problem.grid.cell_volume
    masses = r.density.reshape(len(r.density), -1).sum(axis=1) * vol
    np.testing.assert_allclose(masses, 1.0, atol=1e-6)
    np.testing.assert_allclose(r.density[0], r.problem.source, rtol=0, atol=1e-9 * r.problem.source.max())
    np.testing.assert_allclose(r.density[-1], r.problem.target, rtol=0, atol=1e-9 * r.problem.target.max())
    for s in (0.0, 0.3, 0.5, 1.0):
        frame = r.frame(s)
        assert frame.density.min() >= 0
        np.testing.assert_allclose(frame.density.sum() * vol, 1.0, atol=1e-12)
        assert frame.negative_mass < 1e-2
        assert np.all(np.isfinite(frame.velocity))


@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_midpoint_is_halfway(solved32, name):
    """W(ρ₀, ρ(½)) = ½ W(ρ₀, ρ₁) within 2 % (exact LP on the cell centres)."""
    r = solved32[name]
    grid = r.problem.grid
    half = np.sqrt(grid_lp(grid, r.problem.source, r.frame(0.5).density))
    whole = np.sqrt(grid_lp(grid, r.problem.source, r.problem.target))
    np.testing.assert_allclose(half, 0.5 * whole, rtol=2e-2)


def test_gaussian_frames_follow_mccann():
    """Between two Gaussians (well inside the box) the frames are McCann's interpolants: at
    tolerance 1e-5, L1 error below 1 %, mean and covariance within 1e-3."""
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (48, 48))
    g0 = og.Gaussian(np.array([-0.6, -0.4]), np.array([[0.12, 0.03], [0.03, 0.08]]))
    g1 = og.Gaussian(np.array([0.5, 0.6]), np.array([[0.2, -0.05], [-0.05, 0.15]]))
    a = gaussian_on_grid(g0.mean, g0.cov, grid).values
    b = gaussian_on_grid(g1.mean, g1.cov, grid).values
    result = ProximalSolver(tolerance=1e-5)(BenamouBrenierProblem(grid, a, b, 24))
    np.testing.assert_allclose(result.squared_distance, og.bures_squared(g0, g1), rtol=5e-3)
    vol = grid.cell_volume
    gamma = og.brenier_matrix(g0.cov, g1.cov)
    for s in (0.25, 0.5, 0.75):
        point = og.mccann(g0, gamma, g1.mean, s)
        exact = gaussian_on_grid(point.mean, point.cov, grid).values
        frame = result.frame(s).density
        l1 = np.abs(frame - exact).sum() * vol
        assert l1 < 0.01, (s, l1)
        x = grid.centres
        mean = (frame.ravel()[:, None] * x).sum(axis=0) * vol
        cov = np.einsum("n,ni,nj->ij", frame.ravel(), x - mean, x - mean) * vol
        np.testing.assert_allclose(mean, point.mean, atol=1e-3)
        np.testing.assert_allclose(cov, point.cov, atol=1e-3)


@pytest.mark.parametrize("name", ["translate", "rescale", "split"])
def test_velocity_transports_source_samples_onto_the_target(solved32, name):
    """Samples of ρ₀ pushed through v (RK4 in s) land near ρ₁: their W₂ to the target is
    below a tenth of W₂(ρ₀, ρ₁) plus the sampling floor (W₂ of as many fresh samples of ρ₁
    to ρ₁)."""
    r = solved32[name]
    grid, T = r.problem.grid, r.problem.time_steps
    r_ = rng(4)
    n = 1500
    cells = r_.choice(grid.size, size=n, p=r.problem.source.ravel() / r.problem.source.sum())
    x = grid.centres[cells] + (r_.random((n, 2)) - 0.5) * grid.spacing
    steps = 4 * T
    frames = {k: r.velocity_at(k / steps) for k in range(steps + 1)}
    axes = grid.axes()

    def v(points, k):
        vel = frames[k]
        return np.stack(
            [RegularGridInterpolator(axes, vel[i], bounds_error=False, fill_value=None)(points) for i in range(2)],
            axis=1,
        )

    h = 1.0 / steps
    for k in range(0, steps, 2):  # RK4 with the half step at frame k + 1
        k1 = v(x, k)
        k2 = v(x + h * k1, k + 1)
        k3 = v(x + h * k2, k + 1)
        k4 = v(x + 2 * h * k3, k + 2)
        x = x + (2 * h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    target = r.problem.target.ravel() / r.problem.target.sum()
    moved = ot.emd2(np.full(n, 1.0 / n), target, ot.dist(x, grid.centres), numItermax=10**8)
    fresh = grid.centres[r_.choice(grid.size, size=n, p=target)] + (r_.random((n, 2)) - 0.5) * grid.spacing
    floor = ot.emd2(np.full(n, 1.0 / n), target, ot.dist(fresh, grid.centres), numItermax=10**8)
    whole = grid_lp(grid, r.problem.source, r.problem.target)
    assert np.sqrt(moved) < 0.1 * np.sqrt(whole) + np.sqrt(floor), (np.sqrt(moved), np.sqrt(whole), np.sqrt(floor))


def test_zero_density_regions_give_zero_velocity(solved32):
    from ocp.geodesic import DENSITY_FLOOR

    r = solved32["disk_ring"]
    for s in (0.0, 0.5, 1.0):
        rho, vel = r.density_at(s), r.velocity_at(s)
        assert np.all(np.isfinite(vel))
        assert np.all(vel[:, rho < DENSITY_FLOOR * rho.max()] == 0)


def test_iteration_limit_returns_the_last_iterate_unconverged():
    problem = _problem("translate", 32, 16)
    result = ProximalSolver(max_iterations=5)(problem)
    assert not result.converged and result.status == "max_iterations"
    assert np.isfinite(result.squared_distance)
    np.testing.assert_allclose(result.density.reshape(17, -1).sum(axis=1) * problem.grid.cell_volume, 1.0, atol=1e-6)
    result = IpoptSolver(max_iterations=3)(_problem("translate", 8, 4))
    assert not result.converged and np.isfinite(result.squared_distance)


def test_ipopt_time_limit_is_per_call_and_reported():
    """The cached IPOPT instance does not carry the time limit (a distinct limit would
    build it again); a solve stopped by it says so."""
    from ocp.geodesic.ipopt import _solver

    problem = _problem("translate", 8, 4)
    full = IpoptSolver(time_limit=60.0)(problem)
    builds = _solver.cache_info().misses  # not currsize: a full cache builds without growing
    stopped = IpoptSolver(time_limit=1e-9)(problem)
    assert _solver.cache_info().misses == builds
    assert not stopped.converged and stopped.status == "Maximum_WallTime_Exceeded"
    again = IpoptSolver(time_limit=30.0)(problem)
    assert again.converged and _solver.cache_info().misses == builds
    np.testing.assert_allclose(again.squared_distance, full.squared_distance, rtol=1e-10)


def test_progress_is_reported():
    seen = []
    ProximalSolver()(_problem("translate", 16, 8), progress=seen.append)
    assert seen and all(b.iteration > a.iteration for a, b in pairwise(seen))
    seen = []
    IpoptSolver()(_problem("translate", 8, 4), progress=seen.append)
    assert len(seen) > 3


def test_one_time_step_is_refused():
    """T = 1 leaves no density free (the continuity equation alone fixes m): refused, not
    solved wrongly."""
    from ocp.errors import DomainError

    grid, a, b = geodesic_case("translate", 8, 1)
    with pytest.raises(DomainError, match="at least 2"):
        BenamouBrenierProblem(grid, a, b, 1)


def test_a_density_to_itself_is_the_constant_path_at_once():
    from ocp.geodesic import ProximalSolver

    grid = Grid((0.0, 0.0), (1.0, 1.0), (16, 16))
    f = np.zeros(grid.shape)
    f[3, 4], f[10, 12] = 0.25, 0.75  # concentrated: two point masses
    result = ProximalSolver()(BenamouBrenierProblem(grid, f, f, 8))
    assert result.converged and result.iterations == 0 and result.squared_distance == 0.0
    frame = result.frame(0.5)
    np.testing.assert_allclose(frame.density, f / (f.sum() * np.prod(grid.spacing)), rtol=1e-12)
    assert np.abs(frame.velocity).max() == 0.0


def test_the_change_of_w2_is_not_zero_where_w2_turns():
    """The stopping test's change of W²: at a turn of W² (a rise, then a steady fall by 2·10⁻³
    per check, as from the static start on a Duffing horizon) the last change alone is small,
    the windowed one is not; a steady creep below the tolerance passes; so does nothing else."""
    from ocp.geodesic.proximal import _change

    rise = [0.006958, 0.007120, 0.007190, 0.007223, 0.007218, 0.007219]  # measured, [t7, t8]
    assert abs(rise[-1] - rise[-2]) / rise[-1] < 3e-4  # the one-check test would stop here
    assert _change(rise, 3, 1e-12) > 3e-4
    creep = [1.0 - 1e-4 * k for k in range(6)]
    np.testing.assert_allclose(_change(creep, 3, 1e-12), 1e-4, rtol=1e-3)
    assert _change(creep[:3], 3, 1e-12) == np.inf  # fewer checks than the window
    # an oscillation whose mean change is small still fails on its last change
    assert _change([1.0, 1.01, 1.0, 1.01, 1.0], 3, 1e-12) > 3e-4


def test_the_static_start_reaches_the_same_optimum_in_fewer_iterations():
    """Started on the fine grid from the static engine's geodesic (what identify does), the
    splitting meets the exact optimum of the discretisation (IPOPT) where mass moves by less
    than a cell, in a third of the coarse-to-fine start's iterations, and the LP on a bench case."""
    from tests.references import grid_lp

    grid = Grid((0.0, 0.0), (1.0, 1.0), (16, 16))
    x = grid.centres

    def bump(cx):
        return np.exp(-((x[:, 0] - cx) ** 2 + (x[:, 1] - 0.5) ** 2) / (2 * 0.12**2)).reshape(16, 16)

    problem = BenamouBrenierProblem(grid, bump(0.45), bump(0.52), 8)
    exact = IpoptSolver()(problem)
    cold = ProximalSolver(start="linear")(problem)
    warm = ProximalSolver(start="static")(problem)
    splitting = warm.iterations - StaticSolver()(problem).iterations  # (the count includes the static solve's)
    assert warm.converged and splitting * 3 <= cold.iterations
    np.testing.assert_allclose(warm.squared_distance, exact.squared_distance, rtol=5e-3)
    grid, a, b = geodesic_case("translate", 32)
    warm = ProximalSolver(start="static")(BenamouBrenierProblem(grid, a, b, 16))
    np.testing.assert_allclose(warm.squared_distance, grid_lp(grid, a, b), rtol=1e-2)


def test_the_default_start_is_the_fine_static_geodesic_with_the_coarse_levels_dual():
    """A plain problem is solved on the level below the finest from its static geodesic, then on
    the finest from the finest's static geodesic with that level's dual: on the bench's cases at
    32²×16, sharp edges included, it meets the exact LP as the linear start on every level does,
    in fewer iterations (the static solves' counted) than the coarse static start alone, which
    takes fewer than the linear one; an unknown start is refused."""
    for name in ("translate", "split", "disk_ring"):
        grid, a, b = geodesic_case(name, 32)
        problem = BenamouBrenierProblem(grid, a, b, 16)
        runs = [ProximalSolver(start=s)(problem) for s in ("static_dual", "coarse_static", "linear")]
        assert ProximalSolver().start == "static_dual" and all(r.converged for r in runs)
        assert runs[0].iterations < runs[1].iterations < runs[2].iterations
        for r in runs:
            np.testing.assert_allclose(r.squared_distance, grid_lp(grid, a, b), rtol=1e-2)
    with pytest.raises(ValueError, match="start must be one of"):
        ProximalSolver(start="cold")
    # a grid with one cell along an axis, which the static engine refuses, starts linear
    grid = Grid((0.0, 0.0), (1.0, 1.0), (1, 32))
    x = grid.axes()[1]
    a, b = (np.exp(-((x - c) ** 2) / 0.005)[None] for c in (0.3, 0.6))
    problem = BenamouBrenierProblem(grid, a / a.sum() * 32, b / b.sum() * 32, 16)
    assert ProximalSolver()(problem).squared_distance == ProximalSolver(start="linear")(problem).squared_distance


def test_the_fine_start_keeps_the_prolonged_states_dual_and_takes_the_static_primal():
    """The finest level's start: a DR state w whose primal z = prox_γG₁(w) (z_U divergence-free,
    z_V the energy's prox) is replaced by the static start's state, w − z kept."""
    from ocp.geodesic.proximal import _static_start, _with_static_primal

    grid, a, b = geodesic_case("disk_ring", 16)
    problem = BenamouBrenierProblem(grid, a, b, 8)
    disc = Staggered.of(problem)
    (U, V), _ = _static_start(problem, float("inf"))
    g = rng(3)
    wU = [u.copy() for u in U]
    for v, u in enumerate(wU):  # the interior faces (the projection keeps the boundary values)
        inner = np.moveaxis(u, 0 if v == 0 else v, 0)[1:-1]
        inner += 0.1 * g.standard_normal(inner.shape)
    wV = V + 0.1 * g.standard_normal(V.shape)
    zU, zV = disc.project_continuity(wU), prox_energy(wV, 2.0)
    np.testing.assert_allclose(disc.divergence(zU), 0.0, atol=1e-9)
    dual = [w - z for w, z in zip([*wU, wV], [*zU, zV], strict=True)]
    (sU, sV), iterations = _with_static_primal(([u.copy() for u in wU], wV.copy()), problem, 2.0, float("inf"))
    assert iterations == StaticSolver()(problem).iterations
    for got, static, kept in zip([*sU, sV], [*U, V], dual, strict=True):
        np.testing.assert_allclose(got - static, kept, atol=1e-12)


def test_the_static_starts_frames_computed_on_threads_are_the_static_geodesics():
    """The static start computes its displacement frames on the solve's threads (each frame's
    pushes in a thread of its own): on two threads its densities on the time faces are the static
    geodesic's frames k/T, normalised, in order, with the given ends."""
    import numba

    from ocp.geodesic.proximal import _static_start

    grid, a, b = geodesic_case("disk_ring", 12, 3)
    problem = BenamouBrenierProblem(grid, a, b, 6)
    disc = Staggered.of(problem)
    static = StaticSolver()(problem)
    expected = [disc.normalise(problem.source)] + [disc.normalise(static.density_at(k / 6)) for k in range(1, 6)]
    expected.append(disc.normalise(problem.target))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(2)
        (U, _), _ = _static_start(problem, float("inf"))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_allclose(U[0], np.stack(expected), rtol=1e-12, atol=1e-15)
    assert len(U) == 4 and all(np.abs(m).max() > 0 for m in U[1:])
