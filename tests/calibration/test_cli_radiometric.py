"""``btfkit calibrate noise``, ``calibrate radiometry`` and ``check --radiometry`` end to end on a small
simulated dome: the figures ``--json`` prints, the calibration file, and errors as one line."""

from __future__ import annotations

import json

import pytest

from btfkit.cli.main import main
from btfkit.config import BoardConfig, CameraConfig, IntrinsicsPrior, PosePrior, default_rig
from btfkit.config.loading import dump_toml
from btfkit.rig.sim.dome import SimDome
from btfkit.rig.sim.radiometric_scenes import photon_transfer_frames
from btfkit.store.calibration import read_calibration


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    """Two 320×240 cameras, two lights 10 % / 5 % off their nominal brightness / colour."""
    rig = default_rig()
    cams = [
        CameraConfig(id="a", serial="S1", pose=PosePrior(position=(0.0, 0.0, 0.6), up=(0.0, 1.0, 0.0)),
                     intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0)),
        CameraConfig(id="b", serial="S2", pose=PosePrior(position=(0.3, 0.0, 0.519615), up=(0.0, 0.0, 1.0)),
                     intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0)),
    ]
    board = BoardConfig(squares_x=6, squares_y=5, square_length_m=0.008, marker_length_m=0.006, dictionary="DICT_4X4_50")
    sim = rig.sim.model_copy(update={"light_intensity_spread": 0.1, "light_colour_spread": 0.05})
    small = rig.model_copy(update={"cameras": cams, "lights": rig.lights[1:3], "board": board, "sim": sim})
    path = tmp_path_factory.mktemp("rig") / "small.toml"
    path.write_text(dump_toml(small))
    return path, small


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_noise_then_radiometry_then_check(tmp_path, rig_file, capsys):
    path, rig = rig_file
    r = ["--rig", str(path)]
    noise, lights = tmp_path / "noise.json", tmp_path / "lights.json"
    assert main(["calibrate", "noise", "--sim", "--exposures", "5", "--out", str(noise), "--json", *r]) == 0
    out = _json(capsys)
    assert set(out["cameras"]) == {"a", "b"}
    for cam in out["cameras"].values():
        assert cam["n_flat_pairs"] == 5 and cam["n_dark_pairs"] == 5
        for ch in cam["channels"].values():
            assert abs(ch["gain_error_percent"]) < 5 and abs(ch["read_noise_error_percent"]) < 5
    assert set(read_calibration(noise).noise["cameras"]) == {"a", "b"}

    assert main(["calibrate", "radiometry", "--sim", "--calibration", str(noise), "--out", str(lights), "--json", *r]) == 0
    out = _json(capsys)
    assert out["lights"] == 2 and out["frames"] == 2 * 2 + 2  # each light and the all-off frame, per camera
    assert out["max_intensity_error_percent"] < 1 and out["max_delta_e_2000"] < 0.5
    cal = read_calibration(lights)
    assert cal.noise and set(cal.lights_radiometry["lights"]) == {l.id for l in rig.lights}  # noise kept

    check = ["calibrate", "check", "--reference", str(lights), "--sim", "--radiometry", "--json", *r]
    assert main(check) == 0
    assert all(l["passed"] for l in _json(capsys)["lights"])
    assert main(check + ["--sim-drift", f"{rig.lights[0].id}=0.95"]) == 1
    out = _json(capsys)
    assert not out["passed"] and [l["passed"] for l in out["lights"]] == [False, True]


def test_errors_are_one_line(tmp_path, rig_file, capsys):
    path, rig = rig_file
    frames = photon_transfer_frames(SimDome(rig), "a", [0.01, 0.02])
    a, b = tmp_path / "a.dng", tmp_path / "b.dng"
    a.write_bytes(frames["flat"][0][0])
    b.write_bytes(frames["flat"][1][1])
    cal = tmp_path / "cal.json"
    out = tmp_path / "out.json"
    assert main(["calibrate", "noise", "--sim", "--camera", "a", "--exposures", "3", "--out", str(cal),
                 "--rig", str(path), "-q"]) == 0
    capsys.readouterr()
    assert main(["calibrate", "noise", str(a), str(b), "--dark", str(a), str(a), "--camera", "a",
                 "--calibration", str(cal), "--out", str(out), "--rig", str(path)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "must share one exposure time (0.01 s and 0.02 s)" in err[0]
    assert not out.exists()
    assert main(["calibrate", "radiometry", str(tmp_path), "--out", str(out), "--rig", str(path)]) != 0
    assert "give --calibration FILE" in capsys.readouterr().err
    assert main(["calibrate", "radiometry", str(tmp_path), "--calibration", str(cal), "--out", str(out),
                 "--rig", str(path)]) != 0
    assert "no light folders" in capsys.readouterr().err
    assert not out.exists()
