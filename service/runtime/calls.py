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
    """Versions of the numerical back ends installed for the worker processes, read from their
    distributions' metadata (importing POT and CasADi for it would make ``/readyz`` wait for
    seconds of imports)."""
    import importlib.metadata
    import importlib.util

    import scipy

    spec = importlib.util.find_spec("casadi")
    where = list(spec.submodule_search_locations or []) if spec else []
    libs = sorted(glob.glob(os.path.join(where[0], "libipopt.so.*.*.*"))) if where else []
    if libs:
        ipopt = libs[-1].rsplit("libipopt.so.", 1)[1]
    else:  # a build that links IPOPT otherwise: ask CasADi
        import casadi

        ipopt = "bundled" if casadi.has_nlpsol("ipopt") else "missing"

    def version(dist: str) -> str:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return "unknown"

    return {
        "casadi": version("casadi"),
        "ipopt": ipopt,
        "osqp": version("osqp"),
        "pot": version("pot"),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
