"""The calibration file (version 2, reads version 1) and the pre-measurement check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfkit.calibration.board import board_pose_on_holder, rotation_about
from btfkit.calibration.check import CheckThresholds, check_calibration, write_check_report
from btfkit.calibration.detect import detect_board
from btfkit.calibration.output import calibration_from_results
from btfkit.errors import DataError
from btfkit.geometry import PinholeCamera
from btfkit.rig.sim.board import render_board
from btfkit.store.calibration import read_calibration, write_calibration


@pytest.fixture(scope="module")
def reference(dome_calibration, grid):
    return calibration_from_results(dome_calibration[1], grid)


def test_file_round_trip_keeps_uncertainty(tmp_path, reference):
    write_calibration(tmp_path / "cal.json", reference)
    back = read_calibration(tmp_path / "cal.json")
    for a, b in zip(reference.cameras, back.cameras):
        np.testing.assert_array_equal(a.camera.K, b.camera.K)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert a.covariance_params == b.covariance_params and a.stats == b.stats


def test_version_1_file_still_reads(tmp_path, reference):
    d = reference.to_dict()
    d["version"] = 1
    for c in d["cameras"]:
        c.pop("stats"), c.pop("covariance")
    (tmp_path / "v1.json").write_text(json.dumps(d))
    back = read_calibration(tmp_path / "v1.json")
    assert back.cameras[0].covariance is None and back.cameras[0].stats == {}
    d["cameras"][0]["covariance"] = {"params": ["fx"], "matrix": [[1.0, 0.0]]}
    d["version"] = 2
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(DataError, match=r"cameras\[0\].covariance.matrix: shape"):
        read_calibration(tmp_path / "bad.json")


def _moved(cam: PinholeCamera, angle_deg: float, shift_m) -> PinholeCamera:
    """The camera turned by ``angle_deg`` about its own x axis and moved by
    ``shift_m`` (dome frame)."""
    dR = rotation_about((1, 0, 0), np.deg2rad(angle_deg))
    R = dR @ cam.R
    c = cam.centre + np.asarray(shift_m)
    return PinholeCamera(cam.K, cam.dist, R, -R @ c, cam.width, cam.height, cam.name)


def test_check_flags_moved_camera_and_passes_the_others(tmp_path, small_dome, board, reference):
    """c1 turned by 0.03° and shifted 0.3 mm: ≈ 1.3 + 1.2 px on a 2400 px
    focal length, well above the 0.5 px limit; the unmoved cameras show only
    calibration + detection noise (≤ 0.1 px)."""
    truth = dict(small_dome)
    truth["c1"] = _moved(truth["c1"], 0.03, (0.0003, 0.0, 0.0))
    R, t = board_pose_on_holder(board)  # the reference placement (jig)
    dets = {c: detect_board(render_board(cam, board, R, t, blur_sigma_px=0.7, seed=i).image, board)
            for i, (c, cam) in enumerate(truth.items())}
    res = check_calibration(reference, dets, board)
    by = {c.id: c for c in res.cameras}
    assert not res.passed
    assert not by["c1"].passed and by["c1"].texel_max_px > 1.0
    assert by["c0"].passed and by["c2"].passed, res.lines()
    assert by["c0"].texel_max_px < 0.2 and by["c2"].texel_max_px < 0.2
    page = write_check_report(res, reference, tmp_path / "report")
    text = page.read_text()
    assert "FAILED" in text and 'alt="texel displacement of c1"' in text
    assert list((tmp_path / "report").iterdir()) == [page]  # one file: the figures are data: URIs
    import base64
    import re

    pngs = [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)]
    assert len(pngs) == 1 + len(res.cameras) and all(p[:8] == b"\x89PNG\r\n\x1a\n" and len(p) > 1000 for p in pngs)

    same = {c: detect_board(render_board(cam, board, R, t, blur_sigma_px=0.7, seed=10 + i).image, board)
            for i, (c, cam) in enumerate(small_dome.items())}
    ok = check_calibration(reference, same, board, CheckThresholds())
    assert ok.passed, ok.lines()


def test_check_fails_a_camera_that_sees_nothing(small_dome, board, reference):
    R, t = board_pose_on_holder(board, 0, 0, 0)
    dets = {c: detect_board(render_board(cam, board, R, t, seed=1).image, board) for c, cam in small_dome.items()}
    dets["c2"] = detect_board(np.zeros((240, 320), np.uint8), board)
    res = check_calibration(reference, dets, board)
    assert not res.passed and "only 0 corners" in res.cameras[2].line()
