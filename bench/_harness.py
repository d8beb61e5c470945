"""Shared pieces of the benchmarks: a served densitrack, a concurrent HTTP load, a table."""

from __future__ import annotations

import asyncio
import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

#: the benches run from a checkout (``python bench/x.py``): the tests' cases and references
#: (``tests.cases``, ``tests.references``) are theirs too, so the checkout's root is importable
ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}"


def duffing_observations(client: httpx.Client, count: int, seed: int, times: list[float]) -> list[dict]:
    """The paper's Duffing data by the service's ``/v1/models/propagate``: ``count`` samples of
    U([−2, 2]²) with their PDF values at each of ``times``."""
    from service.endpoints.modelling import DUFFING

    r = client.post(
        "/v1/models/propagate",
        json={
            "system": DUFFING,
            "initial": {"kind": "uniform", "lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
            "count": count,
            "seed": seed,
            "times": times,
        },
    )
    r.raise_for_status()
    return r.json()["times"]


def stalls(seconds: float = 5.0, threshold: float = 0.005) -> tuple[int, float]:
    """(count, longest ms) of the pauses over ``threshold`` that a process spinning on one
    core sees in ``seconds`` — time the machine (its host, on a VM) took away. A latency
    goal below the longest of them cannot hold for every burst."""
    count, longest = 0, 0.0
    last = start = time.perf_counter()
    while last - start < seconds:
        now = time.perf_counter()
        if now - last > threshold:
            count, longest = count + 1, max(longest, now - last)
        last = now
    return count, longest * 1e3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running(argv: list[str], ready_url: str, env: dict | None = None, cwd: Path | None = None):
    """``argv`` in a subprocess until the context ends, once ``ready_url`` answers 200."""
    proc = subprocess.Popen(argv, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        for _ in range(300):
            try:
                if httpx.get(ready_url, timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        else:
            raise RuntimeError(f"{argv[0]} did not become ready at {ready_url}")
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@contextmanager
def served(workers: int = 2, **env):
    """``densitrack serve`` in a subprocess on a free port; yields the base URL."""
    port = free_port()
    exe = Path(sys.executable).with_name("densitrack")
    full_env = {
        **os.environ,
        "DENSITRACK_PORT": str(port),
        "DENSITRACK_WORKERS": str(workers),
        "DENSITRACK_LOG_LEVEL": "warning",
        **{k: str(v) for k, v in env.items()},
    }
    url = f"http://127.0.0.1:{port}"
    with running([str(exe), "serve"], f"{url}/readyz", env=full_env):
        yield url


async def _load(url: str, method: str, path: str, body, total: int, concurrency: int):
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60) as client:
        queue = iter(range(total))

        async def worker():
            for _ in queue:
                t0 = time.perf_counter()
                r = await client.request(method, path, json=body)
                latencies.append(time.perf_counter() - t0)
                statuses[r.status_code] = statuses.get(r.status_code, 0) + 1

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        elapsed = time.perf_counter() - t0
    lat = np.asarray(latencies) * 1e3
    return {
        "requests": total,
        "rps": total / elapsed,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "statuses": statuses,
    }


def _unit_ms(text: str) -> float:
    value, unit = float(re.match(r"[\d.]+", text).group()), re.sub(r"[\d.]+", "", text)
    return value * {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 6e4}[unit]


def _wrk(url: str, method: str, path: str, body, seconds: float, concurrency: int) -> dict:
    script = tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False)  # noqa: SIM115 (wrk reads it by name)
    script.write(
        f'wrk.method = "{method}"\n'
        + (f"wrk.body = [==[{json.dumps(body)}]==]\n" if body is not None else "")
        + 'wrk.headers["Content-Type"] = "application/json"\n'
    )
    script.close()
    try:
        out = subprocess.run(
            ["wrk", "-t1", f"-c{concurrency}", f"-d{round(seconds)}s", "--latency", "-s", script.name, url + path],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    finally:
        os.unlink(script.name)
    pct = dict(re.findall(r"^\s+(50|99)%\s+(\S+)", out, re.M))
    total = int(re.search(r"(\d+) requests in", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    sockets = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    bad = (int(non2xx.group(1)) if non2xx else 0) + (sum(map(int, sockets.groups())) if sockets else 0)
    return {
        "requests": total,
        "rps": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)),
        "p50_ms": _unit_ms(pct["50"]),
        "p99_ms": _unit_ms(pct["99"]),
        "statuses": {200: total - bad, **({"non-2xx": bad} if bad else {})},
    }


def load_generator() -> str:
    return "wrk (1 thread)" if shutil.which("wrk") else "httpx.AsyncClient"


def load(
    url: str, method: str, path: str, body=None, total: int = 2000, concurrency: int = 16, seconds: float = 10.0
) -> dict:
    """Throughput and latency from ``concurrency`` keep-alive connections: ``wrk`` for
    ``seconds`` when installed (apt-get install wrk), else ``total`` requests from httpx."""
    if shutil.which("wrk"):
        return _wrk(url, method, path, body, seconds, concurrency)
    return asyncio.run(_load(url, method, path, body, total, concurrency))


def http_request(netloc: str, method: str, path: str, body=None) -> bytes:
    """An HTTP/1.1 request as bytes (a JSON ``body`` if given), for a raw keep-alive connection:
    a load generator on the service's own cores should cost it little CPU (httpx costs a core)."""
    if body is None:
        return f"{method} {path} HTTP/1.1\r\nHost: {netloc}\r\n\r\n".encode()
    payload = json.dumps(body).encode()
    return (
        f"{method} {path} HTTP/1.1\r\nHost: {netloc}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(payload)}\r\n\r\n"
    ).encode() + payload


async def read_response(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """Status and body of one response on a keep-alive connection (Content-Length framed)."""
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = 0
    for line in head.split(b"\r\n")[1:]:
        if line[:15].lower() == b"content-length:":
            length = int(line[15:])
    return status, await reader.readexactly(length)


def table(headers: list[str], rows: list[list]) -> str:
    cells = [[str(h) for h in headers]] + [[f"{c:.4g}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |"  # noqa: E731
    return "\n".join([line(cells[0]), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, cells[1:])])


def encoded(a: np.ndarray) -> dict:
    """An array as the service takes it base64-encoded (float32: 1.2 MB a snapshot, where JSON lists
    take 6 MB and 10 of them are over the default body limit)."""
    import base64

    data = np.ascontiguousarray(a, dtype="<f4")
    return {"dtype": "float32", "shape": list(a.shape), "data": base64.b64encode(data.tobytes()).decode()}


def worker_peak_rss() -> int:
    """The largest VmHWM (peak resident memory) among this process's descendants, in bytes (the
    workers, and the zygote they fork from)."""
    parent, peak = {}, {}
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":", 1) for line in status.read_text().splitlines() if ":" in line)
        except OSError:
            continue
        pid = int(status.parent.name)
        parent[pid] = int(fields.get("PPid", "0"))
        peak[pid] = int(fields.get("VmHWM", "0 kB").split()[0]) * 1024
    me, best = os.getpid(), 0
    for pid in parent:
        p = parent[pid]
        while p and p != me:
            p = parent.get(p, 0)
        if p == me:
            best = max(best, peak[pid])
            PEAKS[pid] = max(PEAKS.get(pid, 0), peak[pid])
    return best


PEAKS: dict[int, int] = {}
