"""One status vocabulary across the solvers (ocp.core.report): each result's report agrees with it."""

from __future__ import annotations

import numpy as np
import pytest

from ocp.control.covariance_steering import CovarianceSteeringProblem, StochasticSystem, solve_covariance, solve_mean
from ocp.core.report import Outcome, outcome_of
from ocp.geodesic import BenamouBrenierProblem, IpoptSolver, ProximalSolver
from ocp.static import StaticSolver, StaticTransportProblem
from tests.cases import geodesic_case


def test_the_solvers_own_words_map_to_the_shared_ones():
    assert outcome_of("Solve_Succeeded") is Outcome.converged
    assert outcome_of("Maximum_Iterations_Exceeded") is Outcome.max_iterations
    assert outcome_of("solved inaccurate") is Outcome.stalled
    assert outcome_of("time_limit") is Outcome.time_limit
    assert outcome_of("Infeasible_Problem_Detected") is Outcome.failed  # anything unknown


@pytest.mark.parametrize(
    "solver",
    [
        ProximalSolver(),
        ProximalSolver(max_iterations=20),
        IpoptSolver(),
        StaticSolver(),
        StaticSolver(max_iterations=1),
    ],
    ids=["proximal", "proximal-20", "ipopt", "static", "static-1"],
)
def test_every_grid_solvers_report_says_what_its_result_says(solver):
    grid, a, b = geodesic_case("translate", 12)
    problem = (
        StaticTransportProblem(grid, a, b) if isinstance(solver, StaticSolver) else BenamouBrenierProblem(grid, a, b, 6)
    )
    result = solver(problem)
    report = result.report
    assert report.converged == result.converged and report.detail == result.status
    assert report.iterations == result.iterations and report.seconds <= result.seconds
    if not result.converged:
        assert report.outcome is Outcome.max_iterations


def test_the_steering_reports_say_what_their_solutions_say():
    n, N = 2, 6
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]])
    systems = tuple(StochasticSystem(A, B, 0.01 * np.eye(n)) for _ in range(N))
    problem = CovarianceSteeringProblem(systems, np.ones(n), np.eye(n), np.zeros(n), 0.5 * np.eye(n))
    for method in ("ipopt", "dual"):
        cov = solve_covariance(problem, method=method)
        assert cov.report.outcome is Outcome.converged and cov.success and cov.report.detail == cov.status
    mean = solve_mean(problem)
    assert mean.report.outcome is Outcome.converged and mean.status == "solved"


def test_responses_carry_the_outcome_beside_the_solvers_own_status(client):
    from service.endpoints.control import COVARIANCE_STEERING
    from service.endpoints.transport import GEODESIC

    geo = client.post("/v1/transport/geodesic", json=GEODESIC["gaussians_2d"]["value"]).json()["convergence"]
    assert (geo["outcome"] == "converged") == geo["converged"] and geo["status"]
    short = client.post("/v1/transport/geodesic", json={**GEODESIC["gaussians_2d"]["value"], "max_iterations": 5})
    assert short.json()["convergence"]["outcome"] == "max_iterations"
    steer = client.post("/v1/control/covariance-steering", json=next(iter(COVARIANCE_STEERING.values()))["value"])
    solver = steer.json()["solver"]
    assert solver["outcome"] == "converged" and solver["mean"]["outcome"] == "converged"
