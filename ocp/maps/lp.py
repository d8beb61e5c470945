r"""The Brenier map on a grid from the exact Kantorovich LP (Table I's first row).

The cell masses of ρ₀ and ρ₁ are transported exactly by POT's network simplex between the cell
centres with positive mass, and the optimal plan P becomes a map by barycentric projection,
:math:`T(x_i)=\sum_j P_{ij}y_j/a_i`. W₂² is the LP's value (exact for the cell-centre measures;
the map's own cost ∫|T − x|² dρ₀ is at most that, equal where no cell's mass is split).

Cells without source mass get the image the LP's dual defines there: with the dual potential g of
the targets, the point y_j minimising ½|x − y_j|² − g_j — the c-transform, i.e. the gradient of the
convex extension of the Brenier potential — so the map is defined on every cell and monotone.
The potential returned is that convex extension, u(x) = max_j (x·y_j − ½|y_j|² + g_j) + const,
evaluated at every centre.

Cost: the dense cost matrix of the positive cells (memory 8·n₀·n₁ bytes) and the simplex's
time, which grows faster than n₀·n₁; the number of positive cells per density is limited like
the sample counts of the exact LP (``max_samples``).
"""

from __future__ import annotations

import time

import numpy as np

from ocp.core.grid_map import GridMap
from ocp.errors import SolverFailure
from ocp.static.problem import StaticTransportProblem
from ocp.transport.discrete import EMD_MAX_ITERATIONS

METHOD = "lp"


def solve_lp(problem: StaticTransportProblem) -> GridMap:
    """The Brenier map on a grid by the exact Kantorovich LP on the cell masses (POT's network
    simplex), each cell's image the barycentre of its plan's targets.

    Parameters
    ----------
    problem : StaticTransportProblem
        Source and target densities on one grid; only cells of positive mass enter the LP.

    Returns
    -------
    GridMap
        ``images`` (cells, d), W² the LP's value.
    """
    t0 = time.perf_counter()
    grid = problem.grid
    x = grid.centres
    a = problem.source.ravel() * grid.cell_volume
    b = problem.target.ravel() * grid.cell_volume
    src, tgt = np.flatnonzero(a > 0), np.flatnonzero(b > 0)
    import ot  # 1.5 s of imports: not at the service's start

    cost = ot.dist(x[src], x[tgt])
    plan, log = ot.emd(a[src] / a[src].sum(), b[tgt] / b[tgt].sum(), cost, numItermax=EMD_MAX_ITERATIONS, log=True)
    if log.get("warning"):
        raise SolverFailure(f"the exact transport LP stopped early: {log['warning']}")
    y = x[tgt]
    g = np.asarray(log["v"], float)  # dual of the target marginal, for the cost |x − y|²
    # convex extension: u(x) = max_j x·y_j − (|y_j|² − g_j)/2  (the Brenier potential of the LP)
    offsets = 0.5 * (np.sum(y**2, axis=1) - g)
    images = np.empty_like(x)
    potential = np.empty(len(x))
    for start in range(0, len(x), 1024):  # blocks: memory O(1024 · n₁)
        scores = x[start : start + 1024] @ y.T - offsets
        best = np.argmax(scores, axis=1)
        images[start : start + 1024] = y[best]
        potential[start : start + 1024] = scores[np.arange(len(best)), best]
    images[src] = (plan @ y) / plan.sum(axis=1)[:, None]
    shape = grid.shape
    return GridMap(
        grid=grid,
        source=problem.source,
        target=problem.target,
        images=images.T.reshape(grid.dim, *shape).copy(),
        potential=potential.reshape(shape),
        squared_distance=float(log["cost"]),
        method=METHOD,
        status="converged",
        iterations=int(np.count_nonzero(plan)),
        seconds=time.perf_counter() - t0,
    )
