"""What only the dynamic form does — obstacles, running potentials, unbalanced (WFR) mass — in
both Benamou–Brenier solvers, against closed forms (pure growth, a constant potential), limits
(δ → ∞ is W₂, a barrier potential is an obstacle), the shortest path around a wall, and each
other (proximal against IPOPT on the same discretisation)."""

from __future__ import annotations

import numpy as np
import pytest

from ocp.core.grid import Grid
from ocp.errors import DomainError
from ocp.geodesic import BenamouBrenierProblem, IpoptSolver, ProximalSolver
from tests import cases
from tests.cases import WALL, geodesic_case, wall_case


def _bump(grid: Grid, centre, sigma: float) -> np.ndarray:
    r = cases._bump(grid, np.asarray(centre), sigma)
    return r / (r.sum() * grid.cell_volume)


# -- unbalanced: Wasserstein–Fisher–Rao -------------------------------------------------------


@pytest.mark.parametrize("delta", [0.05, 0.3, 1.0])
def test_between_proportional_densities_the_wfr_geodesic_is_pure_growth(delta):
    """a·g → b·g: ρ_s = ((1 − s)√a + s√b)² g and WFR² = 4δ²(√b − √a)² ∫g, for every δ."""
    grid = Grid((0.0, 0.0), (1.0, 1.0), (32, 32))
    g = _bump(grid, (0.5, 0.5), 0.12)
    a, b = 1.0, 4.0
    r = ProximalSolver(tolerance=1e-4)(BenamouBrenierProblem(grid, a * g, b * g, 16, length_scale=delta))
    assert r.converged
    np.testing.assert_allclose(r.squared_distance, 4 * delta**2 * (np.sqrt(b) - np.sqrt(a)) ** 2, rtol=1e-2)
    for s in (0.25, 0.5, 0.75):
        want = ((1 - s) * np.sqrt(a) + s * np.sqrt(b)) ** 2
        frame = r.frame(s)
        np.testing.assert_allclose(frame.density.sum() * grid.cell_volume, want, rtol=1e-2)
        # and growth in place: the frame is g scaled (L1 of the difference, relative)
        assert np.abs(frame.density - want * g).sum() / (want * g).sum() < 0.05
    # the ends keep the masses given
    np.testing.assert_allclose(r.frame(0.0).density.sum() * grid.cell_volume, a, rtol=1e-12)
    np.testing.assert_allclose(r.frame(1.0).density.sum() * grid.cell_volume, b, rtol=1e-12)


def test_as_the_length_scale_grows_wfr_is_balanced_w2():
    grid, a, b = geodesic_case("translate", 32)
    balanced = ProximalSolver(tolerance=1e-4)(BenamouBrenierProblem(grid, a, b, 16))
    mass = float(a.sum() * grid.cell_volume)  # WFR² is 1-homogeneous in the masses, kept as given
    wfr = ProximalSolver(tolerance=1e-4)(BenamouBrenierProblem(grid, a, b, 16, length_scale=100.0))
    np.testing.assert_allclose(wfr.squared_distance / mass, balanced.squared_distance, rtol=1e-2)


# -- proximal against IPOPT on the same discretisation ---------------------------------------


def _small_cases():
    grid = Grid((0.0, 0.0), (1.0, 1.0), (16, 16))
    x, y = (grid.centres[:, k].reshape(16, 16) for k in range(2))
    a, b = _bump(grid, (0.3, 0.4), 0.08), _bump(grid, (0.65, 0.6), 0.08)
    wall = (x > 7 / 16) & (x < 9 / 16) & ~((y > 9 / 16) & (y < 12 / 16))
    return {
        "unbalanced": BenamouBrenierProblem(grid, a, 1.5 * b, 8, length_scale=0.2),
        "potential": BenamouBrenierProblem(grid, a, b, 8, potential=3 * (x - 0.5) ** 2 + np.sin(4 * y)),
        "obstacle": BenamouBrenierProblem(
            grid, _bump(grid, (0.2, 0.35), 0.05), _bump(grid, (0.8, 0.35), 0.05), 8, obstacle=wall
        ),
    }


