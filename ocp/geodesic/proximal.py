"""Douglas–Rachford proximal splitting for the staggered Benamou–Brenier problem.

The method of Papadakis, Peyré & Oudet (2014, Sec. 4.2): with z = (U, V) the staggered
and centred variables of :mod:`.staggered`, minimise G₁(z) + G₂(z) where

    G₁(U, V) = ι{div U = 0}(U) + Σ_cells |m̄|²/f̄     (separable: a Poisson projection
                                                     and a per-cell cubic)
    G₂(U, V) = ι{V = I U}                           (a tridiagonal solve per axis)

by w ← w + α (prox_γG₂(2 z − w) − z), z = prox_γG₁(w). In normalised units (mean
density 1, longest side 1) one (γ, α) works on every grid. The solve runs coarse to fine:
each level halves space and time until the coarsest is small, the DR state found on a
level is interpolated to the next. A plain W₂ problem has two levels (``start="static_dual"``): the
level below the finest starts from the static engine's geodesic and is solved to ``tolerance``; the
finest starts from its own static geodesic as the primal, with the dual of the coarse solution
interpolated (:func:`_with_static_primal`). A coarse optimum interpolated blurs sharp edges, which
the finest level takes 140–150 iterations to undo (the disk → ring, the ball → shell; 80 after an
interpolation in time alone), and the static geodesic alone has no dual (from it a Gaussian pair
takes 100 fine iterations; from the interpolated optimum, 30). Measured on 2 cores (the bench's
cases; min of 3) against the coarse static start alone (the interpolated optimum;
``"coarse_static"``) and ρ linear in s on every level (``"linear"``): at 64²×32 0.45–0.66 s against
0.50–0.94 and 0.70–1.01, at 128²×32 1.41–1.68 s against 1.61–2.18 and 1.60–2.62; at 48³ × 32
(in-process, min of 2) the ball → shell in 16.9 s against 28.1 (coarse static), the translated
Gaussians in 11.8 s against 11.1. Its frames are as far from the optimum's (32²×16, tolerance 3e-4,
L1 against a run to 1e-6: 0.025–0.10 against 0.07–0.10; closer on the translate and the ring,
farther on the split). Other problems start on the coarsest level from ρ linear in s, and their
coarser levels (and ``coarse_static``'s) are solved to 0.3 × ``tolerance``: the intermediate
densities — which converge much more slowly than W₂² — then start closer on the fine level
(measured at 64²×32 against the loose 1e-3: both faster, 1.2–1.8 s instead of 1.5–2.3 s, and half
the L1 error of the frames).

Accuracy: W₂² converges first; the frames follow. With the default tolerance 3e-4, W₂²
is within 0.2 % of the discretisation's optimum while the intermediate densities are a
few per cent off in L1 (4–5 % for a pair of Gaussians at 48²–64²); tolerance 1e-5 brings
that below 1 %. Where mass moves by about a cell (the late Duffing horizons) W₂² creeps
for thousands of iterations and the default stops 2–3 % above the optimum (measured at
32²×16: 0.009564 against 0.009294 at tolerance 1e-5). γ = 2 is the fastest step on the
benchmark cases; on such sub-cell problems γ = 20–80 is 3–8× faster, but no rule tried
(γ ∝ the density scale, residual balancing) was faster on both.

Obstacles, potentials and unbalanced mass (:mod:`.problem`) enter the proximal step of G₁, which
stays separable per cell: a potential V shifts f̃ by −γV' before the cubic (prox of γ(|m|²/f +
V'f), V' = V/L² in normalised units), an obstacle sets f̄ = m̄ = 0 on its cells (the prox of an
infinite cost), and the WFR source ξ is one more momentum-like component of the cubic; the
projection onto the continuity equation becomes a screened Poisson solve (:mod:`.staggered`).
Coarse levels restrict an obstacle conservatively — a coarse cell is blocked when any of its
children is — and the solve starts at the coarsest level on which that keeps the free cells'
connected components and leaves both densities' mass outside the obstacle, so that no coarse
level closes a gap the fine one leaves open or opens one it closes.

Convergence: every ``check_every`` iterations, the relative distance between z (which
satisfies the continuity equation exactly) and prox_γG₂(2 z − w) (which satisfies
V = I U exactly), and the relative change of W₂² — the larger of its change since the last
check and its mean change per check over the last ``change_window`` checks; both must fall
below ``tolerance``. (The last change alone vanishes wherever W₂² turns: from the static
start W₂² rises for some 60 iterations, then falls by 2·10⁻³ per check, and a one-check test
stopped at the turn.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numba import get_num_threads

from ocp.core.grid import Grid, block_mean
from ocp.geodesic import kernels
from ocp.geodesic.problem import BenamouBrenierProblem, GeodesicResult, Progress, ProgressCallback
from ocp.geodesic.staggered import Staggered, StaggeredSolution, _take
from ocp.static.problem import MIN_CELLS


def prox_energy(V: np.ndarray, gamma: float, out: np.ndarray | None = None) -> np.ndarray:
    """prox of γ·|m|²/f per cell: argmin ½|f − f̃|² + ½|m − m̃|² + γ|m|²/f.

    With β = 2γ and g = f + β the optimality conditions are m = f m̃/g and the cubic
    g²(g − a) = c, a = f̃ + β, c = β|m̃|²/2 ≥ 0; its largest root is the prox (f ≤ 0 gives
    (0, 0)). For a ≥ 0 the cubic has one real root, taken from Cardano's formula in a form
    without cancellation and polished by one Newton step; for a < 0 (rare: f̃ < −β) g > β
    iff β²(β − a) < c, and only those cells are solved by Newton's method (compiled, in
    double precision per cell: :mod:`.kernels`). ``out`` may be V, and must be C-contiguous."""
    out = np.empty_like(V) if out is None else out
    flat, beta = kernels.view(V, (V.shape[0], -1)), 2.0 * gamma
    dest = kernels.view(out, (out.shape[0], -1), written=True)
    n = flat.shape[1]
    threads = kernels.threads(flat.size)
    m2, ratio, u = np.empty(n, flat.dtype), np.empty(n, flat.dtype), np.empty(n)
    kernels.cardano_cubes(flat, beta, m2, u, threads)
    kernels.cube_root_guess(u.view(np.uint64), threads)
    if kernels.prox_ratio(flat, beta, m2, u, dest[0], ratio, threads):
        kernels.prox_negative(m2, beta, u, dest[0], ratio)
    kernels.scale_rows(flat, ratio, dest, threads)
    return out


STARTS = ("static_dual", "coarse_static", "static", "linear")  # see ProximalSolver.start


@dataclass(frozen=True)
class ProximalSolver:
    """``solver(problem) -> GeodesicResult``; see the module docstring."""

    tolerance: float = 3e-4
    max_iterations: int = 5000
    gamma: float = 2.0
    alpha: float = 1.9
    check_every: int = 10
    change_window: int = 3  # W²'s change: the larger of the last and the mean over this many checks
    coarsest_cells: int = 8  # the coarsest level has at least this many cells per axis
    coarse_tolerance_ratio: float = 0.3  # coarser levels are solved to 0.3 × tolerance (but static_dual's)
    time_limit: float = float("inf")
    dtype: type = np.float32  # of the iterations; the returned iterate is recomputed in float64
    # plain W₂ problems only (the others start "linear"): "coarse_static", from the static engine's
    # displacement interpolation and its momentum (_static_start) on the level below the finest
    # (the finest if it has none), then that level and the finest; "static_dual", the same, but
    # that level solved to ``tolerance`` and the finest started from its own static geodesic with
    # that level's dual (_with_static_primal); "static", the static start on the fine grid alone;
    # "linear", coarse to fine from ρ linear in s on every level; a grid the static engine
    # refuses (fewer than MIN_CELLS along an axis) starts "linear"
    start: str = "static_dual"

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}, not {self.start!r}")

    def __call__(self, problem: BenamouBrenierProblem, progress: ProgressCallback | None = None) -> GeodesicResult:
        start = time.perf_counter()
        sol = self.staggered(problem, progress)
        return sol.result(problem, "proximal", time.perf_counter() - start)

    def staggered(self, problem: BenamouBrenierProblem, progress: ProgressCallback | None = None) -> StaggeredSolution:
        """The solution in the staggered (normalised) variables, before conversion to the grid's units."""
        start = time.perf_counter()
        levels = _levels(problem, self.coarsest_cells)
        state, total = None, 0  # total: the iterations so far (the static starts' included)
        ratio, dual = self.coarse_tolerance_ratio, False  # dual: the finest starts _with_static_primal
        if problem.potential is None and np.array_equal(problem.source, problem.target):
            levels = [problem]  # no coarse levels: the fine one is solved at once (see _iterate)
        elif self.start != "linear" and problem.plain and min(problem.grid.shape) >= MIN_CELLS:
            levels = [problem] if self.start == "static" else levels[-2:]
            state, total = _static_start(levels[0], self.time_limit, progress, self.dtype)
            if self.start == "static_dual" and len(levels) == 2:
                # the coarse level gives the fine one its dual only, whose accuracy matters less
                ratio, dual = 1.0, True
        history: list[Progress] = []
        for depth, level in enumerate(levels):
            last = depth == len(levels) - 1
            disc = Staggered.of(level)
            if state is not None and depth > 0:  # (the static start is on this level already)
                state = _prolong(state, levels[depth - 1], level)
                left = self.time_limit - (time.perf_counter() - start)
                if dual and last and left > 0:
                    relay = None if progress is None else _relay(progress, history[-1], total, start)
                    state, iterations = _with_static_primal(state, level, self.gamma, left, relay)
                    total += iterations
            tol = self.tolerance if last else self.tolerance * ratio
            state, info = self._iterate(
                disc, level, state, tol, start, history, progress, total, len(levels), keep_state=not last
            )
            total += info["iterations"]
        zU, energy, residual, converged, status, change = info["z"]
        if problem.obstacle is not None:  # exactly no mass in it (the iteration gets there only in the limit)
            # its CG iterations relay the last progress, as the iterations did (cancellation)
            relay = None if progress is None or not history else (lambda: progress(history[-1]))
            zU = disc.project_continuity_outside(zU, problem.obstacle, callback=relay)
        return StaggeredSolution(disc, zU, energy, converged, status, total, residual, change, history)

    def _iterate(self, disc, problem, state, tol, start, history, progress, offset, levels=1, keep_state=True):
        layout = _Layout(disc)
        w = layout.empty(self.dtype)
        wU, wV = layout.views(w)
        if state is None:
            f0, f1 = disc.normalise(problem.source), disc.normalise(problem.target)
            for dst, src in zip(wU, disc.linear_path(f0, f1), strict=True):
                dst[...] = src
            disc.interpolate(wU, out=wV)
        else:
            for dst, src in zip(wU, state[0], strict=True):
                dst[...] = src
            wV[...] = state[1]
        # γV' for the prox (in the iterations' precision, and in double for the returned iterate)
        shift = None if problem.potential is None else (self.gamma / disc.length**2) * problem.potential
        shift_it = None if shift is None else shift.astype(self.dtype)
        keep = None if problem.obstacle is None else (~problem.obstacle).astype(np.float64)
        keep_it = None if keep is None else keep.astype(self.dtype)
        z, r = layout.empty(self.dtype), layout.empty(self.dtype)  # r = 2z − w, then projected in place
        zU, zV = layout.views(z)
        rU, rV = layout.views(r)
        gamma, alpha = self.gamma, self.alpha
        # W² is relative to its own size, down to 1e-10 of the box's squared diameter (W² ≤ that):
        # source = target has W² = 0, whose rounding-level wiggles must not count as change
        floor = 1e-10 * float(np.sum((np.asarray(problem.grid.upper) - np.asarray(problem.grid.lower)) ** 2))
        energies: list[float] = []  # W² at the checks
        residual = change = np.inf
        status, converged = "max_iterations", False
        it = 0
        if (
            state is None
            and problem.potential is None
            and np.array_equal(disc.normalise(problem.source), disc.normalise(problem.target))
        ):
            # source = target: the constant path with no momentum is the geodesic (W² = 0); the
            # splitting would only wander around it (on concentrated data, for thousands of steps)
            residual, change, status, converged = 0.0, 0.0, "converged", True
        while it < self.max_iterations and not converged:
            it += 1
            disc.project_continuity(wU, out=zU)
            _prox(wV, gamma, shift_it, keep_it, zV)
            kernels.reflect(z, w, r, kernels.threads(z.size))
            disc.project_graph(rU, rV, out=(rU, rV))  # y = P₂(r), in r's place
            step2 = kernels.relax(w, r, z, alpha, kernels.threads(w.size))  # |y − z|²: w moves by α(y − z)
            if it % self.check_every == 0 or it == self.max_iterations:  # the last one is checked too
                residual = float(np.sqrt(step2) / max(float(np.linalg.norm(z)), 1e-300))
                energy = disc.squared_distance(zV)
                energies.append(energy)
                change = _change(energies, self.change_window, floor)
                seconds = time.perf_counter() - start
                p = Progress(offset + it, residual, energy, seconds, self.max_iterations * levels)
                history.append(p)
                if progress is not None:
                    progress(p)
                if residual < tol and change < tol:
                    status, converged = "converged", True
                    break
                if seconds > self.time_limit:
                    status = "time_limit"
                    break
        del z, r, zU, zV, rU, rV  # (at 48³ × 32 each vector is 115 MB)
        # the iterate returned, in double precision (in place, one part at a time)
        U = [u.astype(np.float64) for u in wU]
        U[0][0], U[0][-1] = disc.normalise(problem.source), disc.normalise(problem.target)
        U = disc.project_continuity(U, out=U)
        V = wV.astype(np.float64)
        energy = disc.squared_distance(_prox(V, gamma, shift, keep, V))
        del V
        # the DR state, for the next level (in the iterations' precision), or None on the last
        state = (wU, wV) if keep_state else None
        return state, {"iterations": it, "z": (U, energy, residual, converged, status, change)}


