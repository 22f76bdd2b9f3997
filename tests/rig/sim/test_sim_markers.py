"""Markers on the holder: layout, printed pattern, holder extent."""

import cv2
import numpy as np
import pytest

from btfkit.errors import ConfigError

from btfkit.geometry import SampleGrid
from btfkit.rig.sim.markers import (
    HOLDER_ALBEDO,
    MARKER_BLACK,
    MARKER_WHITE,
    default_marker_layout,
    marker_albedo,
    marker_cells,
)

GRID = SampleGrid(48, 48, 0.5e-3)


def test_layout_is_a_ring_of_eight_outside_the_sample_inside_the_holder():
    lay = default_marker_layout(GRID)
    assert lay.ids.tolist() == list(range(8)) and lay.corners.shape == (8, 4, 3)
    assert np.all(lay.corners[..., 2] == 0)
    hw, hh = GRID.width / 2, GRID.height / 2
    q = lay.quiet_zone
    for c in lay.corners:
        lo, hi = c[:, :2].min(axis=0) - q, c[:, :2].max(axis=0) + q
        # the quiet zone clears the sample...
        assert lo[0] >= hw or hi[0] <= -hw or lo[1] >= hh or hi[1] <= -hh
        # ...and stays on the holder
        assert np.all(np.abs(lo) < lay.holder_half_extent) and np.all(np.abs(hi) < lay.holder_half_extent)
    # OpenCV order seen from above with image-up = +y: TL→TR along +x, TR→BR along −y
    side = lay.marker_size
    assert np.allclose(side, 0.3 * GRID.width)
    assert np.allclose(lay.corners[:, 1] - lay.corners[:, 0], [[s, 0, 0] for s in side])
    assert np.allclose(lay.corners[:, 2] - lay.corners[:, 1], [[0, -s, 0] for s in side])


def test_marker_quiet_zones_do_not_overlap():
    lay = default_marker_layout(GRID)
    q = lay.quiet_zone
    boxes = [(c[:, :2].min(axis=0) - q, c[:, :2].max(axis=0) + q) for c in lay.corners]
    for i in range(8):
        for j in range(i + 1, 8):
            (lo1, hi1), (lo2, hi2) = boxes[i], boxes[j]
            assert np.any(hi1 <= lo2) or np.any(hi2 <= lo1)


def test_albedo_reproduces_the_printed_cells():
    lay = default_marker_layout(GRID)
    for k, marker_id in enumerate(lay.ids):
        cells = marker_cells(lay.dictionary, marker_id)
        n = cells.shape[0]
        c = lay.corners[k]
        u, v = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n)
        pts = c[0] + u[..., None] * (c[1] - c[0]) + v[..., None] * (c[3] - c[0])
        a = marker_albedo(lay, pts[..., 0], pts[..., 1])
        assert np.array_equal(a, np.where(cells, MARKER_WHITE, MARKER_BLACK))
        # a border of black cells, as ArUco requires
        assert not cells[0].any() and not cells[-1].any() and not cells[:, 0].any()
        # the quiet zone is white halfway through it on every side
        mid = 0.5 * (c[0] + c[2])
        for corner in c:
            d = corner - mid
            out = corner + d / np.linalg.norm(d) * 0.5 * lay.quiet_zone * np.sqrt(2)
            assert marker_albedo(lay, out[0], out[1]) == MARKER_WHITE


def test_holder_grey_inside_zero_outside_and_finite():
    lay = default_marker_layout(GRID)
    hx, hy = lay.holder_half_extent
    assert marker_albedo(lay, 0.0, 0.0) == HOLDER_ALBEDO  # under the sample
    assert marker_albedo(lay, hx - 1e-4, hy - 1e-4) == HOLDER_ALBEDO
    assert marker_albedo(lay, hx + 1e-4, 0.0) == 0.0
    x, y = np.meshgrid(np.linspace(-2 * hx, 2 * hx, 301), np.linspace(-2 * hy, 2 * hy, 301))
    a = marker_albedo(lay, x, y)
    assert a.shape == x.shape and np.all(np.isfinite(a))
    assert set(np.unique(a)) == {0.0, MARKER_BLACK, HOLDER_ALBEDO, MARKER_WHITE}


def test_top_view_print_is_detected_by_aruco():
    """An orthographic picture of the holder (image up = +y) is read by OpenCV
    with every id and the corners where the layout puts them."""
    lay = default_marker_layout(GRID)
    hx, hy = lay.holder_half_extent
    px = 0.1e-3  # 0.1 mm pixels, pixel centres at integers
    w, h = int(2 * hx / px), int(2 * hy / px)
    xs = -hx + (np.arange(w) + 0.5) * px
    ys = hy - (np.arange(h) + 0.5) * px
    img = (marker_albedo(lay, xs[None, :], ys[:, None]) * 255).astype(np.uint8)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and sorted(ids.ravel().tolist()) == list(range(8))
    for c, i in zip(corners, ids.ravel()):
        k = int(np.nonzero(lay.ids == i)[0][0])
        want = np.stack([(lay.corners[k, :, 0] + hx) / px - 0.5, (hy - lay.corners[k, :, 1]) / px - 0.5], axis=-1)
        # corners without refinement are found to about a pixel
        assert np.abs(c.reshape(4, 2) - want).max() < 1.5


def test_bad_dictionary_and_sizes():
    with pytest.raises(ConfigError, match="sample.marker_dictionary: unknown ArUco dictionary 'DICT_NOPE'"):
        default_marker_layout(GRID, dictionary="DICT_NOPE")
    with pytest.raises(ValueError):
        default_marker_layout(GRID, marker_size=0.03)  # wider than the sample: edge and corner markers collide
