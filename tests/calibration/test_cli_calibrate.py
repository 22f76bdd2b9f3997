"""``btfkit calibrate``: every action end to end on a small simulated dome,
files from folders equal to ``--sim``, and errors as one-liners."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from btfkit.cli.main import main
from btfkit.config import BoardConfig, CameraConfig, IntrinsicsPrior, PosePrior, default_rig
from btfkit.config.loading import dump_toml
from btfkit.rig.sim.board import DOME_BOARD_POSES, render_dome_frames
from btfkit.rig.sim.dome import SimDome
from btfkit.rig.sim.mirror_sphere import render_mirror_sphere
from btfkit.store.calibration import read_calibration, read_intrinsics, write_calibration


@pytest.fixture(scope="module")
def small_rig_file(tmp_path_factory):
    """Two 320×240 cameras (θ 0° and 30°, f 2400 px) and two lights of the
    default rig, with the tests' board (see conftest)."""
    rig = default_rig()
    cams = [
        CameraConfig(id="a", serial="S1", pose=PosePrior(position=(0.0, 0.0, 0.6), up=(0.0, 1.0, 0.0)),
                     intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0, cx=161.0, cy=118.5, dist=(-0.04, 0.02, 0, 0, 0))),
        CameraConfig(id="b", serial="S2", pose=PosePrior(position=(0.3, 0.0, 0.519615), up=(0.0, 0.0, 1.0)),
                     intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0, cx=158.5, cy=120.0, dist=(-0.03, 0.0, 0, 0, 0))),
    ]
    board = BoardConfig(squares_x=6, squares_y=5, square_length_m=0.008, marker_length_m=0.006, dictionary="DICT_4X4_50")
    small = rig.model_copy(update={"cameras": cams, "lights": rig.lights[1:3], "board": board})
    path = tmp_path_factory.mktemp("rig") / "small.toml"
    path.write_text(dump_toml(small))
    return path, small


