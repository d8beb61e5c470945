"""Steering grid densities: a coupling of the cell masses (the exact LP, the static engine in
reduced coordinates, or with noise Sinkhorn) as weighted pairs of end points, and the feedback on
a grid that realises it (:func:`grid_feedback`)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ocp.control.density_steering.policies import GridPolicy, SteeringResult
from ocp.control.density_steering.reach import Reach
from ocp.core.grid import Grid, GridDensity, with_mass
from ocp.core.grid_map import evaluate_on_grid
from ocp.core.linalg import psd_power
from ocp.errors import DomainError, SolverFailure
from ocp.transport.discrete import Empirical, entropic_plan, exact_plan

#: the most pairs (start, end) a grid policy is built from
MAX_PAIRS = 200_000


@dataclass(frozen=True)
class Pairs:
    """A coupling as weighted pairs: ``starts`` and ``ends`` (p, d), ``weights`` (p,) summing to 1."""

    starts: np.ndarray
    ends: np.ndarray
    weights: np.ndarray


def _cells_with_mass(density: GridDensity) -> tuple[np.ndarray, np.ndarray]:
    """The centres of the cells with mass (:func:`with_mass`) and their masses, summing to 1."""
    masses = density.values.ravel() * density.grid.cell_volume
    keep = np.flatnonzero(with_mass(masses))
    return density.grid.centres[keep], masses[keep] / masses[keep].sum()


def _lp_pairs(reach: Reach, initial: GridDensity, target: GridDensity) -> tuple[float, Pairs]:
    x0, a = _cells_with_mass(initial)
    x1, b = _cells_with_mass(target)
    plan = exact_plan(Empirical(reach.reduce(x0, True), a), Empirical(reach.reduce(x1, False), b))
    i, j = np.nonzero(plan.plan > 0)
    return plan.squared_distance, Pairs(x0[i], x1[j], plan.plan[i, j] / plan.plan[i, j].sum())


def _sinkhorn_pairs(
    reach: Reach, initial: GridDensity, target: GridDensity, noise: float, deadline: float | None = None
) -> tuple[float, Pairs]:
    """The discrete Schrödinger bridge between the cell masses: Sinkhorn (:func:`entropic_plan`) with
    the prior's kernel exp(−c/(2ε)), and its energy 2ε KL(π | ρ₀ ⊗ prior) with each density
    uniform within its cells: ``E c − 2ε H(x₁|x₀) + ε log det(2πεG)``."""
    import ot

    x0, a = _cells_with_mass(initial)
    x1, b = _cells_with_mass(target)
    C = ot.dist(reach.reduce(x0, True), reach.reduce(x1, False))
    try:
        plan = entropic_plan(a, b, C, 2.0 * noise, deadline=deadline)
    except SolverFailure as exc:
        raise SolverFailure(
            f"{exc}: the noise is small for the grid (the plan is then nearly the LP's); give a larger noise, "
            "or noise 0"
        ) from None
    positive = plan > 0
    conditional = np.where(positive, plan / a[:, None], 1.0)
    entropy = -float(np.sum(plan * np.log(conditional))) + np.log(target.grid.cell_volume)  # H(x₁ | x₀)
    _, logdet = np.linalg.slogdet(2.0 * np.pi * noise * reach.G)
    cost = float(np.sum(plan * C)) - 2.0 * noise * entropy + noise * logdet
    # the pairs that carry all but 1e-9 of the mass, at most MAX_PAIRS
    order = np.argsort(plan, axis=None)[::-1]
    kept = np.cumsum(plan.ravel()[order]) <= 1.0 - 1e-9
    order = order[: min(MAX_PAIRS, int(kept.sum()) + 1)]
    i, j = np.unravel_index(order, plan.shape)
    w = plan[i, j]
    return cost, Pairs(x0[i], x1[j], w / w.sum())


def _density_at(density: GridDensity, points: np.ndarray) -> np.ndarray:
    """The grid density at arbitrary points: multilinear between the centres, the nearest
    centre's value in the box's outer half-cells, zero outside the box."""
    grid = density.grid
    inside = np.all((points >= np.asarray(grid.lower)) & (points <= np.asarray(grid.upper)), axis=1)
    values = evaluate_on_grid(grid, density.values[None], points)[:, 0]
    return np.where(inside, values, 0.0)


def _support_corners(density: GridDensity) -> np.ndarray:
    """The corners of the box of the cells above 1e-9 of the largest value, (2^d, d): the mass
    beyond is a few parts in a billion for tails like a Gaussian's."""
    grid = density.grid
    idx = np.argwhere(density.values > 1e-9 * density.values.max())
    lo = np.asarray(grid.lower) + idx.min(axis=0) * grid.spacing
    hi = np.asarray(grid.lower) + (idx.max(axis=0) + 1) * grid.spacing
    return np.array([[hi[a] if (c >> a) & 1 else lo[a] for a in range(grid.dim)] for c in range(2**grid.dim)])


