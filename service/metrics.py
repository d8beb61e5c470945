"""Prometheus metrics: requests by route and status, latency, solve time by kind, the pool.

Each app has its own registry, so apps built side by side (tests) do not share counters.
"""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from .workers import SolverPool

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)


class Metrics:
    def __init__(self, pool: SolverPool) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "densitrack_http_requests", "HTTP requests by route template, method and status",
            ["route", "method", "status"], registry=self.registry,
        )
        self.latency = Histogram(
            "densitrack_http_request_duration_seconds", "HTTP request latency by route template",
            ["route", "method"], buckets=LATENCY_BUCKETS, registry=self.registry,
        )
        self.solve = Histogram(
            "densitrack_solve_seconds", "Wall time of solves in worker processes, by kind and outcome",
            ["kind", "outcome"], buckets=LATENCY_BUCKETS, registry=self.registry,
        )
        Gauge("densitrack_solver_queue_depth", "Solves waiting for a worker", registry=self.registry).set_function(
            pool.queue_depth
        )
        Gauge("densitrack_solver_workers_alive", "Solver worker processes alive", registry=self.registry).set_function(
            lambda: pool.alive
        )
        Gauge(
            "densitrack_solver_worker_restarts", "Solver workers replaced after dying, since start",
            registry=self.registry,
        ).set_function(lambda: pool.restarts)
        pool.observers.append(self.observe_solve)

    def observe_solve(self, kind: str, seconds: float, outcome: str) -> None:
        self.solve.labels(kind, outcome).observe(seconds)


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
