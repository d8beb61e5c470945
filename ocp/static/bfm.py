"""The back-and-forth method (Jacobs & Léger, *A fast approach to optimal transport: the
back-and-forth method*, Numer. Math. 146, 2020) on a regular grid, for the quadratic cost.

With convex potentials φ on the target side and ψ = φ* on the source side (see
:mod:`.problem`), the dual functional

    D(φ, ψ) = ∫ ½|x|² dμ + ∫ ½|y|² dν − ∫ ψ dμ − ∫ φ dν     (≤ ½W₂², = at the optimum)

is maximised by gradient steps in the Ḣ¹ metric, alternately in φ and in ψ, each followed by
the Legendre transforms that make the pair conjugate again:

    φ ← φ + σ (−Δ)⁻¹ (∇ψ#μ − ν),   ψ ← φ*,  φ ← ψ*      (the "forth" step)
    ψ ← ψ + σ (−Δ)⁻¹ (∇φ#ν − μ),   φ ← ψ*,  ψ ← φ*      (the "back" step)

(−Δ)⁻¹ is the Neumann inverse Laplacian on the box (DCT-II, zero mean), so each step costs a few
FFTs, two Legendre transforms (linear time, :mod:`.kernels`) and a push-forward. The step σ
starts at 4 / max(μ, ν) and follows the paper's Armijo–Goldstein rule: the dual gain of a step
against its first-order prediction σ ‖∇D‖²_{Ḣ⁻¹}; above ¾ of it σ grows by 1/0.95, below ¼ it
shrinks by 0.95 — and halves when the step lost value (from a good start the first steps of
4 / max overshoot, and 0.95 a step took ~30 iterations to recover: disk → ring at 192² stopped
with its map 2 cells off, 0.12 cells with the halving).

Push-forwards are the paper's sampled ones (:func:`.kernels.push`): the map at the cell corners
by centred differences of the potential, each cell split into as many sub-cells as the map
stretches it, each sub-cell's mass put on its image's nearest centres. So zero densities need
nothing special: the potentials are defined on the whole box (the Legendre transforms do not
look at μ or ν), cells without mass push nothing, and a target with empty regions or several
components (disk → ring, one bump → two) pulls the potential's gradient across them — the map
of mass at a point of the source is then where the dual ascent's potential sends it, and between
two components of the target the map is discontinuous, as the exact one is (the potential has a
kink there). On the grid the map at a cell centre is a difference of the potential across the
cell, so within about a cell of such a jump it averages the two sides and points into the gap: an
O(h) share of the mass (split: 6 / 3.4 / 1.8 % at 48² / 96² / 192²; disk → ring 4.2 / 2.1 /
2.4 %), which W₂² hardly sees (within 0.3 % of the LP). The Brenier map is determined only where
μ > 0; elsewhere ``map`` is the gradient of the conjugate pair's extension, which is monotone and
stays in the box.

Stopping test: the best dual value's relative gain over the last 5 iterations below
``tolerance``. The dual is the accurate estimate of W₂² (within 0.3 % of the exact LP on the
bench cases at 32²–64²); the push-forward's mismatch ½ ∫ |∇ψ#μ − ν| cannot reach 0 on a grid
(sharp edges are spread over a cell by any deposit onto centres: 0.05–0.1 on the bench cases at
64²) and the map's own cost ∫ |∇ψ − x|² dμ is biased where the map jumps (−2 to −5 % on split
and disk → ring at 64²), so both are reported, not tested. Whatever stops it, the best iterate
(largest dual) is returned, with ``converged`` saying whether the test was met (``status``
``max_iterations`` or ``time_limit`` otherwise).
"""

from __future__ import annotations

import time

import numpy as np
from scipy import fft

from ocp.core.grid import block_mean
from ocp.static import kernels
from ocp.static.problem import (
    MIN_CELLS,
    Displacement,
    StaticProgress,
    StaticProgressCallback,
    StaticTransportProblem,
    StaticTransportResult,
)

