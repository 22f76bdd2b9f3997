"""Rectification: resample a camera image onto the sample's texel grid.

A texel's value in each colour channel is the mean of that channel's
photosites whose pixel lies wholly inside the texel's image (the texel
square on z = 0 seen through the calibrated camera: pinhole + OpenCV
distortion).  A pixel lies wholly inside a texel when its four corners,
traced to the plane z = 0, land in that texel (a texel is convex, and over
one pixel the mapping is affine to well below a pixel).  Every channel so
measures the same surface, the texel and nothing beside it: a texel next to
a much brighter one (a glossy band in its highlight beside a matte one)
keeps its own colour.  Interpolating between pixels instead (bilinear, at
each channel's CFA site) reaches up to two pixels past the texel centre,
and by a different amount in each channel, because R, G and B are sampled
on different lattices: at a step in radiance just beside the texel, R can
read the dark side while G and B already pick up the bright one (a cyan or
magenta fringe tens of times brighter than the texel).

A texel, flagged pixels: a texel inherits the flags (saturated, dark,
invalid) of every pixel whose photosites enter its mean.

Small texels.  A channel's photosites lie on a 2-pixel lattice (green's on
a checkerboard), so a texel narrower than about 3 pixels in the image may
hold no photosite of some channel wholly.  Where the texel's surroundings
are smooth, that channel is sampled at the texel centre by bilinear
interpolation of the 2×2-binned image at the channel's own CFA site
(below), right to first order, and the texel inherits the flags of its
bilinear neighbours; beside a step the cube builder takes the channel's
ratio to green from neighbours on the step's near side, or masks the
texel (:mod:`.build`).  ``texel_site_means`` reports how many photosites
each value rests on.

Images decoded at half size (2×2 CFA binning) have pixel (i, j) centred at
full-resolution coordinates (2j + 0.5, 2i + 0.5), so a full-resolution
position x maps to (x − 0.5)/2 in the binned image.  Each colour channel of
a binned pixel, though, was measured at its own CFA site(s): for RGGB, R at
(2j, 2i), B at (2j + 1, 2i + 1), G at the mean of its two sites.  Sampling
every channel at the block centre would shift R and B by half a
full-resolution pixel in opposite directions, so each channel is sampled at
its own site offset (``cfa_channel_offsets``).

Directions are exact per texel (near cameras and lights): ω_r from the texel
centre to the camera centre, ω_i to the light, and the irradiance a light
of intensity I would give at normal incidence, I/d².
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import PinholeCamera, SampleGrid

__all__ = ["texel_directions", "project_texels", "sample_at", "flag_at", "cfa_channel_offsets", "sample_channels_at",
           "pixel_texels", "texel_site_means"]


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


def pixel_texels(camera: PinholeCamera, grid: SampleGrid) -> np.ndarray:
    """(H, W) int64: the flat texel index (row·cols + col) of every
    full-resolution pixel that lies wholly inside one texel (its four
    corners traced to z = 0 land in that texel), −1 for every other pixel
    (across a texel boundary, off the sample, or a ray that misses the
    plane)."""
    w, h = int(camera.width), int(camera.height)
    out = np.full((h, w), -1, dtype=np.int64)
    if camera.centre[2] <= 0:
        return out
    # only the pixels around the sample's image are traced: its outline (every texel corner on the edge)
    # projected, 2 pixels of margin
    edge = np.concatenate([np.stack([np.full(grid.cols + 1, r), np.arange(grid.cols + 1) - 0.5], -1)
                           for r in (-0.5, grid.rows - 0.5)]
                          + [np.stack([np.arange(grid.rows + 1) - 0.5, np.full(grid.rows + 1, c)], -1)
                             for c in (-0.5, grid.cols - 0.5)])
    ex, ey = grid.texel_to_xy(edge[:, 0], edge[:, 1])
    outline = camera.project(np.stack([ex, ey, np.zeros_like(ex)], -1))
    if not np.all(np.isfinite(outline)):
        return out
    x0, y0 = (max(0, int(np.floor(v.min())) - 2) for v in (outline[:, 0], outline[:, 1]))
    x1, y1 = min(w, int(np.ceil(outline[:, 0].max())) + 3), min(h, int(np.ceil(outline[:, 1].max())) + 3)
    if x1 <= x0 or y1 <= y0:
        return out
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    corners = np.stack([xs - 0.5, ys - 0.5], axis=-1).reshape(-1, 2).astype(np.float64)
    pts, ok = camera.intersect_plane_z0(corners)
    row, col = grid.xy_to_texel(pts[:, 0], pts[:, 1])
    with np.errstate(invalid="ignore"):
        r = np.floor(row + 0.5)
        c = np.floor(col + 0.5)
    ok &= (r >= 0) & (r < grid.rows) & (c >= 0) & (c < grid.cols)
    index = np.where(ok, np.where(ok, r, 0) * grid.cols + np.where(ok, c, 0), -1).astype(np.int64)
    index = index.reshape(y1 - y0 + 1, x1 - x0 + 1)
    tl, tr, bl, br = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    out[y0:y1, x0:x1] = np.where((tl == tr) & (tl == bl) & (tl == br), tl, -1)
    return out


def texel_site_means(planes: np.ndarray, pattern, texel_of_pixel: np.ndarray, shape, flags=()):
    """Per texel and channel, the mean of the photosites wholly inside it
    (module docstring).

    planes (h, w, 4): the photosites of each 2×2 block, block order (0, 0),
    (0, 1), (1, 0), (1, 1); pattern 2×2 channel indices (0 R, 1 G, 2 B);
    texel_of_pixel (2h, 2w) from :func:`pixel_texels` (extra rows or columns
    are ignored); shape (rows, cols) of the grid; flags: (h, w) bool images
    of blocks.  Returns values (rows, cols, 3) float64 (NaN where a channel
    has no photosite; a non-finite photosite makes its texel's value
    non-finite), counts (rows, cols, 3) int64 photosites per value, and per
    flag image a (rows, cols) bool: some photosite entering the texel's
    value belongs to a flagged block."""
    planes = np.asarray(planes)
    pattern = np.asarray(pattern)
    h, w = planes.shape[:2]
    n = int(shape[0]) * int(shape[1])
    sums = np.zeros((3, n))
    counts = np.zeros((3, n), dtype=np.int64)
    hits = [np.zeros(n, dtype=np.int64) for _ in flags]
    for a in range(2):
        for b in range(2):
            ch = int(pattern[a, b])
            t = np.asarray(texel_of_pixel)[a : 2 * h : 2, b : 2 * w : 2]
            inside = t >= 0
            ti = t[inside]
            sums[ch] += np.bincount(ti, weights=planes[..., 2 * a + b][inside].astype(np.float64), minlength=n)
            counts[ch] += np.bincount(ti, minlength=n)
            for hit, f in zip(hits, flags):
                hit += np.bincount(ti, weights=np.asarray(f, dtype=np.float64)[inside], minlength=n).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        values = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    grid_shape = (int(shape[0]), int(shape[1]))
    return (np.moveaxis(values, 0, -1).reshape(*grid_shape, 3), np.moveaxis(counts, 0, -1).reshape(*grid_shape, 3),
            [hit.reshape(grid_shape) > 0 for hit in hits])
