"""The solve routes, one per registry entry (:data:`service.endpoints.ENDPOINTS`).

Each route only passes its request's bytes to :func:`service.runtime.dispatch.dispatch`; its path,
operation id (the kind), tag, summary, description, request and response schemas and
examples all come from the entry.
"""

from __future__ import annotations

from collections.abc import Iterable

from fastapi import APIRouter, Request, Response

from service.endpoints import Endpoint
from service.http.routers import ARRAYS_PARAMETER, ERRORS, array_encoding, json_response, request_body
from service.runtime.dispatch import dispatch


def _handler(ep: Endpoint):
    async def handler(request: Request) -> Response:
        app = request.app
        settings = app.state.settings
        raw = await request.body()
        content = await dispatch(
            ep,
            raw,
            app.state.lanes,
            settings.solver_time_limit,
            settings.limits,
            store=app.state.jobs.store,
            arrays=array_encoding(request),
            abandoned=lambda: _disconnected(request),
        )
        return await json_response(request, content)

    handler.__name__ = ep.kind
    handler.__doc__ = ep.description
    return handler


async def _disconnected(request: Request) -> None:
    """Returns when the client has gone (its body is read already: the next message is the
    disconnect), so that a solve nobody waits for stops and frees its worker."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


def router(endpoints: Iterable[Endpoint]) -> APIRouter:
    """A router with one ``POST`` route per endpoint."""
    r = APIRouter(responses=ERRORS)
    for ep in endpoints:
        r.add_api_route(
            ep.path,
            _handler(ep),
            methods=["POST"],
            name=ep.kind,
            summary=ep.summary,
            description=ep.description,
            tags=[ep.tag],
            response_model=ep.response_type,
            openapi_extra={**request_body(ep.request, ep.examples), "parameters": [ARRAYS_PARAMETER]},
        )
    return r
