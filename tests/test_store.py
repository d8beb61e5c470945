"""The job store on SQLite and on PostgreSQL (a real server), through the one interface:
records and payloads, idempotency keys, claims taken exactly once by concurrent runners,
leases and the recovery of orphans, writes of a runner that lost its job refused, schema
migration from the one-process store, and a server out of reach."""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time

import pytest

from service.jobs import store as st
from service.jobs.store import open_store
from tests.conftest import job_db

RETENTION = 3600.0


def run(coro):
    return asyncio.run(coro)


async def opened(url: str) -> st.JobStore:
    store = open_store(url, job_db())
    await store.open()
    return store


async def queue(store: st.JobStore, n: int, key: str | None = None) -> list[str]:
    ids = []
    for i in range(n):
        rec = await store.insert(f"{i:04d}" + "0" * 28, "wasserstein", b'{"i": %d}' % i, 60.0, key, "h")
        ids.append(rec.id)
    return ids


def test_records_payloads_keys_and_pages(store_url):
    async def check():
        store = await opened(store_url)
        try:
            rec = await store.insert("a" * 32, "geodesic", b'{"x": 1}', 30.0, "key-1", "digest")
            assert (rec.state, rec.kind, rec.runner, rec.runs, rec.cancel_requested) == (
                st.QUEUED,
                "geodesic",
                None,
                0,
                False,
            )
            with pytest.raises(st.DuplicateKey):
                await store.insert("b" * 32, "geodesic", b"{}", 30.0, "key-1", "digest")
            assert (await store.by_key("key-1")).id == rec.id
            assert await store.request(rec.id) == b'{"x": 1}' and await store.result(rec.id) is None
            assert await store.get("f" * 32) is None and await store.request("f" * 32) is None
            more = await queue(store, 5)
            page = await store.page(limit=3)
            assert [r.id for r in page] == more[::-1][:3]  # newest first
            assert [r.id for r in await store.page(before=page[-1].seq, limit=10)] == [*more[:2][::-1], rec.id]
            assert await store.counts() == {st.QUEUED: 6, st.RUNNING: 0}
            result = bytes(range(256)) * 1000  # binary payloads kept exactly
            claimed = await store.claim("r1", time.time() + 10)
            assert claimed is not None and claimed.id == rec.id and claimed.runner == "r1" and claimed.runs == 1
            await store.started(rec.id, time.time(), "r1")
            assert await store.finish(rec.id, st.SUCCEEDED, RETENTION, runner="r1", result=result, progress={"a": 1})
            done = await store.get(rec.id)
            assert done.state == st.SUCCEEDED and done.progress == {"a": 1} and await store.result(rec.id) == result
            assert [r.id for r in await store.page(state=st.SUCCEEDED)] == [rec.id]
            assert await store.purge_expired(time.time() + 2 * RETENTION) == 1
            assert await store.get(rec.id) is None and await store.request(rec.id) is None
        finally:
            await store.close()

    run(check())


def test_concurrent_runners_claim_every_job_exactly_once(store_url):
    """Eight runners, each with its own connection(s), as eight processes would."""

    async def check():
        stores = [await opened(store_url) for _ in range(8)]
        try:
            ids = await queue(stores[0], 120)
            taken: dict[str, list[str]] = {}

            async def runner(i: int, store: st.JobStore) -> None:
                while (rec := await store.claim(f"runner-{i}", time.time() + 30)) is not None:
                    taken.setdefault(rec.id, []).append(f"runner-{i}")
                    await store.finish(rec.id, st.SUCCEEDED, RETENTION, runner=f"runner-{i}", result=b"{}")

            await asyncio.gather(*(runner(i, s) for i, s in enumerate(stores)))
            assert sorted(taken) == sorted(ids) and all(len(who) == 1 for who in taken.values())
            for job_id in ids:
                rec = await stores[0].get(job_id)
                assert rec.state == st.SUCCEEDED and rec.runs == 1 and rec.runner == taken[job_id][0]
            assert len({who[0] for who in taken.values()}) > 1  # the work was shared
        finally:
            for s in stores:
                await s.close()

    run(check())


@pytest.mark.parametrize("requeue", [False, True])
def test_orphans_are_recovered_once_after_their_lease(store_url, requeue):
    async def check():
        store = await opened(store_url)
        try:
            running, claimed, cancelled, healthy = await queue(store, 4)
            now = time.time()
            for job_id in (running, claimed, cancelled):
                assert (await store.claim("dead", now + 5)).id == job_id
            await store.started(running, now, "dead")
            await store.started(cancelled, now, "dead")
            assert await store.request_cancel(cancelled)
            assert (await store.claim("alive", now + 5)).id == healthy
            assert await store.recover(now + 1, RETENTION, requeue) == {}  # leases still run
            assert set(await store.renew("alive", now + 100, [healthy])) == {healthy}
            what = await store.recover(now + 6, RETENTION, requeue)
            assert what == {running: "requeued" if requeue else st.FAILED, claimed: st.QUEUED, cancelled: st.CANCELLED}
            assert await store.recover(now + 6, RETENTION, requeue) == {}  # once
            rec = await store.get(running)
            if requeue:
                assert rec.state == st.QUEUED and rec.runner is None and rec.started is None
            else:
                assert rec.state == st.FAILED and rec.error == st.INTERRUPTED
            assert (await store.get(claimed)).state == st.QUEUED
            assert (await store.get(healthy)).state == st.QUEUED and (await store.get(healthy)).runner == "alive"
            # the dead runner comes back: none of its writes land
            assert not await store.finish(claimed, st.SUCCEEDED, RETENTION, runner="dead", result=b"{}")
            assert await store.renew("dead", now + 100, [running, claimed]) == {}
            assert (await store.get(claimed)).state == st.QUEUED and await store.result(claimed) is None
            # a runner known dead is expired at once
            await store.expire("alive")
            assert (await store.recover(now + 2, RETENTION, requeue)) == {healthy: st.QUEUED}
        finally:
            await store.close()

    run(check())


