"""Little-endian reads that are checked against the file size first.

Every read names the field it is for; a read past the end of the file, or a
count that would need more bytes than the file has left, raises a
:class:`~btfkit.errors.FormatError` naming the file, the field and the byte
offset *before* anything is allocated.  Bonn's `.btf` headers hold counts
that size the rest of the file, so a corrupt or hostile header must fail
here, not in a ``numpy.empty`` of a billion elements.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ...errors import FormatError

__all__ = ["BoundedReader"]


class BoundedReader:
    """Sequential reader over a binary file with a known size."""

    def __init__(self, path, f=None):
        self.path = Path(path)
        self._f = f if f is not None else open(self.path, "rb")
        self._f.seek(0, 2)
        self.size = self._f.tell()
        self._f.seek(0)
        self.offset = 0

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def left(self) -> int:
        return self.size - self.offset

    def fail(self, field: str, what: str, offset: int | None = None):
        """Raise a FormatError about ``field`` at ``offset`` (default: here)."""
        at = self.offset if offset is None else offset
        raise FormatError(f"{self.path}: {field} at byte {at}: {what}")

    def need(self, nbytes: int, field: str, offset: int | None = None) -> None:
        """Check that ``nbytes`` are left from ``offset`` (default: here)."""
        at = self.offset if offset is None else offset
        left = self.size - at
        if nbytes > left:
            self.fail(field, f"needs {nbytes} bytes, the file has {max(left, 0)} left (truncated or corrupt)", at)

    def skip(self, nbytes: int, field: str) -> int:
        """Skip ``nbytes``; return the offset they started at."""
        self.need(nbytes, field)
        start = self.offset
        self.offset += nbytes
        return start

    def raw(self, nbytes: int, field: str) -> bytes:
        self.need(nbytes, field)
        self._f.seek(self.offset)
        b = self._f.read(nbytes)
        if len(b) != nbytes:  # the file shrank under us
            self.fail(field, f"short read ({len(b)} of {nbytes} bytes)")
        self.offset += nbytes
        return b

    def _scalar(self, fmt: str, field: str):
        return struct.unpack("<" + fmt, self.raw(struct.calcsize(fmt), field))[0]

    def u8(self, field: str) -> int:
        return self._scalar("B", field)

    def u32(self, field: str) -> int:
        return self._scalar("I", field)

    def i32(self, field: str) -> int:
        return self._scalar("i", field)

    def f32(self, field: str) -> float:
        return self._scalar("f", field)

    def array(self, dtype, count: int, field: str) -> np.ndarray:
        """``count`` little-endian scalars of ``dtype`` (checked before reading)."""
        dt = np.dtype(dtype).newbyteorder("<")
        b = self.raw(int(count) * dt.itemsize, field)
        return np.frombuffer(b, dtype=dt).astype(dt.newbyteorder("="))

    def read_at(self, offset: int, nbytes: int, field: str) -> bytes:
        """``nbytes`` from ``offset`` without moving the cursor (bounds checked)."""
        self.need(nbytes, field, offset)
        self._f.seek(offset)
        b = self._f.read(nbytes)
        if len(b) != nbytes:
            self.fail(field, f"short read ({len(b)} of {nbytes} bytes)", offset)
        return b
