"""Boards, printable files, simulated board images and ChArUco detection."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from btfkit.calibration.board import (
    board_corner_points, board_pose_on_holder, board_size_m, board_to_sample_reference,
    charuco_board, write_board_pdf, write_board_png,
)
from btfkit.calibration.detect import detect_board, detect_markers, marker_poses, require_corners
from btfkit.config import BoardConfig
from btfkit.errors import ConfigError, DataError
from btfkit.rig.sim.board import render_board

from .conftest import make_camera

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "aruco"


def test_board_geometry_and_reference_placement(board):
    pts = board_corner_points(board)
    assert pts.shape == ((board.squares_x - 1) * (board.squares_y - 1), 3)
    np.testing.assert_allclose(pts[0], [board.square_length_m, board.square_length_m, 0])
    R, t = board_to_sample_reference(board)
    w, h = board_size_m(board)
    np.testing.assert_allclose(R @ [w / 2, h / 2, 0] + t, 0, atol=1e-15)  # centre on the sample origin
    np.testing.assert_allclose(R @ [0, 0, -1], [0, 0, 1])  # printed face up
    assert np.linalg.det(R) == pytest.approx(1.0)
    R2, t2 = board_pose_on_holder(board, 30, 0, 0)
    assert np.degrees(np.arccos((R2 @ [0, 0, -1])[2])) == pytest.approx(30.0)


def test_unknown_dictionary_and_too_small_dictionary():
    with pytest.raises(ConfigError, match="unknown ArUco dictionary"):
        charuco_board(BoardConfig(squares_x=5, squares_y=5, square_length_m=0.01, marker_length_m=0.007, dictionary="DICT_9X9"))
    with pytest.raises(ConfigError, match="need 55 markers"):
        charuco_board(BoardConfig(squares_x=11, squares_y=10, square_length_m=0.01, marker_length_m=0.007, dictionary="DICT_4X4_50"))


def test_printable_png_is_at_physical_scale(tmp_path, board):
    """The PNG's square pitch in pixels equals square length × DPI (to the
    one-pixel rounding of matplotlib's axes placement), and it detects."""
    dpi = 600
    p = write_board_png(tmp_path / "b.png", board, dpi=dpi)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    margin = 0.01
    w, h = board_size_m(board)
    assert img.shape[1] == pytest.approx((w + 2 * margin) / 0.0254 * dpi, abs=1)
    det = detect_board(img, board)
    assert det.ok and det.n == (board.squares_x - 1) * (board.squares_y - 1)
    # corner spacing along a row, pixels per square
    row = det.image_points[np.argsort(det.ids)][: board.squares_x - 1]
    pitch = np.median(np.diff(row[:, 0]))
    assert pitch == pytest.approx(board.square_length_m / 0.0254 * dpi, abs=0.6)


def test_printable_pdf_page_size(tmp_path, board):
    p = write_board_pdf(tmp_path / "b.pdf", board)
    text = p.read_bytes()
    assert text.startswith(b"%PDF")
    import re

    box = [float(v) for v in re.search(rb"/MediaBox \[\s*([\d.\s]+)\]", text).group(1).split()]
    w, h = board_size_m(board)
    assert box[2] == pytest.approx((w + 0.02) / 0.0254 * 72, abs=0.01)  # points, 1/72 inch


@pytest.mark.parametrize("tilt,found,rms", [(0, 1.0, 0.1), (40, 1.0, 0.1), (65, 0.5, 0.3)])
def test_detection_matches_ground_truth(board, tilt, found, rms):
    """Corners within 0.1 px RMS of the truth: the render's jittered 3×3
    sub-pixel samples place an edge to ~0.1 px per pixel, independently from
    pixel to pixel, which cornerSubPix averages down over its window (≈ 0.05
    px measured); noise (1 DN of 200 contrast) adds ~0.01 px.
    At 65° the markers are 1.7 px per module across: some are not decoded,
    and the corners next to them are not returned (never returned wrong);
    squares 13 px across put marker edges in cornerSubPix's window, a bias
    of up to ~0.3 px."""
    cam = make_camera((0.0, 0.0, 0.6))
    R, t = board_pose_on_holder(board, tilt, 30, 20)
    v = render_board(cam, board, R, t, blur_sigma_px=0.7, seed=3)
    det = detect_board(v.image, board)
    assert det.ok and det.n >= found * int(v.visible.sum())
    err = np.linalg.norm(det.image_points - v.corners[det.ids], axis=1)
    assert np.sqrt(np.mean(err**2)) < rms and err.max() < 3 * rms


