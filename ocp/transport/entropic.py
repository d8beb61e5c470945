r"""Entropic optimal transport between weighted samples in any dimension, and the entropic map.

For :math:`\mu=\sum_i a_i\delta_{x_i}`, :math:`\nu=\sum_j b_j\delta_{y_j}` and the cost
:math:`c(x, y)=\tfrac12|x-y|^2`, Sinkhorn's potentials (f, g) solve

.. math:: f_i = -\varepsilon\log\sum_j b_j e^{(g_j-c(x_i,y_j))/\varepsilon},\qquad
          g_j = -\varepsilon\log\sum_i a_i e^{(f_i-c(x_i,y_j))/\varepsilon},

and the **entropic map** (Pooladian & Niles-Weed, "Entropic estimation of optimal transport maps",
arXiv:2109.12004, 2021) is the barycentric projection of the entropic plan, extended to every x:

.. math:: T_\varepsilon(x)=\frac{\sum_j b_j\,y_j\,e^{(g_j-\frac12|x-y_j|^2)/\varepsilon}}
                               {\sum_j b_j\,e^{(g_j-\frac12|x-y_j|^2)/\varepsilon}}
                          =\nabla\psi_\varepsilon(x),\quad
          \psi_\varepsilon(x)=\varepsilon\log\sum_j b_j e^{(\langle x,y_j\rangle-\frac12|y_j|^2+g_j)/\varepsilon},

so T_ε is the gradient of a convex function (a Brenier-type map, monotone, defined everywhere),
with Jacobian :math:`\nabla T_\varepsilon(x)=\mathrm{Cov}_{p(x)}[y]/\varepsilon` ⪰ 0 where p(x) is the
softmax weight of the y_j above.

**Computation without an n × m matrix.** With :math:`\tilde f_i=f_i-\tfrac12|x_i|^2` and
:math:`\tilde g_j=g_j-\tfrac12|y_j|^2` each half-step is a log-sum-exp of
:math:`\langle x_i,y_j\rangle/\varepsilon` plus a vector: the inner products come from BLAS one block
of rows at a time, and a compiled row-parallel log-sum-exp reduces each block, so memory is
O((n + m)·(d + block)). The regularisation is lowered geometrically from the cost's scale to ε, each
stage warm-starting the next (ε-scaling; Schmitzer, SIAM J. Sci. Comput. 41(3), 2019). The row
marginal error after a g-update is read off the next f-update for free:
:math:`\sum_i a_i|e^{(f_i^{old}-f_i^{new})/\varepsilon}-1|` (ℓ¹; the columns are exact).

**ε from the data** (:func:`choose_epsilon`): see there.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ocp.core.report import SolverReport
from ocp.errors import DomainError
from ocp.transport.discrete import Empirical

#: rows of a block of inner products (block × m doubles at a time: 512 × 10 000 ≈ 41 MB)
BLOCK_ROWS = 512
#: the default ℓ¹ marginal error at which Sinkhorn stops
TOLERANCE = 1e-4
#: ε-scaling: each stage divides the regularisation by this until it reaches ε
SCALING = 4.0
#: the marginal error at which an intermediate stage of ε-scaling hands over to the next
STAGE_TOLERANCE = 1e-2


def _lse(x: np.ndarray, y: np.ndarray, h: np.ndarray, epsilon: float, block: int = BLOCK_ROWS) -> np.ndarray:
    """``log Σ_j exp(⟨x_i, y_j⟩/ε + h_j)`` for every row x_i, a block of rows at a time."""
    from ocp.transport.entropic_kernels import lse_rows  # compiled at its import: not at the service's

    out = np.empty(len(x))
    z = np.empty((min(block, len(x)), len(y)))
    for start in range(0, len(x), block):
        stop = min(start + block, len(x))
        zb = z[: stop - start]
        np.dot(x[start:stop], y.T, out=zb)
        lse_rows(zb, h, 1.0 / epsilon, out[start:stop])
    return out


def _barycentre(
    x: np.ndarray, y: np.ndarray, h: np.ndarray, epsilon: float, block: int = BLOCK_ROWS, second: bool = False
):
    """Σ_j p_ij y_j with p_i = softmax_j(⟨x_i, y_j⟩/ε + h_j), and with ``second`` also
    Σ_j p_ij y_j y_jᵀ (n, d, d), a block of rows at a time."""
    from ocp.transport.entropic_kernels import softmax_rows

    n, d = x.shape
    mean = np.empty((n, d))
    moment = np.empty((n, d, d)) if second else None
    z = np.empty((min(block, n), len(y)))
    for start in range(0, n, block):
        stop = min(start + block, n)
        zb = z[: stop - start]
        np.dot(x[start:stop], y.T, out=zb)
        softmax_rows(zb, h, 1.0 / epsilon)
        np.dot(zb, y, out=mean[start:stop])
        if moment is not None:
            moment[start:stop] = np.einsum("ij,jk,jl->ikl", zb, y, y, optimize=True)
    return mean, moment


@dataclass(frozen=True)
class EntropicMap:
    r"""T_ε(x) = Σ_j b_j y_j e_j(x) / Σ_j b_j e_j(x), e_j(x) = exp((g_j − ½|x − y_j|²)/ε): the
    module's formula with ``points`` y (m, d), ``weights`` b (m, summing to 1), ``potential`` g (m)
    and ``epsilon`` ε.

    With a ``centre`` C (the entropic map of the source onto itself at the same ε) the map is the
    debiased one, T(x) − C(x) + x (Pooladian, Cuturi & Niles-Weed, "Debiaser beware: pitfalls of
    centering regularized transport maps", ICML 2022): C − I is the shrinkage towards the mean that
    the regularisation alone causes, and taking it away keeps the push-forward's spread. It is still
    a gradient, of ψ_T − ψ_C + ½|x|², but no longer of a convex function in general."""

    points: np.ndarray
    weights: np.ndarray
    potential: np.ndarray
    epsilon: float
    centre: EntropicMap | None = None

    @property
    def dim(self) -> int:
        return int(self.points.shape[1])

    def _h(self) -> np.ndarray:
        y = self.points
        with np.errstate(divide="ignore"):
            return np.log(self.weights) + (self.potential - 0.5 * np.einsum("ij,ij->i", y, y)) / self.epsilon

    def _rows(self, x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(x, dtype=float).reshape(-1, self.dim)

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """The map at the rows of ``x`` (n, d) → (n, d)."""
        x = self._rows(x)
        value = _barycentre(x, np.ascontiguousarray(self.points), self._h(), self.epsilon)[0]
        return value if self.centre is None else value - self.centre.evaluate(x) + x

    def evaluate_with_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The map and its Jacobian at the rows of ``x``: ∇T_ε = Cov_p[y]/ε (symmetric PSD), and
        with a centre ∇T_ε − ∇C + I (symmetric)."""
        x = self._rows(x)
        mean, moment = _barycentre(x, np.ascontiguousarray(self.points), self._h(), self.epsilon, second=True)
        assert moment is not None
        jacobian = (moment - mean[:, :, None] * mean[:, None, :]) / self.epsilon
        if self.centre is None:
            return mean, jacobian
        c, jc = self.centre.evaluate_with_jacobian(x)
        return mean - c + x, jacobian - jc + np.eye(self.dim)

    def potential_at(self, x: np.ndarray) -> np.ndarray:
        """The map's potential at the rows of ``x``: ψ_ε(x) = ε log Σ_j b_j exp((⟨x, y_j⟩ − ½|y_j|² +
        g_j)/ε), convex, with ∇ψ_ε = T_ε; with a centre ψ_T − ψ_C + ½|x|²."""
        x = self._rows(x)
        value = self.epsilon * _lse(x, np.ascontiguousarray(self.points), self._h(), self.epsilon)
        if self.centre is None:
            return value
        return value - self.centre.potential_at(x) + 0.5 * np.einsum("ij,ij->i", x, x)


@dataclass(frozen=True)
class EntropicSolve:
    """Sinkhorn's answer: the potentials f (n) and g (m) at ``epsilon``, the map they define, the
    ℓ¹ marginal error of the rows (the columns are exact), and how the solve ended."""

    source: Empirical
    target: Empirical
    epsilon: float
    f: np.ndarray
    g: np.ndarray
    marginal_error: float
    report: SolverReport
    stages: int = 1

    @property
    def converged(self) -> bool:
        return self.report.converged

    @property
    def map(self) -> EntropicMap:
        return EntropicMap(self.target.points, self.target.weights, self.g, self.epsilon)


def median_cost(x: np.ndarray, y: np.ndarray, pairs: int = 4096, seed: int = 0) -> float:
    """The median of ½|x_i − y_j|² over ``pairs`` random pairs (the cost's scale)."""
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, len(x), pairs), rng.integers(0, len(y), pairs)
    return float(np.median(0.5 * np.sum((x[i] - y[j]) ** 2, axis=1)))


