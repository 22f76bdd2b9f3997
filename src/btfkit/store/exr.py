"""OpenEXR helpers (the ``OpenEXR`` File API), written atomically.

OpenEXR's writer silently corrupts non-contiguous arrays, so every array is
passed through ``np.ascontiguousarray`` first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from ..errors import FormatError
from .atomic import atomic_path

__all__ = ["write_exr_parts", "read_exr_parts", "write_exr_rgb", "read_exr_rgb"]

_DTYPES = {"half": np.float16, "float": np.float32}


def write_exr_parts(path, parts: dict[str, dict[str, np.ndarray]], *, precision: str = "float", attributes: dict | None = None) -> None:
    """Write a multi-part EXR atomically.

    Channels of one part share a size; parts may differ (each has its own
    data window), and all share one display window, the smallest holding
    every part, as OpenEXR requires of a multi-part file.

    Parameters
    ----------
    path : path
    parts : dict
        Part name → {channel: (H, W) array}.
    precision : {"float", "half"}
    attributes : dict, optional
        str/float/int values that go into every part's header.
    """
    dtype = _DTYPES[precision]
    sizes = [np.shape(a)[:2] for channels in parts.values() for a in channels.values()]
    height, width = max(h for h, _ in sizes), max(w for _, w in sizes)
    display = ((0, 0), (width - 1, height - 1))
    exr_parts = []
    for name, channels in parts.items():
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, "displayWindow": display}
        for k, v in (attributes or {}).items():
            header[k] = v
        ch = {c: np.ascontiguousarray(a, dtype=dtype) for c, a in channels.items()}
        exr_parts.append(OpenEXR.Part(header, ch, name))
    with atomic_path(path) as tmp:
        with OpenEXR.File(exr_parts) as f:
            f.write(str(tmp))


def read_exr_parts(path) -> dict[str, dict[str, np.ndarray]]:
    """Read every part of an EXR.

    Parameters
    ----------
    path : path

    Returns
    -------
    dict
        Part name → {channel: array}.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            out = {}
            for i, part in enumerate(f.parts):
                out[part.name() or f"part{i}"] = {k: np.array(c.pixels) for k, c in part.channels.items()}
            return out
    except FormatError:
        raise
    except Exception as e:  # OpenEXR raises plain RuntimeError on bad files
        raise FormatError(f"{path}: not a readable OpenEXR file ({e})") from None


def write_exr_rgb(path, rgb: np.ndarray, *, precision: str = "half", attributes: dict | None = None) -> None:
    """Write a linear image as a single-part RGB EXR, atomically.

    Parameters
    ----------
    path : path
    rgb : ndarray, shape (H, W, 3)
    precision : {"half", "float"}
    attributes : dict, optional
        Header attributes.
    """
    rgb = np.asarray(rgb)
    write_exr_parts(
        path,
        {"rgb": {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]}},
        precision=precision,
        attributes=attributes,
    )


def read_exr_rgb(path) -> np.ndarray:
    """Read the R, G, B channels of an EXR's first part.

    Parameters
    ----------
    path : path

    Returns
    -------
    ndarray of float32, shape (H, W, 3)

    Raises
    ------
    FormatError
        When the part has no R, G, B channels.
    """
    parts = read_exr_parts(path)
    ch = next(iter(parts.values()))
    try:
        return np.stack([ch["R"], ch["G"], ch["B"]], axis=-1).astype(np.float32)
    except KeyError:
        raise FormatError(f"{path}: no R, G, B channels") from None
