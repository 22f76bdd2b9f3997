"""ChArUco corner detection (OpenCV 5 ``cv2.aruco.CharucoDetector``) with
marker refinement and outlier rejection.

Steps: ArUco markers are detected and missed ones recovered against the
board layout (``CharucoParameters.tryRefineMarkers``,
``cv2.aruco.ArucoDetector.refineDetectedMarkers``); chessboard corners are
interpolated from the markers by local homographies and refined to
sub-pixel accuracy (``cornerSubPix``) inside the detector.  A corner is then
rejected when it disagrees with the homography that maps the board plane to
the (undistorted, when the camera is known) image of all the other corners
(RANSAC, ``cv2.findHomography``; Hartley & Zisserman, *Multiple View
Geometry*, 2nd ed., §4.7): a plane seen through a pinhole is a homography,
so a corner far from it was interpolated from a wrong marker.

A detection never raises because too few corners were found: it says so in
``ok`` / ``message``, and :func:`require_corners` turns that into a
:class:`~btfkit.errors.DataError` where a caller needs the corners.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import BoardConfig
from ..errors import DataError
from .board import charuco_board

__all__ = ["BoardDetection", "detect_board", "detect_markers", "marker_poses", "require_corners", "to_grey8", "MIN_CORNERS"]

#: Fewest corners a view must have to enter a calibration: a homography has
#: 8 degrees of freedom, and 6 non-collinear corners (12 equations) leave
#: 4 to detect an outlier.
MIN_CORNERS = 6


@dataclass
class BoardDetection:
    """The ChArUco corners found in one image.

    ids (n,) corner ids; image_points (n, 2) pixels; object_points (n, 3)
    board frame (metres); marker_ids the ArUco markers seen; rejected ids of
    corners dropped as outliers; ok whether the view can enter a
    calibration, and if not, why (message)."""

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    marker_ids: np.ndarray
    image_size: tuple[int, int]
    rejected: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    ok: bool = True
    message: str = ""
    source: str = ""

    @property
    def n(self) -> int:
        return int(self.ids.size)


def to_grey8(image) -> np.ndarray:
    """An 8-bit single-channel copy of a grey or BGR image (uint8, uint16 or
    float in [0, 1]); 16-bit and float images are scaled by their range."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise DataError(f"image must be grey or BGR, got shape {img.shape}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    f = img.astype(np.float64)
    if not np.all(np.isfinite(f)):
        f = np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0)
    hi = f.max()
    scale = 255.0 / hi if hi > 0 else 0.0
    return np.clip(np.rint(f * scale), 0, 255).astype(np.uint8)


def _detector(board: cv2.aruco.CharucoBoard) -> cv2.aruco.CharucoDetector:
    cp = cv2.aruco.CharucoParameters()
    cp.tryRefineMarkers = True  # recover missed markers from the board layout
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    # Oblique views shrink markers along one axis: accept smaller, thinner ones.
    dp.minMarkerPerimeterRate = 0.01
    dp.polygonalApproxAccuracyRate = 0.05
    return cv2.aruco.CharucoDetector(board, cp, dp, cv2.aruco.RefineParameters())


def _homography_outliers(obj_xy, img, threshold_px: float) -> np.ndarray:
    """Mask of points (n,) off the RANSAC homography board plane → image."""
    if len(obj_xy) < 5:
        return np.zeros(len(obj_xy), dtype=bool)
    H, inl = cv2.findHomography(obj_xy, img, cv2.RANSAC, threshold_px, maxIters=2000, confidence=0.999)
    if H is None:
        return np.zeros(len(obj_xy), dtype=bool)
    return inl.ravel() == 0


def detect_board(
    image,
    cfg: BoardConfig,
    *,
    K=None,
    dist=None,
    min_corners: int = MIN_CORNERS,
    outlier_px: float = 2.0,
    source: str = "",
) -> BoardDetection:
    """Detect the ChArUco corners of board ``cfg`` in ``image``.

    With the intrinsics ``K``, ``dist`` the outlier test runs on undistorted
    pixels (tight), without them on raw pixels (distortion bends the
    homography, so ``outlier_px`` should then allow for it)."""
    grey = to_grey8(image)
    board = charuco_board(cfg)
    cc, ci, _mc, mi = _detector(board).detectBoard(grey)
    size = (int(grey.shape[1]), int(grey.shape[0]))
    marker_ids = np.zeros(0, np.int32) if mi is None else np.asarray(mi, np.int32).ravel()
    empty = BoardDetection(np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros((0, 3)), marker_ids, size, source=source)
    if ci is None or len(ci) == 0:
        empty.ok = False
        empty.message = f"{source or 'image'}: no ChArUco corners found ({marker_ids.size} markers seen)"
        return empty
    ids = np.asarray(ci, np.int32).ravel()
    img = np.asarray(cc, np.float64).reshape(-1, 2)
    obj = np.asarray(board.getChessboardCorners(), np.float64).reshape(-1, 3)[ids]
    test = img
    if K is not None:
        d = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
        test = cv2.undistortPoints(img.reshape(-1, 1, 2), np.asarray(K, np.float64), d, P=np.asarray(K, np.float64)).reshape(-1, 2)
    bad = _homography_outliers(obj[:, :2], test, outlier_px)
    det = BoardDetection(ids[~bad], img[~bad], obj[~bad], marker_ids, size, rejected=ids[bad], source=source)
    where = source or "image"
    if det.n < min_corners:
        det.ok = False
        det.message = f"{where}: only {det.n} ChArUco corners found (need {min_corners})"
    elif board.checkCharucoCornersCollinear(det.ids.reshape(-1, 1)):
        det.ok = False
        det.message = f"{where}: the {det.n} ChArUco corners found are collinear"
    return det


def require_corners(det: BoardDetection) -> BoardDetection:
    """``det`` if it can enter a calibration, else raise DataError with its message."""
    if not det.ok:
        raise DataError(det.message)
    return det


def detect_markers(image, dictionary: str) -> tuple[np.ndarray, np.ndarray]:
    """Single ArUco markers of ``dictionary``: ids (m,) and corners (m, 4, 2)
    in OpenCV's order (top-left, top-right, bottom-right, bottom-left),
    sub-pixel refined."""
    from .board import aruco_dictionary

    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), dp).detectMarkers(to_grey8(image))
    if ids is None:
        return np.zeros(0, np.int32), np.zeros((0, 4, 2))
    order = np.argsort(np.asarray(ids).ravel())
    return np.asarray(ids, np.int32).ravel()[order], np.asarray(corners, np.float64).reshape(-1, 4, 2)[order]


def marker_poses(corners, marker_length_m: float, K, dist) -> tuple[np.ndarray, np.ndarray]:
    """Marker → camera rotations (m, 3, 3) and translations (m, 3) of square
    markers of side ``marker_length_m`` (``cv2.solvePnP`` with
    SOLVEPNP_IPPE_SQUARE: Collins & Bartoli, "Infinitesimal plane-based pose
    estimation", IJCV 109, 2014).  Marker frame: centre origin, x right,
    y up, z out of the marker (towards a camera that sees it)."""
    h = marker_length_m / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)
    Rs, ts = [], []
    for c in np.asarray(corners, np.float64).reshape(-1, 4, 2):
        ok, r, t = cv2.solvePnP(obj, c, np.asarray(K, np.float64), np.asarray(dist, np.float64), flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            raise DataError("marker pose: solvePnP failed")
        Rs.append(cv2.Rodrigues(r)[0])
        ts.append(t.ravel())
    return np.array(Rs).reshape(-1, 3, 3), np.array(ts).reshape(-1, 3)
