"""Figures of model refinement: the predicted and measured output densities, the Brenier map β
between them, and the refined outputs (β applied to the prediction) against the measurement."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from service.figures.common import COMPUTED, SOURCE, TARGET, GridAxes, coarsen, density, ellipse, planar, thin, title
from service.figures.transport import entropic_plane, map_panel, path_panels


def _refined(ax: Axes, request: dict, result: dict) -> None:
    """β♯(prediction) against the measurement."""
    the_map, first, last = result["map"], result["path"][0], result["path"][-1]
    kind = the_map["kind"]
    if kind == "affine" and first.get("mean") is not None and len(first["mean"]) > 1:
        a, b = np.asarray(the_map["matrix"], float), np.asarray(the_map["offset"], float)
        mean = a @ np.asarray(first["mean"], float) + b
        cov = a @ np.asarray(first["cov"], float) @ a.T
        ellipse(ax, first["mean"], first["cov"], color=SOURCE, label="prediction", linewidth=1.5)
        ellipse(ax, last["mean"], last["cov"], color=TARGET, label="measurement", linewidth=3, alpha=0.5)
        ellipse(ax, mean, cov, color=COMPUTED, label="β♯prediction", linestyle="--", linewidth=1.5)
    elif kind == "entropic" and request["prediction"].get("kind") == "samples":
        p, q, targets, plane = entropic_plane(the_map, request["prediction"])
        if p.shape[1] == 1:
            ax.set_visible(False)
            return
        ax.scatter(targets[:, 0], targets[:, 1], s=6, color=TARGET, alpha=0.5, label="measurement")
        ax.scatter(q[:, 0], q[:, 1], s=6, color=COMPUTED, label="β(prediction)")
        if plane != "first two coordinates":
            ax.set_title(f"refined outputs ({plane})", fontsize="small")
    elif kind == "discrete":
        q = np.asarray(the_map["images"], float)
        density(ax, request["measurement"], color=TARGET, label="measurement")
        idx = thin(q)
        ax.scatter(
            q[idx, 0], q[idx, 1] if q.shape[1] > 1 else np.zeros(len(idx)), s=6, color=COMPUTED, label="β(prediction)"
        )
    elif kind == "grid" and GridAxes(the_map["grid"]).dim >= 2 and first.get("density") is not None:
        grid = GridAxes(the_map["grid"])
        images = np.asarray(the_map["images"], float)
        mass = np.asarray(first["density"], float)
        bins = [np.linspace(grid.lower[i], grid.upper[i], min(grid.shape[i], 256) + 1) for i in range(2)]
        pushed, _, _ = np.histogram2d(images[0].ravel(), images[1].ravel(), bins=bins, weights=mass.ravel())
        ax.imshow(pushed.T, origin="lower", extent=grid.extent(), aspect="auto", cmap="Greens")
        measured = coarsen(planar(last["density"], grid.dim)) if last.get("density") is not None else None
        if measured is not None:
            x, y = grid.centres(0, measured.shape[0]), grid.centres(1, measured.shape[1])
            ax.contour(x, y, measured.T, levels=5, colors=TARGET, linewidths=1)
        ax.plot([], [], color=TARGET, label="measurement")
        ax.plot([], [], color=COMPUTED, linewidth=6, label="β♯prediction")
    else:
        ax.set_visible(False)
        return
    ax.set_xlabel("y₁")
    ax.set_ylabel("y₂")
    ax.legend(loc="best", fontsize="small")
    if not ax.get_title():
        ax.set_title("refined outputs", fontsize="small")


def refine(fig: Figure, request: dict, result: dict) -> None:
    axes, densities = path_panels(fig, result["path"], result["map"].get("grid"), extra=2)
    for ax, name in zip(densities, ("prediction", "measurement"), strict=False):
        ax.set_title(name, fontsize="small")
    map_panel(axes[0], result["map"], result["path"], request.get("prediction"))
    axes[0].set_title("β", fontsize="small")
    _refined(axes[1], request, result)
    title(fig, "Model refinement", W2_before=result["distance_before"], W2_after=result["distance_after"])
