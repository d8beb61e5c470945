"""Regular grids of cells on a box; values live at cell centres."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .errors import DomainError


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


def _check_mass(values: np.ndarray, what: str) -> np.ndarray:
    if not values.sum() > 0:
        raise DomainError(f"{what} puts no mass on the grid; widen the grid's box")
    return values


def samples_on_grid(points: np.ndarray, masses: np.ndarray, grid: Grid) -> GridDensity:
    """Binning: each point's mass goes to the cell that contains it (a histogram divided by
    the cell volume). Points outside the box are refused, not dropped."""
    lower, spacing = np.asarray(grid.lower), grid.spacing
    idx = np.floor((points - lower) / spacing).astype(np.int64)
    # a point on the upper face belongs to the last cell
    on_upper = np.isclose(points, np.asarray(grid.upper), rtol=0, atol=1e-12 * np.abs(spacing).max())
    idx = np.where(on_upper, np.asarray(grid.shape) - 1, idx)
    outside = np.any((idx < 0) | (idx >= np.asarray(grid.shape)), axis=1)
    if outside.any():
        raise DomainError(
            f"{int(outside.sum())} of {len(points)} points lie outside the grid's box "
            f"(first: {points[np.argmax(outside)].tolist()}); enlarge the box"
        )
    flat = np.ravel_multi_index(tuple(idx.T), grid.shape)
    values = np.bincount(flat, weights=masses, minlength=grid.size).reshape(grid.shape)
    return GridDensity.normalised(grid, _check_mass(values, "the samples"))


def kernel_on_grid(points: np.ndarray, masses: np.ndarray, grid: Grid, bandwidth: float | None = None) -> GridDensity:
    """A Gaussian kernel density estimate of the weighted points at the cell centres
    (scipy's ``gaussian_kde``; ``bandwidth`` is its factor on the data covariance, Scott's rule
    when None), renormalised on the box."""
    from scipy.stats import gaussian_kde

    try:
        kde = gaussian_kde(points.T, bw_method=bandwidth, weights=masses)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DomainError(f"no kernel density estimate of these points: {str(exc).splitlines()[0]}") from None
    values = kde(grid.centres.T).reshape(grid.shape)
    return GridDensity.normalised(grid, _check_mass(values, "the kernel density estimate"))


def scattered_pdf_on_grid(points: np.ndarray, pdf: np.ndarray, grid: Grid) -> GridDensity:
    """Coloured scattered data (points with PDF values) interpolated onto the cell centres,
    as the paper does: piecewise linear on the Delaunay triangulation of the points (in 1-D
    linear between sorted points), 0 outside their convex hull, then renormalised."""
    from scipy.interpolate import LinearNDInterpolator

    if grid.dim == 1:
        order = np.argsort(points[:, 0])
        values = np.interp(grid.axes()[0], points[order, 0], pdf[order], left=0.0, right=0.0)
    else:
        if len(points) < grid.dim + 1:
            raise DomainError(f"interpolating PDF values in {grid.dim}-D needs at least {grid.dim + 1} points")
        try:
            interp = LinearNDInterpolator(points, pdf, fill_value=0.0)
        except Exception as exc:  # scipy's Qhull error for degenerate (e.g. collinear) points
            raise DomainError(f"the points cannot be triangulated: {str(exc).splitlines()[0]}") from None
        values = interp(grid.centres).reshape(grid.shape)
    values = np.maximum(values, 0.0)
    return GridDensity.normalised(grid, _check_mass(values, "the interpolated PDF"))


def gaussian_on_grid(mean: np.ndarray, cov: np.ndarray, grid: Grid) -> GridDensity:
    """The Gaussian's PDF at the cell centres, renormalised to unit mass on the box.

    This is the Gaussian conditioned on (truncated to) the grid's box and discretised by
    the midpoint rule; a degenerate covariance has no PDF and is refused.
    """
    w = np.linalg.eigvalsh(cov)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):
        raise DomainError("a Gaussian with a singular covariance has no density to put on a grid")
    diff = grid.centres - mean
    quad = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(cov), diff)
    values = np.exp(-0.5 * (quad - quad.min())).reshape(grid.shape)
    return GridDensity.normalised(grid, values)
