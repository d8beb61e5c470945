"""Validated numeric building blocks: finite numbers, vectors, matrices, covariances.

JSON ``NaN``/``Infinity`` literals (which Python's JSON parser accepts) and numbers that
overflow to infinity are refused; so are strings and booleans where numbers belong.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, BeforeValidator, Field, PlainSerializer

from models import limits

#: Relative tolerances for covariances: symmetric when max|Σ − Σᵀ| ≤ SYMMETRY_TOL · max|Σ|,
#: positive semidefinite when λ_min ≥ −PSD_TOL · λ_max.
SYMMETRY_TOL = 1e-9
PSD_TOL = 1e-9


class FieldError(ValueError):
    """A model validator's complaint about one of its fields: ``loc`` (relative to the model) is
    appended to the error's location, so the problem names the field, not the whole object."""

    def __init__(self, loc: tuple[str | int, ...], message: str) -> None:
        super().__init__(message)
        self.loc = tuple(loc)

    def __reduce__(self):
        return (type(self), (self.loc, self.args[0]))


FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]


def _cap_length(limit: str, what: str):
    def check(value: Any) -> Any:
        if isinstance(value, list):
            limits.check(limit, len(value), what)
        return value

    return BeforeValidator(check)


def _cap_samples(what: str):
    """:func:`_cap_length` by the sample limit in force (``max_samples``, or a method's own: see
    :func:`models.limits.samples_limited_by`)."""

    def check(value: Any) -> Any:
        if isinstance(value, list):
            limits.check_samples(len(value), what)
        return value

    return BeforeValidator(check)


def _rectangular(rows: list[list[float]]) -> list[list[float]]:
    if not rows or not rows[0]:
        raise ValueError("must be a non-empty list of non-empty rows")
    width = len(rows[0])
    for i, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"ragged matrix: row 0 has {width} entries but row {i} has {len(row)}")
    return rows


Vector = Annotated[list[FiniteFloat], Field(min_length=1), _cap_length("max_dimension", "vector length")]

Matrix = Annotated[
    list[Annotated[list[FiniteFloat], _cap_length("max_dimension", "matrix width")]],
    _cap_length("max_dimension", "matrix height"),
    AfterValidator(_rectangular),
]


def _square(rows: list[list[float]]) -> list[list[float]]:
    if len(rows) != len(rows[0]):
        raise ValueError(f"must be square, got {len(rows)}×{len(rows[0])}")
    return rows


def check_symmetric(S: np.ndarray, what: str = "covariance") -> None:
    """max |S − Sᵀ| ≤ SYMMETRY_TOL · max |S|, or a ValueError naming ``what``."""
    asym = float(np.max(np.abs(S - S.T)))
    if asym > SYMMETRY_TOL * float(np.max(np.abs(S))):
        raise ValueError(f"{what} must be symmetric: max |S − Sᵀ| = {asym:.3g} exceeds {SYMMETRY_TOL:g} × max |S|")


def check_covariance(rows: list[list[float]]) -> list[list[float]]:
    """Square, symmetric and PSD within the stated relative tolerances."""
    S = np.asarray(_square(rows), dtype=float)
    check_symmetric(S)
    w = np.linalg.eigvalsh(0.5 * (S + S.T))
    if w[0] < -PSD_TOL * max(w[-1], 0.0):
        raise ValueError(
            f"covariance must be positive semidefinite: smallest eigenvalue {w[0]:.3g} "
            f"(largest {w[-1]:.3g}, tolerance {PSD_TOL:g} relative)"
        )
    return rows


SquareMatrix = Annotated[Matrix, AfterValidator(_square)]
Covariance = Annotated[Matrix, AfterValidator(check_covariance)]


def as_array(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=float)


def symmetric_array(rows: list[list[float]]) -> np.ndarray:
    S = as_array(rows)
    return 0.5 * (S + S.T)


#: the JSON schema of a numeric array sent as ``?arrays=base64`` asks
ENCODED_ARRAY_SCHEMA = {
    "type": "object",
    "title": "EncodedArray",
    "description": "a numeric array as little-endian C-order bytes, base64: in answers with `?arrays=base64`, and in requests for any large array",
    "properties": {
        "dtype": {"type": "string", "enum": ["float64", "float32"]},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["dtype", "shape", "data"],
}


def decode_array(value: Any) -> Any:
    """An encoded array (``{"dtype", "shape", "data"}``) as nested lists; anything else as it is.
    Lets a client send back what ``?arrays=base64`` gave it (an identify result to simulate)."""
    a = decode_ndarray(value)
    return a.tolist() if isinstance(a, np.ndarray) else a


def decode_ndarray(value: Any) -> Any:
    """An encoded array (``{"dtype", "shape", "data"}``) as a float64 ndarray; anything else as
    it is."""
    if not isinstance(value, dict):
        return value
    import base64
    import binascii

    dtype = {"float64": "<f8", "float32": "<f4"}.get(str(value.get("dtype")))
    shape = value.get("shape")
    if (
        dtype is None
        or not isinstance(shape, list)
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
    ):
        raise ValueError("an encoded array needs dtype float64 or float32, shape (non-negative integers) and data")
    try:
        raw = base64.b64decode(value.get("data", ""), validate=True)
    except (binascii.Error, TypeError):
        raise ValueError("data of an encoded array must be base64") from None
    a = np.frombuffer(raw, dtype=dtype)
    if a.size != int(np.prod(shape)):
        raise ValueError(
            f"data of an encoded array holds {a.size} numbers, its shape {shape} needs {int(np.prod(shape))}"
        )
    return a.reshape(shape).astype(float)


def encode_ndarray(value: Any) -> Any:
    """An ndarray as an encoded array (float64, exact); anything else as it is: how a request that
    holds a decoded array is stored (a job's request) and read back."""
    if not isinstance(value, np.ndarray):
        return value
    import base64

    a = np.ascontiguousarray(value, dtype="<f8")
    return {"dtype": "float64", "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode("ascii")}


class EncodedArray(BaseModel):
    """A numeric array as the base64 of its little-endian C-order bytes: what ``?arrays=base64``
    answers, and what a request may send for a large array (the OpenAPI document's component is
    :data:`ENCODED_ARRAY_SCHEMA`)."""

    dtype: Literal["float64", "float32"]
    shape: list[Annotated[int, Field(ge=0)]]
    data: Annotated[str, Field(json_schema_extra={"contentEncoding": "base64"})]


def encodable(json_form: Any) -> BeforeValidator:
    """The mark of a request field that also takes an :class:`EncodedArray` besides its JSON form
    ``json_form``, decoded to nested lists and validated as the JSON form is (sample points,
    evaluation points: at most ``max_samples`` rows); the OpenAPI document offers both."""
    return BeforeValidator(decode_array, json_schema_input_type=json_form | EncodedArray)


#: an array on a grid in a request: nested lists following the grid's shape, or one encoded array,
#: decoded to a float ndarray (checked as a whole by the model against its grid: 1024² at once,
#: not a million list items) and stored back encoded (a job's request)
GridValues = Annotated[
    Any,
    BeforeValidator(decode_ndarray, json_schema_input_type=list[Any] | EncodedArray),
    PlainSerializer(encode_ndarray),
]
