"""Brenier maps on grids (ocp.maps): every method against the closed form, the exact LP and each
other; the push-forward, the frames and the evaluation rule every grid map shares."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from ocp import maps
from ocp.core.grid import Grid, gaussian_on_grid
from ocp.core.grid_map import deposit, evaluate_on_grid
from ocp.maps.monge_ampere import MongeAmpereSolver, dual_squared_distance
from ocp.static import StaticTransportProblem
from ocp.transport.gaussian import bures_squared
from tests.cases import MAP_SOURCE, MAP_TARGET, affine_map_error_cells, gaussian_map_case, geodesic_case
from tests.references import piecewise_constant_w2_1d, pushforward_lp

G0, G1 = MAP_SOURCE, MAP_TARGET
pytestmark = pytest.mark.xdist_group("maps")  # on one worker: the 48² LPs below are solved once


def gaussian_pair(n: int) -> StaticTransportProblem:
    return StaticTransportProblem(*gaussian_map_case(n))


@functools.cache
def kinked(case: str):
    """The 48² bench case ``case``, its exact LP's map and its static map, solved once per worker
    (three tests compare against them; the module runs on one xdist worker)."""
    problem = StaticTransportProblem(*geodesic_case(case, 48))
    return problem, maps.solve(problem, "lp"), maps.solve(problem, "static")


@functools.cache
def lp_pushforward(case: str) -> float:
    """How far the exact LP's own map pushes the source from the target, over W² (48²)."""
    problem, lp, _ = kinked(case)
    return pushforward_lp(problem, lp.images) / lp.squared_distance


def bulk_error_in_cells(problem, result) -> float:
    return affine_map_error_cells(problem.grid, result.images)


@pytest.mark.parametrize(
    "method, n",
    [("static", 64), ("monge_ampere", 64), ("lp", 48)],  # lp at 64²: 4096² cells, 12 s; at 48² +0.5 %
)
def test_gaussian_maps_match_the_affine_map_and_the_bures_distance(method, n):
    problem = gaussian_pair(n)
    r = maps.solve(problem, method)
    assert r.converged, r.status
    np.testing.assert_allclose(r.squared_distance, bures_squared(G0, G1), rtol=0.01)
    assert bulk_error_in_cells(problem, r) <= 2.0


def test_monge_ampere_converges_with_the_grid():
    """Newton on the Monge–Ampère equation: W² and the map approach the closed form as h → 0
    (with a floor of 1e-6, below the default's bias)."""
    errors = []
    for n in (32, 64, 128):
        problem = gaussian_pair(n)
        r = MongeAmpereSolver(floor=1e-6)(problem)
        assert r.converged and r.continuation == 1.0
        errors.append(abs(r.squared_distance / bures_squared(G0, G1) - 1))
        assert bulk_error_in_cells(problem, r) < 0.1
    assert errors[2] < errors[0] and errors[2] < 1e-3
    # the potential is convex and its gradient is the map (centred differences in the interior)
    u = r.potential
    h = problem.grid.spacing[0]
    np.testing.assert_allclose((u[2:, 1:-1] - u[:-2, 1:-1]) / (2 * h), r.images[0][1:-1, 1:-1], atol=1e-9)


@pytest.mark.parametrize("case", ["split", "disk_ring"])
def test_lp_and_static_agree_on_disjoint_supports_at_48_squared(case):
    """W² within 1 % of the LP's, and the LP's map pushes the source to within 1 % of W² of the
    target — or, where the optimal plan splits cells (one bump into two), as close as a map of the
    cells can: the exact LP's own barycentric map misses the split target by 2.6 % of W² at 48²
    (3.6 % at 32², 1.8 % at 64²)."""
    _, lp, static = kinked(case)
    np.testing.assert_allclose(static.squared_distance, lp.squared_distance, rtol=0.01)
    assert lp.primal_squared_distance <= lp.squared_distance * (1 + 1e-9)  # projection shortens moves
    lp_push = lp_pushforward(case)
    assert lp_push < (0.03 if case == "split" else 0.01)


@pytest.mark.parametrize("case", ["split", "disk_ring"])
def test_the_static_map_pushes_as_well_as_the_grid_allows(case):
    """Within 1 % of W² of the target, or twice what the exact LP's own map achieves (split).
    (The map on a cell is its mean over 2² sub-cells; its value at the centre sent 1.10 % of W²
    of the ring's mass into the hole.)"""
    problem, _, static = kinked(case)
    lp_push = lp_pushforward(case)
    assert pushforward_lp(problem, static.images) / static.squared_distance < max(2 * lp_push, 0.01)


