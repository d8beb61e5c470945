"""Static optimal transport on regular grids: the Brenier map by the back-and-forth method.

:class:`StaticTransportProblem` describes the problem, :class:`StaticSolver` solves it and returns
a :class:`StaticTransportResult` — both potentials, the map and its inverse, W₂² (primal and dual),
convergence, and the displacement interpolation (densities and Eulerian velocities) at any s.
"""

from typing import TYPE_CHECKING

from ocp.static.problem import Displacement, StaticProgress, StaticTransportProblem, StaticTransportResult

if TYPE_CHECKING:
    from ocp.static.bfm import StaticSolver

__all__ = ["Displacement", "StaticProgress", "StaticSolver", "StaticTransportProblem", "StaticTransportResult"]


def __getattr__(name: str):
    # the solver's compiled kernels (about a second to load from numba's cache) load when it is
    # first asked for, so that describing a problem (the service validating a request) does not
    # pay for them
    if name == "StaticSolver":
        from ocp.static.bfm import StaticSolver

        return StaticSolver
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def warm_up() -> None:
    """Load the solver (its kernels compile, or load from numba's cache, at import) and run a tiny
    solve on a grid of every dimension, so that what a first solve starts (scipy's transforms,
    numba's threads) is started before a worker's first real request."""

    from ocp.core.grid import Grid
    from ocp.static.bfm import StaticSolver

    for d in (1, 2, 3):
        grid = Grid((0.0,) * d, (1.0,) * d, (4,) * d)
        x = grid.centres[:, 0].reshape(grid.shape)
        # one density onto itself: every kernel runs as on any pair, but the maps
        # stay tame — a pair two iterations from its optimum has wild maps whose push-forward
        # splits each cell into max_split^d pieces (a 3-D warm-up: 1.3 s against 0.01 s)
        StaticSolver(max_iterations=2)(StaticTransportProblem(grid, 1.0 + x, 1.0 + x)).frame(0.5)
    import scipy.interpolate  # noqa: F401  (the sub-cell probe's prolongation: 0.17 s at its first use)
