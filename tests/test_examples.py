"""examples/duffing.py against the live service: it runs and saves the service's figures."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def test_duffing_example_runs_and_writes_its_figures(live_server, tmp_path):
    spec = importlib.util.spec_from_file_location("duffing_example", ROOT / "examples" / "duffing.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    summary = module.main(["--url", live_server, "--grid", "24", "--time-steps", "8", "--out", str(tmp_path)])
    for name in ("duffing_data.png", "duffing_identify.png", "duffing_simulate.png"):  # the service's figures
        image = Image.open(tmp_path / name)
        assert image.format == "PNG" and image.size[0] == 1400, name
    assert len(summary["horizons"]) == 9 and summary["simulated"] == 9
    along = np.array(summary["w_along_flow"])  # W(η1, η(t)) along the true flow, t in [t1, t2]
    assert along[0] < 1e-6 and np.all(np.isfinite(along)) and along[-1] > 0.1
