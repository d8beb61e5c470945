"""The job store's interface and its SQL, written once for both databases.

A job is a row of ``jobs`` (its state, times, progress, error, who runs it) and a row of
``payloads`` (request and result: listing never reads them). Any number of service processes
may share one store; each is a *runner* named by :func:`runner_name`:

- a queued job is **claimed** by one runner at a time (:meth:`JobStore.claim`, atomic: SQLite
  serialises writers, PostgreSQL skips rows another transaction holds), which stamps its
  name on the row, counts the run and sets a **lease**, a time the runner renews while the
  job is its own (:meth:`JobStore.renew`);
- a job whose lease has run out (its runner died or lost the store) is an **orphan**:
  :meth:`JobStore.recover`, called by every runner now and then, queues it again, or fails
  it as ``interrupted``, once, whoever gets there first;
- cancelling a job another runner holds sets its ``cancel`` flag, which that runner sees at
  its next renewal;
- every write of a runner about its job is conditional on still holding it, so a runner that
  lost its lease cannot overwrite what the next one does.

The SQL below is portable between SQLite (≥ 3.35, for ``RETURNING``) and PostgreSQL, written
with ``?`` placeholders; each implementation supplies a connection, its column types and its
claim clause. Times are the runners' clocks (``time.time()``): the hosts of one store must
keep their clocks synchronised well within a lease (NTP does).
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

from service.errors import ServiceUnavailable

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED, TIMED_OUT = (
    "queued",
    "running",
    "succeeded",
    "failed",
    "cancelled",
    "timed_out",
)
FINAL = frozenset({SUCCEEDED, FAILED, CANCELLED, TIMED_OUT})
_UNFINISHED = f"state IN ('{QUEUED}', '{RUNNING}')"

#: the error of a job whose runner died under it
INTERRUPTED = {
    "type": "urn:densitrack:problem:interrupted",
    "title": "Interrupted",
    "status": 503,
    "detail": "the service process running the job stopped; submit it again",
}

_COLUMNS = (
    "seq, id, kind, state, created, started, finished, time_limit, idempotency_key, request_hash, "
    "progress, error, runner, runs, cancel, request_id"
)

#: the schema by version, each step applied once, in order; ``{seq}``, ``{real}``, ``{blob}``
#: are the database's column types. Version 1 is the store of densitrack 0.1 (one process).
MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        """CREATE TABLE IF NOT EXISTS jobs (
            seq {seq},
            id TEXT NOT NULL UNIQUE,
            kind TEXT NOT NULL,
            state TEXT NOT NULL,
            created {real} NOT NULL,
            started {real},
            finished {real},
            time_limit {real} NOT NULL,
            idempotency_key TEXT UNIQUE,
            request_hash TEXT NOT NULL,
            progress TEXT,
            error TEXT,
            expires {real}
        )""",
        "CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq)",
        "CREATE INDEX IF NOT EXISTS jobs_expires ON jobs (expires)",
        """CREATE TABLE IF NOT EXISTS payloads (
            id TEXT PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
            request {blob} NOT NULL,
            result {blob}
        )""",
    ),
    (  # several processes: who runs a job, until when, how often it was started, a cancel request,
        # and the id of the request that submitted it (the job's log lines carry it, in any process)
        "ALTER TABLE jobs ADD COLUMN runner TEXT",
        "ALTER TABLE jobs ADD COLUMN lease {real}",
        "ALTER TABLE jobs ADD COLUMN runs INTEGER NOT NULL DEFAULT 0",
        "ALTER TABLE jobs ADD COLUMN cancel INTEGER NOT NULL DEFAULT 0",
        "ALTER TABLE jobs ADD COLUMN request_id TEXT",
        "CREATE INDEX IF NOT EXISTS jobs_runner ON jobs (runner)",
    ),
)
SCHEMA_VERSION = len(MIGRATIONS)


def runner_name() -> str:
    """This process among the store's runners: host, pid and a random tag (pids are reused)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


