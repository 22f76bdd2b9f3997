"""One frame of the calibration board per camera, taken for the check.

The board lies on the sample holder in its reference placement
(:func:`.board.board_to_sample_reference`, e.g. in the holder's jig).

* A simulated camera (``transport = "sim"``) renders it through its exact
  model: the caller passes the simulated dome, whose
  ``reference_board_images`` gives the frames; the simulated dome's cameras
  are the ground truth, so moving one there is what a knocked camera looks
  like to the check.
* A real camera takes a frame through its link under one light
  (:func:`board_light`).  The raw file is checked and measured by
  :func:`btfkit.rig.frame_check.raw_levels` (a frame that is saturated or dark
  is taken once more with the exposure scaled to put its 99th percentile at
  half the white level), then demosaicked at full resolution by LibRaw
  (rawpy, AHD, linear) for the detection: the calibration's pixels are
  full-resolution ones.  Detecting in the half-size green plane instead
  (and mapping x_full = 2·x_half + ½) doubles the corner bias on squares
  foreshortened below ~15 half-size pixels (measured: 1.0 px against
  0.15 px for the dome's cameras at 55°).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ..config import RigConfig
from ..errors import ConfigError, DataError
from ..store.calibration import Calibration
from .detect import BoardDetection, detect_board

__all__ = ["board_light", "board_detections", "raw_to_grey"]

#: Fraction of saturated pixels, and 99th percentile as a fraction of the
#: white level, outside which a frame is taken again at a scaled exposure.
_MAX_SATURATED = 1e-3
_MIN_P99 = 0.2
_TARGET_P99 = 0.5


def board_light(rig: RigConfig) -> str:
    """The light to photograph the board under: among the lights at most 60°
    from the zenith, the one farthest (in angle) from every camera's mirror
    direction, so that no camera sees the glare of the board's surface."""
    cams = np.array([c.pose.position for c in rig.cameras], float)
    mirror = cams * np.array([-1.0, -1.0, 1.0])
    mirror /= np.linalg.norm(mirror, axis=1, keepdims=True)
    best, score = None, -np.inf
    for light in rig.lights:
        d = np.asarray(light.position, float)
        d /= np.linalg.norm(d)
        if d[2] < np.cos(np.deg2rad(60.0)):
            continue
        s = float(np.min(np.arccos(np.clip(mirror @ d, -1.0, 1.0))))
        if s > score:
            best, score = light.id, s
    return best if best is not None else rig.lights[0].id


def raw_to_grey(path) -> np.ndarray:
    """The raw file demosaicked at full resolution (LibRaw's AHD), linear,
    camera RGB without white balance, averaged over the channels."""
    import rawpy

    try:
        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(demosaic_algorithm=rawpy.DemosaicAlgorithm.AHD, gamma=(1, 1), no_auto_bright=True, output_bps=16,
                                  use_camera_wb=False, user_wb=[1.0, 1.0, 1.0, 1.0], output_color=rawpy.ColorSpace.raw, user_flip=0)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except rawpy.LibRawError as e:
        raise DataError(f"{path}: LibRaw cannot decode it: {type(e).__name__}") from None
    return rgb.astype(np.float64).mean(axis=-1)


def _take(link, cid: str, exposure_s: float, iso: int, folder: Path) -> Path:
    """Take one frame, retaking once at a scaled exposure if it is saturated
    or dark; returns the raw file's path."""
    from ..rig.frame_check import raw_levels

    for attempt in range(2):
        shot = link.capture(exposure_s, iso)
        path = folder / f"board_{cid}.dng"
        path.write_bytes(shot.data)
        p99, saturated = raw_levels(shot.data, source=str(path))
        if attempt == 0 and (saturated > _MAX_SATURATED or p99 < _MIN_P99):
            exposure_s = float(exposure_s) * float(np.clip(_TARGET_P99 / max(p99, 1e-6), 1 / 64, 64))
            continue
        return path
    return path


def board_detections(
    rig: RigConfig,
    reference: Calibration,
    *,
    links=None,
    dome=None,
    out_dir=None,
    exposure_s: float = 1.0 / 30.0,
    iso: int = 100,
    light: str | None = None,
) -> dict[str, BoardDetection]:
    """Board detections {camera: detection} of every rig camera that the
    reference calibrates (module docstring).  ``dome``: the simulated dome
    that simulated cameras render through (default: ``links``' simulator);
    ``links``: the open rig
    (:class:`btfkit.rig.connect.RigLinks`) that real cameras capture through;
    ``out_dir``: where the raw frames are kept (else a temporary folder)."""
    board = rig.board
    if board is None:
        raise ConfigError("rig: board: no [board] table: the check photographs the calibration board")
    known = {c.id for c in reference.cameras}
    sim_ids = [c.id for c in rig.cameras if c.id in known and (c.transport == "sim" or dome is not None)]
    real_ids = [c.id for c in rig.cameras if c.id in known and c.id not in sim_ids]
    dets: dict[str, BoardDetection] = {}
    if sim_ids:
        if dome is None:
            dome = getattr(getattr(links, "sim", None), "dome", None)
        if dome is None:
            raise ConfigError(f"rig: camera {sim_ids[0]!r} is simulated: the check needs the simulated dome "
                              "(or the open rig's links) to render it")
        for cid, img in dome.reference_board_images(board, sim_ids).items():
            cam = reference.camera(cid).camera
            dets[cid] = detect_board(img, board, K=cam.K, dist=cam.dist, source=cid)
    if not real_ids:
        return dets
    if links is None:
        raise ConfigError(f"rig: camera {real_ids[0]!r} is not simulated: the check needs the open rig (links)")
    with tempfile.TemporaryDirectory(prefix="btfkit-check-") as tmp:
        folder = Path(out_dir) if out_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        if links.lights is not None:
            links.lights.set_light(light or board_light(rig))
        try:
            for cid in real_ids:
                if cid not in links.cameras:
                    raise ConfigError(f"rig: camera {cid!r} is not connected")
                path = _take(links.cameras[cid], cid, exposure_s, iso, folder)
                cam = reference.camera(cid).camera
                det = detect_board(raw_to_grey(path), board, K=cam.K, dist=cam.dist, source=cid)
                if det.image_size != (cam.width, cam.height):
                    raise DataError(f"{path}: frame is {det.image_size[0]}×{det.image_size[1]} pixels, "
                                    f"the reference calibrates {cid} at {cam.width}×{cam.height}")
                dets[cid] = det
        finally:
            if links.lights is not None:
                links.lights.set_light(None)
    return dets