def _box_grid(points: np.ndarray, cells: int, margin: np.ndarray | float = 0.0) -> Grid:
    """A grid of about ``cells`` near-cubic cells on the bounding box of ``points`` widened by
    ``margin`` on each side."""
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    extent = np.maximum(hi - lo, 1e-12 * max(float(np.abs(hi).max()), float(np.abs(lo).max()), 1.0))
    h = (np.prod(extent) / cells) ** (1.0 / len(extent))
    shape = np.maximum(2, np.round(extent / h)).astype(int)
    return Grid(tuple(lo.tolist()), tuple((lo + extent).tolist()), tuple(shape.tolist()))


def _static_pairs(
    reach: Reach, initial: GridDensity, target: GridDensity, options: dict
) -> tuple[float, Pairs, object]:
    """The static engine on a regular grid in reduced coordinates: both densities resampled
    there (y = G^{-1/2}Φx₀ and y = G^{-1/2}x_N are linear, so ρ_y(y) ∝ ρ(x(y))), its Brenier
    map T_y, and each initial sub-cell sent to x_N = G^{1/2} T_y(G^{-1/2}Φx₀)."""
    from ocp.maps import solve

    root, inv_root = psd_power(reach.G, 0.5), psd_power(reach.G, -0.5)
    M0 = inv_root @ reach.Phi
    if np.linalg.cond(M0) > 1e10:
        raise DomainError(
            "method static needs an invertible free transition Φ (the reduced initial density would "
            "be degenerate): use method lp",
            ("method",),
        )
    # quadratic transport commutes with translations: solve between the densities centred on
    # their means, so that the grid spends its cells on their shapes, not on the gap between them
    x0, a = _cells_with_mass(initial)
    x1, b = _cells_with_mass(target)
    m0, m1 = a @ x0 @ M0.T, b @ x1 @ inv_root
    corners = np.vstack([_support_corners(initial) @ M0.T - m0, _support_corners(target) @ inv_root - m1])
    cells = 4 * max(initial.grid.size, target.grid.size)
    rough = _box_grid(corners, cells)
    ygrid = _box_grid(corners, cells, margin=rough.spacing)
    y = ygrid.centres
    source = _density_at(initial, np.linalg.solve(M0, (y + m0).T).T).reshape(ygrid.shape)
    goal = _density_at(target, (y + m1) @ root).reshape(ygrid.shape)
    from ocp.static import StaticTransportProblem

    found = solve(StaticTransportProblem(ygrid, source, goal), "static", **options)
    # the initial cells with mass, split into k^d sub-cells
    grid = initial.grid
    k = int(max(1, min(3, np.floor((MAX_PAIRS / max(1, len(x0))) ** (1 / grid.dim)))))
    offsets = (np.arange(k) + 0.5) / k - 0.5
    sub = np.stack(np.meshgrid(*[offsets] * grid.dim, indexing="ij"), -1).reshape(-1, grid.dim) * grid.spacing
    starts = (x0[:, None, :] + sub[None]).reshape(-1, grid.dim)
    ends = (found.evaluate(starts @ M0.T - m0) + m1) @ root
    return (
        found.squared_distance + float(np.sum((m1 - m0) ** 2)),
        Pairs(starts, ends, np.repeat(a, len(sub)) / len(sub)),
        found,
    )


