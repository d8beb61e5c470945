"""The batch lane on a local Ray instance: the Duffing identification's horizons as parallel
Ray tasks, with the local pool's results; progress, forced cancel."""

from __future__ import annotations

import importlib.util
import time
from itertools import pairwise

import numpy as np
import pytest
import ray  # noqa: F401  (the ray extra is part of dev: a missing Ray fails, never skips)
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.conftest import ROOT, job_db, wait_warm
from tests.test_jobs import GAUSS, finished, geodesic, submit, wait_for

# one Ray instance: the module's tests on one xdist worker (two local instances at once lost
# their raylets)
pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.xdist_group("ray")]


def duffing_identify(client) -> dict:
    """The Duffing example's identify request at 32², T = 8 (examples/duffing.py's data; a size
    whose horizons still take long enough to overlap on two Ray workers)."""
    spec = importlib.util.spec_from_file_location("duffing_example", ROOT / "examples" / "duffing.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    times = [0.5 * j for j in range(1, 6)]  # five of the example's ten observations: four horizons
    data = client.post(
        "/v1/models/propagate",
        json={"system": example.DUFFING, "initial": example.BOX, "count": 500, "seed": 0, "times": times},
    )
    assert data.status_code == 200, data.text
    observations = [
        {"time": s["time"], "density": {"kind": "samples", "points": s["points"], "density": s["density"]}}
        for s in data.json()["times"]
    ]
    return {
        "observations": observations,
        "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [32, 32]},
        "time_steps": 8,
        "frames_per_horizon": 3,
    }


#: a solve's time limit far above its time (a few seconds): on a loaded machine the default 60 s
#: stopped one side's horizon early, and the two answers differed by 3 % instead of 1e-12
TIME_LIMIT = 300.0


@pytest.fixture(scope="module")
def ray_client():
    app = create_app(
        Settings(
            jobs_db=job_db(),
            executor="ray",
            workers=2,
            cancel_grace=0.3,
            solver_time_limit=TIME_LIMIT,
            quick_cost=0.1,  # the test's identify (under the default 3 s) is batch work, for Ray
        )
    )
    with TestClient(app, raise_server_exceptions=False) as c:
        yield wait_warm(c)


def test_the_duffing_horizons_run_as_parallel_ray_tasks_with_the_local_pools_results(ray_client):
    local_app = create_app(Settings(jobs_db=job_db(), workers=2, solver_time_limit=TIME_LIMIT))
    with TestClient(local_app, raise_server_exceptions=False) as c:
        client = wait_warm(c)
        body = duffing_identify(client)
        local = client.post("/v1/models/identify", json=body)
    assert local.status_code == 200, local.text
    ready = ray_client.get("/readyz").json()
    assert ready["executor"] == "ray" and ready["workers"] == 2
    executor = ray_client.app.state.lanes.batch
    executor.recent.clear()
    on_ray = ray_client.post("/v1/models/identify", json=body)
    assert on_ray.status_code == 200, on_ray.text
    for a, b in zip(local.json()["horizons"], on_ray.json()["horizons"], strict=True):
        np.testing.assert_allclose(b["squared_distance"], a["squared_distance"], rtol=1e-12)
        np.testing.assert_allclose(b["frames"][1]["velocity"], a["frames"][1]["velocity"], rtol=1e-9, atol=1e-12)
    tasks = [t for t in executor.recent if t[0] == "identify"]
    assert len(tasks) == 4
    assert len({pid for _, pid, _, _ in tasks}) >= 2  # more than one Ray worker process
    spans = sorted((start, end) for _, _, start, end in tasks)
    assert any(later[0] < earlier[1] for earlier, later in pairwise(spans))  # they overlapped


def test_a_ray_job_reports_progress_and_is_cancelled_by_force(ray_client):
    job = submit(ray_client, "geodesic", geodesic(128, long=True))
    running = wait_for(ray_client, job["id"], lambda s: (s.get("progress") or {}).get("iteration"), timeout=60)
    assert running["state"] == "running" and running["progress"]["residual"] > 0
    t0 = time.monotonic()
    assert ray_client.delete(f"/v1/jobs/{job['id']}").json()["state"] == "cancelled"
    assert time.monotonic() - t0 < 1.0
    after = wait_for(ray_client, submit(ray_client, "geodesic", geodesic(16))["id"], finished, timeout=60)
    assert after["state"] == "succeeded"
    assert ray_client.post("/v1/wasserstein", json=GAUSS).status_code == 200  # the interactive lane stays local
