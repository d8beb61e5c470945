"""HTTP routes, one module per area; each only translates between JSON and ``ocp`` calls."""

from fastapi import Request

from ..workers import SolverPool


async def solver_pool(request: Request) -> SolverPool:
    return request.app.state.pool


#: Error responses every solve route can give (problem+json; see ``service.app.openapi``).
from ..problems import Problem  # noqa: E402

ERRORS = {
    413: {"model": Problem, "description": "Request over a server limit"},
    422: {"model": Problem, "description": "Invalid input, or input for which no solution exists"},
    503: {"model": Problem, "description": "Solver workers unavailable; retry after the given delay"},
}
