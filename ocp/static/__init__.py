"""Static optimal transport on regular grids: the Brenier map by the back-and-forth method.

:class:`StaticTransportProblem` describes the problem, :class:`StaticSolver` solves it and returns
a :class:`StaticTransportResult` — both potentials, the map and its inverse, W₂² (primal and dual),
convergence, and the displacement interpolation (densities and Eulerian velocities) at any s.
"""

from ocp.static.bfm import StaticSolver
from ocp.static.problem import Displacement, StaticProgress, StaticTransportProblem, StaticTransportResult

__all__ = ["Displacement", "StaticProgress", "StaticSolver", "StaticTransportProblem", "StaticTransportResult"]


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels of every grid dimension by a tiny solve,
    so that a worker's first real request does not pay for it."""

    from ocp.core.grid import Grid

    for d in (1, 2, 3):
        grid = Grid((0.0,) * d, (1.0,) * d, (4,) * d)
        x = grid.centres[:, 0].reshape(grid.shape)
        StaticSolver(max_iterations=2)(StaticTransportProblem(grid, 1.0 + x, 2.0 - x)).frame(0.5)
