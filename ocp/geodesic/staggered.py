"""The staggered space-time discretisation of Papadakis, Peyré & Oudet (SIAM J. Imaging
Sci. 7, 2014), shared by every Benamou–Brenier solver.

Units are normalised so that one set of solver parameters fits every grid: coordinates
are divided by L, the longest side of the box, and densities are multiplied by the box's
volume (their mean becomes 1). In these units, with T time cells (Δs = 1/T) and a
spatial grid of n₁ × … × n_d cells of sides h_i:

* the *staggered* variables U = (f, m₁, …, m_d): f on the time faces s_k = k/T,
  shape (T + 1, n…), with f₀ = ρ₀ and f_T = ρ₁ fixed; m_i on the faces normal to axis i at
  the time centres, shape (T, …, n_i + 1, …), with m_i = 0 on the boundary faces
  (no flux);
* the *centred* variables V = (f̄, m̄₁, …, m̄_d), shape (1 + d, T, n…), the averages of
  U's two neighbouring faces (the interpolation I);
* the continuity equation div U = (f_{k+1} − f_k)/Δs + Σ_i (m_{i, j+1} − m_{i, j})/h_i = 0
  on every space-time cell;
* the energy Σ_cells |m̄|²/f̄, which times ``energy_scale`` is W₂² in the grid's units
  (the midpoint rule for ∫∫ |m|²/ρ).

Unbalanced (``delta``, the length scale δ/L): U gains the source ξ = δ' ζ on the space-time
cells (its own centred value: I is the identity on it), the continuity equation reads
div U − ξ/δ' = 0, and the energy Σ (|m̄|² + ξ²)/f̄ is the WFR action — so the proximal step is
unchanged, with ξ one more momentum-like component, and the continuity projection becomes a
screened Poisson problem (DCT eigenvalues λ + 1/δ'²). Densities are then divided by ``mass``
(the mean of the two end masses) as well, so that f stays of order 1 whatever the masses.

The continuity projection the proximal solver needs is diagonalised by a DCT-II (a Neumann
Poisson problem in space-time); the graph projection of I is a tridiagonal solve per axis
(I*I restricted to interior faces is tridiagonal ¼, ½, ¼), by the Thomas algorithm.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.fft as sfft
import scipy.sparse as sp

from ocp.geodesic import kernels
from ocp.geodesic.problem import BenamouBrenierProblem, GeodesicResult, Progress


@dataclass(frozen=True, eq=False)
class Staggered:
    """The staggered space-time discretisation of a problem: cells, time steps, spacings normalised
    by the unit of length ``length``, and the units of mass and length the solvers work in."""

    shape: tuple[int, ...]  # spatial cells n₁ … n_d
    time_steps: int
    spacing: tuple[float, ...]  # normalised h_i
    length: float  # L, the unit of length
    volume: float  # the box's volume in the grid's units
    delta: float | None = None  # unbalanced: the WFR length scale δ / L
    mass: float = 1.0  # the unit of mass (unbalanced: the mean of the end masses)

    @classmethod
    def of(cls, problem: BenamouBrenierProblem, time_steps: int | None = None) -> Staggered:
        grid = problem.grid
        extent = np.asarray(grid.upper, float) - np.asarray(grid.lower, float)
        length = float(extent.max())
        delta = getattr(problem, "length_scale", None)
        mass = 1.0
        if delta is not None:
            mass = 0.5 * float((problem.source.sum() + problem.target.sum()) * grid.cell_volume)
        return cls(
            tuple(grid.shape),
            int(time_steps or problem.time_steps),
            tuple(float(h) for h in extent / np.asarray(grid.shape) / length),
            length,
            float(np.prod(extent)),
            None if delta is None else float(delta) / length,
            mass,
        )

    # -- sizes ---------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def ds(self) -> float:
        return 1.0 / self.time_steps

    @property
    def cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def unbalanced(self) -> bool:
        return self.delta is not None

    @property
    def inv_delta(self) -> float:
        """1/δ', the source's factor in the continuity equation (0 when balanced: no source)."""
        return 0.0 if self.delta is None else 1.0 / self.delta

    @property
    def energy_scale(self) -> float:
        """W₂² = energy_scale · Σ_cells |m̄|²/f̄ (see the module docstring)."""
        return self.mass * self.length**2 * self.ds / self.cells

    def potential_energy(self, V: np.ndarray, potential: np.ndarray | None) -> float:
        """∫∫ V ρ dx ds of the centred densities V[0] (``potential`` in the grid's units)."""
        if potential is None:
            return 0.0
        return float(self.energy_scale / self.length**2 * np.sum(potential * V[0], dtype=np.float64))

    def face_shape(self, axis: int) -> tuple[int, ...]:
        shape = [self.time_steps, *self.shape]
        shape[axis + 1] += 1
        return tuple(shape)

    @property
    def cell_shape(self) -> tuple[int, ...]:
        return (self.time_steps, *self.shape)

    @property
    def variables(self) -> int:
        """The staggered variables: f, m₁ … m_d, and ξ when unbalanced."""
        return 1 + self.dim + self.unbalanced

    @property
    def centred_shape(self) -> tuple[int, ...]:
        return (self.variables, self.time_steps, *self.shape)

    # -- variables -----------------------------------------------------------------------
    def normalise(self, density: np.ndarray) -> np.ndarray:
        """PDF values (unit mass in the grid's units) → f (mean 1)."""
        return density * (self.volume / self.mass)

    def denormalise(self, f: np.ndarray) -> np.ndarray:
        return f * (self.mass / self.volume)

    def linear_path(self, source: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
        """U with f linear in s between the end densities (given as f) and no momentum."""
        s = np.linspace(0.0, 1.0, self.time_steps + 1).reshape(-1, *([1] * self.dim))
        f = (1 - s) * source[None] + s * target[None]
        sources = [np.zeros(self.cell_shape)] if self.unbalanced else []
        return [f] + [np.zeros(self.face_shape(i)) for i in range(self.dim)] + sources

    # -- operators -----------------------------------------------------------------------
    def interpolate(self, U: list[np.ndarray], out: np.ndarray | None = None) -> np.ndarray:
        """I U: the centred averages, shape (1 + d, T, n…) (of U's precision unless ``out`` is given)."""
        V = np.empty(self.centred_shape, np.result_type(*U)) if out is None else out
        for v in range(1 + self.dim):
            u, w = self._rows(U[v], v, V.dtype), self._rows(V[v], v, written=True)
            kernels.midpoints(u, w, w, self._inner(v), False, kernels.threads(u.size))
        if self.unbalanced:
            V[-1] = U[-1]
        return V

    def divergence(self, U: list[np.ndarray]) -> np.ndarray:
        """div U on the space-time cells, shape (T, n…)."""
        out = np.empty(self.cell_shape, np.result_type(*U))
        for v in range(1 + self.dim):
            u, o = self._rows(U[v], v, out.dtype), self._rows(out, v, written=True)
            kernels.add_difference(u, 1.0 / self._axis(v)[1], o, self._inner(v), v == 0, kernels.threads(u.size))
        if self.unbalanced:
            out -= U[-1] * self.inv_delta
        return out

    def _rows(self, a: np.ndarray, v: int, dtype=None, written: bool = False) -> np.ndarray:
        """Variable v's array (or one on the cells) as the rows of the kernels' staggered operators
        (:mod:`.kernels`): (lines before v's staggered axis, the rest); of ``dtype`` if given."""
        if dtype is not None and a.dtype != dtype:
            a = a.astype(dtype)
        return kernels.view(a, (self._outer(self._axis(v)[0]), -1), written=written)

    def _inner(self, v: int) -> int:
        """The values between two faces of variable v along its staggered axis."""
        return math.prod(self._sizes[self._axis(v)[0] + 1 :])

    @property
    def _sizes(self) -> tuple[int, ...]:
        return (self.time_steps, *self.shape)

    def _axis(self, v: int) -> tuple[int, float]:
        """The staggered axis of variable v (of f, m₁ … m_d) in (time, space…), and its step."""
        return (0, self.ds) if v == 0 else (v, self.spacing[v - 1])

    def _outer(self, a: int) -> int:
        """The number of lines of a variable staggered along axis a (the axes before it)."""
        return math.prod(self._sizes[:a])  # (np.prod on a tuple: 20 µs a call, 3 % of an iteration)

    @cached_property
    def _poisson_inverse(self) -> np.ndarray:
        """1/eigenvalues of div div* (Neumann, DCT-II basis) on the space-time cells; 0 for
        the constant mode (div U sums to 0 when the masses agree). Unbalanced, of
        div div* + 1/δ'² (the source's part), the constant mode included."""
        sizes = [self.time_steps, *self.shape]
        steps = [self.ds, *self.spacing]
        lam = np.zeros(sizes)
        for a, (n, h) in enumerate(zip(sizes, steps, strict=True)):
            k = np.arange(n)
            shape = [1] * len(sizes)
            shape[a] = n
            lam = lam + ((2 - 2 * np.cos(np.pi * k / n)) / h**2).reshape(shape)
        if self.unbalanced:
            return 1.0 / (lam + self.inv_delta**2)
        lam.flat[0] = np.inf
        return 1.0 / lam

    def project_continuity(self, U: list[np.ndarray], out: list[np.ndarray] | None = None) -> list[np.ndarray]:
        """The orthogonal projection of U onto {div U = 0}, boundary values kept.

        U − D* p with D D* p = div U, D the divergence restricted to interior faces (so
        D D* is the Neumann Laplacian of the space-time cells); unbalanced, the source gains
        p / δ' (the constraint is D U − ξ/δ' = 0)."""
        div = self.divergence(U)
        threads = kernels.threads(div.size)
        r = sfft.dctn(div, type=2, norm="ortho", overwrite_x=True, workers=threads)
        r *= self._cast(r.dtype)
        p = sfft.idctn(r, type=2, norm="ortho", overwrite_x=True, workers=threads)
        out = [np.empty_like(u) for u in U] if out is None else out
        # D* p on interior faces is minus the difference quotient of p across the face
        for v, (u, o) in enumerate(zip(U, out, strict=True)):
            if v == 1 + self.dim:  # the source
                np.add(u, p * self.inv_delta, out=o)
                continue
            kernels.add_gradient(
                self._rows(u, v),
                self._rows(p, v),
                1.0 / self._axis(v)[1],
                self._rows(o, v, written=True),
                self._inner(v),
                threads,
            )
        return out

    def project_graph(self, U: list[np.ndarray], V: np.ndarray, out: tuple[list[np.ndarray], np.ndarray] | None = None):
        """The orthogonal projection of (U, V) onto {V = I U}, boundary values of U kept.

        Per variable, U_int ← U_int + (Id + I*I)⁻¹ I*(V − I U) along its staggered axis,
        where Id + I*I on interior faces is tridiagonal (¼, 3/2, ¼): one Thomas sweep per
        line (:func:`.kernels.graph_update`). ``out`` may be (U, V) itself."""
        outU, outV = ([np.empty_like(u) for u in U], np.empty_like(V)) if out is None else out
        for v in range(1 + self.dim):  # R = V − I U
            u, r = self._rows(U[v], v, V.dtype), self._rows(V[v], v)
            kernels.midpoints(u, r, self._rows(outV[v], v, written=True), self._inner(v), True, kernels.threads(u.size))
        R = outV
        for v, (u, o) in enumerate(zip(U, outU, strict=True)):
            if v == 1 + self.dim:  # the source, its own centred value: the mean of the two
                np.add(u, 0.5 * (V[v] - u), out=o)
                continue
            a, _h = self._axis(v)
            outer, n = self._outer(a), self._sizes[a]
            cp, inv = self._thomas[v]
            kernels.graph_update(
                kernels.view(R[v], (outer, n, -1)),
                kernels.view(u, (outer, n + 1, -1)),
                kernels.view(o, (outer, n + 1, -1), written=True),
                cp,
                inv,
                kernels.threads(R[v].size),
            )
        return outU, self.interpolate(outU, out=outV)

    def adjoint(self, p: np.ndarray) -> list[np.ndarray]:
        """D* p for p on the space-time cells: minus the difference quotients of p across the
        interior faces (0 on the fixed end faces and the box's faces), −p/δ' for the source."""
        out = [np.zeros((self.time_steps + 1, *self.shape), p.dtype)]
        out += [np.zeros(self.face_shape(i), p.dtype) for i in range(self.dim)]
        for v in range(1 + self.dim):
            h = self.ds if v == 0 else self.spacing[v - 1]
            _take(out[v], v, slice(1, -1))[...] = -np.diff(p, axis=v) * (1.0 / h)
        if self.unbalanced:
            out.append(-p * self.inv_delta)
        return out

    def blocked_variables(self, obstacle: np.ndarray) -> list[np.ndarray]:
        """Per staggered variable, where an obstacle (a mask of the spatial cells) forces it to 0:
        f on the obstacle's cells, m on every face of an obstacle cell, ξ on the obstacle."""
        out = [np.broadcast_to(obstacle, (self.time_steps + 1, *self.shape))]
        for i in range(self.dim):
            pad = [(0, 0)] * self.dim
            pad[i] = (1, 0)
            before = np.pad(obstacle, pad)  # the cell below the face
            pad[i] = (0, 1)
            after = np.pad(obstacle, pad)  # the cell above it
            out.append(np.broadcast_to(before | after, self.face_shape(i)))
        if self.unbalanced:
            out.append(np.broadcast_to(obstacle, self.cell_shape))
        return out

    def project_continuity_outside(
        self,
        U: list[np.ndarray],
        obstacle: np.ndarray,
        tolerance: float = 1e-12,
        max_iterations: int = 2000,
        callback: Callable[[], None] | None = None,
    ) -> list[np.ndarray]:
        """U with every variable the obstacle blocks set to 0, then projected orthogonally onto
        the continuity equation in the remaining ones: U − D_F* p with D_F D_F* p = div U, D_F
        the divergence restricted to the free variables — a Poisson problem on the free
        space-time cells with no flux into the obstacle, solved by conjugate gradients
        preconditioned by the whole box's (DCT) inverse. (The proximal iteration reaches
        ρ = 0 on the obstacle only at its fixed point; this makes it exact for the iterate
        returned.) ``callback()`` is called after every CG iteration (a solver's cancellation
        check: it may raise)."""
        from scipy.sparse.linalg import LinearOperator, cg

        blocked = self.blocked_variables(obstacle)
        out = [np.where(b, 0.0, u) for u, b in zip(U, blocked, strict=True)]
        free = ~np.broadcast_to(obstacle, self.cell_shape)
        rhs = self.divergence(out)[free]

        def extend(x):
            p = np.zeros(self.cell_shape)
            p[free] = x
            return p

        def normal(x):
            W = [np.where(b, 0.0, w) for w, b in zip(self.adjoint(extend(x)), blocked, strict=True)]
            return self.divergence(W)[free]

        def precondition(x):
            r = sfft.dctn(extend(x), type=2, norm="ortho")
            r *= self._poisson_inverse
            return sfft.idctn(r, type=2, norm="ortho")[free]

        n = int(free.sum())
        scale = max(float(np.linalg.norm(rhs)), 1e-300)
        p, _info = cg(
            LinearOperator((n, n), normal),
            rhs,
            M=LinearOperator((n, n), precondition),
            rtol=tolerance,
            atol=tolerance * scale * 1e-3,
            maxiter=max_iterations,
            callback=None if callback is None else (lambda _x: callback()),
        )
        for o, w, b in zip(out, self.adjoint(extend(p)), blocked, strict=True):
            o -= np.where(b, 0.0, w)
        return out

    @cached_property
    def _thomas(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per variable, the Thomas factors of Id + I*I on its interior faces."""
        return [kernels.thomas_factors(max(self._sizes[v] - 1, 0)) for v in range(1 + self.dim)]

    def _cast(self, dtype) -> np.ndarray:
        """The Poisson inverse in ``dtype`` (cached)."""
        cache = self.__dict__.setdefault("_casts", {})
        key = np.dtype(dtype)
        if key not in cache:
            cache[key] = self._poisson_inverse.astype(dtype)
        return cache[key]

    # -- energy --------------------------------------------------------------------------
    @staticmethod
    def cell_energy(V: np.ndarray) -> np.ndarray:
        """|m̄|²/f̄ per cell (0 where f̄ ≤ 0 and m̄ = 0; +inf where f̄ ≤ 0 but m̄ ≠ 0)."""
        f = V[0]
        m2 = np.sum(V[1:] ** 2, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.where(f > 0, m2 / np.where(f > 0, f, 1.0), np.where(m2 > 0, np.inf, 0.0))
        return e

    def squared_distance(self, V: np.ndarray) -> float:
        return float(self.energy_scale * self.cell_energy(V).sum(dtype=np.float64))

    # -- sparse operators (for the IPOPT formulation) -----------------------------------
    def sparse_operators(self):
        """(I_f, b_f, I_m, D_f, D_m, c) with, for the free variables x_f (interior faces of f)
        and x_m (interior faces of every m_i, concatenated, C order): f̄ = I_f x_f + b_f,
        m̄ = I_m x_m (all components stacked), div U = D_f x_f + D_m x_m + c, where b_f and c
        carry the fixed end densities (given later as parameters: ``b_f = E_f [f₀; f_T]``,
        ``c = E_c [f₀; f_T]``). Returns a dict of scipy.sparse matrices."""
        T, n = self.time_steps, self.shape
        cells = self.cells

        def avg(k):  # (k cells × k+1 faces) averaging
            return sp.diags([0.5, 0.5], [0, 1], shape=(k, k + 1), format="csr")

        def dif(k, h):
            return sp.diags([-1.0 / h, 1.0 / h], [0, 1], shape=(k, k + 1), format="csr")

        def along(op_faces, axis):
            """Kron of op along ``axis`` of (T, n…) with identities elsewhere."""
            sizes = [T, *n]
            mats = [sp.identity(s, format="csr") for s in sizes]
            mats[axis] = op_faces
            out = mats[0]
            for m in mats[1:]:
                out = sp.kron(out, m, format="csr")
            return out

        # time: full f faces (T+1) → interior columns 1..T-1 and boundary columns 0, T
        At, Dt = along(avg(T), 0), along(dif(T, self.ds), 0)
        interior = np.arange(cells, T * cells)
        boundary = np.r_[np.arange(cells), np.arange(T * cells, (T + 1) * cells)]
        ops = {
            "I_f": At[:, interior],
            "E_f": At[:, boundary],
            "D_f": Dt[:, interior],
            "E_c": Dt[:, boundary],
        }
        I_m, D_m = [], []
        for i in range(self.dim):
            k = n[i]
            sizes = [T, *n]
            sizes[i + 1] = k + 1
            idx = np.arange(int(np.prod(sizes))).reshape(sizes)
            inner = _take(idx, i + 1, slice(1, -1)).ravel()
            I_m.append(along(avg(k), i + 1)[:, inner])
            D_m.append(along(dif(k, self.spacing[i]), i + 1)[:, inner])
        ops["I_m"] = sp.block_diag(I_m, format="csr")
        ops["D_m"] = sp.hstack(D_m, format="csr")
        return ops


@dataclass
class StaggeredSolution:
    """A solver's iterate in the staggered variables (normalised units) with its report."""

    disc: Staggered
    U: list[np.ndarray]
    squared_distance: float
    converged: bool
    status: str
    iterations: int
    residual: float
    energy_change: float = float("nan")
    history: list[Progress] = field(default_factory=list)
    build_seconds: float = 0.0

    def result(self, problem: BenamouBrenierProblem, method: str, seconds: float) -> GeodesicResult:
        """In the grid's units: ρ = f · mass / volume on the time faces, and the cell-centred
        momentum m = ρ v = (f · mass / volume)(L v') = I(m') · L · mass / volume."""
        disc = self.disc
        IU = disc.interpolate(self.U)
        d = disc.dim
        return GeodesicResult(
            problem=problem,
            squared_distance=self.squared_distance,
            density=disc.denormalise(self.U[0]),
            momentum=np.moveaxis(IU[1 : 1 + d], 0, 1) * (disc.length * disc.mass / disc.volume),
            potential_energy=disc.potential_energy(IU, getattr(problem, "potential", None)),
            converged=self.converged,
            status=self.status,
            iterations=self.iterations,
            residual=self.residual,
            seconds=seconds,
            method=method,
            energy_change=self.energy_change,
            build_seconds=self.build_seconds,
            history=self.history,
        )


def _take(a: np.ndarray, axis: int, index: slice) -> np.ndarray:
    """The view a[..., index, ...] with ``index`` on ``axis``."""
    sl = [slice(None)] * a.ndim
    sl[axis] = index
    return a[tuple(sl)]
