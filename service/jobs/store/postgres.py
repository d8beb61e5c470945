"""The shared job store: PostgreSQL through psycopg 3 and its connection pool (extra
``densitrack[postgres]``), for any number of service processes on any number of machines.

A claim is ``SELECT … FOR UPDATE SKIP LOCKED``: two runners never take the same job and never
wait for each other. The schema is created and migrated at the first connection, under an
advisory lock (two processes starting together migrate once), and versioned in
``densitrack_schema``. The server may be down when the service starts or go away while it
runs: every call then raises :class:`~service.jobs.store.base.StoreUnavailable` (a 503 for the
request that needed it) and the pool reconnects when the server is back.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import psycopg
import psycopg_pool
from psycopg import conninfo

from service.jobs.store.base import MIGRATIONS, SCHEMA_VERSION, JobStore, StoreUnavailable, UniqueViolation

_TYPES = {"seq": "BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY", "real": "DOUBLE PRECISION", "blob": "BYTEA"}
#: seconds a call waits for a connection (the server down, or every connection busy); a
#: readiness probe waits less
CONNECT_TIMEOUT, PROBE_TIMEOUT = 3.0, 1.0
#: the pool gives up a connection attempt after this long (its back-off doubles each time);
#: the next call then starts afresh, so a server back after a long outage is found at once
RECONNECT_WINDOW = 10.0
#: seconds after a failure during which calls fail at once with its reason (one call then tries again)
FAIL_FAST = 1.0


class SchemaTooNew(RuntimeError):
    """The store was migrated by a newer service."""


def _sql(statement: str) -> str:
    return statement.replace("?", "%s")


class PostgresJobStore(JobStore):
    _claim_lock = " FOR UPDATE SKIP LOCKED"

    def __init__(self, url: str, pool_size: int = 10) -> None:
        info = conninfo.conninfo_to_dict(url)
        self.where = f"PostgreSQL at {info.get('host', 'localhost')}:{info.get('port', 5432)}/{info.get('dbname', '')}"
        self._url = url
        self._pool = psycopg_pool.AsyncConnectionPool(
            url,
            # every connection opened at start: growing the pool under a burst connects one at a
            # time, and the burst waits (measured: 0.5 s of p99 at the first 1000 submissions)
            min_size=pool_size,
            max_size=pool_size,
            open=False,
            timeout=CONNECT_TIMEOUT,
            reconnect_timeout=RECONNECT_WINDOW,
            kwargs={"autocommit": True, "connect_timeout": int(CONNECT_TIMEOUT)},
            name="densitrack-jobs",
        )
        self._migrated = False
        self._migrating = asyncio.Lock()
        #: the last failure to reach the store (monotonic time, the error), until a call succeeds
        self._failure: tuple[float, StoreUnavailable] | None = None
        self._checking: asyncio.Future | None = None
        # each failed connection attempt of the pool is a warning of its own: the service says
        # once a minute that the store is out of reach, and why (see _unavailable)
        logging.getLogger("psycopg.pool").setLevel(logging.ERROR)

    async def open(self) -> None:
        await self._pool.open(wait=False)  # the server may come later: readiness says so meanwhile
        with contextlib.suppress(StoreUnavailable):
            await self._tx([("SELECT 1", ())], PROBE_TIMEOUT)

    async def close(self) -> None:
        await self._pool.close()

    async def _unavailable(self, exc: Exception) -> StoreUnavailable:
        """The error that says why: a pool that timed out is asked what a connection would meet."""
        reason = str(exc).strip() or type(exc).__name__
        if isinstance(exc, psycopg_pool.PoolTimeout):
            try:
                probe = await psycopg.AsyncConnection.connect(self._url, connect_timeout=2)
            except psycopg.Error as refused:
                reason = str(refused).strip().splitlines()[0]
            else:
                await probe.close()
                reason = f"all {self._pool.max_size} connections stayed busy (setting DENSITRACK_JOBS_POOL_SIZE)"
        return StoreUnavailable(f"the job store ({self.where}) is unreachable: {reason}")

    async def _migrate(self, conn: psycopg.AsyncConnection) -> None:
        async with conn.transaction():
            await conn.execute("SELECT pg_advisory_xact_lock(hashtext('densitrack.schema'))")
            await conn.execute("CREATE TABLE IF NOT EXISTS densitrack_schema (version INTEGER NOT NULL)")
            row = await (await conn.execute("SELECT version FROM densitrack_schema")).fetchone()
            version = 0 if row is None else row[0]
            if version > SCHEMA_VERSION:
                raise SchemaTooNew(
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
        self._migrated = True

    async def _tx(self, statements: list[tuple[str, tuple]], timeout: float = CONNECT_TIMEOUT) -> list[list[tuple]]:
        if self._failure is not None:  # the store was out of reach a moment ago: say so at once
            at, known = self._failure
            if time.monotonic() - at < FAIL_FAST:
                raise known
            timeout = min(timeout, PROBE_TIMEOUT)
        try:
            async with self._pool.connection(timeout) as conn:
                if not self._migrated:
                    async with self._migrating:
                        if not self._migrated:
                            await self._migrate(conn)
                if len(statements) == 1:  # autocommit: one round trip
                    rows = [await self._execute(conn, *statements[0])]
                else:
                    async with conn.transaction():
                        rows = [await self._execute(conn, sql, params) for sql, params in statements]
        except psycopg.errors.UniqueViolation as exc:
            raise UniqueViolation(str(exc)) from None
        except (psycopg.OperationalError, psycopg.InterfaceError) as exc:
            error = await self._unavailable(exc)
            if self._failure is None:  # the connections lent before the failure may all be dead:
                # test the idle ones now (not each one as it is lent, a round trip per call)
                self._checking = asyncio.ensure_future(self._pool.check())
            self._failure = (time.monotonic(), error)
            raise error from None
        except SchemaTooNew as exc:
            raise StoreUnavailable(str(exc)) from None
        self._failure = None
        return rows

    async def ping(self) -> None:
        await self._tx([("SELECT 1", ())], PROBE_TIMEOUT)

    @staticmethod
    async def _execute(conn: psycopg.AsyncConnection, sql: str, params: tuple) -> list[tuple]:
        cur = await conn.execute(_sql(sql), params)
        return await cur.fetchall() if cur.description is not None else []
