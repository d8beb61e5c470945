"""What the container image runs, short of Docker: the wheel it installs, in a fresh venv, with
the Dockerfile's environment, CMD and HEALTHCHECK, as a non-root user, from an unrelated directory."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import yaml

from service.runtime.ray_executor import CONNECT_ATTEMPTS
from tests.conftest import ROOT, free_port, fresh_database, stop_server, wait_healthy

#: seconds a service may take to become ready. Joining a Ray cluster is tried CONNECT_ATTEMPTS
#: times; a try whose per-client server does not start takes ~40 s on a 2-core machine (Ray's
#: 30 s channel timeout and the server's start), and CI has seen two in a row, the third joining
#: at 91 s. Ready within that budget is what the service promises; this waits for all of it.
READY_SECONDS = 30 + 60 * CONNECT_ATTEMPTS

# the module on one xdist worker: the wheel and its venv are built once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("packaging")]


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


@dataclass
class ImageVenv:
    """The image's venv, short of Docker: the wheel with the Dockerfile's extras in a fresh venv,
    a home the non-root user may write, and the final stage's environment adapted to both."""

    work: Path
    home: Path
    env: dict
    as_nobody: dict
    final: dict

    def bin(self, program: str) -> str:
        return str(self.work / "venv" / "bin" / program)


@pytest.fixture(scope="module")
def image_venv():
    final = dockerfile_final_stage()
    extras = re.search(r"^ARG EXTRAS=(\S*)$", (ROOT / "Dockerfile").read_text(), re.M)
    assert extras is not None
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
        requirement = f"{wheel}[{extras.group(1)}]" if extras.group(1) else str(wheel)  # as the image installs it
        subprocess.run(
            [sys.executable, "-m", "pip", "--python", str(work / "venv/bin/python"), "install", "--quiet", requirement],
            check=True,
            capture_output=True,
        )
        home = work / "elsewhere"
        home.mkdir()
        os.chmod(home, 0o777)
        (home / "data").mkdir()
        os.chmod(home / "data", 0o777)
        env = {
            **final["ENV"],
            # the image's venv is /opt/venv; here it is ours
            "PATH": final["ENV"]["PATH"].replace("/opt/venv", str(work / "venv")).replace("$PATH", "/usr/bin:/bin"),
            "HOME": str(home),
            "DENSITRACK_HOST": "127.0.0.1",  # the image binds 0.0.0.0; here loopback is enough
            "DENSITRACK_WORKERS": "1",
            # the image's volume /data, here a directory the non-root user may write
            "DENSITRACK_JOBS_DB": final["ENV"]["DENSITRACK_JOBS_DB"].replace("/data", str(home / "data")),
            "NUMBA_CACHE_DIR": str(home / ".cache" / "numba"),
        }
        yield ImageVenv(work, home, env, as_nobody, final)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def launch(image: ImageVenv, command: list[str], **env) -> tuple[subprocess.Popen, str, dict]:
    """``command`` of the image started as the non-root user from its home, on a free port."""
    port = free_port()
    full = {**image.env, "DENSITRACK_PORT": str(port), **env}
    log_file = tempfile.TemporaryFile()  # noqa: SIM115 (a file, not a pipe nobody reads; see conftest.start_server)
    proc = subprocess.Popen(
        command, env=full, cwd=image.home, stdout=log_file, stderr=subprocess.STDOUT, **image.as_nobody
    )
    proc.log = log_file
    return proc, f"http://127.0.0.1:{port}", full


def ready_or_log(proc: subprocess.Popen, url: str, ready: float) -> None:
    try:
        wait_healthy(url, proc, timeout=ready)
    except Exception:
        print(stop_server(proc))
        raise


def serve(image: ImageVenv, command: list[str], *, ready: float = 90, **env) -> tuple[subprocess.Popen, str, dict]:
    """``command`` of the image run as the non-root user from its home, on a free port, once ready."""
    proc, url, full = launch(image, command, **env)
    ready_or_log(proc, url, ready)
    return proc, url, full


