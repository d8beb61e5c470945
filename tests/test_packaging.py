"""What the container image runs, short of Docker: the wheel it installs, in a fresh venv, with
the Dockerfile's environment, CMD and HEALTHCHECK, as a non-root user, from an unrelated directory."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx
import pytest

from .conftest import ROOT, free_port, stop_server, wait_healthy

pytestmark = pytest.mark.slow


def dockerfile_final_stage() -> dict:
    """ENV, USER, CMD and HEALTHCHECK of the Dockerfile's last stage (exec forms only)."""
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    stage = text[text.rindex("\nFROM ") :]
    env, out = {}, {}
    for line in stage.splitlines():
        word, _, rest = line.strip().partition(" ")
        if word == "ENV":
            for key, value in re.findall(r"(\w+)=(\S+)", rest):
                env[key] = value
        elif word in ("CMD", "USER"):
            out[word] = json.loads(rest) if word == "CMD" else rest.strip()
        elif word == "HEALTHCHECK":
            out[word] = json.loads(rest[rest.index("CMD") + 3 :])
    out["ENV"] = env
    return out


def test_dockerfile_is_multi_stage_non_root_and_exec_form():
    text = (ROOT / "Dockerfile").read_text()
    assert text.count("\nFROM ") + text.startswith("FROM ") >= 2
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    final = dockerfile_final_stage()
    assert final["USER"] not in ("", "root", "0")
    assert final["CMD"][:2] == ["densitrack", "serve"]
    assert final["ENV"]["OMP_NUM_THREADS"] == "1" and final["ENV"]["OPENBLAS_NUM_THREADS"] == "1"
    assert "curl" not in text and "wget" not in text
    assert final["ENV"]["DENSITRACK_JOBS_DB"].startswith("/data/")  # the job store on the volume
    assert re.search(r"^VOLUME /data$", text, re.M) and re.search(r"chown densitrack:densitrack /data", text)
    # every source the build copies exists (LICENSE and README go into the wheel's metadata)
    for line in re.findall(r"^COPY (?!--from)(.+)$", text, re.M):
        for source in line.split()[:-1]:
            assert (ROOT / source).exists(), source
    assert "LICENSE" in text


def world_usable(path: str) -> bool:
    """Every directory on the way is traversable and the file executable by others."""
    p = Path(os.path.realpath(path))
    return all(os.stat(d).st_mode & 0o001 for d in p.parents) and bool(os.stat(p).st_mode & 0o001)


def base_interpreter() -> tuple[str, dict]:
    """An interpreter for the fresh venv, and how to drop root when we have it.

    As root, the service runs as ``nobody``; that needs an interpreter outside root's home
    (pyenv's lives in /root), so the system's Python 3.11 is used when the test's is not
    reachable by others."""
    if os.geteuid() != 0:
        return sys.executable, {}
    drop = {"user": 65534, "group": 65534, "extra_groups": []}
    for candidate in (sys.executable, shutil.which("python3.11", path="/usr/local/bin:/usr/bin")):
        if candidate and world_usable(candidate):
            return candidate, drop
    pytest.skip("no Python 3.11 that a non-root user can run")


def test_the_wheel_serves_from_a_fresh_venv_as_a_non_root_user():
    final = dockerfile_final_stage()
    work = Path(tempfile.mkdtemp(prefix="densitrack-wheel-", dir="/tmp"))
    try:
        os.chmod(work, 0o755)  # readable by the non-root user, writable only by us
        subprocess.run(
            [sys.executable, "-m", "build", "--wheel", "--outdir", str(work / "dist"), str(ROOT)],
            check=True,
            capture_output=True,
        )
        wheel = next((work / "dist").glob("densitrack-*.whl"))
        python, as_nobody = base_interpreter()
        subprocess.run([python, "-m", "venv", "--without-pip", str(work / "venv")], check=True)
        subprocess.run(
            [sys.executable, "-m", "pip", "--python", str(work / "venv/bin/python"), "install", "--quiet", str(wheel)],
            check=True,
            capture_output=True,
        )
        elsewhere = work / "elsewhere"
        elsewhere.mkdir()
        os.chmod(elsewhere, 0o777)
        port = free_port()
        env = {
            **final["ENV"],
            # the image's venv is /opt/venv; here it is ours
            "PATH": final["ENV"]["PATH"].replace("/opt/venv", str(work / "venv")).replace("$PATH", "/usr/bin:/bin"),
            "HOME": str(elsewhere),
            "DENSITRACK_HOST": "127.0.0.1",  # the image binds 0.0.0.0; here loopback is enough
            "DENSITRACK_PORT": str(port),
            "DENSITRACK_WORKERS": "1",
            # the image's volume /data, here a directory the non-root user may write
            "DENSITRACK_JOBS_DB": final["ENV"]["DENSITRACK_JOBS_DB"].replace("/data", str(elsewhere / "data")),
        }
        (elsewhere / "data").mkdir()
        os.chmod(elsewhere / "data", 0o777)
        log_file = tempfile.TemporaryFile()  # noqa: SIM115 (a file, not a pipe nobody reads; see conftest.start_server)
        proc = subprocess.Popen(
            final["CMD"], env=env, cwd=elsewhere, stdout=log_file, stderr=subprocess.STDOUT, **as_nobody
        )
        proc.log = log_file
        url = f"http://127.0.0.1:{port}"
        try:
            wait_healthy(url, proc, timeout=90)
            health = subprocess.run(final["HEALTHCHECK"], env=env, cwd=elsewhere, check=False, **as_nobody)
            assert health.returncode == 0
            assert httpx.get(f"{url}/readyz").json()["solvers"]["ipopt"]
            docs = httpx.get(f"{url}/docs").text
            for asset in re.findall(r"""(?:src|href)=["'](/static/[^"']+)""", docs):
                assert httpx.get(f"{url}{asset}").status_code == 200, asset
            r = httpx.post(
                f"{url}/v1/wasserstein",
                json={
                    "source": {"kind": "samples", "points": [[0.0], [1.0]]},
                    "target": {"kind": "samples", "points": [[2.0], [3.0]]},
                },
            )
            assert r.status_code == 200 and abs(r.json()["squared_distance"] - 4.0) < 1e-12
            job = httpx.post(
                f"{url}/v1/jobs?wait=30",
                json={
                    "kind": "wasserstein",
                    "request": {
                        "source": {"kind": "samples", "points": [[0.0], [1.0]]},
                        "target": {"kind": "samples", "points": [[2.0], [3.0]]},
                    },
                },
            )
            assert job.status_code == 200 and job.json()["result"]["squared_distance"] == r.json()["squared_distance"]
            assert (elsewhere / "data" / "jobs.sqlite3").stat().st_size > 0
        finally:
            log = stop_server(proc)
        assert "Traceback" not in log, log
        # the health check fails once the service is gone
        assert (
            subprocess.run(final["HEALTHCHECK"], env=env, cwd=elsewhere, capture_output=True, check=False).returncode
            == 1
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)
