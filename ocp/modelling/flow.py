"""A vector field given on a grid at a sequence of times, and the flow it generates.

The identified model of Problem 1.2 is piecewise in time: on each horizon [t_j, t_{j+1}]
the Benamou–Brenier velocity, known at the cell centres at a few frame times. Within a
horizon v(x, t) is multilinear in x between cell centres (constant beyond the outermost
centres, where the no-flux field is ≈ 0) and linear in t between frame times;
trajectories are integrated by the classical Runge–Kutta method, ``substeps`` steps
between consecutive frame (or output) times, each step inside one horizon.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from ocp.core.grid import Grid
from ocp.errors import DomainError, SolverFailure


@dataclass
class Horizon:
    """One horizon's velocity field: the frame times (physical time) and the velocities at them on
    the grid."""

    times: np.ndarray  # (F,) increasing frame times, first = t_j, last = t_{j+1}
    velocities: np.ndarray  # (F, d, *grid.shape)


class PiecewiseField:
    """The velocity field of consecutive horizons as one function of (t, x): multilinear in space on
    the grid (clamped outside it), linear in time between a horizon's frames."""

    def __init__(self, grid: Grid, horizons: list[Horizon]):
        self.grid = grid
        self.horizons = horizons
        axes = grid.axes()
        self._lo = np.array([a[0] for a in axes])
        self._hi = np.array([a[-1] for a in axes])
        self._interp = [
            [[RegularGridInterpolator(axes, v[i]) for i in range(grid.dim)] for v in h.velocities] for h in horizons
        ]
        self.starts = np.array([h.times[0] for h in horizons])

    @property
    def span(self) -> tuple[float, float]:
        return float(self.horizons[0].times[0]), float(self.horizons[-1].times[-1])

    def horizon_of(self, t: float) -> int:
        """The horizon containing t (the later one at a boundary)."""
        lo, hi = self.span
        if not lo <= t <= hi:
            raise DomainError(f"t = {t} is outside the model's time span [{lo}, {hi}]")
        return int(np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.horizons) - 1))

    def velocity(self, x: np.ndarray, t: float, horizon: int | None = None) -> np.ndarray:
        """v(x, t) for points x (N, d), from ``horizon`` (by default the one containing t)."""
        j = self.horizon_of(t) if horizon is None else horizon
        times = self.horizons[j].times
        k = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2))
        w = float(np.clip((t - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0))
        xc = np.clip(x, self._lo, self._hi)
        at = lambda f: np.stack([g(xc) for g in self._interp[j][f]], axis=1)  # noqa: E731
        return (1 - w) * at(k) + w * at(k + 1)

    def integrate(
        self, points: np.ndarray, t0: float, times: list[float], substeps: int = 4, time_limit: float = float("inf")
    ) -> list[np.ndarray]:
        """The points (N, d) at each of ``times`` (≥ t0, within the span), by RK4; refused
        when it takes longer than ``time_limit`` seconds."""
        deadline = time.perf_counter() + time_limit
        lo, hi = self.span
        if not lo <= t0 <= hi or any(not t0 <= t <= hi for t in times):
            raise DomainError(f"output times must lie in [t0, {hi}] and t0 in [{lo}, {hi}]")
        end = max(times, default=t0)
        frame_times = np.concatenate([h.times for h in self.horizons])
        knots = np.unique(np.r_[frame_times, t0, times])
        knots = knots[(knots >= t0) & (knots <= end)]
        x = np.array(points, dtype=float)
        at = {float(t0): x.copy()}
        for a, b in pairwise(knots):
            if time.perf_counter() > deadline:
                raise SolverFailure(f"the simulation took longer than the time limit ({time_limit:g} s)")
            j = self.horizon_of(0.5 * (a + b))
            h = (b - a) / substeps
            for k in range(substeps):
                s = a + k * h
                k1 = self.velocity(x, s, j)
                k2 = self.velocity(x + 0.5 * h * k1, s + 0.5 * h, j)
                k3 = self.velocity(x + 0.5 * h * k2, s + 0.5 * h, j)
                k4 = self.velocity(x + h * k3, s + h, j)
                x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
            at[float(b)] = x.copy()
        return [at[float(t)] for t in times]
