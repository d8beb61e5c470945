"""HTTP routes: the solve routes made from the endpoint registry, the jobs API, operations.

Solve routes do not let FastAPI parse their bodies: a worker does (see :mod:`service.runtime.dispatch`).
The body each route takes is declared for the OpenAPI document with :func:`request_body`, and
its schemas are added to the components by :func:`add_body_schemas`.
"""

import asyncio
import gzip
import re
from typing import Any

from fastapi import Request, Response
from pydantic import BaseModel, TypeAdapter

from models.encoding import ArrayEncoding
from service.http.problem_details import Problem

_ARRAYS_DOC = (
    "`base64`: every numeric array of a grid (densities, velocities, map images, potentials) as "
    "`{dtype, shape, data}` with data the base64 of its little-endian C-order float64 bytes (exact); "
    "`base64_float32`: of float32 bytes (7 digits, half the size)"
)
#: the ``arrays`` query parameter as the routes with grid arrays declare it: they read it themselves
#: (:func:`array_encoding`), which costs the event loop less than FastAPI's parameter machinery
ARRAYS_PARAMETER = {
    "name": "arrays",
    "in": "query",
    "required": False,
    "description": _ARRAYS_DOC,
    "schema": {"$ref": "#/components/schemas/ArrayEncoding"},
}


def array_encoding(request: Request) -> ArrayEncoding:
    """The request's ``arrays`` query parameter; an unknown value is a 422 like any other."""
    value = request.query_params.get("arrays")
    if value is None:
        return ArrayEncoding.json
    try:
        return ArrayEncoding(value)
    except ValueError:
        from service.errors import InvalidRequest

        raise InvalidRequest(
            [{"loc": ["query", "arrays"], "msg": "Input should be " + ", ".join(repr(e.value) for e in ArrayEncoding)}]
        ) from None


_REF = "#/components/schemas/{model}"
#: the component schemas the declared bodies refer to
_COMPONENTS: dict[str, dict] = {}


def request_body(tp: Any, examples: dict) -> dict:
    """``openapi_extra`` declaring a required JSON body of type ``tp`` with ``examples``: a
    model by reference, a union inline; the schemas they use go to the components."""
    schema = TypeAdapter(tp).json_schema(ref_template=_REF, mode="validation")
    _COMPONENTS.update(schema.pop("$defs", {}))
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        _COMPONENTS[tp.__name__] = schema
        schema = {"$ref": _REF.format(model=tp.__name__)}
    return {
        "requestBody": {"required": True, "content": {"application/json": {"schema": schema, "examples": examples}}}
    }


def add_body_schemas(openapi: dict) -> None:
    components = openapi.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in _COMPONENTS.items():
        components.setdefault(name, schema)


#: Error responses every solve route can give (problem+json; see ``service.app.openapi``).
ERRORS: dict[int | str, dict[str, Any]] = {
    413: {"model": Problem, "description": "Request over a server limit"},
    422: {"model": Problem, "description": "Invalid input, or input for which no solution exists"},
    503: {"model": Problem, "description": "Solver workers unavailable or busy; retry after the given delay"},
}


#: answers shorter than this are sent as they are; from ``GZIP_THREAD`` bytes on the compression
#: runs in a thread (zlib releases the GIL), so a large answer never holds the event loop
GZIP_MINIMUM, GZIP_THREAD = 1024, 64 * 1024
_GZIP = re.compile(r"(?:^|,)\s*gzip\s*(?:;\s*q\s*=\s*(?!0(?:\.0*)?\s*(?:,|$))[0-9.]+)?\s*(?:,|$)")


def accepts_gzip(request: Request) -> bool:
    """``Accept-Encoding`` names gzip (with a q-value above 0, if any)."""
    return bool(_GZIP.search(request.headers.get("accept-encoding", "").lower()))


async def json_response(
    request: Request, content: bytes, status_code: int = 200, headers: dict | None = None
) -> Response:
    """``content`` (JSON) as the answer, gzip-compressed when the client accepts it and it is long
    enough to gain. Only the routes with large answers use this (solves, job results): a
    middleware would cost every small answer its pass."""
    headers = dict(headers or {})
    if len(content) >= GZIP_MINIMUM:
        headers["Vary"] = "Accept-Encoding"
        if accepts_gzip(request):
            if len(content) >= GZIP_THREAD:
                content = await asyncio.to_thread(gzip.compress, content, 6)
            else:
                content = gzip.compress(content, 6)
            headers["Content-Encoding"] = "gzip"
    return Response(content=content, status_code=status_code, media_type="application/json", headers=headers)
