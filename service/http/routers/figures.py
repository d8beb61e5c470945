"""A job's result as a picture: ``GET /v1/jobs/{id}/figure`` (PNG or SVG).

The figure is drawn by :func:`service.figures.render` in a quick-lane worker, never on the event
loop, within ``figure_time_limit`` (past it the worker is stopped and the answer is 503), and kept
in a per-process cache of ``figure_cache_bytes`` (a succeeded job's result never changes; an
expired job's figure is not served, because the job is looked up first). Two requests for the
same figure while it is being drawn share one drawing.
"""

import asyncio
from collections import OrderedDict
from enum import StrEnum
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response

from service.figures import FORMATS, KINDS, render
from service.http.problem_details import Problem, problem_response
from service.http.routers.jobs import NOT_FOUND, no_such_job
from service.jobs.store import FINAL, SUCCEEDED
from service.settings import Settings


class FigureFormat(StrEnum):
    png = "png"
    svg = "svg"


class FigureCache:
    """Figures by (job, format, width, height), least recently used dropped beyond ``capacity``
    bytes; and the drawings under way, so that one key is drawn once at a time."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.size = 0
        self._items: OrderedDict[tuple, bytes] = OrderedDict()
        self.drawing: dict[tuple, asyncio.Future[bytes]] = {}

    def get(self, key: tuple) -> bytes | None:
        data = self._items.get(key)
        if data is not None:
            self._items.move_to_end(key)
        return data

    def put(self, key: tuple, data: bytes) -> None:
        if len(data) > self.capacity or key in self._items:
            return
        self._items[key] = data
        self.size += len(data)
        while self.size > self.capacity:
            _, old = self._items.popitem(last=False)
            self.size -= len(old)


def _cache(request: Request) -> FigureCache:
    state = request.app.state
    if getattr(state, "figures", None) is None:
        state.figures = FigureCache(state.settings.figure_cache_bytes)
    return state.figures


async def _draw(request: Request, key: tuple, kind: str, job_id: str) -> bytes:
    cache = _cache(request)
    pending = cache.drawing.get(key)
    if pending is not None:
        return await asyncio.shield(pending)
    future: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()
    cache.drawing[key] = future
    try:
        store, settings = request.app.state.jobs.store, request.app.state.settings
        job_request, result = await store.request(job_id), await store.result(job_id)
        if job_request is None or result is None:
            raise LookupError(job_id)
        _, fmt, width, height = key
        data = await asyncio.wait_for(
            request.app.state.lanes.quick.run(render, kind, job_request, result, fmt, width, height, label="figure"),
            settings.figure_time_limit,
        )
        cache.put(key, data)
        future.set_result(data)
        return data
    except BaseException as exc:
        future.set_exception(exc)
        future.exception()  # retrieved: a drawing nobody else waited for does not warn
        raise
    finally:
        del cache.drawing[key]


#: the figure's bytes for a client that takes any binary and no image type (generated clients:
#: openapi-python-client reads ``application/octet-stream`` as a file, ``image/*`` not at all)
OCTET_STREAM = "application/octet-stream"


def _media_type(request: Request, image: str) -> str:
    """``image`` (the format's type), unless the request accepts octet-stream and no image type."""
    accept = request.headers.get("accept", "")
    if OCTET_STREAM in accept and "image/" not in accept:
        return OCTET_STREAM
    return image


def router(settings: Settings) -> APIRouter:
    side = settings.max_figure_side

    async def job_figure(
        job_id: str,
        request: Request,
        format: FigureFormat = FigureFormat.png,
        width: Annotated[int, Query(ge=100, le=side, description="pixels")] = 800,
        height: Annotated[int, Query(ge=100, le=side, description="pixels")] = 600,
    ) -> Response:
        """A picture of a succeeded job's result: the densities, paths, maps or ellipses it holds,
        with the grid's coordinates on the axes and the W² or cost in the title."""
        jobs = request.app.state.jobs
        rec = await jobs.get(job_id)
        if rec is None:
            return no_such_job(job_id)
        if rec.kind not in KINDS:
            return problem_response(
                422,
                f"jobs of kind {rec.kind!r} have no figure; these kinds do: {', '.join(KINDS)}",
                type_="urn:densitrack:problem:no-figure",
            )
        status = jobs.status(rec)
        if status.state.value != SUCCEEDED:
            return problem_response(
                409,
                f"job {job_id} is {status.state.value}; a figure needs a succeeded job",
                type_="urn:densitrack:problem:no-result",
                headers={"Retry-After": "1"} if status.state.value not in FINAL else None,
            )
        key = (job_id, format.value, width, height)
        data = _cache(request).get(key)
        if data is None:
            try:
                data = await _draw(request, key, rec.kind, job_id)
            except LookupError:
                return problem_response(
                    410, f"job {job_id}'s result has been deleted", type_="urn:densitrack:problem:result-gone"
                )
            except TimeoutError:
                return problem_response(
                    503,
                    f"the figure took longer than figure_time_limit = {settings.figure_time_limit:g} s to draw",
                    type_="urn:densitrack:problem:figure-timeout",
                )
        return Response(
            data,
            media_type=_media_type(request, FORMATS[format.value]),
            headers={
                "Cache-Control": "private, max-age=3600",
                "Content-Disposition": f'inline; filename="{job_id}.{format.value}"',
            },
        )

    responses: dict[int | str, dict[str, Any]] = {
        200: {
            # binary: generated clients make the operation and give the bytes as a file
            "content": {
                m: {"schema": {"type": "string", "format": "binary"}}
                for m in ("image/png", "image/svg+xml", OCTET_STREAM)
            },
            "description": "The figure, PNG or SVG as `format` asks; the same bytes as application/octet-stream "
            "to a request that accepts that and no image type",
        },
        **NOT_FOUND,
        409: {"model": Problem, "description": "The job has not succeeded (yet)"},
        410: {"model": Problem, "description": "The job's result has been deleted"},
        422: {
            "model": Problem,
            "description": "A kind without a figure (the detail lists those with one), or a bad parameter",
        },
        503: {"model": Problem, "description": "The figure took longer than the server's figure_time_limit"},
    }
    r = APIRouter(prefix="/v1/jobs", tags=["jobs"])
    r.add_api_route(
        "/{job_id}/figure",
        job_figure,
        methods=["GET"],
        name="job_figure",
        summary="A figure of a succeeded job's result",
        response_class=Response,
        responses=responses,
    )
    return r
