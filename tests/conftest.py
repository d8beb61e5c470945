from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def app():
    return create_app(Settings(workers=2))


@pytest.fixture(scope="session")
def client(app):
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(url: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{url} not ready after {timeout}s")


def start_server(command: list[str], env: dict | None = None, cwd: str | None = None, **popen):
    port = free_port()
    full_env = {**os.environ, **(env or {}), "DENSITRACK_WORKERS": "2"}
    command = [*command, "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(
        command, env=full_env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **popen
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, proc)
    except Exception:
        proc.kill()
        out = proc.communicate()[0].decode(errors="replace")
        raise RuntimeError(f"server did not start:\n{out}")
    return proc, url


def stop_server(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        out = proc.communicate(timeout=20)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0]
    return out.decode(errors="replace")


@pytest.fixture(scope="session")
def live_server():
    """The installed ``densitrack serve`` command on a free port; yields its base URL."""
    exe = Path(sys.executable).with_name("densitrack")
    # geodesic limits small enough that generated requests stay quick (limits are settings)
    env = {
        "DENSITRACK_MAX_SPACE_TIME_CELLS": "20000",
        "DENSITRACK_MAX_IPOPT_SPACE_TIME_CELLS": "1000",
        "DENSITRACK_SOLVER_TIME_LIMIT": "10",
    }
    proc, url = start_server([str(exe), "serve"], env=env)
    yield url
    stop_server(proc)
