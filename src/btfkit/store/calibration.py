"""The calibration file: everything downstream needs to know about the dome.

JSON, versioned (``format: btfkit-calibration``)::

    cameras[]: id, serial, width, height, K (3×3), dist, R (3×3), t (3)
               (world = sample frame → camera, OpenCV), radiometric (3):
               DN above black per second per unit radiance, per channel
    lights[]:  id, position (3, metres), intensity (3): irradiance at normal
               incidence is intensity / d²
    sample:    rows, cols, pitch_m
    source:    how it was obtained (e.g. "simulator ground truth")

Version 2 adds, all optional (absent when not known, e.g. ground truth):

    cameras[].stats:       {model, rms_px, sigma_px, n_views, n_points,
                            projection_sigma_rms_px, projection_sigma_max_px,
                            centre_sigma_mm, rotation_sigma_deg}
    cameras[].covariance:  {params: [names], matrix: P×P} of the camera's
                            parameters (e.g. fx fy cx cy k1 rx ry rz tx ty tz)
    lights[].covariance:   3×3 of the position (m²)

Version 1 files are read as before (no statistics).

The intrinsics file (``format: btfkit-intrinsics``) that ``btfkit calibrate
intrinsics`` writes and ``btfkit calibrate dome`` reads is described below.
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..geometry import PinholeCamera, SampleGrid
from .atomic import atomic_write_json

__all__ = [
    "CALIBRATION_FORMAT", "CameraCalibration", "LightCalibration", "Calibration", "write_calibration", "read_calibration",
    "INTRINSICS_FORMAT", "CameraIntrinsics", "write_intrinsics", "read_intrinsics",
    "SESSION_CALIBRATION", "session_calibration_path",
]

SESSION_CALIBRATION = "calibration.json"  # the rig's calibration, copied into a dataset at capture start

CALIBRATION_FORMAT = "btfkit-calibration"
CALIBRATION_VERSION = 2
_READABLE_VERSIONS = (1, 2)


@dataclass
class CameraCalibration:
    id: str
    serial: str
    camera: PinholeCamera
    radiometric: np.ndarray  # (3,) DN/s per unit radiance
    stats: dict = field(default_factory=dict)
    covariance_params: list[str] = field(default_factory=list)
    covariance: np.ndarray | None = None


@dataclass
class LightCalibration:
    id: str
    position: np.ndarray
    intensity: np.ndarray
    covariance: np.ndarray | None = None  # (3, 3) m²


@dataclass
class Calibration:
    cameras: list[CameraCalibration]
    lights: list[LightCalibration]
    grid: SampleGrid
    source: str = ""
    extra: dict = field(default_factory=dict)

    def camera(self, camera_id: str) -> CameraCalibration:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise DataError(f"calibration has no camera {camera_id!r}")

    def light(self, light_id: str) -> LightCalibration:
        for l in self.lights:
            if l.id == light_id:
                return l
        raise DataError(f"calibration has no light {light_id!r}")

    def to_dict(self) -> dict:
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "source": self.source,
            "sample": {"rows": self.grid.rows, "cols": self.grid.cols, "pitch_m": self.grid.pitch},
            "cameras": [
                {
                    "id": c.id,
                    "serial": c.serial,
                    "width": c.camera.width,
                    "height": c.camera.height,
                    "K": c.camera.K.tolist(),
                    "dist": c.camera.dist.tolist(),
                    "R": c.camera.R.tolist(),
                    "t": c.camera.t.tolist(),
                    "radiometric": np.asarray(c.radiometric, dtype=float).tolist(),
                    **({"stats": c.stats} if c.stats else {}),
                    **(
                        {"covariance": {"params": list(c.covariance_params), "matrix": np.asarray(c.covariance, float).tolist()}}
                        if c.covariance is not None else {}
                    ),
                }
                for c in self.cameras
            ],
            "lights": [
                {
                    "id": l.id, "position": np.asarray(l.position, float).tolist(),
                    "intensity": np.asarray(l.intensity, float).tolist(),
                    **({"covariance": np.asarray(l.covariance, float).tolist()} if l.covariance is not None else {}),
                }
                for l in self.lights
            ],
            **({"extra": self.extra} if self.extra else {}),
        }


def write_calibration(path, cal: Calibration) -> None:
    atomic_write_json(path, cal.to_dict())


def _array(path, where, value, shape):
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: {where}: not numbers") from None
    if shape is not None and a.shape != shape:
        raise DataError(f"{path}: {where}: shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise DataError(f"{path}: {where}: contains NaN or inf")
    return a


def _read_json(path: Path, what: str, fmt: str) -> dict:
    """The JSON object in ``path`` whose ``format`` is ``fmt`` (one-line DataError otherwise)."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"{path}: no such {what} file") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise DataError(f"{path}: format is not {fmt!r}")
    return d


