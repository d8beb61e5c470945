"""Request bodies of every solve kind, and their validation — in the worker processes.

The event loop never parses a solve's JSON: a 30 MB identify request takes a second to
validate, and a 10×10 covariance's eigendecomposition is a quarter of a closed form's cost.
The loop passes the raw bytes to a worker, which validates them here (with the request's
limits), so the loop stays free whatever arrives. A body that does not validate becomes
:class:`InvalidRequest`, answered 422 exactly as FastAPI's own validation errors are.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from models.limits import Limits, current_limits


def _job_model(kind: str, model: type[BaseModel]) -> type[BaseModel]:
    return create_model(
        "".join(w.capitalize() for w in kind.split("_")) + "Job",
        __config__=ConfigDict(extra="forbid"),
        __doc__=f"A `{kind}` job: `request` is the body of its endpoint.",
        kind=(Literal[kind], ...),
        request=(model, ...),
        time_limit=(Optional[Annotated[float, Field(gt=0, allow_inf_nan=False)]],
                    Field(None, description="wall-time limit of the run, seconds (at most the server's job_time_limit)")),
    )


_SUBMISSIONS: dict[tuple, Any] = {}


def job_submission(requests: dict[str, type[BaseModel]]) -> Any:
    """The body of ``POST /v1/jobs`` for the kinds ``requests`` maps to their request models: a
    union of ``{"kind", "request", "time_limit"?}`` models discriminated by ``kind``."""
    key = tuple(requests.items())
    if key not in _SUBMISSIONS:
        models = tuple(_job_model(kind, model) for kind, model in requests.items())
        _SUBMISSIONS[key] = Annotated[Union[models], Field(discriminator="kind")] if len(models) > 1 else models[0]
    return _SUBMISSIONS[key]


class InvalidRequest(Exception):
    """The body does not validate; ``errors``: ``{"loc", "msg"}`` items, ``loc`` from the body."""

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        super().__init__(f"{len(errors)} validation errors")
        self.errors = errors

    def __reduce__(self):
        return (type(self), (self.errors,))


def error_items(errors: list[dict[str, Any]], prefix: tuple = ()) -> list[dict[str, Any]]:
    """pydantic's error dicts as problem items: a location path of keys and indices, a message."""
    items = []
    for err in errors:
        loc = [*prefix, *(p for p in err.get("loc", ()) if isinstance(p, (str, int)))]
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if err.get("type") == "json_invalid":
            msg = f"request body is not valid JSON: {err.get('ctx', {}).get('error', msg)}"
        items.append({"loc": loc, "msg": msg})
    return items


@contextmanager
def limits_in_force(limits: Limits):
    """The service's size limits, as validators (and checks after them) see them."""
    token = current_limits.set(limits)
    try:
        yield
    finally:
        current_limits.reset(token)


def parse(model: Any, raw: bytes) -> Any:
    """``raw`` validated as ``model`` (a model class or a type), under the limits in force."""
    try:
        if isinstance(model, type) and issubclass(model, BaseModel):
            return model.model_validate_json(raw)
        return _adapter(model).validate_json(raw)
    except ValidationError as exc:
        raise InvalidRequest(error_items(exc.errors(include_url=False, include_context=True), ("body",))) from None


_ADAPTERS: dict[int, Any] = {}


def _adapter(tp):
    from pydantic import TypeAdapter

    key = id(tp)
    if key not in _ADAPTERS:
        _ADAPTERS[key] = TypeAdapter(tp)
    return _ADAPTERS[key]
