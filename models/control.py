"""Control (Problem 1.1): the requests and responses of ``/v1/control/density-feedback`` and
``/v1/control/covariance-steering``.
"""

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
    check_symmetric,
    symmetric_array,
)
from models.base import (
    AffineMap,
    GridArray,
    OutMatrix,
    OutVector,
    SolverReport,
    States,
    _l,
    _Request,
)
from models.densities import Density, Gaussian, Grid
from models.systems import LinearSystem
from ocp.control.feedback import FeedbackHorizon


class Objective(StrEnum):
    """What the density feedback minimises: ``transport`` E‖x_{j+1} − x_j‖² (the paper), or
    ``control_energy`` E‖u_j‖²."""

    transport = "transport"
    control_energy = "control_energy"


class DensityFeedbackRequest(_Request):
    systems: Annotated[list[LinearSystem], Field(min_length=1), _cap_length("max_horizons", "number of systems")]
    targets: Annotated[list[Gaussian], Field(min_length=2), _cap_length("max_horizons", "number of targets")] = Field(
        description="η_0 … η_M"
    )
    objective: Objective = Objective.transport

    @model_validator(mode="after")
    def _consistent(self):
        horizons = len(self.targets) - 1
        if len(self.systems) not in (1, horizons):
            raise ValueError(
                f"systems: give one system for all horizons or one per horizon ({horizons}), not {len(self.systems)}"
            )
        d = self.systems[0].dim
        for i, s in enumerate(self.systems):
            if s.dim != d:
                raise ValueError(f"systems[{i}] has state dimension {s.dim}, systems[0] has {d}")
        for i, t in enumerate(self.targets):
            if t.dim != d:
                raise ValueError(f"targets[{i}] is {t.dim}-dimensional but the state dimension is {d}")
        return self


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
        from models import limits

        limits.check("max_steering_steps", self.steps, "number of steps")
        if (self.system is None) == (self.systems is None):
            raise ValueError("give either system (one for all steps) or systems (one per step)")
        systems = self.systems or ([self.system] if self.system is not None else [])
        if self.systems is not None and len(self.systems) != self.steps:
            raise ValueError(f"systems: {len(self.systems)} systems for {self.steps} steps")
        n, m = systems[0].dim, len(systems[0].B[0])
        p = len(systems[0].D[0]) if systems[0].D is not None else None
        for i, s in enumerate(systems):
            if s.dim != n or len(s.B[0]) != m or (len(s.D[0]) if s.D is not None else None) != p:
                raise ValueError(f"systems[{i}] has other dimensions than systems[0]")
        for name in ("initial", "target"):
            if getattr(self, name).dim != n:
                raise ValueError(f"{name} is {getattr(self, name).dim}-dimensional but the state is {n}-dimensional")
        for name, size in (("control_weight", m), ("state_weight", n)):
            W = getattr(self, name)
            if W is not None and (len(W) != size or len(W[0]) != size):
                raise ValueError(f"{name} must be {size}×{size}")
            if W is not None:
                check_symmetric(as_array(W), name)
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


class FeedbackHorizonResult(BaseModel):
    index: int = Field(description="horizon j, from η_j to η_{j+1}")
    exists: bool = Field(description="an exact affine feedback realising the map exists")
    unique: bool = Field(description="B_j has full column rank, so the feedback is unique")
    gain: OutMatrix = Field(description="K_j, m×d: u_j = gain @ x_j + feedforward")
    feedforward: OutVector = Field(description="κ_j, length m")
    transport_map: AffineMap = Field(description="the closed loop x_{j+1} = (A + BK) x_j + Bκ")
    residual: float = Field(
        description="W₂ between the closed loop's push-forward of η_j and η_{j+1}; 0 up to rounding when exists"
    )
    gain_residual: float = Field(description="‖(I − BB⁺)(G − A)‖_F, the part of the map B cannot reach")
    feedforward_residual: float = Field(description="‖(I − BB⁺) g‖")
    cost: float = Field(description="the objective's value under the returned feedback")
    transport_cost: float = Field(description="E‖x_{j+1} − x_j‖²")
    control_energy: float = Field(description="E‖u_j‖²")

    @classmethod
    def of(cls, h: FeedbackHorizon) -> FeedbackHorizonResult:
        return cls(
            index=h.index,
            exists=h.exists,
            unique=h.unique,
            gain=_l(h.gain),
            feedforward=_l(h.feedforward),
            transport_map=AffineMap.of(h.closed_loop_matrix, h.closed_loop_offset),
            residual=h.residual,
            gain_residual=h.gain_residual,
            feedforward_residual=h.feedforward_residual,
            cost=h.cost,
            transport_cost=h.transport_cost,
            control_energy=h.control_energy,
        )


