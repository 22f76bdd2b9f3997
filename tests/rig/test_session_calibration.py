"""The calibration travels with the data: the rig names it, the session copies
it at capture start (sha256, source, date), process uses it; the simulator's
truth is kept apart, for scoring."""

import json
import subprocess
import sys

import numpy as np
import pytest

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.config.loading import dump_toml
from btfkit.errors import ConfigError
from btfkit.pipeline import load_rig
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.store.calibration import read_calibration, session_calibration_path, write_calibration
from btfkit.store.dataset import open_dataset, sha256_file

PLAN = SessionPlan(sample_id="x", exposure=ExposureConfig(mode="fixed", brackets_s=[1 / 60]))


def tiny_rig(**update):
    rig = default_rig()
    return rig.model_copy(update={"cameras": rig.cameras[:1], "lights": rig.lights[:2], **update})


def capture(rig, out, *, sim_truth=True):
    dome = SimDome(rig)
    truth = (lambda p: write_calibration(p, dome.true_calibration())) if sim_truth else None
    return dome, run_session(rig, PLAN, out, {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome),
                             write_sim_truth=truth)


def btfkit(*args):
    return subprocess.run([sys.executable, "-m", "btfkit", *args], capture_output=True, text=True, timeout=300)


def a_measured_calibration(dome):
    """A calibration as `calibrate dome` would give: close to the truth, not equal to it."""
    cal = dome.true_calibration()
    cal.source = "btfkit calibrate dome"
    for c in cal.cameras:
        c.camera.K[0, 2] += 0.3  # a principal point 0.3 px off
    return cal


def test_the_embedded_rig_uses_the_simulators_truth_and_says_so(tmp_path):
    rig = tiny_rig()
    assert rig.calibration == "sim-truth"
    _, report = capture(rig, tmp_path / "s")
    s = tmp_path / "s"
    rec = open_dataset(s).manifest["calibration"]
    assert rec["origin"] == "simulator ground truth: the rig names 'sim-truth'"
    assert rec["file"] == "calibration.json" and rec["sim_truth"] == "sim-truth/calibration.json"
    assert (s / "calibration.json").read_bytes() == (s / "sim-truth" / "calibration.json").read_bytes()
    assert rec["sha256"] == sha256_file(s / "calibration.json")
    assert session_calibration_path(s) == s / "calibration.json"
    events = [json.loads(l) for l in (s / "journal.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds.index("calibration") < kinds.index("session_start") < kinds.index("frame")  # copied at the start
    assert events[kinds.index("calibration")]["sha256"] == rec["sha256"]


def test_the_rigs_own_calibration_is_copied_and_used_the_truth_kept_apart(tmp_path):
    rig = tiny_rig(calibration=None)
    dome = SimDome(rig)
    (tmp_path / "lab" / "cal").mkdir(parents=True)
    write_calibration(tmp_path / "lab" / "cal" / "dome.json", a_measured_calibration(dome))
    (tmp_path / "lab" / "rig.toml").write_text(dump_toml(rig.model_copy(update={"calibration": "cal/dome.json"})))
    loaded = load_rig(tmp_path / "lab" / "rig.toml")  # relative to the rig file, wherever we run from
    assert loaded.calibration == str((tmp_path / "lab" / "cal" / "dome.json").resolve())
    _, report = capture(loaded, tmp_path / "s")
    s = tmp_path / "s"
    rec = open_dataset(s).manifest["calibration"]
    assert rec["origin"] == "the rig's calibration"
    assert rec["source_path"] == loaded.calibration
    assert rec["sha256"] == sha256_file(tmp_path / "lab" / "cal" / "dome.json")
    assert rec["source_created"] == json.loads((s / "calibration.json").read_text())["created"]
    used = read_calibration(session_calibration_path(s))
    truth = read_calibration(s / "sim-truth" / "calibration.json")
    assert used.source == "btfkit calibrate dome" and truth.source != used.source
    assert used.cameras[0].camera.K[0, 2] == pytest.approx(truth.cameras[0].camera.K[0, 2] + 0.3)
    # a later recalibration does not change what the session carries
    write_calibration(tmp_path / "lab" / "cal" / "dome.json", dome.true_calibration())
    assert sha256_file(s / "calibration.json") == rec["sha256"]


def test_a_named_calibration_that_is_missing_stops_before_the_session(tmp_path):
    rig = tiny_rig(calibration=str(tmp_path / "nowhere.json"))
    with pytest.raises(ConfigError, match=r"rig file: calibration: .*nowhere.json: no such file"):
        capture(rig, tmp_path / "s")
    assert not (tmp_path / "s" / "manifest.json").exists()


def test_sim_truth_is_refused_for_real_cameras(tmp_path):
    rig = tiny_rig()
    rig = rig.model_copy(update={"cameras": [rig.cameras[0].model_copy(update={"transport": "usb"})]})
    with pytest.raises(ConfigError, match="'sim-truth' is the simulator's exact calibration, and this rig has real"):
        capture(rig, tmp_path / "s")
    assert not (tmp_path / "s" / "manifest.json").exists()


def test_no_calibration_is_a_one_line_error_naming_the_key_and_the_flag(tmp_path):
    """A rig with no calibration and no simulator truth (as a real rig): the
    session has none, and process says how to give one."""
    rig = tiny_rig(calibration=None)
    _, report = capture(rig, tmp_path / "s", sim_truth=False)
    assert not (tmp_path / "s" / "calibration.json").exists()
    assert "process needs --calibration" in open_dataset(tmp_path / "s").manifest["calibration"]["origin"]
    p = btfkit("process", str(tmp_path / "s"), "--out", str(tmp_path / "cube.zarr"))
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("btfkit: error: ")
    assert "calibration = " in err[0] and "--calibration" in err[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "cube.zarr").exists()
    p = btfkit("process", str(tmp_path / "s"), "--out", str(tmp_path / "cube.zarr"), "--calibration",
               str(tmp_path / "missing.json"))
    assert p.returncode == 2 and "missing.json: no such calibration file (given with --calibration)" in p.stderr


def test_capture_cli_carries_the_rigs_calibration(tmp_path):
    """Through the wires (`btfkit capture --rig`): the rig file's relative path,
    the truth apart, and `process` using the carried calibration by default."""
    rig = tiny_rig(calibration=None)
    dome = SimDome(rig)
    write_calibration(tmp_path / "dome-cal.json", a_measured_calibration(dome))
    (tmp_path / "rig.toml").write_text(dump_toml(rig.model_copy(update={"calibration": "dome-cal.json"})))
    plan = tmp_path / "plan.toml"
    plan.write_text('sample_id = "x"\n[exposure]\nmode = "fixed"\nbrackets_s = [0.01]\n')
    p = btfkit("--quiet", "capture", str(plan), "--out", str(tmp_path / "s"), "--rig", str(tmp_path / "rig.toml"))
    assert p.returncode == 0, p.stderr
    s = tmp_path / "s"
    assert sha256_file(s / "calibration.json") == sha256_file(tmp_path / "dome-cal.json")
    assert (s / "sim-truth" / "calibration.json").exists()
    assert "calibration    calibration.json: the rig's calibration" in (s / "report.txt").read_text()
    p = btfkit("--quiet", "process", str(s), "--out", str(tmp_path / "cube.zarr"), "--workers", "1")
    assert p.returncode == 0, p.stderr
    from btfkit.store.cube import open_cube

    assert np.isfinite(np.asarray(open_cube(tmp_path / "cube.zarr").data[...])).all()
