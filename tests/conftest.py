from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numba
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
#: job stores of the tests' apps and servers live here, never in the user's state directory
TEST_STATE = Path(tempfile.mkdtemp(prefix="densitrack-tests-"))
os.environ["XDG_STATE_HOME"] = str(TEST_STATE)
# the suite runs two test processes on two cores (pytest -n 2), each with its services: a solve
# takes one thread (each service's cores are shared among its own solves only, so two services'
# solves on all cores oversubscribed them: the suite took 485 s instead of 404)
os.environ.setdefault("DENSITRACK_BLAS_THREADS", "1")
# and so does a solve in a test's own process: numba's OpenMP threads spin while they wait, and two
# processes of two threads on two cores made tests/test_geodesic.py take 414 s instead of 58 (the
# kernels' threaded paths are tested with explicit thread counts, tests/test_geodesic.py)
numba.set_num_threads(1)


def job_db() -> Path:
    """A fresh job store path (each server recovers its store's jobs at start: no sharing)."""
    return TEST_STATE / f"jobs-{os.urandom(6).hex()}.sqlite3"


def postgres_cluster(port: int | None = None):
    """A throwaway PostgreSQL cluster of the test's own (to stop and start), or a skip where
    the server's programs are missing — a failure if ``DENSITRACK_TEST_POSTGRES=required``
    (as ``.ci/run`` sets it)."""
    from tests.postgres import Cluster

    try:
        return Cluster(port).start()
    except (FileNotFoundError, RuntimeError) as exc:
        if os.environ.get("DENSITRACK_TEST_POSTGRES") == "required":
            pytest.fail(f"PostgreSQL is required (DENSITRACK_TEST_POSTGRES=required) but cannot start: {exc}")
        pytest.skip(f"no PostgreSQL server for the tests: {exc}")


@pytest.fixture(scope="session")
def postgres_url():
    """A PostgreSQL server's URL: ``DENSITRACK_TEST_POSTGRES_URL``, or a throwaway cluster."""
    url = os.environ.get("DENSITRACK_TEST_POSTGRES_URL")
    if url:
        yield url
        return
    cluster = postgres_cluster()
    yield cluster.url
    cluster.remove()


def fresh_database(server_url: str) -> str:
    """A new empty database on the server of ``server_url``; its URL."""
    import psycopg

    name = f"t_{os.urandom(6).hex()}"
    with psycopg.connect(server_url, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{server_url.rsplit('/', 1)[0]}/{name}"


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request) -> str:
    """A fresh job store of each kind, as its DENSITRACK_JOBS_URL."""
    if request.param == "sqlite":
        return f"sqlite:///{job_db()}"
    return fresh_database(request.getfixturevalue("postgres_url"))


@contextmanager
def zygote_stopped(blas_threads: int | None = None):
    """This process's worker zygote (for ``blas_threads``, by default the service's: its solves'
    thread count) stopped by SIGSTOP for the block: no
    worker it would fork starts until the block ends (a start held as long as the test needs,
    where a fork is otherwise up within 20 ms). Started first if it is not running."""
    from service.runtime.launch import zygote_for
    from service.runtime.pool import SolverPool

    blas_threads = blas_threads or Settings().solve_threads
    zygote = zygote_for(blas_threads)
    if zygote.pid is None or not Path(f"/proc/{zygote.pid}").exists():

        async def one_worker() -> None:
            pool = SolverPool(1, blas_threads=blas_threads)
            await pool.start()
            await pool.close()

        asyncio.run(one_worker())
    assert zygote.pid is not None
    os.kill(zygote.pid, signal.SIGSTOP)
    try:
        yield zygote
    finally:
        os.kill(zygote.pid, signal.SIGCONT)


#: the shared app's solver time limit: long enough that no accuracy test's solve is cut short on a
#: busy machine (the lanes' workers are niced: beside two busy loops a 0.7 s Monge–Ampère solve
#: in a batch worker took over 60 s, the default limit, and returned its 25th iterate); what a
#: limit does is tested with limits of its own
SESSION_SOLVER_TIME_LIMIT = 480.0


@pytest.fixture(scope="session")
def app():
    return create_app(Settings(workers=2, solver_time_limit=SESSION_SOLVER_TIME_LIMIT))


@pytest.fixture(scope="session")
def client(app):
    with TestClient(app, raise_server_exceptions=False) as c:
        yield wait_warm(c)