def _change(energies: list[float], window: int, floor: float) -> float:
    """W²'s relative change: the larger of its last change and its mean change per check over
    the last ``window`` checks (inf before there are that many). The last change alone is 0
    wherever W² turns — from the static start W² rises for ~60 iterations and then falls by
    2·10⁻³ per check, and that test stopped at the turn (13 % above the optimum on a Duffing
    horizon); the mean alone is small where W² oscillates."""
    if len(energies) <= window:
        return np.inf
    scale = max(energies[-1], floor)
    last = abs(energies[-1] - energies[-2]) / scale
    return max(last, abs(energies[-1] - energies[-1 - window]) / (window * scale))


def _static_start(
    problem: BenamouBrenierProblem, time_limit: float, progress: Callable[..., None] | None = None, dtype=np.float64
):
    """A DR state on the problem's own grid from the static engine's geodesic, of ``dtype``: f on
    the time faces its frames ρ(k/T), m on the space faces its momentum ρv at the time centres
    averaged across each face, V = I U; and the static solve's iterations. On the Duffing horizons
    (64²×32, where mass moves by about a cell and the coarse-to-fine start creeps: 1840–13500
    iterations) it converges in 100–1390, and closer to the discretisation's optimum (measured on
    [t1, t2], [t4, t5], [t7, t8], [t9, t10]: +0.2, +1.7, +5.6, +8.8 % against +0.8, +2.3, +7.1,
    +13.6 %)."""
    from ocp.static import StaticSolver

    disc = Staggered.of(problem)
    limit = None if not np.isfinite(time_limit) else time_limit
    static = StaticSolver(time_limit=limit)(problem, progress)  # its progress relays cancellation
    T = disc.time_steps
    f = np.empty((T + 1, *disc.shape), dtype)
    f[0], f[-1] = disc.normalise(problem.source), disc.normalise(problem.target)
    faces = [np.zeros(disc.face_shape(i), dtype) for i in range(disc.dim)]
    scale = disc.volume / (disc.length * disc.mass)  # grid units → normalised momentum
    # the 2T − 1 displacement frames (two push-forwards each) are independent, and the push kernel
    # releases the GIL: they share the solve's threads (48³ × 32, Gaussians, the whole start: 3.5 s
    # on one, 2.3 s on two), and each is stored as it comes (at 48³ × 32 all of them took 140 MB)
    with ThreadPoolExecutor(max(1, get_num_threads())) as pool:
        for k, rho in enumerate(pool.map(lambda k: static.density_at(k / T), range(1, T)), start=1):
            f[k] = disc.normalise(rho)
        for k, frame in enumerate(pool.map(lambda k: static.frame((k + 0.5) / T), range(T))):
            for i in range(disc.dim):
                m = frame.density * frame.velocity[i] * scale  # at the cell centres
                _take(faces[i][k], i, slice(1, -1))[...] = 0.5 * (
                    _take(m, i, slice(None, -1)) + _take(m, i, slice(1, None))
                )
    U = [f, *faces]
    return (U, disc.interpolate(U)), static.iterations


