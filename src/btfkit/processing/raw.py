"""Decode a Bayer raw file into a linear half-resolution RGB image.

Each 2×2 CFA block of LibRaw's visible raw area becomes one RGB pixel: the
red and the blue photosite are taken as they are, the two greens are
averaged, and each photosite's black level (``black_level_per_channel``) is
subtracted.  Values stay in DN above black: not normalised, not clipped at 0
(so that the mean of dark pixels stays unbiased for HDR merging), no white
balance, no colour matrix.  The four photosites of each block are also kept
apart, in ``planes`` (H/2, W/2, 4), block order (0, 0), (0, 1), (1, 0),
(1, 1) (``pattern`` says which channel each is), for work that needs each
photosite where it was measured (rectification: a texel's value is the mean
of the photosites that lie wholly inside it).

Geometry: half-size pixel (i, j) covers full-resolution pixels
(x, y) ∈ {2j, 2j+1} × {2i, 2i+1}, so its centre is at full-resolution pixel
coordinates (x, y) = (2j + 0.5, 2i + 0.5), with full-resolution pixel centres
at integers (OpenCV's convention, as in :mod:`btfkit.geometry.camera`).  The
green value is sampled exactly there; red and blue are offset from it by half
a full-resolution pixel in x and y (a property of 2×2 binning).  An odd last
row or column of the visible area is dropped.

A half-size pixel is ``saturated`` when any of its four photosites is at or
above the white level (per channel where LibRaw knows one; optionally a
fraction of the range above black, ``saturation_fraction``), and
``black_clipped`` when any photosite is at the ADC's floor (raw value 0 or
less than ``floor_dn``): its value is then an upper bound, not a measurement.

Damaged files: LibRaw (0.22) reports truncated data as an I/O error and
garbage as an unsupported format.  For TIFF-based files the IFD chain, tag
values and image strips/tiles are also checked against the file size first,
so the message can say where the file ends short; for DNG, where the TIFF
structure is normative, such a problem is an error even if LibRaw decodes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rawpy
import tifffile

from btfkit.errors import DataError

from ..rig.frame_check import raw_pixels_digest, stored_raw_digest

__all__ = ["RawImage", "decode_raw"]

_CHANNELS = {"R": 0, "G": 1, "B": 2}
_D65 = 21  # EXIF LightSource code of CIE D65


@dataclass
class RawImage:
    """A decoded raw frame (see the module docstring for conventions).

    rgb (H/2, W/2, 3) float32 DN above black; saturated (H/2, W/2) bool;
    white_dn (3,) float32 white level above black per channel; pattern 2×2
    channel indices (0 R, 1 G, 2 B) of the CFA block; colour_desc LibRaw's
    colour letters (e.g. "RGBG"); rgb_xyz_matrix (3, 3) XYZ → camera RGB or
    None when the file has none; exposure_s and iso as the file states
    (None when absent); path of the file; planes (H/2, W/2, 4) float32 DN
    above black of each photosite of a block, block order (module docstring).
    """

    rgb: np.ndarray
    saturated: np.ndarray
    white_dn: np.ndarray
    pattern: np.ndarray
    colour_desc: str
    rgb_xyz_matrix: np.ndarray | None
    exposure_s: float | None
    iso: float | None
    path: Path
    black_clipped: np.ndarray | None = None
    planes: np.ndarray | None = None


# ---------------------------------------------------------------- TIFF layout

_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4}
_IFD_POINTERS = (330, 34665)  # SubIFDs, ExifIFD


@dataclass
class _TiffLayout:
    is_tiff: bool = False
    is_dng: bool = False  # IFD0 has DNGVersion
    has_make: bool = False  # IFD0 has Make (TIFF/EP requires it of camera files)
    problem: str | None = None  # first structural problem found


def _tiff_layout(f, size: int) -> _TiffLayout:
    """Walk a classic TIFF's IFDs, checking each IFD, tag value, strip and
    tile against the file size.  Non-TIFF files give ``is_tiff`` False."""
    out = _TiffLayout()
    f.seek(0)
    head = f.read(8)
    if len(head) < 8 or head[:4] not in (b"II*\0", b"MM\0*"):
        return out
    out.is_tiff = True
    bo = "<" if head[:2] == b"II" else ">"
    # (offset, name, on the main chain); only main-chain IFDs are followed to
    # their next IFD: EXIF IFDs of some cameras carry junk there.
    queue = [(struct.unpack(bo + "I", head[4:])[0], "IFD0", True)]
    seen: set[int] = set()
    main_count = 0
    while queue and len(seen) < 64:
        offset, name, main = queue.pop(0)
        if offset in seen:
            continue
        seen.add(offset)
        if offset + 2 > size:
            out.problem = f"{name} at byte {offset} lies beyond the end of the file ({size} bytes)"
            return out
        f.seek(offset)
        (n,) = struct.unpack(bo + "H", f.read(2))
        end = offset + 2 + 12 * n + 4
        if end > size:
            out.problem = f"{name} at byte {offset} ({n} entries) runs past the end of the file ({size} bytes)"
            return out
        block = f.read(12 * n + 4)
        values = {}
        for k in range(n):
            tag, typ, count = struct.unpack(bo + "HHI", block[12 * k : 12 * k + 8])
            raw4 = block[12 * k + 8 : 12 * k + 12]
            nbytes = _TYPE_SIZES.get(typ, 0) * count
            if nbytes > 4:
                (voff,) = struct.unpack(bo + "I", raw4)
                if voff + nbytes > size:
                    out.problem = (
                        f"{name} tag {tag} value at byte {voff} ({nbytes} bytes) runs past "
                        f"the end of the file ({size} bytes)"
                    )
                    return out
            if tag in (273, 279, 324, 325, 330, 34665) and typ in (3, 4, 13):
                fmt = "H" if typ == 3 else "I"
                if nbytes > 4:
                    here = f.tell()
                    f.seek(voff)
                    values[tag] = struct.unpack(bo + fmt * count, f.read(nbytes))
                    f.seek(here)
                else:
                    values[tag] = struct.unpack(bo + fmt * count, raw4[:nbytes])
            if name == "IFD0":
                out.is_dng |= tag == 50706
                out.has_make |= tag == 271
        for off_tag, cnt_tag, what in ((273, 279, "strip"), (324, 325, "tile")):
            offs, cnts = values.get(off_tag, ()), values.get(cnt_tag, ())
            for i, (o, c) in enumerate(zip(offs, cnts)):
                if o + c > size:
                    out.problem = (
                        f"{name} {what} {i} (bytes {o}..{o + c}) runs past the end of the file "
                        f"({size} bytes): the file is truncated"
                    )
                    return out
        for tag in _IFD_POINTERS:
            queue += [(o, f"{name} sub-IFD (tag {tag})", False) for o in values.get(tag, ()) if o]
        (next_ifd,) = struct.unpack(bo + "I", block[12 * n :])
        if main and next_ifd:
            main_count += 1
            queue.append((next_ifd, f"IFD{main_count}", True))
    return out


def _dng_colour_matrix(path: Path) -> np.ndarray | None:
    """ColorMatrix for D65 from a DNG's IFD0 (ColorMatrix1 when none is D65).

    LibRaw keeps a DNG's ColorMatrix only internally (rawpy's rgb_xyz_matrix
    is its built-in table, zero for cameras it does not know), so it is read
    from the file.
    """
    with tifffile.TiffFile(path) as tf:
        tags = tf.pages.first.tags
        chosen = None
        for cm_tag, ill_tag in ((50721, 50778), (50722, 50779)):
            if cm_tag in tags:
                v = np.asarray(tags[cm_tag].value, dtype=np.float64)
                if v.size == 18:  # rationals as (numerator, denominator) pairs
                    v = v[0::2] / v[1::2]
                if v.size != 9:
                    continue
                m = v.reshape(3, 3)
                if chosen is None or (ill_tag in tags and tags[ill_tag].value == _D65):
                    chosen = m
        return chosen


# ---------------------------------------------------------------- decoding


def _half_size(raw, path: Path, saturation_fraction: float = 1.0, floor_dn: int = 0):
    if raw.num_colors != 3 or raw.raw_pattern is None:
        raise DataError(f"{path}: not a Bayer CFA raw (LibRaw reports {raw.num_colors} colours, no 2×2 pattern)")
    if np.shape(raw.raw_pattern) != (2, 2):
        raise DataError(f"{path}: CFA pattern is {np.shape(raw.raw_pattern)}, only 2×2 Bayer is supported")
    desc = raw.color_desc.decode("ascii", "replace")
    img = raw.raw_image_visible
    colors = raw.raw_colors_visible
    h2, w2 = img.shape[0] // 2, img.shape[1] // 2
    if h2 == 0 or w2 == 0:
        raise DataError(f"{path}: visible raw area {img.shape} is too small")
    block = colors[:2, :2]
    if not np.array_equal(colors[: 2 * h2, : 2 * w2], np.tile(block, (h2, w2))):
        raise DataError(f"{path}: CFA colours do not repeat in 2×2 blocks")
    letters = [desc[int(i)] if int(i) < len(desc) else "?" for i in block.ravel()]
    if sorted(letters) != ["B", "G", "G", "R"]:
        raise DataError(f"{path}: CFA block {''.join(letters)} is not R, G, G, B")
    pattern = np.array([_CHANNELS[ch] for ch in letters], dtype=np.intp).reshape(2, 2)

    black = np.asarray(raw.black_level_per_channel, dtype=np.float64)
    white = np.full(4, float(raw.white_level))
    cam_white = raw.camera_white_level_per_channel
    if cam_white is not None:  # entries LibRaw does not know are 0
        cam_white = np.asarray(cam_white, dtype=np.float64)
        white = np.where(cam_white > 0, cam_white, white)
    for index in {int(i) for i in block.ravel()}:
        if not black[index] < white[index]:
            raise DataError(f"{path}: BlackLevel {black[index]:g} is not below WhiteLevel {white[index]:g} "
                            f"({desc[index] if index < len(desc) else index} photosites): no range for a signal")
    rgb = np.zeros((h2, w2, 3), dtype=np.float32)
    planes = np.empty((h2, w2, 4), dtype=np.float32)
    saturated = np.zeros((h2, w2), dtype=bool)
    clipped = np.zeros((h2, w2), dtype=bool)
    white_dn = np.full(3, np.inf)
    for a in range(2):
        for b in range(2):
            index = int(block[a, b])
            ch = pattern[a, b]
            site = img[a : 2 * h2 : 2, b : 2 * w2 : 2]
            planes[..., 2 * a + b] = site.astype(np.float32) - np.float32(black[index])
            rgb[..., ch] += planes[..., 2 * a + b]
            level = black[index] + saturation_fraction * (white[index] - black[index])
            saturated |= site >= (white[index] if saturation_fraction >= 1 else level)
            clipped |= site <= floor_dn
            white_dn[ch] = min(white_dn[ch], white[index] - black[index])
    rgb[..., 1] *= np.float32(0.5)
    return rgb, saturated, white_dn.astype(np.float32), pattern, desc, clipped, planes


def decode_raw(path, *, saturation_fraction: float = 1.0, floor_dn: int = 0) -> RawImage:
    """Decode the raw file at ``path``; bad input raises :class:`DataError`.

    ``saturation_fraction``: a photosite at or above black + fraction·(white −
    black) counts as saturated (1: at the white level); ``floor_dn``: a raw
    value at or below it counts as clipped at black."""
    if not 0 < saturation_fraction <= 1:
        raise ValueError(f"saturation_fraction must be in (0, 1], got {saturation_fraction}")
    p = Path(path)
    if not p.exists():
        raise DataError(f"{p}: no such file")
    if not p.is_file():
        raise DataError(f"{p}: not a regular file")
    size = p.stat().st_size
    if size == 0:
        raise DataError(f"{p}: empty file (0 bytes)")
    try:
        with open(p, "rb") as f:
            layout = _tiff_layout(f, size)
    except OSError as e:
        raise DataError(f"{p}: cannot read: {e.strerror or e}") from None
    problem = layout.problem
    if problem and layout.is_dng:
        raise DataError(f"{p}: corrupt DNG: {problem}")
    digest = stored_raw_digest(p, str(p), DataError) if layout.is_dng else None
    if layout.is_tiff and not problem and not (layout.is_dng or layout.has_make):
        # LibRaw, like dcraw, would read any grey TIFF as a Bayer mosaic.
        raise DataError(f"{p}: a plain TIFF image (no DNGVersion, no camera Make), not a camera raw")
    try:
        with rawpy.imread(str(p)) as raw:
            if digest is not None and raw_pixels_digest(raw.raw_image) != digest:
                raise DataError(f"{p}: raw pixels do not match the file's NewRawImageDigest (corrupt)")
            rgb, saturated, white_dn, pattern, desc, clipped, planes = _half_size(raw, p, saturation_fraction,
                                                                                  floor_dn)
            table = np.asarray(raw.rgb_xyz_matrix, dtype=np.float64)
            rows = [desc.index(ch) for ch in "RGB"]
            other = raw.other
    except rawpy.LibRawFileUnsupportedError:
        raise DataError(f"{p}: not a raw file LibRaw can read" + (f" ({problem})" if problem else "")) from None
    except rawpy.LibRawIOError:
        raise DataError(f"{p}: " + (problem or "truncated or unreadable raw data (LibRaw: input/output error)")) from None
    except rawpy.LibRawError as e:
        raise DataError(f"{p}: LibRaw cannot decode it: {e}") from None

    matrix = None
    if layout.is_dng:
        try:
            matrix = _dng_colour_matrix(p)
        except (tifffile.TiffFileError, ValueError, KeyError, IndexError, struct.error) as e:
            raise DataError(f"{p}: unreadable DNG colour tags: {e}") from None
    elif np.any(table[rows] != 0):
        matrix = table[rows]
    if matrix is not None:
        scale = float(np.abs(matrix).max()) if np.all(np.isfinite(matrix)) else np.nan
        if not scale > 0 or abs(float(np.linalg.det(matrix))) <= 1e-9 * scale**3:
            raise DataError(f"{p}: the file's colour matrix (XYZ → camera) is singular or not finite: "
                            "no colour could be recovered")
    return RawImage(
        rgb=rgb,
        saturated=saturated,
        white_dn=white_dn,
        pattern=pattern,
        colour_desc=desc,
        rgb_xyz_matrix=matrix,
        exposure_s=float(other.shutter_speed) if other.shutter_speed > 0 else None,
        iso=float(other.iso_speed) if other.iso_speed > 0 else None,
        path=p,
        black_clipped=clipped,
        planes=planes,
    )
