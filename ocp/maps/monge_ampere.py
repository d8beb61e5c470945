r"""The Brenier map on a 2-D grid from the Monge–Ampère equation (Table I's third row).

With u = ½|x|² + ψ convex and T = ∇u, the push-forward condition T#ρ₀ = ρ₁ is the Monge–Ampère
equation with the second boundary condition (T maps the box onto the box),

.. math:: \det(I + D^2\psi) = \rho_0(x) / \rho_1(x + \nabla\psi), \qquad T(\partial X) = \partial X.

For a rectangular target the second boundary condition — Benamou, Froese & Oberman's
Hamilton–Jacobi form H(∇u) = 0, H the signed distance to the target's boundary — reduces on each
face to the normal component of T being that face's coordinate, i.e. the homogeneous Neumann
condition ∂ψ/∂n = 0, which the discretisation imposes by reflecting ψ across the faces.

ψ lives at the cell centres (square cells). Both schemes below are solved in logarithmic form,
log MA[ψ] − log ρ₀ + log ρ₁(T) + c = 0, with the unknown constant c (the discrete solvability
condition: e^{−c} balances the mass the discrete images miss or double-count; ≈ 0 at a good
solution) and the gauge Σψ = 0, by Newton's method with sparse Jacobians (scipy.sparse, SuperLU:
each iteration one sparse solve, like a Laplace solve) and a line search that keeps u convex along
the stencil's directions, every image inside the box, and decreases the ρ₀-weighted RMS residual.

**1. The monotone scheme, with continuation in the floor** (after Benamou, Froese & Oberman,
J. Comput. Phys. 2014). MA[ψ] is the wide-stencil monotone operator on the 9-point stencil: the
smallest, over the frames {axes, diagonals}, of the product of the second differences of u along
the frame's two directions — a soft minimum (log-sum-exp of width ``SOFTMIN``) so that Newton sees
a smooth function — which is ≥ det D²u and exact when the Hessian's eigenvectors lie along a frame.
ρ₁(T) is the mean of ρ₁ at the cell's four one-sided images (forward and backward differences of ψ
along each axis; their mean is the centred image, so this is consistent to second order where u is
smooth): where u has a kink — a ridge that splits one bump into two, the cone that opens a hole —
the centred image of the cell on the kink lands in the gap, where ρ₁ is the floor, and no bounded
second difference can balance it; the one-sided images land on both sides. log ρ₁ is a cubic
B-spline whose coefficients are the cell values (C², never outside the values' range, so a density
that jumps by the floor's 10⁴ does not ring; it smooths by O(h²)). The densities are floored at
ε × their maximum and ε is continued geometrically from 1 (nearly uniform densities, T ≈ Id) to
``floor``, the step in log ε halved when Newton fails and doubled when it succeeds.

**2. The centred scheme, from there.** From the monotone solution Newton continues on the
standard centred scheme — D²ψ by the 9-point centred differences, det(I + D²ψ) exactly, ρ₁ at the
centred image by a bicubic spline of log ρ₁ — which is second-order accurate where the map is
smooth (the monotone operator's directional error does not vanish with h). It is kept when it
converges with |c| ≤ ``SOLVABILITY`` and I + D²ψ definite at every cell (the centred scheme also
has spurious solutions, balancing a mass defect e^{−c} by spreading ρ₀ over the box); otherwise the
monotone solution is the result. ``GridMap.scheme`` says which.

**W₂².** After the centred scheme, ∫|T − x|² dρ₀ at the centres. After the monotone one — a map with
a kink — that sum undercounts: the cells on the kink are sent into the gap (split at 48²: −7.3 %).
There W₂² is the dual value of the cell-centre transport at the computed potential,
∫|x|² dρ₀ + ∫|y|² dρ₁ − 2(∫u dρ₀ + ∫u* dρ₁), u* the discrete Legendre transform on the grid: the
pair (u, u*) is feasible, so this is a lower bound of the exact LP's W₂² of the cell masses (split
−0.13 % of it at 48², disk → ring −0.48 %). ``energy_change`` (the gap between ∫|T − x|² dρ₀ and the
reported W₂²) shows the kink.

**The map at the centres.** After the centred scheme, T = x + ∇ψ by the centred differences its
equation takes. After the monotone one, by the mean of the backward and forward differences
weighted by the smoothness of ψ on each side (:func:`_weighted_gradient`): the centred difference
where ψ is smooth, the gradient of the cell's own side beside a kink. With the centred differences
the four cells around disk → ring's cone tip were sent into the hole, and the push-forward (each
cell's mass at its image) missed the ring by 1.46 % of W₂² at 48²; weighted, 0.81 % (the LP's own
map: 0.40 %). A cell the kink passes through has no side of its own: split's ridge runs through
the diagonal's centres, which still land in the gap (3.78 % at 48²; the LP's own map 2.61 %: it
sends each of the ridge's cells, whole, to one side or the other).

**What it cannot do.** The equation needs positive densities: both are floored at ``floor`` × their
maximum (``DENSITY_FLOOR`` = 1e-4 by default) and renormalised before solving; the floor biases W₂²
(Gaussians on [−1, 1]²: −0.36 % at 1e-4, +0.03 % at 1e-6 on 64²). Where Newton cannot follow the
continuation (disk → ring at 32²: the ring is three cells wide and the cone's tip sits between four
cells) the solve ends ``stalled`` with the last admissible map (``converged: false``) and says how
far it got (``continuation``: the fraction of log ε reached).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ocp.core.grid_map import GridMap
from ocp.errors import DomainError
from ocp.static import kernels
from ocp.static.problem import StaticProgress, StaticTransportProblem

METHOD = "monge_ampere"
DENSITY_FLOOR = 1e-4
TOLERANCE = 1e-8  # ρ₀-weighted RMS of the log-residual
NEWTON_ITERATIONS = 30  # per continuation step
SMALLEST_STEP = 1e-3  # of the continuation parameter t (log ε = t log floor)
#: the largest |c| the centred scheme's solution may have (its spurious solutions balance a mass
#: defect e^{−c} − 1 by sending the bulk of ρ₀ all over the box; the bench's: |c| ≈ 4.5)
SOLVABILITY = 0.05
#: the largest |c| of the monotone scheme's (measured at 48²: split −0.02, a translated bump 0.06,
#: disk → ring 0.31, 0.17 at 64² — the averaged images of a ring a few cells wide count its mass
#: imperfectly; the centred scheme's spurious solutions above had c ≈ 4.5)
MONOTONE_SOLVABILITY = 0.5
SOFTMIN = 0.05  # width of the soft minimum over the monotone operator's frames (in log MA)
#: the smoothness indicators' floor in :func:`_weighted_gradient`, relative to the mean squared
#: second difference (disk → ring at 48²: the same push-forward, 0.81 % of W², from 1e-6 to 1e-1)
WENO_EPSILON = 1e-6

#: (ψ, c) → (the residual, its Jacobian when asked), or None where ψ is not admissible
Residual = Callable[[np.ndarray, float], "tuple[np.ndarray, Callable[[], sp.csr_matrix]] | None"]


def _reflect(i: np.ndarray, n: int) -> np.ndarray:
    i = np.where(i < 0, -i - 1, i)
    return np.where(i >= n, 2 * n - 1 - i, i)


def _shift(shape, a: int, b: int) -> sp.csr_matrix:
    """(S ψ)[i, j] = ψ[i + a, j + b], ψ reflected across the faces (the Neumann condition)."""
    nx, ny = shape
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    rows = (i * ny + j).ravel()
    cols = (_reflect(i + a, nx) * ny + _reflect(j + b, ny)).ravel()
    return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(nx * ny, nx * ny))


class _Operators:
    """The finite differences on the grid (ψ reflected across the faces)."""

    def __init__(self, grid) -> None:
        shape, h = grid.shape, float(grid.spacing[0])
        eye = sp.identity(grid.size, format="csr")

        def second(a: int, b: int) -> sp.csr_matrix:  # along the unit vector ∝ (a, b)
            return ((_shift(shape, a, b) - 2 * eye + _shift(shape, -a, -b)) / (h * h * (a * a + b * b))).tocsr()

        self.dx = ((_shift(shape, 1, 0) - _shift(shape, -1, 0)) / (2 * h)).tocsr()
        self.dy = ((_shift(shape, 0, 1) - _shift(shape, 0, -1)) / (2 * h)).tocsr()
        self.dxx, self.dyy = second(1, 0), second(0, 1)
        self.dxy = (self.dx @ self.dy).tocsr()
        #: the monotone operator's frames: pairs of orthogonal directions of the 9-point stencil
        self.frames = [(self.dxx, self.dyy), (second(1, 1), second(1, -1))]
        forward_x, backward_x = ((_shift(shape, 1, 0) - eye) / h).tocsr(), ((eye - _shift(shape, -1, 0)) / h).tocsr()
        forward_y, backward_y = ((_shift(shape, 0, 1) - eye) / h).tocsr(), ((eye - _shift(shape, 0, -1)) / h).tocsr()
        #: ∇ψ by the four one-sided differences (their mean is the centred one)
        self.one_sided = [(gx, gy) for gx in (forward_x, backward_x) for gy in (forward_y, backward_y)]
        self.gauge = sp.csr_matrix(np.ones((grid.size, 1)))


class _Box:
    """Where images may go: inside the box; log ρ₁ known up to the outermost centres."""

    def __init__(self, grid) -> None:
        axes = grid.axes()
        self.x = grid.centres
        self.lo, self.hi = np.array([a[0] for a in axes]), np.array([a[-1] for a in axes])
        self.lower, self.upper = np.asarray(grid.lower, float), np.asarray(grid.upper, float)

    def images(self, gx: np.ndarray, gy: np.ndarray) -> np.ndarray | None:
        moved = self.x + np.stack([gx, gy], axis=1)
        if np.any(moved < self.lower) or np.any(moved > self.upper):
            return None  # the map leaves the box: not the second boundary condition's map
        return moved

    def log_density(self, spline, moved: np.ndarray):
        """log ρ₁ and its gradient at the images (the value at the nearest centre's box outside it)."""
        inside = (moved >= self.lo) & (moved <= self.hi)
        m = np.clip(moved, self.lo, self.hi)
        return (
            spline.ev(m[:, 0], m[:, 1]),
            spline.ev(m[:, 0], m[:, 1], dx=1) * inside[:, 0],
            spline.ev(m[:, 0], m[:, 1], dy=1) * inside[:, 1],
        )


class _QuasiInterpolant:
    """The cubic B-spline whose coefficients are the cell values (edge-padded): C², within the
    values' range, exact for linear data, an O(h²) smoothing otherwise."""

    def __init__(self, axes, values: np.ndarray) -> None:
        from scipy.interpolate import NdBSpline

        def knots(a: np.ndarray) -> np.ndarray:  # basis function i centred on centre i − 2
            return a[0] + (np.arange(len(a) + 8) - 4) * (a[1] - a[0])

        self.spline = NdBSpline(tuple(knots(a) for a in axes), np.pad(values, 2, mode="edge"), 3)

    def ev(self, x: np.ndarray, y: np.ndarray, dx: int = 0, dy: int = 0) -> np.ndarray:
        return self.spline(np.stack([x, y], axis=1), nu=(dx, dy))


def _centred(ops: _Operators, box: _Box, log0: np.ndarray, spline) -> Residual:
    def residual(psi: np.ndarray, c: float):
        a, b, d = 1 + ops.dxx @ psi, ops.dxy @ psi, 1 + ops.dyy @ psi
        det = a * d - b * b
        if not (np.all(a > 0) and np.all(det > 0) and all(np.all(1 + D @ psi > 0) for D in ops.frames[1])):
            return None  # u not convex along the stencil's four directions, or I + D²ψ not definite
        moved = box.images(ops.dx @ psi, ops.dy @ psi)
        if moved is None:
            return None
        value, gx, gy = box.log_density(spline, moved)

        def jacobian() -> sp.csr_matrix:
            return (
                sp.diags(d / det) @ ops.dxx
                + sp.diags(a / det) @ ops.dyy
                - sp.diags(2 * b / det) @ ops.dxy
                + sp.diags(gx) @ ops.dx
                + sp.diags(gy) @ ops.dy
            )

        return np.log(det) - log0 + value + c, jacobian

    return residual


def _monotone(ops: _Operators, box: _Box, log0: np.ndarray, spline) -> Residual:
    def residual(psi: np.ndarray, c: float):
        seconds = []
        for pair in ops.frames:
            values = [1 + D @ psi for D in pair]
            if not all(np.all(v > 0) for v in values):
                return None  # u not convex along the stencil's four directions
            seconds.append(values)
        logs = np.stack([np.log(p) + np.log(q) for p, q in seconds])
        low = logs.min(axis=0)
        e = np.exp(-(logs - low) / SOFTMIN)
        weights = e / e.sum(axis=0)
        log_ma = low - SOFTMIN * np.log(e.sum(axis=0))
        if box.images(ops.dx @ psi, ops.dy @ psi) is None:
            return None
        # ρ₁ as the mean over the four one-sided images (clamped to the box: a one-sided image
        # may leave it by O(h) where the centred one does not)
        total, parts = np.zeros(psi.size), []
        for gx_op, gy_op in ops.one_sided:
            moved = box.x + np.stack([gx_op @ psi, gy_op @ psi], axis=1)
            value, gx, gy = box.log_density(spline, moved)
            rho = np.exp(value)
            total += rho
            parts.append((gx_op, gy_op, rho * gx, rho * gy))

        def jacobian() -> sp.csr_matrix:
            jac = sp.csr_matrix((psi.size, psi.size))
            for w, pair, values in zip(weights, ops.frames, seconds, strict=True):
                for D, v in zip(pair, values, strict=True):
                    jac = jac + sp.diags(w / v) @ D
            for gx_op, gy_op, dx, dy in parts:
                jac = jac + sp.diags(dx / total) @ gx_op + sp.diags(dy / total) @ gy_op
            return jac

        return log_ma - log0 + np.log(total / 4) + c, jacobian

    return residual


@dataclass
class _Newton:
    """Damped Newton on one discrete equation (the gauge Σψ = 0 beside it)."""

    weight: np.ndarray  # of the merit: the source's cell masses
    gauge: sp.csr_matrix  # the column of ones (Σψ = 0)
    tolerance: float
    solvability: float
    on_iteration: Callable[[np.ndarray, float], bool]  # (ψ, merit) → stop now

    def merit(self, r: np.ndarray) -> float:
        return float(np.sqrt(np.sum(self.weight * r * r)))

    def __call__(self, residual: Residual, psi: np.ndarray, c: float) -> tuple[np.ndarray, float, bool]:
        """(ψ, c, converged) after at most ``NEWTON_ITERATIONS`` steps from (ψ, c), fewer when
        ``on_iteration`` says stop."""
        state = residual(psi, c)
        if state is None:
            return psi, c, False
        for _ in range(NEWTON_ITERATIONS):
            r, jacobian = state
            before = self.merit(r)
            if before < self.tolerance:
                return psi, c, abs(c) <= self.solvability
            system = sp.bmat([[jacobian(), self.gauge], [self.gauge.T, None]], format="csc")
            step = spla.spsolve(system, -np.concatenate([r, [psi.sum()]]))
            if not np.all(np.isfinite(step)):
                return psi, c, False
            lam = 1.0
            while lam > 1e-4:
                new = residual(psi + lam * step[:-1], c + lam * step[-1])
                if new is not None and self.merit(new[0]) < (1 - 1e-4 * lam) * before:
                    break
                lam /= 2
            else:
                return psi, c, False
            psi, c, state = psi + lam * step[:-1], c + lam * step[-1], new
            if self.on_iteration(psi, self.merit(state[0])):
                return psi, c, False
        return psi, c, self.merit(state[0]) < self.tolerance and abs(c) <= self.solvability


class MongeAmpereSolver:
    """Newton on the Monge–Ampère equation: the monotone scheme with continuation, then the
    centred one (see the module)."""

    def __init__(
        self,
        tolerance: float | None = None,
        max_iterations: int = 400,
        time_limit: float | None = None,
        floor: float = DENSITY_FLOOR,
    ):
        self.floor = floor
        self.tolerance = TOLERANCE if tolerance is None else tolerance
        self.max_iterations = max_iterations
        self.time_limit = time_limit

    def __call__(self, problem: StaticTransportProblem, progress=None) -> GridMap:
        from scipy.interpolate import RectBivariateSpline

        t0 = time.perf_counter()
        grid = problem.grid
        _check(grid)
        deadline = None if self.time_limit is None else t0 + self.time_limit
        ops, box, axes = _Operators(grid), _Box(grid), grid.axes()
        iterations, status = 0, "converged"

        def on_iteration(psi: np.ndarray, merit: float) -> bool:
            nonlocal iterations, status
            iterations += 1
            if progress is not None:
                shift = np.stack([ops.dx @ psi, ops.dy @ psi])
                w2 = float(np.sum(problem.source.ravel() * np.sum(shift**2, axis=0)) * grid.cell_volume)
                progress(StaticProgress(iterations, merit, w2, time.perf_counter() - t0, self.max_iterations))
            if deadline is not None and time.perf_counter() > deadline:
                status = "time_limit"
            elif iterations >= self.max_iterations:
                status = "max_iterations"
            return status != "converged"

        # 1. the monotone scheme, the floor continued from 1 to self.floor
        psi, c = np.zeros(grid.size), 0.0
        t, dt, reached = 0.0, 1.0, 0.0
        while t < 1.0 and status == "converged":
            target_t = min(1.0, t + dt)
            f0, f1 = (_floored(grid, r, self.floor**target_t) for r in (problem.source, problem.target))
            newton = _Newton(f0.ravel() / f0.sum(), ops.gauge, self.tolerance, MONOTONE_SOLVABILITY, on_iteration)
            residual = _monotone(ops, box, np.log(f0).ravel(), _QuasiInterpolant(axes, np.log(f1)))
            trial, trial_c, ok = newton(residual, psi, c)
            if ok:
                psi, c, t, reached = trial, trial_c, target_t, target_t
                dt = min(1.0, 2 * dt)
            else:
                dt /= 2
                if dt < SMALLEST_STEP and status == "converged":
                    status = "stalled"
        scheme = "monotone"
        # 2. the centred scheme from the monotone solution, at the given densities
        if reached == 1.0 and status == "converged":
            f0, f1 = (_floored(grid, r, self.floor) for r in (problem.source, problem.target))
            newton = _Newton(f0.ravel() / f0.sum(), ops.gauge, self.tolerance, SOLVABILITY, on_iteration)
            spline = RectBivariateSpline(axes[0], axes[1], np.log(f1), kx=3, ky=3)
            polished, polished_c, ok = newton(_centred(ops, box, np.log(f0).ravel(), spline), psi, c)
            if ok:
                psi, c, scheme = polished, polished_c, "centred"
            status = "converged"  # the monotone solution stands if the centred scheme ran out
        x = grid.centres
        if scheme == "centred":  # the gradient the scheme's equation takes
            shift = np.stack([ops.dx @ psi, ops.dy @ psi]).reshape(2, *grid.shape)
        else:
            shift = np.stack([_weighted_gradient(psi.reshape(grid.shape), float(grid.spacing[0]), a) for a in (0, 1)])
        images = x.T.reshape(2, *grid.shape) + shift
        potential = (0.5 * np.sum(x**2, axis=1) + psi).reshape(grid.shape)
        result = GridMap(
            grid=grid,
            source=problem.source,
            target=problem.target,
            images=images,
            potential=potential,
            squared_distance=0.0,
            method=METHOD,
            status=status,
            iterations=iterations,
            seconds=0.0,
        )
        result.squared_distance = (
            result.primal_squared_distance if scheme == "centred" else dual_squared_distance(problem, potential)
        )
        result.continuation, result.scheme = reached, scheme
        result.seconds = time.perf_counter() - t0
        return result


def _weighted_gradient(psi: np.ndarray, h: float, axis: int) -> np.ndarray:
    """∂ψ/∂x_axis at the centres as the mean of the backward and forward differences, each weighted
    by the inverse square of the second difference on its own side (ENO/WENO's smoothness
    indicator; ψ reflected across the faces). Where ψ is smooth the two indicators agree to O(h)
    and this is the centred difference to O(h²); across a kink the side the kink is on has a second
    difference O(1/h) times larger and gets almost no weight, so a cell beside the kink takes the
    gradient of its own side, not the mean of both (which lands in the gap)."""
    n = psi.shape[axis]
    padded = np.pad(psi, [(2, 2) if a == axis else (0, 0) for a in range(psi.ndim)], mode="symmetric")
    u = [np.take(padded, np.arange(k, k + n), axis=axis) for k in range(5)]  # ψ at i − 2 … i + 2
    backward, forward = (u[2] - u[1]) / h, (u[3] - u[2]) / h
    rough_back, rough_fwd = (u[2] - 2 * u[1] + u[0]) ** 2, (u[4] - 2 * u[3] + u[2]) ** 2
    eps = WENO_EPSILON * float(np.mean((u[3] - 2 * u[2] + u[1]) ** 2)) + 1e-300
    w_back, w_fwd = 1 / (eps + rough_back), 1 / (eps + rough_fwd)
    return (w_back * backward + w_fwd * forward) / (w_back + w_fwd)


def dual_squared_distance(problem: StaticTransportProblem, u: np.ndarray) -> float:
    """∫|x|² dρ₀ + ∫|y|² dρ₁ − 2(∫u dρ₀ + ∫u* dρ₁), u* the discrete Legendre transform of u on the
    grid: a lower bound of the W₂² of the cell masses (u(x) + u*(y) ≥ x·y at every pair of centres)."""
    grid = problem.grid
    axes = grid.axes()
    conjugate = kernels.legendre(
        np.ascontiguousarray(u, float).ravel(),
        np.asarray(grid.shape, np.int64),
        np.concatenate(axes),
        np.cumsum([0] + [len(a) for a in axes]).astype(np.int64),
    )
    m0 = problem.source.ravel() / problem.source.sum()
    m1 = problem.target.ravel() / problem.target.sum()
    r2 = np.sum(grid.centres**2, axis=1)
    return float(m0 @ r2 + m1 @ r2 - 2 * (m0 @ u.ravel() + m1 @ conjugate))


def _check(grid) -> None:
    if grid.dim != 2:
        raise DomainError(f"monge_ampere is implemented on 2-D grids, not {grid.dim}-D", ("method",))
    if min(grid.shape) < 4:
        raise DomainError("monge_ampere needs at least 4 cells along each axis", ("grid", "shape"))
    hx, hy = grid.spacing
    if not np.isclose(hx, hy, rtol=1e-9):
        raise DomainError(
            f"monge_ampere needs square cells; this grid's are {hx:g} × {hy:g} (choose shape ∝ the box's sides)",
            ("grid",),
        )


def _floored(grid, rho: np.ndarray, floor: float) -> np.ndarray:
    f = rho + floor * rho.max()
    return f / (f.sum() * grid.cell_volume)