def _relay(progress: ProgressCallback, last: Progress, offset: int, start: float) -> Callable[..., None]:
    """The static solve's reports as the splitting's: its iterations counted after ``offset``, the
    splitting's ``last`` residual and W² (cancellation and a rising count reach the job)."""

    def relay(p) -> None:
        seconds = time.perf_counter() - start
        progress(Progress(offset + p.iteration, last.residual, last.squared_distance, seconds, last.bound))

    return relay


def _with_static_primal(state, problem: BenamouBrenierProblem, gamma: float, time_limit: float, progress=None):
    """The prolonged DR state w = z + (w − z), z = prox_γG₁(w) its primal, with z replaced by the
    static geodesic on ``problem``'s own grid (:func:`_static_start`), and the static solve's
    iterations; w − z, γ times a subgradient of G₁ at z (the dual), is kept. A coarse optimum
    prolonged blurs sharp edges, which the fine level then takes 140–150 iterations to undo (the
    disk → ring, ball → shell), while the static geodesic has them but no dual: from it alone the
    splitting takes 100 iterations even on a Gaussian pair, where the prolonged optimum takes 30.
    In place, in the state's precision (plain problems: no potential, no obstacle)."""
    wU, wV = state
    disc = Staggered.of(problem)
    for w, z in zip(wU, disc.project_continuity(wU), strict=True):  # w − z, before the static start
        w -= z
    wV -= prox_energy(wV, gamma)
    (sU, sV), iterations = _static_start(problem, time_limit, progress, wV.dtype)
    for w, s in zip([*wU, wV], [*sU, sV], strict=True):
        w += s
    return (wU, wV), iterations


