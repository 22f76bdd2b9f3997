"""Chunk records: every chunk of a btfkit zarr group, checked when read.

zarr reads a chunk that is not in the store as the array's fill value
(zarr 3.1 has no option to refuse: an absent chunk is how the format
stores an empty one), and a chunk whose bytes changed either fails deep in
the codec pipeline (a Zstd error) or decodes silently to other values.  So
btfkit's writers record what they stored, and its readers check it:

- Writing goes through a :class:`ChunkStore` that notes the size and checksum
  (CRC-32C) of every chunk as it is stored (the compressed bytes the store receives,
  so nothing is read back).  At the commit each array gets the record in its
  attributes: ``chunks_crc32c = {"c/0/0/1/2/0": [bytes, crc32c], …}``; a chunk
  zarr left out because it held only the fill value is simply not listed.
- Opening compares each array's record with the store's listing of its
  chunk files (:func:`check_chunk_files`: a directory walk, no chunk read),
  so a deleted chunk stops a reader before any work.
- Each read checks the chunk's bytes against the record before zarr decodes
  them (the CRC of bytes read anyway), and a recorded chunk that went
  missing since is an error, not the fill value.
- :class:`CheckedArray` turns whatever else a read raises (a decoder's
  error on an array without a record) into a one-line
  :class:`~btfkit.errors.FormatError` naming the array and the chunk.

Arrays without a record (written before records existed) are read as zarr
reads them: an absent chunk there cannot be told from an empty one.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import google_crc32c  # a dependency of zarr: its crc32c codec
import numpy as np
from zarr.storage import LocalStore, WrapperStore

from ..errors import BtfkitError, FormatError

__all__ = ["RECORD_ATTR", "ChunkStore", "CheckedArray", "open_store", "check_chunk_files", "record_of",
           "open_group_array"]

#: the array attribute that holds the chunk record
RECORD_ATTR = "chunks_crc32c"

# zarr 3's default chunk key encoding: "<array>/c/<i>/<j>/…" ("<array>/c" for 0-d)
_CHUNK_KEY = re.compile(r"^(?P<array>[^/]+)/(?P<chunk>c(?:/\d+)*)$")


def _split(key: str) -> tuple[str, str] | None:
    m = _CHUNK_KEY.match(key)
    return (m["array"], m["chunk"]) if m else None


def _crc(buf) -> tuple[int, int]:
    """(bytes, CRC-32C) of a chunk as stored (hardware CRC-32C: a few GB/s)."""
    b = np.ascontiguousarray(buf.as_numpy_array()).reshape(-1).view(np.uint8)
    return int(b.size), int(google_crc32c.value(b.data))


class ChunkStore(WrapperStore):
    """A local zarr store that records chunks as they are written
    (``writing=True``) or checks them against ``records`` when read.

    ``records``: array name → {chunk key: [bytes, crc32c]}, or None for an
    array read unchecked.  ``root`` names the group in error messages.
    """

    def __init__(self, store, *, root, records: dict | None = None, writing: bool = False) -> None:
        super().__init__(store)
        self.root = str(root)
        self.records: dict[str, dict | None] = {} if records is None else records
        self.writing = bool(writing)

    def _with_store(self, store):
        return type(self)(store, root=self.root, records=self.records, writing=self.writing)

    def __repr__(self) -> str:
        return f"ChunkStore({self.root!r}, writing={self.writing})"

    # -- reads ---------------------------------------------------------------
    def _check(self, key: str, buf, whole: bool):
        parsed = None if self.writing else _split(key)
        if parsed is None:
            return buf
        array, chunk = parsed
        record = self.records.get(array)
        if record is None:
            return buf
        entry = record.get(chunk)
        where = f"{self.root}/{key}"
        if entry is None:
            if buf is not None:
                raise FormatError(f"{where}: a chunk the {array!r} array's record does not list (changed after it was written)")
            return buf
        if buf is None:
            raise FormatError(f"{where}: chunk missing (the {array!r} array recorded it when written: a lost file, not an empty chunk)")
        if whole:
            n, crc = _crc(buf)
            if (n, crc) != (entry[0], entry[1]):
                raise FormatError(f"{where}: chunk corrupt ({n} bytes, CRC-32C {crc:08x}; "
                                  f"written as {entry[0]} bytes, CRC-32C {entry[1]:08x})")
        return buf

    async def get(self, key, prototype, byte_range=None):
        buf = await self._store.get(key, prototype, byte_range)
        return self._check(key, buf, byte_range is None)

    async def get_partial_values(self, prototype, key_ranges):
        key_ranges = list(key_ranges)
        bufs = await self._store.get_partial_values(prototype, key_ranges)
        return [self._check(k, b, r is None) for (k, r), b in zip(key_ranges, bufs)]

    async def _get_many(self, requests):
        for key, prototype, byte_range in requests:
            yield key, await self.get(key, prototype, byte_range)

    # -- writes --------------------------------------------------------------
    def _note(self, key: str, value) -> None:
        parsed = _split(key) if self.writing else None
        if parsed is not None:
            record = self.records.setdefault(parsed[0], {})
            assert record is not None, "an array being written keeps its record"
            record[parsed[1]] = list(_crc(value))

    async def set(self, key, value) -> None:
        await self._store.set(key, value)
        self._note(key, value)

    async def set_if_not_exists(self, key, value) -> None:
        if not await self._store.exists(key):
            await self.set(key, value)

    async def _set_many(self, values) -> None:
        for key, value in values:
            await self.set(key, value)

    async def delete(self, key) -> None:
        await self._store.delete(key)
        parsed = _split(key) if self.writing else None
        if parsed is not None:
            (self.records.get(parsed[0]) or {}).pop(parsed[1], None)

    def write_records(self, group) -> None:
        """Store each array's record in its attributes (at the commit)."""
        for name in sorted(group.array_keys()):
            group[name].attrs[RECORD_ATTR] = dict(sorted((self.records.get(name) or {}).items()))


