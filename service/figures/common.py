"""What the areas' figures share: densities on grids (with their velocity), Gaussians as ellipses,
samples, maps as deformed grids, panels, titles.

Everything is drawn on a :class:`matplotlib.figure.Figure` (the Agg backend, no pyplot state), in a
worker process. What reaches matplotlib is bounded whatever the result's size: a grid density is
averaged down to at most :data:`MAX_CELLS` cells per axis, velocity fields to :data:`ARROWS` arrows
per axis, clouds to :data:`MAX_POINTS` points, so that a figure of a 1024² geodesic costs what one
of a 256² does. Densities of more than two dimensions are shown as their marginals on the first
two axes, points by their first two coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse

from ocp.errors import DomainError

#: most cells per axis of a drawn density; most arrows per axis of a drawn field; most points drawn
MAX_CELLS, ARROWS, MAX_POINTS = 256, 18, 2000
#: the colours of a source, a target and what was computed between them
SOURCE, TARGET, COMPUTED = "#1f77b4", "#d62728", "#2ca02c"


class Undrawable(DomainError):
    """A result this figure cannot show (say why): a 422, not a fault."""

    title = "No figure for this result"


def panels(fig: Figure, n: int, columns: int | None = None) -> list[Axes]:
    """``n`` axes in a grid of about the figure's aspect ratio."""
    if columns is None:
        w, h = fig.get_size_inches()
        columns = n if n <= 3 else max(1, min(n, round(math.sqrt(n * w / h))))
    rows = math.ceil(n / columns)
    axes = fig.subplots(rows, columns, squeeze=False).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    return list(axes[:n])


def pick(items: Sequence[Any] | np.ndarray, most: int) -> list[int]:
    """At most ``most`` indices of ``items``, evenly spread, the first and the last among them."""
    n = len(items)
    if n <= most:
        return list(range(n))
    return sorted({round(i * (n - 1) / (most - 1)) for i in range(most)})


# -- grids ------------------------------------------------------------------------------------


class GridAxes:
    """A response's ``grid`` (``lower``, ``upper``, ``shape``): cell centres along each axis."""

    def __init__(self, grid: dict):
        self.lower = np.asarray(grid["lower"], float)
        self.upper = np.asarray(grid["upper"], float)
        self.shape = tuple(int(n) for n in grid["shape"])
        self.dim = len(self.shape)

    def centres(self, axis: int, n: int | None = None) -> np.ndarray:
        n = self.shape[axis] if n is None else n
        h = (self.upper[axis] - self.lower[axis]) / n
        return self.lower[axis] + h * (np.arange(n) + 0.5)

    def extent(self) -> tuple[float, float, float, float]:
        return (float(self.lower[0]), float(self.upper[0]), float(self.lower[1]), float(self.upper[1]))


def _factor(n: int, most: int) -> int:
    """The block size that brings ``n`` cells to at most ``most`` blocks."""
    return max(1, math.ceil(n / most))


def coarsen(values: np.ndarray, most: int = MAX_CELLS) -> np.ndarray:
    """Block means of a 1-D or 2-D array, at most ``most`` cells per axis (trailing cells that do
    not fill a block are averaged into a block of their own)."""
    out = values
    for axis in range(values.ndim):
        f = _factor(out.shape[axis], most)
        if f == 1:
            continue
        n = out.shape[axis]
        edges = np.arange(0, n, f)
        out = np.add.reduceat(out, edges, axis=axis) / np.diff(np.append(edges, n)).reshape(
            [-1 if a == axis else 1 for a in range(out.ndim)]
        )
    return out


def planar(values: Any, dim: int) -> np.ndarray:
    """A grid density as a 1-D or 2-D array: its marginal on the first two axes beyond two."""
    a = np.asarray(values, float)
    if a.ndim > 2:
        a = a.sum(axis=tuple(range(2, a.ndim)))
    return a


def planar_velocity(velocity: Any, density: Any) -> np.ndarray | None:
    """The first two components of a velocity field, averaged (weighted by the density) over the
    axes beyond two: shape (2, n0, n1); None for a field that is not 2-D or more."""
    v = np.asarray(velocity, float)
    if v.ndim < 3 or v.shape[0] < 2:
        return None
    v = v[:2]
    if v.ndim > 3:
        rho = np.clip(np.asarray(density, float), 0, None)
        weight = rho.sum(axis=tuple(range(2, rho.ndim)))
        v = (v * rho).sum(axis=tuple(range(3, v.ndim))) / np.where(weight > 0, weight, 1.0)
    return v


