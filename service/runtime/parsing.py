"""Request bodies of every solve kind, and their validation — in the worker processes.

The event loop never parses a solve's JSON: a 30 MB identify request takes a second to
validate, and a 10×10 covariance's eigendecomposition is a quarter of a closed form's cost.
The loop passes the raw bytes to a worker, which validates them here (with the request's
limits), so the loop stays free whatever arrives. A body that does not validate becomes
:class:`InvalidRequest`, answered 422 exactly as FastAPI's own validation errors are.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Sequence
from contextlib import contextmanager
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from models.arrays import FieldError
from models.limits import LimitExceeded, Limits, LimitViolation, collecting, current_limits
from service.errors import InvalidRequest


def _job_model(kind: str, model: type[BaseModel]) -> type[BaseModel]:
    return create_model(
        "".join(w.capitalize() for w in kind.split("_")) + "Job",
        __config__=ConfigDict(extra="forbid"),
        __doc__=f"A `{kind}` job: `request` is the body of its endpoint.",
        kind=(Literal[kind], ...),  # type: ignore[arg-type]  # a literal made at run time
        request=(model, ...),
        time_limit=(
            Annotated[float, Field(gt=0, allow_inf_nan=False)] | None,
            Field(None, description="wall-time limit of the run, seconds (at most the server's job_time_limit)"),
        ),
    )


_SUBMISSIONS: dict[tuple, Any] = {}


def job_submission(requests: dict[str, type[BaseModel]]) -> Any:
    """The body of ``POST /v1/jobs`` for the kinds ``requests`` maps to their request models: a
    union of ``{"kind", "request", "time_limit"?}`` models discriminated by ``kind``."""
    key = tuple(requests.items())
    if key not in _SUBMISSIONS:
        models = tuple(_job_model(kind, model) for kind, model in requests.items())
        union = functools.reduce(operator.or_, models)  # Union[...] of a tuple built at run time
        _SUBMISSIONS[key] = Annotated[union, Field(discriminator="kind")] if len(models) > 1 else models[0]
    return _SUBMISSIONS[key]


def error_items(errors: Sequence[Any], prefix: tuple = ()) -> list[dict[str, Any]]:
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
    """``raw`` validated as ``model`` (a model class or a type), under the limits in force; a body
    that does not validate raises :class:`InvalidRequest` with the errors in the request's terms
    (:func:`request_errors`)."""
    try:
        return _validate(model, raw)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_context=True)
    except LimitExceeded:
        # over a limit, and maybe invalid elsewhere too: whichever field pydantic reached first
        # must not decide the answer (a 413 for a body whose other fields are malformed)
        errors = _errors_besides_limits(model, raw)
        if not errors:
            raise
    raise InvalidRequest(request_errors(model, raw, errors)) from None


def _errors_besides_limits(model: Any, raw: bytes) -> list[Any]:
    """The validation errors of a body that is over a limit, the limits among them, when it has
    others; none when the limits are all that is wrong with it."""
    with collecting():
        try:
            _validate(model, raw)
        except ValidationError as exc:
            errors = exc.errors(include_url=False, include_context=True)
            if not all(isinstance(e.get("ctx", {}).get("error"), LimitViolation) for e in errors):
                return errors
    return []


def _validate(model: Any, raw: bytes) -> Any:
    if isinstance(model, type) and issubclass(model, BaseModel):
        return model.model_validate_json(raw)
    return _adapter(model).validate_json(raw)


def request_errors(model: Any, raw: bytes, errors: Sequence[Any]) -> list[dict[str, Any]]:
    """pydantic's errors as problem items whose ``loc`` is the path in the request's own JSON:
    without the tags pydantic inserts for union members (``source.gaussian.cov`` is
    ``source.cov``); an unknown field names the closest valid one; a missing or unknown ``kind``
    lists the kinds allowed there."""
    import json

    try:
        document = json.loads(raw)
    except ValueError:  # not JSON at all: pydantic's own words
        return error_items(errors, ("body",))
    schema = _schema(model)
    items = []
    for err in errors:
        loc, node, value = [], schema, document
        raw_loc = [p for p in err.get("loc", ()) if isinstance(p, (str, int))]
        parent = (schema, document)
        for i, p in enumerate(raw_loc):
            last = i == len(raw_loc) - 1
            if isinstance(value, dict) and value.get("kind") == p and _tags(node, value):
                node = _member(node, value)  # the tag pydantic puts before a discriminated union member's fields
                continue
            if (isinstance(value, dict) and p in value) or (
                isinstance(value, list) and isinstance(p, int) and 0 <= p < len(value)
            ):
                parent = (node, value)
                loc.append(p)
                node, value = _child(node, value, p), value[p]  # type: ignore[index]  # the test above
            elif isinstance(value, dict) and isinstance(p, str) and err.get("type") == "value_error":
                continue  # a value error names present fields only: ``p`` is a union member's tag
            elif last or not isinstance(p, str):
                parent = (node, value)
                loc.append(p)
            # else: a member tag of a plain union (``list[float]``, ``function-after[…]``): not in the JSON
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        cause = (err.get("ctx") or {}).get("error")
        if isinstance(cause, FieldError):  # a model's validator naming one of its fields
            loc.extend(cause.loc)
        kind = err.get("type")
        if kind == "json_invalid":
            msg = f"request body is not valid JSON: {err.get('ctx', {}).get('error', msg)}"
        elif kind == "extra_forbidden" and loc and isinstance(loc[-1], str):
            import difflib

            allowed = sorted(_properties(*parent))
            close = difflib.get_close_matches(loc[-1], allowed, n=1, cutoff=0.6)
            if loc[-1] in allowed:  # a union member takes it, not the one the value was read as
                msg = f"field {loc[-1]!r} does not go with the kind given here (give the kind that takes it)"
            else:
                msg = (
                    f"unknown field {loc[-1]!r}"
                    + (f"; did you mean {close[0]!r}?" if close else "")
                    + (f" (allowed here: {', '.join(allowed)})" if allowed else "")
                )
        elif kind in ("union_tag_not_found", "union_tag_invalid"):
            tags = _tags(node, value)
            found = value.get("kind") if isinstance(value, dict) else None
            msg = (f"unknown kind {found!r}" if kind == "union_tag_invalid" else "kind is required") + (
                f": one of {', '.join(repr(t) for t in tags)}" if tags else ""
            )
        items.append({"loc": ["body", *loc], "msg": msg})
    return items


_SCHEMAS: dict[int, dict] = {}


def _schema(model: Any) -> dict:
    key = id(model)
    if key not in _SCHEMAS:
        schema = _adapter(model).json_schema(mode="validation")
        _SCHEMAS[key] = {"root": schema, "defs": schema.get("$defs", {})}
    return _SCHEMAS[key]


def _resolve(node: Any, schema_root: dict, value: Any) -> list[dict]:
    """The object schemas ``node`` can be for ``value``: ``$ref`` followed, unions opened (a
    discriminated one by the value's tag)."""
    if not isinstance(node, dict):
        return []
    defs = schema_root["defs"]
    if "$ref" in node:
        return _resolve(defs.get(node["$ref"].rsplit("/", 1)[-1], {}), schema_root, value)
    branches = node.get("oneOf") or node.get("anyOf") or node.get("allOf")
    if branches:
        disc = node.get("discriminator")
        mapping = disc.get("mapping", {}) if disc else {}
        tag = value.get(disc["propertyName"]) if disc and isinstance(value, dict) else None
        if isinstance(tag, str) and tag in mapping:  # a tag of any JSON type may come
            return _resolve({"$ref": mapping[tag]}, schema_root, value)
        out = []
        for b in branches:
            out.extend(_resolve(b, schema_root, value))
        return out
    return [node]


def _wrap(node: Any, root: dict) -> Any:
    """A schema node inside the document ``root`` (whose ``$defs`` its references name)."""
    return {"__node__": node, "__root__": root}


def _properties(node: Any, value: Any) -> set[str]:
    root, inner = _unwrap(node)
    names: set[str] = set()
    for n in _resolve(inner, root, value):
        names.update(n.get("properties", {}))
    return names


def _tags(node: Any, value: Any) -> list[str]:
    root, inner = _unwrap(node)
    for n in _union_nodes(inner, root):
        disc = n.get("discriminator")
        if disc:
            return list(disc.get("mapping", {}))
    return []


def _union_nodes(node: Any, root: dict) -> list[dict]:
    if not isinstance(node, dict):
        return []
    if "$ref" in node:
        return _union_nodes(root["defs"].get(node["$ref"].rsplit("/", 1)[-1], {}), root)
    out = [node]
    for b in node.get("anyOf", []) + node.get("allOf", []):
        out.extend(_union_nodes(b, root))
    return out


def _unwrap(node: Any) -> tuple[dict, Any]:
    if isinstance(node, dict) and "__root__" in node:
        return node["__root__"], node["__node__"]
    # the top of a document: ``_schema``'s value
    return node, node["root"]


def _member(node: Any, value: Any) -> Any:
    """The member of the union ``node`` that the tag of ``value`` names."""
    root, inner = _unwrap(node)
    members = _resolve(inner, root, value)
    return _wrap(members[0] if len(members) == 1 else {"anyOf": members}, root)


def _child(node: Any, value: Any, key: Any) -> Any:
    root, inner = _unwrap(node)
    for n in _resolve(inner, root, value):
        if isinstance(key, int):
            if "items" in n:
                return _wrap(n["items"], root)
            if "prefixItems" in n and key < len(n["prefixItems"]):
                return _wrap(n["prefixItems"][key], root)
        elif key in n.get("properties", {}):
            return _wrap(n["properties"][key], root)
    return _wrap({}, root)


_ADAPTERS: dict[int, Any] = {}


def _adapter(tp):
    from pydantic import TypeAdapter

    key = id(tp)
    if key not in _ADAPTERS:
        _ADAPTERS[key] = TypeAdapter(tp)
    return _ADAPTERS[key]
