"""Figures of transport: W₂ (the two densities; on samples, the optimal plan's lines), Brenier
maps (source, target and the map) and geodesics (the densities at the frames, their velocity)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from service.figures.common import (
    COMPUTED,
    SOURCE,
    TARGET,
    GridAxes,
    Undrawable,
    affine_lattice,
    arrows,
    deformed_grid,
    density,
    density_panel,
    panels,
    pick,
    shared_top,
    thin,
    title,
)

#: the largest samples × samples plan solved again to draw its lines
MAX_PLAN = 4_000_000


def _plan(source: dict, target: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The optimal plan between two sample densities, as (i, j, mass) of its support; None when
    either is not samples or the LP would be too large to solve for a picture."""
    if source.get("kind") != "samples" or target.get("kind") != "samples":
        return None
    x, y = np.asarray(source["points"], float), np.asarray(target["points"], float)
    if len(x) * len(y) > MAX_PLAN:
        return None
    import ot

    def masses(spec: dict, n: int) -> np.ndarray:
        w = spec.get("weights")
        w = np.full(n, 1.0) if w is None else np.asarray(w, float)
        return w / w.sum()

    plan = ot.emd(masses(source, len(x)), masses(target, len(y)), ot.dist(x, y))
    i, j = np.nonzero(plan > 1e-12)
    return i, j, plan[i, j]


def wasserstein(fig: Figure, request: dict, result: dict) -> None:
    (ax,) = panels(fig, 1)
    source, target = request["source"], request["target"]
    plan = _plan(source, target)
    if plan is not None:
        x, y = np.asarray(source["points"], float), np.asarray(target["points"], float)
        i, j, mass = plan
        keep = np.argsort(mass)[::-1][:2000]
        alpha = 0.15 + 0.7 * mass[keep] / mass.max()
        if x.shape[1] == 1:
            for a, b, al in zip(i[keep], j[keep], alpha, strict=True):
                ax.plot([x[a, 0], y[b, 0]], [0, 1], color=COMPUTED, alpha=float(al), linewidth=0.8)
            ax.scatter(x[thin(x), 0], np.zeros(len(thin(x))), color=SOURCE, s=10, label="source")
            ax.scatter(y[thin(y), 0], np.ones(len(thin(y))), color=TARGET, s=10, label="target")
            ax.set_yticks([0, 1], ["source", "target"])
            ax.set_xlabel("x")
        else:
            for a, b, al in zip(i[keep], j[keep], alpha, strict=True):
                ax.plot([x[a, 0], y[b, 0]], [x[a, 1], y[b, 1]], color=COMPUTED, alpha=float(al), linewidth=0.8)
            density(ax, source, color=SOURCE, label="source")
            density(ax, target, color=TARGET, label="target")
            ax.set_xlabel("x₁")
            ax.set_ylabel("x₂")
        ax.plot([], [], color=COMPUTED, label="optimal plan")
    else:
        density(ax, source, color=SOURCE, label="source")
        density(ax, target, color=TARGET, label="target")
        if ax.get_xlabel() == "":
            ax.set_xlabel("x₁")
            ax.set_ylabel("x₂")
    ax.legend(loc="best", fontsize="small")
    title(
        fig, f"Wasserstein distance ({result['method']})", W2=result["distance"], W2_squared=result["squared_distance"]
    )


def entropic_plane(the_map: dict, source: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """An entropic map's source points, their images and the target's points in a plane — the first
    two coordinates, or for d > 2 the two principal directions of the source points — and the
    plane's words for the axes' note."""
    from models.arrays import decode_ndarray
    from models.output_maps import EntropicCorrection

    m = EntropicCorrection.model_validate(the_map).to_ocp().map  # as a client would send it back
    x = np.asarray(decode_ndarray(source["points"]), float)
    x = x[thin(x)]
    images, targets = m.evaluate(x), m.points[thin(m.points)]
    if m.dim <= 2:
        return x, images, targets, "first two coordinates" if m.dim == 2 else "x"
    centre = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - centre, full_matrices=False)
    basis = vt[:2].T
    plane = lambda p: (p - centre) @ basis  # noqa: E731
    return plane(x), plane(images), plane(targets), "the source's two principal directions"


def _curve_1d(ax, points: np.ndarray, images: np.ndarray) -> None:
    """A 1-D map known at points, as the curve x ↦ T(x)."""
    order = np.argsort(points[:, 0])
    ax.plot(points[order, 0], images[order, 0], ".-", color=COMPUTED, label="T(x)")
    ax.set_xlabel("x")
    ax.set_ylabel("T(x)")


