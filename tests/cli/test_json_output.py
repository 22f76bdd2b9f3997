"""``--json`` on every command that reports: stdout is one JSON document
(no NaN, which JSON has not) carrying the facts the text shows."""

import json
import subprocess
import sys

import pytest

from btfkit.config import ExposureConfig, SessionPlan, default_rig
from btfkit.rig.session import run_session
from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
from btfkit.store.calibration import write_calibration


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "btfkit", *args], capture_output=True, text=True, timeout=600,
                          env=env)


def doc(p):
    assert p.returncode in (0, 1), p.stderr
    assert "Traceback" not in p.stderr
    return json.loads(p.stdout)  # strict: NaN or text around it fails


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("json")
    dome = SimDome(default_rig(), seed=1)
    rig = dome.rig
    plan = SessionPlan(sample_id="json", lights=["L00"], exposure=ExposureConfig(mode="fixed", brackets_s=[0.01]))
    run_session(rig, plan, tmp / "s", {c.id: SimCamera(dome, c.id) for c in rig.cameras}, SimLights(dome))
    write_calibration(tmp / "cal.json", dome.true_calibration())
    return tmp, rig


def test_dataset_verify_and_process(session):
    tmp, rig = session
    v = doc(run("dataset", "verify", str(tmp / "s"), "--json"))
    assert v["intact"] is True and v["problems"] == [] and v["frames"] == len(rig.cameras)
    p = doc(run("process", str(tmp / "s"), "--out", str(tmp / "c.zarr"), "--calibration", str(tmp / "cal.json"),
                "--json", "--quiet"))
    assert p["shape"][1] == 1 and p["mask"]["samples"] == p["shape"][0] * p["shape"][2] * p["shape"][3]
    assert 0 < p["mask"]["valid_fraction"] <= 1


def test_rig_schedule_config_and_board(tmp_path):
    rows = doc(run("rig", "list", "--json"))
    assert rows["ok"] is True and {d["kind"] for d in rows["devices"]} == {"camera", "lights"}
    q = doc(run("schedule", "list", "--queue", str(tmp_path / "q"), "--json"))
    assert q["entries"] == []
    rig = tmp_path / "rig.toml"
    from importlib import resources

    rig.write_text(resources.files("btfkit.config").joinpath("default_rig.toml").read_text())
    assert doc(run("config", "check", str(rig), "--json"))["valid"] is True
    b = doc(run("calibrate", "board", "--out", str(tmp_path / "board"), "--dpi", "50", "--json"))
    assert b["png"].endswith(".png") and b["board"]["squares_x"] > 0


def test_selftest(tmp_path):
    s = doc(run("rig", "selftest", "--json"))
    assert s["passed"] is True and all(c["passed"] for c in s["checks"]) and s["checks"]
    assert s["skipped"] == 0 and {c["status"] for c in s["checks"]} == {"pass"}


def test_selftest_reports_a_check_it_could_not_run_as_skipped(tmp_path):
    """No light controller: the cameras' lit − dark check is "skipped" (not "pass"), the controller
    "fail", and the selftest does not pass (exit 1)."""
    from btfkit.config.loading import dump_toml

    rig = default_rig()
    lc = rig.light_controller.model_copy(update={"port": str(tmp_path / "no-such-tty"), "timeout_s": 0.2,
                                                 "retries": 0})
    rig = rig.model_copy(update={"cameras": rig.cameras[:2], "lights": rig.lights[:2], "light_controller": lc})
    (tmp_path / "rig.toml").write_text(dump_toml(rig))
    p = run("rig", "selftest", "--rig", str(tmp_path / "rig.toml"), "--json")
    assert p.returncode == 1
    s = doc(p)
    status = {c["device"]: c["status"] for c in s["checks"]}
    assert s["passed"] is False and s["skipped"] == 2
    assert [status[f"camera {c.id}"] for c in rig.cameras] == ["skipped", "skipped"]
    assert sorted(status.values()).count("fail") == 1 and set(status.values()) == {"fail", "skipped"}


def test_process_does_not_replace_a_cube_of_other_inputs(session):
    """A cube at --out built from another calibration is refused without
    --force (nothing replaced); the same inputs rebuild it; --force replaces."""
    from btfkit.store.calibration import read_calibration
    from btfkit.store.cube import open_cube

    tmp, rig = session
    out = tmp / "c2.zarr"
    args = ["process", str(tmp / "s"), "--out", str(out), "--quiet"]
    assert run(*args, "--calibration", str(tmp / "cal.json")).returncode == 0
    first = open_cube(out).attrs["inputs"]
    cal = read_calibration(tmp / "cal.json")
    cal.lights[0].intensity = cal.lights[0].intensity * 2.0
    write_calibration(tmp / "cal2.json", cal)
    p = run(*args, "--calibration", str(tmp / "cal2.json"))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "built from other inputs is there (the calibration differs)" in p.stderr and "--force" in p.stderr
    assert open_cube(out).attrs["inputs"] == first  # untouched
    assert run(*args, "--calibration", str(tmp / "cal.json")).returncode == 0  # the same inputs: rebuilt
    assert run(*args, "--calibration", str(tmp / "cal2.json"), "--force").returncode == 0
    assert open_cube(out).attrs["inputs"]["calibration_sha256"] != first["calibration_sha256"]