@dataclass
class JobRecord:
    seq: int
    id: str
    kind: str
    state: str
    created: float
    started: float | None
    finished: float | None
    time_limit: float
    idempotency_key: str | None
    request_hash: str
    progress: dict | None = None
    error: dict | None = None
    #: the runner that holds (or last held) the job, and how many times one claimed it
    runner: str | None = None
    runs: int = 0
    cancel_requested: bool = False
    #: the X-Request-ID of the submission
    request_id: str | None = None

    @classmethod
    def of_row(cls, row: tuple) -> JobRecord:
        *head, progress, error, runner, runs, cancel, request_id = row
        return cls(  # type: ignore[call-arg]  # a row in column order
            *head,
            json.loads(progress) if progress else None,
            json.loads(error) if error else None,
            runner,
            runs,
            bool(cancel),
            request_id,
        )


class DuplicateKey(Exception):
    """An idempotency key already names a job."""


class StoreUnavailable(ServiceUnavailable):
    """The job store cannot be reached (the database is down or refuses us): retry later."""


class UniqueViolation(Exception):
    """A row breaks a UNIQUE constraint (raised by the implementations, named by the message)."""


class JobStore(ABC):
    """The job store: one interface, SQLite (:class:`~service.jobs.store.sqlite.SqliteJobStore`) or
    PostgreSQL (:class:`~service.jobs.store.postgres.PostgresJobStore`)."""

    #: where the store is, for messages (never a password)
    where: str

    # -- what an implementation supplies -----------------------------------------------------
    @abstractmethod
    async def open(self) -> None:
        """Connect and bring the schema to :data:`SCHEMA_VERSION`; a store that cannot be
        reached raises (SQLite) or answers :class:`StoreUnavailable` until it can (PostgreSQL)."""

    @abstractmethod
    async def close(self) -> None: ...

    @abstractmethod
    async def _tx(self, statements: list[tuple[str, tuple]]) -> list[list[tuple]]:
        """Run ``statements`` (SQL with ``?`` placeholders) in one transaction; the rows each
        returned. A UNIQUE constraint broken raises :class:`UniqueViolation`, a store out of
        reach :class:`StoreUnavailable`."""

    #: what follows the claim's sub-select (PostgreSQL: ``FOR UPDATE SKIP LOCKED``)
    _claim_lock = ""

    async def _rows(self, sql: str, params: tuple = ()) -> list[tuple]:
        return (await self._tx([(sql, params)]))[0]

    # -- writes ----------------------------------------------------------------------------
    async def insert(
        self,
        job_id: str,
        kind: str,
        request: bytes,
        time_limit: float,
        idempotency_key: str | None,
        request_hash: str,
        request_id: str | None = None,
    ) -> JobRecord:
        """A new queued job; :class:`DuplicateKey` if ``idempotency_key`` is taken."""
        try:
            rows = await self._tx(
                [
                    (
                        "INSERT INTO jobs (id, kind, state, created, time_limit, idempotency_key, request_hash, "
                        f"request_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?) RETURNING {_COLUMNS}",
                        (job_id, kind, QUEUED, time.time(), time_limit, idempotency_key, request_hash, request_id),
                    ),
                    ("INSERT INTO payloads (id, request) VALUES (?, ?)", (job_id, request)),
                ]
            )
        except UniqueViolation as exc:
            if idempotency_key is not None and "idempotency_key" in str(exc):
                raise DuplicateKey(idempotency_key) from None
            raise
        return JobRecord.of_row(rows[0][0])

    async def claim(self, runner: str, lease: float) -> JobRecord | None:
        """The oldest queued job nobody holds, now held by ``runner`` until ``lease``; None if none."""
        rows = await self._rows(
            "UPDATE jobs SET runner = ?, lease = ?, runs = runs + 1 WHERE id = ("
            f"SELECT id FROM jobs WHERE state = '{QUEUED}' AND runner IS NULL ORDER BY seq LIMIT 1{self._claim_lock}"
            f") RETURNING {_COLUMNS}",
            (runner, lease),
        )
        return JobRecord.of_row(rows[0]) if rows else None

    async def started(self, job_id: str, at: float, runner: str | None = None) -> None:
        """The job's solve began at ``at`` (in ``runner``, if given: only while it holds the job)."""
        held = "" if runner is None else " AND runner = ?"
        await self._rows(
            f"UPDATE jobs SET state = '{RUNNING}', started = ? WHERE id = ? AND {_UNFINISHED}{held}",
            (at, job_id) + (() if runner is None else (runner,)),
        )

    async def renew(
        self, runner: str, lease: float, jobs: list[str], progress: dict[str, dict] | None = None
    ) -> dict[str, bool]:
        """Extend to ``lease`` the claim of ``runner`` on each of ``jobs`` it still holds unfinished,
        and store their latest ``progress``; those it holds, each with whether its cancel was
        asked for."""
        if not jobs:
            return {}
        statements: list[tuple[str, tuple]] = [
            (f"UPDATE jobs SET progress = ? WHERE id = ? AND runner = ? AND {_UNFINISHED}", (json.dumps(p), i, runner))
            for i, p in (progress or {}).items()
        ]
        marks = ", ".join("?" * len(jobs))
        statements.append(
            (
                f"UPDATE jobs SET lease = ? WHERE runner = ? AND id IN ({marks}) AND {_UNFINISHED} RETURNING id, cancel",
                (lease, runner, *jobs),
            )
        )
        return {job_id: bool(cancel) for job_id, cancel in (await self._tx(statements))[-1]}

    async def runners(self) -> list[str]:
        """The runners holding unfinished jobs."""
        rows = await self._rows(f"SELECT DISTINCT runner FROM jobs WHERE runner IS NOT NULL AND {_UNFINISHED}")
        return [r for (r,) in rows]

    async def expire(self, runner: str) -> None:
        """End the leases of ``runner`` now (it is known to be dead): its jobs are orphans."""
        await self._rows(f"UPDATE jobs SET lease = 0 WHERE runner = ? AND {_UNFINISHED}", (runner,))

    async def finish(
        self,
        job_id: str,
        state: str,
        retention: float,
        *,
        runner: str | None = None,
        result: bytes | None = None,
        error: dict | None = None,
        progress: dict | None = None,
    ) -> bool:
        """Store how an unfinished job ended (if ``runner`` is given, only while it holds it);
        whether it did."""
        assert state in FINAL
        now = time.time()
        held = "" if runner is None else " AND runner = ?"
        statements: list[tuple[str, tuple]] = [
            (
                "UPDATE jobs SET state = ?, finished = ?, expires = ?, error = ?, progress = COALESCE(?, progress), "
                f"lease = NULL WHERE id = ? AND {_UNFINISHED}{held} RETURNING id",
                (
                    state,
                    now,
                    now + retention,
                    None if error is None else json.dumps(error),
                    None if progress is None else json.dumps(progress),
                    job_id,
                )
                + (() if runner is None else (runner,)),
            )
        ]
        if result is not None:  # only if the update above took: it is ours, within this transaction
            statements.append(
                (
                    "UPDATE payloads SET result = ? WHERE id = ? AND EXISTS "
                    "(SELECT 1 FROM jobs WHERE jobs.id = payloads.id AND state = ? AND finished = ?)",
                    (result, job_id, state, now),
                )
            )
        return bool((await self._tx(statements))[0])

    async def requeue(self, job_id: str, runner: str | None = None) -> None:
        """Back to the queue, for any runner to claim (if ``runner`` is given, only while it holds it)."""
        held = "" if runner is None else " AND runner = ?"
        await self._rows(
            f"UPDATE jobs SET state = '{QUEUED}', started = NULL, progress = NULL, runner = NULL, lease = NULL "
            f"WHERE id = ? AND {_UNFINISHED}{held}",
            (job_id,) + (() if runner is None else (runner,)),
        )

    async def cancel_queued(self, job_id: str, retention: float) -> bool:
        """Cancel the job if it is queued and nobody holds it; whether it was."""
        now = time.time()
        rows = await self._rows(
            f"UPDATE jobs SET state = '{CANCELLED}', finished = ?, expires = ? "
            f"WHERE id = ? AND state = '{QUEUED}' AND runner IS NULL RETURNING id",
            (now, now + retention, job_id),
        )
        return bool(rows)

    async def request_cancel(self, job_id: str) -> bool:
        """Ask the runner holding an unfinished job to cancel it; False if it has finished."""
        rows = await self._rows(f"UPDATE jobs SET cancel = 1 WHERE id = ? AND {_UNFINISHED} RETURNING id", (job_id,))
        return bool(rows)

    async def recover(self, now: float, retention: float, requeue_running: bool) -> dict[str, str]:
        """Take care of the orphans, the unfinished jobs whose runner's lease ran out before
        ``now`` (or that are running with no runner: a store of densitrack 0.1): a cancel
        asked for is carried out; one that never started is queued again; one that was
        running is queued again with ``requeue_running``, else failed as interrupted. Each
        orphan once, by whichever runner calls first; what became of each."""
        orphan = f"{_UNFINISHED} AND ((runner IS NOT NULL AND lease < ?) OR (state = '{RUNNING}' AND runner IS NULL))"
        requeue = f"state = '{QUEUED}', started = NULL, progress = NULL, runner = NULL, lease = NULL"
        statements: list[tuple[str, tuple]] = [
            (
                f"UPDATE jobs SET state = '{CANCELLED}', finished = ?, expires = ?, lease = NULL "
                f"WHERE {orphan} AND cancel <> 0 RETURNING id, '{CANCELLED}'",
                (now, now + retention, now),
            ),
            (
                f"UPDATE jobs SET {requeue} WHERE {orphan} AND state = '{QUEUED}' RETURNING id, '{QUEUED}'",
                (now,),
            ),
        ]
        if requeue_running:
            statements.append((f"UPDATE jobs SET {requeue} WHERE {orphan} RETURNING id, 'requeued'", (now,)))
        else:
            statements.append(
                (
                    f"UPDATE jobs SET state = '{FAILED}', finished = ?, expires = ?, error = ?, lease = NULL "
                    f"WHERE {orphan} RETURNING id, '{FAILED}'",
                    (now, now + retention, json.dumps(INTERRUPTED), now),
                )
            )
        return {job_id: what for rows in await self._tx(statements) for job_id, what in rows}

    async def purge_expired(self, now: float | None = None) -> int:
        rows = await self._rows(
            "DELETE FROM jobs WHERE expires IS NOT NULL AND expires < ? RETURNING id", (now or time.time(),)
        )
        return len(rows)

    # -- reads -----------------------------------------------------------------------------
    async def get(self, job_id: str) -> JobRecord | None:
        rows = await self._rows(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", (job_id,))
        return JobRecord.of_row(rows[0]) if rows else None

    async def by_key(self, key: str) -> JobRecord | None:
        rows = await self._rows(f"SELECT {_COLUMNS} FROM jobs WHERE idempotency_key = ?", (key,))
        return JobRecord.of_row(rows[0]) if rows else None

    async def request(self, job_id: str) -> bytes | None:
        return await self._payload(job_id, "request")

    async def result(self, job_id: str) -> bytes | None:
        return await self._payload(job_id, "result")

    async def _payload(self, job_id: str, column: str) -> bytes | None:
        rows = await self._rows(f"SELECT {column} FROM payloads WHERE id = ?", (job_id,))
        return None if not rows or rows[0][0] is None else bytes(rows[0][0])

    async def page(self, state: str | None = None, before: int | None = None, limit: int = 50) -> list[JobRecord]:
        """Newest first; ``before``: a ``seq`` cursor from a previous page."""
        where: list[str] = []
        params: list[Any] = []
        if state is not None:
            where.append("state = ?")
            params.append(state)
        if before is not None:
            where.append("seq < ?")
            params.append(before)
        sql = f"SELECT {_COLUMNS} FROM jobs" + (f" WHERE {' AND '.join(where)}" if where else "")
        rows = await self._rows(sql + " ORDER BY seq DESC LIMIT ?", (*params, limit))
        return [JobRecord.of_row(r) for r in rows]

    async def counts(self) -> dict[str, int]:
        """Jobs queued and running, store-wide."""
        rows = await self._rows(f"SELECT state, COUNT(*) FROM jobs WHERE {_UNFINISHED} GROUP BY state")
        return {QUEUED: 0, RUNNING: 0, **{state: int(n) for state, n in rows}}

    async def ping(self) -> None:
        """Raises :class:`StoreUnavailable` if the store cannot be reached."""
        await self._rows("SELECT 1")
