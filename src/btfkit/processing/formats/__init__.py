"""Importers of public BTF database formats into btfkit cubes.

- :mod:`.ubo2003`: the Bonn UBO2003 format (a zip file or folder of 81 × 81
  sRGB JPEGs whose names carry the angles).
- :mod:`.ubo2014`: the Bonn UBO2014 ``.btf`` binary formats (DFMF and BDI
  decoded; FMF and PVF recognised and refused).

:func:`import_source` picks the format from the source itself.
"""

from __future__ import annotations

import errno
import zipfile
from pathlib import Path

from ...errors import DataError, FormatError
from .ubo2003 import import_ubo2003
from .ubo2014 import SIGNATURES, import_ubo2014

__all__ = ["detect_format", "import_source", "import_ubo2003", "import_ubo2014"]

FORMATS = ("ubo2003", "ubo2014")


def detect_format(source) -> str:
    """``"ubo2003"`` for a folder or zip file, ``"ubo2014"`` for a file that
    starts with a Bonn ``.btf`` signature; FormatError otherwise."""
    p = Path(source)
    if p.is_dir():
        return "ubo2003"
    if not p.is_file():
        raise FormatError(f"{p}: no such file or folder")
    with open(p, "rb") as f:
        head = f.read(16)
    if any(head.startswith(s) for s in SIGNATURES):
        return "ubo2014"
    if zipfile.is_zipfile(p):
        return "ubo2003"
    raise FormatError(f"{p}: neither a folder, a zip file nor a Bonn .btf file (first bytes {head[:10]!r})")


def import_source(source, out, *, format: str = "auto", **kwargs):
    """Import ``source`` into a cube at ``out`` with the importer of
    ``format`` (``auto`` detects it); keyword arguments go to the importer.

    A full disk, another write error or exhausted memory is a one-line
    :class:`DataError`; the cube writer has removed its temporary folder
    by then, so nothing is left at ``out``."""
    fmt = detect_format(source) if format == "auto" else format
    importer = {"ubo2003": import_ubo2003, "ubo2014": import_ubo2014}.get(fmt)
    if importer is None:
        raise FormatError(f"unknown import format {format!r} (choose auto, {', '.join(FORMATS)})")
    try:
        return importer(source, out, **kwargs)
    except MemoryError:
        raise DataError(f"{out}: out of memory importing {source} (nothing was written; try a smaller --tile)") from None
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            raise DataError(f"{out}: cannot write the cube: {e.strerror} (nothing was written there; free some "
                            "space and run the same command again)") from None
        raise DataError(f"importing {source} into {out} failed: {e.strerror or e}"
                        + (f" ({e.filename})" if e.filename else "")) from None
