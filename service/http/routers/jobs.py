"""Jobs: any solve in the background, durable, cancellable (``POST /v1/jobs`` and friends)."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BeforeValidator

from models.encoding import ArrayEncoding
from service.endpoints import ENDPOINTS, Endpoint, Example
from service.http.problem_details import Problem, problem_response
from service.http.routers import ARRAYS_PARAMETER, array_encoding, json_response, request_body
from service.jobs.manager import JobManager, KeyConflict
from service.jobs.schemas import JobList, JobState, JobStatus
from service.jobs.store import FINAL, SUCCEEDED, StoreUnavailable
from service.runtime.dispatch import parse_job, reencode
from service.runtime.parsing import job_submission

NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": Problem, "description": "No such job (or it has expired)"}}


def _number(value: Any) -> Any:
    """A query number as the schema declares it: pydantic's lax float parsing would take "2 "."""
    if isinstance(value, str) and value != value.strip():
        raise ValueError("a number, without spaces")
    return value


def _manager(request: Request) -> JobManager:
    return request.app.state.jobs


def _status_response(status: JobStatus, code: int, result: bytes | None = None) -> Response:
    body = status.model_dump_json(exclude_none=True).encode()
    if result is not None:
        body = body[:-1] + b',"result":' + result + b"}"
    headers = {"Location": f"/v1/jobs/{status.id}"}
    if status.state.value not in FINAL:
        headers["Retry-After"] = "1"
    return Response(body, status_code=code, media_type="application/json", headers=headers)


def no_such_job(job_id: str) -> JSONResponse:
    """The 404 of every job route (the figure route's too): the job is unknown or has expired."""
    return problem_response(
        404,
        f"no job {job_id} (unknown, or expired after the retention time)",
        type_="urn:densitrack:problem:no-such-job",
    )


async def submit_job(
    request: Request,
    wait: Annotated[
        float | None,
        Query(
            ge=0,
            description="seconds to wait for the job to finish (capped by "
            "the server's max_wait); a finished job answers 200 with "
            "its result",
        ),
        BeforeValidator(_number),
    ] = None,
    idempotency_key: Annotated[
        str | None, Header(max_length=200, description="a retried submission with the same key returns the same job")
    ] = None,
) -> Response:
    """``{"kind", "request", "time_limit"?}`` with ``request`` the body of that kind's endpoint
    → 202, ``Location: /v1/jobs/{id}``. States: queued, running, then succeeded, failed,
    cancelled or timed_out."""
    jobs = _manager(request)
    settings = request.app.state.settings
    # validated in an interactive worker, like every request body
    kind, body, time_limit = await request.app.state.lanes.interactive.run(
        parse_job, await request.body(), settings.limits, request.app.state.job_requests, label="job_validation"
    )
    try:
        rec, new = await jobs.submit(kind, body, time_limit, idempotency_key)
    except KeyConflict as exc:
        return problem_response(409, str(exc), type_="urn:densitrack:problem:idempotency-conflict")
    code = 202 if new else 200
    if wait:
        await jobs.wait(rec.id, min(wait, request.app.state.settings.max_wait))
        rec = await jobs.get(rec.id) or rec
    status = jobs.status(rec)
    if status.state.value in FINAL:
        result = await jobs.store.result(rec.id) if status.state.value == SUCCEEDED and wait else None
        return _status_response(status, 200, result)
    return _status_response(status, code)


async def list_jobs(
    request: Request,
    state: JobState | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    before: Annotated[
        str | None, Query(pattern=r"^[0-9]{1,18}$", description="the `next` cursor of the previous page")
    ] = None,
) -> JobList:
    jobs = _manager(request)
    records = await jobs.store.page(
        None if state is None else state.value, None if before is None else int(before), limit + 1
    )
    more = len(records) > limit
    records = records[:limit]
    return JobList(items=[jobs.status(r) for r in records], next=str(records[-1].seq) if more else None)