@pytest.mark.parametrize("name", ["unbalanced", "potential", "obstacle"])
def test_proximal_and_ipopt_agree_within_half_a_percent(name):
    problem = _small_cases()[name]
    exact = IpoptSolver()(problem)
    assert exact.converged
    prox = ProximalSolver(tolerance=1e-5)(problem)
    cost = [r.squared_distance + r.potential_energy for r in (exact, prox)]
    np.testing.assert_allclose(cost[1], cost[0], rtol=5e-3)
    np.testing.assert_allclose(prox.squared_distance, exact.squared_distance, rtol=5e-3)
    if problem.obstacle is not None:
        for r in (exact, prox):
            assert np.abs(r.density[:, problem.obstacle]).max() == 0.0


# -- running potential -------------------------------------------------------------------------


def test_a_constant_potential_adds_v_times_the_mass_and_changes_nothing_else():
    """Against the plain problem from the start a problem with a potential takes (linear): from
    the default static start, closer to the optimum, its frames differ by the linear start's own
    error (0.03–0.04 in L1 at this tolerance) rather than by anything the potential does."""
    grid, a, b = geodesic_case("translate", 32)
    plain = ProximalSolver(tolerance=1e-4, start="linear")(BenamouBrenierProblem(grid, a, b, 16))
    shifted = ProximalSolver(tolerance=1e-4)(BenamouBrenierProblem(grid, a, b, 16, potential=np.full(grid.shape, 2.5)))
    assert plain.potential_energy == 0.0
    np.testing.assert_allclose(shifted.potential_energy, 2.5, rtol=1e-9)  # V × mass × ∫ds
    np.testing.assert_allclose(shifted.squared_distance, plain.squared_distance, rtol=2e-3)
    for s in (0.25, 0.5):
        diff = np.abs(shifted.frame(s).density - plain.frame(s).density).sum() * grid.cell_volume
        assert diff < 0.01


def test_a_barrier_potential_bends_the_path_as_an_obstacle_of_its_shape_does():
    grid, a, b, wall, _path = wall_case(32, sigma=0.045)
    free = ProximalSolver()(BenamouBrenierProblem(grid, a, b, 16))
    walled = ProximalSolver()(BenamouBrenierProblem(grid, a, b, 16, obstacle=wall))
    barrier = [
        ProximalSolver()(BenamouBrenierProblem(grid, a, b, 16, potential=np.where(wall, v, 0.0))) for v in (1.0, 100.0)
    ]
    y = grid.centres[:, 1].reshape(grid.shape)

    def height(r):  # the midpoint's mean height: through the gap, above the straight line
        m = r.frame(0.5).density
        return float((m * y).sum() / m.sum())

    assert height(free) < 0.4 and height(walled) > WALL["gap"][0] - 0.02
    # a weak barrier is partly crossed, a strong one is the wall
    assert free.squared_distance < barrier[0].squared_distance < walled.squared_distance
    np.testing.assert_allclose(barrier[1].squared_distance, walled.squared_distance, rtol=1e-3)
    assert height(barrier[1]) > WALL["gap"][0] - 0.02


# -- obstacles ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_around_a_wall_w_is_the_shortest_path_through_the_gap():
    """σ = 0.04 on [0, 1]², 64² × 32: W within 3 % of the centre's shortest path (straight
    segments via the gap's corners); no mass inside the wall in any frame; the midpoint in the gap."""
    grid, a, b, wall, path = wall_case(64)
    r = ProximalSolver()(BenamouBrenierProblem(grid, a, b, 32, obstacle=wall))
    assert r.converged
    np.testing.assert_allclose(np.sqrt(r.squared_distance), path, rtol=3e-2)
    total = np.abs(r.density).reshape(33, -1).sum(axis=1)
    inside = np.abs(r.density[:, wall]).sum(axis=1)
    assert np.all(inside <= 1e-6 * total)
    mid = r.frame(0.5).density * grid.cell_volume
    x, y = (grid.centres[:, k].reshape(grid.shape) for k in range(2))
    y0, y1 = WALL["gap"]
    near_gap = (np.abs(x - 0.5) < 0.15) & (y > y0 - 0.12) & (y < y1 + 0.05)
    assert mid[near_gap].sum() > 0.8