@pytest.mark.parametrize("case", ["split", "disk_ring"])
def test_monge_ampere_agrees_with_the_lp_where_the_map_has_a_kink(case):
    """One bump into two (a ridge), disk → ring (a cone): the monotone scheme converges, its W² —
    the dual value at its potential, a lower bound of the cell masses' W² — within 1 % of the
    LP's. The map at the centres misses the ring by less than 1 % of W² (0.81 % measured; 1.46 %
    with centred differences, which send the cells around the cone's tip into the hole). On split
    the item is ill-posed: the LP's own map misses by 2.6 %, sending each cell of the ridge, whole,
    to one side or the other, which no map continuous off the ridge does; there the bound is twice the
    LP's (3.78 % measured)."""
    problem, lp, _ = kinked(case)
    r = maps.solve(problem, "monge_ampere")
    assert r.converged and r.continuation == 1.0 and r.scheme == "monotone", (r.status, r.scheme)
    np.testing.assert_allclose(r.squared_distance, lp.squared_distance, rtol=0.01)
    assert r.squared_distance <= lp.squared_distance * (1 + 1e-9)
    assert r.energy_change > 0.02  # the centres on the kink are sent into the gap: ∫|T − x|² undercounts
    push = pushforward_lp(problem, r.images) / lp.squared_distance
    if case == "disk_ring":
        assert push < 0.01, push
    else:
        assert push < 2 * lp_pushforward(case), push


def test_monge_ampere_says_when_it_ran_out():
    r = MongeAmpereSolver(max_iterations=10)(StaticTransportProblem(*geodesic_case("disk_ring", 48)))
    assert not r.converged and r.status == "max_iterations" and r.continuation < 1.0
    assert np.all(np.isfinite(r.images))


def test_monge_ampere_keeps_the_centred_scheme_where_the_map_is_smooth():
    r = maps.solve(gaussian_pair(32), "monge_ampere")
    assert r.converged and r.scheme == "centred"
    assert r.energy_change < 1e-12  # W² is the map's own ∫|T − x|² dρ₀


def test_the_dual_value_of_any_potential_bounds_the_cell_masses_w2_from_below():
    problem = StaticTransportProblem(*geodesic_case("split", 16))
    lp = maps.solve(problem, "lp").squared_distance
    x = problem.grid.centres
    rng = np.random.default_rng(3)
    for u in (0.5 * np.sum(x**2, axis=1), rng.normal(size=len(x)), 0.5 * np.sum((x - 0.1) ** 2, axis=1)):
        assert dual_squared_distance(problem, u.reshape(problem.grid.shape)) <= lp * (1 + 1e-12)
    # at an optimal potential it is the LP's value: the identity between equal measures
    same = StaticTransportProblem(problem.grid, problem.source, problem.source)
    u = 0.5 * np.sum(x**2, axis=1).reshape(problem.grid.shape)
    np.testing.assert_allclose(dual_squared_distance(same, u), 0.0, atol=1e-14)


def test_lp_defines_the_map_on_empty_cells_by_its_dual():
    """Cells without source mass get the c-transform's image: a target centre, monotone."""
    grid, a, b = geodesic_case("disk_ring", 32)
    r = maps.solve(StaticTransportProblem(grid, a, b), "lp")
    images = r.images.reshape(2, -1).T
    empty = a.ravel() == 0
    target_cells = {tuple(c) for c in np.round(grid.centres[b.ravel() > 0], 12)}
    assert all(tuple(p) in target_cells for p in np.round(images[empty], 12))
    x = grid.centres
    i, j = np.random.default_rng(0).integers(0, len(x), size=(2, 2000))
    assert np.all(np.sum((images[i] - images[j]) * (x[i] - x[j]), axis=1) >= -1e-12)  # monotone


