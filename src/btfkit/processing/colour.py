"""Camera RGB → the cube's working space (linear Rec.709/sRGB or ACEScg).

The transform acts on white-balanced camera RGB, i.e. after the per-channel
radiometric calibration, which makes a neutral surface read alike in every
channel.  It is

    T = M_XYZ→work · CAT(w_scene → w_work) · CM⁻¹ · diag(n),

following the DNG specification 1.4.0.0, chapter 6 ("Mapping Camera Color
Space to CIE XYZ Space", the case without ForwardMatrix): CM is the DNG
ColorMatrix (XYZ → camera) interpolated between ColorMatrix1 and
ColorMatrix2 linearly in inverse correlated colour temperature (mired) of the
scene white, n the camera neutral (AsShotNeutral), the scene white
w_scene = CM⁻¹·n (found by the spec's fixed-point iteration between xy and
CCT), and CAT a von Kries-type chromatic adaptation (Bradford by default, or
CAT02; Fairchild, "Color Appearance Models", 3rd ed., ch. 9) to the working
space's white.  CM⁻¹·diag(n) is scaled so that white (1, 1, 1) maps to
Y = 1, hence T·(1, 1, 1) = (1, 1, 1): neutrals keep their value and the
radiometric scale is unchanged.  AnalogBalance, CameraCalibration and
ForwardMatrix tags are not used.

Files that are not DNGs use LibRaw's built-in ColorMatrix for the camera
(``rgb_xyz_matrix``, a D65 matrix) with the camera neutral of a D65 scene.
A file with neither gets a :class:`~btfkit.errors.DataError` unless the
configuration makes an explicit choice: ``colour_matrix = "identity"``
(camera RGB taken as the working space) or a 3×3 matrix (white-balanced
camera RGB → working space, e.g. from a colour chart fit).

``colour_matrix = "calibration"`` takes each camera's colour chart fit from
the calibration file (``btfkit calibrate colour``): the white balance w
(per channel) and then colour-science's correction of the recorded method
(a 3×3 or a root-polynomial, Finlayson et al. 2015), which the fit scaled
so that (1, 1, 1) maps to Y = 1.  Only a transform that commutes with
exposure, T(k·x) = k·T(x), is applied; the others are refused.

The simulated camera's RGB is linear Rec.709 and its DNG says so
(ColorMatrix1 = the Rec.709 XYZ → RGB matrix under D65), so T is the
identity for the simulator in sRGB (to the 10⁻⁶ of the DNG's rationals).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import colour
import numpy as np
import tifffile

from ..errors import ConfigError, DataError

__all__ = [
    "WORKING_SPACES",
    "ILLUMINANT_CCT_K",
    "DngColour",
    "read_dng_colour",
    "interpolate_colour_matrix",
    "scene_white_xy",
    "camera_to_working_matrix",
    "colour_transform_for",
    "apply_colour_matrix",
    "ChartTransform",
    "chart_transform_of",
    "apply_colour_transform",
]

#: Working-space names → colour-science colourspaces (used linear, no transfer function).
WORKING_SPACES = {"sRGB": "sRGB", "ACEScg": "ACEScg"}

#: Approximate correlated colour temperature (K) of the EXIF LightSource codes
#: a DNG CalibrationIlluminant may name (CIE illuminants at their nominal CCT).
ILLUMINANT_CCT_K = {
    1: 5500.0, 2: 4150.0, 3: 2850.0, 4: 5500.0, 9: 5500.0, 10: 6500.0, 11: 7500.0, 12: 6430.0, 13: 5000.0,
    14: 4150.0, 15: 3450.0, 16: 2940.0, 17: 2856.0, 18: 4874.0, 19: 6774.0, 20: 5503.0, 21: 6504.0, 22: 7504.0,
    23: 5003.0, 24: 3200.0,
}


@dataclass
class DngColour:
    """Colour tags of a DNG's IFD0: [(CalibrationIlluminant code, ColorMatrix
    (3, 3) XYZ → camera)], and AsShotNeutral (3,) or None."""

    matrices: list[tuple[int, np.ndarray]]
    as_shot_neutral: np.ndarray | None


def _rationals(value, n) -> np.ndarray | None:
    v = np.asarray(value, dtype=np.float64).ravel()
    if v.size == 2 * n:  # (numerator, denominator) pairs
        v = v[0::2] / v[1::2]
    return v if v.size == n else None


def read_dng_colour(path) -> DngColour | None:
    """The colour tags of the DNG at ``path``; None if it is no DNG or has no
    ColorMatrix1.  Malformed tags raise :class:`DataError`."""
    try:
        with tifffile.TiffFile(path) as tf:
            tags = tf.pages.first.tags
            if 50706 not in tags:
                return None
            matrices = []
            for cm_tag, ill_tag in ((50721, 50778), (50722, 50779)):
                if cm_tag not in tags:
                    continue
                m = _rationals(tags[cm_tag].value, 9)
                if m is None:
                    raise DataError(f"{path}: ColorMatrix tag {cm_tag} has {np.size(tags[cm_tag].value)} values (3 colours need 9)")
                code = int(tags[ill_tag].value) if ill_tag in tags else 21
                matrices.append((code, m.reshape(3, 3)))
            neutral = _rationals(tags[50728].value, 3) if 50728 in tags else None
    except (tifffile.TiffFileError, OSError, ValueError):
        return None
    if not matrices:
        return None
    return DngColour(matrices, neutral)


def _cct(code: int, path) -> float:
    if code not in ILLUMINANT_CCT_K:
        raise DataError(f"{path}: CalibrationIlluminant {code} has no known colour temperature")
    return ILLUMINANT_CCT_K[code]


def interpolate_colour_matrix(matrices, cct_k: float, path="") -> np.ndarray:
    """ColorMatrix at a scene white of ``cct_k`` K: linear in 1/CCT between
    the two calibration illuminants, clamped outside them (DNG 1.4.0.0, ch. 6)."""
    if len(matrices) == 1:
        return matrices[0][1]
    (c1, m1), (c2, m2) = sorted(matrices[:2], key=lambda cm: _cct(cm[0], path))
    t1, t2 = _cct(c1, path), _cct(c2, path)
    if t1 == t2:
        return m1
    g = float(np.clip((1 / cct_k - 1 / t2) / (1 / t1 - 1 / t2), 0.0, 1.0))
    return g * m1 + (1 - g) * m2


def scene_white_xy(matrices, neutral, path="", iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(xy, ColorMatrix) of the scene white whose camera response is
    ``neutral``: the fixed point xy → CCT → CM(CCT) → XYZ = CM⁻¹·n → xy."""
    xy = np.array(colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D50"])
    cm = matrices[0][1]
    for _ in range(iterations):
        cct = float(np.clip(colour.xy_to_CCT(xy, method="Hernandez 1999"), 2000.0, 25000.0))
        cm = interpolate_colour_matrix(matrices, cct, path)
        XYZ = np.linalg.solve(cm, neutral)
        new = XYZ[:2] / XYZ.sum()
        if np.max(np.abs(new - xy)) < 1e-9:
            return new, cm
        xy = new
    return xy, cm


def camera_to_working_matrix(colour_matrix_xyz_to_camera, neutral, working_space: str = "sRGB",
                             adaptation: str = "Bradford") -> np.ndarray:
    """T (3, 3) from white-balanced camera RGB to ``working_space`` (formula in
    the module docstring) for one XYZ → camera matrix and camera neutral."""
    if working_space not in WORKING_SPACES:
        raise ConfigError(f"processing.working_space: {working_space!r} is not one of {sorted(WORKING_SPACES)}")
    if adaptation not in ("Bradford", "CAT02"):
        raise ConfigError(f"processing.chromatic_adaptation: {adaptation!r} is not 'Bradford' or 'CAT02'")
    cm = np.asarray(colour_matrix_xyz_to_camera, dtype=np.float64)
    n = np.asarray(neutral, dtype=np.float64)
    cam_to_xyz = np.linalg.inv(cm) @ np.diag(n)
    white = cam_to_xyz @ np.ones(3)
    cam_to_xyz = cam_to_xyz / white[1]  # white (1, 1, 1) → Y = 1
    space = colour.RGB_COLOURSPACES[WORKING_SPACES[working_space]]
    # the white that the XYZ → RGB matrix applied below maps to (1, 1, 1):
    # colour-science's sRGB matrices are the rounded ones of IEC 61966-2-1,
    # which meet D65 and each other's inverse only to ~1e-4
    to_rgb = np.asarray(space.matrix_XYZ_to_RGB)
    white_work = np.linalg.solve(to_rgb, np.ones(3))
    cat = colour.adaptation.matrix_chromatic_adaptation_VonKries(white / white[1], white_work, transform=adaptation)
    return to_rgb @ cat @ cam_to_xyz


@dataclass(frozen=True)
class ChartTransform:
    """A camera's colour chart transform from the calibration file:
    rgb → correction(w ⊙ rgb) with colour-science's ``method``
    (``settings``: its degree or terms) and ``ccm`` (3, k)."""

    method: str
    settings: dict
    white_balance: np.ndarray
    ccm: np.ndarray
    label: str = ""

    def __call__(self, rgb) -> np.ndarray:
        x = np.asarray(rgb, dtype=np.float64) * self.white_balance
        out = colour.characterisation.apply_matrix_colour_correction(x, self.ccm, method=self.method, **self.settings)
        return np.asarray(out, dtype=np.float32)


def chart_transform_of(cal, camera_id: str, working_space: str) -> ChartTransform:
    """Camera ``camera_id``'s :class:`ChartTransform` from the calibration
    ``cal``; missing, for another working space, not applicable or not
    exposure-invariant: :class:`ConfigError` naming the camera."""
    where = f"calibration colour.cameras.{camera_id}"
    rec = ((cal.colour or {}).get("cameras") or {}).get(camera_id)
    if rec is None:
        raise ConfigError(f"processing.colour_matrix = \"calibration\": the calibration has no colour record for camera "
                          f"{camera_id!r}: run `btfkit calibrate colour` for it")
    if rec["working_space"] != working_space:
        raise ConfigError(f"{where}: fitted for {rec['working_space']}, processing.working_space is {working_space}: "
                          f"run `btfkit calibrate colour --working-space {working_space}`")
    t = ChartTransform(str(rec["method"]), dict(rec.get("settings", {})), np.asarray(rec["white_balance"], float),
                       np.asarray(rec["ccm"], float), str(rec.get("label", rec["method"])))
    probe = np.array([[0.2, 0.5, 0.1], [0.9, 0.3, 0.6]])
    try:
        a, b = t(probe).astype(np.float64), t(4.0 * probe).astype(np.float64)
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{where}: method {t.method!r} with {t.settings} cannot apply its ccm {t.ccm.shape}: {e}") from None
    if not np.allclose(b, 4.0 * a, rtol=1e-5, atol=1e-7):
        raise ConfigError(f"{where}: the {t.label} transform does not commute with exposure (T(k·x) ≠ k·T(x)); "
                          "a BTF spans decades of radiance: fit a 3×3 or root-polynomial one")
    return t


def apply_colour_transform(rgb: np.ndarray, transform) -> np.ndarray:
    """rgb (..., 3) through a 3×3 matrix (:func:`apply_colour_matrix`) or a :class:`ChartTransform`."""
    if isinstance(transform, ChartTransform):
        return transform(rgb)
    return apply_colour_matrix(rgb, transform)


def colour_transform_for(raw, working_space: str = "sRGB", choice="dng", adaptation: str = "Bradford",
                         chart: ChartTransform | None = None):
    """(T, how it was chosen) for a decoded raw frame (:class:`~btfkit.processing.raw.RawImage`).

    ``choice``: "dng" (the file's matrices, see the module docstring),
    "identity", "calibration" (``chart``, the camera's
    :func:`chart_transform_of`), or a 3×3 white-balanced camera RGB →
    working space matrix.
    """
    path = Path(raw.path)
    if isinstance(choice, str):
        if choice == "identity":
            return np.eye(3), f"identity (configured: camera RGB taken as {working_space})"
        if choice == "calibration":
            if chart is None:
                raise ConfigError("processing.colour_matrix = \"calibration\": no colour record was given")
            return chart, f"colour chart fit from the calibration ({chart.label})"
        if choice != "dng":
            raise ConfigError(f"processing.colour_matrix: {choice!r} is not 'dng', 'identity', 'calibration' "
                              "or a 3×3 matrix")
        tags = read_dng_colour(path)
        if tags is not None:
            neutral = tags.as_shot_neutral
            if neutral is None or not np.all(np.isfinite(neutral)) or np.any(neutral <= 0):
                # no white balance: the neutral of a D65 scene under the D65-nearest matrix
                cm = interpolate_colour_matrix(tags.matrices, 6504.0, path)
                neutral = cm @ colour.xy_to_XYZ(colour.RGB_COLOURSPACES["sRGB"].whitepoint)
            _, cm = scene_white_xy(tags.matrices, neutral, path)
            how = f"DNG ColorMatrix ({', '.join(str(c) for c, _ in tags.matrices)}), AsShotNeutral"
            return camera_to_working_matrix(cm, neutral, working_space, adaptation), how
        if raw.rgb_xyz_matrix is not None:
            cm = np.asarray(raw.rgb_xyz_matrix, dtype=np.float64)
            neutral = cm @ colour.xy_to_XYZ(colour.RGB_COLOURSPACES["sRGB"].whitepoint)
            return camera_to_working_matrix(cm, neutral, working_space, adaptation), "LibRaw colour table (D65)"
        raise DataError(
            f"{path}: no colour matrix in the file (no DNG ColorMatrix, no LibRaw table for this camera): "
            f"set processing colour_matrix = \"identity\" to take camera RGB as {working_space}, "
            f"or give a 3×3 camera → {working_space} matrix"
        )
    m = np.asarray(choice, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ConfigError(f"processing.colour_matrix: expected 'dng', 'identity', 'calibration' or a finite 3×3 matrix, "
                          f"got shape {m.shape}")
    return m, "3×3 matrix from the configuration"


def apply_colour_matrix(rgb: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """rgb (..., 3) → (..., 3) = rgb · matrixᵀ (float32)."""
    m = np.asarray(matrix, dtype=np.float32)
    if np.array_equal(m, np.eye(3, dtype=np.float32)):
        return np.asarray(rgb, dtype=np.float32)
    return (np.asarray(rgb, dtype=np.float32) @ m.T).astype(np.float32)
