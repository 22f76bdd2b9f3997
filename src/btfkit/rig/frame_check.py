"""Is a downloaded raw frame whole?  And how much of it is saturated?

PTP has no checksum, and a size check cannot see flipped bytes, so each
frame is checked before the camera is told to delete it:

* LibRaw (rawpy) must open it as a Bayer raw;
* where the file carries a NewRawImageDigest (DNG 1.4.0.0, tag 0xC7A7: MD5
  of the raw pixels in row-scan order, each zero-padded to 16 bits and
  little-endian), the pixels must match it — the simulator writes one, as
  DNG cameras do;
* (for auto exposure) the fraction of pixels at or above ``margin`` × the
  white level is measured on the same pixels.

Where the raw IFD stores its pixels exactly as the digest reads them —
uncompressed, 16 bits, little-endian, in strips of whole rows, no
linearization table — the digest is the MD5 of the strip bytes themselves
and the pixels are a view of them (:func:`raw_strips`): the file is hashed
in place and never decoded, and LibRaw only parses its header (which must
describe the same raw size).  Any other layout (compressed, tiled,
big-endian, packed bit depths, no digest) is unpacked by LibRaw and its
pixels hashed, as a reader of the file would; both ways give the same
digest and the same saturation for the same file (tested on simulator DNGs
and real raws).

A frame that fails raises :class:`CorruptFrameError`; the camera link then
downloads it again from the card.
"""

from __future__ import annotations

import hashlib
import io
import math
from dataclasses import dataclass

import numpy as np
import rawpy

from ..errors import DeviceError

__all__ = ["FrameCheck", "CorruptFrameError", "check_raw_frame", "raw_levels", "raw_preview", "NEW_RAW_IMAGE_DIGEST",
           "stored_raw_digest", "raw_pixels_digest", "RawStrips", "raw_strips", "raw_visible", "at_or_above"]

NEW_RAW_IMAGE_DIGEST = 51111
_CFA = 32803  # PhotometricInterpretation: colour filter array
_LINEARIZATION_TABLE = 50712
_WHITE_LEVEL = 50717
_ACTIVE_AREA = 50829


class CorruptFrameError(DeviceError):
    """The bytes received are not an intact raw file."""


@dataclass(frozen=True)
class FrameCheck:
    saturated_fraction: float
    digest_checked: bool  # False: the file carries no digest (only the decode vouches for it)


