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
    for key in ("session", "cube", "fit_zarr", "fit_exr", "preview", "error_map", "summary"):
        assert (out / s["outputs"][key].split(str(out) + "/")[-1]).exists(), key
    assert (out / "summary.json").exists()
    # auto exposure: lights whose highlight saturates got brackets, the others one frame
    assert max(s["brackets"].values()) > 1 and min(s["brackets"].values()) == 1
    from btfkit.store.cube import open_cube
    from btfkit.store.exr import read_exr_parts

    cube = open_cube(out / "cube.zarr")
    assert cube.shape == (s["cameras"], s["lights"], s["texels"][0], s["texels"][1], 3)
    exr = read_exr_parts(out / "fit" / "params.exr")
    assert {"diffuse", "specular", "lobe0", "error"} <= set(exr)
    assert all(np.isfinite(a).all() for part in exr.values() for a in part.values())


def test_demo_session_verifies(demo):
    out, _ = demo
    p = subprocess.run([sys.executable, "-m", "btfkit", "dataset", "verify", str(out / "session")], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout


def test_demo_errors_against_ground_truth(demo):
    """Measured values sit at the sensor's noise level; the fit, which
    averages that noise over its samples, is closer to the truth than the
    measurement; the recovered lobes are the simulated ones.

    Noise bound: a mid-range photosite holds ≈ 1.2·10⁴ e⁻ (≈ 0.9 % shot
    noise); binning and bilinear resampling only average it down, darker
    samples (grazing light, dark glossy base) raise it: 2 % bounds the RMS.
    """
    _, s = demo
    # the dome's lights are unequal; the session's calibration (the simulator's) holds what they emit
    assert s["calibration"]["origin"].startswith("simulator ground truth")
    assert s["calibration"]["lights_off_nominal_percent"] > 10
    e = s["errors"]
    assert e["valid_fraction"] > 0.95
    assert e["measured_vs_truth_rel_rmse"] < 0.02
    assert e["fit_vs_truth_rel_rmse"] < e["measured_vs_truth_rel_rmse"]
    p = s["parameters"]
    # the sharp and the anisotropic lobes are sampled on peak and flanks:
    # their exponents come back within a few per cent for the median texel
    assert p["glossy"]["n_median_rel_err"] < 0.02
    assert p["anisotropic"]["n_median_rel_err"] < 0.02
    assert p["glossy"]["rho_s_median_rel_err"] < 0.05
    # ρ_d is a least-squares average over ~100 samples per texel: no worse
    # than one sample's noise bound where the diffuse term dominates
    for region in ("matte", "anisotropic"):
        assert p[region]["rho_d_rel_rmse"] < 0.02
    # the glossy base lies under a lobe ~3000× brighter; this bound is a
    # regression guard, not derived from the noise
    assert p["glossy"]["rho_d_rel_rmse"] < 0.1
