"""The two loops of the entropic map that numpy cannot fuse, compiled by numba (declared with their
signatures and compiled, or loaded from numba's cache, at import: see :mod:`ocp.core.compiled`):
a row-parallel log-sum-exp and softmax of a block of inner products, with an exponential that
vectorises."""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from ocp.core.compiled import kernel

__all__ = ["lse_rows", "softmax_rows"]

#: LLVM may reassociate the reductions (so they vectorise) and contract multiply-adds; no
#: assumption about NaN or infinities (a row's running maximum starts at −∞)
_FAST = {"reassoc", "contract", "nsz", "arcp", "afn"}


@kernel(["float64(float64)"], fastmath=_FAST, inline="always")
def _exp_nonpositive(v: float) -> float:
    """e^v for v ≤ 0 to a relative 3e-12, branch-free so that the loops calling it vectorise (numba's
    ``math.exp`` is a scalar libm call, 5× slower here): v clamped at −46 (e^−46 ≈ 1e-20 of a row's
    largest term, which is 1), then (Taylor₉(v/256))^(2⁸)."""
    v = max(v, -46.0) * (1.0 / 256.0)
    p = 1.0 + v * (
        1.0
        + v
        * (
            1 / 2
            + v * (1 / 6 + v * (1 / 24 + v * (1 / 120 + v * (1 / 720 + v * (1 / 5040 + v * (1 / 40320 + v / 362880))))))
        )
    )
    for _ in range(8):
        p = p * p
    return p


@kernel(["void(float64[:, ::1], float64[::1], float64, float64[::1])"], parallel=True, fastmath=_FAST)
def lse_rows(z: np.ndarray, h: np.ndarray, scale: float, out: np.ndarray) -> None:
    """out[i] = log Σ_j exp(z[i, j]·scale + h[j]), each row in two passes (its max, then the sum)."""
    rows, cols = z.shape
    for i in prange(rows):
        best = -1e300
        for j in range(cols):
            best = max(best, z[i, j] * scale + h[j])
        total = 0.0
        for j in range(cols):
            total += _exp_nonpositive(z[i, j] * scale + h[j] - best)
        out[i] = best + math.log(total)


@kernel(["void(float64[:, ::1], float64[::1], float64)"], parallel=True, fastmath=_FAST)
def softmax_rows(z: np.ndarray, h: np.ndarray, scale: float) -> None:
    """z[i, j] ← softmax_j(z[i, j]·scale + h[j]) in place."""
    rows, cols = z.shape
    for i in prange(rows):
        best = -1e300
        for j in range(cols):
            v = z[i, j] * scale + h[j]
            z[i, j] = v
            best = max(best, v)
        total = 0.0
        for j in range(cols):
            e = _exp_nonpositive(z[i, j] - best)
            z[i, j] = e
            total += e
        inverse = 1.0 / total
        for j in range(cols):
            z[i, j] *= inverse
