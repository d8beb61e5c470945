r"""The Brenier map on a 1-D or 2-D grid from the Monge–Ampère equation (Table I's third row).

With u = ½|x|² + ψ convex and T = ∇u, the push-forward condition T#ρ₀ = ρ₁ is the Monge–Ampère
equation with the second boundary condition (T maps the box onto the box),

.. math:: \det(I + D^2\psi) = \rho_0(x) / \rho_1(x + \nabla\psi), \qquad T(\partial X) = \partial X.

For a rectangular target the second boundary condition — Benamou, Froese & Oberman's
Hamilton–Jacobi form H(∇u) = 0, H the signed distance to the target's boundary — reduces on each
face to the normal component of T being that face's coordinate, i.e. the homogeneous Neumann
condition ∂ψ/∂n = 0, which the discretisation imposes by reflecting ψ across the faces.

ψ lives at the cell centres; cells may have any sides (h₁ ≠ h₂), and 1-D grids are the same
schemes with one axis (MA[ψ] = 1 + ψ'', monotone as it is). Both schemes below are solved in logarithmic form,
log MA[ψ] − log ρ₀ + log ρ₁(T) + c = 0, with the unknown constant c (the discrete solvability
condition: e^{−c} balances the mass the discrete images miss or double-count; ≈ 0 at a good
solution) and the gauge Σψ = 0, by Newton's method with sparse Jacobians (scipy.sparse, SuperLU:
each iteration one sparse solve, like a Laplace solve) and a line search that keeps u convex along
the stencil's directions, every image inside the box, and decreases the ρ₀-weighted RMS residual.

**1. The monotone scheme, with continuation in the floor** (after Benamou, Froese & Oberman,
J. Comput. Phys. 2014). MA[ψ] is the wide-stencil monotone operator on the 9-point stencil: the
smallest, over the frames {axes, diagonals}, of Π_k v_kᵀD²u v_k / det(V)², the second differences
of u along the frame's two stencil vectors v_k = (o₁h₁, o₂h₂) over the squared determinant of
V = [v₁ v₂] — a soft minimum (log-sum-exp of width ``SOFTMIN``) so that Newton sees a smooth
function. By Hadamard's inequality each frame's value is ≥ det D²u, with equality when the v_k are
conjugate under D²u (on square cells: when the Hessian's eigenvectors lie along the frame; on
oblong cells the diagonals are not orthogonal and the axes frame is the exact one at the identity).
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

**Stopping.** Newton gives up on a continuation step when its merit fell by less than
``STALL_RATIO`` over ``STALL_WINDOW`` iterations (a crawl: a shorter step serves better), and the
continuation stops ``stalled`` when ``UNSOLVABLE_TRIES`` steps in a row, each half the last, reached
a solution whose |c| is over the bound — the floor at which the discrete equation stops balancing
mass lies within the last step.

**What it cannot do.** The equation needs positive densities: both are floored at ``floor`` × their
maximum (``DENSITY_FLOOR`` = 1e-4 by default) and renormalised before solving; the floor biases W₂²
(Gaussians on [−1, 1]²: −0.36 % at 1e-4, +0.03 % at 1e-6 on 64²). Where Newton cannot follow the
continuation (disk → ring at 32²: the ring is three cells wide and the cone's tip sits between four
cells) the solve ends ``stalled`` with the last admissible map (``converged: false``) and says how
far it got (``continuation``: the fraction of log ε reached). 3-D is refused: on the 27-point
stencil with its four frames, the sparse LU of each Newton step took 17 s in all at 20³ (85 s at
24³) for a W² still 2.5 % above the closed form on a Gaussian pair (the back-and-forth method:
0.4 %); ``static`` is the method for 3-D grids.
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
#: Newton gives up when its merit fell by less than this factor over the last STALL_WINDOW steps
#: (a crawl that a shorter continuation step serves better: disk → ring at 32² spent 1 s so)
STALL_WINDOW, STALL_RATIO = 4, 0.8
#: the continuation stops when this many steps in a row, each half the last, reached a solution
#: whose |c| is over the bound (c grows with the floor's decrease: the bound is crossed within
#: the last step, and halving further gains little: disk → ring at 32² stopped after 189 Newton steps, now 89)
UNSOLVABLE_TRIES = 2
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


def _shift(shape, offset) -> sp.csr_matrix:
    """(S ψ)[i] = ψ[i + offset], ψ reflected across the faces (the Neumann condition)."""
    index = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    rows = np.ravel_multi_index(index, shape).ravel()
    cols = np.ravel_multi_index([_reflect(i + o, n) for i, o, n in zip(index, offset, shape, strict=True)], shape)
    size = int(np.prod(shape))
    return sp.csr_matrix((np.ones(size), (rows, cols.ravel())), shape=(size, size))


#: the monotone operator's frames per dimension: d index directions of the 3^d stencil whose
#: physical vectors v_k = (o_a h_a)_a span the space (orthogonal on cubic cells)
FRAMES: dict[int, list[tuple[tuple[int, ...], ...]]] = {
    1: [((1,),)],
    2: [((1, 0), (0, 1)), ((1, 1), (1, -1))],
}


@dataclass
class _Frame:
    """d directions v_k of the stencil: Δ_k ψ = ψ(i + o_k) − 2ψ + ψ(i − o_k) ≈ v_kᵀD²ψ v_k, and the
    frame's value Σ_k log(|v_k|² + Δ_k ψ) − log det(V)² (Hadamard: ≥ log det D²u, equal when the
    v_k are conjugate under D²u)."""

    second: list[sp.csr_matrix]  # Δ_k (unscaled)
    norms: np.ndarray  # |v_k|²
    log_det: float  # log det(V)²


class _Operators:
    """The finite differences on the grid (ψ reflected across the faces), any dimension and any
    cell sides."""

    def __init__(self, grid) -> None:
        shape, h, d = grid.shape, np.asarray(grid.spacing, float), grid.dim
        eye = sp.identity(grid.size, format="csr")
        unit = [tuple(int(a == k) for a in range(d)) for k in range(d)]
        minus = [tuple(-o for o in e) for e in unit]
        self.first = [((_shift(shape, unit[k]) - _shift(shape, minus[k])) / (2 * h[k])).tocsr() for k in range(d)]

        def raw_second(offset) -> sp.csr_matrix:
            return (_shift(shape, offset) - 2 * eye + _shift(shape, tuple(-o for o in offset))).tocsr()

        #: D²ψ: the 3-point second differences on the diagonal, products of centred ones off it
        self.hessian = {
            (k, m): (raw_second(unit[k]) / h[k] ** 2 if k == m else self.first[k] @ self.first[m]).tocsr()
            for k in range(d)
            for m in range(k, d)
        }
        self.frames: list[_Frame] = []
        for directions in FRAMES[d]:
            vectors = np.array(directions, float) * h  # rows v_k
            self.frames.append(
                _Frame(
                    [raw_second(o) for o in directions],
                    np.sum(vectors**2, axis=1),
                    float(np.log(np.linalg.det(vectors) ** 2)),
                )
            )
        forward = [((_shift(shape, unit[k]) - eye) / h[k]).tocsr() for k in range(d)]
        backward = [((eye - _shift(shape, minus[k])) / h[k]).tocsr() for k in range(d)]
        #: ∇ψ by the 2^d one-sided differences (their mean is the centred one)
        self.one_sided = [
            tuple(forward[k] if side else backward[k] for k, side in enumerate(sides))
            for sides in np.ndindex(*(2,) * d)
        ]
        self.gauge = sp.csr_matrix(np.ones((grid.size, 1)))
        #: the Jacobians' linear combinations: the monotone scheme's (frames' directions, then the
        #: one-sided differences image by image) and the centred one's (D²ψ's entries, then ∇ψ)
        self.monotone = _Combination(
            [D for f in self.frames for D in f.second] + [G for operators in self.one_sided for G in operators]
        )
        self.centred = _Combination(list(self.hessian.values()) + self.first)

    def gradient(self, psi: np.ndarray) -> list[np.ndarray]:
        return [D @ psi for D in self.first]


class _Combination:
    """Σ_i diag(w_i) D_i for fixed sparse D_i and weights that change: assembled by one bincount
    into the union pattern (scipy's sum of products cost 10 ms a Jacobian at 32²)."""

    def __init__(self, operators: list[sp.csr_matrix]) -> None:
        coo = [D.tocoo() for D in operators]
        self.rows = [m.row for m in coo]
        self.values = [m.data for m in coo]
        rows, cols = np.concatenate(self.rows), np.concatenate([m.col for m in coo])
        size = operators[0].shape[0]
        key = rows.astype(np.int64) * size + cols
        unique, self.slot = np.unique(key, return_inverse=True)
        self.pattern = sp.csr_matrix((np.zeros(unique.size), (unique // size, unique % size)), shape=operators[0].shape)
        self.pattern.sort_indices()  # the csr data order is the sorted keys' order

    def __call__(self, weights: list[np.ndarray]) -> sp.csr_matrix:
        data = np.concatenate([w[r] * v for w, r, v in zip(weights, self.rows, self.values, strict=True)])
        out = self.pattern.copy()
        out.data = np.bincount(self.slot, weights=data, minlength=out.data.size)
        return out


class _Box:
    """Where images may go: inside the box; log ρ₁ known up to the outermost centres."""

    def __init__(self, grid) -> None:
        axes = grid.axes()
        self.x = grid.centres
        self.lo, self.hi = np.array([a[0] for a in axes]), np.array([a[-1] for a in axes])
        self.lower, self.upper = np.asarray(grid.lower, float), np.asarray(grid.upper, float)

    def images(self, gradient: list[np.ndarray]) -> np.ndarray | None:
        moved = self.x + np.stack(gradient, axis=1)
        if np.any(moved < self.lower) or np.any(moved > self.upper):
            return None  # the map leaves the box: not the second boundary condition's map
        return moved

    def log_density(self, spline, moved: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """log ρ₁ and its gradient at the images (the value at the nearest centre's box outside it)."""
        inside = (moved >= self.lo) & (moved <= self.hi)
        m = np.clip(moved, self.lo, self.hi)
        d = m.shape[1]
        return spline(m), [spline(m, tuple(int(a == k) for a in range(d))) * inside[:, k] for k in range(d)]


def _quasi_interpolant(axes, values: np.ndarray):
    """The cubic B-spline whose coefficients are the cell values (edge-padded): C², within the
    values' range, exact for linear data, an O(h²) smoothing otherwise. (points, ν) → values."""
    from scipy.interpolate import NdBSpline

    def knots(a: np.ndarray) -> np.ndarray:  # basis function i centred on centre i − 2
        return a[0] + (np.arange(len(a) + 8) - 4) * (a[1] - a[0])

    spline = NdBSpline(tuple(knots(a) for a in axes), np.pad(values, 2, mode="edge"), 3)
    return lambda points, nu=None: spline(points, nu=nu)


def _interpolant(axes, values: np.ndarray):
    """The interpolating cubic spline of the cell values on a 1-D or 2-D grid (second-order
    accurate, as the centred scheme). (points, ν) → values."""
    if len(axes) == 1:
        from scipy.interpolate import make_interp_spline

        spline = make_interp_spline(axes[0], values, k=3)
        return lambda points, nu=None: spline(points[:, 0], nu=0 if nu is None else nu[0])
    from scipy.interpolate import RectBivariateSpline

    spline2 = RectBivariateSpline(axes[0], axes[1], values, kx=3, ky=3)
    return lambda points, nu=None: spline2.ev(points[:, 0], points[:, 1], *(nu or (0, 0)))


def _centred(ops: _Operators, box: _Box, log0: np.ndarray, spline) -> Residual:
    d = len(ops.first)

    def residual(psi: np.ndarray, c: float):
        if not all(np.all(norm + D @ psi > 0) for f in ops.frames for D, norm in zip(f.second, f.norms, strict=True)):
            return None  # u not convex along the stencil's directions
        hess = np.empty((psi.size, d, d))
        for (k, m), D in ops.hessian.items():
            hess[:, k, m] = hess[:, m, k] = (k == m) + D @ psi
        eigenvalues = np.linalg.eigvalsh(hess)  # ascending, per cell
        if np.any(eigenvalues[:, 0] <= 0):
            return None  # I + D²ψ not definite
        logdet = np.sum(np.log(eigenvalues), axis=1)
        moved = box.images(ops.gradient(psi))
        if moved is None:
            return None
        value, grad = box.log_density(spline, moved)

        def jacobian() -> sp.csr_matrix:
            inverse = np.linalg.inv(hess)  # ∂ log det M / ∂M = M⁻¹
            return ops.centred([(1 if k == m else 2) * inverse[:, k, m] for k, m in ops.hessian] + grad)

        return logdet - log0 + value + c, jacobian

    return residual


def _monotone(ops: _Operators, box: _Box, log0: np.ndarray, spline) -> Residual:
    def residual(psi: np.ndarray, c: float):
        seconds: list[list[np.ndarray]] = []
        frame_logs: list[np.ndarray] = []
        for frame in ops.frames:
            values = [norm + D @ psi for D, norm in zip(frame.second, frame.norms, strict=True)]
            if not all(np.all(v > 0) for v in values):
                return None  # u not convex along the stencil's directions
            seconds.append(values)
            frame_logs.append(np.sum([np.log(v) for v in values], axis=0) - frame.log_det)
        logs = np.stack(frame_logs)
        low = logs.min(axis=0)
        e = np.exp(-(logs - low) / SOFTMIN)
        weights = e / e.sum(axis=0)
        log_ma = low - SOFTMIN * np.log(e.sum(axis=0))
        if box.images(ops.gradient(psi)) is None:
            return None
        # ρ₁ as the mean over the 2^d one-sided images (clamped to the box: a one-sided image
        # may leave it by O(h) where the centred one does not)
        total, parts = np.zeros(psi.size), []
        for operators in ops.one_sided:
            moved = box.x + np.stack([G @ psi for G in operators], axis=1)
            value, grad = box.log_density(spline, moved)
            rho = np.exp(value)
            total += rho
            parts.append((operators, [rho * g for g in grad]))

        def jacobian() -> sp.csr_matrix:
            frame_weights = [w / v for w, values in zip(weights, seconds, strict=True) for v in values]
            return ops.monotone(frame_weights + [g / total for _, grads in parts for g in grads])

        return log_ma - log0 + np.log(total / len(ops.one_sided)) + c, jacobian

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

    def __call__(self, residual: Residual, psi: np.ndarray, c: float) -> tuple[np.ndarray, float, str]:
        """(ψ, c, outcome) after at most ``NEWTON_ITERATIONS`` steps from (ψ, c), fewer when
        ``on_iteration`` says stop or the merit stalls. The outcome is ``converged``,
        ``unsolvable`` (converged, but with |c| over ``solvability``: the discrete equation balances
        mass only by the constant, which a smaller continuation step does not cure) or ``failed``."""
        state = residual(psi, c)
        if state is None:
            return psi, c, "failed"
        merits: list[float] = []
        for _ in range(NEWTON_ITERATIONS):
            r, jacobian = state
            before = self.merit(r)
            if before < self.tolerance:
                return psi, c, "converged" if abs(c) <= self.solvability else "unsolvable"
            merits.append(before)
            if len(merits) > STALL_WINDOW and before > STALL_RATIO * merits[-1 - STALL_WINDOW]:
                return psi, c, "failed"
            system = sp.bmat([[jacobian(), self.gauge], [self.gauge.T, None]], format="csc")
            step = spla.spsolve(system, -np.concatenate([r, [psi.sum()]]))
            if not np.all(np.isfinite(step)):
                return psi, c, "failed"
            lam = 1.0
            while lam > 1e-4:
                new = residual(psi + lam * step[:-1], c + lam * step[-1])
                if new is not None and self.merit(new[0]) < (1 - 1e-4 * lam) * before:
                    break
                lam /= 2
            else:
                return psi, c, "failed"
            psi, c, state = psi + lam * step[:-1], c + lam * step[-1], new
            if self.on_iteration(psi, self.merit(state[0])):
                return psi, c, "failed"
        if self.merit(state[0]) >= self.tolerance:
            return psi, c, "failed"
        return psi, c, "converged" if abs(c) <= self.solvability else "unsolvable"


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
                shift = np.stack(ops.gradient(psi))
                w2 = float(np.sum(problem.source.ravel() * np.sum(shift**2, axis=0)) * grid.cell_volume)
                progress(StaticProgress(iterations, merit, w2, time.perf_counter() - t0, self.max_iterations))
            if deadline is not None and time.perf_counter() > deadline:
                status = "time_limit"
            elif iterations >= self.max_iterations:
                status = "max_iterations"
            return status != "converged"

        # 1. the monotone scheme, the floor continued from 1 to self.floor
        psi, c = np.zeros(grid.size), 0.0
        t, dt, reached, unsolvable = 0.0, 1.0, 0.0, 0
        while t < 1.0 and status == "converged":
            target_t = min(1.0, t + dt)
            f0, f1 = (_floored(grid, r, self.floor**target_t) for r in (problem.source, problem.target))
            newton = _Newton(f0.ravel() / f0.sum(), ops.gauge, self.tolerance, MONOTONE_SOLVABILITY, on_iteration)
            residual = _monotone(ops, box, np.log(f0).ravel(), _quasi_interpolant(axes, np.log(f1)))
            trial, trial_c, outcome = newton(residual, psi, c)
            if outcome == "converged":
                psi, c, t, reached = trial, trial_c, target_t, target_t
                dt, unsolvable = min(1.0, 2 * dt), 0
                continue
            unsolvable = unsolvable + 1 if outcome == "unsolvable" else 0
            dt /= 2
            # (a limit met inside Newton has set the status already: it stands)
            if status == "converged" and (unsolvable == UNSOLVABLE_TRIES or dt < SMALLEST_STEP):
                status = "stalled"
        scheme = "monotone"
        # 2. the centred scheme from the monotone solution, at the given densities
        if reached == 1.0 and status == "converged":
            f0, f1 = (_floored(grid, r, self.floor) for r in (problem.source, problem.target))
            newton = _Newton(f0.ravel() / f0.sum(), ops.gauge, self.tolerance, SOLVABILITY, on_iteration)
            spline = _interpolant(axes, np.log(f1))
            polished, polished_c, outcome = newton(_centred(ops, box, np.log(f0).ravel(), spline), psi, c)
            if outcome == "converged":
                psi, c, scheme = polished, polished_c, "centred"
            status = "converged"  # the monotone solution stands if the centred scheme ran out
        x = grid.centres
        if scheme == "centred":  # the gradient the scheme's equation takes
            shift = np.stack(ops.gradient(psi)).reshape(grid.dim, *grid.shape)
        else:
            shift = np.stack(
                [_weighted_gradient(psi.reshape(grid.shape), float(h), a) for a, h in enumerate(grid.spacing)]
            )
        images = x.T.reshape(grid.dim, *grid.shape) + shift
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
        1,
    )
    m0 = problem.source.ravel() / problem.source.sum()
    m1 = problem.target.ravel() / problem.target.sum()
    r2 = np.sum(grid.centres**2, axis=1)
    return float(m0 @ r2 + m1 @ r2 - 2 * (m0 @ u.ravel() + m1 @ conjugate))


def _check(grid) -> None:
    if grid.dim not in FRAMES:
        raise DomainError(f"monge_ampere is implemented on 1-D and 2-D grids, not {grid.dim}-D", ("method",))
    if min(grid.shape) < 4:
        raise DomainError("monge_ampere needs at least 4 cells along each axis", ("grid", "shape"))


def _floored(grid, rho: np.ndarray, floor: float) -> np.ndarray:
    f = rho + floor * rho.max()
    return f / (f.sum() * grid.cell_volume)
