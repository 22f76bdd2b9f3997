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

Optional radiometric sections (any version; absent until measured):

    noise:             sensor noise from photon transfer (``btfkit calibrate
                       noise``): {source, cameras: {id: {n_flat_pairs,
                       n_dark_pairs, channels: {R|G|B: {gain_dn_per_e,
                       gain_sigma, read_noise_e, read_noise_sigma_e,
                       dark_current_e_per_s, dark_current_sigma_e_per_s,
                       linearity_error_percent, n_pairs_fit}}}}}
    lights_radiometry: each light's measured intensity and colour on a white
                       reference (``btfkit calibrate radiometry``): {source,
                       reference_albedo (3), colourspace, lights: {id:
                       {intensity (3), sigma (3), relative, relative_sigma,
                       rgb (3), rgb_sigma (3), xy (2), nominal_intensity (3),
                       n_cameras, n_texels}}}; lights[].intensity holds the
                       measured intensity then, so processing divides by it.
    colour:            each camera's colour transform from a colour chart
                       (``btfkit calibrate colour``): {cameras: {id:
                       {working_space, reference, method, settings, label,
                       white_balance (3), ccm (3×k), chart_scale, light,
                       delta_e_2000 {mean, median, max, fit, per_patch_…},
                       methods [every candidate's scores]}}}; processing
                       applies it with ``colour_matrix = "calibration"``.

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
    "SESSION_CALIBRATION", "session_calibration_path", "noise_model_of",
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
    noise: dict | None = None  # see the module docstring
    lights_radiometry: dict | None = None
    colour: dict | None = None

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
            **({"noise": self.noise} if self.noise else {}),
            **({"lights_radiometry": self.lights_radiometry} if self.lights_radiometry else {}),
            **({"colour": self.colour} if self.colour else {}),
        }


def write_calibration(path, cal: Calibration) -> None:
    """Write a calibration file atomically (JSON).

    Parameters
    ----------
    path : path
    cal : Calibration
    """
    atomic_write_json(path, cal.to_dict())


#: The largest sample grid a calibration may declare (as the rig file's ``[sample]``).
MAX_GRID_SIDE = 8192
#: The largest sensor side a calibration may declare, in pixels.
MAX_IMAGE_SIDE = 65535


def _fail(path, where, what) -> DataError:
    return DataError(f"{path}: {where}: {what}")


def _array(path, where, value, shape):
    """``value`` as float64 of ``shape`` (None: any 1-D length), every entry a finite JSON number."""
    if isinstance(value, (str, bytes, dict)) or value is None or isinstance(value, bool):
        raise _fail(path, where, f"expected numbers, got {type(value).__name__}")
    try:
        a = np.asarray(value)
    except (TypeError, ValueError):
        raise _fail(path, where, "not numbers (ragged or nested wrongly)") from None
    if a.dtype.kind not in "iuf":
        raise _fail(path, where, "not numbers" + (" (ragged or nested wrongly)" if a.dtype == object else ""))
    if shape is None and a.ndim != 1:
        raise _fail(path, where, f"shape {a.shape}, expected a list of numbers")
    if shape is not None and a.shape != shape:
        raise _fail(path, where, f"shape {a.shape}, expected {shape}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise _fail(path, where, "contains NaN or inf")
    return a


def _positive(path, where, a):
    if not np.all(a > 0):
        raise _fail(path, where, f"every entry must be > 0, got {a.tolist()}")
    return a


def _int(path, where, value, lo, hi) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, where, f"expected an integer, got {value!r}"[:200])
    if not lo <= value <= hi:
        raise _fail(path, where, f"{value} is outside {lo} … {hi}")
    return value


def _str(path, where, value) -> str:
    if not isinstance(value, str):
        raise _fail(path, where, f"expected a string, got {type(value).__name__}")
    return value


def _obj(path, where, value) -> dict:
    if not isinstance(value, dict):
        raise _fail(path, where, f"expected an object, got {type(value).__name__}")
    return value


def _list(path, where, value) -> list:
    if not isinstance(value, list):
        raise _fail(path, where, f"expected a list, got {type(value).__name__}")
    return value


def _key(path, where, d: dict, key):
    if key not in d:
        raise DataError(f"{path}: {where}: missing key {key!r}")
    return d[key]


def _camera_matrix(path, where, value) -> np.ndarray:
    """K of a pinhole camera: fx, fy > 0, zero bottom row but the 1, finite."""
    K = _array(path, where, value, (3, 3))
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise _fail(path, where, f"focal lengths must be > 0, got fx {K[0, 0]:g}, fy {K[1, 1]:g}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise _fail(path, where, "not a camera matrix (expected rows [fx s cx], [0 fy cy], [0 0 1])")
    return K


def _rotation(path, where, value) -> np.ndarray:
    R = _array(path, where, value, (3, 3))
    # calibrations write R from Rodrigues vectors: orthonormal to rounding
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise _fail(path, where, "not a rotation matrix (R·Rᵀ ≠ I or det < 0)")
    return R


def _covariance(path, where, value, n) -> np.ndarray:
    C = _array(path, where, value, (n, n))
    if np.any(np.diag(C) < 0):
        raise _fail(path, where, "negative variances on the diagonal")
    return C


def _read_json(path: Path, what: str, fmt: str) -> dict:
    """The JSON object in ``path`` whose ``format`` is ``fmt`` (one-line DataError otherwise)."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"{path}: no such {what} file") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a directory, expected a {what} file") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except RecursionError:
        raise DataError(f"{path}: invalid JSON: nested too deeply") from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise DataError(f"{path}: format is not {fmt!r}")
    return d


def read_calibration(path) -> Calibration:
    """Read a calibration file, every field checked.

    Parameters
    ----------
    path : path

    Returns
    -------
    Calibration

    Raises
    ------
    DataError
        One line naming the file and the field, for any missing key, wrong
        type or value no camera can have (K with focal lengths ≤ 0, R not a
        rotation, radiometric or intensity ≤ 0, a grid larger than
        :data:`MAX_GRID_SIDE`).
    """
    path = Path(path)
    d = _read_json(path, "calibration", CALIBRATION_FORMAT)
    if d.get("version") not in _READABLE_VERSIONS or isinstance(d.get("version"), bool):
        raise DataError(f"{path}: version {d.get('version')!r} not supported")
    s = _obj(path, "sample", _key(path, "(top level)", d, "sample"))
    pitch = _array(path, "sample.pitch_m", [_key(path, "sample", s, "pitch_m")], (1,))[0]
    if not pitch > 0:
        raise _fail(path, "sample.pitch_m", f"must be > 0, got {pitch:g}")
    grid = SampleGrid(_int(path, "sample.rows", _key(path, "sample", s, "rows"), 1, MAX_GRID_SIDE),
                      _int(path, "sample.cols", _key(path, "sample", s, "cols"), 1, MAX_GRID_SIDE), float(pitch))
    cams = []
    for i, c in enumerate(_list(path, "cameras", _key(path, "(top level)", d, "cameras"))):
        w = f"cameras[{i}]"
        c = _obj(path, w, c)
        cid = _str(path, f"{w}.id", _key(path, w, c, "id"))
        dist = _array(path, f"{w}.dist", _key(path, w, c, "dist"), None)
        if dist.size not in (4, 5, 8, 12, 14):
            raise _fail(path, f"{w}.dist", f"{dist.size} coefficients (OpenCV's models have 4, 5, 8, 12 or 14)")
        cam = PinholeCamera(
            _camera_matrix(path, f"{w}.K", _key(path, w, c, "K")),
            dist,
            _rotation(path, f"{w}.R", _key(path, w, c, "R")),
            _array(path, f"{w}.t", _key(path, w, c, "t"), (3,)),
            _int(path, f"{w}.width", _key(path, w, c, "width"), 1, MAX_IMAGE_SIDE),
            _int(path, f"{w}.height", _key(path, w, c, "height"), 1, MAX_IMAGE_SIDE),
            name=cid,
        )
        radiometric = _positive(path, f"{w}.radiometric",
                                _array(path, f"{w}.radiometric", _key(path, w, c, "radiometric"), (3,)))
        cc = CameraCalibration(cid, _str(path, f"{w}.serial", c.get("serial", "")), cam, radiometric)
        if "stats" in c:
            cc.stats = dict(_obj(path, f"{w}.stats", c["stats"]))
        if "covariance" in c:
            cov = _obj(path, f"{w}.covariance", c["covariance"])
            names = [_str(path, f"{w}.covariance.params[{k}]", n)
                     for k, n in enumerate(_list(path, f"{w}.covariance.params", _key(path, f"{w}.covariance", cov, "params")))]
            cc.covariance_params = names
            cc.covariance = _covariance(path, f"{w}.covariance.matrix", _key(path, f"{w}.covariance", cov, "matrix"),
                                        len(names))
        cams.append(cc)
    lights = []
    for i, l in enumerate(_list(path, "lights", _key(path, "(top level)", d, "lights"))):
        w = f"lights[{i}]"
        l = _obj(path, w, l)
        lights.append(LightCalibration(
            _str(path, f"{w}.id", _key(path, w, l, "id")),
            _array(path, f"{w}.position", _key(path, w, l, "position"), (3,)),
            _positive(path, f"{w}.intensity", _array(path, f"{w}.intensity", _key(path, w, l, "intensity"), (3,))),
            _covariance(path, f"{w}.covariance", l["covariance"], 3) if "covariance" in l else None,
        ))
    extra = d.get("extra", {})
    return Calibration(cams, lights, grid, _str(path, "source", d.get("source", "")), _obj(path, "extra", extra),
                       noise=_noise_section(path, d["noise"], [c.id for c in cams]) if "noise" in d else None,
                       lights_radiometry=_radiometry_section(path, d["lights_radiometry"], [l.id for l in lights])
                       if "lights_radiometry" in d else None,
                       colour=_colour_section(path, d["colour"], [c.id for c in cams]) if "colour" in d else None)


_NOISE_CHANNELS = ("R", "G", "B")


def _noise_section(path, value, camera_ids) -> dict:
    """The ``noise`` section, checked: cameras of the file, each channel with a gain > 0 and a read noise ≥ 0."""
    n = _obj(path, "noise", value)
    for cid, cam in _obj(path, "noise.cameras", _key(path, "noise", n, "cameras")).items():
        if cid not in camera_ids:
            raise _fail(path, f"noise.cameras.{cid}", "no such camera in cameras[]")
        w0 = f"noise.cameras.{cid}"
        ch = _obj(path, f"{w0}.channels", _key(path, w0, _obj(path, w0, cam), "channels"))
        for c in _NOISE_CHANNELS:
            w = f"{w0}.channels.{c}"
            rec = _obj(path, w, _key(path, f"{w0}.channels", ch, c))
            _positive(path, f"{w}.gain_dn_per_e",
                      _array(path, f"{w}.gain_dn_per_e", [_key(path, w, rec, "gain_dn_per_e")], (1,)))
            r = _array(path, f"{w}.read_noise_e", [_key(path, w, rec, "read_noise_e")], (1,))
            if r[0] < 0:
                raise _fail(path, f"{w}.read_noise_e", f"must be ≥ 0, got {r[0]:g}")
    return n


def _radiometry_section(path, value, light_ids) -> dict:
    """The ``lights_radiometry`` section, checked: every light it names is a light of the file."""
    r = _obj(path, "lights_radiometry", value)
    for lid, rec in _obj(path, "lights_radiometry.lights", _key(path, "lights_radiometry", r, "lights")).items():
        w = f"lights_radiometry.lights.{lid}"
        if lid not in light_ids:
            raise _fail(path, w, "no such light in lights[]")
        rec = _obj(path, w, rec)
        _positive(path, f"{w}.intensity", _array(path, f"{w}.intensity", _key(path, w, rec, "intensity"), (3,)))
    return r


def _colour_section(path, value, camera_ids) -> dict:
    """The ``colour`` section, checked: cameras of the file, each with a
    working space and method named, white_balance (3) > 0 and a finite ccm (3×k)."""
    c = _obj(path, "colour", value)
    for cid, rec in _obj(path, "colour.cameras", _key(path, "colour", c, "cameras")).items():
        w = f"colour.cameras.{cid}"
        if cid not in camera_ids:
            raise _fail(path, w, "no such camera in cameras[]")
        rec = _obj(path, w, rec)
        _str(path, f"{w}.working_space", _key(path, w, rec, "working_space"))
        _str(path, f"{w}.method", _key(path, w, rec, "method"))
        _obj(path, f"{w}.settings", rec.get("settings", {}))
        _positive(path, f"{w}.white_balance",
                  _array(path, f"{w}.white_balance", _key(path, w, rec, "white_balance"), (3,)))
        ccm = _key(path, w, rec, "ccm")
        k = len(ccm[0]) if isinstance(ccm, list) and ccm and isinstance(ccm[0], list) else 3
        _array(path, f"{w}.ccm", ccm, (3, k))
    return c


def noise_model_of(cal: Calibration, camera_id: str | None = None) -> tuple[float, float] | None:
    """The calibration's measured sensor noise.

    Parameters
    ----------
    cal : Calibration
    camera_id : str, optional
        One camera's, averaged over its channels; None: the average over every
        measured camera.

    Returns
    -------
    (float, float) or None
        (gain e⁻/DN, read noise DN); None when there is none.
    """
    cams = (cal.noise or {}).get("cameras", {})
    picked = [cams[camera_id]] if camera_id is not None and camera_id in cams else (
        list(cams.values()) if camera_id is None else [])
    if not picked:
        return None
    ch = [cam["channels"][c] for cam in picked for c in _NOISE_CHANNELS]
    k = np.mean([float(c["gain_dn_per_e"]) for c in ch])  # DN per electron
    read_dn = np.mean([float(c["gain_dn_per_e"]) * float(c["read_noise_e"]) for c in ch])
    return float(1.0 / k), float(read_dn)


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
    """Write an intrinsics file (one entry per camera) atomically.

    Parameters
    ----------
    path : path
    cameras : list of CameraIntrinsics
    """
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
    """Read an intrinsics file, every field checked.

    Parameters
    ----------
    path : path

    Returns
    -------
    list of CameraIntrinsics

    Raises
    ------
    DataError
        One line naming the file and the field.
    """
    path = Path(path)
    d = _read_json(path, "intrinsics", INTRINSICS_FORMAT)
    if d.get("version") != INTRINSICS_VERSION:
        raise DataError(f"{path}: version {d.get('version')!r} not supported")
    out = []
    for i, c in enumerate(_list(path, "cameras", _key(path, "(top level)", d, "cameras"))):
        w = f"cameras[{i}]"
        c = _obj(path, w, c)
        names = [_str(path, f"{w}.params[{k}]", n) for k, n in enumerate(_list(path, f"{w}.params", _key(path, w, c, "params")))]
        out.append(CameraIntrinsics(
            _str(path, f"{w}.id", _key(path, w, c, "id")),
            _int(path, f"{w}.width", _key(path, w, c, "width"), 1, MAX_IMAGE_SIDE),
            _int(path, f"{w}.height", _key(path, w, c, "height"), 1, MAX_IMAGE_SIDE),
            _camera_matrix(path, f"{w}.K", _key(path, w, c, "K")),
            _array(path, f"{w}.dist", _key(path, w, c, "dist"), (5,)), _str(path, f"{w}.model", _key(path, w, c, "model")),
            names, _covariance(path, f"{w}.covariance", _key(path, w, c, "covariance"), len(names)),
            dict(_obj(path, f"{w}.stats", c.get("stats", {}))),
        ))
    return out


# -- the calibration a session is processed with ------------------------------


def session_calibration_path(session_dir, override=None) -> Path:
    """The calibration file to process ``session_dir`` with.

    Parameters
    ----------
    session_dir : path
    override : path, optional
        The ``--calibration`` flag: wins when given.

    Returns
    -------
    Path
        ``override``, else the copy of the rig's current calibration the
        session took at capture start (``SESSION/calibration.json``).

    Raises
    ------
    ConfigError
        One line saying how to provide one, when the file is missing.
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
