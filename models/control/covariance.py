"""``POST /v1/control/covariance-steering``: N steps of a stochastic linear system between
Gaussians, with chance constraints."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    model_validator,
)

from models.arrays import (
    FieldError,
    FiniteFloat,
    Matrix,
    Vector,
    _cap_length,
    as_array,
    symmetric_array,
)
from models.base import (
    OutMatrix,
    OutVector,
    SolverReport,
    _l,
    _Request,
)
from models.control.common import check_state_dims, check_weight, per_step_systems
from models.densities import Gaussian


class StochasticSystem(_Request):
    """``x_{k+1} = A x_k + B u_k + D w_k`` with ``w_k ~ N(0, I)``; ``D`` n×p, default no noise."""

    A: Matrix
    B: Matrix
    D: Matrix | None = None

    @model_validator(mode="after")
    def _shapes(self):
        n = len(self.A)
        if len(self.A[0]) != n:
            raise ValueError(f"A must be square, got {n}×{len(self.A[0])}")
        if len(self.B) != n:
            raise ValueError(f"B has {len(self.B)} rows but A is {n}×{n}")
        if self.D is not None and len(self.D) != n:
            raise ValueError(f"D has {len(self.D)} rows but A is {n}×{n}")
        return self

    @property
    def dim(self) -> int:
        return len(self.A)

    def to_ocp(self):
        from ocp.control.covariance_steering import StochasticSystem as Ocp

        A, B = as_array(self.A), as_array(self.B)
        D = as_array(self.D) if self.D is not None else np.zeros((A.shape[0], 1))
        return Ocp(A, B, D)


class TerminalCondition(StrEnum):
    """``exact``: x_N ~ N(μ_f, Σ_f); ``bounded``: μ_N = μ_f and Σ_N ⪯ Σ_f."""

    exact = "exact"
    bounded = "bounded"


class SteeringMethod(StrEnum):
    """``auto`` (default): ``dual``, then ``ipopt`` only if the dual's answer is not certified;
    ``ipopt``: the Cholesky-factor NLP by IPOPT (certified by the dual); ``dual``: Newton ascent
    on the dual of the convex relaxation (no symbolic build: n = 16, N = 128 in about a second)."""

    auto = "auto"
    ipopt = "ipopt"
    dual = "dual"


class ChanceConstraintSpec(BaseModel):
    """Pr(aᵀx_k ≤ b) ≥ 1 − risk at each of ``steps`` (``on: input``: of u_k); held as
    aᵀμ_k + Φ⁻¹(1 − risk)√(aᵀΣ_k a) ≤ b."""

    model_config = ConfigDict(extra="forbid")
    on: Literal["state", "input"] = Field(description="the state x_k (a of length n) or the input u_k (length m)")
    a: Vector
    b: FiniteFloat
    risk: float = Field(
        strict=True, gt=0.0, lt=0.5, allow_inf_nan=False, description="ε: the largest probability of aᵀx_k > b allowed"
    )
    steps: list[Annotated[int, Field(strict=True, ge=0)]] | None = Field(
        None, min_length=1, description="the steps k it holds at (state: 0…N, input: 0…N−1); default all"
    )


class CovarianceSteeringRequest(_Request):
    system: StochasticSystem | None = Field(None, description="one system for every step")
    systems: (
        Annotated[list[StochasticSystem], Field(min_length=1), _cap_length("max_steering_steps", "number of systems")]
        | None
    ) = Field(None, description="one system per step (LTV); instead of system")
    steps: Annotated[int, Field(strict=True, ge=1, description="horizon N")]
    initial: Gaussian
    target: Gaussian
    terminal: TerminalCondition = TerminalCondition.exact
    control_weight: Matrix | None = Field(None, description="R, m×m positive definite; default I")
    state_weight: Matrix | None = Field(None, description="Q, n×n positive semidefinite; default none")
    method: SteeringMethod = SteeringMethod.auto
    chance_constraints: list[ChanceConstraintSpec] | None = Field(
        None,
        max_length=64,
        description="Pr(aᵀx_k ≤ b) ≥ 1 − ε on states or inputs: the mean and covariance are then solved together by IPOPT",
    )

    @model_validator(mode="after")
    def _consistent(self):

        systems = per_step_systems(self, lambda s: (s.dim, len(s.B[0]), len(s.D[0]) if s.D is not None else None))
        n, m = systems[0].dim, len(systems[0].B[0])
        check_state_dims(self, ("initial", "target"), n)
        check_weight(self.control_weight, m, "control_weight")
        check_weight(self.state_weight, n, "state_weight")
        for i, c in enumerate(self.chance_constraints or []):
            size, last = (n, self.steps) if c.on == "state" else (m, self.steps - 1)
            if len(c.a) != size:
                raise FieldError(
                    ("chance_constraints", i, "a"),
                    f"a constraint on the {c.on} needs a of length {size}, not {len(c.a)}",
                )
            if not any(c.a):
                raise FieldError(("chance_constraints", i, "a"), "a must not be zero")
            late = [k for k in c.steps or [] if k > last]
            if late:
                raise FieldError(
                    ("chance_constraints", i, "steps"), f"step {late[0]} is past the last {c.on} step {last}"
                )
        if self.chance_constraints and self.method == SteeringMethod.dual:
            raise FieldError(
                ("method",),
                "method dual does not apply with chance constraints (they couple the mean and the covariance): use auto or ipopt",
            )
        return self

    def to_ocp(self):
        from ocp.control.covariance_steering import ChanceConstraint, CovarianceSteeringProblem

        if self.systems:
            systems = [s.to_ocp() for s in self.systems]
        else:
            assert self.system is not None  # the validator requires one of the two
            systems = [self.system.to_ocp()] * self.steps
        g0, gf = self.initial.to_ocp(), self.target.to_ocp()
        sym = lambda W: None if W is None else symmetric_array(W)  # noqa: E731
        return CovarianceSteeringProblem(
            tuple(systems),
            g0.mean,
            g0.cov,
            gf.mean,
            gf.cov,
            self.terminal.value,
            sym(self.control_weight),
            sym(self.state_weight),
            tuple(
                ChanceConstraint(
                    c.on,
                    np.asarray(c.a, float),
                    float(c.b),
                    float(c.risk),
                    tuple(sorted(set(c.steps))) if c.steps else tuple(range(self.steps + (c.on == "state"))),
                )
                for c in self.chance_constraints or []
            ),
        )


class ChanceMargins(BaseModel):
    steps: list[int]
    margins: list[float] = Field(
        description="b − aᵀm_k − Φ⁻¹(1 − ε)√(aᵀS_k a) per step (m, S: the mean and covariance of x_k or u_k); ≥ 0: met"
    )


class CovarianceSteeringResponse(BaseModel):
    gains: list[OutMatrix] = Field(description="K_k, N × (m×n): u_k = gains[k] @ (x_k − means[k]) + feedforward[k]")
    feedforward: list[OutVector] = Field(description="v_k, N × m")
    means: list[OutVector] = Field(description="μ_k, N+1 × n")
    covariances: list[OutMatrix] = Field(description="Σ_k, N+1 × (n×n), propagated exactly with the returned gains")
    cost: float = Field(description="Σ_k E[u_kᵀ R u_k + x_kᵀ Q x_k]")
    mean_cost: float
    covariance_cost: float
    status: str
    converged: bool
    solver: SolverReport
    chance_margins: list[ChanceMargins] | None = Field(
        None,
        description="per entry of chance_constraints, its margin at each of its steps (absent without them)",
        exclude_if=lambda v: v is None,
    )

    @classmethod
    def of(cls, r, chance_constraints=()) -> CovarianceSteeringResponse:
        c, m = r.covariance, r.mean
        return cls(
            chance_margins=None
            if r.chance_margins is None
            else [
                ChanceMargins(steps=list(cc.steps), margins=_l(mg))
                for cc, mg in zip(chance_constraints, r.chance_margins, strict=True)
            ],
            gains=_l(r.gains),
            feedforward=_l(r.feedforward),
            means=_l(r.means),
            covariances=_l(r.covariances),
            cost=r.cost,
            mean_cost=r.mean_cost,
            covariance_cost=r.covariance_cost,
            status=r.status,
            converged=r.converged,
            solver=SolverReport(
                name=c.solver,
                status=c.status,
                outcome=c.report.outcome,
                iterations=c.iterations,
                seconds=c.seconds,
                build_seconds=c.build_seconds,
                cached=c.cached,
                passes=c.passes,
                duality_gap=c.duality_gap,
                certified=c.certified,
                mean=SolverReport(
                    name="osqp",
                    status=m.status,
                    outcome=m.report.outcome,
                    iterations=m.iterations,
                    seconds=m.seconds,
                    cached=m.cached,
                ),
            ),
        )
