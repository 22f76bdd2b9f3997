"""A ChArUco board as a simulated camera sees it, with ground truth.

Each pixel is the mean of S×S stratified sub-pixel rays, one at a random
point of each of the S×S cells of the pixel, drawn afresh for every pixel
(jittered sampling, :func:`subpixel_offsets`; seeded), traced through the camera's
distortion (``PinholeCamera.undistort_normalized``) to the board plane.  A ray that
meets the printed face samples the board bitmap (square edges on bitmap
pixel edges, so chessboard corners are exact); the paper margin around the
board is white, everything beyond it background.  Reflectances: black 0.05,
white 0.85, background 0.25, an occluder 0.12.  The image is then blurred
(Gaussian PSF, optional), scaled to ``exposure`` · 255, given Gaussian
noise of ``noise_dn`` (8-bit DN) and rounded and clipped to 8 bits
(:func:`render_board`); or, as a dome camera takes it, exposed on the
simulated Bayer sensor and encoded as DNG (:func:`board_raw_frame`).

Ground truth: the chessboard corners projected by the same camera model
(``cv2.projectPoints``), and which of them are visible (in front of the
camera, on the printed face's side, inside the image, not occluded).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...geometry.charuco import board_bitmap, board_corner_points, board_size_m
from ...config import BoardConfig
from ...geometry import PinholeCamera

__all__ = ["SAMPLINGS", "subpixel_offsets", "BoardView", "render_board", "render_board_linear", "board_raw_frame", "board_poses_facing", "render_dome_frames", "DOME_BOARD_POSES"]

BLACK = 0.05
WHITE = 0.85
BACKGROUND = 0.25
OCCLUDER = 0.12
_PIXELS_PER_SQUARE = 160
#: Sub-pixel sampling patterns of :func:`render_board_linear`.
SAMPLINGS = ("jittered", "regular")
_BLOCK_ROWS = 48


@dataclass
class BoardView:
    """A rendered board image and its ground truth.

    image (H, W) uint8; corners (N, 2) true pixel positions of every
    chessboard corner (ChArUco id order); visible (N,) bool; board_R, board_t
    the board → world pose; camera the exact camera that rendered it."""

    image: np.ndarray
    corners: np.ndarray
    visible: np.ndarray
    board_R: np.ndarray
    board_t: np.ndarray
    camera: PinholeCamera


def subpixel_offsets(rows: int, w: int, s: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Sub-pixel sample offsets (rows, w, S, S, 2) as (dx, dy) from the pixel
    centre, in [−½, ½).  Stratified: sample (i, j) lies in cell
    [(j, i) / S − ½, (j + 1, i + 1) / S − ½).  ``rng`` None: the cell
    centres, the same in every pixel (regular supersampling); else jittered
    sampling, one uniform point per cell, drawn afresh for every pixel
    (Cook, "Stochastic sampling in computer graphics", ACM TOG 5(1), 1986):
    its mean is the exact box-filtered pixel value, and its error is
    independent from pixel to pixel instead of repeating along an edge."""
    k = np.arange(s, dtype=np.float64)
    if rng is None:
        u = np.full((rows, w, s, s, 2), 0.5)
    else:
        u = rng.random((rows, w, s, s, 2))
    off = np.empty((rows, w, s, s, 2))
    off[..., 0] = (k[None, None, None, :] + u[..., 0]) / s - 0.5
    off[..., 1] = (k[None, None, :, None] + u[..., 1]) / s - 0.5
    return off