def test_legacy_pattern_even_rows():
    """An even-row board printed in the pre-4.6 layout is found only when the
    config says so; the wrong setting finds no corners (not wrong ones)."""
    legacy = BoardConfig(squares_x=6, squares_y=4, square_length_m=0.008, marker_length_m=0.006, dictionary="DICT_4X4_50", legacy_pattern=True)
    modern = legacy.model_copy(update={"legacy_pattern": False})
    cam = make_camera((0.0, 0.0, 0.5))
    R, t = board_pose_on_holder(legacy, 20, 10, 5)
    v = render_board(cam, legacy, R, t, blur_sigma_px=0.7, seed=1)
    good = detect_board(v.image, legacy)
    assert good.ok and np.linalg.norm(good.image_points - v.corners[good.ids], axis=1).max() < 0.3
    bad = detect_board(v.image, modern)
    assert not bad.ok and bad.n == 0


def test_grazing_view_fails_clearly(board):
    cam = make_camera((0.0, 0.0, 0.6))
    R, t = board_pose_on_holder(board, 82, 0, 0)
    det = detect_board(render_board(cam, board, R, t, seed=1).image, board, source="grazing.png")
    assert not det.ok
    with pytest.raises(DataError, match="grazing.png: no ChArUco corners"):
        require_corners(det)


def test_partial_occlusion_and_blur(board):
    """A hand over half the board: only visible corners come back, each
    correct; heavy blur (σ = 1.5 px) still detects within 0.3 px."""
    cam = make_camera((0.0, 0.0, 0.6))
    R, t = board_pose_on_holder(board, 25, 60, 10)
    hand = [[0, 0], [170, 0], [150, 240], [0, 240]]
    v = render_board(cam, board, R, t, occluders=[hand], blur_sigma_px=1.5, seed=2)
    det = detect_board(v.image, board)
    assert det.ok and 0 < det.n < 20
    assert v.visible[det.ids].all()
    assert np.linalg.norm(det.image_points - v.corners[det.ids], axis=1).max() < 0.3


def test_few_corners_reported(board):
    cam = make_camera((0.0, 0.0, 0.6))
    R, t = board_pose_on_holder(board, 0, 0, 0)
    hand = [[0, 0], [200, 0], [200, 240], [0, 240]]
    v = render_board(cam, board, R, t, occluders=[hand], seed=2)
    det = detect_board(v.image, board, min_corners=10, source="strip")
    assert not det.ok and det.message.startswith("strip: ") and "ChArUco corners" in det.message


@pytest.mark.skipif(not (DATA / "single_markers_photo.jpg").exists(), reason="shared data absent")
def test_real_photo_markers():
    """The real photo: the six documented ids; with the camera's own
    intrinsics every marker is in front of the camera, faces it, and all six
    are coplanar (normals within 8°, centres within 5 % of their spread of a
    plane): they are printed on one sheet.  Marker size is not documented;
    the checks do not depend on it."""
    img = cv2.imread(str(DATA / "single_markers_photo.jpg"))
    ids, corners = detect_markers(img, "DICT_6X6_250")
    assert ids.tolist() == [23, 40, 62, 98, 124, 203]
    fs = cv2.FileStorage(str(DATA / "camera_params.yml"), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    assert K[0, 0] == pytest.approx(628.158)
    R, t = marker_poses(corners, 0.05, K, dist)
    assert (t[:, 2] > 0).all()
    normals = R[:, :, 2]
    assert (normals[:, 2] < 0).all()  # z out of the marker points back at the camera
    mean = normals.mean(axis=0) / np.linalg.norm(normals.mean(axis=0))
    assert np.degrees(np.arccos(normals @ mean)).max() < 8
    s = np.linalg.svd(t - t.mean(axis=0), compute_uv=False)
    assert s[2] / s[0] < 0.05