def _cic(grid: Grid, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cloud-in-cell weights of ``points`` on the centres of a grid of at least 2 cells per axis:
    flat indices and weights (2^d, p); points beyond the outermost centres go to them."""
    d, shape = grid.dim, np.asarray(grid.shape)
    t = np.clip((points - (np.asarray(grid.lower) + 0.5 * grid.spacing)) / grid.spacing, 0.0, shape - 1.0)
    base = np.minimum(t.astype(np.int64), shape - 2)
    frac = t - base
    strides = np.cumprod(np.r_[shape[1:], 1][::-1])[::-1]
    flat = base @ strides
    idx, wts = np.empty((2**d, len(points)), np.int64), np.ones((2**d, len(points)))
    for corner in range(2**d):
        idx[corner] = flat
        for a in range(d):
            if (corner >> a) & 1:
                idx[corner] += strides[a]
                wts[corner] *= frac[:, a]
            else:
                wts[corner] *= 1.0 - frac[:, a]
    return idx, wts


def _smoothing(grid: Grid, cov: np.ndarray) -> np.ndarray | None:
    """The lattice kernel of N(0, cov) on the grid's spacing (sums to 1), or None where it is
    narrower than a quarter cell on every axis."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    if np.all(sd < 0.25 * grid.spacing):
        return None
    half = np.minimum(np.ceil(4.0 * sd / grid.spacing), np.asarray(grid.shape) - 1).astype(int)
    axes = [np.arange(-n, n + 1) * h for n, h in zip(half, grid.spacing, strict=True)]
    offsets = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, grid.dim)
    reg = cov + 1e-6 * np.diag(grid.spacing**2)
    kernel = np.exp(-0.5 * np.einsum("ij,ij->i", offsets @ np.linalg.inv(reg), offsets))
    return (kernel / kernel.sum()).reshape([2 * n + 1 for n in half])


def grid_feedback(reach: Reach, pairs: Pairs, grid: Grid, noise: float = 0.0) -> np.ndarray:
    """The feedback (N, m, *grid.shape) at the centres of ``grid``: at step k the least-energy
    input to the expected end, ``u_k(z) = to_go[k] (E[x_N | x_k = z] − to_end[k] z)``.

    What is averaged is each path's own input at its own state, ``to_go[k] (x_N − to_end[k] x_k)``:
    the pairs' paths at step k are deposited on the centres (cloud in cell), their mass and
    ``x_N − to_end[k] x_k``, and the ratio is the conditional mean. (Averaging the ends and
    subtracting ``to_end[k] z`` at the centre adds ``to_end[k] (x̄ − z)``, a first-order error
    wherever a cell's paths sit off its centre: 5.8× the fresh-draw floor on a ring thinner than a
    cell, against 1.04×, ``bench/density_steering.py --thin``.) With noise the bridges' Gaussians
    around the paths spread the deposit, and since a bridge's input at z is
    ``to_go[k] (x_N − to_end[k] z)``, the spread's own shift of the centroid is added back.
    Centres no path comes near take the nearest centre's expected end: off the paths it steers
    toward where the nearby mass is going."""
    from scipy.ndimage import distance_transform_edt
    from scipy.signal import fftconvolve

    d, size = grid.dim, grid.size
    z = grid.centres
    gap = pairs.ends - pairs.starts @ reach.Phi.T
    out = np.empty((reach.steps, reach.to_go.shape[1], *grid.shape))
    for k in range(reach.steps):
        at = pairs.starts @ reach.P[k].T + gap @ reach.Q[k].T
        rest = (pairs.ends - at @ reach.to_end[k].T) * pairs.weights[:, None]
        idx, wts = _cic(grid, at)
        flat = idx.ravel()
        mass = np.bincount(flat, weights=(wts * pairs.weights).ravel(), minlength=size)
        fields = [mass] + [np.bincount(flat, weights=(wts * rest[:, a]).ravel(), minlength=size) for a in range(d)]
        centroid = z
        kernel = _smoothing(grid, noise * reach.bridge[k]) if noise > 0 else None
        if kernel is not None:
            fields += [mass * z[:, a] for a in range(d)]
            fields = [fftconvolve(f.reshape(grid.shape), kernel, mode="same").ravel() for f in fields]
        valid = fields[0] > 1e-12 * fields[0].max()
        share = np.where(valid, 1.0 / np.where(valid, fields[0], 1.0), 0.0)
        if kernel is not None:
            centroid = np.stack(fields[1 + d :], axis=1) * share[:, None]
        expected = np.stack(fields[1 : 1 + d], axis=1) * share[:, None] + centroid @ reach.to_end[k].T
        if not valid.all():
            nearest = distance_transform_edt(~valid.reshape(grid.shape), return_distances=False, return_indices=True)
            expected = expected.T.reshape(d, *grid.shape)[(slice(None), *nearest)].reshape(d, size).T
        u = (expected - z @ reach.to_end[k].T) @ reach.to_go[k].T
        out[k] = u.T.reshape(-1, *grid.shape)
    return out


