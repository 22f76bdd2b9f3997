"""The calibration steps as the command line runs them: from image files or
images in memory (e.g. the simulated dome's, :mod:`btfkit.rig.sim.calibration_scenes`)
to results.

Image folders:

* dome: ``FOLDER/<camera id>/<frame>.<ext>``, frame an integer, frame 0 the
  board in its reference placement (it defines the dome frame);
* lights: ``FOLDER/<light id>/<camera id>.<ext>``, the mirror sphere under
  that light alone.

``<ext>`` is any image OpenCV reads, or ``.dng`` (demosaicked by LibRaw).
"""

from __future__ import annotations

import dataclasses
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
    "intrinsics_from_images", "dome_detections", "highlights_from_images", "refine_lights",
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


def intrinsics_from_images(images, board: BoardConfig, *, model: str = "auto", name: str = "camera",
                           on_skip=None) -> IntrinsicsResult:
    """Intrinsics of one camera from ``images`` [(source, grey image)] of the
    board; ``on_skip(message)`` for each image the board is not found in."""
    dets = [detect_board(img, board, source=src) for src, img in images]
    for d in dets:
        if not d.ok and on_skip is not None:
            on_skip(d.message)
    return calibrate_intrinsics(dets, model=model, name=name)


def dome_detections(images, board: BoardConfig, intrinsics: dict[str, IntrinsicsResult]) -> dict[str, dict[int, BoardDetection]]:
    """Detections {camera: {frame: detection}} of ``images`` {camera: {frame:
    grey image}} (frame 0 the board in its reference placement)."""
    return {c: {f: detect_board(img, board, K=intrinsics[c].K, dist=intrinsics[c].dist, source=f"{c}/{f}")
                for f, img in per.items()}
            for c, per in images.items()}


def highlights_from_images(images) -> dict[str, dict[str, np.ndarray]]:
    """Highlight centroids {light: {camera: pixel (2,)}} of linear images
    {light: {camera: image}} of the mirror sphere."""
    return {lid: {cid: highlight_centroid(img) for cid, img in per.items()} for lid, per in images.items()}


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
    # every other section (noise, radiometry, colour) is kept as it was
    return dataclasses.replace(cal, lights=lights), results