SCALE_DOWN = 0.95
BACK_OFF = 0.5
UPPER, LOWER = 0.75, 0.25
MAX_SPLIT = 32  # at most this many sub-cells per axis and cell in a push-forward
STALL_WINDOW = 5
MIN_WARM_ITERATIONS = 3  # iterations at least on a grid started from the next coarser one's solve
# coarse to fine by default on grids of at least COARSE_FROM cells along every axis, from about
# COARSEST (see StaticSolver)
COARSEST, COARSE_FROM = 64, 256
PARALLEL_CELLS = 128 * 128  # grids at least this large share their kernels among numba's threads
# Sub-cell refinement (see StaticSolver): the grid's bias of W₂², measured ≈ GRID_BIAS · d · h²
# (h the longest cell side) on the Duffing horizons at 64² whatever their W₂² (k = 1, 2, 4, 8
# sub-cells: 0.00654, 0.00527, 0.00485, 0.00476 on [t9, t10]; 0.04396, 0.04241, 0.04207, 0.04200
# on [t1, t2]), falling as 1/k²; cells are split until it is below REFINE_TARGET of W₂².
GRID_BIAS = 0.1
REFINE_TARGET = 0.004
MAX_REFINED_CELLS = 2**18


class _Grid:
    """What the iteration needs of the grid, computed once: coordinates, |x|²/2, the DCT
    eigenvalues of −Δ, and the arrays the kernels take."""

    def __init__(self, grid) -> None:
        self.grid = grid
        self.shape = tuple(int(n) for n in grid.shape)
        self._parallel = int(np.prod(self.shape)) >= PARALLEL_CELLS
        if min(self.shape) < MIN_CELLS:
            from ocp.errors import DomainError

            raise DomainError(
                f"the static method needs at least {MIN_CELLS} cells along every axis of the grid", ("grid",)
            )
        self.d = len(self.shape)
        self.spacing = np.asarray(grid.spacing, float)
        self.lower = np.asarray(grid.lower, float)
        self.cell = float(grid.cell_volume)
        axes = grid.axes()
        self.axes_flat = np.concatenate(axes)
        self.offsets = np.cumsum([0] + [len(a) for a in axes]).astype(np.int64)
        self.shape_arr = np.asarray(self.shape, np.int64)
        mesh = np.meshgrid(*axes, indexing="ij")
        self.x = np.stack(mesh)  # (d, *shape)
        self.half_sq: np.ndarray = 0.5 * sum((m * m for m in mesh), np.zeros(self.shape))
        eig = np.zeros(self.shape)
        for a, (n, h) in enumerate(zip(self.shape, self.spacing, strict=True)):
            k = np.arange(n)
            lam = (2.0 / h**2) * (1.0 - np.cos(np.pi * k / n))
            eig = eig + lam.reshape([-1 if b == a else 1 for b in range(self.d)])
        eig = np.array(eig, float)
        eig.flat[0] = 1.0
        self.inv_laplacian = 1.0 / eig
        self.inv_laplacian.flat[0] = 0.0
        self.inv_laplacian32 = self.inv_laplacian.astype(np.float32)

    @property
    def threads(self) -> int:
        """Threads of the kernels and transforms: numba's current count (in the service, the solve's
        share of the cores, which may change between two iterations), on grids large enough to
        share (a thread's start costs more than a 64² transform)."""
        return kernels.get_num_threads() if self._parallel else 1

    def solve_poisson(self, f: np.ndarray) -> np.ndarray:
        """(−Δ)⁻¹ f with Neumann conditions on the box, mean zero (f's mean is ignored); in
        float32: the result is a search direction, whose step the Armijo rule scales (W₂² agrees
        with float64's to 1e-6 on the bench cases; the transforms take 40 % less)."""
        w = self.threads
        spectrum = fft.dctn(f.astype(np.float32), type=2, norm="ortho", workers=w) * self.inv_laplacian32
        return fft.idctn(spectrum, type=2, norm="ortho", workers=w).astype(float)

    def conjugate(self, u: np.ndarray) -> np.ndarray:
        """u*(y) = max_x x·y − u(x) on the grid."""
        return kernels.legendre(u.ravel(), self.shape_arr, self.axes_flat, self.offsets, self.threads).reshape(
            self.shape
        )

    def corner_map(self, u: np.ndarray) -> np.ndarray:
        """∇u at the cell corners, (d, *(shape + 1)): along axis a the difference of the two
        cells across the corner (averaged over the 2^(d−1) such pairs), extrapolated linearly to the
        faces."""
        if self.d == 2:
            corners = np.empty((2, self.shape[0] + 1, self.shape[1] + 1))
            kernels.corner_map_2d(
                np.ascontiguousarray(u, float), float(self.spacing[0]), float(self.spacing[1]), corners
            )
            return corners
        out = []
        for a in range(self.d):
            g = np.diff(u, axis=a) / self.spacing[a]
            if g.shape[a] >= 2:  # linear extrapolation to the faces (exact for quadratic u)
                first = 2 * np.take(g, [0], axis=a) - np.take(g, [1], axis=a)
                last = 2 * np.take(g, [-1], axis=a) - np.take(g, [-2], axis=a)
            else:
                first = last = g
            g = np.concatenate([first, g, last], axis=a)
            for b in range(self.d):
                if b != a:
                    pad = [(1, 1) if c == b else (0, 0) for c in range(self.d)]
                    p = np.pad(g, pad, mode="edge")
                    lo = [slice(None)] * self.d
                    hi = [slice(None)] * self.d
                    lo[b], hi[b] = slice(0, -1), slice(1, None)
                    g = 0.5 * (p[tuple(lo)] + p[tuple(hi)])
            out.append(g)
        return np.stack(out)

    def centre_map(self, corners: np.ndarray) -> np.ndarray:
        """The corner map averaged over each cell's 2^d corners: the map at the cell centres."""
        out = corners
        for a in range(self.d):
            lo = [slice(None)] * (self.d + 1)
            hi = [slice(None)] * (self.d + 1)
            lo[a + 1], hi[a + 1] = slice(0, -1), slice(1, None)
            out = 0.5 * (out[tuple(lo)] + out[tuple(hi)])
        return out

    def push(self, density: np.ndarray, corners: np.ndarray, s: float = 1.0, momentum: bool = False):
        """(x ↦ (1 − s)x + s T(x))#density, T given at the corners; with ``momentum`` also the
        moved mass times T(x) − x. Densities in, densities out."""
        rho = np.zeros(density.size)
        mom = np.zeros((self.d, density.size)) if momentum else np.zeros((self.d, 0))
        args = (
            (density * self.cell).ravel(),
            corners.reshape(self.d, -1),
            self.shape_arr,
            self.lower,
            self.spacing,
            float(s),
            MAX_SPLIT,
            rho,
            mom,
            momentum,
        )
        if self.d in (2, 3):
            kernels.push_banded(*args, self.threads)
        else:
            kernels.push(*args)
        rho = rho.reshape(self.shape) / self.cell
        if momentum:
            return rho, mom.reshape((self.d, *self.shape)) / self.cell
        return rho

    def integral(self, f: np.ndarray) -> float:
        return float(f.sum() * self.cell)


