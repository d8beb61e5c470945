"""Steering weighted samples: the exact LP on the reduced cost, each sample's least-energy path."""

from __future__ import annotations

from ocp.control.density_steering.policies import SamplePolicy, SteeringResult
from ocp.control.density_steering.reach import Reach
from ocp.transport.discrete import Empirical, exact_plan


def steer_samples(reach: Reach, initial: Empirical, target: Empirical) -> SteeringResult:
    """The exact LP on the reduced cost ``|G^{−1/2}x_N − G^{−1/2}Φx_0|²`` (POT), each initial
    sample sent to its plan's barycentre of target points (a target point where the plan does not
    split it), and the least-energy path of each."""
    plan = exact_plan(
        Empirical(reach.reduce(initial.points, True), initial.weights),
        Empirical(reach.reduce(target.points, False), target.weights),
    )
    ends = (plan.plan @ target.points) / initial.weights[:, None]
    states, controls = reach.paths(initial.points, ends)
    return SteeringResult(plan.squared_distance, "lp", reach.times, SamplePolicy(states, controls))