@pytest.mark.slow
def test_around_a_wall_ipopt_and_proximal_agree_at_24():
    """24² × 8 (IPOPT 11 s here, measured +0.20 %; at 32² it took 72–207 s for +0.32 %, the
    suite's longest test)."""
    grid, a, b, wall, _ = wall_case(24)
    problem = BenamouBrenierProblem(grid, a, b, 8, obstacle=wall)
    exact = IpoptSolver()(problem)
    assert exact.converged
    prox = ProximalSolver()(problem)
    np.testing.assert_allclose(prox.squared_distance, exact.squared_distance, rtol=5e-3)


def test_coarse_levels_never_close_the_gap():
    """The solve starts on the coarsest level whose (conservatively restricted) wall still has
    its gap: the proximal solver's levels keep the free region connected."""
    from scipy.ndimage import label

    from ocp.geodesic.proximal import _levels

    grid, a, b, wall, _ = wall_case(64)
    levels = _levels(BenamouBrenierProblem(grid, a, b, 32, obstacle=wall), 8)
    assert len(levels) >= 2
    for level in levels:
        assert level.obstacle is not None and label(~level.obstacle)[1] == 1
        # conservative: every fine wall cell lies under a coarse wall cell
        k = grid.shape[0] // level.grid.shape[0]
        assert np.all(np.repeat(np.repeat(level.obstacle, k, 0), k, 1)[wall])


def test_the_projection_outside_an_obstacle_relays_progress_so_a_cancel_stops_it():
    """The final CG projection reports progress at every iteration (a worker's cancellation
    check), and an exception raised there ends the solve."""
    grid, a, b, wall, _ = wall_case(32)
    problem = BenamouBrenierProblem(grid, a, b, 8, obstacle=wall)
    calls = []
    sol = ProximalSolver().staggered(problem, calls.append)
    assert len(calls) > len(sol.history)  # the CG iterations called it too
    assert calls[-1] is sol.history[-1]

    class Cancelled(BaseException):
        pass

    seen = []

    def cancel_in_projection(p):
        seen.append(p)
        if len(seen) > len(sol.history):  # past the iterations: inside the projection
            raise Cancelled

    with pytest.raises(Cancelled):
        ProximalSolver().staggered(problem, cancel_in_projection)


# -- bad input ---------------------------------------------------------------------------------


def test_bad_extensions_are_refused_naming_the_field():
    grid, a, b, wall, _ = wall_case(32)
    with pytest.raises(DomainError) as e:
        BenamouBrenierProblem(grid, a, b, 8, obstacle=wall[:-1])
    assert e.value.loc == ("obstacle",)
    covering = np.zeros(grid.shape, bool)
    covering[4:12, 8:14] = True  # under the source's bump
    with pytest.raises(DomainError, match="covers") as e:
        BenamouBrenierProblem(grid, a, b, 8, obstacle=covering)
    assert e.value.loc == ("obstacle",)
    closed = wall.copy()
    closed[15:17, :] = True  # no gap: balanced mass cannot cross
    with pytest.raises(DomainError, match="cannot cross") as e:
        BenamouBrenierProblem(grid, a, b, 8, obstacle=closed)
    BenamouBrenierProblem(grid, a, b, 8, obstacle=closed, length_scale=0.1)  # unbalanced can
    with pytest.raises(DomainError) as e:
        BenamouBrenierProblem(grid, a, b, 8, length_scale=-1.0)
    assert e.value.loc == ("unbalanced", "length_scale")
    bad = np.zeros(grid.shape)
    bad[3, 3] = np.nan
    with pytest.raises(DomainError) as e:
        BenamouBrenierProblem(grid, a, b, 8, potential=bad)
    assert e.value.loc == ("potential",)


# -- over HTTP ---------------------------------------------------------------------------------


def _grid_json(grid: Grid) -> dict:
    return {"lower": list(grid.lower), "upper": list(grid.upper), "shape": list(grid.shape)}


