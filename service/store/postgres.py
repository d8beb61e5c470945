"""The shared job store: PostgreSQL through psycopg 3 and its connection pool (extra
``densitrack[postgres]``), for any number of service processes on any number of machines.

A claim is ``SELECT … FOR UPDATE SKIP LOCKED``: two runners never take the same job and never
wait for each other. The schema is created and migrated at the first connection, under an
advisory lock (two processes starting together migrate once), and versioned in
``densitrack_schema``. The server may be down when the service starts or go away while it
runs: every call then raises :class:`~service.store.base.StoreUnavailable` (a 503 for the
request that needed it) and the pool reconnects when the server is back.
"""

from __future__ import annotations

import asyncio
import contextlib

import psycopg
import psycopg_pool
from psycopg import conninfo

from .base import MIGRATIONS, SCHEMA_VERSION, JobStore, StoreUnavailable, UniqueViolation

_TYPES = {"seq": "BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY", "real": "DOUBLE PRECISION", "blob": "BYTEA"}
#: seconds to wait for a connection (the server down, or every connection busy)
CONNECT_TIMEOUT = 5.0


def _sql(statement: str) -> str:
    return statement.replace("?", "%s")


class PostgresJobStore(JobStore):
    _claim_lock = " FOR UPDATE SKIP LOCKED"

    def __init__(self, url: str, pool_size: int = 10) -> None:
        info = conninfo.conninfo_to_dict(url)
        self.where = f"PostgreSQL at {info.get('host', 'localhost')}:{info.get('port', 5432)}/{info.get('dbname', '')}"
        self._pool = psycopg_pool.AsyncConnectionPool(
            url,
            min_size=min(2, pool_size),
            max_size=pool_size,
            open=False,
            timeout=CONNECT_TIMEOUT,
            kwargs={"autocommit": True, "connect_timeout": int(CONNECT_TIMEOUT)},
            # a connection is checked as it is lent: after the server restarts, stale ones are
            # replaced instead of failing the request that drew them
            check=psycopg_pool.AsyncConnectionPool.check_connection,
            name="densitrack-jobs",
        )
        self._migrated = False
        self._migrating = asyncio.Lock()

    async def open(self) -> None:
        await self._pool.open(wait=False)  # the server may come later: readiness says so meanwhile
        with contextlib.suppress(StoreUnavailable):
            await self._migrate()

    async def close(self) -> None:
        await self._pool.close()

    def _unavailable(self, exc: Exception) -> StoreUnavailable:
        return StoreUnavailable(
            f"the job store ({self.where}) is unreachable: {str(exc).strip() or type(exc).__name__}"
        )

    async def _migrate(self) -> None:
        async with self._migrating:
            if self._migrated:
                return
            try:
                async with self._pool.connection() as conn, conn.transaction():
                    await conn.execute("SELECT pg_advisory_xact_lock(hashtext('densitrack.schema'))")
                    await conn.execute("CREATE TABLE IF NOT EXISTS densitrack_schema (version INTEGER NOT NULL)")
                    row = await (await conn.execute("SELECT version FROM densitrack_schema")).fetchone()
                    version = 0 if row is None else row[0]
                    if version > SCHEMA_VERSION:
                        raise RuntimeError(
                            f"the job store ({self.where}) has schema version {version}, newer than this "
                            f"service's {SCHEMA_VERSION}: upgrade the service"
                        )
                    for step in MIGRATIONS[version:]:
                        for statement in step:
                            await conn.execute(statement.format(**_TYPES))
                    if row is None:
                        await conn.execute("INSERT INTO densitrack_schema (version) VALUES (%s)", (SCHEMA_VERSION,))
                    else:
                        await conn.execute("UPDATE densitrack_schema SET version = %s", (SCHEMA_VERSION,))
            except (psycopg.OperationalError, psycopg.InterfaceError) as exc:
                raise self._unavailable(exc) from None
            self._migrated = True

    async def _tx(self, statements: list[tuple[str, tuple]]) -> list[list[tuple]]:
        if not self._migrated:
            await self._migrate()
        try:
            async with self._pool.connection() as conn:
                if len(statements) == 1:  # autocommit: one round trip
                    return [await self._execute(conn, *statements[0])]
                async with conn.transaction():
                    return [await self._execute(conn, sql, params) for sql, params in statements]
        except psycopg.errors.UniqueViolation as exc:
            raise UniqueViolation(str(exc)) from None
        except (psycopg.OperationalError, psycopg.InterfaceError) as exc:
            raise self._unavailable(exc) from None

    @staticmethod
    async def _execute(conn: psycopg.AsyncConnection, sql: str, params: tuple) -> list[tuple]:
        cur = await conn.execute(_sql(sql), params)
        return await cur.fetchall() if cur.description is not None else []