def sinkhorn(
    source: Empirical,
    target: Empirical,
    epsilon: float,
    tolerance: float = TOLERANCE,
    max_iterations: int = 10_000,
    deadline: float | None = None,
    progress: Callable[[dict], None] | None = None,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> EntropicSolve:
    """Sinkhorn's potentials between the weighted samples at ``epsilon``, log-domain and blocked, with
    ε-scaling from the cost's scale (from ``start``'s potentials at ε itself, when given).

    Stops when the rows' ℓ¹ marginal error is below ``tolerance``; at ``max_iterations`` or the
    ``deadline`` (``time.perf_counter()``) it returns the last potentials with the outcome saying
    which. ``progress(dict)`` is called after every iteration with ``iteration``, ``residual`` (the marginal
    error, from the second on), ``bound``, ``epsilon`` and ``stage``; it may raise to cancel."""
    if not (math.isfinite(epsilon) and epsilon > 0):
        raise DomainError(f"epsilon must be a positive finite number, got {epsilon}", ("epsilon",))
    t0 = time.perf_counter()
    x, y = np.ascontiguousarray(source.points, float), np.ascontiguousarray(target.points, float)
    a, b = source.weights, target.weights
    sx, sy = 0.5 * np.einsum("ij,ij->i", x, x), 0.5 * np.einsum("ij,ij->i", y, y)
    log_a, log_b = np.log(a), np.log(b)
    if start is not None:
        f, g = np.array(start[0], float), np.array(start[1], float)
        reg = epsilon
    else:
        f, g = np.zeros(len(x)), np.zeros(len(y))
        reg = max(epsilon, median_cost(x, y))
    iterations, stages, err, status = 0, 1, math.inf, "max_iterations"
    while True:
        last = reg <= epsilon * (1 + 1e-12)
        goal = tolerance if last else max(tolerance, STAGE_TOLERANCE)
        relax = _Overrelaxation()
        while iterations < max_iterations:
            # f_i = sx_i − reg·LSE_j(log b_j + (g_j − sy_j + ⟨x_i, y_j⟩)/reg), then g likewise
            f_fit = sx - reg * _lse(x, y, log_b + (g - sy) / reg, reg)
            err_rows = float(a @ np.abs(np.expm1((f - f_fit) / reg))) if iterations else math.inf
            f = f + relax.omega * (f_fit - f)
            g_fit = sy - reg * _lse(y, x, log_a + (f - sx) / reg, reg)
            err_cols = float(b @ np.abs(np.expm1((g - g_fit) / reg))) if relax.omega != 1.0 else 0.0
            g = g + relax.omega * (g_fit - g)
            err = max(err_rows, err_cols)
            iterations += 1
            relax.update(err_rows)
            if progress is not None:
                # the jobs' progress vocabulary: the residual is the marginal error (none before the
                # second iteration), the bound the iteration limit
                step = {"iteration": iterations, "bound": max_iterations, "epsilon": reg, "stage": stages}
                progress(step if iterations == 1 else {**step, "residual": err})
            if not math.isfinite(err) and iterations > 1:
                raise DomainError("Sinkhorn lost all precision (non-finite potentials); rescale the points")
            if err < goal:
                break
            if deadline is not None and time.perf_counter() > deadline:
                status = "time_limit"
                break
        if status == "time_limit" or iterations >= max_iterations or last:
            break
        reg = max(reg / SCALING, epsilon)
        stages += 1
    if last and err < tolerance:
        status = "converged"
    report = SolverReport.of("sinkhorn", status, iterations, time.perf_counter() - t0)
    return EntropicSolve(source, target, epsilon, f, g, err, report, stages)


class _Overrelaxation:
    """The factor ω of over-relaxed Sinkhorn, f ← f + ω (f_fit − f) (Thibault, Chizat, Dossal &
    Papadakis, "Overrelaxed Sinkhorn–Knopp algorithm", Algorithms 14(5), 2021): ``PLAIN`` plain
    steps first, then ω = 2/(1 + √(1 − r)), the optimum for a linear iteration of contraction rate
    r, with r measured on the plain steps' marginal errors (Lehmann, von Renesse, Sambale &
    Uschmajew, Optim. Lett. 2022). At small ε plain Sinkhorn contracts slowly (r → 1) and this cuts
    the iterations several-fold. Every ``WINDOW`` steps the error must have fallen; where it has not,
    ω is pulled halfway back towards 1 (the safeguard: ω = 1 is plain Sinkhorn, which converges)."""

    PLAIN = 12
    WINDOW = 25
    MAX = 1.9

    def __init__(self) -> None:
        self.omega = 1.0
        self.errors: list[float] = []
        self.checked = math.inf

    def update(self, err: float) -> None:
        e = self.errors
        e.append(err)
        k = len(e)
        if k == self.PLAIN and all(math.isfinite(v) and v > 0 for v in e[-6:]):
            rate = (e[-1] / e[-6]) ** (1 / 5)
            if 0 < rate < 1:
                self.omega = min(self.MAX, 2 / (1 + math.sqrt(1 - rate)))
            self.checked = err
        elif k > self.PLAIN and (k - self.PLAIN) % self.WINDOW == 0:
            if not err < self.checked:
                self.omega = 1.0 + 0.5 * (self.omega - 1.0)
            elif err > 0:
                # the relaxed rate ρ = 1 − ω + ωλ of the slowest mode (ω below its optimum) gives
                # the plain rate λ, and so a better ω
                rho = (err / self.checked) ** (1 / self.WINDOW)
                plain = (rho + self.omega - 1.0) / self.omega
                if 0 < plain < 1:
                    self.omega = max(self.omega, min(self.MAX, 2 / (1 + math.sqrt(1 - plain))))
            self.checked = err


# -- ε from the data ---------------------------------------------------------------------------

#: the ladder of ε tried by :func:`choose_epsilon`: fractions of the median of ½|x − y|², from the
#: largest down, each rung half the one before
LADDER = tuple(2.0**-k for k in range(0, 12))
#: held-out points per side for the score (its exact LP stays well under a second)
HELD_OUT = 500
#: at most this many points per side take part in the choice (the rest is not needed to rank ε)
SELECTION_POINTS = 2000
#: the marginal error of the fits that rank ε (the map moves by far less than the score's noise)
SELECTION_TOLERANCE = 1e-3
#: the ladder stops once this many rungs in a row score worse than the best so far
PATIENCE = 2


@dataclass(frozen=True)
class EpsilonChoice:
    """ε chosen by :func:`choose_epsilon`: the rule, each rung's ε and score, the cost's scale."""

    epsilon: float
    rule: str
    ladder: list[float]
    scores: list[float]
    scale: float
    fit_points: int
    held_out_points: int


def _subset(m: Empirical, index: np.ndarray) -> Empirical:
    return Empirical(m.points[index], m.weights[index] / m.weights[index].sum())


RULE = (
    "hold-out: {h} source and {h2} target points are held out, the map is fitted on {f} and {f2} others for each "
    "ε of a ladder (fractions 2⁰, 2⁻¹, … of the median of ½|x − y|², from the largest down, each fit "
    "warm-starting the next), scored by the exact W₂² between the held-out source points pushed by the map and "
    "the held-out target points; the best-scoring ε is used on all the points"
)


def choose_epsilon(
    source: Empirical,
    target: Empirical,
    deadline: float | None = None,
    progress: Callable[[dict], None] | None = None,
    seed: int = 0,
    debias: bool = False,
) -> EpsilonChoice:
    """ε by hold-out: fit on part of the points, push the held-out source points by the fitted map,
    and score their exact W₂² to the held-out target points (:data:`RULE`); needs no ground truth.

    A small ε overfits (the map lands on the fitted target points, and the held-out points are
    pushed onto a noisy copy of the target), a large one shrinks the map towards the mean: the
    score is lowest between the two, where the map's L2 error is too (checked in ``bench/`` against
    known Brenier maps). The choice uses at most :data:`SELECTION_POINTS` points per side, a random
    subset (seeded: the same request gives the same ε); the optimal ε of n points falls slowly with
    n, so on more points the choice errs towards a smoother map. With ``debias`` the rungs' maps are
    the debiased ones (each rung one more solve, of the fitted source onto itself)."""
    from ocp.transport.discrete import exact_squared_distance

    rng = np.random.default_rng(seed)
    parts = []
    for m in (source, target):
        order = rng.permutation(len(m.points))[:SELECTION_POINTS]
        held = max(1, min(HELD_OUT, len(order) // 4))
        parts.append((_subset(m, order[held:]), _subset(m, order[:held])))
    (fit_x, held_x), (fit_y, held_y) = parts
    if min(len(fit_x.points), len(fit_y.points), len(held_x.points)) < 4:
        raise DomainError(
            "epsilon auto needs at least 16 points on each side (a quarter is held out to score the choice); "
            "give epsilon as a number",
            ("epsilon",),
        )
    scale = median_cost(source.points, target.points)
    if not scale > 0:
        raise DomainError("the source and target points coincide: no cost scale to choose epsilon from", ("epsilon",))
    ladder, scores = [], []
    start = centre_start = centre = None
    for k, fraction in enumerate(LADDER):
        epsilon = fraction * scale
        fit = sinkhorn(fit_x, fit_y, epsilon, tolerance=SELECTION_TOLERANCE, deadline=deadline, start=start)
        if debias:
            centre = sinkhorn(
                fit_x, fit_x, epsilon, tolerance=SELECTION_TOLERANCE, deadline=deadline, start=centre_start
            )
            centre_start = (centre.f, centre.g)
        pushed = Empirical(_map_of(fit, centre).evaluate(held_x.points), held_x.weights)
        score = exact_squared_distance(pushed, held_y)
        ladder.append(epsilon)
        scores.append(score)
        if progress is not None:
            progress({"phase": "choosing epsilon", "rung": k + 1, "epsilon": epsilon, "score": score})
        start = (fit.f, fit.g)
        best = int(np.argmin(scores))
        if len(scores) - 1 - best >= PATIENCE or not fit.converged:
            break
        if deadline is not None and time.perf_counter() > deadline:
            break
    best = int(np.argmin(scores))
    rule = RULE.format(h=len(held_x.points), h2=len(held_y.points), f=len(fit_x.points), f2=len(fit_y.points))
    if debias:
        rule += " (the debiased maps)"
    return EpsilonChoice(ladder[best], rule, ladder, scores, scale, len(fit_x.points), len(held_x.points))


@dataclass(frozen=True)
class EntropicResult:
    """The entropic map between two weighted samples: Sinkhorn's solve at the ε used, the source's
    solve onto itself when the map is debiased (``centre``), and how ε was chosen when it was
    (``choice``); ``squared_distance`` is the map's cost Σ_i a_i |T(x_i) − x_i|². Without a centre it
    is at most the entropic plan's Σ_ij P_ij |x_i − y_j|² (Jensen: T_ε averages the plan's targets),
    which is at least W₂² of the samples; it tends to W₂² as ε → 0."""

    solve: EntropicSolve
    squared_distance: float
    choice: EpsilonChoice | None = None
    centre: EntropicSolve | None = None

    @property
    def map(self) -> EntropicMap:
        return _map_of(self.solve, self.centre)


def _map_of(solve: EntropicSolve, centre: EntropicSolve | None) -> EntropicMap:
    plain = solve.map
    if centre is None:
        return plain
    return EntropicMap(plain.points, plain.weights, plain.potential, plain.epsilon, centre.map)


def map_cost(m: EntropicMap, source: Empirical) -> float:
    """Σ_i a_i |T(x_i) − x_i|²: what the map moves the source by, in W₂²'s units."""
    moved = m.evaluate(source.points) - source.points
    return float(source.weights @ np.einsum("ij,ij->i", moved, moved))


def entropic_map(
    source: Empirical,
    target: Empirical,
    epsilon: float | None,
    tolerance: float = TOLERANCE,
    max_iterations: int = 10_000,
    time_limit: float | None = None,
    progress: Callable[[dict], None] | None = None,
    debias: bool = False,
) -> EntropicResult:
    """The entropic map from ``source`` to ``target`` at ``epsilon`` (in the units of ½|x − y|²), or
    at the ε :func:`choose_epsilon` picks when ``epsilon`` is None; with ``debias`` the debiased map
    (:class:`EntropicMap`'s centre: one more Sinkhorn solve, of the source onto itself). A solve
    stopped by ``max_iterations`` or ``time_limit`` (seconds, the choice included) returns its last
    potentials, its report saying so."""
    if source.dim != target.dim:
        raise DomainError(f"source is {source.dim}-dimensional but target is {target.dim}-dimensional", ("target",))
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    choice = None
    if epsilon is None:
        choice = choose_epsilon(source, target, deadline=deadline, progress=progress, debias=debias)
        epsilon = choice.epsilon

    def solve_to(target_points: Empirical) -> EntropicSolve:
        return sinkhorn(
            source,
            target_points,
            epsilon,
            tolerance=tolerance,
            max_iterations=max_iterations,
            deadline=deadline,
            progress=progress,
        )

    solve = solve_to(target)
    centre = solve_to(source) if debias else None
    return EntropicResult(solve, map_cost(_map_of(solve, centre), source), choice, centre)
