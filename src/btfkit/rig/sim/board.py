"""A ChArUco board as a simulated camera sees it, with ground truth.

Each pixel is the mean of S×S stratified sub-pixel rays (offsets
(k + ½)/S − ½ pixel, as in :mod:`.optics`), traced through the camera's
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

__all__ = ["BoardView", "render_board", "render_board_linear", "board_raw_frame", "board_poses_facing", "render_dome_frames", "DOME_BOARD_POSES"]

BLACK = 0.05
WHITE = 0.85
BACKGROUND = 0.25
OCCLUDER = 0.12
_PIXELS_PER_SQUARE = 160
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


def _subpixel_rays(camera: PinholeCamera, y0: int, y1: int, s: int, x0: int = 0, x1: int | None = None) -> np.ndarray:
    """World ray directions (n, 3) of the S×S sub-pixel samples of pixel rows
    y0..y1−1 (columns x0..x1−1, default all), pixel-major.  The undistortion (iterative, the costly part) is
    evaluated exactly on the integer pixel lattice and interpolated
    bilinearly in between: the distortion is smooth at the scale of a pixel,
    so the interpolation error is of the order of its second derivative
    (below 10⁻⁴ pixel for the lenses simulated here)."""
    x1 = int(camera.width) if x1 is None else int(x1)
    w = x1 - x0
    gy, gx = np.mgrid[y0 - 1 : y1 + 1, x0 - 1 : x1 + 1].astype(np.float64)
    lattice = camera.undistort_normalized(np.stack([gx, gy], axis=-1))  # (rows+2, w+2, 2)
    rows = y1 - y0
    xy = np.empty((rows, w, s, s, 2))
    # Bilinear interpolation, separable: along y on the lattice, then along x.
    # Lattice row/col index of pixel y/x is y − y0 + 1 / x − x0 + 1.
    oy = (np.arange(s) + 0.5) / s - 0.5
    for ky, o in enumerate(oy):
        i = 0 if o < 0 else 1
        f = o + 1 - i
        col = lattice[i : i + rows] * (1 - f) + lattice[i + 1 : i + 1 + rows] * f  # (rows, w+2, 2)
        for kx, q in enumerate(oy):
            j = 0 if q < 0 else 1
            g = q + 1 - j
            xy[:, :, ky, kx] = col[:, j : j + w] * (1 - g) + col[:, j + 1 : j + 1 + w] * g
    xy = xy.reshape(-1, 2)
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


def render_board_linear(
    camera: PinholeCamera,
    cfg: BoardConfig,
    board_R,
    board_t,
    *,
    supersample: int = 3,
    blur_sigma_px: float = 0.0,
    occluders=None,
    paper_margin_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The noise-free reflectance image (H, W) float64 of the board with
    pose board → world ``(board_R, board_t)`` seen by ``camera`` (module
    docstring: sub-pixel rays, occluders, blur), and the true corner pixels
    (N, 2) with their visibility (N,)."""
    R = np.asarray(board_R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(board_t, dtype=np.float64).reshape(3)
    s = int(supersample)
    if s < 1:
        raise ValueError("supersample must be ≥ 1")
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
    for y0 in range(0, h, _BLOCK_ROWS):
        y1 = min(h, y0 + _BLOCK_ROWS)
        d = _subpixel_rays(camera, y0, y1, s)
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
        img[y0:y1] = val.reshape(y1 - y0, w, s * s).mean(axis=-1)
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
    Noise is seeded by ``seed``."""
    img, corners, visible = render_board_linear(
        camera, cfg, board_R, board_t, supersample=supersample, blur_sigma_px=blur_sigma_px,
        occluders=occluders, paper_margin_m=paper_margin_m,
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
    size is the camera's; noise is seeded by ``seed``."""
    from .dng import dng_bytes
    from .sensor import expose

    img, _corners, _visible = render_board_linear(camera, cfg, board_R, board_t, supersample=supersample, blur_sigma_px=blur_sigma_px)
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
    Frame i's noise is seeded by (seed, camera index, i)."""
    from ...geometry.charuco import board_pose_on_holder

    out = {}
    for ci, (cid, cam) in enumerate(cameras.items()):
        out[cid] = {}
        for f, (tilt, axis, rot) in enumerate(poses):
            R, t = board_pose_on_holder(cfg, tilt, axis, rot)
            out[cid][f] = render_board(cam, cfg, R, t, seed=int(np.random.SeedSequence([seed, ci, f]).generate_state(1)[0]), **render)
    return out
