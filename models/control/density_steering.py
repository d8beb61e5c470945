"""``POST /v1/control/density-steering``: any density onto another through a linear system."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    model_validator,
)

from models.arrays import (
    FieldError,
    Matrix,
    _cap_length,
    as_array,
    symmetric_array,
)
from models.base import (
    OutMatrix,
    OutVector,
    States,
    _l,
    _Request,
)
from models.control.common import check_state_dims, check_weight, per_step_systems
from models.control.policies import LP_CELLS, AffinePolicyResult, GridPolicyResult, SamplesPolicyResult, _policy_result
from models.densities import Density, Grid
from models.systems import LinearSystem
from ocp.core.grid import with_mass


class Dynamics(StrEnum):
    """``discrete``: x_{k+1} = A_k x_k + B_k u_k, k = 0..N−1; ``continuous``: ẋ = Ax + Bu on
    [0, horizon], reported at N + 1 equally spaced times."""

    discrete = "discrete"
    continuous = "continuous"


class DensitySteeringMethod(StrEnum):
    """How the end points are coupled, in reduced coordinates. ``bures``: Gaussians, the closed
    form (with noise: the Schrödinger bridge's, the entropic Bures formula); ``lp``: samples, or
    the cell masses of grids, the exact LP (POT); ``static``: grids resampled onto a regular grid
    in reduced coordinates, the back-and-forth engine; ``sinkhorn``: grids with noise, the discrete
    Schrödinger bridge between the cell masses (POT, log domain). ``auto`` (default): ``bures``
    for Gaussians, ``lp`` for samples; for grids ``sinkhorn`` with noise, else ``lp`` while both
    have at most ``LP_CELLS`` (1536) cells with mass, ``static`` beyond. A grid cell has mass when
    it holds at least 1e-6 of its density's heaviest cell's; ``lp`` and ``sinkhorn`` couple those
    cells only (the rest hold about 1e-6 of a Gaussian's mass)."""

    auto = "auto"
    bures = "bures"
    lp = "lp"
    static = "static"
    sinkhorn = "sinkhorn"


class EvaluateAt(BaseModel):
    model_config = ConfigDict(extra="forbid")
    step: int = Field(strict=True, ge=0, description="k, 0 ≤ k < N")
    states: States


class DensitySteeringRequest(_Request):
    system: LinearSystem | None = Field(None, description="one system for every step")
    systems: (
        Annotated[list[LinearSystem], Field(min_length=1), _cap_length("max_steering_steps", "number of systems")]
        | None
    ) = Field(None, description="one system per step (discrete time only); instead of system")
    steps: Annotated[int, Field(strict=True, ge=1, description="N: steps, or reported intervals in continuous time")]
    initial: Density
    target: Density
    dynamics: Dynamics = Dynamics.discrete
    horizon: float | None = Field(None, gt=0, allow_inf_nan=False, description="T (continuous time)")
    noise: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="ε: dx = (Ax + Bu) dt + √ε B R^{-1/2} dw (continuous time; √ε B dw for R = I): the Schrödinger bridge",
    )
    control_weight: Matrix | None = Field(None, description="R, m×m positive definite; default I")
    grid: Grid | None = Field(
        None,
        description="grid densities: the grid of the returned feedback; default as many cells as the finer "
        "density's on the box the paths sweep",
    )
    method: DensitySteeringMethod = DensitySteeringMethod.auto
    evaluate: list[EvaluateAt] | None = Field(None, max_length=64, description="the policy's controls at these states")

    @model_validator(mode="after")
    def _consistent(self):
        if self.systems is not None and self.dynamics is Dynamics.continuous:
            raise FieldError(("systems",), "continuous dynamics take one system (system), not one per step")
        systems = per_step_systems(self, lambda s: (s.dim, len(s.B[0])))
        d, m = systems[0].dim, len(systems[0].B[0])
        check_state_dims(self, ("initial", "target"), d)
        if self.initial.kind != self.target.kind:
            raise FieldError(
                ("target",), f"initial and target must be of one kind, got {self.initial.kind} and {self.target.kind}"
            )
        if self.dynamics is Dynamics.continuous and self.horizon is None:
            raise FieldError(("horizon",), "continuous dynamics need a horizon T")
        if self.dynamics is Dynamics.discrete and self.horizon is not None:
            raise FieldError(("horizon",), "a horizon is for continuous dynamics; discrete time counts steps")
        kind = self.initial.kind
        if self.noise:
            if self.dynamics is Dynamics.discrete:
                raise FieldError(("noise",), "noise (the Schrödinger bridge) is for continuous dynamics")
            if kind == "samples":
                raise FieldError(
                    ("noise",),
                    "noise > 0 is served for gaussian and grid densities (a bridge between point masses has "
                    "no finite energy): give the samples as a grid density, or noise 0",
                )
        if self.grid is not None:
            if kind != "grid":
                raise FieldError(("grid",), "grid is the grid of a grid policy: for grid densities only")
            if self.grid.dim != d:
                raise FieldError(("grid",), f"grid is {self.grid.dim}-dimensional but the state is {d}-dimensional")
            if any(n < 2 for n in self.grid.shape):
                raise FieldError(("grid", "shape"), "a policy's grid needs at least 2 cells per axis")
        allowed = {
            "gaussian": {DensitySteeringMethod.bures},
            "samples": {DensitySteeringMethod.lp},
            "grid": {DensitySteeringMethod.sinkhorn}
            if self.noise
            else {DensitySteeringMethod.lp, DensitySteeringMethod.static},
        }[kind]
        if self.method is not DensitySteeringMethod.auto and self.method not in allowed:
            names = " or ".join(sorted(m.value for m in allowed))
            extra = " with noise" if self.noise else ""
            raise FieldError(
                ("method",),
                f"method {self.method.value} does not apply to {kind} densities{extra}: use auto or {names}",
            )
        if kind == "grid" and self.resolved_method() in (DensitySteeringMethod.lp, DensitySteeringMethod.sinkhorn):
            from models import limits

            for name, cells in zip(("initial", "target"), self.cells_with_mass(), strict=True):
                limits.check("max_samples", cells, f"number of {name} cells with mass ({self.resolved_method().value})")
        check_weight(self.control_weight, m, "control_weight", definite=True)
        for i, e in enumerate(self.evaluate or []):
            if e.step >= self.steps:
                raise FieldError(("evaluate", i, "step"), f"step {e.step} is past the last step {self.steps - 1}")
            if any(len(x) != d for x in e.states):
                raise FieldError(("evaluate", i, "states"), f"states must be {d}-dimensional")
        return self

    def resolved_method(self) -> DensitySteeringMethod:
        """The method ``auto`` stands for (see :class:`DensitySteeringMethod`)."""
        if self.method is not DensitySteeringMethod.auto:
            return self.method
        kind = self.initial.kind
        if kind == "gaussian":
            return DensitySteeringMethod.bures
        if kind == "samples":
            return DensitySteeringMethod.lp
        if self.noise:
            return DensitySteeringMethod.sinkhorn
        return DensitySteeringMethod.lp if max(self.cells_with_mass()) <= LP_CELLS else DensitySteeringMethod.static

    def cells_with_mass(self) -> tuple[int, int]:
        """Grid densities: the initial's and the target's cells with mass, those holding at least
        ``MASS_THRESHOLD`` (1e-6) of their density's heaviest cell's (the ones the couplings use)."""
        counts = [
            int(np.count_nonzero(with_mass(as_array(getattr(d, "values", []))))) for d in (self.initial, self.target)
        ]
        return counts[0], counts[1]

    def reach(self):
        """The least-energy transfers' :class:`~ocp.control.density_steering.Reach`."""
        from ocp.control.density_steering import continuous_reach, discrete_reach

        first = self.system if self.system is not None else (self.systems or [])[0]
        m = len(first.B[0])
        R = np.eye(m) if self.control_weight is None else symmetric_array(self.control_weight)
        if self.dynamics is Dynamics.continuous:
            assert self.system is not None and self.horizon is not None
            s = self.system.to_ocp()
            return continuous_reach(s.A, s.B, R, self.horizon, self.steps)
        systems = [s.to_ocp() for s in self.systems] if self.systems else [self.system.to_ocp()] * self.steps  # type: ignore[union-attr]
        return discrete_reach(systems, R)


class Evaluated(BaseModel):
    step: int
    states: OutMatrix
    controls: OutMatrix


class DensitySteeringResponse(BaseModel):
    cost: float = Field(description="E Σ_k u_kᵀ R u_k (discrete) or E ∫ uᵀ R u dt (continuous)")
    method: str
    times: OutVector = Field(description="the N + 1 steps (discrete) or times (continuous) of the policy")
    policy: Annotated[AffinePolicyResult | SamplesPolicyResult | GridPolicyResult, Field(discriminator="kind")]
    evaluated: list[Evaluated] | None = Field(None, exclude_if=lambda v: v is None)

    @classmethod
    def of(cls, r, evaluate) -> DensitySteeringResponse:
        from ocp.control.density_steering import AffinePolicy

        p = r.policy
        policy: AffinePolicyResult | SamplesPolicyResult | GridPolicyResult
        if isinstance(p, AffinePolicy):
            policy = AffinePolicyResult(
                gains=_l(p.gains), feedforward=_l(p.feedforward), means=_l(p.means), covariances=_l(p.covariances)
            )
            at = p.controls
        else:
            policy = _policy_result(p)
            at = p.controls_at
        evaluated = None
        if evaluate:
            evaluated = [
                Evaluated(step=e.step, states=e.states, controls=_l(at(e.step, as_array(e.states)))) for e in evaluate
            ]
        return cls(cost=r.cost, method=r.method, times=_l(r.times), policy=policy, evaluated=evaluated)