def test_the_geodesic_endpoint_keeps_masses_and_reports_the_potential_energy(client):
    grid = Grid((0.0, 0.0), (1.0, 1.0), (16, 16))
    g = _bump(grid, (0.5, 0.5), 0.15)
    density = {"kind": "grid", "grid": _grid_json(grid)}
    body = {
        "source": {**density, "values": g.tolist()},
        "target": {**density, "values": (4 * g).tolist()},
        "time_steps": 8,
        "frames": [0.0, 0.5, 1.0],
        "tolerance": 1e-4,
        "unbalanced": {"length_scale": 0.3},
    }
    r = client.post("/v1/transport/geodesic", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    np.testing.assert_allclose([f["mass"] for f in out["frames"]], [1.0, 2.25, 4.0], rtol=1e-2)
    np.testing.assert_allclose(out["squared_distance"], 4 * 0.3**2, rtol=2e-2)
    assert "potential_energy" not in out
    del body["unbalanced"]
    body["target"]["values"] = _bump(grid, (0.6, 0.4), 0.15).tolist()
    body["potential"] = np.full(grid.shape, 0.7).tolist()
    out = client.post("/v1/transport/geodesic", json=body).json()
    np.testing.assert_allclose(out["potential_energy"], 0.7, rtol=1e-9)
    np.testing.assert_allclose([f["mass"] for f in out["frames"]], 1.0, rtol=1e-9)


def test_identify_with_an_obstacle_and_unbalanced_counts(client):
    """Two sample observations of 300 and 600 points (a population that doubles), a wall
    between them with a gap: every frame avoids the wall, and the masses are the counts."""
    r = np.random.default_rng(5)
    first = r.normal([-0.5, -0.3], 0.08, (300, 2))
    second = r.normal([0.5, -0.3], 0.08, (600, 2))
    grid = Grid((-1.0, -1.0), (1.0, 1.0), (16, 16))
    x, y = (grid.centres[:, k].reshape(16, 16) for k in range(2))
    wall = (np.abs(x) < 0.13) & ~(y > 0.2)
    body = {
        "observations": [
            {"time": 0.0, "density": {"kind": "samples", "points": first.tolist()}},
            {"time": 2.0, "density": {"kind": "samples", "points": second.tolist()}},
        ],
        "grid": _grid_json(grid),
        "time_steps": 8,
        "frames_per_horizon": 3,
        "rasterise": "bin",
        "obstacle": wall.tolist(),
        "unbalanced": {"length_scale": 3.0},  # growth dear: the mass grows along the way (at δ = 0.5 it dips
        # to 279 at the midpoint — destroying mass here and creating it there is cheaper than the detour)
    }
    resp = client.post("/v1/models/identify", json=body)
    assert resp.status_code == 200, resp.text
    (horizon,) = resp.json()["horizons"]
    masses = [f["mass"] for f in horizon["frames"]]
    np.testing.assert_allclose([masses[0], masses[-1]], [300.0, 600.0], rtol=1e-6)
    assert 300.0 < masses[1] < 600.0
    for f in horizon["frames"]:
        assert np.abs(np.asarray(f["density"])[wall]).max() == 0.0


def test_a_length_scale_too_small_to_cost_anything_is_refused(client):
    """Found by schemathesis: δ = 5e-324 divided by zero in the solver (a 500)."""
    body = {
        "source": {"kind": "gaussian", "mean": [-0.5, 0.0], "cov": [[0.1, 0.0], [0.0, 0.1]]},
        "target": {"kind": "gaussian", "mean": [0.5, 0.0], "cov": [[0.1, 0.0], [0.0, 0.1]]},
        "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [16, 16]},
        "time_steps": 8,
    }
    for delta in (5e-324, 1e-8):
        r = client.post("/v1/transport/geodesic", json={**body, "unbalanced": {"length_scale": delta}})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
        assert r.json()["errors"][0]["loc"] == ["body", "unbalanced", "length_scale"]
    r = client.post("/v1/transport/geodesic", json={**body, "unbalanced": {"length_scale": 0.5}, "max_iterations": 50})
    assert r.status_code == 200, r.text