def test_cancels_of_queued_and_held_jobs(store_url):
    async def check():
        store = await opened(store_url)
        try:
            queued, held = await queue(store, 2)
            assert (await store.claim("r", time.time() + 10)).id == queued  # oldest first
            assert not await store.cancel_queued(queued, RETENTION)  # held: only its runner can stop it
            assert await store.request_cancel(queued)
            assert await store.renew("r", time.time() + 10, [queued]) == {queued: True}
            assert await store.cancel_queued(held, RETENTION)
            assert (await store.get(held)).state == st.CANCELLED
            assert not await store.request_cancel(held) and not await store.cancel_queued(held, RETENTION)
            assert await store.claim("r", time.time() + 10) is None  # nothing left to claim
            await store.requeue(queued, "r")
            rec = await store.claim("s", time.time() + 10)
            assert rec.id == queued and rec.runs == 2 and rec.runner == "s"
        finally:
            await store.close()

    run(check())


OLD_SCHEMA = """
CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, kind TEXT NOT NULL,
    state TEXT NOT NULL, created REAL NOT NULL, started REAL, finished REAL, time_limit REAL NOT NULL,
    idempotency_key TEXT UNIQUE, request_hash TEXT NOT NULL, progress TEXT, error TEXT, expires REAL);
CREATE TABLE payloads (id TEXT PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE, request BLOB NOT NULL, result BLOB);
"""


def test_a_store_of_the_one_process_service_is_migrated_in_place():
    path = job_db()
    db = sqlite3.connect(path)
    db.executescript(OLD_SCHEMA)
    db.execute(
        "INSERT INTO jobs (id, kind, state, created, time_limit, request_hash, progress) VALUES (?, ?, ?, ?, ?, ?, ?)",
        ("c" * 32, "wasserstein", st.SUCCEEDED, 1.0, 60.0, "h", json.dumps({"elapsed": 2.0})),
    )
    db.execute("INSERT INTO payloads (id, request, result) VALUES (?, ?, ?)", ("c" * 32, b"{}", b'{"r": 1}'))
    db.commit()
    db.close()

    async def check():
        for _ in range(2):  # migrated once; opening it again changes nothing
            store = await opened(f"sqlite:///{path}")
            try:
                rec = await store.get("c" * 32)
                assert rec.state == st.SUCCEEDED and rec.progress == {"elapsed": 2.0} and rec.runs == 0
                assert await store.result(rec.id) == b'{"r": 1}'
            finally:
                await store.close()

    run(check())
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone() == (st.SCHEMA_VERSION,)


def test_two_processes_migrating_one_new_postgres_store_at_once(postgres_url):
    from tests.conftest import fresh_database

    url = fresh_database(postgres_url)

    async def check():
        stores = [open_store(url, job_db()) for _ in range(4)]
        await asyncio.gather(*(s.open() for s in stores))
        try:
            await queue(stores[0], 1)
            assert all([(await s.counts())[st.QUEUED] == 1 for s in stores])
        finally:
            for s in stores:
                await s.close()

    run(check())
    import psycopg

    with psycopg.connect(url) as conn:
        assert conn.execute("SELECT version FROM densitrack_schema").fetchall() == [(st.SCHEMA_VERSION,)]


def test_a_postgres_server_out_of_reach_is_store_unavailable_until_it_answers():
    from tests.conftest import postgres_cluster
    from tests.postgres import free_port

    port = free_port()

    async def check():
        store = open_store(f"postgresql://postgres@127.0.0.1:{port}/densitrack", job_db())
        await store.open()  # no server: the service starts anyway
        try:
            t0 = time.monotonic()
            with pytest.raises(st.StoreUnavailable, match=f"127.0.0.1:{port}"):
                await store.ping()
            assert time.monotonic() - t0 < 10
            cluster = postgres_cluster(port)
            try:
                await wait_until(store.ping)
                await queue(store, 1)
                cluster.stop("immediate")  # the server crashes
                with pytest.raises(st.StoreUnavailable):
                    await store.counts()
                cluster.start()
                await wait_until(store.counts)
                assert (await store.counts())[st.QUEUED] == 1  # nothing lost, the pool reconnected
            finally:
                cluster.remove()
        finally:
            await store.close()

    run(check())


async def wait_until(call, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            return await call()
        except st.StoreUnavailable:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