def read_calibration(path) -> Calibration:
    path = Path(path)
    d = _read_json(path, "calibration", CALIBRATION_FORMAT)
    if d.get("version") not in _READABLE_VERSIONS:
        raise DataError(f"{path}: version {d.get('version')!r} not supported")
    try:
        s = d["sample"]
        grid = SampleGrid(int(s["rows"]), int(s["cols"]), float(s["pitch_m"]))
        cams = []
        for i, c in enumerate(d["cameras"]):
            w = f"cameras[{i}]"
            cam = PinholeCamera(
                _array(path, f"{w}.K", c["K"], (3, 3)),
                _array(path, f"{w}.dist", c["dist"], None),
                _array(path, f"{w}.R", c["R"], (3, 3)),
                _array(path, f"{w}.t", c["t"], (3,)),
                int(c["width"]),
                int(c["height"]),
                name=str(c["id"]),
            )
            cc = CameraCalibration(str(c["id"]), str(c.get("serial", "")), cam, _array(path, f"{w}.radiometric", c["radiometric"], (3,)))
            if "stats" in c:
                if not isinstance(c["stats"], dict):
                    raise DataError(f"{path}: {w}.stats: not an object")
                cc.stats = dict(c["stats"])
            if "covariance" in c:
                names = [str(n) for n in c["covariance"]["params"]]
                cc.covariance_params = names
                cc.covariance = _array(path, f"{w}.covariance.matrix", c["covariance"]["matrix"], (len(names), len(names)))
            cams.append(cc)
        lights = [
            LightCalibration(
                str(l["id"]),
                _array(path, f"lights[{i}].position", l["position"], (3,)),
                _array(path, f"lights[{i}].intensity", l["intensity"], (3,)),
                _array(path, f"lights[{i}].covariance", l["covariance"], (3, 3)) if "covariance" in l else None,
            )
            for i, l in enumerate(d["lights"])
        ]
    except KeyError as e:
        raise DataError(f"{path}: missing key {e}") from None
    return Calibration(cams, lights, grid, str(d.get("source", "")), d.get("extra", {}))


# -- intrinsics files -------------------------------------------------------
#
# ``btfkit calibrate intrinsics`` writes one per set of cameras (JSON,
# ``format: btfkit-intrinsics``, version 1); ``btfkit calibrate dome`` reads it:
#
#     cameras[]: id, width, height, K (3×3), dist (5), model (distortion model
#                name), params ([names] of the free intrinsics), covariance
#                (P×P of params), stats {rms_px, sigma_px, n_views, n_points,
#                projection_sigma_rms_px, projection_sigma_max_px,
#                working_distance_m}

INTRINSICS_FORMAT = "btfkit-intrinsics"
INTRINSICS_VERSION = 1


@dataclass
class CameraIntrinsics:
    id: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    model: str
    params: list[str]
    covariance: np.ndarray
    stats: dict = field(default_factory=dict)


def write_intrinsics(path, cameras: list[CameraIntrinsics]) -> None:
    atomic_write_json(path, {
        "format": INTRINSICS_FORMAT,
        "version": INTRINSICS_VERSION,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "cameras": [
            {"id": c.id, "width": int(c.width), "height": int(c.height), "K": np.asarray(c.K, float).tolist(),
             "dist": np.asarray(c.dist, float).tolist(), "model": c.model, "params": list(c.params),
             "covariance": np.asarray(c.covariance, float).tolist(), "stats": dict(c.stats)}
            for c in cameras
        ],
    })


def read_intrinsics(path) -> list[CameraIntrinsics]:
    path = Path(path)
    d = _read_json(path, "intrinsics", INTRINSICS_FORMAT)
    if d.get("version") != INTRINSICS_VERSION:
        raise DataError(f"{path}: version {d.get('version')!r} not supported")
    out = []
    try:
        for i, c in enumerate(d["cameras"]):
            w = f"cameras[{i}]"
            names = [str(n) for n in c["params"]]
            out.append(CameraIntrinsics(
                str(c["id"]), int(c["width"]), int(c["height"]), _array(path, f"{w}.K", c["K"], (3, 3)),
                _array(path, f"{w}.dist", c["dist"], (5,)), str(c["model"]), names,
                _array(path, f"{w}.covariance", c["covariance"], (len(names), len(names))), dict(c.get("stats", {})),
            ))
    except KeyError as e:
        raise DataError(f"{path}: missing key {e}") from None
    return out


# -- the calibration a session is processed with ------------------------------


def session_calibration_path(session_dir, override=None) -> Path:
    """The calibration file to process ``session_dir`` with.

    ``override`` (the ``--calibration`` flag) wins when given; otherwise the
    copy of the rig's current calibration the session took at capture start
    (``SESSION/calibration.json``).  Either missing is a one-line
    :class:`~btfkit.errors.ConfigError` saying how to provide one.
    """
    if override is not None:
        path = Path(override)
        if not path.is_file():
            raise ConfigError(f"{path}: no such calibration file (given with --calibration)")
        return path
    path = Path(session_dir) / SESSION_CALIBRATION
    if not path.is_file():
        raise ConfigError(
            f"{Path(session_dir)}: the session holds no {SESSION_CALIBRATION}: name the rig's current calibration "
            f"in the rig file (calibration = \"FILE\") before capturing, or pass --calibration FILE")
    return path
