r"""Problem 1.1 for any targets: per horizon the Brenier map :math:`T_j` from η_j to η_{j+1} and
the feedback :math:`u_j(x) = B_j^{+}(T_j(x) - A_j x)` that realises it where it can.

The feedback exists where the part of the map the inputs cannot reach,
:math:`(I - B_j B_j^{+})(T_j(x) - A_j x)`, vanishes on the source's support; elsewhere it is the
least-squares input and the closed loop :math:`A_j x + B_j u_j(x)` misses the target by the W₂
reported. Weighted samples: the exact LP's plan, each point's image the barycentre of its
targets; grids (both densities on one grid): a map of :mod:`ocp.maps` at the cell centres.
Gaussians keep their closed form (:func:`ocp.control.feedback.density_feedback`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.control.density_steering.policies import GridPolicy, SamplePolicy
from ocp.control.feedback import EXISTENCE_TOLERANCE, LinearSystem
from ocp.core.grid import GridDensity
from ocp.errors import DomainError
from ocp.transport.discrete import Empirical, barycentric_images, exact_plan, exact_squared_distance


@dataclass(frozen=True)
class MapFeedbackHorizon:
    """One horizon of density feedback for non-Gaussian targets: the feedback of the Brenier map as
    a policy, whether it realises the map, and its residuals and costs."""

    index: int
    exists: bool
    unique: bool
    residual: float  # W₂(closed loop's push-forward of η_j, η_{j+1})
    leftover: float  # max over the support of ‖(I − BB⁺)(T(x) − Ax)‖
    transport_cost: float  # E‖x_{j+1} − x_j‖² under the closed loop
    control_energy: float  # E‖u_j‖²
    objective: str
    policy: SamplePolicy | GridPolicy
    method: str

    @property
    def cost(self) -> float:
        return self.transport_cost if self.objective == "transport" else self.control_energy


def _horizon(index, system: LinearSystem, x, masses, images, achieved_distance, objective, method, policy_of):
    """What every kind shares: x (n, d) the support, masses (n,), images T(x) (n, d)."""
    A, B = system.A, system.B
    B_pinv = np.linalg.pinv(B)
    wanted = images - x @ A.T
    u = wanted @ B_pinv.T
    moved = x @ A.T + u @ B.T
    leftover = float(np.linalg.norm(wanted - u @ B.T, axis=1).max(initial=0.0))
    scale = float(np.abs(images).max() + np.abs(x @ A.T).max())
    masses = masses / masses.sum()
    return MapFeedbackHorizon(
        index=index,
        exists=bool(leftover <= EXISTENCE_TOLERANCE * max(scale, 1e-300)),
        unique=bool(np.linalg.matrix_rank(B) == B.shape[1]),
        residual=float(np.sqrt(max(achieved_distance(moved, masses), 0.0))),
        leftover=leftover,
        transport_cost=float(masses @ np.sum((moved - x) ** 2, axis=1)),
        control_energy=float(masses @ np.sum(u**2, axis=1)),
        objective=objective,
        policy=policy_of(x, moved, u),
        method=method,
    )


def samples_feedback(index: int, system: LinearSystem, source: Empirical, target: Empirical, objective: str):
    """One horizon between weighted samples: the exact LP's barycentric map, the residual the
    exact W₂ between the closed loop's points (with the source's weights) and the target."""
    plan = exact_plan(source, target)
    images = barycentric_images(source, target, plan.plan)

    def distance(moved, masses):
        return exact_squared_distance(Empirical(moved, masses), target)

    def policy(x, moved, u):
        return SamplePolicy(np.stack([x, moved]), u[None])

    return _horizon(index, system, source.points, source.weights, images, distance, objective, "lp", policy)


def grid_feedback_map(
    index: int, system: LinearSystem, source: GridDensity, target: GridDensity, objective: str, method: str, options
):
    """One horizon between two densities on one grid: the Brenier map by ``method`` (``lp`` or
    ``static``, :func:`ocp.maps.solve`), the feedback at every cell centre, the residual the W₂
    (by the same method) between the closed loop's push-forward of the source deposited on the
    grid and the target."""
    from ocp.maps import deposit, solve
    from ocp.static import StaticTransportProblem

    if source.grid != target.grid:
        raise DomainError(
            f"horizon {index}: grid targets must be on one grid (targets[{index}] and targets[{index + 1}] are not)",
            ("targets", index + 1),
        )
    grid = source.grid
    found = solve(StaticTransportProblem(grid, source.values, target.values), method, **options)
    x = grid.centres
    images = found.images.reshape(grid.dim, -1).T
    masses = source.values.ravel() * grid.cell_volume

    def distance(moved, m):
        pushed = deposit(grid, moved, m)
        return solve(StaticTransportProblem(grid, pushed, target.values), method, **options).squared_distance

    # the feedback at every centre; the support's points give the horizon's statistics
    u_all = (images - x @ system.A.T) @ np.linalg.pinv(system.B).T
    feedback = GridPolicy(grid, u_all.T.reshape(1, -1, *grid.shape))

    support = masses > 0
    return _horizon(
        index, system, x[support], masses[support], images[support], distance, objective, method, lambda *_: feedback
    )
