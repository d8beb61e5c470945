"""One status vocabulary for every solver in ``ocp``, and one report type.

Each solver keeps its own words (IPOPT's ``Solve_Succeeded``, OSQP's ``solved inaccurate``) in
``detail``; ``outcome`` says the same in the shared vocabulary, so that callers branch on one
enumeration whatever solved the problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Outcome(StrEnum):
    """How a solve ended."""

    converged = "converged"  # its stopping test was met
    max_iterations = "max_iterations"  # stopped at its iteration bound, the test not met
    time_limit = "time_limit"  # stopped at its time limit, the test not met
    stalled = "stalled"  # could make no more progress (a line search failed, inaccurate)
    failed = "failed"  # no usable answer (infeasible, numerical failure)


#: the solvers' own words, as they map to the shared vocabulary (anything else: failed)
_WORDS = {
    # ours (proximal, static, dual Newton)
    "converged": Outcome.converged,
    "max_iterations": Outcome.max_iterations,
    "time_limit": Outcome.time_limit,
    "stalled": Outcome.stalled,
    "Dual_Newton_Converged": Outcome.converged,
    "Dual_Newton_Stalled": Outcome.stalled,
    # IPOPT (CasADi's return_status)
    "Solve_Succeeded": Outcome.converged,
    "Solved_To_Acceptable_Level": Outcome.stalled,
    "Maximum_Iterations_Exceeded": Outcome.max_iterations,
    "Maximum_WallTime_Exceeded": Outcome.time_limit,
    "Maximum_CpuTime_Exceeded": Outcome.time_limit,
    "User_Requested_Stop": Outcome.time_limit,  # our iteration callback stops at the deadline
    "Restoration_Failed": Outcome.stalled,
    "Search_Direction_Becomes_Too_Small": Outcome.stalled,
    # OSQP
    "solved": Outcome.converged,
    "solved inaccurate": Outcome.stalled,
    "maximum iterations reached": Outcome.max_iterations,
    "run time limit reached": Outcome.time_limit,
}


def outcome_of(status: str) -> Outcome:
    """The shared word for a solver's own status."""
    return _WORDS.get(status, Outcome.failed)


@dataclass(frozen=True)
class SolverReport:
    """What any solver says of a solve: which solver, its outcome in the shared vocabulary, its own
    words, iterations, seconds (the solve; a symbolic build apart)."""

    solver: str
    outcome: Outcome
    detail: str
    iterations: int
    seconds: float
    build_seconds: float = 0.0

    @property
    def converged(self) -> bool:
        return self.outcome is Outcome.converged

    @classmethod
    def of(cls, solver: str, status: str, iterations: int, seconds: float, build_seconds: float = 0.0) -> SolverReport:
        return cls(solver, outcome_of(status), status, int(iterations), float(seconds), float(build_seconds))
