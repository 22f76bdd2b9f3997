"""ArUco markers printed on the sample holder around the sample.

The holder is a flat grey plate (albedo 0.3) in the plane z = 0 of the sample
frame, a rectangle |x| ≤ hx, |y| ≤ hy that contains the sample and a ring of
markers.  Each marker is printed black (0.04) / white (0.8) with a white quiet
zone of one module around it (a module is one cell of the marker's grid:
side / (bits + 2) with a one-module black border).  Holder and print are
Lambertian: BRDF = albedo/π.

Orientation: seen from above (+z), a marker reads upright when the image's
"up" is +y, so the marker image's columns run along +x and its rows along −y.
Corners are in OpenCV's order for the marker image (top-left, top-right,
bottom-right, bottom-left), which is what ``cv2.aruco.ArucoDetector`` returns
in a camera image of the marker.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...geometry import SampleGrid
from ...geometry.charuco import aruco_dictionary

__all__ = [
    "HOLDER_ALBEDO",
    "MARKER_BLACK",
    "MARKER_WHITE",
    "MarkerLayout",
    "default_marker_layout",
    "marker_albedo",
    "marker_cells",
]

HOLDER_ALBEDO = 0.3
MARKER_BLACK = 0.04
MARKER_WHITE = 0.8


@dataclass(frozen=True)
class MarkerLayout:
    """Markers on the holder: dictionary, ids (M,), corners (M, 4, 3) in the
    sample frame (metres, z = 0, OpenCV corner order), the holder's half
    extent (hx, hy) and the width of each marker's white quiet zone."""

    dictionary: str
    ids: np.ndarray
    corners: np.ndarray
    holder_half_extent: tuple[float, float]
    quiet_zone: float

    def __post_init__(self):
        ids = np.asarray(self.ids, dtype=np.int32).reshape(-1)
        corners = np.asarray(self.corners, dtype=np.float64).reshape(-1, 4, 3)
        if ids.size != corners.shape[0]:
            raise ValueError("one set of 4 corners per marker id is needed")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "corners", corners)

    @property
    def marker_size(self) -> np.ndarray:
        """Side length of each marker (M,), metres."""
        return np.linalg.norm(self.corners[:, 1] - self.corners[:, 0], axis=-1)


def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """The printed pattern of one marker, (bits + 2)² cells, True = white."""
    d = aruco_dictionary(dictionary, key="sample.marker_dictionary")
    cells = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, int(marker_id), cells, borderBits=1)
    return img > 127


def default_marker_layout(
    grid: SampleGrid, dictionary: str = "DICT_4X4_50", marker_size=None, gap=None
) -> MarkerLayout:
    """Eight markers (ids 0–7) in a ring just outside the sample: one beside
    the middle of each edge and one off each corner, counter-clockwise from
    +x.  ``marker_size`` defaults to 0.3 × the sample's shorter side; ``gap``
    (sample edge to a marker's black border) to two modules."""
    d = aruco_dictionary(dictionary, key="sample.marker_dictionary")
    if len(d.bytesList) < 8:
        raise ValueError(f"{dictionary} has fewer than 8 markers")
    s = 0.3 * min(grid.width, grid.height) if marker_size is None else float(marker_size)
    module = s / (d.markerSize + 2)
    g = 2.0 * module if gap is None else float(gap)
    if s <= 0 or g < module:
        raise ValueError("marker_size must be > 0 and gap at least one module (the quiet zone)")
    ox = grid.width / 2 + g + s / 2  # marker centre offsets from the sample centre
    oy = grid.height / 2 + g + s / 2
    centres = [(ox, 0), (ox, oy), (0, oy), (-ox, oy), (-ox, 0), (-ox, -oy), (0, -oy), (ox, -oy)]
    h = s / 2
    corners = np.array(
        [[(cx - h, cy + h, 0), (cx + h, cy + h, 0), (cx + h, cy - h, 0), (cx - h, cy - h, 0)] for cx, cy in centres]
    )
    # Quiet zones of an edge marker and its corner neighbour must not touch.
    if h + module > min(ox, oy) - h - module:
        raise ValueError("markers overlap: the sample is too small for this marker size")
    margin = 2.0 * module
    return MarkerLayout(
        dictionary=dictionary,
        ids=np.arange(8),
        corners=corners,
        holder_half_extent=(ox + h + module + margin, oy + h + module + margin),
        quiet_zone=module,
    )


def marker_albedo(layout: MarkerLayout, x, y) -> np.ndarray:
    """Albedo of the holder at sample-frame points (x, y) (broadcast): the
    marker print, holder grey elsewhere on the holder, 0 off the holder.
    The sample itself is not modelled here (it lies on top of the holder)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    x, y = np.broadcast_arrays(x, y)
    hx, hy = layout.holder_half_extent
    out = np.where((np.abs(x) <= hx) & (np.abs(y) <= hy), HOLDER_ALBEDO, 0.0)
    for marker_id, c, side in zip(layout.ids, layout.corners, layout.marker_size):
        cells = marker_cells(layout.dictionary, marker_id)
        n = cells.shape[0]
        eu = (c[1, :2] - c[0, :2]) / side  # marker image columns
        ev = (c[3, :2] - c[0, :2]) / side  # marker image rows
        dx, dy = x - c[0, 0], y - c[0, 1]
        u = (dx * eu[0] + dy * eu[1]) / side
        v = (dx * ev[0] + dy * ev[1]) / side
        q = layout.quiet_zone / side
        out = np.where((u >= -q) & (u < 1 + q) & (v >= -q) & (v < 1 + q), MARKER_WHITE, out)
        inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
        cu = np.clip(np.floor(u * n).astype(np.intp), 0, n - 1)
        cv = np.clip(np.floor(v * n).astype(np.intp), 0, n - 1)
        printed = np.where(cells[cv, cu], MARKER_WHITE, MARKER_BLACK)
        out = np.where(inside, printed, out)
    return out
