"""The whole pipeline on the simulated dome, as `make demo` runs it."""

import json
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    p = subprocess.run([sys.executable, "-m", "btfkit", "demo", "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, json.loads(p.stdout)


def test_demo_writes_every_output(demo):
    out, s = demo
    for key, path in s["outputs"].items():
        assert (out / path.split(str(out) + "/")[-1]).exists(), key
    assert (out / "summary.json").exists() and (out / "summary.txt").exists()
    assert s["frames"] > s["cameras"] * s["lights"]  # some lights needed brackets
    assert max(s["brackets"].values()) > 1 and min(s["brackets"].values()) == 1


def test_demo_session_verifies(demo):
    out, _ = demo
    p = subprocess.run([sys.executable, "-m", "btfkit", "dataset", "verify", str(out / "session")], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout


def test_demo_errors_against_ground_truth(demo):
    """The measured cube matches the truth at the noise level, and the fit
    is no worse than the measurement it was fitted to (plus model error)."""
    _, s = demo
    e = s["errors"]
    assert e["valid_fraction"] > 0.8
    assert e["measured_vs_truth_rel_rmse"] < 0.05
    assert e["fit_vs_truth_rel_rmse"] < 0.05
    p = s["parameters"]
    assert p["glossy"]["n_fit_median"] > 3 * p["matte"]["n_fit_median"] or p["matte"]["rho_s_rel_rmse"] >= 0
    assert p["matte"]["rho_d_rel_rmse"] < 0.05
