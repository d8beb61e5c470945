"""The ASGI application: ``service.app:app``, built by :func:`create_app`."""

from __future__ import annotations

import gc
import inspect
import logging
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

from models.arrays import ENCODED_ARRAY_SCHEMA
from models.encoding import ArrayEncoding
from service import __version__
from service.endpoints import ENDPOINTS, Endpoint
from service.http import auth
from service.http import problem_details as problems
from service.http.metrics import Metrics, RequestMetrics
from service.http.middleware import BodyLimit
from service.http.problem_details import PROBLEM_MEDIA_TYPE
from service.http.routers import add_body_schemas, figures, jobs, ops, solves, ui
from service.jobs.manager import JobManager
from service.jobs.store import open_store
from service.logs import RequestIds
from service.runtime.cores import CoreShare
from service.runtime.dispatch import Executor, Lanes
from service.runtime.pool import SolverPool
from service.settings import Settings

DESCRIPTION = """\
Optimal transport and optimal control for distributional observations (Halder &
Bhattacharya, *Geodesic Density Tracking with Applications to Data Driven Modeling*):
Wasserstein distances and Brenier maps, density feedback for linear systems (Problem 1.1),
data-driven models along Wasserstein geodesics (Problem 1.2) and model refinement (Problem 1.3).

Every error is `application/problem+json` (RFC 9457).
"""

TAGS = [
    {"name": "transport", "description": "Wasserstein distances, Brenier maps, geodesics"},
    {"name": "control", "description": "Feedback that steers densities (Problem 1.1)"},
    {"name": "models", "description": "Data-driven modelling and model refinement (Problems 1.2, 1.3)"},
    {"name": "jobs", "description": "Any solve in the background: durable, with progress, cancellable"},
    {"name": "operations", "description": "Health, readiness, metrics"},
]


def _operation_id(route: APIRoute) -> str:
    return route.name


def _openapi(app: FastAPI):
    """The generated schema, with error responses declared as ``application/problem+json``."""

    def build():
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
            tags=TAGS,
            separate_input_output_schemas=False,
        )
        add_body_schemas(schema)
        problem = {"$ref": "#/components/schemas/Problem"}
        for path in schema["paths"].values():
            for op in path.values():
                for status, response in op.get("responses", {}).items():
                    content = response.get("content", {})
                    if status[0] in "45" and "application/json" in content:
                        content[PROBLEM_MEDIA_TYPE] = content.pop("application/json")
                    if status == "422":  # FastAPI's own parameter errors are sent as problems too
                        response["description"] = "Invalid input, or input for which no solution exists"
                        content[PROBLEM_MEDIA_TYPE] = {"schema": problem}
        components = schema["components"]["schemas"]
        components["EncodedArray"] = ENCODED_ARRAY_SCHEMA
        components["ArrayEncoding"] = {
            "type": "string",
            "enum": [e.value for e in ArrayEncoding],
            "title": "ArrayEncoding",
            "default": ArrayEncoding.json.value,
        }
        for unused in ("HTTPValidationError", "ValidationError"):
            components.pop(unused, None)
        # a job's kind is one of the registry's, and its inline result that kind's response
        endpoints = app.state.endpoints
        components["JobKind"] = {
            "type": "string",
            "enum": list(endpoints),
            "title": "JobKind",
            "description": "The solve kind: the operation id of its endpoint",
        }
        status = components["JobStatus"]["properties"]
        status["kind"] = {"$ref": "#/components/schemas/JobKind"}
        status["result"] = {
            "anyOf": [*jobs.result_schemas(endpoints), {"type": "null"}],
            "description": status["result"].get("description", ""),
        }
        app.openapi_schema = schema
        return schema

    return build


