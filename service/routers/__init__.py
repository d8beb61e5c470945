"""HTTP routes: the solve routes made from the endpoint registry, the jobs API, operations.

Solve routes do not let FastAPI parse their bodies: a worker does (see :mod:`service.dispatch`).
The body each route takes is declared for the OpenAPI document with :func:`request_body`, and
its schemas are added to the components by :func:`add_body_schemas`.
"""

from typing import Annotated, Any

from fastapi import Query
from pydantic import BaseModel, TypeAdapter

from ..problems import Problem
from ..schemas import ArrayEncoding

#: the ``arrays`` query parameter of every route returning grid arrays
ARRAYS = Annotated[ArrayEncoding, Query(description="`base64`: every numeric array of a grid (densities, velocities, "
                                                    "map images, potentials) as `{dtype, shape, data}` with data the "
                                                    "base64 of its little-endian C-order float64 bytes (exact); "
                                                    "`base64_float32`: of float32 bytes (7 digits, half the size)")]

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
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema, "examples": examples}}}}


def add_body_schemas(openapi: dict) -> None:
    components = openapi.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in _COMPONENTS.items():
        components.setdefault(name, schema)


#: Error responses every solve route can give (problem+json; see ``service.app.openapi``).
ERRORS = {
    413: {"model": Problem, "description": "Request over a server limit"},
    422: {"model": Problem, "description": "Invalid input, or input for which no solution exists"},
    503: {"model": Problem, "description": "Solver workers unavailable or busy; retry after the given delay"},
}
