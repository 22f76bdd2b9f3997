"""Rectification: resample a camera image onto the sample's texel grid.

Each texel centre X (sample frame, z = 0) is projected through the
calibrated camera (pinhole + OpenCV distortion); the image is sampled there
by bilinear interpolation (``cv2.remap``, INTER_LINEAR).  Texels whose four
bilinear neighbours include a flagged pixel inherit the flag.

Images decoded at half size (2×2 CFA binning) have pixel (i, j) centred at
full-resolution coordinates (2j + 0.5, 2i + 0.5), so a full-resolution
position x maps to (x − 0.5)/2 in the binned image.  Each colour channel of
a binned pixel, though, was measured at its own CFA site(s): for RGGB, R at
(2j, 2i), B at (2j + 1, 2i + 1), G at the mean of its two sites.  Sampling
every channel at the block centre would shift R and B by half a
full-resolution pixel in opposite directions (colour fringes at edges), so
each channel is sampled at its own site offset (``cfa_channel_offsets``).

Directions are exact per texel (near cameras and lights): ω_r from the texel
centre to the camera centre, ω_i to the light, and the irradiance a light
of intensity I would give at normal incidence, I/d².
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import PinholeCamera, SampleGrid

__all__ = ["texel_directions", "project_texels", "sample_at", "flag_at", "cfa_channel_offsets", "sample_channels_at"]


def texel_directions(grid: SampleGrid, point) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (rows, cols, 3) from each texel centre towards ``point``,
    and the distances (rows, cols)."""
    return grid.directions_to(point)


def project_texels(camera: PinholeCamera, grid: SampleGrid) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution pixel position (rows, cols, 2) of every texel centre,
    and whether it is seen: in front of the camera, camera above the sample
    plane, and inside the image."""
    X = grid.centres()
    xc = camera.to_camera(X)
    px = camera.project(X)
    w, h = camera.width, camera.height
    above = camera.centre[2] > 0
    seen = (xc[..., 2] > 0) & above
    seen &= (px[..., 0] >= -0.5) & (px[..., 0] <= w - 0.5) & (px[..., 1] >= -0.5) & (px[..., 1] <= h - 0.5)
    return px, seen


def cfa_channel_offsets(pattern) -> np.ndarray:
    """(x, y) offset (3, 2) of each channel's CFA site(s) within a 2×2 block,
    in full-resolution pixels; ``pattern`` is 2×2 channel indices (0 R, 1 G, 2 B)."""
    pattern = np.asarray(pattern)
    out = np.zeros((3, 2))
    for ch in range(3):
        ys, xs = np.nonzero(pattern == ch)
        if xs.size == 0:
            raise ValueError(f"CFA pattern {pattern.tolist()} has no channel {ch}")
        out[ch] = xs.mean(), ys.mean()
    return out


def sample_channels_at(image: np.ndarray, px_full: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Bilinear samples (..., C) of a 2×2-binned image at full-resolution
    positions, each channel at its own CFA site offset."""
    out = []
    for ch in range(image.shape[-1]):
        px = (np.asarray(px_full, dtype=np.float64) - offsets[ch]) / 2.0
        out.append(sample_at(image[..., ch], px))
    return np.stack(out, axis=-1)


REMAP_MAX = 32000  # points per cv2.remap call (its maps must be shorter than 32767)


def sample_at(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` (h, w[, C]) at pixel positions (..., 2);
    NaN outside the image."""
    shape = px.shape[:-1]
    m = np.ascontiguousarray(px.reshape(-1, 1, 2).astype(np.float32))
    img = np.ascontiguousarray(image, dtype=np.float32)
    # cv2.remap takes maps shorter than SHRT_MAX (32767) pixels: sample in pieces
    pieces = [cv2.remap(img, m[i : i + REMAP_MAX, :, 0], m[i : i + REMAP_MAX, :, 1], interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
              for i in range(0, max(len(m), 1), REMAP_MAX)]
    out = np.concatenate(pieces, axis=0) if len(pieces) > 1 else pieces[0]
    return out.reshape(*shape, *img.shape[2:])


def flag_at(flags: np.ndarray, px: np.ndarray) -> np.ndarray:
    """True where any bilinear neighbour of ``px`` in the bool image ``flags``
    is set (or lies outside the image)."""
    shape = px.shape[:-1]
    x = px.reshape(-1, 2)
    x0 = np.floor(x).astype(np.int64)
    h, w = flags.shape
    out = np.zeros(x.shape[0], dtype=bool)
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0[:, 0] + dx, x0[:, 1] + dy
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            # a neighbour with zero bilinear weight does not count
            wx = np.abs(1 - dx - (x[:, 0] - x0[:, 0]))
            wy = np.abs(1 - dy - (x[:, 1] - x0[:, 1]))
            matters = (wx * wy) > 0
            f = np.ones_like(out)
            f[inside] = flags[yi[inside], xi[inside]]
            out |= f & matters
    return out.reshape(shape)
