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

Writing.  :func:`write_cube` takes a whole cube in memory.
:func:`create_cube` streams one: texel-ordered sources write chunk-aligned
tiles (:meth:`CubeWriter.write_tile`); image-ordered sources (processing,
one (view, light) image at a time) write images (:meth:`CubeWriter.write_image`)
into an uncompressed staging file laid out block by block (a block is a
stripe of whole tiles, every direction), which :meth:`CubeWriter.commit`
rechunks one block at a time.  Memory: about 3 × one block (``block_bytes``,
256 MiB by default, at least one tile of every direction): the block, and
zarr's contiguous and compressed copies of its chunks (measured: a 928 MiB
high-water mark, interpreter included, committing an 81 × 81 × 256² cube);
disk: the staging file (the cube's uncompressed size) beside the output
until the commit.  Everything is written into a temporary folder
beside the target, fsynced and renamed into place only when complete.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from ..errors import FormatError
from .atomic import atomic_directory, exclusive_lock
from .chunks import CheckedArray, open_group_array, open_store

__all__ = [
    "CUBE_FORMAT",
    "CUBE_VERSION",
    "MASK_SATURATED",
    "MASK_SHADOWED",
    "MASK_UNSEEN",
    "MASK_INVALID",
    "MASK_UNSAMPLED",
    "MASK_DARK",
    "MASK_UNRESOLVED",
    "MASK_REASONS",
    "mask_reasons",
    "mask_statistics",
    "cube_metadata",
    "BtfCube",
    "CubeWriter",
    "ImageStaging",
    "create_cube",
    "write_cube",
    "open_cube",
]

CUBE_FORMAT = "btfkit-cube"
CUBE_VERSION = 1

MASK_SATURATED = np.uint8(1)  # at least one raw pixel at the white level in every exposure
MASK_SHADOWED = np.uint8(2)  # light below the sample's horizon (cos θ_i ≤ 0)
MASK_UNSEEN = np.uint8(4)  # texel outside the image or seen from below the horizon
MASK_INVALID = np.uint8(8)  # NaN/inf in the input
MASK_UNSAMPLED = np.uint8(16)  # resampled direction outside the measured directions
MASK_DARK = np.uint8(32)  # clipped at the ADC's floor in every exposure (value is an upper bound)
MASK_UNRESOLVED = np.uint8(64)  # a colour channel not resolved inside the texel, beside a step: its value blends the neighbours'
MASK_REASONS = {1: "saturated", 2: "shadowed", 4: "unseen", 8: "invalid", 16: "unsampled", 32: "dark",
                64: "unresolved"}

#: Default memory for one staging block (see the module docstring).
DEFAULT_BLOCK_BYTES = 256 << 20


def mask_reasons(bits: int) -> list[str]:
    """The names of the reasons set in a mask value.

    Parameters
    ----------
    bits : int
        A mask value (0: valid).

    Returns
    -------
    list of str

    Examples
    --------
    >>> mask_reasons(5)
    ['saturated', 'unseen']
    >>> mask_reasons(0)
    []
    """
    return [name for bit, name in MASK_REASONS.items() if int(bits) & bit]


def mask_statistics(cube: "BtfCube", progress=None) -> dict:
    """Mask counts of a cube, read tile by tile (bounded memory).

    A sample with several reasons counts under each of them.

    Parameters
    ----------
    cube : BtfCube
    progress : callable, optional
        ``progress(done, total)`` per tile.

    Returns
    -------
    dict
        ``{"samples": N, "valid": n, "valid_fraction": f, "reasons": {name:
        {"count": n, "fraction": f}}}`` over every (view, light, texel) sample.
    """
    counts = {name: 0 for name in MASK_REASONS.values()}
    valid = 0
    tiles = list(cube.tiles())
    for i, (r0, r1, c0, c1) in enumerate(tiles):
        m = np.asarray(cube.mask[:, :, r0:r1, c0:c1])
        valid += int(np.count_nonzero(m == 0))
        for bit, name in MASK_REASONS.items():
            counts[name] += int(np.count_nonzero(m & bit))
        if progress is not None:
            progress(i + 1, len(tiles))
    V, L, R, C, _ = cube.shape
    n = V * L * R * C
    frac = (lambda k: k / n) if n else (lambda k: 0.0)
    return {"samples": n, "valid": valid, "valid_fraction": frac(valid),
            "reasons": {name: {"count": k, "fraction": frac(k)} for name, k in counts.items()}}


def cube_metadata(n_channels: int, attrs: dict) -> dict:
    """The group attributes of a cube: the format keys plus ``attrs``.

    Parameters
    ----------
    n_channels : int
    attrs : dict
        Must hold ``working_space`` and ``cos_included``.

    Returns
    -------
    dict

    Raises
    ------
    DataError
        When a required attribute is missing or wrong.
    """
    for key in ("working_space", "cos_included"):
        if key not in attrs:
            raise ValueError(f"cube attrs need {key!r}")
    CH = int(n_channels)
    return {
        "format": CUBE_FORMAT,
        "version": CUBE_VERSION,
        "layout": "data[view, light, row, col, channel]",
        "channels": ["R", "G", "B"][:CH] if CH <= 3 else [f"c{i}" for i in range(CH)],
        "units": "sr^-1",
        "mask_bits": {str(k): v for k, v in MASK_REASONS.items()},
        **attrs,
    }


@dataclass
class BtfCube:
    """An opened cube.  ``data`` and ``mask`` are zarr arrays (read lazily)."""

    path: Path
    data: zarr.Array | CheckedArray  # (opened cubes read through CheckedArray)
    mask: zarr.Array | CheckedArray
    view_dirs: np.ndarray
    light_dirs: np.ndarray
    attrs: dict

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        V, L, R, C, CH = self.data.shape
        return V, L, R, C, CH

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


def _tile_edge(tile: int, rows: int, cols: int) -> int:
    return int(min(tile, rows, cols)) or 1


class ImageStaging:
    """Image-ordered values staged on disk for rechunking into tiles.

    Two raw files (values float32, mask uint8) hold the blocks one after the
    other; inside a block, (view, light) images of the block's texels follow
    each other, so writing one image is one contiguous write per block and
    reading a block is one contiguous read.  Blocks are ``t`` texel rows
    high and a whole number of tiles wide, as wide as ``block_bytes``
    allows.  Written with plain file I/O (no memory map) so the resident
    memory is the block being read, not the file.
    """

    def __init__(self, folder, shape, tile: int, *, block_bytes: int = DEFAULT_BLOCK_BYTES):
        V, L, R, C, CH = (int(s) for s in shape)
        self.shape = (V, L, R, C, CH)
        t = self.tile = _tile_edge(tile, R, C)
        per_tile_col = V * L * t * t * (CH * 4 + 1)
        n_tiles = max(1, min(-(-C // t), int(block_bytes) // per_tile_col))
        w = n_tiles * t
        self.blocks = [(r0, min(r0 + t, R), c0, min(c0 + w, C)) for r0 in range(0, R, t) for c0 in range(0, C, w)]
        self._base = []
        texels = 0
        for r0, r1, c0, c1 in self.blocks:
            self._base.append(texels)
            texels += V * L * (r1 - r0) * (c1 - c0)
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._values = open(self.folder / "values.f32", "w+b")
        self._mask = open(self.folder / "mask.u8", "w+b")
        self._values.truncate(texels * CH * 4)
        self._mask.truncate(texels)
        self.written = np.zeros((V, L), dtype=bool)

    @property
    def block_nbytes(self) -> int:
        """Bytes of the largest block (values + mask)."""
        V, L, _, _, CH = self.shape
        return max(V * L * (r1 - r0) * (c1 - c0) * (CH * 4 + 1) for r0, r1, c0, c1 in self.blocks)

    def _offset(self, b: int, v: int, l: int) -> int:
        r0, r1, c0, c1 = self.blocks[b]
        return self._base[b] + (v * self.shape[1] + l) * (r1 - r0) * (c1 - c0)

    def write_image(self, v: int, l: int, values: np.ndarray, mask: np.ndarray) -> None:
        """One (view, light): values (R, C, CH), mask (R, C)."""
        V, L, R, C, CH = self.shape
        values = np.asarray(values, dtype=np.float32)
        mask = np.asarray(mask, dtype=np.uint8)
        if values.shape != (R, C, CH) or mask.shape != (R, C):
            raise ValueError(f"image must be ({R}, {C}, {CH}) with mask ({R}, {C}), got {values.shape}, {mask.shape}")
        if not (0 <= v < V and 0 <= l < L):
            raise IndexError(f"(view {v}, light {l}) outside ({V}, {L})")
        for b, (r0, r1, c0, c1) in enumerate(self.blocks):
            off = self._offset(b, v, l)
            os.pwrite(self._values.fileno(), np.ascontiguousarray(values[r0:r1, c0:c1]).data, off * CH * 4)
            os.pwrite(self._mask.fileno(), np.ascontiguousarray(mask[r0:r1, c0:c1]).data, off)
        self.written[v, l] = True

    def read_block(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Values (V, L, tr, tc, CH) and mask (V, L, tr, tc) of block ``b``."""
        V, L, _, _, CH = self.shape
        r0, r1, c0, c1 = self.blocks[b]
        shape = (V, L, r1 - r0, c1 - c0)
        values = np.empty(shape + (CH,), dtype=np.float32)
        mask = np.empty(shape, dtype=np.uint8)
        for f, a, itemsize in ((self._values, values, CH * 4), (self._mask, mask, 1)):
            view = a.reshape(-1).view(np.uint8).data
            pos, off = 0, self._base[b] * itemsize
            while pos < len(view):  # pread may return less than asked
                n = os.preadv(f.fileno(), [view[pos:]], off + pos)
                if n <= 0:
                    raise OSError(f"{f.name}: short read at byte {off + pos}")
                pos += n
        return values, mask

    def close(self) -> None:
        for f in (self._values, self._mask):
            f.close()

    def remove(self) -> None:
        self.close()
        shutil.rmtree(self.folder, ignore_errors=True)


class CubeWriter:
    """A cube being written; made by :func:`create_cube` (see the module
    docstring).  Use it as a context manager: a clean exit commits, an
    exception removes everything and leaves ``path`` as it was."""

    def __init__(self, path, shape, *, tile: int = 32, attrs: dict | None = None, block_bytes: int = DEFAULT_BLOCK_BYTES):
        V, L, R, C, CH = (int(s) for s in shape)
        if min(V, L, R, C, CH) < 1:
            raise ValueError(f"cube shape {shape} has an empty axis")
        self.path = Path(path)
        self.shape = (V, L, R, C, CH)
        self.tile = t = _tile_edge(tile, R, C)
        self.block_bytes = int(block_bytes)
        self._lock = contextlib.ExitStack()  # one writer per cube path, until the commit or abort
        self._lock.enter_context(exclusive_lock(self.path, "cube"))
        try:
            self._ctx = atomic_directory(self.path)
            self.folder = Path(self._ctx.__enter__())
        except BaseException:
            self._lock.close()
            raise
        self._open = True
        self._staging: ImageStaging | None = None
        try:
            self._store = open_store(self.folder, writing=True)  # records every chunk it stores
            self.group = zarr.open_group(store=self._store, mode="w", zarr_format=3)
            self.data = self.group.create_array("data", shape=self.shape, chunks=(V, L, t, t, CH), dtype="float32", fill_value=0.0)
            self.mask = self.group.create_array("mask", shape=(V, L, R, C), chunks=(V, L, t, t), dtype="uint8", fill_value=0)
            self.view_dirs = self.group.create_array("view_dirs", shape=(V, R, C, 3), chunks=(1, R, C, 3), dtype="float32", fill_value=0.0)
            self.light_dirs = self.group.create_array("light_dirs", shape=(L, R, C, 3), chunks=(1, R, C, 3), dtype="float32", fill_value=0.0)
        except BaseException as e:
            self.abort(e)
            raise
        self._dirs = {"view": np.zeros(V, bool), "light": np.zeros(L, bool)}
        self._attrs_written = False
        if attrs is not None:
            self.set_attrs(attrs)

    # -- texel-ordered writes ----------------------------------------------
    def tiles(self):
        """(r0, r1, c0, c1) of every chunk-aligned tile, row-major."""
        _, _, R, C, _ = self.shape
        t = self.tile
        for r0 in range(0, R, t):
            for c0 in range(0, C, t):
                yield r0, min(r0 + t, R), c0, min(c0 + t, C)

    def write_tile(self, r0: int, c0: int, values: np.ndarray, mask: np.ndarray) -> None:
        """Every direction of a chunk-aligned block of whole tiles: values
        (V, L, tr, tc, CH), mask (V, L, tr, tc); r0, c0 multiples of the tile."""
        _, _, R, C, _ = self.shape
        tr, tc = values.shape[2:4]
        t = self.tile
        if r0 % t or c0 % t or (tr % t and r0 + tr != R) or (tc % t and c0 + tc != C):
            raise ValueError(f"block at ({r0}, {c0}) of {tr}×{tc} texels is not aligned on {t}-texel tiles")
        self.data[:, :, r0:r0 + tr, c0:c0 + tc, :] = np.asarray(values, dtype=np.float32)
        self.mask[:, :, r0:r0 + tr, c0:c0 + tc] = np.asarray(mask, dtype=np.uint8)

    # -- image-ordered writes ----------------------------------------------
    @property
    def staging(self) -> ImageStaging:
        if self._staging is None:
            self._staging = ImageStaging(self.folder / ".staging", self.shape, self.tile, block_bytes=self.block_bytes)
        return self._staging

    def scratch(self, name: str) -> Path:
        """A folder inside the temporary cube folder, removed before the commit."""
        p = self.folder / f".scratch-{name}"
        p.mkdir(parents=True, exist_ok=True)
        return p

    def write_image(self, v: int, l: int, values: np.ndarray, mask: np.ndarray) -> None:
        """One (view, light) image: values (R, C, CH), mask (R, C), in any order."""
        self.staging.write_image(v, l, values, mask)

    def write_views(self, v0: int, values: np.ndarray, mask: np.ndarray) -> None:
        """Whole views v0 … v0+n−1: values (n, L, R, C, CH), mask (n, L, R, C)."""
        for i in range(values.shape[0]):
            for l in range(values.shape[1]):
                self.write_image(v0 + i, l, values[i, l], mask[i, l])

    # -- directions and attributes -----------------------------------------
    def write_view_dirs(self, v: int, dirs: np.ndarray) -> None:
        """ω_r (R, C, 3) of view ``v`` (or (3,): the same for every texel)."""
        self._write_dirs("view", self.view_dirs, v, dirs)

    def write_light_dirs(self, l: int, dirs: np.ndarray) -> None:
        """ω_i (R, C, 3) of light ``l`` (or (3,): the same for every texel)."""
        self._write_dirs("light", self.light_dirs, l, dirs)

    def _write_dirs(self, kind, array, i, dirs):
        _, _, R, C, _ = self.shape
        d = np.asarray(dirs, dtype=np.float32)
        if d.shape == (3,):
            d = np.broadcast_to(d, (R, C, 3))
        if d.shape != (R, C, 3):
            raise ValueError(f"{kind} directions must be ({R}, {C}, 3) or (3,), got {d.shape}")
        array[i] = d
        self._dirs[kind][i] = True

    def write_directions(self, view_dirs: np.ndarray, light_dirs: np.ndarray) -> None:
        """All directions: (V, R, C, 3) and (L, R, C, 3), or (V, 3) and (L, 3)
        for distant cameras and lights (broadcast over the texels)."""
        for i, d in enumerate(np.asarray(view_dirs)):
            self.write_view_dirs(i, d)
        for i, d in enumerate(np.asarray(light_dirs)):
            self.write_light_dirs(i, d)

    def set_attrs(self, attrs: dict) -> None:
        """The cube's attributes (see :func:`cube_metadata`)."""
        self.group.attrs.update(cube_metadata(self.shape[4], attrs))
        self._attrs_written = True

    # -- finishing ---------------------------------------------------------
    def commit(self, progress=None) -> BtfCube:
        """Rechunk the staged images (``progress(done, total)`` per block),
        check that everything was written, and rename into place."""
        if not self._open:
            raise RuntimeError("cube writer is closed")
        try:
            if self._staging is not None:
                s = self._staging
                if not s.written.all():
                    v, l = np.argwhere(~s.written)[0]
                    raise RuntimeError(f"{int((~s.written).sum())} (view, light) images never written, e.g. ({v}, {l})")
                for b, (r0, _r1, c0, _c1) in enumerate(s.blocks):
                    values, mask = s.read_block(b)
                    self.write_tile(r0, c0, values, mask)
                    del values, mask
                    if progress:
                        progress(b + 1, len(s.blocks))
                s.remove()
                self._staging = None
            for kind, done in self._dirs.items():
                if not done.all():
                    raise RuntimeError(f"{kind} directions {np.flatnonzero(~done).tolist()[:5]} never written")
            if not self._attrs_written:
                raise RuntimeError("cube attributes never written")
            # a cube rebuilt at the same path is another cube: what was derived from it can tell
            self.group.attrs["creation_id"] = uuid.uuid4().hex
            for p in self.folder.glob(".scratch-*"):
                shutil.rmtree(p, ignore_errors=True)
            self._store.write_records(self.group)
        except BaseException as e:
            self.abort(e)
            raise
        self._open = False
        try:
            self._ctx.__exit__(None, None, None)
        finally:
            self._lock.close()
        return open_cube(self.path)

    def abort(self, exc: BaseException | None = None) -> None:
        """Remove the temporary folder; ``path`` stays as it was."""
        if not getattr(self, "_open", False):
            return
        self._open = False
        if self._staging is not None:
            self._staging.close()
        exc = exc or RuntimeError("cube writer aborted")
        try:
            self._ctx.__exit__(type(exc), exc, exc.__traceback__)
        finally:
            self._lock.close()

    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        if exc is None:
            if self._open:
                self.commit()
        else:
            self.abort(exc)
        return False


def create_cube(path, shape, *, tile: int = 32, attrs: dict | None = None, block_bytes: int = DEFAULT_BLOCK_BYTES) -> CubeWriter:
    """Start streaming a cube to ``path`` (see :class:`CubeWriter` and the module doc for the memory bound).

    Parameters
    ----------
    path : path
    shape : tuple of int
        (V, L, R, C, CH).
    tile : int
        Texels per side of a chunk.
    attrs : dict, optional
        Cube attributes (:func:`cube_metadata`); may be set later on the writer.
    block_bytes : int
        The staging's block size, the rechunk's memory bound.

    Returns
    -------
    CubeWriter
        A context manager; the cube appears at ``path`` when it commits.
    """
    return CubeWriter(path, shape, tile=tile, attrs=attrs, block_bytes=block_bytes)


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

    Parameters
    ----------
    path : path
    data : ndarray, shape (V, L, R, C, CH)
    mask : ndarray, shape (V, L, R, C)
        Mask bits (:data:`MASK_REASONS`).
    view_dirs, light_dirs : ndarray, shape (V or L, R, C, 3)
        Per-texel unit directions.
    attrs : dict
        Must contain ``working_space`` and ``cos_included``; the format keys
        are added here.
    tile : int
        Texels per side of a chunk.

    Returns
    -------
    BtfCube
        The cube as written, opened.
    """
    data = np.asarray(data, dtype=np.float32)
    V, L, R, C, CH = data.shape
    if mask.shape != (V, L, R, C):
        raise ValueError(f"mask shape {mask.shape} does not match data {data.shape}")
    if view_dirs.shape != (V, R, C, 3) or light_dirs.shape != (L, R, C, 3):
        raise ValueError("direction maps must be (V, rows, cols, 3) and (L, rows, cols, 3)")
    cube_metadata(CH, attrs)  # checks the keys before anything is written
    with create_cube(path, data.shape, tile=tile, attrs=attrs) as w:
        w.write_tile(0, 0, data, mask)
        w.write_directions(view_dirs, light_dirs)
    return open_cube(path)


#: the arrays of a cube with their stored dtypes
CUBE_ARRAYS = {"data": "float32", "mask": "uint8", "view_dirs": "float32", "light_dirs": "float32"}


def _check_attrs(where, attrs: dict, n_channels: int) -> None:
    """The attributes readers use, with their types (before anything reads them)."""
    for key, kind, what in (("cos_included", bool, "true or false"), ("working_space", str, "a colour space name")):
        if key not in attrs:
            raise FormatError(f"{where}: attrs.{key} is missing")
        if not isinstance(attrs[key], kind):
            raise FormatError(f"{where}: attrs.{key} is {attrs[key]!r}, expected {what}")
    pitch = attrs.get("pitch_m")
    if pitch is not None and (isinstance(pitch, bool) or not isinstance(pitch, (int, float))
                              or not np.isfinite(pitch) or pitch < 0):
        raise FormatError(f"{where}: attrs.pitch_m is {pitch!r}, expected a finite length ≥ 0 in metres")
    channels = attrs.get("channels")
    if channels is not None and (not isinstance(channels, list) or len(channels) != n_channels
                                 or not all(isinstance(c, str) for c in channels)):
        raise FormatError(f"{where}: attrs.channels is {channels!r}, expected {n_channels} channel names")


def open_cube(path) -> BtfCube:
    """Open a cube written by :func:`write_cube` or :func:`create_cube`.

    Before anything is used: ``format`` and ``version``; every array's
    presence, dtype and shape; the attributes readers use; every recorded
    chunk present (a listing, see :mod:`btfkit.store.chunks`).  Reads then
    check each chunk's bytes, so a chunk deleted or damaged later is a
    :class:`FormatError` naming it, never the fill value.

    Parameters
    ----------
    path : path
        The cube folder.

    Returns
    -------
    BtfCube

    Raises
    ------
    FormatError
        For anything that is not a readable cube of this version.
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such cube")
    store = open_store(path)
    try:
        g = zarr.open_group(store=store, mode="r")
        attrs = dict(g.attrs)
        names = set(g.array_keys())
    except Exception as e:
        raise FormatError(f"{path}: not a zarr group ({e.__class__.__name__}: {e})") from None
    if attrs.get("format") != CUBE_FORMAT:
        raise FormatError(f"{path}: attrs.format is {attrs.get('format')!r}, expected {CUBE_FORMAT!r}")
    if attrs.get("version") != CUBE_VERSION:
        raise FormatError(f"{path}: cube version {attrs.get('version')!r} is not supported (expected {CUBE_VERSION})")
    arrays = {}
    for name, dtype in CUBE_ARRAYS.items():
        arrays[name] = open_group_array(path, g, store, names, name, dtype)
    data, mask = arrays["data"], arrays["mask"]
    if data.ndim != 5 or min(data.shape) < 1:
        raise FormatError(f"{path}/data: shape {data.shape}, expected (view, light, row, col, channel), none empty")
    V, L, R, C, CH = data.shape
    expect = {"mask": (V, L, R, C), "view_dirs": (V, R, C, 3), "light_dirs": (L, R, C, 3)}
    for name, shape in expect.items():
        if tuple(arrays[name].shape) != shape:
            raise FormatError(f"{path}/{name}: shape {arrays[name].shape} does not match data {data.shape} (expected {shape})")
    t = data.chunks[2]
    if data.chunks[3] != t or tuple(mask.chunks[2:]) != (t, t):
        raise FormatError(f"{path}: data chunks {data.chunks} and mask chunks {mask.chunks} are not the same square texel tiles")
    _check_attrs(path, attrs, CH)
    view_dirs = np.asarray(CheckedArray(arrays["view_dirs"], path / "view_dirs")[...], dtype=np.float32)
    light_dirs = np.asarray(CheckedArray(arrays["light_dirs"], path / "light_dirs")[...], dtype=np.float32)
    return BtfCube(path, CheckedArray(data, path / "data"), CheckedArray(mask, path / "mask"), view_dirs, light_dirs, attrs)
