"""Identify on sample snapshots (no grid) and simulate of its model, against references the code
does not produce: POT's exact LP (frames and W²), the Gaussian closed form of the McCann
interpolation of the Bures map, and Monte-Carlo of the simulated points."""

from __future__ import annotations

import numpy as np
import ot
import pytest

from ocp.modelling.snapshots import HorizonMap, SampleFlow, couple, preimage
from ocp.transport.discrete import Empirical
from ocp.transport.gaussian import brenier_matrix as bures_map
from tests.test_jobs import finished, jobs_client, submit, wait_for

pytestmark = pytest.mark.xdist_group("identify_samples")


def samples(points: np.ndarray, **extra) -> dict:
    return {"kind": "samples", "points": np.asarray(points).tolist(), **extra}


def gaussian_draw(rng, mean, cov, n) -> np.ndarray:
    """n points whose sample mean and covariance are exactly ``mean`` and ``cov`` (whitened)."""
    z = rng.standard_normal((n, len(mean)))
    z -= z.mean(axis=0)
    z = z @ np.linalg.inv(np.linalg.cholesky(np.cov(z.T, bias=True))).T
    return mean + z @ np.linalg.cholesky(cov).T


M0, S0 = np.array([0.0, 0.0]), np.array([[1.0, 0.3], [0.3, 0.5]])
M1, S1 = np.array([2.0, -1.0]), np.array([[0.6, -0.2], [-0.2, 1.4]])


def test_lp_frames_and_w2_are_the_exact_lp_interpolation(client):
    """coupling lp: W² is POT's emd2 and each frame the displacement interpolation of POT's plan,
    here with unequal weights and sizes in 3-D and unequally spaced times."""
    rng = np.random.default_rng(3)
    x, y, z = rng.normal(size=(40, 3)), rng.normal(size=(55, 3)) * 1.5 + 1, rng.normal(size=(30, 3)) - 2
    wx, wy = rng.random(40) + 0.1, rng.random(55) + 0.1
    obs = [
        {"time": 0.0, "density": samples(x, weights=wx.tolist())},
        {"time": 0.4, "density": samples(y, weights=wy.tolist())},
        {"time": 1.5, "density": samples(z)},
    ]
    r = client.post("/v1/models/identify", json={"observations": obs, "coupling": "lp", "frames_per_horizon": 5})
    assert r.status_code == 200, r.text
    horizons = r.json()["horizons"]
    pairs = [(x, wx / wx.sum(), y, wy / wy.sum()), (y, wy / wy.sum(), z, np.full(30, 1 / 30))]
    for h, (a, wa, b, wb), (t0, t1) in zip(horizons, pairs, [(0.0, 0.4), (0.4, 1.5)], strict=True):
        assert h["coupling"] == "lp" and (h["start"], h["end"]) == (t0, t1)
        np.testing.assert_allclose(h["squared_distance"], ot.emd2(wa, wb, ot.dist(a, b)), rtol=1e-9)
        plan = ot.emd(wa, wb, ot.dist(a, b))
        i, k = np.nonzero(plan > 1e-15)
        for f, s in zip(h["frames"], np.linspace(0, 1, 5), strict=True):
            np.testing.assert_allclose(f["time"], t0 + s * (t1 - t0), rtol=1e-12)
            expected = (1 - s) * a[i] + s * b[k]
            got, mass = np.asarray(f["points"]), np.asarray(f["weights"])
            # the same weighted point set: the LP between them costs nothing
            assert ot.emd2(mass / mass.sum(), plan[i, k] / plan[i, k].sum(), ot.dist(got, expected)) < 1e-12
        # the LP's field lands near the LP's partners at the source points (a smoothed Laguerre map)
        from models.output_maps import EntropicMapArrays

        field = EntropicMapArrays.model_validate(h["map"]).to_entropic_map()
        partners = plan @ b / wa[:, None]
        spread = np.sqrt(np.sum(wb @ (b - wb @ b) ** 2))
        miss = np.sqrt(wa @ np.sum((field.evaluate(a) - partners) ** 2, axis=1)) / spread
        assert miss < 0.25, miss  # 1–4 % at 2000 points (ocp.modelling.snapshots), coarser on 40


