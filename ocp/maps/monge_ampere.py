r"""The Brenier map on a 2-D grid from the Monge–Ampère equation (Table I's third row).

With u = ½|x|² + ψ convex and T = ∇u, the push-forward condition T#ρ₀ = ρ₁ is the Monge–Ampère
equation with the second boundary condition (T maps the box onto the box),

.. math:: \det(I + D^2\psi) = \rho_0(x) / \rho_1(x + \nabla\psi), \qquad T(\partial X) = \partial X.

For a rectangular target the second boundary condition — Benamou, Froese & Oberman's
Hamilton–Jacobi form H(∇u) = 0, H the signed distance to the target's boundary — reduces on each
face to the normal component of T being that face's coordinate, i.e. the homogeneous Neumann
condition ∂ψ/∂n = 0, which the discretisation imposes by reflecting ψ across the faces.

**Discretisation.** ψ at the cell centres (square cells); D²ψ by the standard centred 9-point
differences, ∇ψ by centred differences; ρ₁ at the moved points by a bicubic spline of log ρ₁. The
equation is solved in logarithmic form, log det(I + D²ψ) − log ρ₀ + log ρ₁(x + ∇ψ) + c = 0, with
the unknown constant c (the discrete solvability condition, ≈ 0 at the solution; solutions with
|c| > ``SOLVABILITY`` are refused — the centred scheme has spurious solutions that balance a mass
defect e^{−c} by sending the bulk of ρ₀ all over the box) and the gauge
Σψ = 0, by Newton's method with sparse Jacobians (scipy.sparse, SuperLU): each iteration costs one
sparse solve, like a Laplace solve. The line search keeps I + D²ψ positive definite at every cell
and u convex along the stencil's four directions (the discrete convexity BFO's monotone scheme
guarantees) and every image inside the box,
and decreases the mass-weighted residual; the target is reached by continuation along log ρ₁(t) = (1 − t) log ρ₀ + t log ρ₁, the
step in t halved when Newton fails and doubled when it succeeds. (Following the moment-matched
affine motion first did not help: a translation by 19 cells still stalled at 60 % of the way.)

**What it cannot do.** The equation needs positive densities: both are floored at
``floor`` × their maximum (``DENSITY_FLOOR`` = 1e-4 by default) and renormalised before solving.
The floor biases W₂² (Gaussians on [−1, 1]²: −0.36 % at 1e-4, +0.03 % at 1e-6 on 64²) and makes
the equation less steep: at 1e-6 a bump translated by 19 cells stalls, at 1e-4 it converges. Where the densities differ by many orders of magnitude
over much of the box — a bump translated by several of its widths (the bench case ``translate``),
kernel estimates shifted within a wide box — the floor makes the equation so steep that the
continuation stalls before the target; such a solve ends unconverged. A Brenier map that is discontinuous (mass split in two, a
target with a hole: the bench cases ``split`` and ``disk_ring``) is not the gradient of a smooth
potential: the centred scheme loses convexity there and the continuation stalls; such a solve ends
``stalled`` with the last admissible map (``converged: false``). BFO's wide-stencil monotone scheme,
which converges to the weak solution in such cases, is not implemented.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import DomainError
from ..static.problem import StaticProgress, StaticTransportProblem
from .grid_map import GridMap

METHOD = "monge_ampere"
DENSITY_FLOOR = 1e-4
TOLERANCE = 1e-8  # mass-weighted RMS of the log-residual
NEWTON_ITERATIONS = 30
SMALLEST_STEP = 1e-3  # of the continuation parameter t
#: the largest |c| admitted: det(I + D²ψ) = e^{−c} ρ₀/ρ₁(∇u) balances a mass defect of e^{−c} − 1
SOLVABILITY = 0.05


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
    def __init__(self, grid) -> None:
        shape, h = grid.shape, float(grid.spacing[0])
        n = grid.size
        eye = sp.identity(n, format="csr")
        self.dx = ((_shift(shape, 1, 0) - _shift(shape, -1, 0)) / (2 * h)).tocsr()
        self.dy = ((_shift(shape, 0, 1) - _shift(shape, 0, -1)) / (2 * h)).tocsr()
        self.dxx = ((_shift(shape, 1, 0) - 2 * eye + _shift(shape, -1, 0)) / h**2).tocsr()
        self.dyy = ((_shift(shape, 0, 1) - 2 * eye + _shift(shape, 0, -1)) / h**2).tocsr()
        self.dxy = (self.dx @ self.dy).tocsr()
        #: second differences along the diagonals (1, ±1), for the convexity test
        self.diagonals = [
            ((_shift(shape, 1, 1) - 2 * eye + _shift(shape, -1, -1)) / (2 * h**2)).tocsr(),
            ((_shift(shape, 1, -1) - 2 * eye + _shift(shape, -1, 1)) / (2 * h**2)).tocsr(),
        ]
        self.gauge = sp.csr_matrix(np.ones((n, 1)))


class MongeAmpereSolver:
    """Damped Newton on the Monge–Ampère equation with continuation (see the module)."""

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
        deadline = None if self.time_limit is None else t0 + self.time_limit
        ops = _Operators(grid)
        f0, f1 = (_floored(grid, r, self.floor) for r in (problem.source, problem.target))
        axes = grid.axes()
        x = grid.centres
        lo, hi = np.array([a[0] for a in axes]), np.array([a[-1] for a in axes])
        box_lo, box_hi = np.asarray(grid.lower, float), np.asarray(grid.upper, float)
        log0 = np.log(f0).ravel()
        weight = f0.ravel() / f0.sum()

        def residual(psi, c, spline):
            a, b, d = 1 + ops.dxx @ psi, ops.dxy @ psi, 1 + ops.dyy @ psi
            det = a * d - b * b
            if not (np.all(a > 0) and np.all(det > 0) and all(np.all(1 + D @ psi > 0) for D in ops.diagonals)):
                return None  # u not convex along the stencil's four directions, or I + D²ψ not definite
            moved = x + np.stack([ops.dx @ psi, ops.dy @ psi], axis=1)
            if np.any(moved < box_lo) or np.any(moved > box_hi):
                return None  # the map leaves the box: not the second boundary condition's map
            inside = (moved >= lo) & (moved <= hi)
            m = np.clip(moved, lo, hi)
            r = np.log(det) - log0 + spline.ev(m[:, 0], m[:, 1]) + c
            gx = spline.ev(m[:, 0], m[:, 1], dx=1) * inside[:, 0]
            gy = spline.ev(m[:, 0], m[:, 1], dy=1) * inside[:, 1]
            jac = (
                sp.diags(d / det) @ ops.dxx
                + sp.diags(a / det) @ ops.dyy
                - sp.diags(2 * b / det) @ ops.dxy
                + sp.diags(gx) @ ops.dx
                + sp.diags(gy) @ ops.dy
            )
            return r, jac, moved

        def merit(r):
            return float(np.sqrt(np.sum(weight * r * r)))

        psi, c = np.zeros(grid.size), 0.0
        t, dt, iterations, status, reached = 0.0, 1.0, 0, "converged", 0.0
        while t < 1.0:
            target_t = min(1.0, t + dt)
            g = (1 - target_t) * np.log(f0) + target_t * np.log(f1)
            g -= np.log(np.exp(g).sum() * grid.cell_volume)
            spline = RectBivariateSpline(axes[0], axes[1], g, kx=3, ky=3)
            trial, trial_c, ok = psi.copy(), c, False
            state = residual(trial, trial_c, spline)
            for _ in range(NEWTON_ITERATIONS):
                r, jac, _moved = state
                if merit(r) < self.tolerance:
                    # |c| large: a spurious discrete solution balancing a mass defect, not the map
                    ok = abs(trial_c) <= SOLVABILITY
                    break
                iterations += 1
                system = sp.bmat([[jac, ops.gauge], [ops.gauge.T, None]], format="csc")
                step = spla.spsolve(system, -np.concatenate([r, [trial.sum()]]))
                if not np.all(np.isfinite(step)):
                    break
                lam, before = 1.0, merit(r)
                while lam > 1e-4:
                    new = residual(trial + lam * step[:-1], trial_c + lam * step[-1], spline)
                    if new is not None and merit(new[0]) < (1 - 1e-4 * lam) * before:
                        break
                    lam /= 2
                else:
                    break
                trial, trial_c, state = trial + lam * step[:-1], trial_c + lam * step[-1], new
                if progress is not None:
                    shift = np.stack([ops.dx @ trial, ops.dy @ trial])
                    w2 = float(np.sum(problem.source.ravel() * np.sum(shift**2, axis=0)) * grid.cell_volume)
                    progress(
                        StaticProgress(iterations, merit(state[0]), w2, time.perf_counter() - t0, self.max_iterations)
                    )
                if deadline is not None and time.perf_counter() > deadline:
                    break
            if ok:
                psi, c, t, reached = trial, trial_c, target_t, target_t
                dt = min(1.0, 2 * dt)
            else:
                dt /= 2
            if deadline is not None and time.perf_counter() > deadline:
                status = "time_limit"
                break
            if iterations >= self.max_iterations:
                status = "max_iterations"
                break
            if dt < SMALLEST_STEP:
                status = "stalled"
                break
        if reached < 1.0 and status == "converged":
            status = "stalled"
        images = (x + np.stack([ops.dx @ psi, ops.dy @ psi], axis=1)).T.reshape(2, *grid.shape)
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
            seconds=time.perf_counter() - t0,
        )
        result.squared_distance = result.primal_squared_distance
        result.continuation = reached
        return result


def _floored(grid, rho: np.ndarray, floor: float) -> np.ndarray:
    f = rho + floor * rho.max()
    return f / (f.sum() * grid.cell_volume)
