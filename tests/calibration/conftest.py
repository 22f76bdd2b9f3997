"""Small simulated cameras and boards shared by the calibration tests.

The cameras are 320×240 with f = 2400 px, the dome's field of view at half
its resolution, so renders stay fast (the board is scaled up to match:
6×5 squares of 8 mm, 4×4-bit markers of 4 px per module at 0.6 m); one wide camera (f = 300 px) with
strong distortion checks the distortion models.
"""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.config import BoardConfig
from btfkit.geometry import PinholeCamera, SampleGrid, look_at


def make_camera(position, f=2400.0, size=(320, 240), dist=(-0.04, 0.02, 0.0, 0.0, 0.0), c=None, name="cam"):
    w, h = size
    cx, cy = ((w - 1) / 2 + 1.5, (h - 1) / 2 - 1.0) if c is None else c
    R, t = look_at(position, (0, 0, 0), up=(0, 0, 1) if abs(position[0]) + abs(position[1]) > 1e-9 else (0, 1, 0))
    return PinholeCamera([[f, 0, cx], [0, f, cy], [0, 0, 1]], dist, R, t, w, h, name=name)


@pytest.fixture(scope="session")
def board() -> BoardConfig:
    return BoardConfig(squares_x=6, squares_y=5, square_length_m=0.008, marker_length_m=0.006, dictionary="DICT_4X4_50")


@pytest.fixture(scope="session")
def small_dome():
    """Three cameras on a 0.6 m dome: θ = 0°, 30° (φ 0°) and 45° (φ 120°)."""
    def pos(theta, phi):
        th, ph = np.deg2rad(theta), np.deg2rad(phi)
        return 0.6 * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])

    return {
        "c0": make_camera(pos(0, 0), name="c0"),
        "c1": make_camera(pos(30, 0), dist=(-0.03, 0.0, 0.0, 0.0, 0.0), name="c1"),
        "c2": make_camera(pos(45, 120), dist=(-0.05, 0.03, 0.0, 0.0, 0.0), c=(157.0, 121.5), name="c2"),
    }


@pytest.fixture(scope="session")
def grid() -> SampleGrid:
    return SampleGrid(48, 48, 0.0005)


@pytest.fixture(scope="session")
def dome_calibration(small_dome, board, grid):
    """Intrinsics (6 rendered views per camera) and the dome calibration
    (the first 5 holder poses of DOME_BOARD_POSES) of the small dome."""
    from btfkit.calibration.detect import detect_board
    from btfkit.calibration.extrinsics import calibrate_dome
    from btfkit.calibration.intrinsics import calibrate_intrinsics
    from btfkit.rig.sim.board import DOME_BOARD_POSES, board_poses_facing, render_board, render_dome_frames

    intr = {}
    for k, (cid, cam) in enumerate(small_dome.items()):
        poses = board_poses_facing(cam, board, 6, seed=10 + k)
        dets = [detect_board(render_board(cam, board, R, t, blur_sigma_px=0.7, seed=100 * k + i).image, board)
                for i, (R, t) in enumerate(poses)]
        intr[cid] = calibrate_intrinsics(dets, name=cid)
    views = render_dome_frames(small_dome, board, DOME_BOARD_POSES[:5], seed=5, blur_sigma_px=0.7)
    dets = {c: {f: detect_board(v.image, board, source=f"{c}/{f}") for f, v in per.items()} for c, per in views.items()}
    return intr, calibrate_dome(dets, intr, board, grid), dets
