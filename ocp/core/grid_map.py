"""A transport map known at the cell centres of a grid, whatever computed it.

Every grid method of :mod:`ocp.maps` returns a :class:`GridMap`: the map T at the cell centres,
the convex potential u with T = ∇u where the method has one, its W₂² estimate, and how the solve
ended. What follows from the map alone is here, the same for every method: evaluation at any
point, the push-forward of the source on the grid, and the displacement interpolation
ρ(s) = ((1 − s) Id + s T)#ρ₀.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ocp.core.grid import Grid
from ocp.core.report import SolverReport

#: the most points a push-forward deposits (cells × sub-cells)
SUBCELL_POINTS = 1_000_000


@dataclass(frozen=True)
class MapFrame:
    """The displacement interpolant at ``s`` on the grid (unit mass)."""

    s: float
    density: np.ndarray


@dataclass
class GridMap:
    """T at the cell centres of ``grid``: ``images`` (d, *shape); ``potential`` u (shape) or None.

    ``squared_distance`` is the method's W₂² (the dual value for ``static``, ∫|T − x|² dρ₀ for the
    others); ``residual`` the push-forward's mismatch ½ ∫ |T#ρ₀ − ρ₁| in mass units, the source's
    cell masses deposited multilinearly at their images (``static``: its own push-forward).
    """

    grid: Grid
    source: np.ndarray  # ρ₀ at the centres, unit mass
    target: np.ndarray  # ρ₁
    images: np.ndarray
    potential: np.ndarray | None
    squared_distance: float
    method: str
    status: str
    iterations: int
    seconds: float
    residual: float = float("nan")
    build_seconds: float = 0.0
    negative_mass: float = 0.0
    #: the method's own interpolation of the frames (static: pushed from both ends), if it has one
    interpolate: Callable[[float], np.ndarray] | None = field(default=None, repr=False)
    #: monge_ampere: how far along its continuation the target was reached (1: the given target)
    continuation: float = 1.0
    #: monge_ampere: the scheme whose solution this is ("centred" or "monotone")
    scheme: str | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.residual):
            self.residual = mismatch(self.grid, self.pushforward(), self.target)

    @property
    def report(self) -> SolverReport:
        return SolverReport.of(
            self.method, self.status, self.iterations, self.seconds - self.build_seconds, self.build_seconds
        )

    @property
    def converged(self) -> bool:
        return self.report.converged

    @property
    def primal_squared_distance(self) -> float:
        """∫ |T(x) − x|² ρ₀(x) dx at the cell centres."""
        x = self.grid.centres.T.reshape(self.images.shape)
        return float(np.sum(self.source * np.sum((self.images - x) ** 2, axis=0)) * self.grid.cell_volume)

    @property
    def energy_change(self) -> float:
        """Relative gap between the map's own cost and the reported W₂² (0 when they are one)."""
        return abs(self.primal_squared_distance - self.squared_distance) / max(abs(self.squared_distance), 1e-300)

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        return (self.images,) if self.potential is None else (self.images, self.potential)

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """T at arbitrary points, (n, d): see :func:`evaluate_on_grid`."""
        return evaluate_on_grid(self.grid, self.images, points)

    def pushforward(self, s: float = 1.0) -> np.ndarray:
        """((1 − s) Id + s T)#ρ₀ on the grid (unit mass, non-negative). Each cell is split into k^d
        equal sub-cells (k ≤ 4, fewer on large grids) carrying its mass evenly; their centres are
        moved by the interpolated map and deposited multilinearly on the cell centres. Pushing the
        cell centres alone would leave holes wherever the map expands."""
        grid = self.grid
        k = int(max(1, min(4, np.floor((SUBCELL_POINTS / grid.size) ** (1 / grid.dim)))))
        offsets = (np.arange(k) + 0.5) / k - 0.5
        sub = np.stack(np.meshgrid(*[offsets] * grid.dim, indexing="ij"), -1).reshape(-1, grid.dim) * grid.spacing
        points = (grid.centres[:, None, :] + sub[None, :, :]).reshape(-1, grid.dim)
        moved = (1 - s) * points + s * self.evaluate(points)
        masses = np.repeat(self.source.ravel() * grid.cell_volume / k**grid.dim, k**grid.dim)
        return deposit(grid, moved, masses)

    def frame(self, s: float) -> MapFrame:
        s = float(np.clip(s, 0.0, 1.0))
        if s == 0.0:
            return MapFrame(s, self.source.copy())
        if s == 1.0:
            return MapFrame(s, self.target.copy())
        return MapFrame(s, self.interpolate(s) if self.interpolate is not None else self.pushforward(s))


def evaluate_on_grid(grid: Grid, images: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A map known at the cell centres (``images`` (d, *shape)) at arbitrary points, (n, d):
    multilinear interpolation between the centres; a point outside the box the centres span takes
    the value at its nearest point of that box (its coordinates clamped), so the extension is
    continuous and stays within the images' range."""
    from scipy.interpolate import RegularGridInterpolator

    points = np.asarray(points, float).reshape(-1, grid.dim)
    axes = grid.axes()
    keep = [i for i, a in enumerate(axes) if len(a) > 1]  # a single cell along an axis: constant
    lo = np.array([axes[i][0] for i in keep])
    hi = np.array([axes[i][-1] for i in keep])
    values = images.reshape(len(images), *[len(axes[i]) for i in keep])
    if not keep:
        return np.tile(values.reshape(len(images)), (len(points), 1))
    clamped = np.clip(points[:, keep], lo, hi)
    sub = [axes[i] for i in keep]
    return np.stack([RegularGridInterpolator(sub, values[a])(clamped) for a in range(len(images))], axis=1)


def deposit(grid: Grid, points: np.ndarray, masses: np.ndarray) -> np.ndarray:
    """The density on ``grid`` of point masses deposited multilinearly (cloud in cell) on the cell
    centres; points beyond the outermost centres go to them. Mass is conserved exactly."""
    d = grid.dim
    lower = np.asarray(grid.lower) + 0.5 * grid.spacing
    shape = np.asarray(grid.shape)
    t = (points - lower) / grid.spacing
    t = np.clip(t, 0.0, shape - 1.0)
    base = np.minimum(np.floor(t).astype(np.int64), np.maximum(shape - 2, 0))
    frac = t - base
    out = np.zeros(grid.size)
    for corner in range(2**d):
        bits = np.array([(corner >> a) & 1 for a in range(d)])
        idx = np.minimum(base + bits, shape - 1)
        weight = np.prod(np.where(bits, frac, 1.0 - frac), axis=1)
        np.add.at(out, np.ravel_multi_index(tuple(idx.T), grid.shape), masses * weight)
    return out.reshape(grid.shape) / grid.cell_volume


def mismatch(grid: Grid, a: np.ndarray, b: np.ndarray) -> float:
    """½ ∫ |a − b| dx: the total-variation distance of two densities on the grid, in mass units."""
    return 0.5 * float(np.abs(a - b).sum()) * grid.cell_volume
