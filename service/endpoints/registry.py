"""The registry of solve endpoints: what an endpoint is, and the table the area modules fill.

An :class:`Endpoint` is what a solve route is: its path and words for the OpenAPI document, its
request and response models, the worker function that turns a validated request into response
JSON, its examples, an estimate of its cost, and — for requests made of independent parts
(identify: one geodesic per horizon) — how it splits and joins. Routes
(:mod:`service.http.routers.solves`), request parsing and dispatch (:mod:`service.runtime.dispatch`),
job kinds and job schemas (:mod:`service.http.routers.jobs`) all follow from :data:`ENDPOINTS`.

A new endpoint lives in its area's module (``service/endpoints/<area>.py``): its cost estimate,
its solve function, its examples and one :func:`register` call. This module is a leaf that the
areas fill; it imports none of them.

Endpoints travel to worker processes by pickle, so every function in one is a module-level
function (no lambdas). No HTTP imports here: workers import this module.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass, fields
from functools import reduce
from operator import or_
from typing import Any, TypedDict

from pydantic import BaseModel


@dataclass(frozen=True)
class Split:
    """A request solved as independent parts in parallel: ``parts(body)`` are request bodies the
    endpoint's solve function takes (each holding only what its part needs); the response is
    ``prefix + separator.join(part results) + suffix`` with ``frame(body) = (prefix, separator,
    suffix)``, joined on the event loop without parsing the parts."""

    parts: Callable[[Any], list[Any]]
    frame: Callable[[Any], tuple[bytes, bytes, bytes]]


@dataclass(frozen=True)
class Inputs:
    """More arguments of a solve function, fetched on the event loop after validation (from the
    job store): ``key(body)`` says what the request asks for (None: nothing), and
    ``await fetch(key, store)`` returns the extra positional arguments."""

    key: Callable[[Any], Any]
    fetch: Callable[[Any, Any], Awaitable[tuple]]


@dataclass(frozen=True)
class Endpoint:
    """One solve route. ``solve(body, *inputs, time_limit) -> bytes`` runs in a worker (for a
    split endpoint, once per part); ``cost(body)``: estimated seconds on one core. ``response`` is
    what it answers, or ``alternatives`` for some requests (identify on samples, say): the route
    declares their union."""

    kind: str
    path: str
    tag: str
    summary: str
    description: str
    request: type[BaseModel]
    response: type[BaseModel]
    solve: Callable[..., bytes]
    examples: dict
    cost: Callable[[Any], float]
    split: Split | None = None
    inputs: Inputs | None = None
    alternatives: tuple[type[BaseModel], ...] = ()

    @property
    def responses(self) -> tuple[type[BaseModel], ...]:
        """Every model an answer can be, ``response`` first."""
        return (self.response, *self.alternatives)

    @property
    def response_type(self) -> Any:
        """The answer's type: ``response``, or the union of :attr:`responses`."""
        return reduce(or_, self.responses) if self.alternatives else self.response

    def __reduce__(self):
        # an entry of the registry travels to workers as its kind (a few bytes per call); any
        # other endpoint (a test's, say) by value
        if ENDPOINTS.get(self.kind) is self:
            return (_registered, (self.kind,))
        return (Endpoint, tuple(getattr(self, f.name) for f in fields(self)))


def _registered(kind: str) -> Endpoint:
    return ENDPOINTS[kind]


# -- the registry ------------------------------------------------------------------------------

ENDPOINTS: dict[str, Endpoint] = {}
"""Every solve endpoint by kind, in the order the area modules register them (their routes and
job kinds follow it)."""


def register(endpoint: Endpoint) -> Endpoint:
    """Add ``endpoint`` to :data:`ENDPOINTS` (an area module does, once per endpoint, at import)."""
    if endpoint.kind in ENDPOINTS:
        raise ValueError(f"endpoint kind {endpoint.kind!r} is registered twice")
    ENDPOINTS[endpoint.kind] = endpoint
    return endpoint


class Example(TypedDict):
    """An OpenAPI example object (as FastAPI's ``Example``, without importing FastAPI in workers)."""

    summary: str
    value: Any
