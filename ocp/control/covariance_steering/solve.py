"""Orchestration: the passes that solve the covariance part by either method, certified by the
dual, and both parts together."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ocp.control.covariance_steering.chance import MARGIN_TOLERANCE, check_fixed_steps, margins, solve_chance
from ocp.control.covariance_steering.dual import dual_ascent, dual_pass, duality_gap
from ocp.control.covariance_steering.mean import MeanSolution, solve_mean
from ocp.control.covariance_steering.passes import Pass
from ocp.control.covariance_steering.problem import (
    CERTIFICATE_TOLERANCE,
    TERMINAL_TOLERANCE,
    CovarianceSteeringProblem,
    covariance_cost,
    propagate_covariances,
    terminal_violation,
)
from ocp.control.covariance_steering.transcription import solve_nlp
from ocp.core.ipopt_watch import TIME_LIMIT_STATUS
from ocp.core.report import SolverReport
from ocp.errors import DomainError


@dataclass(frozen=True)
class CovarianceSolution:
    """The covariance part: the gains, the covariances they propagate, the cost, and how the solve
    ended (IPOPT or the dual), with the duality gap that certifies it."""

    gains: np.ndarray  # (N, m, n)
    covariances: np.ndarray  # (N+1, n, n), propagated exactly with the gains
    cost: float
    status: str
    success: bool
    iterations: int
    seconds: float
    build_seconds: float
    cached: bool
    passes: int = 1  # a bounded terminal may take an exact pass and a slack pass
    duality_gap: float | None = None  # (cost − dual bound)/cost at IPOPT's multiplier; None: not dual feasible
    certified: bool = False  # the gap certifies a global optimum
    solver: str = "ipopt"

    @property
    def report(self) -> SolverReport:
        """The solve in the shared vocabulary (:mod:`ocp.core.report`): the pass the answer came from."""
        return SolverReport.of(self.solver, self.status, self.iterations, self.seconds, self.build_seconds)


Method = Literal["auto", "ipopt", "dual"]


def solve_covariance(
    problem: CovarianceSteeringProblem, time_limit: float = 60.0, method: Method = "auto"
) -> CovarianceSolution:
    """The covariance part, by ``method``:

    ``auto`` (the default)
        ``dual``, and ``ipopt`` only if the dual's answer is not certified (the better certified
        answer of the two is returned). The dual needs no symbolic build, so a cold request of
        n = 16, N = 128 answers in about a second where IPOPT's build alone took minutes.

    ``ipopt``
        IPOPT on the Cholesky-factor NLP, its answer certified by the dual; an uncertified
        KKT point is replaced by Newton ascent on the dual, polished by IPOPT.
    ``dual``
        Newton ascent on the concave dual of the convex relaxation (:func:`~.dual.dual_ascent`),
        which is global by convexity and needs no symbolic build: about 10× faster than
        IPOPT at n = 8, N = 80 and 40× at n = 16, N = 128 (``bench/covariance_steering.py``).

    A bounded terminal is first tried as exact: if the multiplier Λ of Σ_N = Σ_f is PSD, that
    point satisfies the KKT conditions of Σ_N ⪯ Σ_f too (the problem is convex in (Σ, KΣ)), so
    it is the optimum — the common case, where the bound is active in every direction. Only
    otherwise is the slack form Σ_f − Σ_N = S Sᵀ solved, which is degenerate where the bound
    is active (S loses rank) and takes many more iterations.
    """
    if method == "auto":
        first = solve_covariance(problem, time_limit, "dual")
        if first.certified:
            return first
        second = solve_covariance(problem, max(time_limit - first.seconds, 1.0), "ipopt")
        chosen = second if second.certified or not first.success else first
        return replace(
            chosen,
            iterations=first.iterations + second.iterations,
            seconds=first.seconds + second.seconds,
            passes=first.passes + second.passes,
        )
    exact_feasible = problem.last_step_slack() > 0
    passes: list[Pass] = []

    def remaining() -> float:
        """The time limit bounds the solves together (builds apart)."""
        return time_limit - sum(p.seconds for p in passes)

    def run(pass_: Pass) -> Pass:
        passes.append(pass_)
        return pass_

    def exact_multiplier_is_psd(p: Pass) -> bool:
        scale = max(1.0, float(np.abs(p.multiplier).max()))
        return p.success and np.linalg.eigvalsh(p.multiplier).min() >= -1e-7 * scale

    if method == "dual" and problem.terminal == "bounded":
        # as for IPOPT below: the exact terminal first, whose point is the bounded optimum when its
        # multiplier is PSD (n = 16, N = 128: 0.6 s against 24 s for the barrier from the start)
        accept = False
        if exact_feasible:
            best = run(dual_pass(problem))
            accept = exact_multiplier_is_psd(best)
        if not accept:
            best = run(dual_pass(problem, "bounded", best.multiplier if passes else None))
            accept = best.success
    elif problem.terminal == "exact" or exact_feasible:
        best = run(dual_pass(problem) if method == "dual" else solve_nlp(problem, "exact", remaining()))
        accept = problem.terminal == "exact" or exact_multiplier_is_psd(best)
    else:
        accept = False
    if not accept:
        best = run(solve_nlp(problem, "bounded", remaining()))
    covs = propagate_covariances(problem, best.gains)
    cost = covariance_cost(problem, best.gains, covs)
    gap = duality_gap(problem, cost, best.multiplier)
    if (gap is None or gap > CERTIFICATE_TOLERANCE) and problem.terminal == "exact" and method == "ipopt":
        # a KKT point of the nonconvex NLP that the dual does not certify: climb the concave
        # dual to its maximum and let IPOPT polish from the gains it gives
        t0 = time.perf_counter()
        start = dual_ascent(problem)[1]
        dual_seconds = time.perf_counter() - t0
        polished = solve_nlp(problem, "exact", remaining(), start)
        run(replace(polished, seconds=polished.seconds + dual_seconds))
        cost2 = covariance_cost(problem, polished.gains)
        gap2 = duality_gap(problem, cost2, polished.multiplier)
        if polished.success and cost2 < cost:
            best, cost, gap = polished, cost2, gap2
            covs = propagate_covariances(problem, best.gains)
    # a point that misses the terminal constraint (IPOPT stopped early, say) is not certified
    # whatever its gap: its cost may lie below the optimum
    feasible = terminal_violation(problem, covs[-1]) <= TERMINAL_TOLERANCE
    certified = feasible and gap is not None and gap <= CERTIFICATE_TOLERANCE
    return CovarianceSolution(
        gains=best.gains,
        covariances=covs,
        cost=cost,
        status=best.status,
        success=best.success,
        iterations=sum(p.iterations for p in passes),
        seconds=sum(p.seconds for p in passes),
        build_seconds=sum(p.build_seconds for p in passes if not p.cached),
        cached=all(p.cached for p in passes),
        passes=len(passes),
        duality_gap=gap,
        certified=certified,
        solver="dual_newton" if best.status.startswith("Dual_Newton") else "ipopt",
    )


@dataclass(frozen=True)
class CovarianceSteeringResult:
    """The whole steering answer: the policy u_k = K_k (x_k − μ_k) + v_k, the means and covariances
    it gives, the costs of both parts and their solves."""

    gains: np.ndarray  # (N, m, n)
    feedforward: np.ndarray  # (N, m)
    means: np.ndarray  # (N+1, n)
    covariances: np.ndarray  # (N+1, n, n)
    cost: float
    mean_cost: float
    covariance_cost: float
    status: str
    converged: bool
    covariance: CovarianceSolution
    mean: MeanSolution
    #: per chance constraint, b − aᵀm_k − Φ⁻¹(1 − ε)√(aᵀS_k a) at each of its steps
    chance_margins: list[np.ndarray] | None = None


def steer(
    problem: CovarianceSteeringProblem, time_limit: float = 60.0, method: Method = "auto"
) -> CovarianceSteeringResult:
    """Solve both parts; ``converged`` when both succeeded and the covariance is certified.
    With chance constraints, that answer is where :func:`_steer_chance` starts."""
    problem.validate()
    t0 = time.perf_counter()
    mean = solve_mean(problem)
    cov = solve_covariance(problem, time_limit, method)
    converged = cov.success and cov.certified and mean.status == "solved"
    if converged:
        status = "solved"
    elif cov.success and not cov.certified:
        status = "local_optimum: IPOPT converged but the duality gap does not certify a global optimum"
    else:
        status = f"covariance: {cov.status}; mean: {mean.status}"
    result = CovarianceSteeringResult(
        gains=cov.gains,
        feedforward=mean.feedforward,
        means=mean.means,
        covariances=cov.covariances,
        cost=mean.cost + cov.cost,
        mean_cost=mean.cost,
        covariance_cost=cov.cost,
        status=status,
        converged=converged,
        covariance=cov,
        mean=mean,
    )
    if problem.chance_constraints:
        return _steer_chance(problem, max(time_limit - (time.perf_counter() - t0), 1.0), result)
    return result


def _steer_chance(
    problem: CovarianceSteeringProblem, time_limit: float, unconstrained: CovarianceSteeringResult
) -> CovarianceSteeringResult:
    """Chance constraints: the unconstrained optimum (``unconstrained``) is the answer if it
    meets them — certified as before — else the start of IPOPT on the joint NLP
    (:mod:`.chance`), whose local optimum is bounded below by the unconstrained one: the
    reported gap is (cost − that bound)/cost. A constraint IPOPT's answer misses, unless the
    time limit stopped it, is a :class:`DomainError` naming it and by how much."""
    check_fixed_steps(problem)
    constraints, mean, free = problem.chance_constraints, unconstrained.mean, unconstrained.covariance
    free_margins = margins(constraints, mean.means, free.covariances, mean.feedforward, free.gains)
    if all(mg.min() >= -MARGIN_TOLERANCE * max(1.0, abs(c.b)) for mg, c in zip(free_margins, constraints, strict=True)):
        return replace(unconstrained, chance_margins=free_margins)
    sol = solve_chance(problem, time_limit, free.gains, mean.feedforward)
    means = [problem.initial_mean]
    for s, v in zip(problem.systems, sol.feedforward, strict=True):
        means.append(s.A @ means[-1] + s.B @ v)
    means_ = np.stack(means)
    covs = propagate_covariances(problem, sol.gains)
    cov_cost = covariance_cost(problem, sol.gains, covs)
    mean_cost = float(np.einsum("ki,ij,kj->", sol.feedforward, problem.R, sol.feedforward))
    if problem.state_weight is not None:
        mean_cost += float(np.einsum("ki,ij,kj->", means_[:-1], problem.state_weight, means_[:-1]))
    found = margins(constraints, means_, covs, sol.feedforward, sol.gains)
    worst = min(
        ((float(mg.min() / max(1.0, abs(c.b))), i, c.steps[int(mg.argmin())], float(mg.min())))
        for i, (mg, c) in enumerate(zip(found, constraints, strict=True))
    )
    met = worst[0] >= -MARGIN_TOLERANCE
    scale = max(1.0, float(np.abs(problem.target_mean).max()))
    feasible = (
        met
        and terminal_violation(problem, covs[-1]) <= TERMINAL_TOLERANCE
        and float(np.abs(means_[-1] - problem.target_mean).max()) <= 1e-7 * scale
    )
    if not met and sol.status != TIME_LIMIT_STATUS:
        _, i, k, miss = worst
        raise DomainError(
            f"no policy found that meets chance_constraints[{i}] at step {k}: IPOPT ends with "
            f"{sol.status} and its closest point misses it by {-miss:.6g} (a risk below what the "
            "noise allows, or constraints that exclude each other?)",
            loc=("chance_constraints", i),
        )
    cost = mean_cost + cov_cost
    bound = mean.cost + free.cost if free.certified and mean.status == "solved" else None
    gap = None if bound is None else max(cost - bound, 0.0) / max(abs(cost), 1e-300)
    certified = feasible and gap is not None and gap <= CERTIFICATE_TOLERANCE
    converged = sol.success and feasible
    if certified:
        status = "solved"
    elif converged:
        status = (
            "local_optimum: IPOPT converged with the chance constraints; the unconstrained optimum "
            f"bounds the cost within {gap:.3g} (relative)"
            if gap is not None
            else "local_optimum: IPOPT converged with the chance constraints"
        )
    else:
        status = f"chance-constrained: {sol.status}" + ("" if met else f"; a constraint missed by {-worst[3]:.3g}")
    covariance = CovarianceSolution(
        gains=sol.gains,
        covariances=covs,
        cost=cov_cost,
        status=sol.status,
        success=sol.success,
        iterations=free.iterations + sol.iterations,
        seconds=free.seconds + sol.seconds,
        build_seconds=free.build_seconds + (0.0 if sol.cached else sol.build_seconds),
        cached=free.cached and sol.cached,
        passes=free.passes + 1,
        duality_gap=gap,
        certified=certified,
        solver="ipopt",
    )
    return CovarianceSteeringResult(
        gains=sol.gains,
        feedforward=sol.feedforward,
        means=means_,
        covariances=covs,
        cost=cost,
        mean_cost=mean_cost,
        covariance_cost=cov_cost,
        status=status,
        converged=converged,
        covariance=covariance,
        mean=mean,
        chance_margins=found,
    )