def _prox(V: np.ndarray, gamma: float, shift: np.ndarray | None, keep: np.ndarray | None, out: np.ndarray):
    """The proximal step of G₁'s energy part into ``out``: ``shift`` (γV', or None) subtracted
    from f̃ first; the obstacle's cells (where ``keep``, or None, is 0) set to 0 before the
    cubic, whose prox of 0 is 0 (the iteration drives f̃ there far below 0, where the cubic
    needs Newton's method)."""
    if shift is None and keep is None:
        return prox_energy(V, gamma, out=out)
    if keep is not None:
        np.multiply(V, keep, out=out)
    else:
        out[...] = V
    if shift is not None:
        out[0] -= shift
        if keep is not None:
            out[0] *= keep
    return prox_energy(out, gamma, out=out)


class _Layout:
    """One flat vector holding U = (f, m₁…m_d) and V, so DR's vector updates are single
    numpy operations."""

    def __init__(self, disc: Staggered):
        self.shapes = [(disc.time_steps + 1, *disc.shape)] + [disc.face_shape(i) for i in range(disc.dim)]
        if disc.unbalanced:
            self.shapes.append(disc.cell_shape)
        self.shapes.append(disc.centred_shape)
        self.sizes = [int(np.prod(s)) for s in self.shapes]
        self.size = sum(self.sizes)

    def empty(self, dtype=np.float64) -> np.ndarray:
        return np.empty(self.size, dtype=dtype)

    def views(self, x: np.ndarray):
        parts, o = [], 0
        for shape, n in zip(self.shapes, self.sizes, strict=True):
            parts.append(x[o : o + n].reshape(shape))
            o += n
        return parts[:-1], parts[-1]


