"""What density steering returns: the policy, affine (Gaussians), per sample (samples) or a
feedback on a grid (grids), and its cost."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.core.grid import Grid
from ocp.core.grid_map import evaluate_on_grid


@dataclass(frozen=True)
class AffinePolicy:
    """``u_k = gains[k] (x_k − means[k]) + feedforward[k]``; the state's law at step k is
    N(means[k], covariances[k])."""

    gains: np.ndarray  # (N, m, d)
    feedforward: np.ndarray  # (N, m)
    means: np.ndarray  # (N+1, d)
    covariances: np.ndarray  # (N+1, d, d)

    def controls(self, step: int, states: np.ndarray) -> np.ndarray:
        return (states - self.means[step]) @ self.gains[step].T + self.feedforward[step]


@dataclass(frozen=True)
class SamplePolicy:
    """Each initial sample's path: ``states`` (N+1, n, d) and ``controls`` (N, n, m).

    Where the plan sends a sample's mass to one target point (equal counts and weights: the
    LP's optimum is a permutation), ``states[N]`` are target points; where it splits a sample's
    mass, ``states[N]`` is the barycentre of the points it goes to (the barycentric projection)
    and the paths' energy is at most the cost."""

    states: np.ndarray
    controls: np.ndarray

    def controls_at(self, step: int, states: np.ndarray) -> np.ndarray:
        """The input of the path whose state at ``step`` is nearest each of ``states``."""
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(self.states[step]).query(states)
        return self.controls[step][nearest]


@dataclass(frozen=True)
class GridPolicy:
    """The feedback ``controls[k]`` (m, *grid.shape) at the cell centres of ``grid`` at each step:
    multilinear between the centres, the nearest centre's value outside them."""

    grid: Grid
    controls: np.ndarray  # (N, m, *shape)

    def controls_at(self, step: int, states: np.ndarray) -> np.ndarray:
        return evaluate_on_grid(self.grid, self.controls[step], states)


@dataclass(frozen=True)
class SteeringResult:
    """A density-steering answer: its cost, the method that coupled the end points, the reported
    times and the policy."""

    cost: float  # E Σ u_kᵀ R u_k (discrete), E ∫ uᵀ R u dt (continuous)
    method: str
    times: np.ndarray
    policy: AffinePolicy | SamplePolicy | GridPolicy
