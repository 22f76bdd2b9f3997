"""Auto exposure: brackets until the sample region is (nearly) unsaturated or
the camera's shortest exposure; what stays saturated is reported, verified
and warned about."""

import json
import subprocess
import sys

import numpy as np
import pytest

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.processing.build import build_cube, noise_model_from_rig
from btfkit.rig.exposure import SHORTEST_EXPOSURE_S, STOP_SHORTEST, STOP_TARGET, region_saturated_fraction, sample_region
from btfkit.rig.session import run_session
from btfkit.rig.session_report import write_session_report
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.store.calibration import read_calibration, write_calibration
from btfkit.store.cube import mask_statistics
from btfkit.store.dataset import open_dataset

# the README's example plan
README_EXPOSURE = ExposureConfig(mode="auto", brackets_s=[0.125], step_stops=4.0)

# the pairs of the simulated dome with the sharpest highlights (a light at or
# near a camera's mirror direction), and a light that needs no bracket there
HIGHLIGHT_PAIRS = [("cam0", "L00"), ("cam1", "L06"), ("cam2", "L05")]


def rig_of(cams, lights, sensitivity_factor=1.0):
    rig = default_rig()
    sensor = rig.sim.sensor
    sensor = sensor.model_copy(update={"sensitivity": tuple(s * sensitivity_factor for s in sensor.sensitivity)})
    return rig.model_copy(update={
        "cameras": [c for c in rig.cameras if c.id in cams], "lights": [l for l in rig.lights if l.id in lights],
        "sim": rig.sim.model_copy(update={"sensor": sensor})})


def capture(rig, exposure, out):
    dome = SimDome(rig)
    report = run_session(rig, SessionPlan(sample_id="x", exposure=exposure), out,
                         {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome),
                         write_sim_truth=lambda p: write_calibration(p, dome.true_calibration()))
    write_session_report(report)
    return dome, report


