"""The static engine (ocp.static): the back-and-forth method against independent references —
brute-force Legendre transforms, the Gaussian closed forms (Bures, McCann), POT's exact LP on
the cell centres, the 1-D quantile formula, and the proximal Benamou–Brenier solver."""

from __future__ import annotations

import numpy as np
import ot
import pytest

from ocp.core.grid import Grid, gaussian_on_grid
from ocp.static import StaticSolver, StaticTransportProblem, kernels
from ocp.static.bfm import _Grid
from ocp.transport.gaussian import Gaussian, brenier_map, bures_squared, mccann
from tests.cases import GEODESIC_CASES, geodesic_case
from tests.factories import rng
from tests.references import grid_lp, piecewise_constant_w2_1d


def _moments(grid: Grid, rho: np.ndarray):
    w = rho.ravel() * grid.cell_volume
    x = grid.centres
    m = w @ x
    return m, (x - m).T * w @ (x - m)


@pytest.mark.parametrize("shape", [(40,), (7, 9), (5, 6, 4)])
def test_legendre_transform_is_the_brute_force_maximum(shape):
    grid = Grid((-1.0,) * len(shape), tuple(1.0 + 0.5 * a for a in range(len(shape))), shape)
    g = _Grid(grid)
    u = rng(3).normal(size=shape) + 2 * g.half_sq
    x = grid.centres
    brute = np.max(x @ x.T - u.ravel()[None, :], axis=1).reshape(shape)
    np.testing.assert_allclose(g.conjugate(u), brute, atol=1e-13)


def test_push_by_the_identity_is_exact_and_every_push_conserves_mass():
    grid = Grid((-1.0, -2.0), (2.0, 1.0), (9, 12))
    g = _Grid(grid)
    mu = rng(1).random(g.shape)
    np.testing.assert_allclose(g.push(mu, g.corner_map(g.half_sq)), mu, atol=1e-13)
    stretch = 1.7 * g.half_sq + 0.05 * np.sin(3 * g.x[0]) * np.cos(2 * g.x[1])  # convex, stretches cells
    for s in (0.3, 1.0):
        rho = g.push(mu, g.corner_map(stretch), s)
        assert rho.min() >= 0
        np.testing.assert_allclose(g.integral(rho), g.integral(mu), rtol=1e-13)


def test_the_2d_push_kernel_is_the_general_one():
    grid = Grid((-1.0, -2.0), (2.0, 1.0), (11, 8))
    g = _Grid(grid)
    mu = rng(2).random(g.shape) * g.cell
    corners = g.corner_map(1.4 * g.half_sq + 0.03 * np.cos(4 * g.x[0] + g.x[1])).reshape(2, -1)
    out = []
    for kernel, threads in ((kernels.push, ()), (kernels.push_banded, (1,)), (kernels.push_banded, (3,))):
        rho, mom = np.zeros(mu.size), np.zeros((2, mu.size))
        kernel(mu.ravel(), corners, g.shape_arr, g.lower, g.spacing, 0.4, 32, rho, mom, True, *threads)
        out.append((rho, mom))
    for rho, mom in out[1:]:  # one band of rows, and three summed
        np.testing.assert_allclose(rho, out[0][0], atol=1e-15)
        np.testing.assert_allclose(mom, out[0][1], atol=1e-15)


