"""Where each request runs, and how: the lanes, and the two steps of every solve.

Three lanes, each its own pool of worker processes (or Ray, for the batch lane):

- ``interactive``: validates every request, and solves at once those whose estimated cost
  (:attr:`~service.endpoints.Endpoint.cost`) is at most ``inline_cost`` — closed forms, small LPs;
- ``quick``: solves estimated at most ``quick_cost`` seconds (a 16² geodesic, 100 propagated
  samples): they never queue behind a long solve, and a long one never waits for them;
- ``batch``: everything longer, at low CPU priority.

Step one, :func:`prepare`, runs in an interactive worker: it validates the raw request bytes
(the event loop never parses a solve's JSON) — once; a bad request is refused at once however
busy the other lanes are — estimates the cost and either solves it there or returns the
validated body, pickled, cut into its parallel parts (identify: one per horizon, each holding its
two observations). Step two, :func:`execute`, runs each part in the lane the cost calls for.
A synchronous request whose lane has more estimated work queued than ``max_sync_wait`` seconds
is refused (503, with the wait as Retry-After and the advice to submit a job).
"""

from __future__ import annotations

import asyncio
import json
import math
import pickle
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pydantic import BaseModel, TypeAdapter, ValidationError

from models.encoding import ArrayEncoding, arrays_as
from service.endpoints import Endpoint
from service.errors import Abandoned
from service.runtime.parsing import job_submission, limits_in_force, parse
from service.runtime.pool import SolverPool

INTERACTIVE, QUICK, BATCH = "interactive", "quick", "batch"
LANES = (INTERACTIVE, QUICK, BATCH)


class Executor(Protocol):
    """Where a lane's calls run: the local :class:`~service.runtime.pool.SolverPool` or Ray."""

    workers: int

    async def start(self) -> None: ...

    def begin(self) -> None: ...

    @property
    def warming(self) -> str | None: ...

    @property
    def started(self) -> bool: ...

    @property
    def alive(self) -> int: ...

    async def close(self) -> None: ...

    def backlog(self) -> float: ...

    def idle(self) -> int: ...

    async def run(
        self,
        fn: Callable[..., Any],
        *args: Any,
        on_progress=None,
        on_start=None,
        bounded=True,
        label=None,
        cost: float = 0.0,
    ) -> Any: ...


@dataclass
class Lanes:
    interactive: SolverPool
    quick: Executor
    batch: Executor
    #: solved at once in the validating interactive worker up to this estimated cost, seconds
    inline_cost: float = 0.02
    #: the quick lane takes solves up to this estimated cost, seconds
    quick_cost: float = 3.0
    #: a synchronous request waiting for more estimated work than this is refused (503)
    max_sync_wait: float = 60.0
    _bringing_up: asyncio.Task | None = field(default=None, init=False, repr=False)

    def __getitem__(self, lane: str) -> Executor:
        return getattr(self, lane)

    def for_cost(self, cost: float) -> str:
        return QUICK if cost <= self.quick_cost else BATCH

    def begin(self) -> None:
        """Start the lanes in the background: the interactive lane first (its first worker is what
        ``/readyz`` needs), then the others, so that they do not compete for the CPU with it."""
        if self._bringing_up is None:
            self.interactive.begin()
            self._bringing_up = asyncio.create_task(self._bring_up())

    async def _bring_up(self) -> None:
        await self.interactive.first_ready()
        for lane in (QUICK, BATCH):
            self[lane].begin()

    async def start(self) -> None:
        """Start every lane and wait until all their workers are up."""
        self.begin()
        assert self._bringing_up is not None
        await self._bringing_up
        await asyncio.gather(*(self[lane].start() for lane in LANES))

    @property
    def warming(self) -> list[str]:
        """The lanes whose workers are still starting (for ``/readyz``)."""
        return [w for w in (self[lane].warming for lane in LANES) if w is not None]

    async def close(self) -> None:
        if self._bringing_up is not None:
            self._bringing_up.cancel()
            self._bringing_up = None
        await asyncio.gather(*(self[lane].close() for lane in LANES), return_exceptions=True)


# -- in the interactive worker -----------------------------------------------------------------


