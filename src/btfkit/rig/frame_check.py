"""Is a downloaded raw frame whole?  And how much of it is saturated?

PTP has no checksum, and a size check cannot see flipped bytes, so each
frame is checked before the camera is told to delete it:

* LibRaw (rawpy) must open and unpack it as a Bayer raw;
* where the file carries a NewRawImageDigest (DNG 1.4.0.0, tag 0xC7A7: MD5
  of the raw pixels in row-scan order, 16-bit little-endian), the pixels
  must match it — the simulator writes one, as DNG cameras do;
* (for auto exposure) the fraction of pixels at or above ``margin`` × the
  white level is measured on the same decode.

A frame that fails raises :class:`CorruptFrameError`; the camera link then
downloads it again from the card.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass

import numpy as np
import rawpy

from ..errors import DeviceError

__all__ = ["FrameCheck", "CorruptFrameError", "check_raw_frame", "raw_levels", "raw_preview", "NEW_RAW_IMAGE_DIGEST",
           "stored_raw_digest", "raw_pixels_digest"]

NEW_RAW_IMAGE_DIGEST = 51111


class CorruptFrameError(DeviceError):
    """The bytes received are not an intact raw file."""


@dataclass(frozen=True)
class FrameCheck:
    saturated_fraction: float
    digest_checked: bool  # False: the file carries no digest (only the decode vouches for it)


def stored_raw_digest(data, source: str, error: type[Exception] = CorruptFrameError) -> bytes | None:
    """The NewRawImageDigest a TIFF-based raw carries (``data``: its bytes or
    its path), None when it has none; a damaged IFD chain raises ``error``."""
    import tifffile

    if isinstance(data, (bytes, bytearray, memoryview)):
        if bytes(data[:4]) not in (b"II*\0", b"MM\0*"):
            return None  # not TIFF-based (e.g. CR3, RAF): no DNG digest to check
        data = io.BytesIO(data)
    try:
        with tifffile.TiffFile(data) as tif:
            for page in tif.pages:
                tag = page.tags.get(NEW_RAW_IMAGE_DIGEST)
                if tag is not None:
                    value = tag.value
                    return bytes(value) if not isinstance(value, (str, int)) else None
    except Exception as exc:  # tifffile raises many types on a damaged IFD chain
        raise error(f"{source}: the raw file's TIFF structure is damaged ({exc.__class__.__name__})") from None
    return None


def raw_pixels_digest(raw_image) -> bytes:
    """MD5 of LibRaw's raw pixels in row-scan order, 16-bit little-endian
    (what DNG 1.4's NewRawImageDigest covers for an uncompressed mosaic)."""
    return hashlib.md5(np.ascontiguousarray(raw_image, dtype="<u2").tobytes()).digest()


def check_raw_frame(data: bytes, *, source: str = "frame", margin: float = 0.98) -> FrameCheck:
    """Decode ``data`` as a camera raw, check its digest, measure saturation (see module doc)."""
    digest = stored_raw_digest(data, source)
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            raw = r.raw_image
            visible = r.raw_image_visible
            white = float(r.white_level)
            if digest is not None:
                if raw_pixels_digest(raw) != digest:
                    raise CorruptFrameError(f"{source}: raw pixels do not match the file's NewRawImageDigest (corrupt)")
            saturated = float(np.count_nonzero(visible >= margin * white)) / visible.size
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise CorruptFrameError(f"{source}: LibRaw cannot read the frame ({exc.__class__.__name__})") from None
    return FrameCheck(saturated, digest is not None)


def raw_levels(data: bytes, *, percentile: float = 99.0, margin: float = 0.98, source: str = "frame") -> tuple[float, float]:
    """(``percentile`` of the raw pixels above black as a fraction of the
    white level above black, fraction at or above ``margin`` × white): how
    well a frame is exposed, straight from the CFA values."""
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            visible = r.raw_image_visible.astype(np.float64)
            black = float(np.mean(r.black_level_per_channel))
            white = float(r.white_level)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise CorruptFrameError(f"{source}: LibRaw cannot read the frame ({exc.__class__.__name__})") from None
    level = (float(np.percentile(visible, percentile)) - black) / max(white - black, 1.0)
    return level, float(np.count_nonzero(visible >= margin * white)) / visible.size


def raw_preview(data: bytes, max_side: int = 320, *, source: str = "frame") -> np.ndarray:
    """A small linear camera-RGB image of a raw frame (LibRaw half-size, no
    white balance or brightening), float in [0, 1] of the white level."""
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            rgb = r.postprocess(half_size=True, gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False,
                                user_wb=[1.0, 1.0, 1.0, 1.0], output_color=rawpy.ColorSpace.raw, user_flip=0)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise CorruptFrameError(f"{source}: LibRaw cannot read the frame ({exc.__class__.__name__})") from None
    step = max(1, -(-max(rgb.shape[:2]) // max_side))
    return rgb[::step, ::step].astype(np.float64) / 65535.0
