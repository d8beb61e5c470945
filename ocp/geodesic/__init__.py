"""W₂ geodesics between densities on a regular grid.

:class:`BenamouBrenierProblem` describes the problem; :func:`solver` returns a configured
callable that maps a problem to a result with the geodesic's frames: ``proximal``
(Douglas–Rachford splitting of the Benamou–Brenier problem, any grid) and ``ipopt`` (the
same discretisation solved exactly by CasADi/IPOPT, small grids and 1-D) give a
:class:`GeodesicResult`; ``static`` (the Brenier map by the back-and-forth method and its
displacement interpolation, :mod:`ocp.static`) a :class:`~ocp.static.StaticTransportResult`
with the same ``frame(s)``, distance and convergence fields. The synthetic time steps matter
only to the dynamic methods.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

from .ipopt import IpoptSolver
from .problem import DENSITY_FLOOR, BenamouBrenierProblem, Frame, GeodesicResult, Progress
from .proximal import ProximalSolver
from ..static import StaticSolver

METHODS = {"proximal": ProximalSolver, "ipopt": IpoptSolver, "static": StaticSolver}


def solver(
    method: str = "proximal",
    tolerance: Optional[float] = None,
    max_iterations: Optional[int] = None,
    time_limit: Optional[float] = None,
) -> Callable[..., Any]:
    """A solver for ``method`` with the given options (its defaults where None)."""
    options = {
        k: v
        for k, v in {"tolerance": tolerance, "max_iterations": max_iterations, "time_limit": time_limit}.items()
        if v is not None
    }
    return METHODS[method](**options)


def solve(problem: BenamouBrenierProblem, method: str = "proximal", progress=None, **options) -> Any:
    return solver(method, **options)(problem, progress)


__all__ = [
    "BenamouBrenierProblem", "DENSITY_FLOOR", "Frame", "GeodesicResult", "IpoptSolver",
    "METHODS", "ProximalSolver", "Progress", "solve", "solver",
]
