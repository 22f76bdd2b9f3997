"""Dome extrinsics against simulator ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.calibration.extrinsics import calibrate_dome, pose_difference, texel_grid_points
from btfkit.errors import DataError


def test_dome_poses_and_texel_projection(dome_calibration, small_dome, grid):
    """The sample's texel grid projects within 4× the reported worst 1-σ of
    where the true camera puts it, plus 0.05 px (the render's corner bias,
    test_board_detect); centres and orientations within 4σ + (0.3 mm, 0.02°),
    the same allowance carried to the pose; residual RMS below 0.2 px."""
    _intr, res, _ = dome_calibration
    pts = texel_grid_points(grid)
    for cid, true in small_dome.items():
        r = res.cameras[cid]
        err = np.linalg.norm(r.camera.project(pts) - true.project(pts), axis=1)
        assert err.max() < 4 * r.projection_sigma_max_px + 0.05, cid
        ang, dc = pose_difference(r.camera.R, r.camera.t, true.R, true.t)
        assert 1000 * dc < 4 * r.centre_sigma_mm * np.sqrt(3) + 0.3, cid
        assert ang < 4 * r.rotation_sigma_deg * np.sqrt(3) + 0.02, cid
        assert r.rms_px < 0.2
        assert r.projection_sigma_max_px < 0.2  # the dome views pin the texels down


def test_camera_without_shared_view_is_an_error(dome_calibration, board, grid):
    intr, _res, dets = dome_calibration
    lonely = {c: dict(per) for c, per in dets.items()}
    lonely["c2"] = {f: d for f, d in lonely["c2"].items() if f != 0}
    for f in list(lonely["c2"]):  # c2 shares nothing with anyone
        for c in ("c0", "c1"):
            lonely[c].pop(f, None)
    with pytest.raises(DataError, match="c2: share no board view with the reference frame 0"):
        calibrate_dome(lonely, intr, board, grid)


def test_rendered_views_noise_level_and_coverage(dome_calibration, small_dome, board, grid):
    """On rendered views (docs/calibration.md, "Uncertainty on rendered
    images"): the per-corner noise σ that the dome residuals give matches
    the true corner error (±25 %: χ² of ~10³ residuals is ±5 %, the rest
    allows for the detector's bias on foreshortened squares), and with the
    jittered render's independent corner errors the texel errors stay within
    4 × the reported worst 1-σ, with no factor for correlated errors."""
    from btfkit.calibration.board import board_corner_points, board_pose_on_holder
    from btfkit.rig.sim.board import DOME_BOARD_POSES

    _intr, res, dets = dome_calibration
    obj = board_corner_points(board)
    pts = texel_grid_points(grid)
    for cid, cam in small_dome.items():
        e = np.concatenate([d.image_points - cam.project(obj[d.ids] @ R.T + t)
                            for f, d in dets[cid].items() if d.ok
                            for R, t in [board_pose_on_holder(board, *DOME_BOARD_POSES[f])]])
        r = res.cameras[cid]
        assert np.sqrt(np.mean(e**2)) == pytest.approx(r.sigma_px, rel=0.25), cid
        err = np.linalg.norm(r.camera.project(pts) - cam.project(pts), axis=1)
        assert err.max() < 4 * r.projection_sigma_max_px, cid
