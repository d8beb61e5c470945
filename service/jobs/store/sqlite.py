"""The embedded job store: SQLite (stdlib ``sqlite3``) in WAL mode, one file.

Every write commits before the service answers, so an accepted job survives a crash of the
service (``kill -9``); with ``synchronous=NORMAL`` a commit is durable against the process
dying, not against the machine losing power (the last transactions may then be lost).
Processes of one machine may share the file (SQLite locks it; a claim is one statement); a
network file system may not hold it (its locks are not to be trusted): several machines
share a PostgreSQL store.

All calls run on one thread of the store's own (``sqlite3`` connections are not for sharing
across threads), never on the event loop: a result of some megabytes takes milliseconds to
write.
"""

from __future__ import annotations

import asyncio
import sqlite3
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from service.jobs.store.base import MIGRATIONS, SCHEMA_VERSION, JobStore, UniqueViolation

_TYPES = {"seq": "INTEGER PRIMARY KEY AUTOINCREMENT", "real": "REAL", "blob": "BLOB"}


class SqliteJobStore(JobStore):
    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.where = f"SQLite file {self.path}"
        self._io = ThreadPoolExecutor(1, thread_name_prefix="densitrack-store")
        self._db: sqlite3.Connection | None = None

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=30)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
        db.execute("PRAGMA foreign_keys=ON")
        db.execute("BEGIN IMMEDIATE")  # one process migrates; the others then see the version it left
        try:
            (version,) = db.execute("PRAGMA user_version").fetchone()
            if version > SCHEMA_VERSION:
                raise sqlite3.DatabaseError(
                    f"its schema is version {version}, newer than this service's {SCHEMA_VERSION}"
                )
            for step in MIGRATIONS[version:]:
                for sql in step:
                    db.execute(sql.format(**_TYPES))
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            db.close()
            raise
        self._db = db

    async def _call(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._io, fn, *args)

    def _run(self, statements: list[tuple[str, tuple]]) -> list[list[tuple]]:
        db = self._db
        assert db is not None, "the store is not open"
        db.execute("BEGIN IMMEDIATE")
        try:
            rows = [db.execute(sql, params).fetchall() for sql, params in statements]
            db.execute("COMMIT")
        except sqlite3.IntegrityError as exc:
            db.execute("ROLLBACK")
            if "UNIQUE" in str(exc):
                raise UniqueViolation(str(exc)) from None
            raise
        except BaseException:
            db.execute("ROLLBACK")
            raise
        return rows

    async def _tx(self, statements: list[tuple[str, tuple]]) -> list[list[tuple]]:
        return await self._call(self._run, statements)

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