def density_panel(
    ax: Axes,
    grid: GridAxes,
    density: Any,
    velocity: Any = None,
    *,
    cmap: str = "viridis",
    label: str | None = None,
    top: float | None = None,
) -> Any:
    """A grid density: a curve (1-D) or an image (2-D and up, the marginal; colours from 0 to
    ``top``, default its own maximum), with the velocity field's arrows over it where there is
    mass. Returns the image (None for a curve)."""
    rho = planar(density, grid.dim)
    if grid.dim == 1:
        small = coarsen(rho, 1024)
        ax.plot(grid.centres(0, small.shape[0]), small, label=label)
        ax.set_xlim(grid.lower[0], grid.upper[0])
        ax.set_xlabel("x")
        ax.set_ylabel("density")
        return None
    small = coarsen(rho)
    # lengths as they are, unless the box is too long and thin for a panel
    ratio = (grid.upper[1] - grid.lower[1]) / (grid.upper[0] - grid.lower[0])
    image = ax.imshow(
        small.T,
        origin="lower",
        extent=grid.extent(),
        aspect="equal" if 0.25 <= ratio <= 4 else "auto",
        cmap=cmap,
        interpolation="nearest",
        vmin=0,
        vmax=top,
    )
    ax.set_xlabel("x₁")
    ax.set_ylabel("x₂")
    field = None if velocity is None else planar_velocity(velocity, density)
    if field is None:
        return image
    u = coarsen(field[0] * rho, ARROWS)
    w = coarsen(field[1] * rho, ARROWS)
    mass = coarsen(rho, ARROWS)
    with np.errstate(invalid="ignore", divide="ignore"):
        u, w = u / mass, w / mass
    keep = mass > 0.05 * mass.max()
    x, y = np.meshgrid(grid.centres(0, u.shape[0]), grid.centres(1, u.shape[1]), indexing="ij")
    if keep.any():
        ax.quiver(x[keep], y[keep], u[keep], w[keep], color="white", alpha=0.85, width=0.004)
    return image


def shared_top(frames: list[dict], chosen: list[int], dim: int) -> float:
    """The largest value of the drawn densities (of their marginals beyond two dimensions): one
    colour scale for the panels of a figure, so that mass concentrating shows."""
    return max(float(np.max(planar(frames[k]["density"], dim))) for k in chosen) or 1.0


# -- Gaussians, samples, maps -----------------------------------------------------------------


def ellipse(ax: Axes, mean: Any, cov: Any, *, color: str, label: str | None = None, **style: Any) -> None:
    """The 2σ ellipse of a Gaussian's first two coordinates, its mean marked."""
    m = np.asarray(mean, float)[:2]
    c = np.asarray(cov, float)[:2, :2]
    values, vectors = np.linalg.eigh((c + c.T) / 2)
    values = np.clip(values, 0, None)
    angle = math.degrees(math.atan2(vectors[1, 1], vectors[0, 1]))
    width, height = 4 * math.sqrt(values[1]), 4 * math.sqrt(values[0])
    ax.add_patch(Ellipse(tuple(m), width, height, angle=angle, fill=False, color=color, label=label, **style))
    ax.plot(m[0], m[1], "+", color=color)
    ax.update_datalim([m - (width + height) / 2, m + (width + height) / 2])
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()


def gaussian_curve(ax: Axes, mean: Any, cov: Any, *, color: str, label: str | None = None) -> None:
    """The PDF of a 1-D Gaussian over ±4σ."""
    m, s = float(np.ravel(mean)[0]), math.sqrt(max(float(np.ravel(cov)[0]), 1e-300))
    x = np.linspace(m - 4 * s, m + 4 * s, 400)
    ax.plot(x, np.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi)), color=color, label=label)
    ax.set_xlabel("x")
    ax.set_ylabel("density")


def thin(points: np.ndarray, most: int = MAX_POINTS) -> np.ndarray:
    """Indices of at most ``most`` of the rows of ``points``, evenly spread."""
    n = len(points)
    return np.arange(n) if n <= most else np.linspace(0, n - 1, most).round().astype(int)