def test_the_3d_push_kernel_is_the_general_one():
    """Written out for d = 3: the general kernel's deposits, on a map that stretches cells over
    several (sub-cells) and pushes mass against the box's faces (clamped)."""
    grid = Grid((-1.0, -2.0, 0.0), (2.0, 1.0, 1.5), (7, 6, 5))
    g = _Grid(grid)
    mu = rng(4).random(g.shape) * g.cell
    stretch = 2.2 * g.half_sq + 0.04 * np.cos(3 * g.x[0] + g.x[1] - 2 * g.x[2])
    corners = g.corner_map(stretch).reshape(3, -1)
    for s in (0.4, 1.0):
        out = []
        for kernel, threads in ((kernels.push, ()), (kernels.push_banded, (1,)), (kernels.push_banded, (3,))):
            rho, mom = np.zeros(mu.size), np.zeros((3, mu.size))
            kernel(mu.ravel(), corners, g.shape_arr, g.lower, g.spacing, s, 32, rho, mom, True, *threads)
            out.append((rho, mom))
        for rho, mom in out[1:]:  # one band of slabs, and three summed
            np.testing.assert_allclose(rho, out[0][0], rtol=1e-13, atol=1e-16)
            np.testing.assert_allclose(mom, out[0][1], rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(out[0][0].sum(), mu.sum(), rtol=1e-13)


# -- Gaussian → Gaussian on 256²: the closed forms ------------------------------------------------


@pytest.fixture(scope="module")
def gaussians_256():
    grid = Grid((-4.0, -4.0), (4.0, 4.0), (256, 256))
    a = Gaussian(np.array([-0.8, 0.3]), np.array([[0.6, 0.25], [0.25, 0.35]]))
    b = Gaussian(np.array([0.9, -0.4]), np.array([[0.3, -0.15], [-0.15, 0.8]]))
    mu, nu = gaussian_on_grid(a.mean, a.cov, grid).values, gaussian_on_grid(b.mean, b.cov, grid).values
    return grid, a, b, StaticSolver()(StaticTransportProblem(grid, mu, nu))


def test_gaussians_w2_within_0_3_percent_of_bures(gaussians_256):
    _grid, a, b, r = gaussians_256
    assert r.converged
    np.testing.assert_allclose(r.squared_distance, bures_squared(a, b), rtol=3e-3)


def test_gaussians_map_within_one_cell_of_the_affine_brenier_map_in_the_bulk(gaussians_256):
    grid, a, b, r = gaussians_256
    affine = brenier_map(a, b)
    x = grid.centres
    diff = x - a.mean
    bulk = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(a.cov), diff) <= 4.0  # within 2σ
    exact = x[bulk] @ affine.matrix.T + affine.offset
    got = r.map.reshape(2, -1).T[bulk]
    error_in_cells = np.abs(got - exact) / grid.spacing
    assert error_in_cells.max() <= 1.0
    assert np.median(error_in_cells) <= 0.1


@pytest.mark.parametrize("s", [0.25, 0.5, 0.75])
def test_gaussian_interpolant_is_mccanns_and_w_is_linear_in_s(gaussians_256, s):
    """ρ(s)'s moments against McCann's interpolant, and W(ρ₀, ρ(s)) = s W (by Bures between the
    gridded densities' moments: exact for the Gaussians they are, up to truncation)."""
    grid, a, b, r = gaussians_256
    rho = r.density_at(s)
    np.testing.assert_allclose(rho.sum() * grid.cell_volume, 1.0, atol=1e-6)
    m, c = _moments(grid, rho)
    affine = brenier_map(a, b)
    expected = mccann(a, affine.matrix, b.mean, s)
    np.testing.assert_allclose(m, expected.mean, atol=0.5 * grid.spacing.min())
    np.testing.assert_allclose(c, expected.cov, atol=0.02 * np.abs(expected.cov).max())
    m0, c0 = _moments(grid, r.problem.source)
    w_s = np.sqrt(bures_squared(Gaussian(m0, c0), Gaussian(m, c)))
    np.testing.assert_allclose(w_s, s * np.sqrt(bures_squared(a, b)), rtol=1e-2)


# -- against the exact LP: zero densities, disjoint supports ---------------------------------------


@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_w2_within_0_5_percent_of_the_lp_at_32(name):
    grid, a, b = geodesic_case(name, 32)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    assert r.converged
    exact = grid_lp(grid, a, b)
    np.testing.assert_allclose(r.squared_distance, exact, rtol=5e-3)
    assert r.squared_distance <= exact * (1 + 1e-9)  # conjugate potentials are dual-feasible for the LP


