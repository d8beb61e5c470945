"""The job API's bodies: a job's state, progress, error and status, and a page of jobs."""

from __future__ import annotations

from enum import StrEnum

from pydantic import (
    BaseModel,
    Field,
)


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"
    timed_out = "timed_out"


class JobProgress(BaseModel):
    """The latest report of the job's solver (geodesics: the proximal loop or IPOPT's
    iteration callback); ``part``: which of the solves of a job that has several (identify: the
    horizon) sent it. ``elapsed`` counts from the start of the run."""

    elapsed: float = Field(description="seconds since the job started running")
    iteration: int | None = None
    residual: float | None = Field(None, description="the solver's convergence residual")
    objective: float | None = Field(None, description="the solver's objective (geodesics: W₂²)")
    part: int | None = None
    parts: int | None = Field(None, description="how many parts the request has (identify: its horizons)")
    fraction: float | None = Field(
        None,
        description="a lower bound on the share of the work done: parts finished, and of the running "
        "parts their iterations over their iteration bound (solvers usually converge before it)",
    )


class JobError(BaseModel):
    """Why a job failed, as the problem details the synchronous endpoint would have given."""

    type: str
    title: str
    status: int
    detail: str
    id: str | None = Field(None, description="incident id of an unexpected error, also in the log")


class JobStatus(BaseModel):
    id: str
    kind: str
    state: JobState
    created: float = Field(description="Unix time the job was accepted")
    started: float | None = None
    finished: float | None = None
    time_limit: float = Field(description="wall-time limit of the run, seconds")
    progress: JobProgress | None = None
    error: JobError | None = None
    result: dict | None = Field(
        None, description="the result, inline, only in the answer to a POST with `wait` that saw the job succeed"
    )


class JobList(BaseModel):
    items: list[JobStatus]
    next: str | None = Field(None, description="cursor of the next page (`before=`), absent on the last page")