def density(ax: Axes, spec: dict, *, color: str, label: str) -> None:
    """A request's density of any kind: an ellipse or a curve, a cloud, or a grid's contours."""
    kind = spec.get("kind") or ("gaussian" if "mean" in spec else None)
    if kind == "gaussian":
        if len(spec["mean"]) == 1:
            gaussian_curve(ax, spec["mean"], spec["cov"], color=color, label=label)
        else:
            ellipse(ax, spec["mean"], spec["cov"], color=color, label=label, linewidth=2)
    elif kind == "samples":
        p = np.asarray(spec["points"], float)
        idx = thin(p)
        if p.shape[1] == 1:
            ax.hist(p[:, 0], bins=40, density=True, histtype="step", color=color, label=label)
            ax.set_xlabel("x")
            ax.set_ylabel("density")
        else:
            ax.scatter(p[idx, 0], p[idx, 1], s=8, color=color, alpha=0.6, label=label)
    elif kind == "grid":
        grid = GridAxes(spec["grid"])
        rho = planar(spec["values"], grid.dim)
        if grid.dim == 1:
            ax.plot(grid.centres(0), rho / (rho.sum() * (grid.upper[0] - grid.lower[0]) / grid.shape[0]), color=color)
            ax.plot([], [], color=color, label=label)
            ax.set_xlabel("x")
            ax.set_ylabel("density")
        else:
            small = coarsen(rho)
            x, y = grid.centres(0, small.shape[0]), grid.centres(1, small.shape[1])
            ax.contour(x, y, small.T, levels=5, colors=color, linewidths=1)
            ax.plot([], [], color=color, label=label)
    else:
        raise Undrawable(f"no drawing of a density of kind {kind!r}")


def deformed_grid(ax: Axes, images: np.ndarray, *, color: str = COMPUTED, lines: int = 16) -> None:
    """A map given on a 2-D lattice, ``images`` of shape (2, n0, n1): the lattice's lines as they
    are mapped (about ``lines`` lines each way)."""
    n0, n1 = images.shape[1:3]
    for i in pick(range(n0), lines):
        ax.plot(images[0, i, :], images[1, i, :], color=color, linewidth=0.8)
    for j in pick(range(n1), lines):
        ax.plot(images[0, :, j], images[1, :, j], color=color, linewidth=0.8)


def affine_lattice(matrix: Any, offset: Any, mean: Any, cov: Any, n: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """A lattice over a Gaussian's ±2σ box (first two coordinates) and its image by x ↦ Ax + b:
    each of shape (2, n, n)."""
    a = np.asarray(matrix, float)
    b = np.asarray(offset, float)
    m = np.asarray(mean, float)
    s = np.sqrt(np.clip(np.diag(np.asarray(cov, float)), 0, None))
    axes = [np.linspace(m[i] - 2 * s[i], m[i] + 2 * s[i], n) for i in range(2)]
    x = np.array(np.meshgrid(*axes, indexing="ij"))  # (2, n, n)
    full = np.repeat(m[:, None, None], n, 1).repeat(n, 2) if len(m) > 2 else None
    if full is not None:
        full[:2] = x
        y = np.einsum("ij,jkl->ikl", a, full) + b[:, None, None]
    else:
        y = np.einsum("ij,jkl->ikl", a, x) + b[:, None, None]
    return x, y[:2]


def arrows(ax: Axes, start: np.ndarray, end: np.ndarray, *, color: str = COMPUTED, weights: Any = None) -> None:
    """Displacement arrows from ``start`` to ``end`` (first two coordinates), at most
    :data:`MAX_POINTS`/4 of them."""
    idx = thin(start, MAX_POINTS // 4)
    s, e = start[idx, :2], end[idx, :2]
    ax.quiver(
        s[:, 0],
        s[:, 1],
        e[:, 0] - s[:, 0],
        e[:, 1] - s[:, 1],
        angles="xy",
        scale_units="xy",
        scale=1,
        color=color,
        width=0.003,
        alpha=0.8,
    )
    ax.update_datalim(np.vstack([s, e]))
    ax.autoscale_view()


def title(fig: Figure, what: str, **numbers: float | None) -> None:
    """The figure's title: what is shown, then its numbers (``name = value``, 4 significant digits)."""
    said = ", ".join(f"{name.replace('_', ' ')} = {value:.4g}" for name, value in numbers.items() if value is not None)
    fig.suptitle(f"{what}" + (f" — {said}" if said else ""), fontsize="medium")
