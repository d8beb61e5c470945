"""The kinds of solve: what each endpoint and each job runs, and where.

A :class:`Kind` names its request model, the worker function(s) making its response JSON
(:mod:`service.solves`) and its *lane*: ``interactive`` for closed forms that answer in
milliseconds, ``batch`` for solves that may take minutes. Each lane has its own executor
(:class:`service.workers.SolverPool`, or Ray for the batch lane), so a closed form never waits
behind a long geodesic. The synchronous endpoints and ``POST /v1/jobs`` run the same kinds.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Optional, Protocol

from pydantic import BaseModel

from models.densities import GridDensity, SamplesDensity
from models.problems import (
    BrenierMapRequest,
    CovarianceSteeringRequest,
    DensityFeedbackRequest,
    GeodesicRequest,
    IdentifyRequest,
    PropagateRequest,
    RefineRequest,
    SimulateRequest,
    WassersteinRequest,
)

from . import solves

INTERACTIVE, BATCH = "interactive", "batch"
#: sample pairs (n·m) above which an exact LP is a batch solve (≈ 10 ms at 250 000)
INTERACTIVE_LP_PAIRS = 250_000


class Executor(Protocol):
    """Where a lane's calls run: the local :class:`~service.workers.SolverPool` or Ray."""

    workers: int

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    async def run(self, fn: Callable[..., Any], *args: Any, on_progress=None, on_start=None, bounded=True) -> Any: ...


@dataclass
class Lanes:
    interactive: Executor
    batch: Executor

    def __getitem__(self, lane: str) -> Executor:
        return self.interactive if lane == INTERACTIVE else self.batch

    async def start(self) -> None:
        await asyncio.gather(self.interactive.start(), self.batch.start())

    async def close(self) -> None:
        await asyncio.gather(self.interactive.close(), self.batch.close(), return_exceptions=True)


def _transport_lane(body: WassersteinRequest) -> str:
    def size(d) -> int:
        if isinstance(d, SamplesDensity):
            return len(d.points)
        return math.prod(d.grid.shape) if isinstance(d, GridDensity) else 1

    return INTERACTIVE if size(body.source) * size(body.target) <= INTERACTIVE_LP_PAIRS else BATCH


Progress = Callable[[int, dict], None]


@dataclass(frozen=True)
class Kind:
    """``parts(body)``: the argument tuples of independent worker calls of ``fn`` (one for
    most kinds; one per horizon for identify), joined into one response by ``join``."""

    name: str
    request: type[BaseModel]
    fn: Callable[..., bytes]
    lane: Callable[[Any], str] = lambda body: BATCH
    parts: Callable[[Any], list[tuple]] = lambda body: [(body,)]
    join: Callable[[Any, list[bytes]], bytes] = lambda body, parts: parts[0]
    summary: str = ""
    #: ``await inputs(body, store, limits)``: more arguments for ``fn``, fetched on the loop
    #: (simulate: the stored result its ``model_job`` names)
    inputs: Optional[Callable[[Any, Any, Any], Awaitable[tuple]]] = None

    async def run(
        self,
        body: Any,
        lanes: Lanes,
        time_limit: float,
        on_progress: Optional[Progress] = None,
        on_start: Optional[Callable[[], None]] = None,
        bounded: bool = True,
        store: Any = None,
        limits: Any = None,
    ) -> bytes:
        """The response JSON; ``bounded=False`` for accepted work (jobs), which the lane's
        queue bound must not refuse."""
        executor = lanes[self.lane(body)]
        extra = () if self.inputs is None else await self.inputs(body, store, limits)

        def relay(i: int):
            return None if on_progress is None else (lambda data: on_progress(i, data))

        calls = [
            executor.run(self.fn, *args, *extra, time_limit, on_progress=relay(i), on_start=on_start, bounded=bounded)
            for i, args in enumerate(self.parts(body))
        ]
        if len(calls) == 1:
            return self.join(body, [await calls[0]])
        tasks = [asyncio.ensure_future(c) for c in calls]
        try:
            return self.join(body, await asyncio.gather(*tasks))
        except BaseException:
            for t in tasks:  # one part failed or the whole was cancelled: stop the others
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            raise


async def _simulate_inputs(body: SimulateRequest, store, limits) -> tuple:
    """The identify result ``model_job`` names (parsed in the worker), and the limits to
    check the request against it with; ``(None, None)`` for a request carrying its model."""
    from ocp.errors import DomainError

    if body.model_job is None:
        return None, None
    rec = await store.get(body.model_job)
    if rec is None or rec.kind != "identify":
        raise DomainError(f"no identify job {body.model_job} (unknown, expired, or of another kind)", ("model_job",))
    if rec.state != "succeeded":
        raise DomainError(f"identify job {body.model_job} is {rec.state}: it has no model to simulate"
                          + (" yet" if rec.state in ("queued", "running") else ""), ("model_job",))
    return await store.result(body.model_job), limits


def _identify_join(body: IdentifyRequest, parts: list[bytes]) -> bytes:
    grid = body.grid.model_dump_json().encode()
    return b'{"grid":' + grid + b',"horizons":[' + b",".join(parts) + b"]}"


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("wasserstein", WassersteinRequest, solves.wasserstein_json, lane=_transport_lane,
             summary="2-Wasserstein distance"),
        Kind("brenier_map", BrenierMapRequest, solves.brenier_map_json, lane=_transport_lane,
             summary="Brenier map and displacement interpolation"),
        Kind("density_feedback", DensityFeedbackRequest, solves.density_feedback_json, lane=lambda b: INTERACTIVE,
             summary="Problem 1.1 feedback"),
        Kind("refine", RefineRequest, solves.refine_json, lane=lambda b: INTERACTIVE,
             summary="Problem 1.3 refinement"),
        Kind("covariance_steering", CovarianceSteeringRequest, solves.covariance_steering_json,
             summary="multi-step covariance steering"),
        Kind("geodesic", GeodesicRequest, solves.geodesic_json, summary="Benamou–Brenier geodesic"),
        Kind("identify", IdentifyRequest, solves.identify_horizon_json,
             parts=lambda b: [(b, j) for j in range(b.horizons)], join=_identify_join,
             summary="Problem 1.2 identification"),
        Kind("propagate", PropagateRequest, solves.propagate_json, summary="Liouville propagation"),
        Kind("simulate", SimulateRequest, solves.simulate_json, inputs=_simulate_inputs,
             summary="simulation of an identified model"),
    )
}
