"""Regular grids of cells on a box; values live at cell centres."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ocp.errors import DomainError


@dataclass(frozen=True)
class Grid:
    """A regular grid of ``shape`` cells on the box [``lower``, ``upper``]; values live at the cell
    centres, axis 0 outermost."""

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
        return [lo + (np.arange(n) + 0.5) * h for lo, n, h in zip(self.lower, self.shape, self.spacing, strict=True)]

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
    def normalised(cls, grid: Grid, values: np.ndarray) -> GridDensity:
        mass = float(values.sum() * grid.cell_volume)
        return cls(grid, values / mass, mass)

    def cell_masses(self) -> np.ndarray:
        return (self.values * self.grid.cell_volume).ravel()


#: a cell has mass when it holds at least this share of its density's heaviest cell's: below it
#: lie the tails (about this share of a 2-D Gaussian's mass), which would make a coupling of cell
#: masses several times larger (two bumps of sd 0.25 on 48²: 2304 positive cells, 1126 with mass)
MASS_THRESHOLD = 1e-6


def with_mass(values) -> np.ndarray:
    """Which cells of a grid density's ``values`` have mass (:data:`MASS_THRESHOLD`)."""
    values = np.asarray(values, dtype=float)
    top = float(values.max()) if values.size else 0.0
    return (values >= MASS_THRESHOLD * top) & (values > 0)


def check_box(grid: Grid) -> None:
    """A box whose squared size is finite (transport costs are squared lengths)."""
    extent = np.asarray(grid.upper, float) - np.asarray(grid.lower, float)
    if not (np.all(extent > 0) and np.isfinite(float(extent.max()) ** 2 * 4)):
        raise DomainError("the grid's box is too large (its squared size overflows); rescale it", ("grid",))


def block_mean(f: np.ndarray, k: int, d: int | None = None) -> np.ndarray:
    """The mean over blocks of k cells per axis of the last ``d`` axes (all by default): a
    density's mass kept on the coarser grid; the components of a (d, *shape) field averaged each."""
    d = f.ndim if d is None else d
    if k == 1:
        return f
    lead = f.ndim - d
    shape = list(f.shape[:lead])
    for n in f.shape[lead:]:
        shape += [n // k, k]
    return f.reshape(shape).mean(axis=tuple(lead + 2 * i + 1 for i in range(d)))


def unit_density(grid: Grid, values, name: str) -> np.ndarray:
    """``values`` at the cell centres of ``grid`` as a density of unit mass (Σ ρ · cell volume
    = 1); refused (naming ``name``) when of the wrong shape, negative, non-finite or massless."""
    values = np.asarray(values, dtype=float)
    shape = tuple(grid.shape)
    if values.shape != shape:
        raise DomainError(f"{name} has shape {values.shape}, the grid {shape}", (name,))
    if not np.all(np.isfinite(values)) or values.min() < 0:
        raise DomainError(f"{name} must be finite and non-negative", (name,))
    total = values.sum()
    if not total > 0:
        raise DomainError(f"{name} has no mass on the grid", (name,))
    # values / (Σ values · cell volume), written so it cannot overflow early
    density = (values / total) / grid.cell_volume
    if not np.all(np.isfinite(density)):
        raise DomainError(f"{name}: the density overflows on cells this small; rescale the grid", (name,))
    return density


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


SUPPORT_EDGE_FACTOR = 3.0
"""In 2-D and 3-D, interpolation of PDF values spans only the Delaunay simplices whose longest
edge is at most this many times the median one: the samples' support, not their convex hull.
(For uniform points in a square 1–2 % of the triangles are longer, slivers along the hull.)"""


def scattered_pdf_on_grid(points: np.ndarray, pdf: np.ndarray, grid: Grid) -> GridDensity:
    """Coloured scattered data (points with PDF values) interpolated onto the cell centres,
    as the paper does: piecewise linear on the Delaunay triangulation of the points (in 1-D
    linear between sorted points, 0 outside them), then renormalised.

    In 2-D and 3-D the interpolant is 0 outside the samples' support: outside the convex hull,
    and in every simplex with an edge longer than ``SUPPORT_EDGE_FACTOR`` × the median longest
    edge. A simplex that long bridges a gap the samples leave empty — between the arms of a
    density the flow has drawn into a curved filament (the Duffing data at later times) — and
    linear interpolation across it would put mass where there is none (measured on the late
    Duffing horizons, 4000 samples at 64²: the exact LP between the gridded observations 14–112 %
    above the samples' own W², and a model that took the samples no closer to the next
    observation than they started). In 1-D the gaps between sorted uniform points are
    exponentially distributed (12 % of them exceed 3× the median), so no such rule is applied
    there."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import Delaunay, QhullError

    centres = grid.centres
    if grid.dim == 1:
        order = np.argsort(points[:, 0])
        x, y = points[order, 0], pdf[order]
        values = np.interp(centres[:, 0], x, y, left=0.0, right=0.0)
    else:
        if len(points) < grid.dim + 1:
            raise DomainError(f"interpolating PDF values in {grid.dim}-D needs at least {grid.dim + 1} points")
        try:
            tri = Delaunay(points)
        except (QhullError, ValueError) as exc:  # degenerate (e.g. collinear) points
            raise DomainError(f"the points cannot be triangulated: {str(exc).splitlines()[0]}") from None
        corners = points[tri.simplices]  # (simplices, d + 1, d)
        longest = np.zeros(len(corners))
        for i, j in itertools.combinations(range(grid.dim + 1), 2):
            np.maximum(longest, np.linalg.norm(corners[:, i] - corners[:, j], axis=1), out=longest)
        inside = longest <= SUPPORT_EDGE_FACTOR * np.median(longest)
        simplex = tri.find_simplex(centres)
        values = LinearNDInterpolator(tri, pdf, fill_value=0.0)(centres)
        values[(simplex < 0) | ~inside[simplex]] = 0.0
    values = np.maximum(values, 0.0).reshape(grid.shape)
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