def test_entropic_frames_follow_the_mccann_interpolation_of_the_bures_map(client):
    """Two Gaussians' snapshots (sample moments exact): the frame at s has the mean and covariance
    of ((1 − s) I + s A)_# N(m0, S0), A the Bures map, to the entropic map's accuracy at 2000 points;
    the velocity at the frame's mean is the closed form's (m1 − m0)/Δt."""
    rng = np.random.default_rng(0)
    x, y = gaussian_draw(rng, M0, S0, 2000), gaussian_draw(rng, M1, S1, 2000)
    obs = [{"time": 1.0, "density": samples(x)}, {"time": 3.0, "density": samples(y)}]
    # a small ε (a fraction 0.003 of the median cost): the closed form is the limit ε → 0
    body = {"observations": obs, "coupling": "entropic", "epsilon": 0.01, "frames_per_horizon": 3}
    r = client.post("/v1/models/identify", json=body)
    assert r.status_code == 200, r.text
    (h,) = r.json()["horizons"]
    assert h["coupling"] == "entropic" and h["sinkhorn"]["converged"] and "epsilon_choice" not in h
    a = bures_map(S0, S1)
    np.testing.assert_allclose(
        h["squared_distance"], np.sum((M1 - M0) ** 2) + np.trace(S0 + S1 - 2 * a @ S0), rtol=0.03
    )
    for f, s in zip(h["frames"], (0.0, 0.5, 1.0), strict=True):
        p = np.asarray(f["points"])
        ts = (1 - s) * np.eye(2) + s * a
        # the mean to the Sinkhorn solve's marginal error (1e-4 in ℓ¹) times the distance moved
        np.testing.assert_allclose(p.mean(axis=0), (1 - s) * M0 + s * M1, atol=1e-3)
        np.testing.assert_allclose(np.cov(p.T, bias=True), ts @ S0 @ ts.T, atol=0.03)
    queries = [{"time": 2.0, "point": ((M0 + M1) / 2).tolist()}]
    v = client.post(
        "/v1/models/simulate", json={"model": r.json(), "points": [[0.0, 0.0]], "times": [3.0], "queries": queries}
    ).json()["velocities"][0]
    np.testing.assert_allclose(v, (M1 - M0) / 2.0, atol=0.05)


def test_simulate_is_the_interpolation_and_its_flow_property():
    """The model's flow is exact: the source snapshot simulated to t is the frame at t; starting mid-
    horizon (through the preimage) gives the same points as starting at its start; d x/dt along a
    simulated path is the velocity the model answers there (finite differences)."""
    rng = np.random.default_rng(1)
    x, y, z = gaussian_draw(rng, M0, S0, 600), gaussian_draw(rng, M1, S1, 600), gaussian_draw(rng, -M1, S0, 600)
    horizons = [
        couple(Empirical.from_masses(x), Empirical.from_masses(y), 0.0, 1.0, "entropic", frames=5),
        couple(Empirical.from_masses(y), Empirical.from_masses(z), 1.0, 2.5, "entropic", frames=5),
    ]
    flow = SampleFlow([HorizonMap(h.start, h.end, h.map) for h in horizons])
    at = flow.integrate(x, 0.0, [0.25, 0.5, 1.0])
    for p, f in zip(at, horizons[0].frames[1:3] + horizons[0].frames[4:], strict=True):
        np.testing.assert_allclose(p, f.points, atol=1e-12)
    fresh = gaussian_draw(rng, M0, S0, 300)
    direct = flow.integrate(fresh, 0.0, [0.4, 2.0])
    again = flow.integrate(direct[0], 0.4, [2.0])[0]
    np.testing.assert_allclose(again, direct[1], atol=1e-7)
    t, h = 1.7, 1e-5
    before, after = flow.integrate(fresh, 0.0, [t - h, t + h])
    middle = flow.integrate(fresh, 0.0, [t])[0]
    np.testing.assert_allclose(flow.velocity(middle, t), (after - before) / (2 * h), atol=1e-6)
    for s in (0.1, 0.6, 0.95):  # the preimage solves the interpolation's equation
        m = horizons[1].map
        q = rng.normal(size=(50, 2)) * 2
        zq = preimage(m, q, s)
        np.testing.assert_allclose((1 - s) * zq + s * m.evaluate(zq), q, atol=1e-8)


def test_fresh_draws_simulated_through_the_model_land_on_the_next_snapshot(client):
    """Monte-Carlo of simulate: fresh draws of η₀ through a model identified on 2000-point Gaussian
    snapshots (entropic inline, and auto — the LP — as the identify job's id) have the next
    snapshot's mean and covariance."""
    rng = np.random.default_rng(2)
    x, y = gaussian_draw(rng, M0, S0, 2000), gaussian_draw(rng, M1, S1, 2000)
    obs = [{"time": 0.0, "density": samples(x)}, {"time": 2.0, "density": samples(y)}]
    model = client.post("/v1/models/identify", json={"observations": obs, "coupling": "entropic"}).json()
    body = {"initial": {"kind": "gaussian", "mean": M0.tolist(), "cov": S0.tolist()}, "count": 4000, "seed": 5}
    out = client.post("/v1/models/simulate", json={"model": model, **body, "times": [1.0, 2.0]}).json()["times"]
    end = np.asarray(out[1]["points"])
    np.testing.assert_allclose(end.mean(axis=0), M1, atol=0.06)
    np.testing.assert_allclose(np.cov(end.T), S1, atol=0.12)
    mid = np.asarray(out[0]["points"])
    ts = 0.5 * (np.eye(2) + bures_map(S0, S1))
    np.testing.assert_allclose(np.cov(mid.T), ts @ S0 @ ts.T, atol=0.1)
    with jobs_client() as c:
        job = submit(c, "identify", {"observations": obs})
        assert wait_for(c, job["id"], finished)["state"] == "succeeded"
        assert c.get(f"/v1/jobs/{job['id']}/result").json()["horizons"][0]["coupling"] == "lp"  # auto: ≤ 2000
        by_job = c.post("/v1/models/simulate", json={"model_job": job["id"], **body, "times": [2.0]})
        assert by_job.status_code == 200, by_job.text
        end = np.asarray(by_job.json()["times"][0]["points"])
        np.testing.assert_allclose(end.mean(axis=0), M1, atol=0.06)
        np.testing.assert_allclose(np.cov(end.T), S1, atol=0.12)


