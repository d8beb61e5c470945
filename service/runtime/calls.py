"""What a worker process runs around each solver call (no HTTP imports: workers stay lean)."""

from __future__ import annotations

import glob
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from ocp.errors import DomainError
from service.endpoints.common import OVERFLOW, finite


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
