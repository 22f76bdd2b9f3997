"""Intrinsics: model choice, accuracy against ground truth, uncertainty
coverage, and clear failures on views that cannot determine a camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.stats import binom, chi2

from btfkit.calibration.board import board_corner_points
from btfkit.calibration.detect import BoardDetection, detect_board
from btfkit.calibration.intrinsics import calibrate_intrinsics, pixel_grid, _camera_rays
from btfkit.errors import FitError
from btfkit.rig.sim.board import board_poses_facing, render_board

from .conftest import make_camera

WIDE = dict(f=300.0, dist=(-0.25, 0.08, 0.0, 0.0, 0.0))


def synthetic_views(cam, board, poses, sigma, seed):
    """Exact corner projections plus Gaussian noise σ (what the uncertainty
    model assumes), as detections."""
    rng = np.random.default_rng(seed)
    obj = board_corner_points(board)
    out = []
    for R, t in poses:
        q = cam.project(obj @ R.T + t)
        keep = (q[:, 0] > 0) & (q[:, 0] < cam.width - 1) & (q[:, 1] > 0) & (q[:, 1] < cam.height - 1)
        ids = np.flatnonzero(keep).astype(np.int32)
        out.append(BoardDetection(ids, q[keep] + rng.normal(0, sigma, (keep.sum(), 2)), obj[keep], np.zeros(0), (cam.width, cam.height)))
    return out


def true_projection_error(res, cam, poses, pixels):
    """q − q_true for the quantity the uncertainty describes: the point at the
    working distance behind each pixel, fixed to the boards (mean of its
    board-frame coordinates over the views), projected by the true camera
    through the true board poses."""
    v = _camera_rays(res.K, res.dist, pixels)
    p = res.working_distance * v / np.linalg.norm(v, axis=1, keepdims=True)
    acc = np.zeros_like(p)
    for (Rb, tb), rv, tv in zip(poses, res.rvecs, res.tvecs):
        p_i = (p - tv) @ cv2.Rodrigues(rv)[0]
        acc += p_i @ (cam.R @ Rb).T + cam.R @ tb + cam.t
    acc /= len(poses)
    q = cv2.projectPoints(acc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)
    return q - pixels


def test_uncertainty_covers_true_error(board):
    """Over 30 seeds the true error at three pixels (centre, edge, corner) is
    inside the reported 95 % ellipse (Mahalanobis² ≤ χ²₂(0.95)) at least as
    often as a binomial(90, 0.95) allows at the 0.1 % level."""
    cam = make_camera((0.0, 0.0, 0.1), **WIDE)
    pix = np.array([[160.0, 120.0], [300.0, 120.0], [310.0, 230.0]])
    inside = 0
    for seed in range(30):
        poses = board_poses_facing(cam, board, 8, seed=seed, distance=0.07, fill=0.5)
        res = calibrate_intrinsics(synthetic_views(cam, board, poses, 0.1, seed), model="k1k2")
        e = true_projection_error(res, cam, poses, pix)
        C = res.projection_covariance(pix)
        m2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)
        inside += int(np.sum(m2 <= chi2.ppf(0.95, 2)))
    assert inside >= binom.ppf(0.001, 90, 0.95)
    assert inside <= 90  # and not vacuous: the ellipses are not huge
    assert res.projection_sigma_max_px < 1.0  # image corners lie beyond the boards (fill 0.5)


def test_model_choice_wide_lens_rendered(board):
    """A wide lens with k1, k2: BIC keeps radial terms (not "none", not
    merely k1); the calibrated camera projects within 3× its reported
    worst-case 1-σ uncertainty of the truth (plus 0.05 px for the render's
    corner bias, see test_board_detect) across the image."""
    cam = make_camera((0.0, 0.0, 0.1), **WIDE)
    poses = board_poses_facing(cam, board, 8, seed=4, distance=0.07, fill=0.5)
    dets = [detect_board(render_board(cam, board, R, t, blur_sigma_px=0.7, seed=i).image, board) for i, (R, t) in enumerate(poses)]
    res = calibrate_intrinsics(dets)
    assert res.model in ("k1k2", "k1k2p1p2", "k1k2p1p2k3")
    assert dict((m, b) for m, _, b in res.models)["k1"] > dict((m, b) for m, _, b in res.models)[res.model]
    pix = pixel_grid(320, 240, 7, 5)
    err = np.linalg.norm(true_projection_error(res, cam, [p for p, d in zip(poses, dets) if d.ok], pix), axis=1)
    assert err.max() < 3 * res.projection_sigma_max_px + 0.05
    assert res.rms_px < 0.2


def test_model_choice_no_distortion(board):
    """No distortion in the truth: the chosen model is not the largest."""
    cam = make_camera((0.0, 0.0, 0.6), dist=(0, 0, 0, 0, 0))
    poses = board_poses_facing(cam, board, 10, seed=1)
    res = calibrate_intrinsics(synthetic_views(cam, board, poses, 0.05, 1))
    assert res.model in ("none", "k1")
    assert res.sigma_px == pytest.approx(0.05, rel=0.25)  # ±25 %: χ² with ~300 dof


def test_near_parallel_views_fail_clearly(board):
    """Views all within 3° of fronto-parallel leave focal length and distance
    confounded: refused with a message, never returned."""
    cam = make_camera((0.0, 0.0, 0.6))
    poses = board_poses_facing(cam, board, 10, seed=2, min_tilt_deg=0.0, max_tilt_deg=3.0)
    with pytest.raises(FitError, match="camX: focal length undetermined"):
        calibrate_intrinsics(synthetic_views(cam, board, poses, 0.05, 2), name="camX")


def test_too_few_views(board):
    cam = make_camera((0.0, 0.0, 0.6))
    dets = synthetic_views(cam, board, board_poses_facing(cam, board, 2, seed=0), 0.05, 0)
    with pytest.raises(FitError, match="camY: 2 usable board views"):
        calibrate_intrinsics(dets, name="camY")