def test_a_cancelled_identify_on_samples_stops_at_a_sinkhorn_iteration():
    """A job reports progress per horizon (its part) and stops at the next iteration when cancelled."""
    r = np.random.default_rng(0)
    obs = [{"time": float(t), "density": samples(r.normal(size=(3000, 10)))} for t in range(3)]
    with jobs_client() as c:
        job = submit(c, "identify", {"observations": obs, "coupling": "entropic", "epsilon": 1e-3})
        running = wait_for(c, job["id"], lambda s: (s.get("progress") or {}).get("residual"))
        assert running["progress"]["parts"] == 2 and running["progress"]["part"] in (0, 1)
        assert c.delete(f"/v1/jobs/{job['id']}").json()["state"] == "cancelled"
        assert c.app.state.lanes.batch.kills == 0


@pytest.mark.parametrize(
    ("change", "status", "words"),
    [
        (lambda o: o[:1], 422, "at least 2"),
        (lambda o: [o[0], {**o[1], "time": 0.0}], 422, "increase strictly"),
        (
            lambda o: [o[0], {"time": 1.0, "density": samples(np.zeros((5, 2)))}],
            422,
            "2-dimensional, observations[0] 3",
        ),
        (
            lambda o: [
                o[0],
                {"time": 1.0, "density": {"kind": "gaussian", "mean": [0, 0, 0], "cov": np.eye(3).tolist()}},
            ],
            422,
            "must be samples",
        ),
        (lambda o: [o[0], {"time": 1.0, "density": samples(np.zeros((30001, 3)))}], 413, "max_entropic_samples"),
    ],
)
def test_bad_snapshots_say_what_is_wrong(client, change, status, words):
    rng = np.random.default_rng(0)
    obs = [{"time": float(t), "density": samples(rng.normal(size=(20, 3)))} for t in range(2)]
    r = client.post("/v1/models/identify", json={"observations": change(obs)})
    assert r.status_code == status and r.headers["content-type"] == "application/problem+json", r.text
    assert words in r.json()["detail"], r.json()


def test_options_of_the_other_space_are_refused(client):
    rng = np.random.default_rng(0)
    obs = [{"time": float(t), "density": samples(rng.normal(size=(20, 2)))} for t in range(2)]
    grid = {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]}
    for body, words in [
        ({"observations": obs, "time_steps": 8}, "time_steps is for identify on a grid"),
        ({"observations": obs, "grid": grid, "coupling": "lp"}, "coupling is for identify on samples"),
        ({"observations": obs, "coupling": "lp", "epsilon": 0.1}, "give coupling entropic"),
        (
            {"observations": [{**o, "density": samples(rng.normal(size=(6000, 2)))} for o in obs], "coupling": "lp"},
            "max_samples",
        ),
    ]:
        r = client.post("/v1/models/identify", json=body)
        assert r.status_code in (413, 422) and words in r.json()["detail"], r.text


def _decoded(value):
    """``value`` with every encoded array decoded to nested lists."""
    from models.arrays import decode_ndarray

    if isinstance(value, dict) and {"dtype", "shape", "data"} <= set(value):
        return np.asarray(decode_ndarray(value)).tolist()
    if isinstance(value, dict):
        return {k: _decoded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decoded(v) for v in value]
    return value


def _timeless(value):
    """``value`` without its ``seconds`` (the one thing two solves of one request differ in)."""
    if isinstance(value, dict):
        return {k: _timeless(v) for k, v in value.items() if k != "seconds"}
    if isinstance(value, list):
        return [_timeless(v) for v in value]
    return value


def test_a_stored_identify_result_fetched_as_base64_is_the_json_one():
    """A job's result re-encoded a horizon at a time (on samples and on a grid) decodes to the
    numbers of its JSON form, and its JSON form is the direct answer's."""
    from service.endpoints.modelling import IDENTIFY

    rng = np.random.default_rng(4)
    on_samples = {
        "observations": [{"time": float(t), "density": samples(rng.normal(size=(50, 4)) + t)} for t in range(3)]
    }
    with jobs_client() as c:
        for body in (on_samples, IDENTIFY["gaussians"]["value"]):
            job = submit(c, "identify", body)
            assert wait_for(c, job["id"], finished)["state"] == "succeeded"
            plain = c.get(f"/v1/jobs/{job['id']}/result").json()
            encoded = c.get(f"/v1/jobs/{job['id']}/result?arrays=base64").json()
            assert encoded != plain and _decoded(encoded) == plain
            assert _timeless(plain) == _timeless(c.post("/v1/models/identify", json=body).json())