def map_panel(ax, the_map: dict, path: list[dict], source: dict | None = None) -> None:
    """A Brenier map over its source: the deformed lattice (affine and grid maps) or the
    displacement arrows (sample maps, and entropic maps at the request's ``source`` samples), with
    the source and target where known."""
    kind = the_map["kind"]
    first, last = path[0], path[-1]
    if kind == "entropic":
        if source is None or source.get("kind") != "samples":
            raise Undrawable("an entropic map without its source samples")
        p, q, targets, plane = entropic_plane(the_map, source)
        if p.shape[1] == 1:
            _curve_1d(ax, p, q)
            return
        ax.scatter(targets[:, 0], targets[:, 1], s=6, color=TARGET, alpha=0.5, label="target")
        ax.scatter(p[:, 0], p[:, 1], s=6, color=SOURCE, label="source")
        arrows(ax, p, q)
        ax.set_xlabel(f"x₁ ({plane})" if plane != "first two coordinates" else "x₁")
        ax.set_ylabel("x₂")
        ax.legend(loc="best", fontsize="small")
        return
    if kind == "affine":
        mean, cov = first.get("mean"), first.get("cov")
        if mean is None or cov is None:
            raise Undrawable("an affine map without a Gaussian path")
        if len(mean) == 1:
            a, b = float(np.ravel(the_map["matrix"])[0]), float(the_map["offset"][0])
            s = float(np.sqrt(np.ravel(cov)[0]))
            x = np.linspace(mean[0] - 3 * s, mean[0] + 3 * s, 50)
            ax.plot(x, a * x + b, color=COMPUTED, label="T(x)")
            ax.set_xlabel("x")
            ax.set_ylabel("T(x)")
            return
        lattice, image = affine_lattice(the_map["matrix"], the_map["offset"], mean, cov)
        deformed_grid(ax, lattice, color="0.75", lines=11)
        deformed_grid(ax, image, color=COMPUTED, lines=11)
        density(ax, {"kind": "gaussian", **{k: first[k] for k in ("mean", "cov")}}, color=SOURCE, label="source")
        density(ax, {"kind": "gaussian", **{k: last[k] for k in ("mean", "cov")}}, color=TARGET, label="target")
    elif kind == "discrete":
        p, q = np.asarray(the_map["points"], float), np.asarray(the_map["images"], float)
        if p.shape[1] == 1:
            _curve_1d(ax, p, q)
            return
        idx = thin(p)
        ax.scatter(p[idx, 0], p[idx, 1], s=8, color=SOURCE, label="source")
        ax.scatter(q[idx, 0], q[idx, 1], s=8, color=TARGET, label="images")
        arrows(ax, p, q)
    elif kind == "grid":
        grid = GridAxes(the_map["grid"])
        images = np.asarray(the_map["images"], float)
        if grid.dim == 1:
            ax.plot(grid.centres(0), images[0], color=COMPUTED, label="T(x)")
            ax.plot(grid.centres(0), grid.centres(0), color="0.7", linewidth=0.8, label="identity")
            ax.set_xlabel("x")
            ax.set_ylabel("T(x)")
        else:
            if last.get("density") is not None:
                density_panel(ax, grid, last["density"], cmap="Greys")
            if grid.dim > 2:  # the lattice of the first two axes, at the middle of the others
                middle = [n // 2 for n in grid.shape[2:]]
                images = images[:2].reshape(2, grid.shape[0], grid.shape[1], -1)[
                    ..., int(np.ravel_multi_index(middle, grid.shape[2:]))
                ]
            deformed_grid(ax, images[:2])
            ax.set_xlim(grid.lower[0], grid.upper[0])
            ax.set_ylim(grid.lower[1], grid.upper[1])
            ax.plot([], [], color=COMPUTED, label="mapped lattice")
    else:
        raise Undrawable(f"no drawing of a map of kind {kind!r}")
    ax.set_xlabel("x₁")
    ax.set_ylabel("x₂")
    ax.legend(loc="best", fontsize="small")


def path_panels(fig: Figure, path: list[dict], grid: dict | None, extra: int = 1):
    """Axes for the map and, for grid maps, the path's densities at its first and last s."""
    if grid is None or path[0].get("density") is None:
        return panels(fig, extra), []
    axes = panels(fig, extra + 2)
    g = GridAxes(grid)
    for ax, entry, name in ((axes[0], path[0], "source"), (axes[1], path[-1], "target")):
        density_panel(ax, g, entry["density"])
        ax.set_title(f"{name} (s = {entry['s']:g})", fontsize="small")
    return axes[2:], axes[:2]


def brenier_map(fig: Figure, request: dict, result: dict) -> None:
    grid = result["map"].get("grid")
    (ax,), _ = path_panels(fig, result["path"], grid)
    map_panel(ax, result["map"], result["path"], request.get("source"))
    ax.set_title("the map", fontsize="small")
    title(fig, f"Brenier map ({result['method']})", W2=result["distance"])


def geodesic(fig: Figure, request: dict, result: dict) -> None:
    grid = GridAxes(result["grid"])
    frames = result["frames"]
    if grid.dim == 1:
        (ax,) = panels(fig, 1)
        for k in pick(frames, 8):
            density_panel(ax, grid, frames[k]["density"], label=f"s = {frames[k]['s']:.3g}")
        ax.legend(loc="best", fontsize="small")
    else:
        chosen = pick(frames, 6)
        top = shared_top(frames, chosen, grid.dim)
        axes = panels(fig, len(chosen))
        for ax, k in zip(axes, chosen, strict=True):
            image = density_panel(ax, grid, frames[k]["density"], frames[k].get("velocity"), top=top)
            ax.set_title(f"s = {frames[k]['s']:.3g}", fontsize="small")
        fig.colorbar(image, ax=axes, shrink=0.8, label="density")
    title(fig, f"Geodesic ({result['method']})", W2_squared=result["squared_distance"])