async def get_job(
    job_id: str,
    request: Request,
    wait: Annotated[
        float | None,
        Query(
            ge=0,
            description="seconds to wait for the job to finish before answering (long polling; capped by max_wait)",
        ),
        BeforeValidator(_number),
    ] = None,
) -> Response:
    jobs = _manager(request)
    if wait:
        await jobs.wait(job_id, min(wait, request.app.state.settings.max_wait))
    rec = await jobs.get(job_id)
    if rec is None:
        return no_such_job(job_id)
    return _status_response(jobs.status(rec), 200)


async def get_job_result(job_id: str, request: Request) -> Response:
    jobs = _manager(request)
    rec = await jobs.get(job_id)
    if rec is None:
        return no_such_job(job_id)
    status = jobs.status(rec)
    if status.state.value != SUCCEEDED:
        why = f": {status.error.detail}" if status.error is not None else ""
        return problem_response(
            409,
            f"job {job_id} is {status.state.value}, it has no result{why}",
            type_="urn:densitrack:problem:no-result",
            headers={"Retry-After": "1"} if status.state.value not in FINAL else None,
        )
    arrays = array_encoding(request)
    result = await jobs.store.result(job_id)
    endpoint = request.app.state.endpoints.get(rec.kind)
    if arrays is not ArrayEncoding.json and endpoint is not None:  # stored as JSON lists: encoded in a worker
        result = await request.app.state.lanes.interactive.run(
            reencode, endpoint, result, arrays, label="result_encoding"
        )
    assert result is not None  # a succeeded job keeps its result until it expires
    return await json_response(request, result)


async def cancel_job(job_id: str, request: Request) -> Response:
    """A queued job is cancelled at once; a running one is stopped within a second (its
    worker is killed if the solver does not stop by itself)."""
    jobs = _manager(request)
    rec = await jobs.get(job_id)
    if rec is None:
        return no_such_job(job_id)
    if not await jobs.cancel(job_id):
        return problem_response(
            409, f"job {job_id} has already finished ({rec.state})", type_="urn:densitrack:problem:job-finished"
        )
    return _status_response(jobs.status(await jobs.get(job_id) or rec), 200)


#: seconds between two looks at a running job's progress; a comment keeps idle streams open
EVENT_INTERVAL, KEEP_ALIVE = 0.5, 15.0


async def job_events(job_id: str, request: Request) -> Response:
    """Server-sent events: ``data: <JobStatus JSON>`` whenever the job's state or progress
    changes (at most every half second), the last one with its final state; then the stream
    ends. A job that has finished already gives that one event."""
    jobs = _manager(request)
    if await jobs.get(job_id) is None:
        return no_such_job(job_id)

    async def stream():
        last, quiet = None, 0.0
        while True:
            try:
                rec = await jobs.get(job_id)
            except StoreUnavailable:  # the stream has begun: it can only end (the client reconnects)
                return
            if rec is None:  # expired while we watched
                return
            status = jobs.status(rec)
            data = status.model_dump_json(exclude_none=True)
            if data != last:
                yield f"data: {data}\n\n".encode()
                last, quiet = data, 0.0
            elif quiet >= KEEP_ALIVE:
                yield b": keep-alive\n\n"
                quiet = 0.0
            if status.state.value in FINAL or await request.is_disconnected():
                return
            t0 = time.monotonic()
            try:
                await jobs.wait(job_id, EVENT_INTERVAL)
            except StoreUnavailable:
                return
            quiet += time.monotonic() - t0

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )


def result_schemas(endpoints: dict[str, Endpoint]) -> list[dict]:
    """The responses a job's result can be, by reference, those with the most required fields first:
    a client trying them in order (as generated clients parse a union) meets the right one before
    any whose required fields are a subset of its own (a Brenier map has W₂'s three, and more)."""
    models = sorted(
        {model for ep in endpoints.values() for model in ep.responses},
        key=lambda model: (-sum(f.is_required() for f in model.model_fields.values()), model.__name__),
    )
    return [{"$ref": f"#/components/schemas/{model.__name__}"} for model in models]