def test_sample_region_covers_the_sample_and_little_else():
    rig = default_rig()
    for cam in rig.cameras:
        corners, (w, h) = sample_region(cam, rig.sample)
        # 24 mm at 0.6 m through f = 4800 px: about 192 px a side (foreshortened for oblique cameras)
        x, y = corners[:, 0], corners[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        cos_view = cam.pose.position[2] / np.linalg.norm(cam.pose.position)
        expected = (0.024 * 4800 / 0.6) ** 2 * cos_view
        assert area == pytest.approx(expected, rel=0.05)
        assert (x > 0).all() and (x < w).all() and (y > 0).all() and (y < h).all()


def test_readme_plan_brackets_until_the_sample_is_unsaturated(tmp_path):
    """The README's plan on the dome's brightest highlights: the shortest
    exposure the plan needs leaves at most 0.1 % of each sample region
    saturated, and the cube has fewer than 0.1 % saturated samples."""
    cams = sorted({c for c, _ in HIGHLIGHT_PAIRS})
    lights = sorted({l for _, l in HIGHLIGHT_PAIRS})
    rig = rig_of(cams, lights)
    dome, report = capture(rig, README_EXPOSURE, tmp_path / "s")
    assert report.complete
    for pair in HIGHLIGHT_PAIRS:
        pe = report.exposure[pair]
        # 0.125 s → 7.8 ms → 0.49 ms → 0.1 ms: the highlight needs the camera's shortest exposure
        assert pe.brackets == 4 and pe.shortest_s == pytest.approx(SHORTEST_EXPOSURE_S)
        assert pe.stop == STOP_TARGET and pe.saturated_fraction <= 0.001
        # what the fourth bracket fixed: the third left a good part of the region saturated
        third = report.dataset.frames_for(*pair)[2]
        region = sample_region(rig.camera(pair[0]), rig.sample)
        assert region_saturated_fraction(report.dataset.frame_path(third).read_bytes(), region) > 0.01
    assert report.saturated == {}
    assert "SATURATED" not in (tmp_path / "s" / "report.txt").read_text()
    ds = open_dataset(tmp_path / "s")
    assert ds.warnings() == []
    cal = read_calibration(tmp_path / "s" / "calibration.json")
    g, rn = noise_model_from_rig(ds.rig)
    cube = build_cube(ds, cal, tmp_path / "cube.zarr", gain_e_per_dn=g, read_noise_dn=rn, workers=1)
    stats = mask_statistics(cube)
    assert stats["reasons"]["saturated"]["fraction"] < 0.001


def test_unreachable_target_lists_the_saturated_pairs(tmp_path):
    """A sensor 8× as sensitive: cam0's mirror highlight of L00 saturates even
    at the shortest exposure.  The session says so (report.txt, report.json),
    `dataset verify` warns but passes, `process` warns with the mask statistics."""
    rig = rig_of(["cam0"], ["L00", "L01"], sensitivity_factor=8.0)
    _, report = capture(rig, README_EXPOSURE, tmp_path / "s")
    assert report.complete
    assert set(report.saturated) == {("cam0", "L00")}
    pe = report.saturated[("cam0", "L00")]
    assert pe.stop == STOP_SHORTEST and pe.shortest_s == pytest.approx(SHORTEST_EXPOSURE_S)
    assert pe.saturated_fraction > 0.01
    text = (tmp_path / "s" / "report.txt").read_text()
    assert "SATURATED      1 pair(s)" in text and "camera cam0 / light L00" in text and STOP_SHORTEST in text
    saved = json.loads((tmp_path / "s" / "report.json").read_text())["saturated"]
    assert [(e["camera"], e["light"]) for e in saved] == [("cam0", "L00")]
    assert saved[0]["fraction"] == pytest.approx(pe.saturated_fraction)

    def btfkit(*args):
        return subprocess.run([sys.executable, "-m", "btfkit", *args], capture_output=True, text=True, timeout=300)

    p = btfkit("dataset", "verify", str(tmp_path / "s"))
    assert p.returncode == 0, p.stdout + p.stderr  # nothing is missing: a warning, not a problem
    warnings = [l for l in p.stdout.splitlines() if l.startswith("warning:")]
    assert len(warnings) == 1 and "camera cam0 under light L00" in warnings[0] and "0.10 ms" in warnings[0]
    p = btfkit("--quiet", "process", str(tmp_path / "s"), "--out", str(tmp_path / "cube.zarr"), "--workers", "1")
    assert p.returncode == 0, p.stderr
    assert "saturated" in p.stdout and "valid samples" in p.stdout
    assert "warning:" in p.stderr and "saturated" in p.stderr
    # the statistics printed are the cube's
    from btfkit.store.cube import open_cube

    stats = mask_statistics(open_cube(tmp_path / "cube.zarr"))
    assert f"{100 * stats['reasons']['saturated']['fraction']:.3f} %" in p.stdout
    assert stats["reasons"]["saturated"]["fraction"] > 0.001
    # a kill before the manifest caught up: the journal brings the saturated pair back on resume
    m = json.loads((tmp_path / "s" / "manifest.json").read_text())
    m["saturated_pairs"], m["pairs_done"] = [], []
    (tmp_path / "s" / "manifest.json").write_text(json.dumps(m))
    ds = open_dataset(tmp_path / "s")
    assert ds.warnings() == []
    ds.recover()
    assert ds.warnings() == open_dataset(tmp_path / "s").warnings() and len(ds.warnings()) == 1


def test_max_brackets_caps_and_says_so(tmp_path):
    rig = rig_of(["cam0"], ["L00"])
    _, report = capture(rig, README_EXPOSURE.model_copy(update={"max_brackets": 2}), tmp_path / "s")
    pe = report.exposure[("cam0", "L00")]
    assert pe.brackets == 2 and pe.stop == "max_brackets reached" and pe.saturated_fraction > 0.001
    assert ("cam0", "L00") in open_dataset(tmp_path / "s").saturated_pairs
