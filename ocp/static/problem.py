"""Static optimal transport on a regular grid: the problem and its result, independent of the solver.

Given densities μ (source) and ν (target) of unit mass at the cell centres of a
:class:`~ocp.core.grid.Grid`, find the Brenier map T = ∇u, u convex, with T#μ = ν, minimising

    W₂²(μ, ν) = ∫ |T(x) − x|² μ(x) dx.

In the convex (Brenier) potentials u on the source side and its Legendre transform u* on the
target side, Kantorovich duality reads

    ½W₂² = ∫ ½|x|² dμ + ∫ ½|y|² dν − min_{u} [ ∫ u dμ + ∫ u* dν ],

and the Kantorovich potentials of the cost ½|x − y|² are ½|x|² − u and ½|y|² − u*.

The geodesic between μ and ν is McCann's displacement interpolation ρ(s) = T_s#μ,
T_s = (1 − s) Id + s T, with W₂(μ, ρ(s)) = s W₂(μ, ν), and its Eulerian velocity satisfies
v(T_s(x), s) = T(x) − x (the paper's Section II.E).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ocp.core.grid import Grid, check_box, unit_density
from ocp.core.report import SolverReport

#: the static method's grids have at least this many cells along every axis
MIN_CELLS = 2


@dataclass(frozen=True)
class StaticTransportProblem:
    """Source and target as PDF values at the cell centres of ``grid``, normalised to unit mass
    here (any object with ``grid``, ``source`` and ``target`` arrays can be solved, a
    :class:`~ocp.geodesic.BenamouBrenierProblem` among them)."""

    grid: Grid
    source: np.ndarray
    target: np.ndarray

    def __post_init__(self) -> None:
        check_box(self.grid)
        for name in ("source", "target"):
            object.__setattr__(self, name, unit_density(self.grid, getattr(self, name), name))


@dataclass
class StaticProgress:
    """What the solver reports after each back-and-forth iteration."""

    iteration: int
    residual: float  # the push-forward's mismatch ½ ∫ |T#μ − ν| (total variation, mass units)
    squared_distance: float  # W₂² of the current map
    seconds: float
    bound: int | None = None  # the iterations it may take at most, all levels together


StaticProgressCallback = Callable[[StaticProgress], None]


@dataclass
class Displacement:
    """ρ(s) and the Eulerian velocity v(·, s) on the grid (d, *shape); v is the mass-weighted
    mean displacement T(x) − x of the mass that lands in each cell, 0 in cells no mass reaches."""

    s: float
    density: np.ndarray
    velocity: np.ndarray
    negative_mass: float = 0.0  # the push-forward is non-negative by construction


@dataclass
class StaticTransportResult:
    """The back-and-forth method's outcome.

    ``source_potential`` u and ``target_potential`` u* are the convex Brenier potentials at the
    cell centres (T = ∇u, T⁻¹ = ∇u*); ``map`` is T at the cell centres, (d, *shape), and
    ``inverse_map`` T⁻¹ likewise. ``squared_distance`` is twice the dual value (see
    :mod:`.bfm`). The potentials are conjugate on the grid, u(x) + u*(y) ≥ x·y at every pair of
    centres, so they are feasible for the dual of the exact LP between the cell-centre masses and
    the value is a lower bound of that LP's W₂² — and the accurate estimate: the push-forward's
    approximate gradient makes the map's own cost ``primal_squared_distance`` = ∫ |T − x|² dμ a
    biased one where the map jumps. ``residual`` is the push-forward's mismatch ½ ∫ |T#μ − ν| dx.
    """

    problem: StaticTransportProblem
    source_potential: np.ndarray
    target_potential: np.ndarray
    map: np.ndarray
    inverse_map: np.ndarray
    squared_distance: float
    primal_squared_distance: float
    converged: bool
    status: str
    iterations: int
    residual: float
    seconds: float
    interpolate: Callable[[float, bool], Displacement] = field(repr=False)
    method: str = "static"
    history: list[StaticProgress] = field(default_factory=list, repr=False)
    build_seconds: float = 0.0

    @property
    def report(self) -> SolverReport:
        """The solve in the shared vocabulary (:mod:`ocp.core.report`)."""
        return SolverReport.of(
            self.method, self.status, self.iterations, self.seconds - self.build_seconds, self.build_seconds
        )

    negative_mass: float = 0.0
    subcells: int = 1  # sub-cells per axis and cell the problem was solved on (StaticSolver)
    density_floor: float = 0.0  # velocities are 0 only where ρ(s) = 0 (cf. the dynamic solvers' floor)

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """The solver's arrays, the frames and the map computed from them."""
        return self.source_potential, self.target_potential, self.map

    @property
    def energy_change(self) -> float:
        """The relative gap between the map's cost and the dual W₂² (the dynamic solvers report
        the relative change of W₂² here)."""
        return abs(self.primal_squared_distance - self.squared_distance) / max(abs(self.squared_distance), 1e-300)

    def frame(self, s: float) -> Displacement:
        """ρ(s) and v(·, s) by displacement interpolation (mass-conserving on the grid)."""
        return self.interpolate(float(np.clip(s, 0.0, 1.0)), True)

    def density_at(self, s: float) -> np.ndarray:
        return self.interpolate(float(np.clip(s, 0.0, 1.0)), False).density

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """T at arbitrary points, (n, d), by the rule every grid map follows
        (:func:`ocp.core.grid_map.evaluate_on_grid`: multilinear between the centres, clamped
        beyond them)."""
        from ocp.core.grid_map import evaluate_on_grid

        return evaluate_on_grid(self.problem.grid, self.map, points)
