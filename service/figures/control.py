"""Figures of control: covariance steering (means and covariance ellipses along the steps, the
chance constraints' lines and margins), density feedback (each horizon's densities and the map
the feedback realises) and density steering (paths, ellipses or the feedback field)."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from service.figures.common import (
    COMPUTED,
    SOURCE,
    TARGET,
    GridAxes,
    affine_lattice,
    arrows,
    coarsen,
    deformed_grid,
    density,
    ellipse,
    panels,
    pick,
    thin,
    title,
)


def gaussian_path(ax: Axes, means: list, covariances: list, steps: list | None = None) -> None:
    """Means along the steps and the 2σ ellipses of some of them (first two coordinates); for one
    dimension, the mean and its ±2σ band against the step (or time)."""
    m = np.asarray(means, float)
    c = np.asarray(covariances, float)
    t = np.arange(len(m)) if steps is None else np.asarray(steps, float)
    if m.shape[1] == 1:
        s = 2 * np.sqrt(np.clip(c[:, 0, 0], 0, None))
        ax.fill_between(t, m[:, 0] - s, m[:, 0] + s, color=COMPUTED, alpha=0.25, label="±2σ")
        ax.plot(t, m[:, 0], color=COMPUTED, label="mean")
        ax.set_xlabel("step" if steps is None else "time")
        ax.set_ylabel("x")
        return
    ax.plot(m[:, 0], m[:, 1], ".-", color=COMPUTED, linewidth=1, markersize=3, label="means")
    for k in pick(m, 12)[1:-1]:
        ellipse(ax, m[k], c[k], color=COMPUTED, linewidth=0.8, alpha=0.7)
    ellipse(ax, m[0], c[0], color=SOURCE, linewidth=2, label="start")
    ellipse(ax, m[-1], c[-1], color=TARGET, linewidth=2, label="end")
    ax.set_xlabel("x₁")
    ax.set_ylabel("x₂")


def _constraint_lines(ax: Axes, constraints: list[dict]) -> None:
    """The half-planes aᵀx ≤ b of state constraints that involve only the first two coordinates,
    drawn across the view without widening it."""
    x0, x1 = ax.get_xlim()
    for c in constraints:
        a = np.asarray(c["a"], float)
        if c.get("on", "state") != "state" or len(a) < 2 or np.any(a[2:] != 0):
            continue
        b = float(c["b"])
        if abs(a[1]) > 1e-12:
            xs = np.array([x0, x1])
            ax.plot(xs, (b - a[0] * xs) / a[1], "k--", linewidth=1, scalex=False, scaley=False)
        elif abs(a[0]) > 1e-12:
            ax.axvline(b / a[0], color="k", linestyle="--", linewidth=1)
    ax.plot([], [], "k--", linewidth=1, label="aᵀx = b")


def covariance_steering(fig: Figure, request: dict, result: dict) -> None:
    margins = result.get("chance_margins")
    axes = panels(fig, 2 if margins else 1)
    gaussian_path(axes[0], result["means"], result["covariances"])
    if len(result["means"][0]) > 1:
        ellipse(
            axes[0], request["target"]["mean"], request["target"]["cov"], color=TARGET, linestyle=":", label="target"
        )
    constraints = request.get("chance_constraints") or []
    if constraints and len(result["means"][0]) > 1:
        _constraint_lines(axes[0], constraints)
    axes[0].legend(loc="best", fontsize="small")
    axes[0].set_title(f"{len(result['gains'])} steps", fontsize="small")
    if margins:
        for i, m in enumerate(margins):
            axes[1].plot(m["steps"], m["margins"], ".-", label=f"constraint {i}")
        axes[1].axhline(0, color="k", linewidth=0.8)
        axes[1].set_xlabel("step")
        axes[1].set_ylabel("margin (b − aᵀμ − tightening)")
        axes[1].legend(loc="best", fontsize="small")
        axes[1].set_title("chance constraints", fontsize="small")
    title(fig, "Covariance steering", cost=result["cost"])


def _field_panel(ax: Axes, grid: dict, controls: list, label: str) -> None:
    """A feedback on a grid: ‖u‖ as an image; its first two components as arrows when m ≥ 2."""
    g = GridAxes(grid)
    u = np.asarray(controls, float)  # (m, *shape)
    if g.dim == 1:
        for i in range(u.shape[0]):
            ax.plot(g.centres(0), u[i], label=f"u{i + 1}")
        ax.set_xlabel("x")
        ax.set_ylabel("u")
        ax.set_title(label, fontsize="small")
        return
    u = u.reshape(u.shape[0], g.shape[0], g.shape[1], -1).mean(axis=3)
    size = np.sqrt((u**2).sum(axis=0))
    ax.imshow(coarsen(size).T, origin="lower", extent=g.extent(), aspect="auto", cmap="magma")
    if u.shape[0] >= 2:
        a, b = coarsen(u[0], 18), coarsen(u[1], 18)
        x, y = np.meshgrid(g.centres(0, a.shape[0]), g.centres(1, a.shape[1]), indexing="ij")
        ax.quiver(x, y, a, b, color="white", width=0.004)
    ax.set_xlabel("x₁")
    ax.set_ylabel("x₂")
    ax.set_title(label, fontsize="small")


def _sample_paths(ax: Axes, states: list) -> None:
    """Each sample's path through the steps (first two coordinates; one coordinate against the step)."""
    s = np.asarray(states, float)  # (N+1, n, d)
    idx = thin(s[0], 300)
    if s.shape[2] == 1:
        ax.plot(np.arange(len(s)), s[:, idx, 0], color=COMPUTED, linewidth=0.5, alpha=0.5)
        ax.set_xlabel("step")
        ax.set_ylabel("x")
        return
    ax.plot(s[:, idx, 0], s[:, idx, 1], color=COMPUTED, linewidth=0.5, alpha=0.4)
    ax.scatter(s[0, idx, 0], s[0, idx, 1], s=6, color=SOURCE, label="start", zorder=3)
    ax.scatter(s[-1, idx, 0], s[-1, idx, 1], s=6, color=TARGET, label="end", zorder=3)
    ax.set_xlabel("x₁")
    ax.set_ylabel("x₂")


