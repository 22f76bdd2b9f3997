"""The calibration steps as the command line runs them: from image files, or
from images rendered on the simulated dome (the views a technician would
take), to results.

Image folders:

* dome: ``FOLDER/<camera id>/<frame>.<ext>``, frame an integer, frame 0 the
  board in its reference placement (it defines the dome frame);
* lights: ``FOLDER/<light id>/<camera id>.<ext>``, the mirror sphere under
  that light alone.

``<ext>`` is any image OpenCV reads, or ``.dng`` (demosaicked by LibRaw).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import BoardConfig
from ..errors import DataError
from ..store.calibration import Calibration, LightCalibration
from .detect import BoardDetection, detect_board
from .intrinsics import IntrinsicsResult, calibrate_intrinsics
from .lights import LightResult, highlight_centroid, locate_light

__all__ = [
    "read_grey", "dome_detections_from_folder", "highlights_from_folder",
    "simulated_intrinsics", "simulated_dome_detections", "simulated_highlights", "refine_lights",
]

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".exr", ".dng"}


def read_grey(path, *, linear: bool = False) -> np.ndarray:
    """A grey image from ``path``: 8-bit for detection, or (``linear``) float
    as stored (for highlight centroids)."""
    import cv2

    p = Path(path)
    if p.suffix.lower() == ".dng":
        from .capture import raw_to_grey

        return raw_to_grey(p)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED if linear else cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DataError(f"{p}: not a readable image")
    if linear and img.ndim == 3:
        img = img[..., :3].astype(np.float64).mean(axis=-1)
    return img


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES)


def dome_detections_from_folder(folder, board: BoardConfig, intrinsics: dict[str, IntrinsicsResult]) -> dict[str, dict[int, BoardDetection]]:
    """Board detections {camera: {frame: detection}} of ``FOLDER/<camera>/<frame>.<ext>``."""
    root = Path(folder)
    if not root.is_dir():
        raise DataError(f"{root}: no such folder")
    out: dict[str, dict[int, BoardDetection]] = {}
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        if sub.name not in intrinsics:
            raise DataError(f"{sub}: camera {sub.name!r} has no intrinsics (give its intrinsics file)")
        r = intrinsics[sub.name]
        for img in _images_in(sub):
            try:
                frame = int(img.stem)
            except ValueError:
                raise DataError(f"{img}: name is not a frame number (0 = reference placement)") from None
            out.setdefault(sub.name, {})[frame] = detect_board(read_grey(img), board, K=r.K, dist=r.dist, source=str(img))
    if not out:
        raise DataError(f"{root}: no CAMERA/FRAME images inside")
    return out


def highlights_from_folder(folder) -> dict[str, dict[str, np.ndarray]]:
    """Highlight centroids {light: {camera: pixel (2,)}} of ``FOLDER/<light>/<camera>.<ext>``."""
    root = Path(folder)
    if not root.is_dir():
        raise DataError(f"{root}: no such folder")
    out: dict[str, dict[str, np.ndarray]] = {}
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        for img in _images_in(sub):
            try:
                out.setdefault(sub.name, {})[img.stem] = highlight_centroid(read_grey(img, linear=True))
            except DataError as e:
                raise DataError(f"{img}: {e}") from None
    if not out:
        raise DataError(f"{root}: no LIGHT/CAMERA images inside")
    return out


def simulated_intrinsics(dome, board: BoardConfig, camera_id: str, n_views: int = 8, *, seed: int = 0,
                         model: str = "auto") -> IntrinsicsResult:
    """Intrinsics of a simulated camera from ``n_views`` rendered views of the
    board waved in front of it (:func:`btfkit.rig.sim.board.board_poses_facing`)."""
    from ..rig.sim.board import board_poses_facing, render_board

    cam = dome.cameras[camera_id]
    k = list(dome.cameras).index(camera_id)
    poses = board_poses_facing(cam, board, n_views, seed=int(np.random.SeedSequence([seed, k]).generate_state(1)[0]))
    dets = []
    for i, (R, t) in enumerate(poses):
        s = int(np.random.SeedSequence([seed, k, i, 1]).generate_state(1)[0])
        img = render_board(cam, board, R, t, supersample=dome.supersample, blur_sigma_px=0.7, seed=s).image
        dets.append(detect_board(img, board, source=f"{camera_id}/view{i}"))
    return calibrate_intrinsics(dets, model=model, name=camera_id)


def simulated_dome_detections(dome, board: BoardConfig, intrinsics: dict[str, IntrinsicsResult], *, seed: int = 0, poses=None):
    """Detections {camera: {frame: detection}} of the board on the holder in
    each of ``poses`` (default :data:`btfkit.rig.sim.board.DOME_BOARD_POSES`,
    frame 0 the reference placement) rendered by every simulated camera."""
    from ..rig.sim.board import DOME_BOARD_POSES, render_dome_frames

    views = render_dome_frames(dome.cameras, board, poses or DOME_BOARD_POSES, seed=seed, supersample=dome.supersample, blur_sigma_px=0.7)
    return {c: {f: detect_board(v.image, board, K=intrinsics[c].K, dist=intrinsics[c].dist, source=f"{c}/{f}") for f, v in per.items()}
            for c, per in views.items()}


def simulated_highlights(dome, light_ids, centre, radius: float, *, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Highlight centroids {light: {camera: pixel}} of a mirror sphere
    (``centre``, ``radius``) under each light of the simulated dome, at its
    true position, seen by every camera."""
    from ..rig.sim.mirror_sphere import render_mirror_sphere

    out: dict[str, dict[str, np.ndarray]] = {}
    for li, lid in enumerate(light_ids):
        pos = np.asarray(dome.lights[lid].position, float)
        for ci, (cid, cam) in enumerate(dome.cameras.items()):
            s = int(np.random.SeedSequence([seed, li, ci, 2]).generate_state(1)[0])
            view = render_mirror_sphere(cam, centre, radius, pos, supersample=3, seed=s)
            out.setdefault(lid, {})[cid] = highlight_centroid(view.image)
    return out


def refine_lights(
    cal: Calibration,
    highlights: dict[str, dict[str, np.ndarray]],
    centre,
    radius: float,
    *,
    prior_sigma_m: float = 0.01,
    pixel_sigma: float = 0.1,
) -> tuple[Calibration, dict[str, LightResult]]:
    """``cal`` with the lights seen in ``highlights`` relocated
    (:func:`.lights.locate_light`, the calibration's position as the prior)
    and their covariance set; the other lights unchanged."""
    o = np.asarray(centre, float)
    results: dict[str, LightResult] = {}
    lights = []
    for light in cal.lights:
        seen = highlights.get(light.id)
        if not seen:
            lights.append(light)
            continue
        obs = [(cal.camera(cid).camera, q, o, float(radius)) for cid, q in seen.items()]
        r = locate_light(obs, light.position, prior_sigma_m=prior_sigma_m, pixel_sigma=pixel_sigma, name=light.id)
        results[light.id] = r
        lights.append(LightCalibration(light.id, r.position, light.intensity, r.covariance))
    unknown = sorted(set(highlights) - {l.id for l in cal.lights})
    if unknown:
        raise DataError(f"light {unknown[0]!r}: not in the calibration")
    return Calibration(cal.cameras, lights, cal.grid, cal.source, cal.extra), results