class DensityFeedbackResponse(BaseModel):
    horizons: list[FeedbackHorizonResult]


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


# -- density steering ------------------------------------------------------------------------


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
    have at most ``LP_CELLS`` cells with mass, ``static`` beyond."""

    auto = "auto"
    bures = "bures"
    lp = "lp"
    static = "static"
    sinkhorn = "sinkhorn"


#: grids of at most this many cells with mass each are coupled by the exact LP under ``auto``
LP_CELLS = 1024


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
        None, ge=0, allow_inf_nan=False, description="ε: dx = (Ax + Bu) dt + √ε B dw (continuous time)"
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
        from models import limits

        limits.check("max_steering_steps", self.steps, "number of steps")
        if (self.system is None) == (self.systems is None):
            raise ValueError("give either system (one for all steps) or systems (one per step)")
        systems = self.systems or ([self.system] if self.system is not None else [])
        if self.systems is not None:
            if self.dynamics is Dynamics.continuous:
                raise FieldError(("systems",), "continuous dynamics take one system (system), not one per step")
            if len(self.systems) != self.steps:
                raise FieldError(("systems",), f"{len(self.systems)} systems for {self.steps} steps")
        d, m = systems[0].dim, len(systems[0].B[0])
        for i, s in enumerate(systems):
            if s.dim != d or len(s.B[0]) != m:
                raise FieldError(("systems", i), f"systems[{i}] has other dimensions than systems[0]")
        for name in ("initial", "target"):
            if getattr(self, name).dim != d:
                raise FieldError(
                    (name,), f"{name} is {getattr(self, name).dim}-dimensional but the state is {d}-dimensional"
                )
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
            for name, cells in zip(("initial", "target"), self.cells_with_mass(), strict=True):
                limits.check("max_samples", cells, f"number of {name} cells with mass ({self.resolved_method().value})")
        if self.control_weight is not None:
            W = self.control_weight
            if len(W) != m or len(W[0]) != m:
                raise FieldError(("control_weight",), f"control_weight must be {m}×{m}")
            check_symmetric(as_array(W), "control_weight")
            if np.linalg.eigvalsh(symmetric_array(W)).min() <= 0:
                raise FieldError(("control_weight",), "control_weight must be positive definite")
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
        """Grid densities: the initial's and the target's cells with positive values."""
        return tuple(int(np.count_nonzero(as_array(getattr(d, "values", [])))) for d in (self.initial, self.target))  # type: ignore[return-value]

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


class AffinePolicyResult(BaseModel):
    kind: Literal["affine"] = "affine"
    gains: list[OutMatrix] = Field(description="K_k, N × (m×d): u_k = gains[k] @ (x_k − means[k]) + feedforward[k]")
    feedforward: list[OutVector] = Field(description="v_k, N × m")
    means: list[OutVector] = Field(description="μ_k, N+1 × d")
    covariances: list[OutMatrix] = Field(description="Σ_k, N+1 × (d×d)")


class SamplesPolicyResult(BaseModel):
    kind: Literal["samples"] = "samples"
    states: list[OutMatrix] = Field(
        description="N+1 × (n×d): each initial sample's path; states[0] the initial points in their order, "
        "states[N] the target point each is sent to (the barycentre of those its mass goes to where the plan splits it)"
    )
    controls: list[OutMatrix] = Field(description="N × (n×m): the inputs of each path")


class GridPolicyResult(BaseModel):
    kind: Literal["grid"] = "grid"
    grid: Grid
    controls: list[GridArray] = Field(
        description="N × (m arrays nested following grid.shape): the feedback u_k at the cell centres, "
        "multilinear between them, the nearest centre's value outside them"
    )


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
        from ocp.control.density_steering import AffinePolicy, GridPolicy

        p = r.policy
        policy: AffinePolicyResult | SamplesPolicyResult | GridPolicyResult
        if isinstance(p, AffinePolicy):
            policy = AffinePolicyResult(
                gains=_l(p.gains), feedforward=_l(p.feedforward), means=_l(p.means), covariances=_l(p.covariances)
            )
            at = p.controls
        elif isinstance(p, GridPolicy):
            g = p.grid
            policy = GridPolicyResult(
                grid=Grid.model_construct(lower=list(g.lower), upper=list(g.upper), shape=list(g.shape)),
                controls=list(p.controls),
            )
            at = p.controls_at
        else:
            policy = SamplesPolicyResult(states=_l(p.states), controls=_l(p.controls))
            at = p.controls_at
        evaluated = None
        if evaluate:
            evaluated = [
                Evaluated(step=e.step, states=e.states, controls=_l(at(e.step, as_array(e.states)))) for e in evaluate
            ]
        return cls(cost=r.cost, method=r.method, times=_l(r.times), policy=policy, evaluated=evaluated)
