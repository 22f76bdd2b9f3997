"""ChArUco boards: the OpenCV board for a :class:`~btfkit.config.BoardConfig`,
its geometry, and printable PNG / PDF files at exact physical scale.

Board frame (OpenCV's, ``cv2.aruco.CharucoBoard``): origin at the top-left
corner of the printed board, x to the right along the columns of squares,
y down along the rows, z into the board (right-handed), metres.  Chessboard
corner k sits at ((k mod (nx−1)) + 1, (k div (nx−1)) + 1) · square length.

Boards with an even number of rows were laid out differently before
OpenCV 4.6 (and by calib.io's generator); ``legacy_pattern = true`` selects
that layout (``CharucoBoard.setLegacyPattern``, see opencv/opencv#23152).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..config import BoardConfig
from ..errors import ConfigError

__all__ = [
    "charuco_board",
    "aruco_dictionary",
    "board_size_m",
    "board_corner_points",
    "board_bitmap",
    "write_board_png",
    "write_board_pdf",
    "rotation_about",
    "board_to_sample_reference",
    "board_pose_on_holder",
]

_MM_PER_INCH = 25.4


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined ArUco dictionary called ``name`` (e.g. "DICT_5X5_100")."""
    code = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(code, int):
        raise ConfigError(f"board.dictionary: unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(code)


def charuco_board(cfg: BoardConfig) -> cv2.aruco.CharucoBoard:
    """The OpenCV ChArUco board ``cfg`` describes (legacy layout if asked)."""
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
    """Printed width and height of the board (metres), without margins."""
    return cfg.squares_x * cfg.square_length_m, cfg.squares_y * cfg.square_length_m


def board_corner_points(cfg: BoardConfig) -> np.ndarray:
    """The chessboard corners (N, 3) in the board frame, in ChArUco id order."""
    return np.asarray(charuco_board(cfg).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def board_bitmap(cfg: BoardConfig, pixels_per_square: int = 120) -> np.ndarray:
    """The board as an 8-bit image (rows, cols), no margin, exactly
    ``pixels_per_square`` pixels per square so that square edges fall on
    pixel edges (board point x ↔ pixel column x / pitch − ½)."""
    pps = int(pixels_per_square)
    if pps < 8:
        raise ValueError("pixels_per_square must be ≥ 8")
    size = (cfg.squares_x * pps, cfg.squares_y * pps)
    return charuco_board(cfg).generateImage(size, marginSize=0, borderBits=1)


def _figure(cfg: BoardConfig, margin_m: float, pixels_per_square: int):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    w, h = board_size_m(cfg)
    text_band = 0.012  # room below the board for the scale bar and the legend
    page_w = w + 2 * margin_m
    page_h = h + 2 * margin_m + text_band
    fig = Figure(figsize=(page_w * 1000 / _MM_PER_INCH, page_h * 1000 / _MM_PER_INCH))
    # The axes span exactly the board: figure fractions of the page size.
    ax = fig.add_axes([margin_m / page_w, (margin_m + text_band) / page_h, w / page_w, h / page_h])
    ax.imshow(board_bitmap(cfg, pixels_per_square), cmap="gray", vmin=0, vmax=255,
              interpolation="nearest", extent=(0, w * 1000, h * 1000, 0))
    ax.set_axis_off()
    bar = fig.add_axes([margin_m / page_w, margin_m / page_h, 0.01 / page_w, 0.002 / page_h])
    bar.add_patch(matplotlib.patches.Rectangle((0, 0), 1, 1, color="black"))
    bar.set_xlim(0, 1)
    bar.set_ylim(0, 1)
    bar.set_axis_off()
    legend = (
        f"ChArUco {cfg.squares_x}×{cfg.squares_y} squares, square {cfg.square_length_m * 1000:g} mm, "
        f"marker {cfg.marker_length_m * 1000:g} mm, {cfg.dictionary}"
        f"{', legacy pattern' if cfg.legacy_pattern else ''}.  Bar: 10 mm.  Print at 100 % (no scaling)."
    )
    fig.text((margin_m + 0.012) / page_w, (margin_m + 0.001) / page_h, legend, fontsize=5, va="center")
    return fig


def write_board_png(path, cfg: BoardConfig, dpi: int = 600, margin_m: float = 0.01) -> Path:
    """Write the board as a PNG whose pixels are 1/``dpi`` inch (the DPI is
    stored in the file), board at its physical size plus ``margin_m``."""
    path = Path(path)
    fig = _figure(cfg, margin_m, pixels_per_square=max(8, int(round(cfg.square_length_m * 1000 / _MM_PER_INCH * dpi))))
    fig.savefig(path, dpi=dpi, format="png")
    return path


def write_board_pdf(path, cfg: BoardConfig, margin_m: float = 0.01) -> Path:
    """Write the board as a one-page PDF whose page is the board plus
    ``margin_m`` on every side (and a legend band), at exact scale."""
    path = Path(path)
    fig = _figure(cfg, margin_m, pixels_per_square=240)
    fig.savefig(path, format="pdf")
    return path


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return cv2.Rodrigues(a * float(angle))[0]


def board_to_sample_reference(cfg: BoardConfig) -> tuple[np.ndarray, np.ndarray]:
    """Board → sample frame (R, t) of the board lying face up on the holder in
    its reference placement: board centre on the sample origin, board x along
    sample x, the printed "up" of the board along sample +y (so board y = −y
    and board z = −z, the printed face towards +z).  This placement *defines*
    the dome frame when the dome is calibrated."""
    w, h = board_size_m(cfg)
    R = np.diag([1.0, -1.0, -1.0])
    return R, -R @ np.array([w / 2, h / 2, 0.0])


def board_pose_on_holder(
    cfg: BoardConfig, tilt_deg: float = 0.0, tilt_axis_deg: float = 0.0, rotation_deg: float = 0.0, centre=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Board → sample (R, t) for the board on a holder that is rotated by
    ``rotation_deg`` about the sample normal, then tilted by ``tilt_deg`` about
    the in-plane axis at azimuth ``tilt_axis_deg`` (from +x towards +y), with
    the board centre moved to ``centre`` (metres)."""
    R0, t0 = board_to_sample_reference(cfg)
    Rz = rotation_about((0, 0, 1), np.deg2rad(rotation_deg))
    a = np.deg2rad(tilt_axis_deg)
    Rt = rotation_about((np.cos(a), np.sin(a), 0.0), np.deg2rad(tilt_deg))
    R = Rt @ Rz @ R0
    return R, Rt @ Rz @ t0 + np.asarray(centre, dtype=np.float64)
