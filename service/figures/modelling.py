"""Figures of data-driven modelling: an identified model's densities and velocity per horizon,
a propagation's points coloured by their density at each time, a simulation's points."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from service.figures.common import GridAxes, density_panel, panels, pick, shared_top, thin, title


def identify(fig: Figure, request: dict, result: dict) -> None:
    if "grid" not in result:
        return _identify_samples(fig, result)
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


def _identify_samples(fig: Figure, result: dict) -> None:
    """Identify on samples: every horizon's frames coloured by time, with the velocity at its start
    as arrows (the displacement over Δt, drawn for a tenth of Δt), in the first two coordinates or, for d > 2,
    the two principal directions of all the frames' points (the note says which)."""
    from matplotlib import cm, colormaps, colors

    from models.arrays import decode_ndarray

    horizons = result["horizons"]
    frames = [(h, [np.asarray(decode_ndarray(f["points"]), float) for f in h["frames"]]) for h in horizons]
    everything = np.concatenate([p for _, ps in frames for p in ps])
    d = everything.shape[1]
    if d > 2:
        centre = everything.mean(axis=0)
        basis = np.linalg.svd(everything - centre, full_matrices=False)[2][:2].T
        plane, note = (lambda p: (p - centre) @ basis), "the frames' two principal directions"
    else:
        plane, note = (lambda p: p), "x₁, x₂" if d == 2 else "time, x"
    (ax,) = panels(fig, 1)
    span = colors.Normalize(horizons[0]["start"], horizons[-1]["end"])
    cmap = colormaps["viridis"]
    for h, points in frames:
        idx, arrows = thin(points[0], 400), thin(points[0], 120)
        for f, p in zip(h["frames"], points, strict=True):
            colour = cmap(span(f["time"]))
            if d == 1:
                ax.scatter(np.full(len(idx), f["time"]), p[idx, 0], s=3, color=colour)
                continue
            xy = plane(p[idx])
            ax.scatter(xy[:, 0], xy[:, 1], s=3, color=colour)
        if d > 1:  # the velocity at the horizon's start: its displacement over Δt, drawn for a tenth of Δt
            base = points[0][arrows]
            xy, tip = plane(base), plane(base + 0.1 * (points[-1][arrows] - base))
            colour = cmap(span(h["start"]))
            ax.quiver(*xy.T, *(tip - xy).T, color=colour, angles="xy", scale_units="xy", scale=1, width=0.003)
    fig.colorbar(cm.ScalarMappable(span, cmap), ax=ax, shrink=0.8, label="time")
    ax.set_title(f"frames coloured by time, velocity arrows (a tenth of Δt); axes: {note}", fontsize="small")
    total = sum(h["squared_distance"] for h in horizons)
    title(fig, f"Identified model on samples ({d}-D), {len(horizons)} horizon(s)", sum_of_W2_squared=total)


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
