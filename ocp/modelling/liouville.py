"""Propagation of a density through ẋ = f(x, t) by the characteristics of Liouville's equation.

The PDF ξ of x(t) satisfies ∂ξ/∂t + ∇·(ξ f) = 0. Along a characteristic x(t) it obeys

    d/dt log ξ(x(t), t) = −(∇·f)(x(t), t),

so propagating samples x_i(0) with their PDF values ξ_i(0) by the augmented ODE
(ẋ, d log ξ/dt) = (f, −∇·f) gives the *exact* PDF at the propagated points, up to the ODE
solver's tolerance (Halder & Bhattacharya, J. Guid. Control Dyn. 2011; the paper's
Section IV generates its Duffing data this way). The divergence is the trace of f's
Jacobian, formed symbolically by CasADi.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ocp.errors import DomainError, SolverFailure


@dataclass(frozen=True, eq=False)
class ContinuousSystem:
    """ẋ = f(x, t), y = h(x, t) as CasADi SX expressions in the symbols ``x`` (n×1) and ``t``."""

    x: ca.SX
    t: ca.SX
    f: ca.SX
    h: ca.SX

    @property
    def dim(self) -> int:
        return int(self.x.numel())

    def functions(self):
        div = ca.trace(ca.jacobian(self.f, self.x))
        F = ca.Function("liouville", [self.x, self.t], [self.f, div])
        H = ca.Function("output", [self.x, self.t], [self.h])
        return F, H


@dataclass
class Snapshot:
    """Propagated characteristics at one time: the points, the log-density carried along them
    (Liouville) and the outputs there."""

    time: float
    points: np.ndarray  # (N, n)
    log_density: np.ndarray  # (N,)
    outputs: np.ndarray  # (N, p)


class _OutOfTime(Exception):
    pass


def propagate(
    system: ContinuousSystem,
    points: np.ndarray,
    log_density: np.ndarray,
    t0: float,
    times: list[float],
    rtol: float = 1e-10,
    atol: float = 1e-12,
    time_limit: float = float("inf"),
) -> list[Snapshot]:
    """The samples, their log-PDF values and outputs at each of ``times`` (≥ t0); a solve
    longer than ``time_limit`` seconds (a stiff or nearly singular system) is refused."""
    deadline = time.perf_counter() + time_limit
    times = [float(t) for t in times]
    if any(t < t0 for t in times):
        raise DomainError(f"output times must not precede t0 = {t0}", ("times",))
    F, H = system.functions()
    N, n = points.shape
    zero = ~np.isfinite(log_density)  # PDF 0 stays 0 along its characteristic
    log_density = np.where(zero, 0.0, log_density)
    Fm, Hm = F.map(N), H.map(N)

    def rhs(t, y):
        if time.perf_counter() > deadline:
            raise _OutOfTime
        X = y[: n * N].reshape(n, N, order="F")
        dx, div = Fm(X, np.full((1, N), t))
        return np.r_[np.asarray(dx).ravel(order="F"), -np.asarray(div).ravel()]

    y0 = np.r_[points.T.ravel(order="F"), log_density]
    order = sorted(set(times))
    out: dict[float, np.ndarray] = {}
    if order and order[-1] > t0:
        from scipy.integrate import solve_ivp  # 0.5 s of imports: loaded where it runs

        with np.errstate(over="raise", invalid="raise"):
            try:
                sol = solve_ivp(
                    rhs, (t0, order[-1]), y0, method="DOP853", t_eval=[t for t in order if t > t0], rtol=rtol, atol=atol
                )
            except FloatingPointError:
                sol = None
            except _OutOfTime:
                raise SolverFailure(
                    f"integrating the characteristics took longer than the time limit ({time_limit:g} s); "
                    "the system may be stiff on this time span"
                ) from None
        if sol is None or not sol.success or not np.all(np.isfinite(sol.y)):
            why = "the state overflows (finite escape time?)" if sol is None or sol.success else sol.message
            raise SolverFailure(f"integrating the characteristics failed: {why}")
        for k, t in enumerate(sol.t):
            out[float(t)] = sol.y[:, k]
    snapshots = []
    for t in times:
        y = out.get(t)
        if y is None:  # a time not after t0: the initial state
            y = y0
        X = y[: n * N].reshape(n, N, order="F")
        Y = np.asarray(Hm(X, np.full((1, N), t)))
        snapshots.append(Snapshot(t, X.T.copy(), np.where(zero, -np.inf, y[n * N :]), Y.T.copy()))
    return snapshots
