"""Prometheus metrics: requests by route and status, latency, solve time by kind, the
worker lanes (queue depth, workers alive and busy, restarts), jobs by state.

Each app has its own registry, so apps built side by side (tests) do not share counters.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from service.runtime.dispatch import LANES

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)


def _reader(executor: Any, attribute: str) -> Callable[[], float]:
    """A gauge's reading of ``executor.attribute`` (a value, or a method to call)."""

    def read() -> float:
        value = getattr(executor, attribute)
        return float(value() if callable(value) else value)

    return read


class Metrics:
    def __init__(self, lanes, jobs) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "densitrack_http_requests",
            "HTTP requests by route template, method and status",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "densitrack_http_request_duration_seconds",
            "HTTP request latency by route template",
            ["route", "method"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.solve = Histogram(
            "densitrack_solve_seconds",
            "Wall time of solves in worker processes, by kind and outcome",
            ["kind", "outcome"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.jobs_finished = Counter(
            "densitrack_jobs_finished",
            "Jobs finished, by kind and final state",
            ["kind", "state"],
            registry=self.registry,
        )
        self.job_seconds = Histogram(
            "densitrack_job_run_seconds",
            "Running time of finished jobs, by kind",
            ["kind"],
            buckets=(*LATENCY_BUCKETS, 300, 900, 3600),
            registry=self.registry,
        )
        depth = Gauge(
            "densitrack_solver_queue_depth", "Solves waiting for a worker, by lane", ["lane"], registry=self.registry
        )
        alive = Gauge(
            "densitrack_solver_workers_alive",
            "Solver worker processes alive, by lane",
            ["lane"],
            registry=self.registry,
        )
        busy = Gauge(
            "densitrack_solver_workers_busy", "Solver workers running a task, by lane", ["lane"], registry=self.registry
        )
        restarts = Gauge(
            "densitrack_solver_worker_restarts",
            "Solver workers replaced after dying on their own, since start, by lane",
            ["lane"],
            registry=self.registry,
        )
        for lane in LANES:
            executor: Any = lanes[lane]
            depth.labels(lane).set_function(_reader(executor, "queue_depth"))
            alive.labels(lane).set_function(_reader(executor, "alive"))
            busy.labels(lane).set_function(_reader(executor, "busy"))
            restarts.labels(lane).set_function(_reader(executor, "restarts"))
            executor.observers.append(self.observe_solve)
        jobs_gauge = Gauge(
            "densitrack_jobs",
            "Jobs queued or running, in the whole store (every process)",
            ["state"],
            registry=self.registry,
        )
        for state in ("queued", "running"):
            jobs_gauge.labels(state).set_function(partial(lambda s: float(jobs.counts()[s]), state))
        jobs.observers.append(self.observe_job)

    def observe_solve(self, kind: str, seconds: float, outcome: str) -> None:
        self.solve.labels(kind, outcome).observe(seconds)

    def observe_job(self, kind: str, state: str, seconds: float) -> None:
        self.jobs_finished.labels(kind, state).inc()
        self.job_seconds.labels(kind).observe(seconds)


class RequestMetrics:
    """ASGI middleware counting every HTTP request by its route *template* (bounded labels)."""

    def __init__(self, app, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = {"code": 500}

        async def sending(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        t0 = time.perf_counter()
        try:
            await self.app(scope, receive, sending)
        finally:
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            self.metrics.requests.labels(route, scope["method"], str(status["code"])).inc()
            self.metrics.latency.labels(route, scope["method"]).observe(time.perf_counter() - t0)