@dataclass
class Prepared:
    """A validated request not solved yet: its parts pickled for the lane that ``cost`` (seconds,
    per part) calls for, the frame their JSON is joined in, and the key of the inputs the loop
    must fetch."""

    cost: float
    parts: list[bytes] = field(default_factory=list)
    frame: tuple[bytes, bytes, bytes] = (b"", b"", b"")
    key: Any = None


def _join(frame: tuple[bytes, bytes, bytes], parts: list[bytes]) -> bytes:
    prefix, separator, suffix = frame
    return prefix + separator.join(parts) + suffix


def prepare(
    ep: Endpoint,
    raw: bytes,
    limits: Any,
    inline_cost: float,
    time_limit: float,
    arrays: ArrayEncoding = ArrayEncoding.json,
) -> bytes | Prepared:
    """Validate ``raw`` as ``ep``'s request; solve it here if it is cheap (the response JSON, its
    grid arrays written as ``arrays`` says), else cut it into parts."""
    with limits_in_force(limits), arrays_as(arrays):
        body = parse(ep.request, raw)
        parts = ep.split.parts(body) if ep.split is not None else [body]
        frame = ep.split.frame(body) if ep.split is not None else (b"", b"", b"")
        key = ep.inputs.key(body) if ep.inputs is not None else None
        cost = float(ep.cost(body))
        if key is None and cost * len(parts) <= inline_cost:
            extra = () if ep.inputs is None else (None,)
            return _join(frame, [ep.solve(p, *extra, time_limit) for p in parts])
    return Prepared(
        cost, parts=[pickle.dumps(p, protocol=pickle.HIGHEST_PROTOCOL) for p in parts], frame=frame, key=key
    )


def parse_job(raw: bytes, limits: Any, requests: dict[str, Any]) -> tuple[str, bytes, float | None]:
    """A ``POST /v1/jobs`` body (kinds: ``requests``, kind → request model): its kind, its request
    as normalised JSON, its time limit."""
    with limits_in_force(limits):
        job = parse(job_submission(requests), raw)
    return job.kind, job.request.model_dump_json().encode(), job.time_limit


# -- in the lane's worker ----------------------------------------------------------------------


def execute(ep: Endpoint, part: bytes, limits: Any, arrays: ArrayEncoding, *args: Any) -> bytes:
    """The response JSON of one part prepared by :func:`prepare`; ``args``: the inputs, then the
    time limit."""
    with limits_in_force(limits), arrays_as(arrays):
        return ep.solve(pickle.loads(part), *args)


def reencode(ep: Endpoint, result: bytes, arrays: ArrayEncoding) -> bytes:
    """A stored response of ``ep`` with its grid arrays written as ``arrays`` says.

    A split endpoint's answer is re-encoded a part at a time (each item of its list of parts,
    identify's horizons, validated and written alone, then dropped): validated whole, a 160 MB
    identify-on-samples result (9 horizons of 10 000 points in 30-D) took 1.5 GB beyond the
    worker's own."""
    with arrays_as(arrays):
        if ep.split is not None:
            return _reencode_by_parts(ep, json.loads(result))
        if not ep.alternatives:
            return ep.response.model_validate_json(result).model_dump_json().encode()
        adapter = TypeAdapter(ep.response_type)
        return adapter.dump_json(adapter.validate_json(result))


def _reencode_by_parts(ep: Endpoint, data: dict) -> bytes:
    """The response whose fields besides its list of parts validate (the first of ``ep.responses``
    that does), its parts validated one by one."""
    for model in ep.responses:
        name, item = _parts_field(model)
        try:
            head = model.model_validate({**data, name: []})
        except ValidationError:
            continue
        parts = data.pop(name)
        written = []
        for k in range(len(parts)):
            written.append(item.model_validate(parts[k]).model_dump_json().encode())
            parts[k] = None
        empty = f'"{name}":[]'.encode()
        prefix, found, suffix = head.model_dump_json().encode().partition(empty)
        assert found, (model.__name__, name)
        return prefix + f'"{name}":['.encode() + b",".join(written) + b"]" + suffix
    raise ValueError(f"the stored result is none of {[m.__name__ for m in ep.responses]}")


def _parts_field(model: type[BaseModel]) -> tuple[str, type[BaseModel]]:
    """The field of ``model`` that is a list of models (a split endpoint's parts) and its item type."""
    for name, info in model.model_fields.items():
        args = getattr(info.annotation, "__args__", ())
        if getattr(info.annotation, "__origin__", None) is list and args and issubclass(args[0], BaseModel):
            return name, args[0]
    raise TypeError(f"{model.__name__} has no list of parts")


