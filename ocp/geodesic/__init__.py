"""Benamou–Brenier geodesics between densities on a regular grid.

:class:`BenamouBrenierProblem` describes the problem; :func:`solver` returns a configured
callable (``proximal``: Douglas–Rachford splitting, fast, for any grid; ``ipopt``: the
same discretisation solved exactly by CasADi/IPOPT, for small grids and 1-D) that maps a
problem to a :class:`GeodesicResult`.
"""

from __future__ import annotations

from typing import Callable, Optional

from .ipopt import IpoptSolver
from .problem import DENSITY_FLOOR, BenamouBrenierProblem, Frame, GeodesicResult, Progress
from .proximal import ProximalSolver

METHODS = {"proximal": ProximalSolver, "ipopt": IpoptSolver}


def solver(
    method: str = "proximal",
    tolerance: Optional[float] = None,
    max_iterations: Optional[int] = None,
    time_limit: Optional[float] = None,
) -> Callable[..., GeodesicResult]:
    """A solver for ``method`` with the given options (its defaults where None)."""
    options = {
        k: v
        for k, v in {"tolerance": tolerance, "max_iterations": max_iterations, "time_limit": time_limit}.items()
        if v is not None
    }
    return METHODS[method](**options)


def solve(problem: BenamouBrenierProblem, method: str = "proximal", progress=None, **options) -> GeodesicResult:
    return solver(method, **options)(problem, progress)


__all__ = [
    "BenamouBrenierProblem", "DENSITY_FLOOR", "Frame", "GeodesicResult", "IpoptSolver",
    "METHODS", "ProximalSolver", "Progress", "solve", "solver",
]
