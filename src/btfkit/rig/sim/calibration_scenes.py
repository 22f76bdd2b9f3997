"""What a technician photographs to calibrate the dome, rendered by the
simulated dome's cameras: images only, for the calibration stage to
consume like any others.

* :func:`intrinsics_views`: the board waved in front of one camera
  (:func:`.board.board_poses_facing`);
* :func:`dome_board_views`: the board on the holder in each of
  :data:`.board.DOME_BOARD_POSES` (frame 0 the reference placement), seen by
  every camera;
* :func:`mirror_sphere_views`: a mirror sphere under each light alone, seen
  by every camera;
* :func:`reference_board_images`: the board in its reference placement
  (the pre-session check's frame).

Every image's noise is seeded from ``seed`` and the camera's (and view's)
index, so a scene is reproducible bit for bit.
"""

from __future__ import annotations

import numpy as np

from ...config import BoardConfig
from ...geometry.charuco import board_to_sample_reference
from .board import DOME_BOARD_POSES, board_poses_facing, render_board, render_dome_frames
from .mirror_sphere import render_mirror_sphere

__all__ = ["intrinsics_views", "dome_board_views", "mirror_sphere_views", "reference_board_images"]


def _seed(*parts) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def intrinsics_views(dome, board: BoardConfig, camera_id: str, n_views: int = 8, *, seed: int = 0,
                     blur_sigma_px: float = 0.7) -> list[tuple[str, np.ndarray]]:
    """[(source name, 8-bit image (H, W))] of ``n_views`` board poses facing
    camera ``camera_id``."""
    cam = dome.cameras[camera_id]
    k = list(dome.cameras).index(camera_id)
    poses = board_poses_facing(cam, board, n_views, seed=_seed(seed, k))
    return [(f"{camera_id}/view{i}",
             render_board(cam, board, R, t, supersample=dome.supersample, blur_sigma_px=blur_sigma_px,
                          seed=_seed(seed, k, i, 1)).image)
            for i, (R, t) in enumerate(poses)]


def dome_board_views(dome, board: BoardConfig, *, seed: int = 0, poses=None,
                     blur_sigma_px: float = 0.7) -> dict[str, dict[int, np.ndarray]]:
    """{camera: {frame: 8-bit image}} of the board on the holder in each of
    ``poses`` (default :data:`.board.DOME_BOARD_POSES`)."""
    views = render_dome_frames(dome.cameras, board, poses or DOME_BOARD_POSES, seed=seed,
                               supersample=dome.supersample, blur_sigma_px=blur_sigma_px)
    return {c: {f: v.image for f, v in per.items()} for c, per in views.items()}


def mirror_sphere_views(dome, light_ids, centre, radius: float, *, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """{light: {camera: linear image}} of a mirror sphere (``centre``,
    ``radius``, metres) under each light at its true position."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for li, lid in enumerate(light_ids):
        pos = np.asarray(dome.lights[lid].position, float)
        for ci, (cid, cam) in enumerate(dome.cameras.items()):
            view = render_mirror_sphere(cam, centre, radius, pos, supersample=3, seed=_seed(seed, li, ci, 2))
            out.setdefault(lid, {})[cid] = view.image
    return out


def reference_board_images(dome, board: BoardConfig, camera_ids=None, *, seed: int | None = None,
                           blur_sigma_px: float = 0.7) -> dict[str, np.ndarray]:
    """{camera: 8-bit image} of the board in its reference placement; camera
    k's noise is seeded by (seed (default the dome's), k)."""
    R, t = board_to_sample_reference(board)
    base = dome.seed if seed is None else int(seed)
    ids = list(dome.cameras) if camera_ids is None else list(camera_ids)
    out = {}
    for cid in ids:
        k = list(dome.cameras).index(cid)
        out[cid] = render_board(dome.cameras[cid], board, R, t, supersample=dome.supersample,
                                blur_sigma_px=blur_sigma_px, seed=_seed(base, k, 0xB0A2D)).image
    return out