@dataclass(frozen=True)
class RawStrips:
    """Where a raw's pixels lie in its file, when they are stored as its digest reads them."""

    data: bytes | bytearray | memoryview  # the whole file
    width: int
    height: int
    strips: tuple[tuple[int, int], ...]  # (offset, byte count) in row order
    white_level: float
    visible: tuple[int, int, int, int]  # (top, left, bottom, right): ActiveArea, or the whole raw
    digest: bytes  # the file's NewRawImageDigest

    def pixels_digest(self) -> bytes:
        """MD5 of the strip bytes as stored (no copy): the digest of the pixels."""
        md5 = hashlib.md5()
        view = memoryview(self.data)
        for offset, count in self.strips:
            md5.update(view[offset:offset + count])
        return md5.digest()

    def pixels(self) -> np.ndarray:
        """The raw mosaic (height, width) uint16: a read-only view of the file's bytes when it is one strip run."""
        offset0, _ = self.strips[0]
        total = self.width * self.height * 2
        contiguous = all(o == offset0 + sum(c for _, c in self.strips[:i]) for i, (o, _) in enumerate(self.strips))
        if contiguous:
            flat = np.frombuffer(self.data, dtype="<u2", count=total // 2, offset=offset0)
        else:
            view = memoryview(self.data)
            flat = np.frombuffer(b"".join(view[o:o + c] for o, c in self.strips), dtype="<u2")
        return flat.reshape(self.height, self.width)

    def visible_pixels(self) -> np.ndarray:
        top, left, bottom, right = self.visible
        return self.pixels()[top:bottom, left:right]


def _tiff_raw(data, source: str, error: type[Exception]) -> tuple[bytes | None, RawStrips | None]:
    """(NewRawImageDigest or None, the raw's strips where the fast path applies, else None), one parse."""
    import tifffile

    if isinstance(data, (bytes, bytearray, memoryview)):
        if bytes(data[:4]) not in (b"II*\0", b"MM\0*"):
            return None, None  # not TIFF-based (e.g. CR3, RAF): no DNG digest to check
        buffer, stream = data, io.BytesIO(data)
    else:
        buffer, stream = None, data
    try:
        with tifffile.TiffFile(stream) as tif:
            for page in tif.pages:
                tag = page.tags.get(NEW_RAW_IMAGE_DIGEST)
                if tag is None:
                    continue
                value = tag.value
                if isinstance(value, (str, int)):
                    return None, None
                digest = bytes(value)
                strips = _strips_of(page, tif.byteorder, buffer, digest) if buffer is not None else None
                return digest, strips
    except Exception as exc:  # tifffile raises many types on a damaged IFD chain
        raise error(f"{source}: the raw file's TIFF structure is damaged ({exc.__class__.__name__})") from None
    return None, None


def _strips_of(page, byteorder: str, data, digest: bytes) -> RawStrips | None:
    """The page's strips, if its pixels are stored exactly as NewRawImageDigest reads them."""
    tags = page.tags
    if (byteorder != "<" or page.is_tiled or int(page.compression) != 1 or page.photometric != _CFA
            or page.samplesperpixel != 1 or page.bitspersample != 16 or _LINEARIZATION_TABLE in tags
            or _WHITE_LEVEL not in tags or len(page.shape) != 2):
        return None
    height, width = (int(v) for v in page.shape)
    strips = tuple((int(o), int(c)) for o, c in zip(page.dataoffsets, page.databytecounts))
    if (not strips or sum(c for _, c in strips) != width * height * 2
            or any(c % (2 * width) or o < 8 or o + c > len(data) for o, c in strips)):
        return None  # not whole rows inside the file: let LibRaw judge it
    white = tags[_WHITE_LEVEL].value
    white = white[0] if isinstance(white, tuple) else white
    visible = (0, 0, height, width)
    if _ACTIVE_AREA in tags:
        area = tuple(int(v) for v in tags[_ACTIVE_AREA].value)
        if len(area) != 4 or not (0 <= area[0] < area[2] <= height and 0 <= area[1] < area[3] <= width):
            return None
        visible = area
    return RawStrips(data, width, height, strips, float(white), visible, digest)


def stored_raw_digest(data, source: str, error: type[Exception] = CorruptFrameError) -> bytes | None:
    """The NewRawImageDigest a TIFF-based raw carries (``data``: its bytes or
    its path), None when it has none; a damaged IFD chain raises ``error``."""
    return _tiff_raw(data, source, error)[0]


def raw_strips(data, source: str = "frame", error: type[Exception] = CorruptFrameError) -> RawStrips | None:
    """The raw's strips when its digest can be checked from the stored bytes
    (see module doc), None otherwise; a damaged IFD chain raises ``error``."""
    return _tiff_raw(data, source, error)[1]


def _libraw_sizes(data: bytes, strips: RawStrips, source: str) -> None:
    """LibRaw must open the file (header only) as a Bayer raw of the strips' size."""
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            sizes = r.sizes  # what the header says: r.raw_type and the levels would unpack the pixels
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise CorruptFrameError(f"{source}: LibRaw cannot read the frame ({exc.__class__.__name__})") from None
    if (sizes.raw_height, sizes.raw_width) != (strips.height, strips.width):
        raise CorruptFrameError(f"{source}: LibRaw reads a {sizes.raw_width}×{sizes.raw_height} raw, the raw IFD "
                                f"says {strips.width}×{strips.height} (corrupt)")


def at_or_above(pixels: np.ndarray, level: float) -> np.ndarray:
    """``pixels >= level`` (integer pixels are compared with the integer ceiling: the same, without a float pass)."""
    if np.issubdtype(pixels.dtype, np.integer):
        info = np.iinfo(pixels.dtype)
        threshold = math.ceil(level)
        if threshold > info.max:
            return np.zeros(pixels.shape, dtype=bool)
        return pixels >= pixels.dtype.type(max(threshold, info.min))
    return pixels >= level


def raw_visible(data: bytes, *, source: str = "frame") -> tuple[np.ndarray, float]:
    """(the raw's visible pixels, its white level): from the stored strips
    where :func:`raw_strips` applies, else from LibRaw."""
    strips = raw_strips(data, source) if bytes(data[:4]) in (b"II*\0", b"MM\0*") else None
    if strips is not None:
        return strips.visible_pixels(), strips.white_level
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            return r.raw_image_visible.copy(), float(r.white_level)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise CorruptFrameError(f"{source}: LibRaw cannot read the frame ({exc.__class__.__name__})") from None


def raw_pixels_digest(raw_image) -> bytes:
    """MD5 of LibRaw's raw pixels in row-scan order, 16-bit little-endian
    (what DNG 1.4's NewRawImageDigest covers for an uncompressed mosaic)."""
    return hashlib.md5(np.ascontiguousarray(raw_image, dtype="<u2").tobytes()).digest()


def check_raw_frame(data: bytes, *, source: str = "frame", margin: float = 0.98) -> FrameCheck:
    """Check ``data`` as a camera raw against its digest, measure saturation (see module doc)."""
    digest, strips = _tiff_raw(data, source, CorruptFrameError)
    if strips is not None:
        _libraw_sizes(data, strips, source)
        if strips.pixels_digest() != digest:
            raise CorruptFrameError(f"{source}: raw pixels do not match the file's NewRawImageDigest (corrupt)")
        visible = strips.visible_pixels()
        saturated = float(np.count_nonzero(at_or_above(visible, margin * strips.white_level))) / visible.size
        return FrameCheck(saturated, True)
    try:
        with rawpy.imread(io.BytesIO(data)) as r:
            raw = r.raw_image
            visible = r.raw_image_visible
            white = float(r.white_level)
            if digest is not None:
                if raw_pixels_digest(raw) != digest:
                    raise CorruptFrameError(f"{source}: raw pixels do not match the file's NewRawImageDigest (corrupt)")
            saturated = float(np.count_nonzero(at_or_above(visible, margin * white))) / visible.size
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
