"""The staggered Benamou–Brenier problem as a CasADi NLP solved by IPOPT.

Variables: f on the interior time faces and m on the interior space faces (the fixed
end densities and the zero boundary fluxes are parameters and constants). The energy
Σ_cells |I_m m|² / (I_f f + b_f) and the continuity equation D_f f + D_m m + c = 0 are
written with the sparse operators of :class:`.staggered.Staggered` (sparse DM), with
f ≥ 0 on the faces (so every centred density, a denominator, is ≥ 0; the proximal
solver only needs the centred values ≥ 0 — on the cases tested the two optima agree to
1e-5). The NLP and its IPOPT instance are built once per (grid shape, spacing, T,
tolerance, iteration limit) and cached in the process; the end densities are parameters
and the time limit is per call (:mod:`ocp.core.ipopt_watch`). It is the exact
optimum of the discretisation the proximal solver approximates: the reference for small
grids and 1-D.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ocp.core.ipopt_watch import SILENT, IterationWatch
from ocp.errors import SolverFailure
from ocp.geodesic.problem import BenamouBrenierProblem, GeodesicResult, Progress, ProgressCallback
from ocp.geodesic.staggered import Staggered, StaggeredSolution

DENOMINATOR_SHIFT = 1e-12
"""|m̄|²/(f̄ + 1e-12) in normalised units (mean density 1): keeps the energy and its
derivatives finite where the density vanishes (there the optimal m̄ is 0 as well)."""


def _dm(a) -> ca.DM:
    a = a.tocsc()
    a.sort_indices()
    return ca.DM(ca.Sparsity(a.shape[0], a.shape[1], a.indptr.tolist(), a.indices.tolist()), a.data.tolist())


@lru_cache(maxsize=8)
def _nlp(shape: tuple[int, ...], time_steps: int, spacing: tuple[float, ...], unbalanced: bool, potential: bool):
    """The NLP in x = (f, m[, ξ]) with parameters p = (f₀, f_T[, V' per cell][, 1/δ'])."""
    disc = Staggered(shape, time_steps, spacing, 1.0, 1.0)
    ops = disc.sparse_operators()
    nf, nm = ops["I_f"].shape[1], ops["I_m"].shape[1]
    cells = disc.cells * time_steps
    nxi = cells if unbalanced else 0
    x = ca.MX.sym("x", nf + nm + nxi)
    p = ca.MX.sym("p", 2 * disc.cells + (disc.cells if potential else 0) + (1 if unbalanced else 0))
    ends = p[: 2 * disc.cells]
    xf, xm = x[:nf], x[nf : nf + nm]
    fbar = ca.mtimes(_dm(ops["E_f"]), ends)
    div = ca.mtimes(_dm(ops["D_m"]), xm) + ca.mtimes(_dm(ops["E_c"]), ends)
    if nf:
        fbar = fbar + ca.mtimes(_dm(ops["I_f"]), xf)
        div = div + ca.mtimes(_dm(ops["D_f"]), xf)
    mbar = ca.reshape(ca.mtimes(_dm(ops["I_m"]), xm), cells, disc.dim)
    # unscaled: each cell contributes O(1) in normalised units, so the gradient's entries
    # are O(1) and IPOPT's absolute tolerances (dual_inf_tol, compl_inf_tol) mean something
    squares = ca.sum2(mbar**2)
    if unbalanced:
        xi = x[nf + nm :]
        squares = squares + xi**2
        div = div - xi * p[-1]
    energy = ca.sum1(squares / (fbar + DENOMINATOR_SHIFT))
    if potential:  # Σ V' f̄, V' repeated over the time cells (C order: time outermost)
        v = p[2 * disc.cells : 3 * disc.cells]
        energy = energy + ca.dot(ca.repmat(v, time_steps, 1), fbar)
    return {"x": x, "p": p, "f": energy, "g": div * disc.ds}, nf, nm, nxi


@lru_cache(maxsize=8)
def _solver(shape, time_steps, spacing, tolerance, max_iterations, unbalanced=False, potential=False):
    nlp, nf, nm, nxi = _nlp(shape, time_steps, spacing, unbalanced, potential)
    relay = IterationWatch("bb_progress", nf + nm + nxi, nlp["g"].numel(), nlp["p"].numel())
    opts: dict[str, Any] = dict(SILENT)
    opts.update(
        {
            "expand": True,
            "iteration_callback": relay,
            "ipopt.tol": tolerance,
            "ipopt.dual_inf_tol": tolerance,
            "ipopt.compl_inf_tol": tolerance,
            "ipopt.constr_viol_tol": min(tolerance, 1e-9),
            "ipopt.max_iter": max_iterations,
            "ipopt.bound_relax_factor": 0.0,  # f ≥ 0 exactly: f̄ is a denominator
        }
    )
    return ca.nlpsol("benamou_brenier", "ipopt", nlp, opts), relay, nf, nm, nxi


@dataclass(frozen=True)
class IpoptSolver:
    """``solver(problem) -> GeodesicResult`` by IPOPT on the same discretisation.

    ``tolerance`` is IPOPT's (scaled) KKT tolerance and its absolute dual-infeasibility,
    complementarity and constraint-violation tolerances, in normalised units."""

    tolerance: float = 1e-7
    max_iterations: int = 1000
    time_limit: float = 600.0

    def __call__(self, problem: BenamouBrenierProblem, progress: ProgressCallback | None = None) -> GeodesicResult:
        start = time.perf_counter()
        return self.staggered(problem, progress).result(problem, "ipopt", time.perf_counter() - start)

    def staggered(self, problem: BenamouBrenierProblem, progress: ProgressCallback | None = None) -> StaggeredSolution:
        start = time.perf_counter()
        disc = Staggered.of(problem)
        potential = getattr(problem, "potential", None)
        obstacle = getattr(problem, "obstacle", None)
        solver, relay, nf, nm, nxi = _solver(
            disc.shape,
            disc.time_steps,
            disc.spacing,
            float(self.tolerance),
            int(self.max_iterations),
            disc.unbalanced,
            potential is not None,
        )
        build_seconds = time.perf_counter() - start
        history: list[Progress] = []

        def report(objective: float, violation: float) -> None:
            p = Progress(
                len(history) + 1,
                violation,
                objective * disc.energy_scale,
                time.perf_counter() - start,
                int(self.max_iterations),
            )
            history.append(p)
            if progress is not None:
                progress(p)

        f0, f1 = disc.normalise(problem.source), disc.normalise(problem.target)
        U0 = disc.linear_path(f0, f1)
        params = [f0.ravel(), f1.ravel()]
        if potential is not None:
            params.append(potential.ravel() / disc.length**2)
        if disc.unbalanced:
            params.append(np.array([disc.inv_delta]))
        lbx = np.r_[np.zeros(nf), np.full(nm + nxi, -np.inf)]
        ubx = np.full(nf + nm + nxi, np.inf)
        lbg = np.zeros(disc.cells * disc.time_steps)
        ubg = lbg.copy()
        if obstacle is not None:
            # the variables the obstacle blocks are fixed at 0 (IPOPT removes fixed variables),
            # and its cells' continuity rows, 0 = 0 then, are left free
            fixed = _interior(disc, disc.blocked_variables(obstacle))
            lbx[fixed], ubx[fixed] = 0.0, 0.0
            rows = np.broadcast_to(obstacle, disc.cell_shape).ravel()
            lbg[rows], ubg[rows] = -np.inf, np.inf
        x0 = np.r_[U0[0][1:-1].ravel(), np.zeros(nm + nxi)]
        sol, stats = relay.solve(
            solver,
            self.time_limit,
            report,
            x0=np.clip(x0, lbx, ubx),
            p=np.concatenate(params),
            lbx=lbx,
            ubx=ubx,
            lbg=lbg,
            ubg=ubg,
        )
        x = np.asarray(sol["x"]).ravel()
        status = stats.get("return_status", "unknown")
        if not np.all(np.isfinite(x)):
            raise SolverFailure(f"IPOPT ended with {status} and no usable iterate")
        U = _unpack(disc, x, nf, f0, f1)
        if obstacle is not None:  # exactly 0 where fixed (IPOPT returns fixed variables as given)
            U = [np.where(b, 0.0, u) for u, b in zip(U, disc.blocked_variables(obstacle), strict=True)]
        V = disc.interpolate(U)
        residual = float(np.linalg.norm(disc.divergence(U)) * disc.ds / max(float(np.linalg.norm(V[0])), 1e-300))
        energies = [h.squared_distance for h in history[-2:]]
        change = (
            abs(energies[-1] - energies[0]) / max(abs(energies[-1]), 1e-300) if len(energies) == 2 else float("nan")
        )
        return StaggeredSolution(
            disc,
            U,
            disc.squared_distance(V),
            bool(stats.get("success", False)),
            status,
            int(stats.get("iter_count", 0)),
            residual,
            change,
            history,
            build_seconds,
        )


def _unpack(disc: Staggered, x: np.ndarray, nf: int, f0: np.ndarray, f1: np.ndarray) -> list[np.ndarray]:
    """The staggered U from IPOPT's x (interior faces, C order per variable)."""
    T = disc.time_steps
    f = np.empty((T + 1, *disc.shape))
    f[0], f[-1] = f0, f1
    f[1:-1] = np.maximum(x[:nf], 0.0).reshape(T - 1, *disc.shape)
    U = [f]
    offset = nf
    for i in range(disc.dim):
        shape = disc.face_shape(i)
        inner = list(shape)
        inner[i + 1] -= 2
        k = int(np.prod(inner))
        m = np.zeros(shape)
        sl = [slice(None)] * m.ndim
        sl[i + 1] = slice(1, -1)
        m[tuple(sl)] = x[offset : offset + k].reshape(inner)
        offset += k
        U.append(m)
    if disc.unbalanced:
        U.append(x[offset:].reshape(disc.cell_shape))
    return U


def _interior(disc: Staggered, per_variable: list[np.ndarray]) -> np.ndarray:
    """A mask over IPOPT's x from masks of the staggered variables: their interior faces, in
    x's order (f, m₁ … m_d, ξ)."""
    parts = [per_variable[0][1:-1].ravel()]
    for i in range(disc.dim):
        parts.append(np.take(per_variable[1 + i], range(1, disc.face_shape(i)[i + 1] - 1), axis=i + 1).ravel())
    if disc.unbalanced:
        parts.append(per_variable[-1].ravel())
    return np.concatenate(parts)