def _sweep_grid(reach: Reach, pairs: Pairs, cells: int, noise: float) -> Grid:
    """The policy's grid: about ``cells`` cells on the box the paths visit (all but the lightest
    pairs that carry 1e-6 of the mass together; with noise, 3 standard deviations of the bridge
    beyond), a cell of margin on each side."""
    order = np.argsort(pairs.weights)
    heavy = np.ones(len(order), bool)
    heavy[order[np.cumsum(pairs.weights[order]) <= 1e-6]] = False
    starts, gap = pairs.starts[heavy], (pairs.ends - pairs.starts @ reach.Phi.T)[heavy]
    seen = []
    for k in range(reach.steps + 1):
        at = starts @ reach.P[k].T + gap @ reach.Q[k].T
        seen += [at.min(axis=0), at.max(axis=0)]
    spread = 3.0 * np.sqrt(noise * np.max(np.diagonal(reach.bridge, axis1=1, axis2=2), axis=0)) if noise > 0 else 0.0
    rough = _box_grid(np.array(seen), cells, spread)
    return _box_grid(np.array(seen), cells, spread + rough.spacing)


def steer_grid(
    reach: Reach,
    initial: GridDensity,
    target: GridDensity,
    method: str,
    noise: float = 0.0,
    options: dict | None = None,
    grid: Grid | None = None,
) -> SteeringResult:
    """Steering between two grid densities: the coupling of the cell masses by ``method`` —
    ``lp`` (the exact LP on the reduced cost, POT), ``static`` (the back-and-forth engine on a
    regular grid in reduced coordinates) or ``sinkhorn`` (noise > 0: the discrete Schrödinger
    bridge) — and its feedback (:func:`grid_feedback`) on ``grid``, by default one of as many
    cells as the finer density's on the box the paths sweep (:func:`_sweep_grid`)."""
    if noise > 0 and method != "sinkhorn":
        raise DomainError(f"with noise grids are steered by method sinkhorn, not {method}", ("method",))
    if method == "lp":
        cost, pairs = _lp_pairs(reach, initial, target)
    elif method == "sinkhorn":
        if not reach.continuous or noise <= 0:
            raise DomainError(
                "method sinkhorn is the Schrödinger bridge: continuous dynamics with noise > 0", ("method",)
            )
        limit = (options or {}).get("time_limit")
        cost, pairs = _sinkhorn_pairs(
            reach, initial, target, noise, None if limit is None else time.perf_counter() + limit
        )
    elif method == "static":
        cost, pairs, _ = _static_pairs(reach, initial, target, options or {})
    else:
        raise ValueError(f"unknown method {method!r}")
    if grid is None:
        grid = _sweep_grid(reach, pairs, max(initial.grid.size, target.grid.size), noise)
    return SteeringResult(float(cost), method, reach.times, GridPolicy(grid, grid_feedback(reach, pairs, grid, noise)))
