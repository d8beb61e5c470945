"""RFC 9457 problem details: the one error format of the service.

Every error response — validation, limits, unknown routes, methods, and the unexpected —
is ``application/problem+json`` with ``type``, ``title``, ``status``, ``detail`` and, for
input errors, ``errors`` (``loc`` and ``msg`` per problem).
"""

from __future__ import annotations

import json
import logging
import uuid
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from models.limits import LimitExceeded
from ocp.errors import DomainError
from service.errors import Abandoned, InvalidRequest, ServiceUnavailable
from service.runtime.parsing import error_items

PROBLEM_MEDIA_TYPE = "application/problem+json"
log = logging.getLogger("densitrack")


class ProblemItem(BaseModel):
    loc: list[str | int] = Field(description="where in the request, as a path of keys and indices")
    msg: str


class Problem(BaseModel):
    """An error, as RFC 9457 problem details."""

    type: str = Field("about:blank", description="URI naming the kind of problem")
    title: str
    status: int
    detail: str
    errors: list[ProblemItem] | None = None
    id: str | None = Field(None, description="incident id of an unexpected error, also in the log")

    model_config = {
        "json_schema_extra": {
            "examples": [
                {
                    "type": "urn:densitrack:problem:validation-error",
                    "title": "Invalid request",
                    "status": 422,
                    "detail": "body.source.cov: covariance must be symmetric",
                    "errors": [{"loc": ["body", "source", "cov"], "msg": "covariance must be symmetric"}],
                }
            ]
        }
    }


def _methods_for(routes, path: str) -> set[str]:
    """The methods of every route whose path matches ``path`` (included routers too)."""
    methods: set[str] = set()
    for route in routes:
        inner = getattr(getattr(route, "original_router", None), "routes", None) or getattr(route, "routes", None)
        if inner is not None and not hasattr(route, "path_regex"):
            methods |= _methods_for(inner, path)
        elif getattr(route, "methods", None) and route.path_regex.match(path):
            methods |= set(route.methods)
    return methods


def problem_response(
    status: int,
    detail: str,
    *,
    title: str | None = None,
    type_: str = "about:blank",
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
    incident: str | None = None,
) -> JSONResponse:
    body = Problem(
        type=type_,
        title=title or HTTPStatus(status).phrase,
        status=status,
        detail=detail,
        errors=[ProblemItem(**e) for e in errors] if errors else None,
        id=incident,
    ).model_dump(exclude_none=True)
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def problem_bytes(status: int, detail: str, type_: str) -> bytes:
    """A problem body for code below FastAPI (the ASGI middleware)."""
    return json.dumps({"type": type_, "title": HTTPStatus(status).phrase, "status": status, "detail": detail}).encode()


def _invalid(items: list[dict[str, Any]]) -> JSONResponse:
    summary = "; ".join(f"{'.'.join(map(str, i['loc']))}: {i['msg']}" if i["loc"] else i["msg"] for i in items[:5])
    if len(items) > 5:
        summary += f"; and {len(items) - 5} more"
    return problem_response(
        422, summary, title="Invalid request", type_="urn:densitrack:problem:validation-error", errors=items
    )


def install(app: FastAPI) -> None:

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return _invalid(error_items(exc.errors()))

    @app.exception_handler(InvalidRequest)  # a body the worker validated
    async def _invalid_body(request: Request, exc: InvalidRequest):
        return _invalid(exc.errors)

    @app.exception_handler(LimitExceeded)
    async def _limit(request: Request, exc: LimitExceeded):
        return problem_response(
            413, str(exc), title="Request over a server limit", type_="urn:densitrack:problem:limit-exceeded"
        )

    @app.exception_handler(DomainError)
    async def _domain(request: Request, exc: DomainError):
        errors = [{"loc": ["body", *exc.loc], "msg": exc.detail}] if exc.loc else None
        return problem_response(
            422, exc.detail, title=exc.title, type_="urn:densitrack:problem:no-solution", errors=errors
        )

    @app.exception_handler(Abandoned)
    async def _abandoned(request: Request, exc: Abandoned):
        # the client has gone: nobody reads this; 499 (nginx's "client closed request") in the logs
        return Response(status_code=499)

    @app.exception_handler(ServiceUnavailable)
    async def _unavailable(request: Request, exc: ServiceUnavailable):
        return problem_response(
            503,
            str(exc),
            type_="urn:densitrack:problem:unavailable",
            headers={"Retry-After": str(getattr(exc, "retry_after", 1))},
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).description
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no resource at {request.url.path}"
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            # every route of the path, not only the first one Starlette matched (GET and POST
            # /v1/jobs are two routes)
            allowed = sorted(_methods_for(request.app.router.routes, request.url.path))
            detail = f"{request.method} is not allowed on {request.url.path}; allowed: {', '.join(allowed)}"
            headers["Allow"] = ", ".join(allowed)
        return problem_response(exc.status_code, detail, headers=headers or None)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        incident = uuid.uuid4().hex
        log.error(
            "unexpected error %s on %s %s: %s%s",
            incident,
            request.method,
            request.url.path,
            exc,
            f"\nin the worker:\n{exc.remote_traceback}" if hasattr(exc, "remote_traceback") else "",
            exc_info=exc,
        )
        return problem_response(
            500,
            f"an unexpected error occurred; quote incident {incident} when reporting it",
            type_="urn:densitrack:problem:internal",
            incident=incident,
        )