def open_store(path, *, writing: bool = False) -> ChunkStore:
    """A :class:`ChunkStore` over the local folder ``path``.

    Parameters
    ----------
    path : path
    writing : bool
        A new store that records every chunk it writes; else one to read
        (records are added by :func:`record_of`).

    Returns
    -------
    ChunkStore
    """
    return ChunkStore(LocalStore(str(path), read_only=not writing), root=path, writing=writing)


def record_of(store: ChunkStore, name: str, array) -> dict | None:
    """The chunk record of array ``name``, validated and registered with ``store`` so that reads check it.

    Parameters
    ----------
    store : ChunkStore
    name : str
        The array's name in its group.
    array : zarr.Array
        The opened array (its attributes hold the record).

    Returns
    -------
    dict or None
        Chunk key → [bytes, crc32c]; None when the array has no record.
    """
    record = array.attrs.get(RECORD_ATTR)
    if record is None:
        store.records[name] = None
        return None
    where = f"{store.root}/{name}: attrs.{RECORD_ATTR}"
    if not isinstance(record, dict):
        raise FormatError(f"{where} is a {type(record).__name__}, expected a mapping of chunk keys")
    for key, entry in record.items():
        if (not _CHUNK_KEY.match(f"{name}/{key}") or not isinstance(entry, list) or len(entry) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in entry)):
            raise FormatError(f"{where}[{key!r}] is {entry!r}, expected [bytes, crc32c] of a chunk key 'c/…'")
    store.records[name] = record
    return record


def check_chunk_files(root, name: str, record: dict | None) -> None:
    """Compare array ``name``'s record with the chunk files in the folder ``root`` (nothing is read).

    Parameters
    ----------
    root : path
        The group's folder.
    name : str
    record : dict or None
        From :func:`record_of`; None checks nothing.

    Raises
    ------
    FormatError
        For a recorded chunk that is absent, or a file the record does not list.
    """
    if record is None:
        return
    base = Path(root) / name
    found = set()
    top = base / "c"
    if top.is_file():
        found.add("c")
    for folder, _dirs, files in os.walk(top):
        rel = Path(folder).relative_to(base).as_posix()
        found.update(f"{rel}/{f}" for f in files)
    missing = sorted(set(record) - found, key=_natural)
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise FormatError(f"{base}/{missing[0]}: chunk missing{more} (recorded when the array was written: "
                          f"a lost file, not an empty chunk)")
    extra = sorted(found - set(record), key=_natural)
    if extra:
        raise FormatError(f"{base}/{extra[0]}: a chunk file the array's record does not list (changed after it was written)")


def _natural(key: str):
    return [int(p) if p.isdigit() else -1 for p in key.split("/")]


