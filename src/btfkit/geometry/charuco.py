"""ChArUco boards as geometry: the OpenCV board a config describes, its
corner points and printed bitmap, and where the board sits on the sample
holder (which defines the dome frame when the dome is calibrated).

Calibration detects these boards and the simulator renders them; both take
the board's geometry from here.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..config import BoardConfig
from ..errors import ConfigError

__all__ = [
    "aruco_dictionary",
    "charuco_board",
    "board_size_m",
    "board_corner_points",
    "board_bitmap",
    "rotation_about",
    "board_to_sample_reference",
    "board_pose_on_holder",
]


def aruco_dictionary(name: str, key: str = "board.dictionary") -> cv2.aruco.Dictionary:
    """The predefined ArUco dictionary called ``name``.

    Parameters
    ----------
    name : str
        An OpenCV dictionary name, e.g. "DICT_5X5_100".
    key : str
        The config key named in the error for an unknown name.

    Returns
    -------
    cv2.aruco.Dictionary

    Raises
    ------
    ConfigError
        For a name OpenCV does not define.
    """
    code = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(code, int):
        raise ConfigError(f"{key}: unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(code)


def charuco_board(cfg: BoardConfig) -> cv2.aruco.CharucoBoard:
    """The OpenCV ChArUco board ``cfg`` describes (legacy layout if asked).

    Parameters
    ----------
    cfg : BoardConfig
        Squares, their size, the marker size, dictionary and layout.

    Returns
    -------
    cv2.aruco.CharucoBoard
    """
    d = aruco_dictionary(cfg.dictionary)
    n_markers = (cfg.squares_x * cfg.squares_y) // 2
    if n_markers > len(d.bytesList):
        raise ConfigError(
            f"board: {cfg.squares_x}×{cfg.squares_y} squares need {n_markers} markers, "
            f"{cfg.dictionary} has {len(d.bytesList)}"
        )
    board = cv2.aruco.CharucoBoard(
        (cfg.squares_x, cfg.squares_y), cfg.square_length_m, cfg.marker_length_m, d
    )
    board.setLegacyPattern(bool(cfg.legacy_pattern))
    return board


def board_size_m(cfg: BoardConfig) -> tuple[float, float]:
    """Printed width and height of the board, without margins.

    Parameters
    ----------
    cfg : BoardConfig

    Returns
    -------
    (float, float)
        Width and height in metres: squares × square size.
    """
    return cfg.squares_x * cfg.square_length_m, cfg.squares_y * cfg.square_length_m


def board_corner_points(cfg: BoardConfig) -> np.ndarray:
    """The chessboard corners in the board frame, in ChArUco id order.

    Parameters
    ----------
    cfg : BoardConfig

    Returns
    -------
    ndarray, shape (N, 3)
        Corner positions in metres (z = 0).
    """
    return np.asarray(charuco_board(cfg).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def board_bitmap(cfg: BoardConfig, pixels_per_square: int = 120) -> np.ndarray:
    """The board as an 8-bit image, no margin, exactly ``pixels_per_square`` pixels per square.

    Square edges fall on pixel edges (board point x ↔ pixel column x / pitch − ½).

    Parameters
    ----------
    cfg : BoardConfig
    pixels_per_square : int

    Returns
    -------
    ndarray of uint8, shape (rows, cols)
    """
    pps = int(pixels_per_square)
    if pps < 8:
        raise ValueError("pixels_per_square must be ≥ 8")
    size = (cfg.squares_x * pps, cfg.squares_y * pps)
    return charuco_board(cfg).generateImage(size, marginSize=0, borderBits=1)


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` radians about the unit ``axis`` (Rodrigues).

    Parameters
    ----------
    axis : array_like, shape (3,)
        A unit vector.
    angle : float
        Radians, counter-clockwise seen from the tip of ``axis``.

    Returns
    -------
    ndarray, shape (3, 3)

    Examples
    --------
    >>> import numpy as np
    >>> (rotation_about([0, 0, 1], np.pi / 2) @ [1, 0, 0]).round(12).tolist()
    [0.0, 1.0, 0.0]
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return cv2.Rodrigues(a * float(angle))[0]


def board_to_sample_reference(cfg: BoardConfig) -> tuple[np.ndarray, np.ndarray]:
    """Board → sample frame of the board lying face up on the holder in its reference placement.

    Board centre on the sample origin, board x along sample x, the printed
    "up" of the board along sample +y (so board y = −y and board z = −z, the
    printed face towards +z).  This placement *defines* the dome frame when
    the dome is calibrated.

    Parameters
    ----------
    cfg : BoardConfig

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
        ``x_sample = R @ x_board + t``.
    """
    w, h = board_size_m(cfg)
    R = np.diag([1.0, -1.0, -1.0])
    return R, -R @ np.array([w / 2, h / 2, 0.0])


def board_pose_on_holder(
    cfg: BoardConfig, tilt_deg: float = 0.0, tilt_axis_deg: float = 0.0, rotation_deg: float = 0.0, centre=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Board → sample pose of the board on a rotated and tilted holder.

    The holder is rotated by ``rotation_deg`` about the sample normal, then
    tilted by ``tilt_deg`` about the in-plane axis at azimuth
    ``tilt_axis_deg`` (from +x towards +y), and the board centre moved to
    ``centre``.

    Parameters
    ----------
    cfg : BoardConfig
    tilt_deg, tilt_axis_deg, rotation_deg : float
        Degrees.
    centre : array_like, shape (3,)
        The board centre in the sample frame (metres).

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
        ``x_sample = R @ x_board + t``.
    """
    R0, t0 = board_to_sample_reference(cfg)
    Rz = rotation_about((0, 0, 1), np.deg2rad(rotation_deg))
    a = np.deg2rad(tilt_axis_deg)
    Rt = rotation_about((np.cos(a), np.sin(a), 0.0), np.deg2rad(tilt_deg))
    R = Rt @ Rz @ R0
    return R, Rt @ Rz @ t0 + np.asarray(centre, dtype=np.float64)
