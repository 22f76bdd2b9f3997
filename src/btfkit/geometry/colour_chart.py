"""The layout of a 24-patch colour chart (ColorChecker Classic) with four
ArUco markers beside it.

Chart frame: the plane of the chart, x to the right along the patch rows,
y up, origin at the centre of the patch area, lengths in units of the patch
pitch (the distance between neighbouring patch centres), so that one layout
describes a chart of any printed size.  Patch (row r, column c), r = 0..3
from the top ("dark skin" … "bluish green") to the bottom (the neutral row
"white" … "black"), c = 0..5 from the left, is centred at
(c − 2.5, 1.5 − r).  Seen from the front, the chart reads upright when the
image's "up" is +y.

The markers (one ArUco dictionary, four ids) stand beside the chart's left
and right edges, two on each side, their outer edges level with the top and
bottom of the patch area; their corners are in OpenCV's order for a marker
read upright (top-left, top-right, bottom-right, bottom-left), which is what
``cv2.aruco.ArucoDetector`` returns in an image of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ColourChartLayout", "CHART_ROWS", "CHART_COLS", "NEUTRAL_PATCHES"]

CHART_ROWS = 4
CHART_COLS = 6
#: Indices (row-major) of the neutral patches: the bottom row, white to black.
NEUTRAL_PATCHES = tuple(range(18, 24))


@dataclass(frozen=True)
class ColourChartLayout:
    """Chart geometry in pitch units (module docstring).

    patch: side of a printed patch; sample: side of the square sampled at
    each patch centre (inside the patch, away from its edges); marker: side
    of a marker (its black border included); gap: from the patch area's edge
    to a marker's; dictionary and marker_ids (left-top, left-bottom,
    right-top, right-bottom)."""

    patch: float = 0.8
    sample: float = 0.45
    marker: float = 1.0
    gap: float = 0.35
    dictionary: str = "DICT_4X4_50"
    marker_ids: tuple[int, int, int, int] = (40, 41, 42, 43)

    def __post_init__(self):
        if not 0 < self.sample < self.patch <= 1:
            raise ValueError("need 0 < sample < patch ≤ 1 (pitch units)")
        if not (self.marker > 0 and self.gap >= 0) or 2 * self.marker > CHART_ROWS:
            raise ValueError("markers must be > 0, gap ≥ 0, and two markers must fit beside the chart's height")
        if len(set(self.marker_ids)) != 4:
            raise ValueError("four distinct marker ids are needed")

    def patch_centres(self) -> np.ndarray:
        """(24, 2) centres, row-major."""
        r, c = np.divmod(np.arange(CHART_ROWS * CHART_COLS), CHART_COLS)
        return np.stack([c - (CHART_COLS - 1) / 2, (CHART_ROWS - 1) / 2 - r], axis=-1).astype(np.float64)

    def patch_squares(self, side: float | None = None) -> np.ndarray:
        """(24, 4, 2) corners (top-left, top-right, bottom-right, bottom-left)
        of a square of ``side`` (default: the sample square) at each patch centre."""
        h = (self.sample if side is None else float(side)) / 2
        offsets = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
        return self.patch_centres()[:, None, :] + offsets[None]

    def area_corners(self) -> np.ndarray:
        """(4, 2) corners of the patch area (top-left, top-right, bottom-right,
        bottom-left): the outer corners of the corner patches' cells."""
        hx, hy = CHART_COLS / 2, CHART_ROWS / 2
        return np.array([[-hx, hy], [hx, hy], [hx, -hy], [-hx, -hy]], dtype=np.float64)

    def marker_corners(self) -> np.ndarray:
        """(4, 4, 2) corners of the markers, in the order of ``marker_ids``."""
        hx, hy, m = CHART_COLS / 2, CHART_ROWS / 2, self.marker
        out = []
        for x0 in (-hx - self.gap - m, hx + self.gap):
            for y0 in (hy, -hy + m):  # top edge of the marker
                out.append([[x0, y0], [x0 + m, y0], [x0 + m, y0 - m], [x0, y0 - m]])
        return np.array(out, dtype=np.float64)

    def extent(self) -> tuple[float, float]:
        """Half width and half height of patch area plus markers (pitch units)."""
        return CHART_COLS / 2 + self.gap + self.marker, CHART_ROWS / 2