def _subpixel_rays(camera: PinholeCamera, y0: int, y1: int, s: int, x0: int = 0, x1: int | None = None,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """World ray directions (n, 3) of the S×S sub-pixel samples
    (:func:`subpixel_offsets`, jittered when ``rng`` is given) of pixel rows
    y0..y1−1 (columns x0..x1−1, default all), pixel-major.  The undistortion
    (iterative, the costly part) is evaluated exactly on the integer pixel
    lattice; a sample at offset o from a pixel centre p gets the first-order
    expansion u(p) + Du(p)·o, Du from central differences on the lattice.
    The distortion is smooth at the scale of a pixel, so the error is of the
    order of ½|o|²|D²u| (below 10⁻³ pixel for the widest lens simulated
    here: k1 = −0.25 at f = 300 px)."""
    x1 = int(camera.width) if x1 is None else int(x1)
    w = x1 - x0
    rows = y1 - y0
    gy, gx = np.mgrid[y0 - 1 : y1 + 1, x0 - 1 : x1 + 1].astype(np.float64)
    lattice = camera.undistort_normalized(np.stack([gx, gy], axis=-1))  # (rows+2, w+2, 2)
    centre = lattice[1:-1, 1:-1]
    du_dx = 0.5 * (lattice[1:-1, 2:] - lattice[1:-1, :-2])
    du_dy = 0.5 * (lattice[2:, 1:-1] - lattice[:-2, 1:-1])
    off = subpixel_offsets(rows, w, s, rng)
    xy = (centre[:, :, None, None, :] + off[..., 0:1] * du_dx[:, :, None, None, :]
          + off[..., 1:2] * du_dy[:, :, None, None, :]).reshape(-1, 2)
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d @ camera.R


def _occluded(points, polygons) -> np.ndarray:
    """Which pixel positions (n, 2) lie inside any of ``polygons`` (pixel coords)."""
    out = np.zeros(len(points), dtype=bool)
    for poly in polygons or ():
        path = np.asarray(poly, dtype=np.float32).reshape(-1, 1, 2)
        out |= np.array([cv2.pointPolygonTest(path, (float(x), float(y)), False) >= 0 for x, y in points])
    return out


def _paper_window(camera: PinholeCamera, R, t, rect, margin_px: float = 3.0) -> tuple[int, int, int, int]:
    """Pixel columns x0..x1 and rows y0..y1 (end exclusive) outside which no
    sub-pixel ray meets the sheet ``rect`` = (x_min, y_min, x_max, y_max) in
    the board plane: the pixels whose undistorted normalised coordinates fall
    in the bounding box of the sheet's four corners in the normalised image
    plane (a plane quad in front of a pinhole projects to a quad there),
    grown by ``margin_px`` times the largest pixel footprint.  Computed from
    the same undistortion that traces the rays, so it holds wherever the
    lens model folds back beyond the image.  The whole image when a corner
    is not in front of the camera."""
    w, h = int(camera.width), int(camera.height)
    x_min, y_min, x_max, y_max = rect
    quad = np.array([[x_min, y_min, 0], [x_max, y_min, 0], [x_max, y_max, 0], [x_min, y_max, 0]], float) @ R.T + t
    pc = camera.to_camera(quad)
    if np.any(pc[:, 2] <= 0):
        return 0, w, 0, h
    n = pc[:, :2] / pc[:, 2:]
    gy, gx = np.mgrid[-1 : h + 1, -1 : w + 1].astype(np.float64)
    u = camera.undistort_normalized(np.stack([gx, gy], axis=-1))  # (h+2, w+2, 2)
    step = max(float(np.abs(np.diff(u, axis=1)).max()), float(np.abs(np.diff(u, axis=0)).max()))
    lo, hi = n.min(axis=0) - margin_px * step, n.max(axis=0) + margin_px * step
    inside = np.all((u[1:-1, 1:-1] >= lo) & (u[1:-1, 1:-1] <= hi), axis=-1)
    if not inside.any():
        return 0, 0, 0, 0
    rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
    return int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1


def render_board_linear(
    camera: PinholeCamera,
    cfg: BoardConfig,
    board_R,
    board_t,
    *,
    supersample: int = 3,
    sampling: str = "jittered",
    blur_sigma_px: float = 0.0,
    occluders=None,
    paper_margin_m: float | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The noise-free reflectance image (H, W) float64 of the board with
    pose board → world ``(board_R, board_t)`` seen by ``camera`` (module
    docstring: sub-pixel rays, occluders, blur), and the true corner pixels
    (N, 2) with their visibility (N,).  ``sampling``: "jittered" (the sub-pixel
    positions drawn per pixel, seeded by ``seed``) or "regular" (the same
    S×S grid in every pixel; its edge aliasing repeats along an edge, so the
    corner errors of one view are alike)."""
    R = np.asarray(board_R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(board_t, dtype=np.float64).reshape(3)
    s = int(supersample)
    if s < 1:
        raise ValueError("supersample must be ≥ 1")
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1])) if sampling == "jittered" else None
    bitmap = board_bitmap(cfg, _PIXELS_PER_SQUARE).astype(np.float32) / 255.0
    albedo = BLACK + (WHITE - BLACK) * bitmap
    bw, bh = board_size_m(cfg)
    pitch = cfg.square_length_m / _PIXELS_PER_SQUARE
    margin = cfg.square_length_m if paper_margin_m is None else float(paper_margin_m)
    c = camera.centre
    normal = R[:, 2]
    facing = float(np.dot(c - t, normal)) < 0  # the printed face looks along −z_board
    w, h = int(camera.width), int(camera.height)
    img = np.full((h, w), BACKGROUND, dtype=np.float64)
    # The back of the sheet is background-coloured: nothing to trace then.
    wx0, wx1, wy0, wy1 = _paper_window(camera, R, t, (-margin, -margin, bw + margin, bh + margin)) if facing else (0, 0, 0, 0)
    for y0 in range(wy0, wy1, _BLOCK_ROWS):
        y1 = min(wy1, y0 + _BLOCK_ROWS)
        d = _subpixel_rays(camera, y0, y1, s, wx0, wx1, rng=rng)
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = np.dot(t - c, normal) / (d @ normal)
        hit = np.isfinite(dist) & (dist > 0)
        p = (c + np.where(hit, dist, 0.0)[:, None] * d - t) @ R  # board frame: Rᵀ(x − t)
        val = np.full(len(d), BACKGROUND)
        on_paper = hit & (p[:, 0] >= -margin) & (p[:, 0] <= bw + margin) & (p[:, 1] >= -margin) & (p[:, 1] <= bh + margin)
        val[on_paper] = WHITE if facing else BACKGROUND
        if facing:
            col = np.floor(p[:, 0] / pitch).astype(np.int64)
            row = np.floor(p[:, 1] / pitch).astype(np.int64)
            on_board = hit & (col >= 0) & (col < albedo.shape[1]) & (row >= 0) & (row < albedo.shape[0])
            val[on_board] = albedo[row[on_board], col[on_board]]
        img[y0:y1, wx0:wx1] = val.reshape(y1 - y0, wx1 - wx0, s * s).mean(axis=-1)
    if occluders:
        mask = np.zeros((h, w), dtype=np.uint8)
        for poly in occluders:
            cv2.fillPoly(mask, [np.round(np.asarray(poly, dtype=np.float64) * 16).astype(np.int32)], 1, shift=4)
        img[mask > 0] = OCCLUDER
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma_px))

    obj = board_corner_points(cfg)
    world = obj @ R.T + t
    corners = camera.project(world)
    in_front = camera.to_camera(world)[:, 2] > 0
    inside = (corners[:, 0] >= 0) & (corners[:, 0] <= w - 1) & (corners[:, 1] >= 0) & (corners[:, 1] <= h - 1)
    visible = in_front & inside & facing & ~_occluded(corners, occluders)
    return img, corners, visible


def render_board(
    camera: PinholeCamera,
    cfg: BoardConfig,
    board_R,
    board_t,
    *,
    supersample: int = 3,
    sampling: str = "jittered",
    blur_sigma_px: float = 0.0,
    noise_dn: float = 1.0,
    exposure: float = 1.0,
    occluders=None,
    paper_margin_m: float | None = None,
    seed: int = 0,
) -> BoardView:
    """Render the board with pose board → world ``(board_R, board_t)`` through
    ``camera`` as an 8-bit image.  ``occluders``: polygons in pixel
    coordinates painted with the occluder's reflectance (a hand, a clamp);
    ``paper_margin_m``: white border around the board (default one square).
    Noise and the sub-pixel jitter (``sampling``, see
    :func:`render_board_linear`) are seeded by ``seed``."""
    img, corners, visible = render_board_linear(
        camera, cfg, board_R, board_t, supersample=supersample, sampling=sampling, blur_sigma_px=blur_sigma_px,
        occluders=occluders, paper_margin_m=paper_margin_m, seed=seed,
    )
    rng = np.random.default_rng(seed)
    dn = img * (255.0 * float(exposure)) + rng.normal(0.0, float(noise_dn), size=img.shape)
    image = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
    R = np.asarray(board_R, dtype=np.float64).reshape(3, 3)
    return BoardView(image, corners, visible, R, np.asarray(board_t, dtype=np.float64).reshape(3), camera)


def board_raw_frame(
    camera: PinholeCamera,
    cfg: BoardConfig,
    board_R,
    board_t,
    sensor,
    *,
    exposure_s: float,
    iso: int = 100,
    radiance: float = 0.5,
    supersample: int = 3,
    blur_sigma_px: float = 0.7,
    serial: str = "SIM0001",
    seed: int = 0,
) -> bytes:
    """A DNG (bytes) of the board as a camera of the dome takes it: the board's
    reflectance lit to ``radiance`` (grey, per unit reflectance), exposed on
    the Bayer ``sensor`` (:func:`.sensor.expose`: shot and read noise, ADC)
    for ``exposure_s`` and encoded by :func:`.dng.dng_bytes`.  The sensor's
    size is the camera's; noise and sub-pixel jitter are seeded by ``seed``."""
    from .dng import dng_bytes
    from .sensor import expose

    img, _corners, _visible = render_board_linear(camera, cfg, board_R, board_t, supersample=supersample, blur_sigma_px=blur_sigma_px, seed=seed)
    rad = np.repeat((img * float(radiance))[..., None], 3, axis=-1)
    raw = expose(rad, float(exposure_s), sensor, np.random.default_rng(seed))
    return dng_bytes(raw, sensor, exposure_s=float(exposure_s), iso=int(iso), serial=serial)


def board_poses_facing(
    camera: PinholeCamera,
    cfg: BoardConfig,
    n: int,
    *,
    seed: int = 0,
    distance=None,
    distance_spread: float = 0.1,
    min_tilt_deg: float = 15.0,
    max_tilt_deg: float = 45.0,
    fill: float = 0.6,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` board → world poses in front of ``camera``, as a technician
    waves a board for an intrinsics calibration: board centre on a random
    ray inside the central ``fill`` fraction of the image, at ``distance``
    (default: the camera's distance to the world origin) × (1 ± spread),
    tilted by a random angle in [min_tilt, max_tilt] about a random axis and
    rotated at random in its plane.  Seeded by ``seed``."""
    from ...geometry.charuco import rotation_about

    rng = np.random.default_rng(seed)
    d0 = float(np.linalg.norm(camera.centre)) if distance is None else float(distance)
    bw, bh = board_size_m(cfg)
    poses = []
    for _ in range(int(n)):
        px = np.array([camera.width, camera.height]) * (0.5 + fill * (rng.random(2) - 0.5))
        ray = np.append(camera.undistort_normalized(px), 1.0)
        centre_c = ray / np.linalg.norm(ray) * d0 * (1 + distance_spread * (2 * rng.random() - 1))
        axis = rng.normal(size=2)
        tilt = np.deg2rad(rng.uniform(min_tilt_deg, max_tilt_deg))
        R_cb = rotation_about((axis[0], axis[1], 0.0), tilt) @ rotation_about((0, 0, 1), rng.uniform(-np.pi, np.pi))
        t_cb = centre_c - R_cb @ np.array([bw / 2, bh / 2, 0.0])
        poses.append((camera.R.T @ R_cb, camera.R.T @ (t_cb - camera.t)))
    return poses


#: Board poses on the holder for a dome calibration: (tilt°, tilt axis°,
#: rotation°); the first is the reference placement that defines the dome frame.
DOME_BOARD_POSES = ((0, 0, 0), (20, 0, 15), (20, 90, -20), (20, 180, 30), (20, 270, -10), (30, 45, 90), (30, 225, 0))


def render_dome_frames(cameras: dict, cfg: BoardConfig, poses=DOME_BOARD_POSES, *, seed: int = 0, **render) -> dict:
    """Views of the board on the holder in each of ``poses`` (see
    :data:`DOME_BOARD_POSES`) by every camera: {camera: {frame: BoardView}}.
    Frame i's noise and jitter are seeded by (seed, camera index, i)."""
    from ...geometry.charuco import board_pose_on_holder

    out = {}
    for ci, (cid, cam) in enumerate(cameras.items()):
        out[cid] = {}
        for f, (tilt, axis, rot) in enumerate(poses):
            R, t = board_pose_on_holder(cfg, tilt, axis, rot)
            out[cid][f] = render_board(cam, cfg, R, t, seed=int(np.random.SeedSequence([seed, ci, f]).generate_state(1)[0]), **render)
    return out
