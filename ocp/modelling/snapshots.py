r"""Problem 1.2 from snapshots of samples, in any dimension: per horizon a transport map between
consecutive snapshots, its displacement interpolation, and the velocity field it defines.

Each horizon [t_j, t_{j+1}] couples the snapshot at t_j (weighted points x_i) with the one at
t_{j+1} (y_k), either exactly (``lp``: POT's network simplex) or by the entropic map T_ε
(:mod:`ocp.transport.entropic`). The model of the horizon is the McCann interpolation of a map T
that is the gradient of a convex ψ:

.. math:: T_s = (1 - s)\,I + s\,T = \nabla\big((1 - s)\tfrac12|x|^2 + s\,\psi\big), \qquad
          s = (t - t_j)/\Delta t_j,

strongly convex for s < 1, so every x has one preimage z with T_s(z) = x (found by Newton's
method, :func:`preimage`), and the velocity in physical time is v(x, t) = (T(z) − z)/Δt_j: the
particles move on straight lines at constant speed, which is the W₂ geodesic of the map's
push-forward. Simulating a point is then exact (no time stepping): from t_j it is at T_s(x).

For an ``lp`` horizon the frames are the exact LP's displacement interpolation (the plan's
support, (1 − s) x_i + s y_k with mass P_ik) and W² its value; the field at new points is the
entropic map at the small ε of :data:`LP_FIELD_EPSILON`, started from the LP's dual potentials:
the LP's pairing made a map of every point (a smoothed Laguerre map; at the source points it lands
within a few per cent of the spread on the LP's partners).

At the model's last time a velocity needs a preimage under T itself, which exists only on T's range
(inside the convex hull of the last snapshot); elsewhere the query is refused.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ocp.errors import DomainError, SolverFailure
from ocp.transport.discrete import Empirical
from ocp.transport.entropic import EntropicMap, EntropicResult, map_cost, median_cost

#: ε of an ``lp`` horizon's field, as a fraction of the median of ½|x − y|², and the marginal
#: error its Sinkhorn solve (started from the LP's duals) stops at: at the source points the map
#: lands within 1–4 % of the snapshot's spread on the LP's partners (2000 points in 2-D and 10-D,
#: 800 in 3-D) in 50–300 iterations; a quarter of this ε halves that error for 2–5× the iterations.
#: The LP's duals alone are no such map: in 10-D most source points sit on a tie between two
#: targets (the network simplex's degenerate basis), and the map averages them (33 % of the spread)
LP_FIELD_EPSILON = 2.0**-6
LP_FIELD_TOLERANCE = 1e-3

#: ``auto`` couples a horizon by the exact LP when neither snapshot has more points than this, and
#: by the entropic map above (the LP's time grows faster than n², and its plan is n × m). On the
#: Duffing case of ``bench/identify_samples.py`` at 2000 points the LP is as fast (3–5 s for four
#: horizons), as good in 2-D, and in 10-D much better on the two Duffing coordinates, which the
#: entropic map's one ε (chosen on all ten) smooths away
AUTO_LP_POINTS = 2000

#: Newton's stopping rule for preimages: the residual |T_s(z) − x| below this fraction of the
#: snapshots' spread
PREIMAGE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Frame:
    """The displacement interpolation at physical time ``time``: weighted points."""

    time: float
    points: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class SnapshotHorizon:
    """One horizon's model: its ``map`` (the field's, see the module), W² (``squared_distance``: the
    LP's value, or the entropic map's cost Σ a_i |T(x_i) − x_i|², the kinetic energy of its
    interpolation), its frames, and the solve behind the map (``entropic``: the Sinkhorn solve and
    the ε choice; for ``lp`` the smoothing solve)."""

    start: float
    end: float
    coupling: str
    map: EntropicMap
    squared_distance: float
    frames: list[Frame]
    entropic: EntropicResult


def _frames(times: np.ndarray, s: np.ndarray, a: np.ndarray, b: np.ndarray, weights: np.ndarray) -> list[Frame]:
    """The points (1 − s) a + s b with ``weights`` at each fraction s (physical time t)."""
    return [Frame(float(t), (1 - si) * a + si * b, weights) for t, si in zip(times, s, strict=True)]


def resolve_coupling(coupling: str, n: int, m: int) -> str:
    """``coupling`` with ``auto`` resolved for snapshots of n and m points (:data:`AUTO_LP_POINTS`)."""
    if coupling != "auto":
        return coupling
    return "lp" if max(n, m) <= AUTO_LP_POINTS else "entropic"


def couple(
    source: Empirical,
    target: Empirical,
    start: float,
    end: float,
    coupling: str = "auto",
    epsilon: float | None = None,
    frames: int = 5,
    time_limit: float | None = None,
    progress: Callable[[dict], None] | None = None,
) -> SnapshotHorizon:
    """The model of the horizon [start, end] between two snapshots (see the module), by ``coupling``
    ``lp``, ``entropic`` (at ``epsilon``, or the hold-out choice when None) or ``auto``
    (:data:`AUTO_LP_POINTS`); ``frames`` frames at s = 0, 1/(F − 1), …, 1."""
    from ocp.transport.discrete import exact_plan
    from ocp.transport.entropic import entropic_map, sinkhorn

    if source.dim != target.dim:
        raise DomainError(f"the snapshots are {source.dim}- and {target.dim}-dimensional")
    coupling = resolve_coupling(coupling, len(source.points), len(target.points))
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    s = np.linspace(0.0, 1.0, frames)
    times = start + s * (end - start)
    if coupling == "entropic":
        result = entropic_map(source, target, epsilon, time_limit=time_limit, progress=progress)
        m = result.map
        out = _frames(times, s, source.points, m.evaluate(source.points), source.weights)
        return SnapshotHorizon(start, end, "entropic", m, result.squared_distance, out, result)
    if coupling != "lp":
        raise DomainError(f"unknown coupling {coupling!r}; use lp, entropic or auto")
    lp = exact_plan(source, target)
    i, k = np.nonzero(lp.plan > 0)
    out = _frames(times, s, source.points[i], target.points[k], lp.plan[i, k])
    if progress is not None:
        progress({"phase": "exact LP", "squared_distance": lp.squared_distance})
    # the LP's duals (halved: this module's potentials are for the cost ½|x − y|²) start Sinkhorn
    # at a small ε
    assert lp.potentials is not None
    f, g = lp.potentials
    smoothing = LP_FIELD_EPSILON * median_cost(source.points, target.points)
    solve = sinkhorn(
        source, target, smoothing, LP_FIELD_TOLERANCE, start=(0.5 * f, 0.5 * g), deadline=deadline, progress=progress
    )
    result = EntropicResult(solve, map_cost(solve.map, source))
    return SnapshotHorizon(start, end, "lp", solve.map, lp.squared_distance, out, result)


def preimage(m: EntropicMap, x: np.ndarray, s: float, scale: float = 1.0, max_iterations: int = 60) -> np.ndarray:
    """z with (1 − s) z + s T(z) = x for every row of ``x`` (the point of the horizon's start that
    the McCann interpolation carries to x at fraction s), by Newton's method with the Jacobian
    (1 − s) I + s ∇T (SPD: ∇T = Cov/ε) and a backtracking line search on the residual, which the
    gradient map of a strongly convex function admits; ``scale`` is the length the tolerance
    (:data:`PREIMAGE_TOLERANCE`) is relative to. Raises :class:`SolverFailure` when a point does not
    converge (s = 1 where T is not invertible, say)."""
    x = np.ascontiguousarray(x, dtype=float)
    if s <= 0.0:
        return x.copy()
    d = x.shape[1]
    z = x.copy()
    tol = PREIMAGE_TOLERANCE * max(scale, 1e-300)
    residual = (1 - s) * z + s * m.evaluate(z) - x
    norm = np.linalg.norm(residual, axis=1)
    active = np.flatnonzero(norm > tol)
    eye = np.eye(d)
    for _ in range(max_iterations):
        if active.size == 0:
            return z
        za = z[active]
        _, jacobian = m.evaluate_with_jacobian(za)
        hessian = (1 - s) * eye + s * jacobian
        hessian += (1e-12 * np.trace(hessian, axis1=1, axis2=2) / d + 1e-300)[:, None, None] * eye
        step = np.linalg.solve(hessian, residual[active][:, :, None])[:, :, 0]
        t = np.ones(active.size)
        trial = za - step
        trial_residual = (1 - s) * trial + s * m.evaluate(trial) - x[active]
        trial_norm = np.linalg.norm(trial_residual, axis=1)
        for _ in range(30):  # halve the step where the residual did not fall
            worse = ~(trial_norm <= (1 - 1e-4 * t) * norm[active])
            if not worse.any():
                break
            t[worse] *= 0.5
            trial[worse] = za[worse] - t[worse, None] * step[worse]
            trial_residual[worse] = (1 - s) * trial[worse] + s * m.evaluate(trial[worse]) - x[active][worse]
            trial_norm[worse] = np.linalg.norm(trial_residual[worse], axis=1)
        z[active], residual[active], norm[active] = trial, trial_residual, trial_norm
        active = active[norm[active] > tol]
    if active.size:
        worst = float(norm[active].max())
        if s >= 1.0:
            raise DomainError(
                f"{active.size} point(s) have no preimage under the last map (residual {worst:.2e}): at the "
                "model's last time the velocity is defined only on the map's range, inside the last snapshot's hull"
            )
        raise SolverFailure(
            f"the preimage under the McCann interpolation (s = {s:g}) did not converge at {active.size} point(s) "
            f"(residual {worst:.2e}): the map is not invertible there"
        )
    return z


@dataclass(frozen=True)
class HorizonMap:
    """One horizon of a sample-space model: its span and its map."""

    start: float
    end: float
    map: EntropicMap


class SampleFlow:
    """The identified model on samples: consecutive horizons, each the McCann interpolation of its
    map (see the module), as a function of (t, x) and the flow it generates."""

    def __init__(self, horizons: list[HorizonMap]):
        if not horizons:
            raise DomainError("a model needs at least one horizon")
        self.horizons = horizons
        self.starts = np.array([h.start for h in horizons])
        points = np.concatenate([h.map.points for h in horizons])
        self.scale = float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))) or 1.0

    @property
    def dim(self) -> int:
        return self.horizons[0].map.dim

    @property
    def span(self) -> tuple[float, float]:
        return self.horizons[0].start, self.horizons[-1].end

    def horizon_of(self, t: float) -> int:
        """The horizon containing t (the later one at a boundary)."""
        lo, hi = self.span
        if not lo <= t <= hi:
            raise DomainError(f"t = {t} is outside the model's time span [{lo}, {hi}]")
        return int(np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.horizons) - 1))

    def _fraction(self, j: int, t: float) -> float:
        h = self.horizons[j]
        return float(np.clip((t - h.start) / (h.end - h.start), 0.0, 1.0))

    def velocity(self, x: np.ndarray, t: float) -> np.ndarray:
        """v(x, t) = (T(z) − z)/Δt with z the preimage of x at t, for the rows of ``x``."""
        j = self.horizon_of(t)
        h = self.horizons[j]
        z = preimage(h.map, x, self._fraction(j, t), self.scale)
        return (h.map.evaluate(z) - z) / (h.end - h.start)

    def integrate(
        self, points: np.ndarray, t0: float, times: list[float], time_limit: float = math.inf
    ) -> list[np.ndarray]:
        """The points (N, d), at ``t0``, at each of ``times`` (≥ t0, in the span): exactly, on the
        straight lines of each horizon's interpolation, from the preimage at t0 on."""
        lo, hi = self.span
        if not lo <= t0 <= hi or any(not t0 <= t <= hi for t in times):
            raise DomainError(f"output times must lie in [t0, {hi}] and t0 in [{lo}, {hi}]")
        deadline = time.perf_counter() + time_limit
        order = np.argsort(times, kind="stable")
        out: list[np.ndarray | None] = [None] * len(times)
        j = self.horizon_of(t0)
        z = preimage(self.horizons[j].map, np.asarray(points, float), self._fraction(j, t0), self.scale)
        moved = self.horizons[j].map.evaluate(z)
        for index in order:
            t = times[index]
            while t > self.horizons[j].end:
                z = moved
                j += 1
                if time.perf_counter() > deadline:
                    raise SolverFailure(f"the simulation took longer than the time limit ({time_limit:g} s)")
                moved = self.horizons[j].map.evaluate(z)
            s = self._fraction(j, t)
            out[index] = (1 - s) * z + s * moved
        return [p for p in out if p is not None]