def api_routes(routes):
    """The routes of an app, those of included routers too (FastAPI ≥ 0.16x wraps them)."""
    for r in routes:
        if hasattr(r, "original_router"):
            yield from api_routes(r.original_router.routes)
        else:
            yield r


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: the starts (of a server, or of an app's lanes) measured in this session, in seconds
_starts: list[float] = []


def start_bound() -> float:
    """How long to wait for a start before calling it failed: ten times the slowest start
    measured so far in this session (so a loaded machine stretches it), 600 s before any."""
    return max(60.0, 10 * max(_starts)) if _starts else 600.0


def _measured(seconds: float) -> None:
    _starts.append(seconds)


class WorkersFailing(RuntimeError):
    """A lane's workers exit while they start: waiting longer cannot help."""


def _is_ready(response: httpx.Response, warm: bool) -> bool:
    """``/readyz`` (or another probe) says ready; with ``warm``, nothing is still warming.
    Raises :class:`WorkersFailing` when a lane says its workers' starts failed."""
    if "json" not in response.headers.get("content-type", ""):
        return response.status_code == 200
    body = response.json()
    warming = (body.get("warming") or []) if response.status_code == 200 else [str(body.get("detail", ""))]
    failing = [w for w in warming if "starts failed" in w]
    if failing:
        raise WorkersFailing("; ".join(failing))
    return response.status_code == 200 and not (warm and warming)


def wait_healthy(
    url: str, proc: subprocess.Popen, timeout: float | None = None, probe: str = "/readyz", warm: bool = True
) -> None:
    """Wait until ``probe`` answers 200 (and, with ``warm``, every lane's workers are up), while
    the process lives; gives up after ``timeout`` (default :func:`start_bound`)."""
    t0 = time.monotonic()
    bound = start_bound() if timeout is None else timeout
    while time.monotonic() - t0 < bound:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if _is_ready(httpx.get(f"{url}{probe}", timeout=2), warm):
                _measured(time.monotonic() - t0)
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"{url} not ready after {bound:.0f} s (10× the slowest start measured)")


def wait_warm(c: TestClient) -> TestClient:
    """Wait until the app behind ``c`` has every lane's workers up (they start in the background)."""
    t0 = time.monotonic()
    bound = start_bound()
    while time.monotonic() - t0 < bound:
        if _is_ready(c.get("/readyz"), warm=True):
            _measured(time.monotonic() - t0)
            return c
        time.sleep(0.02)
    raise TimeoutError(f"the app's workers not up after {bound:.0f} s (10× the slowest start measured)")


def launch_server(command: list[str], env: dict | None = None, cwd: str | None = None, **popen):
    """``command`` started serving on a free port (not waited for); the process and its URL."""
    port = free_port()
    full_env = {**os.environ, "DENSITRACK_JOBS_DB": str(job_db()), "DENSITRACK_WORKERS": "2", **(env or {})}
    command = [*command, "--host", "127.0.0.1", "--port", str(port)]
    # the log goes to a file, not a pipe: nobody reads a pipe while the server runs, and a
    # full pipe (64 KiB of access log) would block the server's event loop on its next write
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed with the process, by stop_server)
    proc = subprocess.Popen(command, env=full_env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, **popen)
    proc.log = log
    return proc, f"http://127.0.0.1:{port}"


def wait_started(proc: subprocess.Popen, url: str, probe: str = "/readyz") -> None:
    """Wait until the server :func:`launch_server` started answers ``probe`` with 200 (and its
    lanes are warm); a server that does not is killed, and its log is in the error."""
    try:
        wait_healthy(url, proc, probe=probe)
    except Exception:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"server did not start:\n{_read_log(proc)}") from None


def start_server(command: list[str], env: dict | None = None, cwd: str | None = None, probe: str = "/readyz", **popen):
    """``command`` serving on a free port, once ``probe`` answers 200; the process and its URL."""
    proc, url = launch_server(command, env, cwd, **popen)
    wait_started(proc, url, probe)
    return proc, url


def _read_log(proc: subprocess.Popen) -> str:
    proc.log.seek(0)
    return proc.log.read().decode(errors="replace")


def stop_server(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return _read_log(proc)


#: the keys of :func:`keyed_server` (its file also has a comment and blank, padded lines)
ACCESS_KEYS, UI_KEY = ("alpha-key-1", "beta-key-2"), "ui-test-key"


@pytest.fixture(scope="session")
def keyed_server(tmp_path_factory):
    """``densitrack serve`` with API keys on and JSON logs; (process, base URL). One per session:
    the access and the jobs-page tests share it (both modules are in the xdist group "keyed")."""
    keys = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys.write_text(f"# densitrack keys\n{ACCESS_KEYS[0]}\n\n  {ACCESS_KEYS[1]}  \n{UI_KEY}\n")
    exe = Path(sys.executable).with_name("densitrack")
    proc, url = start_server(
        [str(exe), "serve"], env={"DENSITRACK_API_KEYS_FILE": str(keys), "DENSITRACK_LOG_FORMAT": "json"}
    )
    yield proc, url
    stop_server(proc)


@pytest.fixture(scope="session")
def live_server():
    """The installed ``densitrack serve`` command on a free port; yields its base URL."""
    exe = Path(sys.executable).with_name("densitrack")
    # geodesic and simulation limits small enough that generated requests stay quick
    # (limits are settings; the Duffing example at 32² fits in them)
    env = {
        "DENSITRACK_MAX_SPACE_TIME_CELLS": "20000",
        "DENSITRACK_MAX_IPOPT_SPACE_TIME_CELLS": "1000",
        "DENSITRACK_SOLVER_TIME_LIMIT": "5",
        "DENSITRACK_MAX_SIMULATION_STEPS": "100000",
    }
    proc, url = start_server([str(exe), "serve"], env=env)
    yield url
    stop_server(proc)
