"""Regular grids of cells on a box; values live at cell centres."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Grid:
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    shape: tuple[int, ...]

    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def spacing(self) -> np.ndarray:
        return (np.asarray(self.upper) - np.asarray(self.lower)) / np.asarray(self.shape)

    @property
    def cell_volume(self) -> float:
        return float(np.prod(self.spacing))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def axes(self) -> list[np.ndarray]:
        """Cell-centre coordinates along each axis."""
        return [
            lo + (np.arange(n) + 0.5) * h
            for lo, n, h in zip(self.lower, self.shape, self.spacing)
        ]

    @cached_property
    def centres(self) -> np.ndarray:
        """All cell centres, (size, d), in C order (axis 0 outermost)."""
        mesh = np.meshgrid(*self.axes(), indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)


@dataclass(frozen=True)
class GridDensity:
    """Non-negative values at the cell centres of ``grid``; ``mass`` is Σ values · cell volume
    as given, ``values`` are normalised to unit mass."""

    grid: Grid
    values: np.ndarray  # shape == grid.shape
    mass: float

    @classmethod
    def normalised(cls, grid: Grid, values: np.ndarray) -> "GridDensity":
        mass = float(values.sum() * grid.cell_volume)
        return cls(grid, values / mass, mass)

    def cell_masses(self) -> np.ndarray:
        return (self.values * self.grid.cell_volume).ravel()


def gaussian_on_grid(mean: np.ndarray, cov: np.ndarray, grid: Grid) -> GridDensity:
    """The Gaussian's PDF at the cell centres, renormalised to unit mass on the box.

    This is the Gaussian conditioned on (truncated to) the grid's box and discretised by
    the midpoint rule; a degenerate covariance has no PDF and is refused.
    """
    from .errors import DomainError

    w = np.linalg.eigvalsh(cov)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):
        raise DomainError("a Gaussian with a singular covariance has no density to put on a grid")
    diff = grid.centres - mean
    quad = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(cov), diff)
    values = np.exp(-0.5 * (quad - quad.min())).reshape(grid.shape)
    return GridDensity.normalised(grid, values)
