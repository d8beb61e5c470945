"""Exceptions that cross the service's rooms: raised in one (a worker, the lanes, the job store),
turned into problem details by another (:mod:`service.http.problem_details`). A leaf: it imports
nothing of the service."""

from __future__ import annotations

from typing import Any


class InvalidRequest(Exception):
    """The body does not validate; ``errors``: ``{"loc", "msg"}`` items, ``loc`` from the body."""

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        super().__init__(f"{len(errors)} validation errors")
        self.errors = errors

    def __reduce__(self):
        return (type(self), (self.errors,))


class ServiceUnavailable(Exception):
    """The service cannot take the request now (a worker crashed and is being replaced, the
    queue is full); the client should retry after ``retry_after`` seconds."""

    def __init__(self, detail: str, retry_after: int = 1) -> None:
        super().__init__(detail)
        self.retry_after = retry_after


class Abandoned(Exception):
    """Nobody waits for the answer any more (the client of a synchronous request left)."""
