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

from collections.abc import Callable
from typing import Any

from ocp.geodesic.ipopt import IpoptSolver
from ocp.geodesic.problem import DENSITY_FLOOR, BenamouBrenierProblem, Frame, GeodesicResult, Progress
from ocp.geodesic.proximal import ProximalSolver
from ocp.static import StaticSolver

METHODS = {"proximal": ProximalSolver, "ipopt": IpoptSolver, "static": StaticSolver}


def solver(
    method: str = "proximal",
    tolerance: float | None = None,
    max_iterations: int | None = None,
    time_limit: float | None = None,
    start: str | None = None,
) -> Callable[..., Any]:
    """A solver for ``method`` with the given options (its defaults where None; ``start`` is the
    proximal solver's, ignored by the others)."""
    options: dict[str, Any] = {
        k: v
        for k, v in {"tolerance": tolerance, "max_iterations": max_iterations, "time_limit": time_limit}.items()
        if v is not None
    }
    if start is not None and method == "proximal":
        options["start"] = start
    return METHODS[method](**options)


def solve(problem: BenamouBrenierProblem, method: str = "proximal", progress=None, **options) -> Any:
    """The Benamou–Brenier geodesic of ``problem`` by ``method`` (a name in the solver table).

    Parameters
    ----------
    problem : BenamouBrenierProblem
        Densities on a grid of shape (n_1, …, n_d), time steps, and the dynamic-only fields.
    method : {"proximal", "ipopt", "static"}
    progress : callable, optional
        Called with a dict of the iteration's figures (and may raise to cancel).
    **options
        The method's options (tolerance, max_iterations, time_limit, …).

    Returns
    -------
    GeodesicResult
        W², the frames (densities, velocities) and the convergence report.

    References
    ----------
    Benamou & Brenier, Numer. Math. 84 (2000); Papadakis, Peyré & Oudet, SIAM J. Imaging Sci. 7 (2014).
    """
    return solver(method, **options)(problem, progress)


__all__ = [
    "DENSITY_FLOOR",
    "METHODS",
    "BenamouBrenierProblem",
    "Frame",
    "GeodesicResult",
    "IpoptSolver",
    "Progress",
    "ProximalSolver",
    "solve",
    "solver",
]
