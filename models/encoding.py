"""How the numeric arrays of a grid are written in a response: nested JSON lists, or the base64 of
their float64 or float32 bytes, chosen per request (``?arrays=``) around the solve by
:func:`arrays_as`.
"""

from __future__ import annotations

import base64
from contextlib import contextmanager
from contextvars import ContextVar
from enum import StrEnum
from typing import Any

import numpy as np


class ArrayEncoding(StrEnum):
    """How grid arrays are written: nested JSON lists, or base64 of their float64 bytes (exact), or
    of their float32 bytes (``base64_float32``: 7 significant digits, half the size)."""

    json = "json"
    base64 = "base64"
    base64_float32 = "base64_float32"


#: the encoding grid arrays are dumped in (set around a solve by :func:`arrays_as`)
_array_encoding: ContextVar[ArrayEncoding] = ContextVar("densitrack_array_encoding", default=ArrayEncoding.json)


@contextmanager
def arrays_as(encoding: ArrayEncoding):
    token = _array_encoding.set(ArrayEncoding(encoding))
    try:
        yield
    finally:
        _array_encoding.reset(token)


def _dump_grid_array(value: Any) -> Any:
    encoding = _array_encoding.get()
    if encoding is not ArrayEncoding.json:
        if isinstance(value, dict):  # encoded already (a stored result read back)
            return value
        dtype, name = ("<f4", "float32") if encoding is ArrayEncoding.base64_float32 else ("<f8", "float64")
        a = np.ascontiguousarray(value, dtype=dtype)
        return {"dtype": name, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode("ascii")}
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
