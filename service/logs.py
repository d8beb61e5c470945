"""Structured logs: one JSON object per line, carrying the request and job ids.

``RequestIds`` (ASGI middleware) gives every request an id — the client's ``X-Request-ID``
when it is a sane token, else a fresh one — returned in the ``X-Request-ID`` response
header and attached to every log line written while the request is handled; a job's lines
carry its ``job_id`` (see :mod:`service.jobs.manager`). uvicorn's own loggers (access log included)
use the same format.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import time
from contextvars import ContextVar

current_request: ContextVar[str | None] = ContextVar("densitrack_request", default=None)
#: the job a log line belongs to (set by :mod:`service.jobs.manager` for each job's task)
current_job: ContextVar[str | None] = ContextVar("densitrack_job", default=None)
_SANE_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
#: fresh request ids: random per process, then a counter (unique without a syscall per request)
_PREFIX = os.urandom(10).hex()
_SEQUENCE = itertools.count()


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        request_id, job_id = current_request.get(), current_job.get()
        if request_id:
            entry["request_id"] = request_id
        if job_id:
            entry["job_id"] = job_id
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, ensure_ascii=False)


def logging_config(level: str, fmt: str) -> dict:
    """A ``logging.config.dictConfig`` for the service and uvicorn (``log_config=``)."""
    formatter = (
        {"()": JsonFormatter} if fmt == "json" else {"format": "%(asctime)s %(levelname)s %(name)s: %(message)s"}
    )
    handler = {"class": "logging.StreamHandler", "formatter": "default", "stream": "ext://sys.stderr"}
    loggers = {
        name: {"handlers": ["default"], "level": level.upper(), "propagate": False}
        for name in ("densitrack", "uvicorn", "uvicorn.error", "uvicorn.access")
    }
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"default": formatter},
        "handlers": {"default": handler},
        "loggers": loggers,
    }


class RequestIds:
    """ASGI middleware: the request id, in a context variable and the response header."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _SANE_ID.match(given) else f"{_PREFIX}{next(_SEQUENCE):012x}"
        token = current_request.set(request_id)

        async def sending(message):
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", request_id.encode())]
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            current_request.reset(token)
