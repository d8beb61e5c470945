"""The kinds of solve: what each endpoint and each job runs, and where.

A :class:`Kind` is a request model (:mod:`service.requests`), the worker function making its
response JSON (:mod:`service.solves`) and its *lane*: ``interactive`` for closed forms that
answer in milliseconds, ``batch`` for solves that may take minutes. Each lane has its own
executor (:class:`service.workers.SolverPool`, or Ray for the batch lane), so a closed form
never waits behind a long geodesic. The synchronous endpoints and ``POST /v1/jobs`` run the
same kinds, on the raw request bytes: validation happens in the worker.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Optional, Protocol

from . import solves

INTERACTIVE, BATCH = "interactive", "batch"
#: transport requests up to this size are closed forms or small LPs (≈ 400 weighted 2-D
#: samples a side, 10 ms); larger ones go to the batch lane
INTERACTIVE_TRANSPORT_BYTES = 32 * 1024


class Executor(Protocol):
    """Where a lane's calls run: the local :class:`~service.workers.SolverPool` or Ray."""

    workers: int

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    async def run(self, fn: Callable[..., Any], *args: Any, on_progress=None, on_start=None, bounded=True,
                  label=None) -> Any: ...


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


def _by_size(raw: bytes) -> str:
    return INTERACTIVE if len(raw) <= INTERACTIVE_TRANSPORT_BYTES else BATCH


def _brenier_lane(raw: bytes) -> str:
    """A grid solve (``method: static``; a small body may ask for a large grid) is batch work; the
    closed form and small LPs go by size. A body that merely mentions the word goes to the batch
    lane too: the lane decides where a request waits, never what it computes."""
    return BATCH if b'"static"' in raw else _by_size(raw)


Progress = Callable[[int, dict], None]


@dataclass(frozen=True)
class Kind:
    """A request for the batch lane is first validated in an interactive worker — a bad one
    is refused at once, however busy the batch lane — which also says what the loop needs to
    dispatch it (:func:`service.solves.inspect`): ``split`` kinds make one worker call per
    part (identify: per horizon), joined by ``join``; ``inputs(info, store)`` are
    more arguments for the worker function, fetched on the loop (simulate: the model its
    ``model_job`` names)."""

    name: str
    lane: Callable[[bytes], str] = lambda raw: BATCH
    split: bool = False
    join: Callable[[dict, list[bytes]], bytes] = lambda info, parts: parts[0]
    inputs: Optional[Callable[[dict, Any], Awaitable[tuple]]] = None

    async def run(
        self,
        raw: bytes,
        lanes: Lanes,
        time_limit: float,
        limits: Any,
        on_progress: Optional[Progress] = None,
        on_start: Optional[Callable[[], None]] = None,
        bounded: bool = True,
        store: Any = None,
    ) -> bytes:
        """The response JSON of the request ``raw``; ``bounded=False`` for accepted work
        (jobs), which the lane's queue bound must not refuse."""
        lane = self.lane(raw)
        executor = lanes[lane]
        info = {"parts": 1}
        if lane == BATCH:
            info = await lanes.interactive.run(solves.inspect, self.name, raw, limits, bounded=bounded,
                                               label=f"{self.name}_validation")
        extra = () if self.inputs is None else await self.inputs(info, store)
        parts = [(j,) for j in range(info["parts"])] if self.split else [()]

        def relay(i: int):
            return None if on_progress is None else (lambda data: on_progress(i, data))

        calls = [
            executor.run(solves.run, self.name, raw, limits, *part, *extra, time_limit,
                         on_progress=relay(i), on_start=on_start, bounded=bounded, label=self.name)
            for i, part in enumerate(parts)
        ]
        if len(calls) == 1:
            return self.join(info, [await calls[0]])
        tasks = [asyncio.ensure_future(c) for c in calls]
        try:
            return self.join(info, await asyncio.gather(*tasks))
        except BaseException:
            for t in tasks:  # one part failed or the whole was cancelled: stop the others
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            raise


async def _simulate_inputs(info: dict, store) -> tuple:
    """The identify result ``model_job`` names (parsed and checked in the worker); ``None``
    for a request carrying its model."""
    from ocp.errors import DomainError

    job_id = info.get("model_job")
    if job_id is None:
        return (None,)
    rec = await store.get(job_id)
    if rec is None or rec.kind != "identify":
        raise DomainError(f"no identify job {job_id} (unknown, expired, or of another kind)", ("model_job",))
    if rec.state != "succeeded":
        raise DomainError(f"identify job {job_id} is {rec.state}: it has no model to simulate"
                          + (" yet" if rec.state in ("queued", "running") else ""), ("model_job",))
    return (await store.result(job_id),)


def _identify_join(info: dict, parts: list[bytes]) -> bytes:
    return b'{"grid":' + info["grid"] + b',"horizons":[' + b",".join(parts) + b"]}"


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("wasserstein", lane=_by_size),
        Kind("brenier_map", lane=_brenier_lane),
        Kind("density_feedback", lane=lambda raw: INTERACTIVE),
        Kind("refine", lane=lambda raw: INTERACTIVE),
        Kind("covariance_steering"),
        Kind("geodesic"),
        Kind("identify", split=True, join=_identify_join),
        Kind("propagate"),
        Kind("simulate", inputs=_simulate_inputs),
    )
}
