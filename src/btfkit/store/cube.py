"""The BTF cube store: a zarr 3 group.

Layout (see docs/formats.md)::

    cube.zarr/
      data        float32 [view, light, row, col, channel]   chunks (V, L, t, t, C)
      mask        uint8   [view, light, row, col]            chunks (V, L, t, t)
      view_dirs   float32 [view, row, col, 3]   exact per-texel ω_r (sample frame)
      light_dirs  float32 [light, row, col, 3]  exact per-texel ω_i
      attrs       format, version, shape, working_space, cos_included, units,
                  pitch_m, view/light ids and nominal (θ, φ) in degrees, source

A chunk of ``data`` holds every direction of a t × t tile of texels, so a fit
reads one chunk per tile.  The mask is a bit field (``MASK_*``): 0 = valid.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from ..errors import FormatError
from .atomic import atomic_directory

__all__ = [
    "CUBE_FORMAT",
    "CUBE_VERSION",
    "MASK_SATURATED",
    "MASK_SHADOWED",
    "MASK_UNSEEN",
    "MASK_INVALID",
    "MASK_REASONS",
    "BtfCube",
    "write_cube",
    "open_cube",
]

CUBE_FORMAT = "btfkit-cube"
CUBE_VERSION = 1

MASK_SATURATED = np.uint8(1)  # at least one raw pixel at the white level in every exposure
MASK_SHADOWED = np.uint8(2)  # light below the sample's horizon (cos θ_i ≤ 0)
MASK_UNSEEN = np.uint8(4)  # texel outside the image or seen from below the horizon
MASK_INVALID = np.uint8(8)  # NaN/inf in the input
MASK_REASONS = {1: "saturated", 2: "shadowed", 4: "unseen", 8: "invalid"}


@dataclass
class BtfCube:
    """An opened cube.  ``data`` and ``mask`` are zarr arrays (read lazily)."""

    path: Path
    data: zarr.Array
    mask: zarr.Array
    view_dirs: np.ndarray
    light_dirs: np.ndarray
    attrs: dict

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        return tuple(self.data.shape)

    @property
    def n_views(self) -> int:
        return self.data.shape[0]

    @property
    def n_lights(self) -> int:
        return self.data.shape[1]

    @property
    def rows(self) -> int:
        return self.data.shape[2]

    @property
    def cols(self) -> int:
        return self.data.shape[3]

    @property
    def tile(self) -> int:
        return int(self.data.chunks[2])

    @property
    def cos_included(self) -> bool:
        return bool(self.attrs["cos_included"])

    def tiles(self):
        """(r0, r1, c0, c1) of every chunk-aligned texel tile, row-major."""
        t = self.tile
        for r0 in range(0, self.rows, t):
            for c0 in range(0, self.cols, t):
                yield r0, min(r0 + t, self.rows), c0, min(c0 + t, self.cols)

    def read_tile(self, r0, r1, c0, c1):
        """Values (V, L, tr, tc, C), mask, ω_i (L, tr, tc, 3), ω_r (V, tr, tc, 3)."""
        return (
            np.asarray(self.data[:, :, r0:r1, c0:c1, :]),
            np.asarray(self.mask[:, :, r0:r1, c0:c1]),
            self.light_dirs[:, r0:r1, c0:c1],
            self.view_dirs[:, r0:r1, c0:c1],
        )


def write_cube(
    path,
    data: np.ndarray,
    mask: np.ndarray,
    view_dirs: np.ndarray,
    light_dirs: np.ndarray,
    attrs: dict,
    *,
    tile: int = 32,
) -> BtfCube:
    """Write a whole cube atomically (a temporary folder renamed into place).

    ``attrs`` must contain ``working_space`` and ``cos_included``; the format
    keys are added here.
    """
    data = np.asarray(data, dtype=np.float32)
    V, L, R, C, CH = data.shape
    if mask.shape != (V, L, R, C):
        raise ValueError(f"mask shape {mask.shape} does not match data {data.shape}")
    if view_dirs.shape != (V, R, C, 3) or light_dirs.shape != (L, R, C, 3):
        raise ValueError("direction maps must be (V, rows, cols, 3) and (L, rows, cols, 3)")
    for key in ("working_space", "cos_included"):
        if key not in attrs:
            raise ValueError(f"cube attrs need {key!r}")
    t = int(min(tile, R, C)) or 1
    meta = {
        "format": CUBE_FORMAT,
        "version": CUBE_VERSION,
        "layout": "data[view, light, row, col, channel]",
        "channels": ["R", "G", "B"][:CH] if CH <= 3 else [f"c{i}" for i in range(CH)],
        "units": "sr^-1",
        "mask_bits": {str(k): v for k, v in MASK_REASONS.items()},
        **attrs,
    }
    with atomic_directory(path) as tmp:
        g = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
        g.attrs.update(meta)
        a = g.create_array("data", shape=data.shape, chunks=(V, L, t, t, CH), dtype="float32", fill_value=0.0)
        a[...] = data
        m = g.create_array("mask", shape=mask.shape, chunks=(V, L, t, t), dtype="uint8", fill_value=0)
        m[...] = np.asarray(mask, dtype=np.uint8)
        vd = g.create_array("view_dirs", shape=view_dirs.shape, chunks=view_dirs.shape, dtype="float32")
        vd[...] = view_dirs
        ld = g.create_array("light_dirs", shape=light_dirs.shape, chunks=light_dirs.shape, dtype="float32")
        ld[...] = light_dirs
    return open_cube(path)


def open_cube(path) -> BtfCube:
    """Open a cube written by :func:`write_cube`; validate format and shapes."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such cube")
    try:
        g = zarr.open_group(store=str(path), mode="r")
    except Exception as e:
        raise FormatError(f"{path}: not a zarr group ({e.__class__.__name__}: {e})") from None
    attrs = dict(g.attrs)
    if attrs.get("format") != CUBE_FORMAT:
        raise FormatError(f"{path}: attrs.format is {attrs.get('format')!r}, expected {CUBE_FORMAT!r}")
    if attrs.get("version") != CUBE_VERSION:
        raise FormatError(f"{path}: cube version {attrs.get('version')!r} is not supported (expected {CUBE_VERSION})")
    try:
        data, mask = g["data"], g["mask"]
        view_dirs = np.asarray(g["view_dirs"][...], dtype=np.float32)
        light_dirs = np.asarray(g["light_dirs"][...], dtype=np.float32)
    except KeyError as e:
        raise FormatError(f"{path}: missing array {e}") from None
    except Exception as e:
        raise FormatError(f"{path}: unreadable array ({e})") from None
    V, L, R, C, _ = data.shape
    if tuple(mask.shape) != (V, L, R, C):
        raise FormatError(f"{path}: mask shape {mask.shape} does not match data {data.shape}")
    if view_dirs.shape != (V, R, C, 3) or light_dirs.shape != (L, R, C, 3):
        raise FormatError(f"{path}: direction maps do not match data {data.shape}")
    return BtfCube(path, data, mask, view_dirs, light_dirs, attrs)
