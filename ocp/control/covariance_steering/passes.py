"""One solve of the covariance part, by either method, as the orchestration sees it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pass:
    """A pass: its gains K_k (N, m, n), the terminal multiplier Λ (the dual point that certifies
    it), the solver's own status words and whether it reports success, its iterations, solve
    seconds, build seconds and whether the built solver came from the cache."""

    gains: np.ndarray
    multiplier: np.ndarray
    status: str
    success: bool
    iterations: int
    seconds: float
    build_seconds: float = 0.0
    cached: bool = True
