"""The dome step's reported uncertainty covers the true error on *rendered*
board images (not only on synthetic corners with independent noise).

Each trial: a narrow camera of the tests' dome (f = 2400 px, 320×240) at a
random position (θ 0–45°, any φ, 0.6 m), the board in its reference
placement rendered (jittered 3×3 sub-pixel sampling, blur 0.7 px, 1 DN
noise) and detected; the camera pose is calibrated from that one view with
the intrinsics known (``refine_intrinsics=False``), so the error comes only
from the rendered corners.  Trials are independent (own camera, own render
seed)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom, chi2

from btfkit.calibration.board import board_pose_on_holder
from btfkit.calibration.detect import detect_board
from btfkit.calibration.extrinsics import calibrate_dome, texel_grid_points
from btfkit.calibration.intrinsics import IntrinsicsResult
from btfkit.rig.sim.board import render_board

from .conftest import make_camera


def _known_intrinsics(cam) -> IntrinsicsResult:
    """The true intrinsics as an intrinsics result (held fixed by the dome step)."""
    return IntrinsicsResult(K=cam.K, dist=cam.dist, model="k1k2", image_size=(cam.width, cam.height), params=[],
                            covariance=np.eye(6), rms_px=0.05, sigma_px=0.05, per_view_rms=np.zeros(1), n_points=0,
                            rvecs=[], tvecs=[])


def _trial(board, grid, seed, sampling="jittered"):
    """Mahalanobis² of the centre texel's pixel error under the reported covariance."""
    rng = np.random.default_rng(seed)
    th, ph = np.deg2rad(rng.uniform(0, 45)), rng.uniform(0, 2 * np.pi)
    pos = 0.6 * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]) + rng.normal(0, 0.002, 3)
    cam = make_camera(pos, name="c")
    R, t = board_pose_on_holder(board)
    det = detect_board(render_board(cam, board, R, t, blur_sigma_px=0.7, sampling=sampling, seed=seed).image, board)
    res = calibrate_dome({"c": {0: det}}, {"c": _known_intrinsics(cam)}, board, grid, refine_intrinsics=False)
    pts = texel_grid_points(grid, 3)[[4]]
    e = res.cameras["c"].camera.project(pts) - cam.project(pts)
    C = res.cameras["c"].projection_covariance(pts)
    return float(e[0] @ np.linalg.solve(C[0], e[0]))


@pytest.mark.slow
def test_reported_uncertainty_covers_rendered_error(board, grid):
    """Over 30 trials the true error is inside the reported 95 % ellipse
    (Mahalanobis² ≤ χ²₂(0.95)) at least as often as binomial(30, 0.95)
    allows at the 0.1 % level (≥ 24 of 30); a 1.6× under-reported spread
    (what the regular 3×3 render's correlated aliasing did on the dome) puts
    69 % inside and passes this bound with probability 0.13.  The mean
    Mahalanobis² (expected 2) stays below what 30 draws allow (χ²₆₀ / 30 <
    3.32 at the 0.1 % level), which a 1.6× spread (mean 5.1) fails."""
    m2 = np.array([_trial(board, grid, seed) for seed in range(30)])
    assert np.sum(m2 <= chi2.ppf(0.95, 2)) >= binom.ppf(0.001, 30, 0.95)
    assert m2.mean() < chi2.ppf(0.999, 60) / 30