def density_steering(fig: Figure, request: dict, result: dict) -> None:
    policy = result["policy"]
    if policy["kind"] == "grid":
        chosen = pick(policy["controls"], 3)
        for ax, k in zip(panels(fig, len(chosen)), chosen, strict=True):
            _field_panel(ax, policy["grid"], policy["controls"][k], f"feedback u_k(x), k = {k}")
    else:
        (ax,) = panels(fig, 1)
        if policy["kind"] == "affine":
            times = result.get("times") if len(policy["means"][0]) == 1 else None
            gaussian_path(ax, policy["means"], policy["covariances"], times)
        else:
            _sample_paths(ax, policy["states"])
        if request["target"].get("kind") == "gaussian" and len(request["target"]["mean"]) > 1:
            density(ax, request["target"], color=TARGET, label="target")
        ax.legend(loc="best", fontsize="small")
    noise = request.get("noise")
    what = "Density steering" + (f" with noise ε = {noise:g}" if noise else "")
    title(fig, f"{what} ({result['method']}, {len(result['times']) - 1} steps)", cost=result["cost"])


def density_feedback(fig: Figure, request: dict, result: dict) -> None:
    horizons = result["horizons"]
    chosen = pick(horizons, 6)
    targets = request["targets"]
    for ax, j in zip(panels(fig, len(chosen)), chosen, strict=True):
        h = horizons[j]
        source, target = targets[h["index"]], targets[h["index"] + 1]
        policy = h.get("policy")
        if policy is not None and policy["kind"] == "grid":
            _field_panel(ax, policy["grid"], policy["controls"][0], f"horizon {h['index']}: u(x)")
            continue
        if h.get("transport_map") is not None and source.get("kind") in (None, "gaussian") and len(source["mean"]) > 1:
            lattice, image = affine_lattice(
                h["transport_map"]["matrix"], h["transport_map"]["offset"], source["mean"], source["cov"]
            )
            deformed_grid(ax, lattice, color="0.8", lines=11)
            deformed_grid(ax, image, lines=11)
        elif policy is not None:
            s = np.asarray(policy["states"], float)
            arrows(ax, s[0], s[-1])
        density(ax, source, color=SOURCE, label=f"η{h['index']}")
        density(ax, target, color=TARGET, label=f"η{h['index'] + 1}")
        exists = "exact" if h["exists"] else f"least squares, residual {h['residual']:.3g}"
        ax.set_title(f"horizon {h['index']} ({exists})", fontsize="small")
        ax.legend(loc="best", fontsize="small")
    title(fig, "Density feedback", cost=sum(h["cost"] for h in horizons))