def _levels(problem: BenamouBrenierProblem, coarsest: int) -> list[BenamouBrenierProblem]:
    """The problem and its coarsenings (space and time halved while every axis keeps at
    least ``coarsest`` cells and divides by 2, and while a coarsened obstacle keeps the free
    cells' connected components and no density's mass under it), coarsest first."""
    levels = [problem]
    while True:
        p = levels[-1]
        n = p.grid.shape
        T = p.time_steps
        if any(k % 2 or k // 2 < coarsest for k in n) or T % 2 or T // 2 < 2:
            break
        grid = Grid(p.grid.lower, p.grid.upper, tuple(k // 2 for k in n))
        source, target = block_mean(p.source, 2), block_mean(p.target, 2)
        obstacle = None
        if p.obstacle is not None:
            obstacle = block_mean(p.obstacle.astype(float), 2) > 0
            if not _same_topology(p.obstacle, obstacle, source, target):
                break
        potential = None if p.potential is None else block_mean(p.potential, 2)
        levels.append(BenamouBrenierProblem(grid, source, target, T // 2, obstacle, potential, p.length_scale))
    return levels[::-1]


def _linear_along(arr: np.ndarray, axis: int, x: np.ndarray) -> np.ndarray:
    """``arr`` interpolated linearly along ``axis`` at the fractional indices ``x``, clamped to
    the end values outside (map_coordinates' order 1, mode "nearest", one axis at a time: the
    multilinear interpolation is their product, and at 48³ × 32 this takes 0.2 s where
    map_coordinates on the whole space-time grid took 3.8 s)."""
    n = arr.shape[axis]
    x = np.clip(x, 0.0, n - 1)
    i0 = np.minimum(np.floor(x).astype(np.intp), max(n - 2, 0))
    i1 = np.minimum(i0 + 1, n - 1)
    shape = [1] * arr.ndim
    shape[axis] = x.size
    w = (x - i0).reshape(shape)
    a0, a1 = np.take(arr, i0, axis=axis), np.take(arr, i1, axis=axis)
    a1 -= a0
    a1 *= w
    a0 += a1
    return a0


def _same_topology(fine: np.ndarray, coarse: np.ndarray, source: np.ndarray, target: np.ndarray) -> bool:
    """Whether the coarse obstacle leaves as many connected free regions as the fine one, and
    the (coarse) densities no mass under it."""
    from scipy.ndimage import label

    if source[coarse].any() or target[coarse].any():
        return False
    return bool(label(~fine)[1] == label(~coarse)[1])


def _prolong(state, coarse: BenamouBrenierProblem, fine: BenamouBrenierProblem):
    """Interpolate a DR state (U, V) from ``coarse`` to ``fine`` (multilinear, on each
    variable's own staggered positions), then reset the fixed boundary values."""
    wU, wV = state
    dc, df = Staggered.of(coarse), Staggered.of(fine)
    d = dc.dim

    def positions(disc, staggered_axis):
        """Coordinates in units of the coarse index, per axis of a (time, space…) array."""
        out = []
        sizes = [disc.time_steps, *disc.shape]
        for a, n in enumerate(sizes):
            ratio = (dc.time_steps if a == 0 else dc.shape[a - 1]) / n
            if a == staggered_axis:
                out.append(np.arange(n + 1) * ratio)  # faces
            else:
                out.append((np.arange(n) + 0.5) * ratio - 0.5)  # centres
        return out

    def interp(arr, staggered_axis):
        for axis, x in enumerate(positions(df, staggered_axis)):
            arr = _linear_along(arr, axis, x)
        return arr

    U: list[np.ndarray] = [interp(wU[0], 0)] + [interp(wU[1 + i], i + 1) for i in range(d)]
    U += [interp(u, None) for u in wU[1 + d :]]  # the source (unbalanced), cell-centred
    U[0][0] = df.normalise(fine.source)
    U[0][-1] = df.normalise(fine.target)
    for i in range(d):
        m = U[1 + i]
        for end in (0, -1):  # no flux through the box's faces
            sl: list[slice | int] = [slice(None)] * m.ndim
            sl[i + 1] = end
            m[tuple(sl)] = 0.0
    V = np.stack([interp(wV[v], None) for v in range(len(wV))])
    return U, V
