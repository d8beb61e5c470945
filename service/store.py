"""The durable job store: SQLite (stdlib ``sqlite3``) in WAL mode, one file.

Every write commits before the service answers, so an accepted job survives a crash of the
service (``kill -9``); with ``synchronous=NORMAL`` a commit is durable against the process
dying, not against the machine losing power (the last transactions may then be lost).
Requests and results sit in a table of their own, so listing jobs never reads them.

All calls run on one thread of the store's own (``sqlite3`` connections are not for sharing
across threads), never on the event loop: a result of some megabytes takes milliseconds to
write.
"""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED, TIMED_OUT = (
    "queued",
    "running",
    "succeeded",
    "failed",
    "cancelled",
    "timed_out",
)
FINAL = frozenset({SUCCEEDED, FAILED, CANCELLED, TIMED_OUT})

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    time_limit REAL NOT NULL,
    idempotency_key TEXT UNIQUE,
    request_hash TEXT NOT NULL,
    progress TEXT,
    error TEXT,
    expires REAL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
CREATE INDEX IF NOT EXISTS jobs_expires ON jobs (expires);
CREATE TABLE IF NOT EXISTS payloads (
    id TEXT PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    request BLOB NOT NULL,
    result BLOB
);
"""

_COLUMNS = (
    "seq, id, kind, state, created, started, finished, time_limit, idempotency_key, request_hash, progress, error"
)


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

    @classmethod
    def of_row(cls, row: tuple) -> JobRecord:
        *head, progress, error = row
        return cls(*head, json.loads(progress) if progress else None, json.loads(error) if error else None)  # type: ignore[call-arg]  # a row in column order


class DuplicateKey(Exception):
    """An idempotency key already names a job."""


class JobStore:
    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._io = ThreadPoolExecutor(1, thread_name_prefix="densitrack-store")
        self._db: sqlite3.Connection | None = None

    # -- plumbing --------------------------------------------------------------------------
    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=30)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
        db.execute("PRAGMA foreign_keys=ON")
        db.executescript(_SCHEMA)
        self._db = db

    async def _call(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._io, fn, *args)

    def _tx(self, statements: list[tuple[str, tuple]]) -> None:
        assert self._db is not None
        self._db.execute("BEGIN IMMEDIATE")
        try:
            for sql, params in statements:
                self._db.execute(sql, params)
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    async def open(self) -> None:
        try:
            await self._call(self._open)
        except (OSError, sqlite3.Error) as exc:
            raise RuntimeError(f"cannot open the job store {self.path}: {exc} (setting DENSITRACK_JOBS_DB)") from None

    async def close(self) -> None:
        def close():
            if self._db is not None:
                self._db.close()
                self._db = None

        await self._call(close)
        self._io.shutdown(wait=True)

    # -- writes ----------------------------------------------------------------------------
    async def insert(
        self, job_id: str, kind: str, request: bytes, time_limit: float, idempotency_key: str | None, request_hash: str
    ) -> JobRecord:
        """A new queued job; :class:`DuplicateKey` if ``idempotency_key`` is taken."""

        def insert():
            now = time.time()
            try:
                self._tx(
                    [
                        (
                            "INSERT INTO jobs (id, kind, state, created, time_limit, idempotency_key, request_hash) "
                            "VALUES (?, ?, ?, ?, ?, ?, ?)",
                            (job_id, kind, QUEUED, now, time_limit, idempotency_key, request_hash),
                        ),
                        ("INSERT INTO payloads (id, request) VALUES (?, ?)", (job_id, request)),
                    ]
                )
            except sqlite3.IntegrityError as exc:
                if idempotency_key is not None and "idempotency_key" in str(exc):
                    raise DuplicateKey(idempotency_key) from None
                raise
            return self._get(job_id)

        return await self._call(insert)

    async def started(self, job_id: str, at: float) -> None:
        await self._call(self._tx, [("UPDATE jobs SET state = ?, started = ? WHERE id = ?", (RUNNING, at, job_id))])

    async def finish(
        self,
        job_id: str,
        state: str,
        retention: float,
        *,
        result: bytes | None = None,
        error: dict | None = None,
        progress: dict | None = None,
    ) -> None:
        assert state in FINAL

        def finish():
            now = time.time()
            statements: list[tuple[str, tuple]] = [
                (
                    "UPDATE jobs SET state = ?, finished = ?, expires = ?, error = ?, progress = COALESCE(?, progress) "
                    "WHERE id = ?",
                    (
                        state,
                        now,
                        now + retention,
                        None if error is None else json.dumps(error),
                        None if progress is None else json.dumps(progress),
                        job_id,
                    ),
                )
            ]
            if result is not None:
                statements.append(("UPDATE payloads SET result = ? WHERE id = ?", (result, job_id)))
            self._tx(statements)

        await self._call(finish)

    async def requeue(self, job_id: str) -> None:
        await self._call(
            self._tx, [("UPDATE jobs SET state = ?, started = NULL, progress = NULL WHERE id = ?", (QUEUED, job_id))]
        )

    async def purge_expired(self, now: float | None = None) -> int:
        def purge():
            assert self._db is not None
            cur = self._db.execute("DELETE FROM jobs WHERE expires IS NOT NULL AND expires < ?", (now or time.time(),))
            return cur.rowcount

        return await self._call(purge)

    # -- reads -----------------------------------------------------------------------------
    def _get(self, job_id: str) -> JobRecord | None:
        assert self._db is not None
        row = self._db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else JobRecord.of_row(row)

    async def get(self, job_id: str) -> JobRecord | None:
        return await self._call(self._get, job_id)

    async def by_key(self, key: str) -> JobRecord | None:
        def by_key():
            assert self._db is not None
            row = self._db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE idempotency_key = ?", (key,)).fetchone()
            return None if row is None else JobRecord.of_row(row)

        return await self._call(by_key)

    async def request(self, job_id: str) -> bytes | None:
        return await self._payload(job_id, "request")

    async def result(self, job_id: str) -> bytes | None:
        return await self._payload(job_id, "result")

    async def _payload(self, job_id: str, column: str) -> bytes | None:
        def read():
            assert self._db is not None
            row = self._db.execute(f"SELECT {column} FROM payloads WHERE id = ?", (job_id,)).fetchone()
            return None if row is None else row[0]

        return await self._call(read)

    async def page(self, state: str | None = None, before: int | None = None, limit: int = 50) -> list[JobRecord]:
        """Newest first; ``before``: a ``seq`` cursor from a previous page."""

        def list_():
            assert self._db is not None
            where: list[str] = []
            params: list[Any] = []
            if state is not None:
                where.append("state = ?")
                params.append(state)
            if before is not None:
                where.append("seq < ?")
                params.append(before)
            sql = f"SELECT {_COLUMNS} FROM jobs" + (f" WHERE {' AND '.join(where)}" if where else "")
            rows = self._db.execute(sql + " ORDER BY seq DESC LIMIT ?", (*params, limit)).fetchall()
            return [JobRecord.of_row(r) for r in rows]

        return await self._call(list_)

    async def unfinished(self) -> list[JobRecord]:
        """Jobs queued or running, oldest first (what a restart must take care of)."""

        def unfinished():
            assert self._db is not None
            rows = self._db.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE state IN (?, ?) ORDER BY seq", (QUEUED, RUNNING)
            ).fetchall()
            return [JobRecord.of_row(r) for r in rows]

        return await self._call(unfinished)
