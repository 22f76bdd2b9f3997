"""The sample frame and its texel grid.

The sample frame has z along the sample normal, x along the texture's u axis
(columns) and y along v (rows); the origin is the centre of the sample.
Texel (row, col) covers x ∈ [x0 + col·p, x0 + (col+1)·p] and
y ∈ [y0 + row·p, y0 + (row+1)·p] with pitch p and x0 = −cols·p/2,
y0 = −rows·p/2; its centre is at half a texel from those edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SampleGrid"]


@dataclass(frozen=True)
class SampleGrid:
    """A rows × cols texel grid of pitch ``pitch`` (metres) centred on the origin."""

    rows: int
    cols: int
    pitch: float

    @property
    def width(self) -> float:
        return self.cols * self.pitch

    @property
    def height(self) -> float:
        return self.rows * self.pitch

    def texel_to_xy(self, row, col) -> tuple[np.ndarray, np.ndarray]:
        """Sample-frame (x, y) of fractional texel coordinates.

        Integer (row, col) is the texel's *centre*; (−0.5, −0.5) its corner.
        """
        x = (np.asarray(col, dtype=np.float64) + 0.5 - self.cols / 2.0) * self.pitch
        y = (np.asarray(row, dtype=np.float64) + 0.5 - self.rows / 2.0) * self.pitch
        return x, y

    def xy_to_texel(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, col) of sample-frame points; inverse of :meth:`texel_to_xy`."""
        col = np.asarray(x, dtype=np.float64) / self.pitch + self.cols / 2.0 - 0.5
        row = np.asarray(y, dtype=np.float64) / self.pitch + self.rows / 2.0 - 0.5
        return row, col

    def centres(self) -> np.ndarray:
        """Texel centres as points (rows, cols, 3) on z = 0."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        x, y = self.texel_to_xy(r, c)
        return np.stack([x, y, np.zeros_like(x)], axis=-1)

    def directions_to(self, point) -> tuple[np.ndarray, np.ndarray]:
        """Unit vectors (rows, cols, 3) from each texel centre towards
        ``point`` (3,), and the distances (rows, cols)."""
        d = np.asarray(point, dtype=np.float64).reshape(3) - self.centres()
        dist = np.linalg.norm(d, axis=-1)
        return d / dist[..., None], dist