@pytest.mark.slow
@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_w2_within_0_5_percent_of_the_lp_at_64(name):
    grid, a, b = geodesic_case(name, 64)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    exact = grid_lp(grid, a, b)
    np.testing.assert_allclose(r.squared_distance, exact, rtol=5e-3)
    assert r.squared_distance <= exact * (1 + 1e-9)


@pytest.mark.parametrize("name", ["split", "disk_ring"])
def test_mass_goes_where_the_target_is_across_gaps(name):
    """One bump → two, disk → ring: T at the cell centres sends the source's mass into the
    target's support (within a cell of it) but for the cells within about a cell of the map's jump
    (between the bumps; the disk's centre), where it averages across the jump — an O(h) share of
    the mass (measured 6 / 3.4 / 1.8 % for split at 48² / 96² / 192², disk → ring 4.2 / 2.1 / 2.4 %);
    and the interpolant keeps unit mass at every s."""
    from scipy.ndimage import binary_dilation

    grid, a, b = geodesic_case(name, 96)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    support = binary_dilation(b > 1e-3 * b.max())
    images = r.map.reshape(2, -1).T
    cells = np.clip(np.floor((images - grid.lower) / grid.spacing).astype(int), 0, 95)
    landed = support[cells[:, 0], cells[:, 1]]
    mass = a.ravel() / a.sum()
    assert mass[landed].sum() > 0.96
    for s in (0.25, 0.5, 0.75, 1.0):
        np.testing.assert_allclose(r.density_at(s).sum() * grid.cell_volume, 1.0, rtol=1e-12)


@pytest.mark.parametrize("name", GEODESIC_CASES)
def test_1d_w2_matches_the_quantile_formula(name):
    grid, a, b = geodesic_case(name, 256, d=1)
    x = grid.axes()[0]
    exact = float(ot.wasserstein_1d(x, x, a.ravel() / a.sum(), b.ravel() / b.sum(), p=2))
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    np.testing.assert_allclose(r.squared_distance, exact, rtol=1e-3)
    assert r.squared_distance <= exact * (1 + 1e-9)


def _separable_subcell_pair():
    """Product densities, constant on each cell, whose mass moves by about a cell: W₂² of a
    product pair is the sum of its factors' 1-D W₂² (the product of the monotone maps is the
    Brenier map), exactly computable for piecewise-constant factors."""
    grid = Grid((-1.0, -1.0), (1.0, 1.0), (32, 32))
    edges = [np.linspace(-1.0, 1.0, 33)] * 2
    r = rng(7)
    factors = []
    for _ in range(2):
        p = np.zeros(32)
        p[10:20] = 0.5 + r.random(10)
        q = np.roll(p, 1) * (0.8 + 0.4 * r.random(32))  # a cell over, reshaped
        q[8] = 0.7  # and a little mass where p has none
        factors.append((p, q))
    (p1, q1), (p2, q2) = factors
    exact = sum(piecewise_constant_w2_1d(e, p, q) for e, (p, q) in zip(edges, factors, strict=True))
    return grid, np.outer(p1, p2), np.outer(q1, q2), exact