# -- on the event loop -------------------------------------------------------------------------

#: ``(part, parts, data)``: a solver's report for one of the request's parts; ``data`` None when
#: that part has finished
Progress = Callable[[int, int, "dict | None"], None]


async def dispatch(
    ep: Endpoint,
    raw: bytes,
    lanes: Lanes,
    time_limit: float,
    limits: Any,
    on_progress: Progress | None = None,
    on_start: Callable[[], None] | None = None,
    bounded: bool = True,
    store: Any = None,
    arrays: ArrayEncoding = ArrayEncoding.json,
    abandoned: Callable[[], Awaitable[None]] | None = None,
) -> bytes:
    """The response JSON of the request ``raw`` to ``ep``, grid arrays as ``arrays`` says.
    ``bounded=False`` for accepted work (jobs): neither the lanes' queue bounds nor
    ``max_sync_wait`` refuse it. ``abandoned()`` returns when nobody waits for the answer any
    more (the client disconnected): the lane's calls are then cancelled, which frees their
    workers, and :class:`Abandoned` is raised. It is watched only for work sent to a lane: an
    inline solve is over before a disconnect could matter."""

    def label(prep: Any) -> str:
        return ep.kind if isinstance(prep, bytes) else f"{ep.kind}_validation"

    prep: bytes | Prepared = await lanes.interactive.run(
        prepare,
        ep,
        raw,
        limits,
        lanes.inline_cost,
        time_limit,
        arrays,
        bounded=bounded,
        label=label,
        cost=lanes.inline_cost,
    )
    if isinstance(prep, bytes):  # solved in the validating worker
        if on_start is not None:
            on_start()
        return prep
    extra = () if ep.inputs is None else await ep.inputs.fetch(prep.key, store)
    # by the whole request's work: a split one that is long in sum runs its parts in parallel
    lane = lanes.for_cost(prep.cost * len(prep.parts))
    if lane == QUICK and lanes.quick.idle() == 0 and lanes.batch.idle() > 0:
        lane = BATCH  # the quick worker is taken (an estimate can be short): an idle batch worker is quicker
    executor = lanes[lane]
    if bounded:
        from service.runtime.pool import Busy  # HTTP-side: workers import this module without FastAPI

        wait = executor.backlog()
        if wait > lanes.max_sync_wait:
            raise Busy(
                f"about {wait:.0f} s of solves are queued ahead of this request in the {lane} lane "
                f"(more than the server's max_sync_wait of {lanes.max_sync_wait:g} s); retry later, or "
                "submit it as a job (POST /v1/jobs) and poll it",
                retry_after=max(1, math.ceil(wait)),
            )

    parts = len(prep.parts)

    def relay(i: int):
        return None if on_progress is None else (lambda data: on_progress(i, parts, data))

    async def part_done(i: int, call: Awaitable[bytes]) -> bytes:
        out = await call
        if on_progress is not None:
            on_progress(i, parts, None)  # this part is finished
        return out

    calls = [
        executor.run(
            execute,
            ep,
            part,
            limits,
            arrays,
            *extra,
            time_limit,
            on_progress=relay(i),
            on_start=on_start,
            bounded=bounded,
            label=ep.kind,
            cost=prep.cost,
        )
        for i, part in enumerate(prep.parts)
    ]
    tasks = [asyncio.ensure_future(part_done(i, c)) for i, c in enumerate(calls)]
    together: asyncio.Future[list[bytes]] = asyncio.gather(*tasks)
    watcher = asyncio.ensure_future(abandoned()) if abandoned is not None else None
    try:
        if watcher is not None:
            waited: set[asyncio.Future[Any]] = {together, watcher}
            await asyncio.wait(waited, return_when=asyncio.FIRST_COMPLETED)
            if not together.done():
                raise Abandoned(f"the client of a {ep.kind} request left before its answer")
        return _join(prep.frame, list(await together))
    except BaseException:
        for t in tasks:  # one part failed, the client left, or the whole was cancelled: stop the others
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if together.done() and not together.cancelled():
            together.exception()  # retrieved: it is the one being raised, or a sibling's
        raise
    finally:
        if watcher is not None:
            watcher.cancel()