def test_the_wheel_serves_from_a_fresh_venv_as_a_non_root_user(image_venv):
    final = image_venv.final
    proc, url, env = serve(image_venv, final["CMD"])
    try:
        health = subprocess.run(final["HEALTHCHECK"], env=env, cwd=image_venv.home, check=False, **image_venv.as_nobody)
        assert health.returncode == 0
        assert httpx.get(f"{url}/readyz").json()["solvers"]["ipopt"]
        docs = httpx.get(f"{url}/docs").text
        for asset in re.findall(r"""(?:src|href)=["'](/static/[^"']+)""", docs):
            assert httpx.get(f"{url}{asset}").status_code == 200, asset
        r = httpx.post(f"{url}/v1/wasserstein", json=SAMPLES)
        assert r.status_code == 200 and abs(r.json()["squared_distance"] - 4.0) < 1e-12
        job = httpx.post(f"{url}/v1/jobs?wait=30", json={"kind": "wasserstein", "request": SAMPLES})
        assert job.status_code == 200 and job.json()["result"]["squared_distance"] == r.json()["squared_distance"]
        assert (image_venv.home / "data" / "jobs.sqlite3").stat().st_size > 0
        # the figures' drawing (matplotlib, a dependency of the wheel) and the jobs page's files
        figure = httpx.get(f"{url}/v1/jobs/{job.json()['id']}/figure", timeout=120)
        assert figure.status_code == 200 and figure.content[:8] == b"\x89PNG\r\n\x1a\n", figure.text
        page = httpx.get(f"{url}/ui").text
        for asset in re.findall(r"""(?:src|href)=["'](/(?:ui|static)/[^"']+)""", page):
            assert httpx.get(f"{url}{asset}").status_code == 200, asset
    finally:
        log = stop_server(proc)
    assert "Traceback" not in log, log
    # the health check fails once the service is gone
    gone = subprocess.run(final["HEALTHCHECK"], env=env, cwd=image_venv.home, capture_output=True, check=False)
    assert gone.returncode == 1


SAMPLES = {
    "source": {"kind": "samples", "points": [[0.0], [1.0]]},
    "target": {"kind": "samples", "points": [[2.0], [3.0]]},
}


def _stop_processes_mentioning(*markers: str, grace: float = 10.0) -> None:
    """SIGKILL every process whose command line holds one of ``markers`` (as ``ray stop --force``
    does to every Ray process), and wait up to ``grace`` seconds for them to be gone."""

    def matching() -> list[int]:
        pids = []
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit() and int(entry.name) != os.getpid():
                try:
                    cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                except OSError:
                    continue
                if any(m in cmdline for m in markers):
                    pids.append(int(entry.name))
        return pids

    for pid in matching():
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + grace
    while matching() and time.monotonic() < deadline:
        time.sleep(0.1)