def test_where_mass_moves_about_a_cell_the_refined_solve_is_the_piecewise_constant_w2():
    """On the grid itself W₂² is biased by ≈ 0.2 h² (here +11 %, the cell-centre LP +17 %); the sub-cells the solver
    chooses bring it within 1 % of the exact value of the piecewise-constant densities, and the
    result is back on the problem's grid: maps, potentials and frames of its shape, masses kept."""
    grid, mu, nu, exact = _separable_subcell_pair()
    coarse = StaticSolver(subcells=1)(StaticTransportProblem(grid, mu, nu))
    refined = StaticSolver()(StaticTransportProblem(grid, mu, nu))
    assert coarse.subcells == 1 and refined.subcells > 1
    assert coarse.squared_distance > 1.05 * exact  # what the refinement is for
    np.testing.assert_allclose(refined.squared_distance, exact, rtol=1e-2)
    assert refined.map.shape == (2, 32, 32) and refined.source_potential.shape == (32, 32)
    assert refined.converged
    for s in (0.0, 0.3, 1.0):
        f = refined.frame(s)
        assert f.density.shape == (32, 32) and f.velocity.shape == (2, 32, 32)
        np.testing.assert_allclose(f.density.sum() * grid.cell_volume, 1.0, rtol=1e-12)
    np.testing.assert_allclose(refined.frame(0.0).density, refined.problem.source, rtol=1e-12)
    np.testing.assert_allclose(refined.frame(1.0).density, refined.problem.target, rtol=1e-12)
    assert refined.residual < 0.5 * coarse.residual  # the push-forward's mismatch on the problem's grid
    # and it converges with the sub-cells (k = 5 chosen: +0.38 %; k = 16: +0.04 %)
    finest = StaticSolver(subcells=16)(StaticTransportProblem(grid, mu, nu))
    np.testing.assert_allclose(finest.squared_distance, exact, rtol=1e-3)


def test_3d_w2_within_1_percent_of_the_lp():
    grid, a, b = geodesic_case("rescale", 12, d=3)
    # on the cell centres, as the LP (at 12³ the solver would refine into 2³ sub-cells: −1.3 %)
    r = StaticSolver(subcells=1)(StaticTransportProblem(grid, a, b))
    exact = grid_lp(grid, a, b)
    np.testing.assert_allclose(r.squared_distance, exact, rtol=1e-2)
    assert r.squared_distance <= exact * (1 + 1e-9)


def test_static_and_proximal_midpoints_agree():
    """W²(static ρ(½), proximal ρ(½)) within 1 % of W² — two different discretisations of the
    same geodesic (the exact LP between the two midpoints)."""
    from ocp.geodesic import BenamouBrenierProblem, ProximalSolver

    grid, a, b = geodesic_case("translate", 32)
    static = StaticSolver()(StaticTransportProblem(grid, a, b))
    dynamic = ProximalSolver()(BenamouBrenierProblem(grid, a, b, 16))
    between = grid_lp(grid, static.density_at(0.5), np.maximum(dynamic.density_at(0.5), 0))
    assert between <= 1e-2 * static.squared_distance


def test_samples_moved_by_the_velocity_field_land_where_the_map_sends_them():
    """Integrate dx/ds = v(x, s) (RK4 over 32 steps, v bilinear in space and linear between 17
    frames) from points in the source's bulk: they end within a cell of T(x) on average."""
    from scipy.interpolate import RegularGridInterpolator

    grid, a, b = geodesic_case("rescale", 64)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    frames = np.linspace(0, 1, 17)
    fields = [r.frame(s).velocity for s in frames]
    interps = [
        [RegularGridInterpolator(grid.axes(), f[k], bounds_error=False, fill_value=None) for k in range(2)]
        for f in fields
    ]

    def v(x, s):
        i = min(int(s * 16), 15)
        w = s * 16 - i
        return np.stack([(1 - w) * interps[i][k](x) + w * interps[i + 1][k](x) for k in range(2)], axis=1)

    x0 = rng(5).normal([0.3, 0.3], 0.04, size=(200, 2))
    x, h = x0.copy(), 1 / 32
    for k in range(32):
        s = k * h
        k1 = v(x, s)
        k2 = v(x + h / 2 * k1, s + h / 2)
        k3 = v(x + h / 2 * k2, s + h / 2)
        k4 = v(x + h * k3, s + h)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    error = np.linalg.norm(x - r.evaluate(x0), axis=1) / grid.spacing[0]
    assert error.mean() < 1.0


