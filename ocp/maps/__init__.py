"""Brenier maps on regular grids, by the formulations of the paper's Table I.

Every method takes a :class:`~ocp.static.StaticTransportProblem` (two densities on one grid) and
returns a :class:`GridMap` — the map at the cell centres, evaluable anywhere, its potential where
the method has one, W₂² and how the solve ended:

==================  ========================================================  ==================
method              computation                                               what it needs
==================  ========================================================  ==================
``lp``              the exact LP between the cell masses (POT), barycentric   ≤ ``max_samples``
                    projection; empty cells by the dual's c-transform         positive cells each
``static``          the back-and-forth method (Jacobs & Léger), dual ascent    1-, 2-, 3-D
``monge_ampere``    Newton on the Monge–Ampère equation with the second        1-D and 2-D (cells
                    boundary condition (:mod:`.monge_ampere`): monotone       of any sides),
                    scheme, then the centred one where the map is smooth      densities floored
==================  ========================================================  ==================
"""

from __future__ import annotations

from typing import Any

from ocp.core.grid_map import GridMap, MapFrame, deposit, mismatch
from ocp.maps.lp import solve_lp
from ocp.maps.monge_ampere import MongeAmpereSolver
from ocp.static import StaticTransportProblem

METHODS = ("lp", "static", "monge_ampere")
MAP_SUBCELLS = 2
"""Sub-cells per axis of a ``static`` map (its value on a cell is its mean over them)."""


def solve(
    problem: StaticTransportProblem,
    method: str,
    progress=None,
    tolerance: float | None = None,
    max_iterations: int | None = None,
    time_limit: float | None = None,
) -> GridMap:
    """The Brenier map of ``problem`` by ``method`` (one of :data:`METHODS`)."""
    options: dict[str, Any] = {
        k: v
        for k, v in {"tolerance": tolerance, "max_iterations": max_iterations, "time_limit": time_limit}.items()
        if v is not None
    }
    if method == "lp":
        return solve_lp(problem)
    if method == "monge_ampere":
        return MongeAmpereSolver(**options)(problem, progress)
    if method == "static":
        # the map on a cell as its mean over 2² (2³) sub-cells: see StaticSolver's min_subcells
        from ocp.static import StaticSolver

        return of_static(StaticSolver(min_subcells=MAP_SUBCELLS, **options)(problem, progress))
    raise ValueError(f"unknown method {method!r}")


def of_static(r) -> GridMap:
    """The :class:`GridMap` of a back-and-forth result: its dual W₂², its own push-forward mismatch
    and its frames (pushed from both ends)."""
    return GridMap(
        grid=r.problem.grid,
        source=r.problem.source,
        target=r.problem.target,
        images=r.map,
        potential=r.source_potential,
        squared_distance=r.squared_distance,
        method=r.method,
        status=r.status,
        iterations=r.iterations,
        seconds=r.seconds,
        residual=r.residual,
        build_seconds=r.build_seconds,
        negative_mass=r.negative_mass,
        interpolate=r.density_at,
    )


__all__ = ["METHODS", "GridMap", "MapFrame", "deposit", "mismatch", "of_static", "solve"]
