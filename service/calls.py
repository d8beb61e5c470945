"""What a worker process runs around each solver call (no HTTP imports: workers stay lean)."""

from __future__ import annotations

import dataclasses
import glob
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

import ocp.covariance_steering
import ocp.distances
import ocp.feedback
import ocp.refinement  # noqa: F401
from ocp.errors import DomainError

OVERFLOW = (
    "the computation overflowed or lost all precision (non-finite intermediate or result); "
    "the input's magnitudes are too extreme, rescale them"
)


def _all_finite(value: Any) -> bool:
    if isinstance(value, np.ndarray):
        return bool(np.all(np.isfinite(value))) if value.dtype.kind in "fc" else True
    if isinstance(value, float):
        return math.isfinite(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return all(_all_finite(getattr(value, f.name)) for f in dataclasses.fields(value))
    if isinstance(value, (list, tuple)):
        return all(_all_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_all_finite(v) for v in value.values())
    return True


def finite(result: Any) -> Any:
    """``result``, unless it holds NaN or ∞: then a :class:`DomainError`. Functions that
    serialise their result in the worker check it with this first (JSON has no NaN)."""
    if not _all_finite(result):
        raise DomainError(OVERFLOW)
    return result


def run_checked(fn: Callable[..., Any], args: tuple) -> Any:
    """Run ``fn(*args)``; results with NaN or ∞ become a :class:`DomainError`.

    Floating-point overflow comes from input of extreme magnitude (coordinates of 1e200,
    say), which the schema cannot refuse on its own; saying so beats returning NaN.
    """
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            result = fn(*args)
    except np.linalg.LinAlgError as exc:  # eigen/SVD routines meet inf or NaN from an overflow
        raise DomainError(f"{OVERFLOW} ({exc})") from None
    return finite(result)


def solver_versions() -> dict[str, str]:
    """Versions of the numerical back ends, as installed in the worker processes."""
    import casadi
    import osqp
    import ot
    import scipy

    libs = sorted(glob.glob(os.path.join(os.path.dirname(casadi.__file__), "libipopt.so.*.*.*")))
    ipopt = libs[-1].rsplit("libipopt.so.", 1)[1] if libs else "bundled" if casadi.has_nlpsol("ipopt") else "missing"
    return {
        "casadi": getattr(casadi, "__version__", "unknown"),
        "ipopt": ipopt,
        "osqp": getattr(osqp, "__version__", "unknown"),
        "pot": ot.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
