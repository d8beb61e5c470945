"""What the areas' endpoints share: cost models of the solvers several of them run, the call of a
grid solver with the request's options and progress, and the check that a result is finite.

**Cost** is an estimate of the solve's seconds on one core from the request's size alone
(cells × time steps, samples, state dimension × steps), calibrated on this project's benches
(2-core Xeon; the README's figures). It decides where a request runs — solved at once in the
interactive worker that validated it, in the quick lane, or in the batch lane (see
:mod:`service.runtime.dispatch`) — and how long the work queued ahead of a synchronous request is.
It is a scheduling hint, never a limit: a solve that takes longer than estimated still finishes.

The solve functions run inside a worker process: validated request → response JSON bytes.
Writing the response (large frames, say) is as much work as a small solve, so it runs there too,
never on the event loop, which passes bytes through.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict
from typing import Any

import numpy as np

from models.transport import (
    BrenierMethod,
)
from ocp.errors import DomainError, SolverFailure
from service.progress import report_progress

#: seconds of overhead of any solve call beyond its arithmetic (validation, serialisation)
BASE_COST = 1e-4


# -- sizes and costs ---------------------------------------------------------------------------


def _points(density: Any) -> int:
    """Support points of a density as the discrete solvers see it: samples, or grid cells."""
    kind = getattr(density, "kind", "gaussian")
    if kind == "samples":
        return len(density.points)
    if kind == "grid":
        return math.prod(density.grid.shape)
    return 0


def _cells(grid: Any) -> int:
    return math.prod(grid.shape)


def _lp_cost(n: int, m: int) -> float:
    """POT's network simplex: ≈ n·m·(n + m)·1e-10 s (400 × 400 weighted points: 10 ms)."""
    return n * m * (n + m) * 1e-10


def _geodesic_cost(
    method: Any,
    cells: int,
    time_steps: int,
    frames: int,
    tolerance: float | None = None,
    max_iterations: int | None = None,
) -> float:
    """Seconds of one geodesic. Proximal at its default tolerance: ≈ 0.2 s + 1e-5 s per space-time
    cell (16² × 32: 0.4 s, 64² × 32: 1.7 s, 128² × 32: 5.6 s measured; most iterations run on
    the coarse levels); asked for a tighter tolerance, it runs to its iteration bound on the fine
    grid at ≈ 3e-4 s + 1e-7 s per space-time cell an iteration (96² × 16, 2000 iterations: 28 s).
    IPOPT ≈ 2e-3 s per space-time cell (32² × 16: 32 s); static ≈ 3e-6 s per cell solved and
    1e-7 s per cell and frame (256²: 0.1 s, 1024²: 3 s), on the grid refined into sub-cells where
    mass moves by about a cell — up to 2¹⁸ cells, assumed here (the Duffing horizons at 64²
    refined to 512²: 0.8 s, and 0.3 s for 17 frames)."""
    name = getattr(method, "value", method)
    if name == "static":
        from ocp.static.bfm import MAX_REFINED_CELLS

        solved = cells + (MAX_REFINED_CELLS if cells < MAX_REFINED_CELLS else 0)
        bound = 1 if max_iterations is None else max(1.0, max_iterations / 300)
        return 0.02 + solved * (3e-6 * bound + 1e-7 * frames)
    if name == "ipopt":
        return 2e-3 * cells * time_steps
    bound = max_iterations or 5000
    if tolerance is not None and tolerance < 3e-4:
        return bound * (3e-4 + 1e-7 * cells * time_steps)
    return (0.2 + 1e-5 * cells * time_steps) * min(1.0, bound / 1000)


def _map_cost(body: Any) -> float:
    """A grid method's map (``body.on_grid()``): static as its geodesic; lp the simplex on the
    cells; monge_ampere ≈ 0.005 s + 1.2e-5 s per cell a Newton iteration (AMD EPYC, `bench/maps.py`
    2026-12-20: 12 ms at 32², 41 ms at 64², 0.2 s at 128²), of which a smooth map takes 10–30
    (Gaussians 64²: 0.53 s, 128²: 2.7 s), a map with a kink 20–200 (split 64²: 1.2 s, disk → ring
    64²: 8.4 s) and a continuation that stalls up to ~100 before its stall test ends it (disk →
    ring 32²: 89, 1.1 s): estimated at 100, or ``max_iterations`` if fewer."""
    cells = _cells(body.resolved_grid())
    if body.method is BrenierMethod.static:
        return _geodesic_cost("static", cells, 0, len(body.steps), body.tolerance, body.max_iterations)
    if body.method is BrenierMethod.lp:
        return BASE_COST + 2 * _lp_cost(cells, cells)
    iterations = min(body.max_iterations or 100, 100)
    return BASE_COST + iterations * (0.005 + 1.2e-5 * cells) * (1 + len(body.steps) / 20)