def chunk_span(selection, shape, chunks) -> str:
    """The chunk key(s) a basic selection touches, e.g. ``c/0/0/1/2/0`` or
    ``c/0/0/0-3/1/0``; a fancy selection gives ``selection …``."""
    sel = selection if isinstance(selection, tuple) else (selection,)
    if any(s is Ellipsis for s in sel):
        i = next(k for k, s in enumerate(sel) if s is Ellipsis)
        sel = sel[:i] + (slice(None),) * (len(shape) - len(sel) + 1) + sel[i + 1:]
    sel = sel + (slice(None),) * (len(shape) - len(sel))
    parts = []
    for s, n, c in zip(sel, shape, chunks):
        if isinstance(s, (int, np.integer)):
            k = (int(s) % n if n else 0) // c
            parts.append(str(k))
        elif isinstance(s, slice) and s.step in (None, 1):
            lo, hi, _ = s.indices(n)
            a, b = lo // c, max(lo, hi - 1) // c
            parts.append(str(a) if a == b else f"{a}-{b}")
        else:
            return f"selection {selection!r}"
    return "/".join(["c", *parts])


class CheckedArray:
    """A read-only zarr array whose reads raise a one-line
    :class:`FormatError` naming the array and chunk(s) instead of whatever
    the store or a decoder raised; everything else is the zarr array's."""

    def __init__(self, array, where) -> None:
        self._array = array
        self._where = str(where)

    def __getattr__(self, name: str) -> Any:
        if name in ("_array", "_where") or name.startswith("__"):  # unpickling: not set yet
            raise AttributeError(name)
        return getattr(self._array, name)

    def __repr__(self) -> str:
        return f"CheckedArray({self._where!r}, shape={self._array.shape}, dtype={self._array.dtype})"

    def __len__(self) -> int:
        return len(self._array)

    def __array__(self, dtype=None, copy=None):
        a = self[...]
        return a if dtype is None else a.astype(dtype, copy=False)

    def _read(self, method: str, selection, **kw):
        try:
            return getattr(self._array, method)(selection, **kw)
        except BtfkitError:
            raise
        except Exception as e:  # a decoder's or the store's own error: say where
            span = chunk_span(selection, self._array.shape, self._array.chunks) if method != "get_block_selection" \
                else f"block {selection!r}"
            msg = str(e).splitlines()[0] if str(e) else ""
            raise FormatError(f"{self._where}/{span}: unreadable ({type(e).__name__}: {msg})") from None

    def __getitem__(self, selection):
        return self._read("__getitem__", selection)

    def get_basic_selection(self, selection=Ellipsis, **kw):
        return self._read("get_basic_selection", selection, **kw)

    def get_orthogonal_selection(self, selection, **kw):
        return self._read("get_orthogonal_selection", selection, **kw)

    def get_block_selection(self, selection, **kw):
        return self._read("get_block_selection", selection, **kw)


def open_group_array(root, group, store: ChunkStore, names: set, name: str, dtype: str, ndim: int | None = None):
    """Array ``name`` of an opened zarr group, checked before use.

    Present, its metadata readable, of ``dtype`` (and ``ndim`` axes), and its
    chunk files as its record says (:func:`check_chunk_files`).

    Parameters
    ----------
    root : path
        The group's folder (in messages and for the chunk files).
    group : zarr.Group
    store : ChunkStore
        The group's store.
    names : set of str
        The group's array names.
    name : str
    dtype : str
        The expected dtype, e.g. "float32".
    ndim : int, optional
        The expected number of axes.

    Returns
    -------
    zarr.Array

    Raises
    ------
    FormatError
        One line naming the array, for each failure.
    """
    if name not in names:
        raise FormatError(f"{root}: missing array {name!r}")
    try:
        a = group[name]
    except Exception as e:
        raise FormatError(f"{root}/{name}: unreadable array metadata ({e.__class__.__name__}: {e})") from None
    if ndim is None and str(a.dtype) != dtype:
        raise FormatError(f"{root}/{name}: dtype {a.dtype}, expected {dtype}")
    if ndim is not None and (str(a.dtype) != dtype or a.ndim != ndim):
        raise FormatError(f"{root}/{name}: {a.dtype} {tuple(a.shape)}, expected {dtype} with {ndim} axes")
    check_chunk_files(root, name, record_of(store, name, a))
    return a
