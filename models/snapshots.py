"""Data-driven modelling on sample snapshots (Problem 1.2 without a grid): how consecutive
snapshots are coupled, the answer of ``/v1/models/identify`` on samples, and that answer as the
model ``/v1/models/simulate`` takes.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from models.arrays import FiniteFloat
from models.base import (
    EPSILON_CHOICE_FIELD,
    EntropicMap,
    EpsilonChoiceReport,
    GridArray,
    SinkhornReport,
    check_chained,
)
from models.output_maps import EntropicMapArrays


class Coupling(StrEnum):
    """How identify on samples couples consecutive snapshots: ``lp`` the exact LP (up to
    ``max_samples`` points a snapshot), ``entropic`` the entropic map (up to
    ``max_entropic_samples``), ``auto`` the LP up to 2000 points a snapshot and the entropic map
    above."""

    auto = "auto"
    lp = "lp"
    entropic = "entropic"


class SampleModelHorizon(BaseModel):
    model_config = ConfigDict(extra="ignore")
    start: FiniteFloat
    end: FiniteFloat
    map: EntropicMapArrays = Field(description="the horizon's map T, as identify on samples gives it")


class SampleModel(BaseModel):
    """An identify-on-samples result (its horizons' spans and maps; other fields are ignored): on
    each horizon the McCann interpolation (1 − s) I + s T of its map."""

    model_config = ConfigDict(extra="ignore")
    horizons: Annotated[list[SampleModelHorizon], Field(min_length=1)]

    @model_validator(mode="after")
    def _consistent(self):
        check_chained(self.horizons)
        d = self.horizons[0].map.dim
        for j, h in enumerate(self.horizons):
            if h.map.dim != d:
                raise ValueError(f"horizons[{j}].map is {h.map.dim}-dimensional, horizons[0].map {d}-dimensional")
        return self

    @property
    def dim(self) -> int:
        return self.horizons[0].map.dim

    def to_ocp(self):
        from ocp.modelling.snapshots import HorizonMap, SampleFlow

        return SampleFlow([HorizonMap(h.start, h.end, h.map.to_entropic_map()) for h in self.horizons])


class SampleFrame(BaseModel):
    time: float = Field(description="physical time t_j + s Δt_j")
    points: GridArray = Field(description="the interpolation's points, k × d")
    weights: GridArray = Field(description="their masses, k, summing to 1")


class SampleIdentifyHorizon(BaseModel):
    start: float
    end: float
    coupling: Coupling = Field(description="the coupling used (`auto` resolved): lp or entropic")
    squared_distance: float = Field(
        description="lp: W₂² of the snapshots (the exact LP); entropic: the map's cost Σ a_i |T(x_i) − x_i|², "
        "the kinetic energy of the interpolation (≥ W₂², → W₂² as ε → 0)"
    )
    frames: list[SampleFrame] = Field(
        description="the displacement interpolation: entropic, the source's points moved by s (T − I); lp, the "
        "optimal plan's pairs (1 − s) x_i + s y_k with their masses"
    )
    map: EntropicMap = Field(
        description="the horizon's map T, defined at every x: the model's velocity is v(x, t) = (T(z) − z)/Δt_j with "
        "(1 − s) z + s T(z) = x; for lp the entropic map at a small ε started from the LP's duals (the LP's pairing "
        "extended to every point)"
    )
    sinkhorn: SinkhornReport = Field(description="how the Sinkhorn solve of the map ended")
    epsilon_choice: EpsilonChoiceReport | None = EPSILON_CHOICE_FIELD

    @classmethod
    def of(cls, h, seconds: float) -> SampleIdentifyHorizon:
        """From an :class:`ocp.modelling.snapshots.SnapshotHorizon`."""
        r = h.entropic
        return cls(
            start=h.start,
            end=h.end,
            coupling=Coupling(h.coupling),
            squared_distance=h.squared_distance,
            frames=[SampleFrame(time=f.time, points=f.points, weights=f.weights) for f in h.frames],
            map=EntropicMap.of(h.map),
            sinkhorn=SinkhornReport.of(r, seconds),
            epsilon_choice=None if r.choice is None else EpsilonChoiceReport.of(r.choice),
        )


class SampleIdentifyResponse(BaseModel):
    """Identify on samples: per horizon the map between consecutive snapshots and its displacement
    interpolation; as a whole a model ``/v1/models/simulate`` takes."""

    horizons: list[SampleIdentifyHorizon]
