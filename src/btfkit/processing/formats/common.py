"""Writing an imported cube in bounded memory.

:func:`btfkit.store.cube.write_cube` takes the whole cube as one array; an
imported Bonn dataset is too big for that (81×81 directions × 256² texels ×
RGB is 5 GB of float32, UBO2014's 151×151 × 400² is 44 GB).  Here the cube is
written chunk by chunk, with the layout of ``store/cube.py`` (one chunk =
every direction of a t × t texel tile), into a temporary folder beside the
target that is renamed into place only when complete.

Sources that deliver texels (the `.btf` formats) write tiles directly
(:meth:`CubeWriter.write_tile`).  Sources that deliver images (UBO2003, one
image per (view, light)) write whole views into a staging array chunked one
view × a texel tile at a time and are then rechunked tile by tile
(:class:`ViewStaging`): memory is one block of views plus one cube chunk.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

import numpy as np
import zarr

from ...geometry import vector_to_spherical
from ...store.atomic import atomic_directory
from ...store.cube import CUBE_FORMAT, CUBE_VERSION, MASK_REASONS

__all__ = ["CubeWriter", "cube_writer", "ViewStaging", "nominal_theta_phi_deg", "DEFAULT_PITCH_M"]

#: Texel pitch recorded when a source does not state one (0.1 mm).
DEFAULT_PITCH_M = 1.0e-4


def nominal_theta_phi_deg(vectors) -> list[list[float]]:
    """[[θ, φ], …] in degrees (φ in [0, 360)) of unit vectors (n, 3)."""
    th, ph = vector_to_spherical(np.asarray(vectors, dtype=np.float64))
    return np.rad2deg(np.stack([th, ph], -1)).round(6).tolist()


class CubeWriter:
    """The arrays of a cube being written; see :func:`cube_writer`."""

    def __init__(self, folder: Path, shape, tile: int):
        V, L, R, C, CH = (int(s) for s in shape)
        self.shape = (V, L, R, C, CH)
        self.tile = int(min(tile, R, C)) or 1
        t = self.tile
        self.group = zarr.open_group(store=str(folder), mode="w", zarr_format=3)
        self.data = self.group.create_array(
            "data", shape=self.shape, chunks=(V, L, t, t, CH), dtype="float32", fill_value=0.0
        )
        self.mask = self.group.create_array("mask", shape=(V, L, R, C), chunks=(V, L, t, t), dtype="uint8", fill_value=0)
        self._dirs_written = False
        self._attrs_written = False

    def tiles(self):
        """(r0, r1, c0, c1) of every chunk-aligned tile, row-major."""
        _, _, R, C, _ = self.shape
        t = self.tile
        for r0 in range(0, R, t):
            for c0 in range(0, C, t):
                yield r0, min(r0 + t, R), c0, min(c0 + t, C)

    def write_tile(self, r0: int, c0: int, values: np.ndarray, mask: np.ndarray) -> None:
        """Write one chunk-aligned tile: values (V, L, tr, tc, CH), mask (V, L, tr, tc)."""
        tr, tc = values.shape[2:4]
        self.data[:, :, r0:r0 + tr, c0:c0 + tc, :] = np.asarray(values, dtype=np.float32)
        self.mask[:, :, r0:r0 + tr, c0:c0 + tc] = np.asarray(mask, dtype=np.uint8)

    def write_directions(self, view_vectors: np.ndarray, light_vectors: np.ndarray) -> None:
        """Directions the same for every texel (distant camera and light):
        (V, 3) and (L, 3) unit vectors, broadcast over the texel grid."""
        V, L, R, C, _ = self.shape
        for name, vec, n in (("view_dirs", view_vectors, V), ("light_dirs", light_vectors, L)):
            vec = np.asarray(vec, dtype=np.float32).reshape(n, 3)
            a = self.group.create_array(name, shape=(n, R, C, 3), chunks=(n, R, C, 3), dtype="float32")
            a[...] = np.broadcast_to(vec[:, None, None, :], (n, R, C, 3))
        self._dirs_written = True

    def write_attrs(self, attrs: dict) -> None:
        """The cube's group attributes (``attrs`` must hold ``working_space``
        and ``cos_included``; the format keys are added as ``write_cube`` does)."""
        for key in ("working_space", "cos_included"):
            if key not in attrs:
                raise ValueError(f"cube attrs need {key!r}")
        CH = self.shape[4]
        meta = {
            "format": CUBE_FORMAT,
            "version": CUBE_VERSION,
            "layout": "data[view, light, row, col, channel]",
            "channels": ["R", "G", "B"][:CH] if CH <= 3 else [f"c{i}" for i in range(CH)],
            "units": "sr^-1",
            "mask_bits": {str(k): v for k, v in MASK_REASONS.items()},
            **attrs,
        }
        self.group.attrs.update(meta)
        self._attrs_written = True

    def check_complete(self) -> None:
        if not (self._dirs_written and self._attrs_written):
            raise RuntimeError("cube writer closed before directions and attributes were written")


@contextlib.contextmanager
def cube_writer(path, shape, *, tile: int = 32):
    """Yield a :class:`CubeWriter` for a cube of ``shape`` (V, L, R, C, CH)
    at ``path``.  On success the temporary folder replaces ``path``; on any
    error it is removed and ``path`` is left as it was."""
    with atomic_directory(path) as tmp:
        w = CubeWriter(Path(tmp), shape, tile)
        yield w
        w.check_complete()


class ViewStaging:
    """A staging array for image-ordered sources, beside the output.

    Chunks hold one view × every light × one texel tile, so writing a block
    of whole views fills its chunks completely (no read-modify-write), and
    reading one tile of every direction reads V chunks.
    """

    def __init__(self, beside, shape, tile: int):
        beside = Path(beside)
        beside.parent.mkdir(parents=True, exist_ok=True)
        self.folder = Path(tempfile.mkdtemp(prefix=f".{beside.name}.staging.", dir=beside.parent))
        V, L, R, C, CH = (int(s) for s in shape)
        t = int(min(tile, R, C)) or 1
        g = zarr.open_group(store=str(self.folder), mode="w", zarr_format=3)
        # no compression (read once, then removed); flat chunk names (no
        # folder per index, so removing it is quick)
        flat = {"name": "default", "separator": "."}
        self.data = g.create_array("data", shape=(V, L, R, C, CH), chunks=(1, L, t, t, CH), dtype="float32",
                                   fill_value=0.0, compressors=None, chunk_key_encoding=flat)
        self.mask = g.create_array("mask", shape=(V, L, R, C), chunks=(1, L, t, t), dtype="uint8", fill_value=0,
                                   compressors=None, chunk_key_encoding=flat)

    def write_views(self, v0: int, values: np.ndarray, mask: np.ndarray) -> None:
        """Whole views v0 … v0+n−1: values (n, L, R, C, CH), mask (n, L, R, C)."""
        n = values.shape[0]
        self.data[v0:v0 + n] = values
        self.mask[v0:v0 + n] = mask

    def copy_to(self, writer: CubeWriter, progress=None) -> None:
        """Rechunk into ``writer`` one cube tile at a time."""
        tiles = list(writer.tiles())
        for i, (r0, r1, c0, c1) in enumerate(tiles):
            writer.write_tile(r0, c0, self.data[:, :, r0:r1, c0:c1, :], self.mask[:, :, r0:r1, c0:c1])
            if progress:
                progress(i + 1, len(tiles))

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.remove()