def _entropic_cost(body: Any) -> float:
    """Seconds of the entropic map of a request's pair (:func:`entropic_seconds`)."""
    a, b = body._densities()
    return BASE_COST + entropic_seconds(_points(a), _points(b), a.dim, body.epsilon == "auto", body.debias)


def entropic_seconds(n: int, m: int, d: int, auto: bool, debias: bool = False) -> float:
    """Seconds of the entropic map between n and m points in d dimensions (`bench/entropic.py`, AMD
    EPYC): an iteration is two blocked products and log-sum-exps, ≈ n·m·(2d + 3)·1e-10 s on one core
    (10 000² in d = 30: 0.7 s); about 15 iterations over the ε-scaling at the default ε, and the
    choice of ε ("auto") ≈ 2–7 s more at its at most 2000 points per side; ``debias`` solves the
    source onto itself too (n·n more)."""
    pairs = n * m + (n * n if debias else 0)
    sub = min(n, 2000) * (min(m, 2000) + (min(n, 2000) if debias else 0))
    choice = sub * (2 * d + 3) * 1e-10 * 300 if auto else 0.0
    return choice + 15 * pairs * (2 * d + 3) * 1e-10


def entropic_solve(body, time_limit: float):
    """The entropic map of the request's pair (``method: entropic``), reporting progress; the
    seconds it took."""
    import time

    from ocp.transport.entropic import TOLERANCE, entropic_map

    started = time.perf_counter()
    source, target = body.entropic_pair()
    result = entropic_map(
        source,
        target,
        body.resolved_epsilon(),
        tolerance=body.tolerance or TOLERANCE,
        max_iterations=body.max_iterations or 10_000,
        time_limit=time_limit,
        progress=report_progress,
        debias=body.debias,
    )
    return result, time.perf_counter() - started


def _extensions_factor(body) -> float:
    """The dynamic-only fields' cost, measured at 64²×32 (`bench/geodesic.py`): an obstacle
    3.0–3.4× (estimated 4×, the upper side: the fine level has to move the path the coarse
    levels leave), unbalanced mass 1.5×."""
    return (4.0 if body.obstacle is not None else 1.0) * (1.5 if body.unbalanced is not None else 1.0)


def _solve(solve, problem, body, time_limit: float, **options):
    """``solve(problem, method, progress=…, **options)`` with the request's method and options,
    reporting progress; the result is refused if the solver ended with non-finite numbers."""
    method = body.method.value
    result = solve(
        problem,
        method,
        progress=lambda p: report_progress(asdict(p)),
        tolerance=body.tolerance,
        max_iterations=body.max_iterations,
        time_limit=time_limit,
        **options,
    )
    if not (np.isfinite(result.squared_distance) and all(np.all(np.isfinite(a)) for a in result.arrays)):
        raise SolverFailure(
            f"the {method} solver ended ({result.status}) with non-finite values; "
            "check the scales of the grid and the densities"
        )
    return result


def _grid_map(body, time_limit: float):
    """The request's pair on its grid and the Brenier map between them by its grid method."""
    from ocp import maps  # loaded at the first call, as the geodesic solvers

    problem = body.grid_problem()
    return problem, _solve(maps.solve, problem, body, time_limit)


_I2 = [[1.0, 0.0], [0.0, 1.0]]


# -- results --------------------------------------------------------------------------------

OVERFLOW = (
    "the computation overflowed or lost all precision (non-finite intermediate or result); "
    "the input's magnitudes are too extreme, rescale them"
)


def _all_finite(value: Any) -> bool:
    if isinstance(value, np.ndarray):
        return bool(np.all(np.isfinite(value))) if value.dtype.kind in "fc" else True
    if isinstance(value, float):
        return math.isfinite(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return all(_all_finite(getattr(value, f.name)) for f in dataclasses.fields(value))
    if isinstance(value, (list, tuple)):
        return all(_all_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_all_finite(v) for v in value.values())
    return True


def finite(result: Any) -> Any:
    """``result``, unless it holds NaN or ∞: then a :class:`DomainError`. Functions that
    serialise their result in the worker check it with this first (JSON has no NaN)."""
    if not _all_finite(result):
        raise DomainError(OVERFLOW)
    return result