def test_calibrate_chain_on_the_simulated_dome(tmp_path, small_rig_file, capsys):
    """intrinsics --sim → dome --sim → lights --sim → check --sim, each exit 0
    with its file; the dome from a folder of PNG files of the same renders
    gives the same calibration (PNG is lossless: the same detections)."""
    rig_path, rig = small_rig_file
    r = ["--rig", str(rig_path)]
    intr, cal, cal2 = tmp_path / "intr.json", tmp_path / "cal.json", tmp_path / "cal2.json"
    assert main(["calibrate", "intrinsics", "--sim", "--views", "8", "--out", str(intr), *r]) == 0
    assert [c.id for c in read_intrinsics(intr)] == ["a", "b"]
    err = capsys.readouterr().err  # progress: a line per camera as it starts
    assert [l for l in err.splitlines() if l.startswith("intrinsics of camera")] == [
        "intrinsics of camera a (1/2): rendering 8 board views, detecting the corners, calibrating ...",
        "intrinsics of camera b (2/2): rendering 8 board views, detecting the corners, calibrating ..."]
    assert main(["calibrate", "dome", "--sim", "--intrinsics", str(intr), "--out", str(cal), *r]) == 0
    cap = capsys.readouterr()
    out = cap.out
    assert "texel error vs truth" in out and f"wrote {cal}" in out
    assert "detect (cameras): 2/2 (100%)" in cap.err and "bundle adjustment: 2 cameras, " in cap.err

    dome = SimDome(rig)
    frames = render_dome_frames(dome.cameras, rig.board, DOME_BOARD_POSES, seed=0, supersample=dome.supersample, blur_sigma_px=0.7)
    for cid, per in frames.items():
        (tmp_path / "frames" / cid).mkdir(parents=True)
        for f, v in per.items():
            cv2.imwrite(str(tmp_path / "frames" / cid / f"{f}.png"), v.image)
    from_files = tmp_path / "cal_files.json"
    assert main(["calibrate", "dome", str(tmp_path / "frames"), "--intrinsics", str(intr), "--out", str(from_files), *r]) == 0
    a, b = read_calibration(cal), read_calibration(from_files)
    for ca, cb in zip(a.cameras, b.cameras):
        np.testing.assert_allclose(ca.camera.K, cb.camera.K, rtol=1e-9)
        np.testing.assert_allclose(ca.camera.t, cb.camera.t, rtol=1e-9, atol=1e-12)

    capsys.readouterr()
    assert main(["calibrate", "lights", "--sim", "--calibration", str(cal), "--out", str(cal2), "--json", *r]) == 0
    lights = read_calibration(cal2).lights
    assert all(l.covariance is not None and np.trace(l.covariance) < 3 * 0.01**2 for l in lights)
    got = json.loads(capsys.readouterr().out)  # --json: the same facts, one document
    assert set(got["lights"]) == {l.id for l in lights}
    # the error within its own uncertainty: |e|² / σ² is χ² with 3 degrees of freedom (σ the RMS over axes)
    from scipy.stats import chi2

    bound = float(np.sqrt(chi2.ppf(0.999, 3)))
    assert all(v["error_vs_truth_mm"] <= bound * v["sigma_mm"] for v in got["lights"].values()), got["lights"]
    assert main(["calibrate", "check", "--sim", "--reference", str(cal2), "--report", str(tmp_path / "rep"), *r]) == 0
    out = capsys.readouterr().out
    assert "check PASSED" in out and (tmp_path / "rep" / "index.html").exists()
    assert main(["calibrate", "check", "--sim", "--reference", str(cal2), "--json", *r]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["passed"] is True and {c["id"] for c in got["cameras"]} == {"a", "b"}


def test_lights_from_a_folder(tmp_path, small_rig_file, capsys):
    """Mirror-sphere images in LIGHT/CAMERA files (float TIFF) move a light
    that the calibration puts 8 mm off towards the truth."""
    rig_path, rig = small_rig_file
    dome = SimDome(rig)
    cal = dome.true_calibration()
    lid = cal.lights[0].id
    truth = cal.lights[0].position.copy()
    cal.lights[0].position = truth + np.array([0.008, 0.0, 0.0])
    write_calibration(tmp_path / "cal.json", cal)
    centre = np.array([0.0, 0.0, 0.012])
    (tmp_path / "sphere" / lid).mkdir(parents=True)
    for i, (cid, cam) in enumerate(dome.cameras.items()):
        img = render_mirror_sphere(cam, centre, 0.012, truth, supersample=3, seed=i).image
        cv2.imwrite(str(tmp_path / "sphere" / lid / f"{cid}.tiff"), img)
    assert main(["calibrate", "lights", str(tmp_path / "sphere"), "--calibration", str(tmp_path / "cal.json"),
                 "--out", str(tmp_path / "cal2.json")]) == 0
    after = read_calibration(tmp_path / "cal2.json").light(lid).position
    assert np.linalg.norm(after - truth) < 0.008
    assert f"{lid}: " in capsys.readouterr().out


def test_board_command_writes_files(tmp_path, capsys):
    assert main(["calibrate", "board", "--out", str(tmp_path / "b"), "--dpi", "150"]) == 0
    assert (tmp_path / "b.png").stat().st_size > 0 and (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")


@pytest.mark.parametrize("argv,message", [
    (["check", "--reference", "{tmp}/none.json", "--sim"], "none.json: no such calibration file"),
    (["dome", "--out", "{tmp}/c.json"], "give the image folder or --sim"),
    (["dome", "{tmp}", "--out", "{tmp}/c.json", "--intrinsics", "{tmp}/bad.json"], "bad.json: format is not 'btfkit-intrinsics'"),
    (["intrinsics", "{tmp}/bad.json", "--out", "{tmp}/i.json"], "bad.json: not a readable image"),
    (["lights", "{tmp}/nowhere", "--calibration", "{tmp}/none.json", "--out", "{tmp}/c.json"], "none.json: no such calibration file"),
])
def test_errors_are_one_line(tmp_path, capsys, argv, message):
    (tmp_path / "bad.json").write_text(json.dumps({"format": "other"}))
    assert main(["calibrate", *[a.format(tmp=tmp_path) for a in argv]]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_calibration_of_other_images_is_not_replaced_without_force(tmp_path, small_rig_file, capsys):
    """calibrate lights: --out holding another calibration is refused (one
    line naming it and --force, the file as it was); the same inputs again
    leave it as it was; --force replaces it; --out = --calibration (the
    documented update in place) keeps the previous file as a dated backup
    and says so."""
    rig_path, rig = small_rig_file
    r = ["--rig", str(rig_path), "--quiet"]
    cal, out = tmp_path / "cal.json", tmp_path / "out.json"
    write_calibration(cal, SimDome(rig).true_calibration())

    def lights(seed, *more, into=out, source=cal):
        code = main(["calibrate", "lights", "--sim", "--calibration", str(source), "--out", str(into),
                     "--seed", str(seed), *r, *more])
        return code, capsys.readouterr()

    assert lights(0)[0] == 0
    first = out.read_bytes()
    code, cap = lights(1)
    lines = [l for l in cap.err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and str(out) in lines[0] and "--force" in lines[0], cap.err
    assert out.read_bytes() == first and not list(tmp_path.glob(".*partial*"))
    code, cap = lights(0)
    assert code == 0 and out.read_bytes() == first and "unchanged" in cap.err
    assert lights(1, "--force")[0] == 0
    forced = out.read_bytes()
    assert forced != first
    code, cap = lights(2, into=out, source=out)
    backups = sorted(tmp_path.glob("out.*.json"))
    assert code == 0 and len(backups) == 1 and backups[0].read_bytes() == forced
    assert f"kept the previous out.json as {backups[0]}" in cap.err
    assert out.read_bytes() != forced


def test_intrinsics_of_a_camera_are_not_replaced_without_force(tmp_path, small_rig_file, capsys):
    """Another calibration of a camera already in --out is refused (file as
    it was); adding a camera updates the file in place with a dated backup."""
    rig_path, _ = small_rig_file
    out = tmp_path / "intr.json"

    def intrinsics(camera, seed, *more):
        code = main(["calibrate", "intrinsics", "--sim", "--camera", camera, "--views", "8", "--seed", str(seed),
                     "--out", str(out), "--rig", str(rig_path), "--quiet", *more])
        return code, capsys.readouterr()

    code, cap = intrinsics("a", 0)
    assert code == 0, cap.err
    first = out.read_bytes()
    code, cap = intrinsics("a", 1)
    assert code == 2 and str(out) in cap.err and "--force" in cap.err and out.read_bytes() == first
    code, cap = intrinsics("b", 0)
    backups = list(tmp_path.glob("intr.*.json"))
    assert code == 0 and len(backups) == 1 and backups[0].read_bytes() == first and "kept the previous" in cap.err
    assert [c.id for c in read_intrinsics(out)] == ["a", "b"]
