"""Figures of data-driven modelling: an identified model's densities and velocity per horizon,
a propagation's points coloured by their density at each time, a simulation's points."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from service.figures.common import GridAxes, density_panel, panels, pick, shared_top, thin, title


def identify(fig: Figure, request: dict, result: dict) -> None:
    grid = GridAxes(result["grid"])
    horizons = result["horizons"]
    rows = pick(horizons, 3)
    columns = 3 if grid.dim > 1 else 1
    axes = panels(fig, len(rows) * columns, columns)
    top = max(shared_top(horizons[j]["frames"], pick(horizons[j]["frames"], columns), grid.dim) for j in rows)
    image = None
    for r, j in enumerate(rows):
        frames = horizons[j]["frames"]
        chosen = pick(frames, columns) if grid.dim > 1 else pick(frames, 6)
        if grid.dim == 1:
            ax = axes[r]
            for k in chosen:
                density_panel(ax, grid, frames[k]["density"], label=f"t = {frames[k]['time']:.3g}")
            ax.legend(loc="best", fontsize="small")
            ax.set_title(f"horizon {j}", fontsize="small")
            continue
        for c, k in enumerate(chosen):
            ax = axes[r * columns + c]
            image = density_panel(ax, grid, frames[k]["density"], frames[k].get("velocity"), top=top)
            ax.set_title(f"horizon {j}, t = {frames[k]['time']:.3g}", fontsize="small")
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.8, label="density")
    total = sum(h.get("squared_distance", 0.0) for h in horizons)
    title(fig, f"Identified model, {len(horizons)} horizon(s)", sum_of_W2_squared=total)


def _clouds(fig: Figure, times: list[dict], colour: str | None) -> None:
    chosen = pick(times, 10)
    # one colour scale from 0 for all times, up to the bulk's top (a few points of very high
    # density would darken the rest)
    high = None if colour is None else max(float(np.percentile(times[k][colour], 98)) for k in chosen)
    axes = panels(fig, len(chosen))
    dots = None
    for ax, k in zip(axes, chosen, strict=True):
        p = np.asarray(times[k]["points"], float)
        idx = thin(p)
        c = None if colour is None else np.asarray(times[k][colour], float)[idx]
        y = p[idx, 1] if p.shape[1] > 1 else np.zeros(len(idx))
        if c is None:
            ax.scatter(p[idx, 0], y, s=5)
        else:
            dots = ax.scatter(p[idx, 0], y, c=c, s=5, cmap="viridis", vmin=0, vmax=high)
        ax.set_title(f"t = {times[k]['time']:.3g}", fontsize="small")
        ax.set_xlabel("x₁")
        ax.set_ylabel("x₂" if p.shape[1] > 1 else "")
    if colour is not None and dots is not None:
        fig.colorbar(dots, ax=axes, shrink=0.8, label="PDF value")


def propagate(fig: Figure, request: dict, result: dict) -> None:
    _clouds(fig, result["times"], "density")
    title(fig, f"Propagated density (points coloured by their PDF), {len(result['times'])} times")


def simulate(fig: Figure, request: dict, result: dict) -> None:
    _clouds(fig, result["times"], None)
    title(fig, f"Points through the identified model, {len(result['times'])} times")
