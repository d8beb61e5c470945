"""Operations: liveness, readiness, offline API docs."""

from typing import Literal

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field

from service import __version__
from service.errors import ServiceUnavailable
from service.http.problem_details import Problem
from service.runtime.calls import solver_versions
from service.runtime.dispatch import LANES


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    status: Literal["ready"] = "ready"
    version: str
    workers: int = Field(description="batch-lane workers (with Ray: the most solves run at once)")
    interactive_workers: int
    executor: Literal["local", "ray"]
    solvers: dict[str, str] = Field(description="versions of the numerical back ends in the workers")
    warming: list[str] = Field(
        default_factory=list,
        description="lanes whose workers are still starting, e.g. 'batch: 1 of 2 workers up' (their solves "
        "wait in their queues until then), with how many starts failed and the last one's reason if any "
        "did ('…; 3 starts failed, the last: batch worker 812 exited while starting (killed by SIGSEGV)'); "
        "empty once every worker is up",
    )


router = APIRouter(tags=["operations"])

STATIC = "/static/vendor"


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health()


@router.get(
    "/readyz",
    summary="Readiness: solver workers answer, the job store is reachable; versions of the solvers",
    responses={503: {"model": Problem, "description": "No solver worker available, or the job store out of reach"}},
)
async def readyz(request: Request) -> Readiness:
    """Runs a call in an interactive worker and a query of the job store, and fails (503) until the
    first interactive worker is up, while a lane has lost every worker, or while the store cannot be
    reached (the detail says which). Lanes whose workers are still starting are listed in ``warming``."""
    lanes = request.app.state.lanes
    await request.app.state.jobs.store.ping()  # StoreUnavailable: a 503 that says where and why
    if lanes.interactive.alive == 0 and not lanes.interactive.started:
        raise ServiceUnavailable(
            f"warming up: no interactive solver worker has started yet ({lanes.interactive.warming})"
        )
    for lane in LANES:
        if lanes[lane].started and lanes[lane].alive == 0:
            raise ServiceUnavailable(f"no {lane} solver worker is alive; they are being restarted")
    versions = await lanes.interactive.run(solver_versions)
    return Readiness(
        version=__version__,
        workers=lanes.batch.workers,
        interactive_workers=lanes.interactive.workers,
        executor=request.app.state.settings.executor,
        solvers=versions,
        warming=lanes.warming,
    )


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={
        200: {
            "content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}},
            "description": "Prometheus text format",
        }
    },
)
async def metrics(request: Request) -> Response:
    """Requests by route and status, latency histograms, solve seconds by kind, per lane the
    queue depth and the workers alive, busy and restarted, jobs by state."""
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/docs", include_in_schema=False)
async def swagger_ui(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url=request.app.openapi_url,
        title="densitrack API",
        swagger_js_url=f"{STATIC}/swagger-ui-bundle.js",
        swagger_css_url=f"{STATIC}/swagger-ui.css",
        swagger_favicon_url=f"{STATIC}/favicon-32x32.png",
        swagger_ui_parameters={"validatorUrl": None},
    )


@router.get("/redoc", include_in_schema=False)
async def redoc(request: Request) -> HTMLResponse:
    return get_redoc_html(
        openapi_url=request.app.openapi_url,
        title="densitrack API",
        redoc_js_url=f"{STATIC}/redoc.standalone.js",
        redoc_favicon_url=f"{STATIC}/favicon-32x32.png",
        with_google_fonts=False,
    )