def test_evaluate_interpolates_inside_and_clamps_outside():
    grid, a, b = geodesic_case("translate", 32)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    centres = grid.centres[:5]
    np.testing.assert_allclose(r.evaluate(centres), r.map.reshape(2, -1).T[:5], atol=1e-12)
    far = np.array([[5.0, 0.5], [-3.0, 0.5]])
    edge = np.array([[grid.axes()[0][-1], 0.5], [grid.axes()[0][0], 0.5]])  # their nearest points of the box
    np.testing.assert_allclose(r.evaluate(far), r.evaluate(edge), atol=1e-12)
    images = r.evaluate(far)
    assert np.all((images >= 0) & (images <= 1))  # never leaves the box
    assert (images[0] - images[1]) @ (far[0] - far[1]) >= 0  # monotone along the line


def test_a_stopped_solve_returns_its_best_iterate_unconverged():
    grid, a, b = geodesic_case("split", 32)
    r = StaticSolver(max_iterations=2, coarsest=32)(StaticTransportProblem(grid, a, b))
    assert not r.converged and r.status == "max_iterations" and r.iterations == 2
    assert np.isfinite(r.squared_distance) and r.squared_distance > 0
    r = StaticSolver(time_limit=1e-9, coarsest=32)(StaticTransportProblem(grid, a, b))
    assert not r.converged and r.status == "time_limit" and r.iterations == 1


def test_progress_is_reported_on_the_finest_level():
    seen = []
    grid, a, b = geodesic_case("split", 64)
    r = StaticSolver()(StaticTransportProblem(grid, a, b), progress=seen.append)
    assert seen and seen[-1].iteration == r.iterations
    assert all(np.isfinite(p.squared_distance) for p in seen)


def test_a_grid_with_one_cell_along_an_axis_is_refused():
    from ocp.errors import DomainError

    grid = Grid((0.0, 0.0), (1.0, 1.0), (16, 1))
    with pytest.raises(DomainError, match="at least 2 cells"):
        StaticSolver()(StaticTransportProblem(grid, np.ones((16, 1)), np.ones((16, 1))))


@pytest.mark.parametrize("cells", [1, 3, 13])
def test_a_shift_by_whole_cells_is_not_refined_and_costs_its_shift_squared(cells):
    """Where mass moves by whole cells the grid has no bias: the sub-cell probe sees W² would not
    drop and the solve stays on the problem's grid (a one-cell shift once paid a 512² solve)."""
    grid, a = _shifted(64, 0)
    _, b = _shifted(64, cells)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    assert r.subcells == 1
    np.testing.assert_allclose(r.squared_distance, (cells / 64) ** 2, rtol=1e-3)
    same = StaticSolver()(StaticTransportProblem(grid, a, a))
    assert abs(same.squared_distance) <= 1e-12


def test_a_fractional_shift_is_still_refined():
    grid, a = _shifted(32, 0)
    _, b = _shifted(32, 0.5)
    r = StaticSolver()(StaticTransportProblem(grid, a, b))
    assert r.subcells > 1  # the bias of half a cell is most of W² here
    np.testing.assert_allclose(r.squared_distance, (0.5 / 32) ** 2, rtol=0.02)


def test_coarse_to_fine_agrees_with_one_level():
    grid, a, b = geodesic_case("split", 256)
    levels = StaticSolver()(StaticTransportProblem(grid, a, b))  # 256² and up: from 64² by default
    one = StaticSolver(coarsest=None)(StaticTransportProblem(grid, a, b))
    np.testing.assert_allclose(levels.squared_distance, one.squared_distance, rtol=5e-4)
    assert levels.iterations > one.iterations / 2  # the coarse levels' iterations are counted too


def _shifted(n: int, cells: float):
    grid = Grid((0.0, 0.0), (1.0, 1.0), (n, n))
    x = grid.centres
    dx = cells / n
    return grid, (
        np.exp(-np.sum((x - [0.3 + dx, 0.4]) ** 2, axis=1) / (2 * 0.06**2))
        + 0.7 * np.exp(-np.sum((x - [0.45 + dx, 0.65]) ** 2, axis=1) / (2 * 0.05**2))
    ).reshape(grid.shape)
