"""Intrinsics accuracy and time against the number of board views, so that a
technician can pick how many to take.

A simulated camera (the default rig's ``cam0``: 640×480, f = 4800 px, radial
and tangential distortion) sees the rig's board waved in front of it
(rendered, detected); for each number of views and seed the calibration
(model choice by BIC + covariance) is compared with the ground truth:

* Δf, Δc: focal length and principal point error (pixels);
* distortion: RMS over the image of the pixel shift that the distortion
  error alone causes (true K, estimated vs true coefficients);
* projection error: RMS over the image of the error of what the uncertainty
  describes (the point at the working distance fixed to the boards,
  :mod:`btfkit.calibration.intrinsics`), beside the reported 1-σ (RMS) and
  their ratio (≈ 1 to 1.4 when the uncertainty is right: the error is 2-D,
  the 1-σ is that of the worst direction);
* time of detection and of the calibration, and as a ratio to
  ``cv2.calibrateCamera`` with the full 5-coefficient model on the same
  corners, measured in the same run (whose projection error is shown too).

Medians over the seeds; "refused" counts calibrations that said the views
do not determine the camera (never a silently bad one).

``--inits``: the dome step's two initialisations (``calibrate_dome(init=…)``:
PnP chained from the reference frame, or ``cv2.calibrateMultiviewExtended``)
on a three-camera dome (the tests' cameras: θ 0°, 30°, 45°; f 2400 px;
7 holder poses), per seed: the initial poses' worst rotation (°) and centre
(mm) error against the truth, the final worst texel error (px), the bundle
adjustment's residual evaluations and the CPU time of ``calibrate_dome``.

    python benchmarks/bench_calibration.py [--smoke] [--seeds S] [--views 4,6,8,12,16,24] [--inits]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from btfkit.calibration.detect import MIN_CORNERS, detect_board
from btfkit.calibration.intrinsics import DISTORTION_MODELS, _camera_rays, calibrate_intrinsics, pixel_grid
from btfkit.config import BoardConfig, default_rig
from btfkit.errors import FitError
from btfkit.geometry import PinholeCamera, look_at
from btfkit.rig.sim.board import board_poses_facing, render_board
from btfkit.rig.sim.dome import camera_from_config


def board_fixed_error(K, dist, rvecs, tvecs, cam, poses, pixels, distance):
    """Projection error (n, 2) at ``pixels`` of the point at ``distance`` fixed
    to the boards (mean of its board-frame coordinates over the views),
    projected by the true camera through the true board poses."""
    v = _camera_rays(K, dist, pixels)
    p = distance * v / np.linalg.norm(v, axis=1, keepdims=True)
    acc = np.zeros_like(p)
    for (Rb, tb), rv, tv in zip(poses, rvecs, tvecs):
        p_i = (p - np.ravel(tv)) @ cv2.Rodrigues(np.ravel(rv))[0]
        acc += p_i @ (cam.R @ Rb).T + cam.R @ tb + cam.t
    acc /= len(poses)
    q = cv2.projectPoints(acc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)
    return q - pixels


def distortion_error(cam, dist, pixels) -> float:
    """RMS pixel shift over ``pixels`` from the distortion error alone."""
    xy = cam.undistort_normalized(pixels)
    pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(-1, 1, 3)
    a = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.asarray(dist, float))[0].reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((a - pixels) ** 2, axis=1))))


def setup(smoke: bool):
    if smoke:  # the tests' small camera: same field of view, half the pixels
        R, t = look_at((0.0, 0.0, 0.6), (0, 0, 0), (0, 1, 0))
        cam = PinholeCamera([[2400, 0, 161.0], [0, 2400, 118.5], [0, 0, 1]], (-0.04, 0.02, 0, 0, 0), R, t, 320, 240, "small")
        board = BoardConfig(squares_x=6, squares_y=5, square_length_m=0.008, marker_length_m=0.006, dictionary="DICT_4X4_50")
        return cam, board
    rig = default_rig()
    return camera_from_config(rig.cameras[0]), rig.board


def run_one(cam, board, n, seed):
    poses = board_poses_facing(cam, board, n, seed=seed)
    images = [render_board(cam, board, R, t, blur_sigma_px=0.7, seed=1000 * seed + i).image for i, (R, t) in enumerate(poses)]
    t0 = time.perf_counter()
    dets = [detect_board(img, board) for img in images]
    t_det = time.perf_counter() - t0
    keep = [i for i, d in enumerate(dets) if d.ok and d.n >= MIN_CORNERS]
    used = [poses[i] for i in keep]
    pix = pixel_grid(cam.width, cam.height)
    t0 = time.perf_counter()
    try:
        res = calibrate_intrinsics(dets)
    except FitError:
        res = None
    t_cal = time.perf_counter() - t0
    obj = [dets[i].object_points.astype(np.float32) for i in keep]
    img = [dets[i].image_points.astype(np.float32) for i in keep]
    t0 = time.perf_counter()
    _, Kb, db, rb, tb = cv2.calibrateCamera(obj, img, (cam.width, cam.height), None, None, flags=DISTORTION_MODELS["k1k2p1p2k3"][1])
    t_cv = time.perf_counter() - t0
    wd = float(np.median([np.linalg.norm(t) for t in tb]))
    base_err = float(np.sqrt(np.mean(np.sum(board_fixed_error(Kb, db.ravel(), rb, tb, cam, used, pix, wd) ** 2, axis=1))))
    row = {"t_det": t_det / n, "t_cal": t_cal, "t_cv": t_cv, "cv_err": base_err, "refused": res is None}
    if res is not None:
        e = board_fixed_error(res.K, res.dist, res.rvecs, res.tvecs, cam, used, pix, res.working_distance)
        row.update(
            model=res.model, df=abs(res.K[0, 0] - cam.K[0, 0]), dc=float(np.linalg.norm(res.K[:2, 2] - cam.K[:2, 2])),
            ddist=distortion_error(cam, res.dist, pix), err=float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
            sigma=res.projection_sigma_rms_px,
        )
    return row


def compare_initialisations(seeds: int) -> None:
    from btfkit.calibration.extrinsics import calibrate_dome, pose_difference, texel_grid_points
    from btfkit.geometry import SampleGrid
    from btfkit.rig.sim.board import DOME_BOARD_POSES, render_dome_frames

    board = BoardConfig(squares_x=6, squares_y=5, square_length_m=0.008, marker_length_m=0.006, dictionary="DICT_4X4_50")
    grid = SampleGrid(48, 48, 0.0005)
    pts = texel_grid_points(grid)
    place = [(0, 0, 0.0), (30, 0, 0.0), (45, 120, 0.0)]
    dists = [(-0.04, 0.02, 0, 0, 0), (-0.03, 0, 0, 0, 0), (-0.05, 0.03, 0, 0, 0)]
    cams = {}
    for k, ((th, ph, _), d) in enumerate(zip(place, dists)):
        th, ph = np.deg2rad(th), np.deg2rad(ph)
        pos = 0.6 * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        R, t = look_at(pos, (0, 0, 0), (0, 0, 1) if k else (0, 1, 0))
        cams[f"c{k}"] = PinholeCamera([[2400, 0, 161.0], [0, 2400, 118.5], [0, 0, 1]], d, R, t, 320, 240, f"c{k}")
    print(f"dome initialisation, {len(cams)} cameras, {len(DOME_BOARD_POSES)} holder poses, {seeds} seed(s)")
    head = f"{'seed':>4} {'init':>9} {'used':>9} {'init °':>7} {'init mm':>8} {'texel px':>8} {'nfev':>5} {'cpu ms':>7}"
    print(head)
    print("-" * len(head))
    for seed in range(seeds):
        intr = {}
        for k, (cid, cam) in enumerate(cams.items()):
            poses = board_poses_facing(cam, board, 8, seed=100 * seed + k)
            dets = [detect_board(render_board(cam, board, R, t, blur_sigma_px=0.7, seed=10000 * seed + 100 * k + i).image, board)
                    for i, (R, t) in enumerate(poses)]
            intr[cid] = calibrate_intrinsics(dets, name=cid)
        views = render_dome_frames(cams, board, DOME_BOARD_POSES, seed=seed, blur_sigma_px=0.7)
        dets = {c: {f: detect_board(v.image, board, K=intr[c].K, dist=intr[c].dist) for f, v in per.items()} for c, per in views.items()}
        for init in ("chained", "multiview"):
            t0 = time.process_time()
            res = calibrate_dome(dets, intr, board, grid, init=init)
            cpu = time.process_time() - t0
            errs = [pose_difference(*res.initial_cameras[c], cam.R, cam.t) for c, cam in cams.items()]
            texel = max(float(np.linalg.norm(res.cameras[c].camera.project(pts) - cam.project(pts), axis=1).max()) for c, cam in cams.items())
            print(f"{seed:>4} {init:>9} {res.init:>9} {max(e[0] for e in errs):>7.2f} {1000 * max(e[1] for e in errs):>8.1f} "
                  f"{texel:>8.3f} {res.nfev:>5} {1000 * cpu:>7.0f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="a small camera, few sizes, one seed (seconds)")
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--views", default=None, help="comma-separated numbers of views")
    p.add_argument("--inits", action="store_true", help="compare the dome step's initialisations instead")
    a = p.parse_args(argv)
    if a.inits:
        compare_initialisations(a.seeds or 3)
        return 0
    views = [int(v) for v in (a.views or ("4,6,8" if a.smoke else "4,6,8,12,16,24")).split(",")]
    seeds = a.seeds or (1 if a.smoke else 5)
    cam, board = setup(a.smoke)
    print(f"intrinsics of a {cam.width}x{cam.height} camera (f {cam.K[0, 0]:g} px), {board.squares_x}x{board.squares_y} board, "
          f"rendered views, median of {seeds} seed(s)")
    head = (f"{'views':>5} {'refused':>7} {'model':>10} {'Δf px':>7} {'Δc px':>7} {'dist px':>7} {'proj px':>7} "
            f"{'1σ px':>7} {'err/σ':>6} {'det ms/view':>11} {'cal ms':>7} {'cal/cv2':>7} {'cv2 proj px':>11}")
    print(head)
    print("-" * len(head))
    for n in views:
        rows = [run_one(cam, board, n, s) for s in range(seeds)]
        ok = [r for r in rows if not r["refused"]]
        med = lambda k, rs=ok: float(np.median([r[k] for r in rs])) if rs else float("nan")  # noqa: E731
        models = [r["model"] for r in ok]
        model = max(set(models), key=models.count) if models else "-"
        ratio = float(np.median([r["err"] / r["sigma"] for r in ok])) if ok else float("nan")
        print(f"{n:>5} {len(rows) - len(ok):>3}/{len(rows):<3} {model:>10} {med('df'):>7.2f} {med('dc'):>7.2f} {med('ddist'):>7.3f} "
              f"{med('err'):>7.3f} {med('sigma'):>7.3f} {ratio:>6.2f} {1000 * med('t_det', rows):>11.1f} "
              f"{1000 * med('t_cal', rows):>7.1f} {med('t_cal', rows) / med('t_cv', rows):>7.1f} {med('cv_err', rows):>11.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
