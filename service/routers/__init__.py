"""HTTP routes, one module per area; each only translates between JSON and ``ocp`` calls."""

from fastapi import Request, Response

from ..workers import SolverPool


async def solver_pool(request: Request) -> SolverPool:
    return request.app.state.pool


async def json_from_worker(request: Request, pool: SolverPool, fn, *args) -> Response:
    """``fn(*args, time_limit)`` in a worker, its JSON bytes passed through as the response."""
    content = await pool.run(fn, *args, request.app.state.settings.solver_time_limit)
    return Response(content=content, media_type="application/json")


#: Error responses every solve route can give (problem+json; see ``service.app.openapi``).
from ..problems import Problem  # noqa: E402

ERRORS = {
    413: {"model": Problem, "description": "Request over a server limit"},
    422: {"model": Problem, "description": "Invalid input, or input for which no solution exists"},
    503: {"model": Problem, "description": "Solver workers unavailable; retry after the given delay"},
}
