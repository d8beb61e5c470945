"""Model refinement (Problem 1.3): the requests and responses of ``/v1/models/refine`` and
``/v1/models/outputs``.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    Field,
    model_validator,
)

from models.arrays import (
    FieldError,
    FiniteFloat,
)
from models.base import (
    DEBIAS_DESCRIPTION,
    DEFAULT_STEPS,
    EPSILON_CHOICE_FIELD,
    EPSILON_DESCRIPTION,
    SINKHORN_FIELD,
    AffineMap,
    EntropicMap,
    Epsilon,
    EpsilonChoiceReport,
    GridMap,
    Map,
    OutMatrix,
    OutVector,
    PathEntry,
    RasterMethod,
    SinkhornReport,
    States,
    Steps,
    _l,
    _map_of,
    _Request,
)
from models.densities import Density, Grid
from models.output_maps import AnyOutputMap, OutputMap
from models.transport import (
    BrenierMethod,
    GeodesicConvergence,
    GeodesicResponse,
    _MapRequest,
)
from ocp.modelling.refinement import EXACT_AFTER_CELLS, EXACT_POINTS, Refinement


class RefineRequest(_MapRequest):
    _pair: ClassVar[tuple[str, str]] = ("prediction", "measurement")

    prediction: Density = Field(description="the nominal model's predicted output PDF")
    measurement: Density = Field(description="the measured output PDF, at the same physical time")
    output_map: OutputMap | None = Field(
        None, description="h: linear {C, offset} or an expression map; the response gives β∘h"
    )
    steps: Steps = Field(default_factory=lambda: list(DEFAULT_STEPS))
    method: BrenierMethod | None = Field(
        None, description="unset: closed form (Gaussians) or exact LP (samples); a grid method gives a GridMap"
    )
    grid: Grid | None = Field(None, description="grid methods: the grid (as for /v1/brenier-map)")
    rasterise: RasterMethod = Field(RasterMethod.auto, description="grid methods: how samples are put on the grid")
    bandwidth: Annotated[FiniteFloat, Field(gt=0)] | None = Field(
        None, description="kernel: factor on the data covariance (Scott's rule by default)"
    )
    tolerance: Annotated[FiniteFloat, Field(gt=0, le=0.1)] | None = Field(None, description="as for /v1/brenier-map")
    max_iterations: Annotated[int, Field(strict=True, ge=1, le=100000)] | None = Field(
        None, description="as for /v1/brenier-map"
    )
    epsilon: Epsilon = Field("auto", description=EPSILON_DESCRIPTION)
    debias: bool = Field(False, description=DEBIAS_DESCRIPTION)

    @model_validator(mode="after")
    def _dims(self):
        self._check_method()
        p = self.prediction.dim
        if self.output_map is not None:
            if self.output_map.output_dim != p:
                what = "C has" if self.output_map.kind == "linear" else "outputs has"
                raise FieldError(
                    ("output_map", "C" if self.output_map.kind == "linear" else "outputs"),
                    f"output_map: {what} {self.output_map.output_dim} rows but the outputs (prediction, "
                    f"measurement) are {p}-dimensional",
                )
            gaussians = self.prediction.kind == self.measurement.kind == "gaussian"
            if not (self.on_grid() or self.is_entropic() or gaussians):
                raise FieldError(
                    ("output_map",),
                    "output_map: a refined output map β∘h needs β defined everywhere; for densities other than two "
                    "Gaussians give a grid method (method lp, static or monge_ampere, with grid) or, for samples "
                    "in any dimension, method entropic",
                )
        return self


class OutputsRequest(_Request):
    output_map: AnyOutputMap = Field(description="linear, expression, or composed (a refine's refined_output_map)")
    states: States

    @model_validator(mode="after")
    def _dims(self):
        d = self.output_map.input_dim
        bad = [i for i, x in enumerate(self.states) if len(x) != d]
        if bad:
            raise FieldError(
                ("states", bad[0]),
                f"states[{bad[0]}] has {len(self.states[bad[0]])} coordinates, the output map takes {d}",
            )
        return self


class OutputMapResult(BaseModel):
    """``y = C x + offset``."""

    kind: Literal["linear"] = "linear"
    C: OutMatrix
    offset: OutVector


class ExpressionOutputMapResult(BaseModel):
    """The expression map of the request, as given."""

    kind: Literal["expression"] = "expression"
    states: list[str]
    outputs: list[str]
    parameters: dict[str, float] = Field(default_factory=dict)


class ComposedOutputMap(BaseModel):
    """``y = β(h(x))``: ``output`` h followed by ``correction`` β; send it to /v1/models/outputs."""

    kind: Literal["composed"] = "composed"
    output: Annotated[OutputMapResult | ExpressionOutputMapResult, Field(discriminator="kind")]
    correction: Annotated[AffineMap | GridMap | EntropicMap, Field(discriminator="kind")]


class RefineResponse(BaseModel):
    map: Map
    distance_before: float = Field(description="W₂(prediction, measurement)")
    distance_after: float = Field(
        description="W₂(β♯prediction, measurement): 0 up to rounding for Gaussians; grid maps: the push-forward "
        f"on the grid against the measurement (the exact LP between cell masses up to {EXACT_AFTER_CELLS} cells, "
        "else the back-and-forth method); entropic: the prediction's points pushed by β against the measurement "
        f"by the exact LP (on a seeded random {EXACT_POINTS} points per side of larger samples)"
    )
    refined_output_map: Annotated[OutputMapResult | ComposedOutputMap, Field(discriminator="kind")] | None = Field(
        None,
        description="β∘h when an output map was given: linear y = (Γ C) x + offset for Gaussians and a linear h, "
        "else composed",
    )
    path: list[PathEntry]
    convergence: GeodesicConvergence | None = Field(None, description="grid methods: the solver's convergence")
    sinkhorn: SinkhornReport | None = SINKHORN_FIELD
    epsilon_choice: EpsilonChoiceReport | None = EPSILON_CHOICE_FIELD

    @classmethod
    def of_entropic(cls, r: Refinement, output_map, seconds: float) -> RefineResponse:
        """From :func:`ocp.modelling.refinement.refine_entropic`'s answer."""
        e = r.entropic
        assert e is not None
        return cls(
            map=_map_of(r.map),
            distance_before=r.distance_before,
            distance_after=r.distance_after,
            refined_output_map=_refined_of(r.refined_output_map, output_map, None),
            path=[PathEntry.of(p) for p in r.path],
            sinkhorn=SinkhornReport.of(e, seconds),
            epsilon_choice=None if e.choice is None else EpsilonChoiceReport.of(e.choice),
        )

    @classmethod
    def of(cls, r: Refinement, output_map=None, grid: Grid | None = None) -> RefineResponse:
        """``output_map``: the request's (its expression map is returned as given)."""
        return cls(
            map=_map_of(r.map, grid),
            distance_before=r.distance_before,
            distance_after=r.distance_after,
            refined_output_map=_refined_of(r.refined_output_map, output_map, grid),
            path=[PathEntry.of(p) for p in r.path],
            convergence=None if grid is None else GeodesicResponse.convergence_of(r.map),
        )


def _refined_of(refined, output_map, grid):
    from ocp.modelling.outputs import AffineCorrection, EntropicCorrection, LinearOutput

    if refined is None:
        return None
    if isinstance(refined, LinearOutput):
        return OutputMapResult(C=_l(refined.C), offset=_l(refined.offset))
    output: OutputMapResult | ExpressionOutputMapResult
    if output_map.kind == "linear":
        h = output_map.to_ocp()
        output = OutputMapResult(C=_l(h.C), offset=_l(h.offset))
    else:
        output = ExpressionOutputMapResult(
            states=list(output_map.states), outputs=list(output_map.outputs), parameters=dict(output_map.parameters)
        )
    c = refined.correction
    correction: AffineMap | GridMap | EntropicMap
    if isinstance(c, AffineCorrection):
        correction = AffineMap.of(c.matrix, c.offset)
    elif isinstance(c, EntropicCorrection):
        correction = EntropicMap.of(c.map)
    else:
        correction = GridMap(grid=grid, images=np.asarray(c.images, float))
    return ComposedOutputMap(output=output, correction=correction)


class OutputsResponse(BaseModel):
    outputs: OutMatrix = Field(description="n × p: y = h(x) at every state")


RefineResponse.model_rebuild()