class StaticSolver:
    """The back-and-forth method with its options; ``solver(problem, progress)`` →
    :class:`StaticTransportResult`.

    ``start``: ``moments`` (default) starts from the Brenier map between the Gaussians with μ's and
    ν's means and covariances (:func:`_moment_potential`), ``identity`` from ½|x|². The method's
    slow modes are the large-scale motion of low-density regions (the Ḣ¹ step there is scaled by
    the density: from the identity a Gaussian pair on 256² needs ~80 iterations for 0.2 %); the
    moment-matched map carries exactly that motion, and measured on the bench cases it needs 5–20
    iterations and is more accurate on every one.

    ``coarsest``: solve coarse to fine from grids of about this many cells per axis (densities
    restricted by summing children's masses while every axis stays even; each level started from
    the previous one's potential, its part beyond ½|x|² interpolated multilinearly), the coarse
    levels to 10 × the tolerance. Off by default: from the moment-matched start it made no solve
    faster (Gaussians 256²: 0.21 s against 0.14 s; 1024²: 3.5 s against 2.5 s) and disk → ring at
    192² less accurate (the fine level's dual stalls before its map has left the coarse one).

    ``subcells``: read the densities as constant on each cell and solve on the grid with
    ``subcells`` sub-cells per axis and cell; the result (potentials, maps, frames) is brought back
    to the problem's grid by averaging over each cell's sub-cells (masses summed, velocities
    mass-weighted). ``None`` (the default) decides from the solve on the problem's own grid: on a
    grid, W₂² carries a bias of about ``GRID_BIAS`` · d · h² whatever the transport, which is
    nothing where mass moves many cells (the bench cases, Gaussians at 256²: k = 1) and most of the
    answer where it moves by about a cell (the late Duffing horizons at 64²: +22 … +39 % over the
    piecewise-constant densities' W₂² at k = 1, +0.0 … +1.1 % at k = 8). So k is the least with
    ``GRID_BIAS`` · d · (h/k)² ≤ ``REFINE_TARGET`` · W₂², the refined grid at most
    ``max_refined_cells`` cells (or the problem's own), and the refined solve starts from the
    coarse one's potential; where the two agree within ``REFINE_TARGET`` (the estimate assumes a
    bias that an integer shift of cells, say, does not have) the solve on the problem's own grid
    is returned. That case is told first, for the price of two Legendre transforms
    (:func:`_drop_at_two_subcells`, an upper bound of W₂²'s drop at 2 sub-cells; the drop at k is
    at most 4/3 of it under the 1/k² law): a one-cell shift at 64² took 0.74 s for the refined
    solve it then threw away, 18 times a 13-cell shift.

    ``min_subcells``: at least this many (within ``max_refined_cells``), kept whatever W₂² does —
    for a map: its value on a cell is then its mean over the cell, which where the map jumps
    (between two components of the target, across a hole) sends less of the cell's mass into
    the gap than the value at the centre (disk → ring at 48²: the push-forward's W₂² to the
    target 1.10 % of W₂² at k = 1, 0.67 % at k = 2).

    ``warm_start``: a convex source potential on the problem's grid to start from.
    """

    def __init__(
        self,
        tolerance: float = 1e-4,
        max_iterations: int = 300,
        time_limit: float | None = None,
        coarsest: int | str | None = "auto",
        start: str = "moments",
        subcells: int | None = None,
        max_refined_cells: int = MAX_REFINED_CELLS,
        min_subcells: int = 1,
    ) -> None:
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.time_limit = time_limit
        self.coarsest = coarsest
        self.start = start
        self.subcells = subcells
        self.max_refined_cells = int(max_refined_cells)
        self.min_subcells = max(1, int(min_subcells))

    def __call__(
        self, problem, progress: StaticProgressCallback | None = None, warm_start=None
    ) -> StaticTransportResult:
        t0 = time.perf_counter()
        if not isinstance(problem, StaticTransportProblem):
            problem = StaticTransportProblem(problem.grid, problem.source, problem.target)
        levels = [(problem.grid, problem.source, problem.target)]
        coarsest = self.coarsest
        if coarsest == "auto":
            coarsest = COARSEST if min(problem.grid.shape) >= COARSE_FROM else None
        while (
            warm_start is None
            and coarsest is not None
            and all(n % 2 == 0 and n // 2 >= int(coarsest) for n in levels[-1][0].shape)
        ):
            levels.append(_restrict(*levels[-1]))
        levels = [(_Grid(grid), mu, nu) for grid, mu, nu in reversed(levels)]
        psi = None if warm_start is None else np.asarray(warm_start, float)
        if psi is None and self.start == "moments":
            psi = _moment_potential(*levels[0])
        deadline = None if self.time_limit is None else t0 + self.time_limit
        history: list[StaticProgress] = []
        iterations, previous = 0, None
        carried: list[float] = []
        for k, (g, mu, nu) in enumerate(levels):
            fine = k == len(levels) - 1
            if previous is not None:
                assert psi is not None  # the coarser level's result
                psi = _prolong(previous, psi, g)
            level = _Level(g, mu, nu, self.tolerance if fine else 10 * self.tolerance, self.max_iterations, deadline)
            # the finest level's stopping window reaches back into the one before (see _Level.run);
            # the coarser ones run their own, to their looser tolerance
            out = level.run(psi, progress if fine else None, history, iterations, t0, carried if fine else None)
            psi, iterations, previous, carried = out.psi, iterations + out.iterations, g, out.bests[-STALL_WINDOW:]
            if out.status == "time_limit":
                break
        k = self._subcells(out)
        if k > 1 and out.status != "time_limit":
            g, mu, nu = _refine(out.g, out.mu, out.nu, k)
            level = _Level(g, mu, nu, self.tolerance, self.max_iterations, deadline)
            refined = level.run(_prolong(out.g, out.psi, g), progress, history, iterations, t0)
            forced = self.subcells is not None or self.min_subcells > 1
            if abs(refined.value - out.value) > REFINE_TARGET * abs(out.value) or forced:
                return refined.result(problem, iterations + refined.iterations, history, time.perf_counter() - t0, k)
            # the grid had no bias to remove (mass moved by whole cells, say): the solve on the
            # problem's own grid is kept, converged on the fewer unknowns
        return out.result(problem, iterations, history, time.perf_counter() - t0)

    def _subcells(self, level: _Level) -> int:
        """Sub-cells per axis for the refined solve (1: none); see the class docstring."""
        g = level.g
        if self.subcells is not None:
            return max(1, int(self.subcells))
        w2 = 2 * level.value
        h = float(np.max(g.spacing))
        if not w2 > 1e-12 * float(np.sum((g.spacing * np.asarray(g.shape)) ** 2)):
            return 1  # nothing moves: nothing to refine
        k = int(np.ceil(h * np.sqrt(GRID_BIAS * g.d / (REFINE_TARGET * w2))))
        cells = int(np.prod(g.shape))
        most = int(np.floor((max(self.max_refined_cells, cells) / cells) ** (1 / g.d) + 1e-9))
        k = max(1, min(max(k, self.min_subcells), most))
        if k > 1 and self.min_subcells == 1 and _drop_at_two_subcells(level) * 4 / 3 <= REFINE_TARGET * w2:
            return 1  # the bias the estimate assumes is not there: the refined solve would be kept out
        return k


class _Level:
    """The back-and-forth iteration on one grid."""

    def __init__(self, g: _Grid, mu, nu, tolerance: float, max_iterations: int, deadline) -> None:
        self.g, self.mu, self.nu = g, mu, nu
        self.tolerance, self.max_iterations, self.deadline = tolerance, max_iterations, deadline
        self.second_moments = g.integral(g.half_sq * (mu + nu))  # ∫ ½|x|² dμ + ∫ ½|y|² dν

    def dual(self, phi, psi) -> float:
        g = self.g
        return self.second_moments - g.integral(self.nu * phi) - g.integral(self.mu * psi)

    def ascend(self, u, pushed, density, sigma: float):
        """One Ḣ¹ step of the potential ``u`` on ``density``'s side, ``pushed`` being the other
        density pushed there by its conjugate's gradient: u + σ(−Δ)⁻¹(pushed − density), then the
        conjugate pair (u**, u*) — and ‖pushed − density‖²_{Ḣ⁻¹}, the step's predicted gain / σ."""
        g = self.g
        step = g.solve_poisson(pushed - density)
        u = u + sigma * step
        conjugate = g.conjugate(u)
        return g.conjugate(conjugate), conjugate, g.integral(step * (pushed - density))

    def run(self, psi, progress, history, done: int, t0: float, carried: list[float] | None = None) -> _Level:
        """Iterate from ``psi`` until the stopping test, the iteration bound or the deadline.
        ``carried``: the best dual values of the last iterations on the next coarser grid, where
        this one's start comes from; the stopping test's window then reaches back into them (the
        coarse levels have done the slow, large-scale part of the ascent, which the window is
        there to wait for), after at least ``MIN_WARM_ITERATIONS`` here."""
        g, mu, nu, tol = self.g, self.mu, self.nu, self.tolerance
        if psi is None:
            psi = g.half_sq.copy()
        phi = g.conjugate(psi)
        psi = g.conjugate(phi)
        sigma = 4.0 / max(float(mu.max()), float(nu.max()))
        value = self.dual(phi, psi)
        rho = g.push(mu, g.corner_map(psi))  # ∇ψ#μ
        best = (value, phi, psi)
        bests = [*(carried or []), value]
        least = MIN_WARM_ITERATIONS if carried else STALL_WINDOW
        self.status, it = "max_iterations", 0
        for it in range(1, self.max_iterations + 1):
            phi, psi, grad_sq = self.ascend(phi, rho, nu, sigma)  # forth: φ against ν
            new = self.dual(phi, psi)
            sigma = _armijo(sigma, new - value, grad_sq)
            value = new
            psi, phi, grad_sq = self.ascend(psi, g.push(nu, g.corner_map(phi)), mu, sigma)  # back: ψ against μ
            new = self.dual(phi, psi)
            sigma = _armijo(sigma, new - value, grad_sq)
            value = new
            if value > best[0]:
                best = (value, phi, psi)
            rho = g.push(mu, g.corner_map(psi))
            seconds = time.perf_counter() - t0
            if progress is not None:
                report = StaticProgress(
                    done + it, 0.5 * g.integral(np.abs(rho - nu)), 2 * value, seconds, done + self.max_iterations
                )
                history.append(report)
                progress(report)
            bests.append(best[0])
            if it >= least and bests[-1] - bests[-1 - STALL_WINDOW] <= tol * abs(bests[-1]):
                self.status = "converged"
                break
            if self.deadline is not None and time.perf_counter() > self.deadline:
                self.status = "time_limit"
                break
        self.value, self.phi, self.psi = best
        self.iterations, self.bests = it, bests
        return self

    def result(self, problem, iterations: int, history, seconds: float, subcells: int = 1) -> StaticTransportResult:
        """The result on ``problem``'s grid: this level's, or with ``subcells`` > 1 this refined
        level's averaged over each of the problem's cells (:func:`ocp.core.grid.block_mean`)."""
        g, mu, nu, k = self.g, self.mu, self.nu, subcells
        d = g.d
        corners_src, corners_tgt = g.corner_map(self.psi), g.corner_map(self.phi)
        T, S = g.centre_map(corners_src), g.centre_map(corners_tgt)
        primal = g.integral(mu * np.sum((T - g.x) ** 2, axis=0))
        mismatch = (
            0.5 * g.cell * k**d * float(np.abs(block_mean(g.push(mu, corners_src), k, d) - block_mean(nu, k, d)).sum())
        )

        def interpolate(s: float, with_velocity: bool) -> Displacement:
            out = _displacement(g, mu, nu, corners_src, corners_tgt, s, with_velocity)
            if k == 1:
                return out
            rho = block_mean(out.density, k, d)
            if not with_velocity:
                return Displacement(s, rho, np.zeros((d, *rho.shape)))
            return Displacement(s, rho, _ratio(block_mean(out.density * out.velocity, k, d), rho))

        return StaticTransportResult(
            problem=problem,
            source_potential=block_mean(self.psi, k, d),
            target_potential=block_mean(self.phi, k, d),
            map=block_mean(T, k, d),
            inverse_map=block_mean(S, k, d),
            squared_distance=2 * self.value,
            primal_squared_distance=primal,
            converged=self.status == "converged",
            status=self.status,
            iterations=iterations,
            residual=mismatch,
            seconds=seconds,
            interpolate=interpolate,
            history=history,
            subcells=k,
        )


def _drop_at_two_subcells(level: _Level) -> float:
    """How much lower W₂² is on the grid of 2 sub-cells per cell than on ``level``'s, at most —
    without solving there: ``level``'s potential brought onto that grid is a dual point of it,
    so twice its dual value bounds that grid's W₂² from below (within 0.2 % of it, measured, on
    a density at 64² shifted by 0.5, 1, 3.3 and 13 cells). Two Legendre transforms of the finer
    grid, where the refined solve costs dozens: a shift by whole cells, whose W₂² sub-cells do not
    change, is told from a shift by fractions of a cell before anything is paid for it."""
    g2, mu2, nu2 = _refine(level.g, level.mu, level.nu, 2)
    fine = _Level(g2, mu2, nu2, level.tolerance, 0, None)
    phi = g2.conjugate(_prolong(level.g, level.psi, g2))
    return max(0.0, 2 * level.value - 2 * fine.dual(phi, g2.conjugate(phi)))


def _moment_potential(g: _Grid, mu: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """The convex potential ½ xᵀΓx + bᵀx of the Brenier map x ↦ m₁ + Γ(x − m₀) between the
    Gaussians with the means and covariances of μ and ν (their linear part: exact for Gaussians),
    or ½|x|² (the identity) when a covariance is singular on the grid."""
    from ocp.errors import DomainError
    from ocp.transport.gaussian import brenier_matrix

    X = g.x.reshape(g.d, -1)
    moments = []
    for rho in (mu, nu):
        w = rho.ravel() * g.cell
        m = X @ w
        c = (X - m[:, None]) * w @ (X - m[:, None]).T
        moments.append((m, c))
    (m0, c0), (m1, c1) = moments
    try:
        gamma = brenier_matrix(c0, c1)
    except (DomainError, np.linalg.LinAlgError):
        return g.half_sq.copy()
    b = m1 - gamma @ m0
    return (0.5 * np.einsum("in,ij,jn->n", X, gamma, X) + b @ X).reshape(g.shape)


def _restrict(grid, mu, nu):
    """The grid with half the cells along every axis, and the densities on it (each coarse cell
    the mean of its 2^d children: masses summed)."""
    from ocp.core.grid import Grid

    coarse = Grid(tuple(grid.lower), tuple(grid.upper), tuple(n // 2 for n in grid.shape))
    return coarse, block_mean(mu, 2), block_mean(nu, 2)


def _refine(g: _Grid, mu: np.ndarray, nu: np.ndarray, k: int):
    """The grid with k sub-cells per axis and cell, and the densities constant on each cell."""
    from ocp.core.grid import Grid

    fine = Grid(tuple(g.grid.lower), tuple(g.grid.upper), tuple(k * n for n in g.shape))

    def up(f):
        for a in range(f.ndim):
            f = np.repeat(f, k, axis=a)
        return f

    return _Grid(fine), up(mu), up(nu)


def _prolong(coarse: _Grid, psi: np.ndarray, fine: _Grid) -> np.ndarray:
    """A coarse convex potential on the fine grid: its part beyond ½|x|² interpolated
    multilinearly (extrapolated linearly at the faces), ½|x|² added back."""
    from scipy.interpolate import RegularGridInterpolator

    interp = RegularGridInterpolator(coarse.grid.axes(), psi - coarse.half_sq, bounds_error=False, fill_value=None)
    return interp(fine.x.reshape(fine.d, -1).T).reshape(fine.shape) + fine.half_sq


def _armijo(sigma: float, gain: float, grad_sq: float) -> float:
    if gain < 0:  # the step lost value: far too long (the paper's 0.95 would take dozens of steps)
        return sigma * BACK_OFF
    if gain > UPPER * sigma * grad_sq:
        return sigma / SCALE_DOWN
    if gain < LOWER * sigma * grad_sq:
        return sigma * SCALE_DOWN
    return sigma


def _displacement(g: _Grid, mu, nu, corners_src, corners_tgt, s: float, with_velocity: bool) -> Displacement:
    """ρ(s) = (1 − s) T_s#μ + s (T⁻¹)_{1−s}#ν: the interpolant pushed forward from both ends and
    blended, so that each end is exact (the push-forward of μ by the identity is μ) and each side's
    push-forward error weighs least where it is largest. The velocity is the momentum deposited with
    the same weights divided by ρ(s): a mass-weighted mean of displacements, bounded by the largest
    one even where ρ(s) is small."""
    if s <= 0.0 or s >= 1.0:
        # the ends are the given densities, and the velocity is the map's displacement there:
        # v(x, 0) = T(x) − x, v(y, 1) = y − T⁻¹(y) (0 where the density is 0, as between them)
        if s <= 0.0:
            density, velocity = mu, g.centre_map(corners_src) - g.x
        else:
            density, velocity = nu, g.x - g.centre_map(corners_tgt)
        velocity = np.where(density > 0, velocity, 0.0) if with_velocity else np.zeros((g.d, *g.shape))
        return Displacement(s, density.copy(), velocity)
    fwd = g.push(mu, corners_src, s, momentum=with_velocity)
    bwd = g.push(nu, corners_tgt, 1.0 - s, momentum=with_velocity)
    if not with_velocity:
        return Displacement(s, (1 - s) * fwd + s * bwd, np.zeros((g.d, *g.shape)))
    rho = (1 - s) * fwd[0] + s * bwd[0]
    mom = (1 - s) * fwd[1] - s * bwd[1]  # the backward side moves the other way
    return Displacement(s, rho, _ratio(mom, rho))


def _ratio(mom: np.ndarray, rho: np.ndarray) -> np.ndarray:
    reached = rho > 0
    return np.where(reached, mom / np.where(reached, rho, 1.0), 0.0)
