"""ChArUco boards: printable PNG / PDF files at exact physical scale, and the
board's geometry (defined in :mod:`btfkit.geometry.charuco`, re-exported).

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

from ..config import BoardConfig
from ..geometry.charuco import (aruco_dictionary, board_bitmap, board_corner_points, board_pose_on_holder,  # noqa: F401
                                board_size_m, board_to_sample_reference, charuco_board, rotation_about)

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
    fig.savefig(path, format="pdf", metadata={"CreationDate": None})  # the same board: the same bytes
    return path