def _lanes(settings: Settings) -> Lanes:
    """The interactive and quick lanes are always local worker processes; the batch lane local
    ones or Ray."""
    # the quick and batch lanes' running solves share the cores (service.runtime.cores); every
    # worker starts with as many threads as one solve may take (one zygote forks them all)
    cores = CoreShare(settings.solve_threads)
    common: dict[str, Any] = {
        "blas_threads": settings.solve_threads,
        "max_pending": settings.max_pending_solves,
        "cancel_grace": settings.cancel_grace,
        "start_method": settings.worker_start,
    }
    # interactive calls are short closed forms: recycling (a 1.4 s start on a busy CPU every
    # few seconds under load) would cost more than any leak it bounds
    interactive = SolverPool(
        settings.interactive_workers, name="interactive", pipeline=32, warm=False, call_threads=1, **common
    )
    quick = SolverPool(
        settings.quick_workers,
        name="quick",
        nice=settings.quick_nice,
        max_tasks=settings.worker_max_tasks,
        cores=cores,
        **common,
    )
    batch: Executor
    if settings.executor == "ray":
        from service.runtime.ray_executor import RayExecutor

        batch = RayExecutor(
            settings.ray_address,
            settings.ray_task_cpus,
            settings.workers,
            blas_threads=settings.blas_threads or max(1, int(settings.ray_task_cpus)),
            max_pending=settings.max_pending_solves,
        )
    else:
        batch = SolverPool(
            settings.workers,
            name="batch",
            nice=settings.batch_nice,
            max_tasks=settings.worker_max_tasks,
            cores=cores,
            **common,
        )
    return Lanes(
        interactive=interactive,
        quick=quick,
        batch=batch,
        inline_cost=settings.inline_cost,
        quick_cost=settings.quick_cost,
        max_sync_wait=settings.max_sync_wait,
    )


def create_app(settings: Settings | None = None, endpoints: dict[str, Endpoint] | None = None) -> FastAPI:
    """The service for ``settings`` (default: from the environment) serving ``endpoints`` (default:
    the registry, :data:`service.endpoints.ENDPOINTS`)."""
    settings = settings or Settings()
    endpoints = dict(ENDPOINTS if endpoints is None else endpoints)
    lanes = _lanes(settings)
    job_manager = JobManager(
        open_store(settings.jobs_url, settings.jobs_db, settings.jobs_pool_size, settings.jobs_password_file),
        lanes,
        settings,
        concurrency=lanes.batch.workers,
        endpoints=endpoints,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        lanes.begin()  # in the background: /readyz says what is still warming
        try:
            await job_manager.start()
            # what exists now (routes, schemas, models) lives as long as the service: keep it
            # out of the cyclic collector's sweeps, which otherwise pause a busy loop
            gc.collect()
            gc.freeze()
            # and collect young objects less often: a request's garbage is freed by reference
            # counting; cycles (exceptions and their tracebacks) are rare
            gc.set_threshold(20_000, 20, 20)
            try:
                yield
            finally:
                await job_manager.close()
        finally:
            await lanes.close()

    extra: dict[str, Any] = {}
    if "telemetry" in inspect.signature(FastAPI).parameters:  # FastAPI ≥ 0.16x: native OpenTelemetry
        on = settings.opentelemetry
        extra["telemetry"] = {"tracing": on, "metrics": on, "logs": on}
    app = FastAPI(
        **extra,
        title="densitrack",
        version=__version__,
        description=DESCRIPTION,
        docs_url=None,
        redoc_url=None,
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
        separate_input_output_schemas=False,
    )
    app.state.settings = settings
    app.state.lanes = lanes
    app.state.jobs = job_manager
    app.state.endpoints = endpoints
    #: kind → request model, what a job submission is validated against
    app.state.job_requests = {kind: ep.request for kind, ep in endpoints.items()}
    problems.install(app)
    guarded: list[Any] = []
    auth_errors: dict[int | str, dict[str, Any]] = {}
    if settings.api_keys_file is not None:
        guarded, auth_errors = [Depends(auth.require_key(auth.read_keys(settings.api_keys_file)))], auth.ERRORS
    for router in (solves.router(endpoints.values()), jobs.router(endpoints), figures.router(settings)):
        app.include_router(router, dependencies=guarded, responses=auth_errors)
    app.include_router(ops.router)
    app.include_router(ui.router)
    app.mount(ops.STATIC, StaticFiles(directory=Path(__file__).parent / "static" / "vendor"), name="static")
    app.state.metrics = Metrics(lanes, job_manager)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Content-Type", "Authorization", "Idempotency-Key", "Accept-Encoding"],
            expose_headers=["Location", "Retry-After", "X-Request-ID"],
            max_age=600,
        )
    app.add_middleware(BodyLimit, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(RequestMetrics, metrics=app.state.metrics)  # counts 413s too
    app.add_middleware(RequestIds)  # outermost: every log line of a request carries its id
    app.openapi = _openapi(app)  # type: ignore[method-assign]  # FastAPI's documented way to customise it
    logging.getLogger("densitrack").setLevel(settings.log_level.upper())
    return app


app = create_app()
