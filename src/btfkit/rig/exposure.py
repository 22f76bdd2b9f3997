"""Exposure brackets for a session plan, and how much of the sample they leave saturated.

Auto exposure takes a preview at the plan's base exposure, then shorter
brackets ``step_stops`` apart while more than ``max_saturated_fraction`` of
the camera's *sample region* (the sample's outline projected through the
camera's pose and intrinsics priors) is saturated, until the camera's
shortest exposure (0.1 ms, the unit of PTP's ExposureTime, unless the
camera's range stops earlier) or the plan's optional ``max_brackets``.  What
stays saturated is said per (camera, light): :class:`PairExposure`.

Saturated means a raw value at or above ``margin`` × the white level, the
same rule the processing uses to mask a sample (``saturation_margin``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import PinholeCamera, look_at

__all__ = ["SHORTEST_EXPOSURE_S", "PairExposure", "estimated_brackets", "sample_region",
           "region_saturated_fraction", "STOP_TARGET", "STOP_SHORTEST", "STOP_CAP", "STOP_FIXED"]

SHORTEST_EXPOSURE_S = 1e-4  # PTP's ExposureTime unit: no PTP camera can be asked for less

STOP_TARGET = "below the target"
STOP_SHORTEST = "shortest exposure reached"
STOP_CAP = "max_brackets reached"
STOP_FIXED = "fixed brackets"


@dataclass(frozen=True)
class PairExposure:
    """How one (camera, light) pair was exposed: brackets taken, the shortest
    exposure used, the saturated fraction of the sample region in that
    shortest frame, and why no shorter one was taken."""

    brackets: int
    shortest_s: float
    saturated_fraction: float
    stop: str

    def as_dict(self) -> dict:
        return {"brackets": self.brackets, "shortest_s": self.shortest_s,
                "saturated_fraction": self.saturated_fraction, "stop": self.stop}


def estimated_brackets(base_s: float, step_stops: float, max_brackets: int | None,
                       shortest_s: float = SHORTEST_EXPOSURE_S) -> int:
    """The most brackets auto exposure can take from ``base_s`` down to
    ``shortest_s`` (for the disk-space estimate)."""
    n = 1 + max(0, math.ceil(math.log2(max(base_s / shortest_s, 1.0)) / step_stops))
    return min(n, max_brackets) if max_brackets else n


def sample_region(camera_cfg, sample_cfg, margin_texels: float = 0.0) -> tuple[np.ndarray, tuple[int, int]]:
    """The sample's outline in ``camera_cfg``'s image: its four corners
    (4×2 pixels, through the pose and intrinsics priors) and the image size
    (width, height) they refer to."""
    intr = camera_cfg.intrinsics
    cx = intr.cx if intr.cx is not None else (intr.width - 1) / 2.0
    cy = intr.cy if intr.cy is not None else (intr.height - 1) / 2.0
    K = np.array([[intr.focal_px, 0.0, cx], [0.0, intr.focal_px, cy], [0.0, 0.0, 1.0]])
    R, t = look_at(camera_cfg.pose.position, camera_cfg.pose.look_at, camera_cfg.pose.up)
    cam = PinholeCamera(K, np.asarray(intr.dist, dtype=float), R, t, intr.width, intr.height)
    hx = (sample_cfg.cols / 2.0 + margin_texels) * sample_cfg.pitch_m
    hy = (sample_cfg.rows / 2.0 + margin_texels) * sample_cfg.pitch_m
    corners = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
    return cam.project(corners), (intr.width, intr.height)


def _region_mask(corners: np.ndarray, size: tuple[int, int], shape: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = shape
    scale = np.array([w / size[0], h / size[1]])  # a raw whose size differs from the priors'
    poly = np.round(corners * scale * 16).astype(np.int32)  # 4 fractional bits
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, poly, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def region_saturated_fraction(data: bytes, region: tuple[np.ndarray, tuple[int, int]] | None, *,
                              margin: float = 0.98, source: str = "frame") -> float:
    """Fraction of the raw pixels inside ``region`` (from :func:`sample_region`;
    None: the whole frame) at or above ``margin`` × the white level."""
    from .frame_check import at_or_above, raw_visible

    visible, white = raw_visible(data, source=source)  # a view of the stored pixels where it can be
    saturated = at_or_above(visible, margin * white)
    if region is None:
        return float(np.count_nonzero(saturated)) / saturated.size
    mask = _region_mask(region[0], region[1], saturated.shape)
    n = int(np.count_nonzero(mask))
    if n == 0:  # the sample is outside this camera's image (priors far off): judge the whole frame
        return float(np.count_nonzero(saturated)) / saturated.size
    return float(np.count_nonzero(saturated & mask)) / n