def test_pushforward_and_frames_conserve_mass_and_end_at_the_densities():
    problem = gaussian_pair(32)
    r = maps.solve(problem, "monge_ampere")
    cell = problem.grid.cell_volume
    for s in (0.0, 0.25, 0.5, 1.0):
        rho = r.frame(s).density
        assert rho.min() >= 0
        np.testing.assert_allclose(rho.sum() * cell, 1.0, rtol=1e-12)
    np.testing.assert_allclose(r.frame(0.0).density, problem.source)
    np.testing.assert_allclose(r.frame(1.0).density, problem.target)
    # the mean of the interpolant moves on the straight line between the means
    mid = r.frame(0.5).density.ravel() * cell
    np.testing.assert_allclose(mid @ problem.grid.centres, 0.5 * (G0.mean + G1.mean), atol=0.01)
    assert r.residual < 0.02  # the push-forward's total variation from the target


def test_deposit_is_multilinear_and_conserves_mass():
    grid = Grid((0.0,), (1.0,), (4,))  # centres 0.125, 0.375, 0.625, 0.875
    rho = deposit(grid, np.array([[0.25], [0.0], [2.0]]), np.array([1.0, 1.0, 2.0]))
    np.testing.assert_allclose(rho * grid.cell_volume, [1.5, 0.5, 0.0, 2.0])


def test_evaluation_interpolates_between_centres_and_clamps_outside_the_box():
    grid = Grid((0.0, 0.0), (1.0, 2.0), (2, 2))  # centres x ∈ {0.25, 0.75}, y ∈ {0.5, 1.5}
    images = np.array([[[0.0, 1.0], [2.0, 3.0]], [[5.0, 5.0], [7.0, 9.0]]])
    points = np.array([[0.5, 1.0], [0.25, 0.5], [-3.0, 1.5], [0.5, 10.0]])
    np.testing.assert_allclose(
        evaluate_on_grid(grid, images, points),
        [[1.5, 6.5], [0.0, 5.0], [1.0, 5.0], [2.0, 7.0]],
    )


def test_monge_ampere_on_oblong_cells_is_as_accurate_as_on_square_ones():
    """The Gaussian pair on 48 × 32 cells of [−1, 1]² (h₁ ≠ h₂): W² and the map as on 64² square
    cells (−0.30 % and 0.016 cells measured; square 32²: −0.26 %, 0.010)."""
    grid = Grid((-1.0, -1.0), (1.0, 1.0), (48, 32))
    problem = StaticTransportProblem(
        grid,
        *(gaussian_on_grid(g.mean, g.cov, grid).values for g in (G0, G1)),
    )
    r = maps.solve(problem, "monge_ampere")
    assert r.converged and r.scheme == "centred", (r.status, r.scheme)
    np.testing.assert_allclose(r.squared_distance, bures_squared(G0, G1), rtol=0.005)
    assert bulk_error_in_cells(problem, r) <= 0.1
    square = maps.solve(gaussian_pair(32), "monge_ampere")
    np.testing.assert_allclose(r.squared_distance, square.squared_distance, rtol=0.002)


def test_monge_ampere_in_1d_is_the_quantile_map():
    """A bump into two on [0, 1] (200 cells) against the exact W² of the piecewise-constant
    densities (their quantile functions): within the floor's bias (−0.14 % measured)."""
    grid = Grid((0.0,), (1.0,), (200,))
    x = grid.axes()[0]
    a = np.exp(-0.5 * ((x - 0.3) / 0.05) ** 2)
    b = np.exp(-0.5 * ((x - 0.6) / 0.1) ** 2) + 0.5 * np.exp(-0.5 * ((x - 0.85) / 0.04) ** 2)
    problem = StaticTransportProblem(grid, a, b)
    r = maps.solve(problem, "monge_ampere")
    assert r.converged and r.scheme == "centred"
    exact = piecewise_constant_w2_1d(np.linspace(0, 1, 201), problem.source, problem.target)
    np.testing.assert_allclose(r.squared_distance, exact, rtol=0.003)
    assert np.all(np.diff(r.images[0]) > 0)  # monotone, as a 1-D Brenier map is


def test_a_stalled_continuation_stops_by_its_own_test():
    """disk → ring at 32² (the ring three cells wide) cannot reach the floor: the continuation stops
    itself, long before the iteration limit, with the last admissible map (89 Newton steps measured;
    189 before the stall tests, and 12 s on a fuzzed request)."""
    r = MongeAmpereSolver()(StaticTransportProblem(*geodesic_case("disk_ring", 32)))
    assert r.status == "stalled" and not r.converged and 0 < r.continuation < 1
    assert r.iterations <= 120
    assert np.all(np.isfinite(r.images))