def router(endpoints: dict[str, Endpoint]) -> APIRouter:
    """The jobs API for the kinds of ``endpoints``: submissions validated as their requests, results
    declared as their responses."""
    submission = job_submission({kind: ep.request for kind, ep in endpoints.items()})
    results = result_schemas(endpoints)
    r = APIRouter(prefix="/v1/jobs", tags=["jobs"])
    r.add_api_route(
        "",
        submit_job,
        methods=["POST"],
        name="submit_job",
        summary="Submit a solve of any kind as a job",
        status_code=202,
        response_model=JobStatus,
        responses={
            200: {
                "model": JobStatus,
                "description": "Finished within `wait` (the result inline), or the job an "
                "Idempotency-Key already names",
            },
            409: {"model": Problem, "description": "The Idempotency-Key names a job with a different request"},
            413: {"model": Problem, "description": "Request over a server limit"},
            422: {"model": Problem, "description": "Invalid request"},
            503: {"model": Problem, "description": "Too many jobs queued; retry after the given delay"},
        },
        openapi_extra=request_body(submission, _job_examples()),
    )
    r.add_api_route(
        "",
        list_jobs,
        methods=["GET"],
        name="list_jobs",
        summary="List jobs, newest first",
        response_model_exclude_none=True,
    )
    r.add_api_route(
        "/{job_id}",
        get_job,
        methods=["GET"],
        name="get_job",
        summary="A job's state and progress",
        response_model=JobStatus,
        responses=NOT_FOUND,
    )
    r.add_api_route(
        "/{job_id}/result",
        get_job_result,
        methods=["GET"],
        name="get_job_result",
        summary="The result of a succeeded job",
        responses={
            200: {
                "content": {"application/json": {"schema": {"anyOf": results}}},
                "description": "The response body the kind's endpoint would have given (the job's `kind` says which)",
            },
            409: {"model": Problem, "description": "The job has not succeeded (yet)"},
            **NOT_FOUND,
        },
        response_class=Response,
        openapi_extra={"parameters": [ARRAYS_PARAMETER]},
    )
    r.add_api_route(
        "/{job_id}/events",
        job_events,
        methods=["GET"],
        name="job_events",
        summary="A job's progress as server-sent events, until it finishes",
        responses={
            200: {
                # each event (OpenAPI 3.2's itemSchema for sequential media): data is a JobStatus as JSON
                "content": {
                    "text/event-stream": {
                        "itemSchema": {
                            "type": "object",
                            "required": ["data"],
                            "properties": {
                                "data": {
                                    "type": "string",
                                    "contentMediaType": "application/json",
                                    "contentSchema": {"$ref": "#/components/schemas/JobStatus"},
                                }
                            },
                        }
                    }
                },
                "description": "`data: {JobStatus}` events; the last carries the final state",
            },
            **NOT_FOUND,
        },
        response_class=StreamingResponse,
    )
    r.add_api_route(
        "/{job_id}",
        cancel_job,
        methods=["DELETE"],
        name="cancel_job",
        summary="Cancel a job",
        response_model=JobStatus,
        responses={409: {"model": Problem, "description": "The job has already finished"}, **NOT_FOUND},
    )
    return r


def _job_examples() -> dict[str, Example]:
    """Examples of ``POST /v1/jobs``: three endpoints' own first examples, as jobs."""

    def first(kind: str) -> dict:
        return next(iter(ENDPOINTS[kind].examples.values()))["value"]

    return {
        "geodesic": Example(
            summary="A geodesic between two Gaussians as a job",
            value={
                "kind": "geodesic",
                "request": ENDPOINTS["geodesic"].examples["gaussians_2d"]["value"],
                "time_limit": 600,
            },
        ),
        "identify": Example(
            summary="Identify a model from three observations as a job",
            value={"kind": "identify", "request": first("identify")},
        ),
        "wasserstein": Example(
            summary="Even a closed form can run as a job",
            value={"kind": "wasserstein", "request": first("wasserstein")},
        ),
    }
