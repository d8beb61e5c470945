"""HTTP routes, one module per area; each only translates between JSON and a solve kind."""

from fastapi import Request, Response

from ..kinds import KINDS
from ..problems import Problem


async def solve(request: Request, kind: str, body) -> Response:
    """The solve ``kind`` for ``body`` in its lane's worker, its JSON passed through."""
    app = request.app
    settings = app.state.settings
    content = await KINDS[kind].run(body, app.state.lanes, settings.solver_time_limit,
                                    store=app.state.jobs.store, limits=settings.limits)
    return Response(content=content, media_type="application/json")


#: Error responses every solve route can give (problem+json; see ``service.app.openapi``).
ERRORS = {
    413: {"model": Problem, "description": "Request over a server limit"},
    422: {"model": Problem, "description": "Invalid input, or input for which no solution exists"},
    503: {"model": Problem, "description": "Solver workers unavailable or busy; retry after the given delay"},
}