def test_the_compose_layout_runs_from_the_image_venv(image_venv, postgres_url):
    """compose.yaml's commands and settings, each as its container would run it (the image's
    user, its venv): a Ray head and a worker node, two service replicas on one PostgreSQL store
    handing their solves to the cluster through Ray Client, the API keys and the database
    password read from files as the secrets are."""
    spec = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    gcs, client = free_port(), free_port()
    ray_env = {**image_venv.env, "RAY_USAGE_STATS_ENABLED": "0"}
    ray_tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
    os.chmod(ray_tmp, 0o777)

    def ray(command: list[str]) -> list[str]:
        out = [image_venv.bin("ray"), *command[1:]]
        out = [a for a in out if a != "--block"]  # here in the background, stopped by `ray stop`
        subs = {"--port=6379": f"--port={gcs}", "--ray-client-server-port=10001": f"--ray-client-server-port={client}"}
        out = [
            subs.get(a, a.replace("ray-head:6379", f"127.0.0.1:{gcs}").replace("127.0.0.1:6379", f"127.0.0.1:{gcs}"))
            for a in out
        ]
        # a session directory of its own (not /tmp/ray, which another user's Ray may hold)
        return [*out, "--include-dashboard=false", f"--temp-dir={ray_tmp}"] if "--head" in out else out

    secrets = Path(tempfile.mkdtemp(prefix="secrets-", dir="/tmp"))  # pytest's tmp_path is root's alone
    (secrets / "api_keys").write_text("compose-key\n")
    (secrets / "postgres_password").write_text("unused-with-trust-auth\n")
    (secrets / "ray_token").write_text(os.urandom(32).hex())
    ray_env["RAY_AUTH_TOKEN_PATH"] = str(secrets / "ray_token")  # as compose.yaml mounts and names it
    for f in (secrets, *secrets.iterdir()):
        os.chmod(f, 0o755 if f.is_dir() else 0o644)
    started: list[subprocess.Popen] = []
    try:
        head = subprocess.run(
            ray(spec["ray-head"]["command"]),
            env=ray_env,
            cwd=image_venv.home,
            capture_output=True,
            check=False,
            **image_venv.as_nobody,
        )
        assert head.returncode == 0, head.stderr.decode()[-2000:]
        check = ray(spec["ray-head"]["healthcheck"]["test"][1:])
        assert subprocess.run(check, env=ray_env, check=False, **image_venv.as_nobody).returncode == 0
        worker = subprocess.run(
            ray(spec["ray-worker"]["command"]),
            env=ray_env,
            cwd=image_venv.home,
            capture_output=True,
            check=False,
            **image_venv.as_nobody,
        )
        assert worker.returncode == 0, worker.stderr.decode()[-2000:]

        env = {k: str(v) for k, v in spec["densitrack"]["environment"].items()}
        env.update(
            DENSITRACK_JOBS_URL=fresh_database(postgres_url),
            DENSITRACK_JOBS_PASSWORD_FILE=str(secrets / "postgres_password"),
            DENSITRACK_API_KEYS_FILE=str(secrets / "api_keys"),
            DENSITRACK_RAY_ADDRESS=env["DENSITRACK_RAY_ADDRESS"].replace("ray-head:10001", f"127.0.0.1:{client}"),
            DENSITRACK_WORKERS="2",
            RAY_AUTH_TOKEN_PATH=ray_env["RAY_AUTH_TOKEN_PATH"],
        )
        replicas = []
        for _ in range(spec["densitrack"]["deploy"]["replicas"]):  # started together, as compose does
            proc, url, _ = launch(image_venv, [image_venv.bin("densitrack"), *spec["densitrack"]["command"][1:]], **env)
            started.append(proc)
            replicas.append(url)
        for proc, url in zip(started, replicas, strict=True):
            ready_or_log(proc, url, READY_SECONDS)
        key = {"Authorization": "Bearer compose-key"}
        a, b = (httpx.Client(base_url=u, headers=key, timeout=60) for u in replicas)
        ready = b.get("/readyz").json()
        assert ready["executor"] == "ray"
        assert a.post("/v1/jobs", json={"kind": "wasserstein", "request": SAMPLES}).status_code in (200, 202)
        assert httpx.post(f"{replicas[0]}/v1/jobs", json={"kind": "wasserstein", "request": SAMPLES}).status_code == 401
        body = {
            "source": {"kind": "gaussian", "mean": [-0.5], "cov": [[0.02]]},
            "target": {"kind": "gaussian", "mean": [0.5], "cov": [[0.05]]},
            "grid": {"lower": [-2.0], "upper": [2.0], "shape": [64]},
            "time_steps": 16,
        }
        job = a.post("/v1/jobs", json={"kind": "geodesic", "request": body}).json()  # a solve for the batch lane: Ray
        done = b.get(f"/v1/jobs/{job['id']}?wait=60").json()
        assert done["state"] == "succeeded", done
        assert b.get(f"/v1/jobs/{job['id']}/result").json()["convergence"]["converged"]
        a.close()
        b.close()
    except Exception:
        # what Ray said, if it was Ray (a per-client server that died may have said it on stdout)
        for err in sorted(
            p for ext in ("err", "out") for p in ray_tmp.glob(f"session_*/logs/ray_client_server*.{ext}")
        ):
            print(f"--- {err.name}:\n{err.read_text(errors='replace')[-3000:]}")
        raise
    finally:
        logs = [stop_server(p) for p in started]
        # this cluster's processes only: `ray stop` ends every Ray process it may signal, and the
        # Ray tests' own cluster may be running on the other xdist worker (its raylet died so)
        _stop_processes_mentioning(str(ray_tmp), f"127.0.0.1:{gcs}")
        shutil.rmtree(secrets, ignore_errors=True)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    for log in logs:
        assert "Traceback" not in log, log[-3000:]
