"""Write a simulated raw frame as a CFA DNG that LibRaw (rawpy) reads.

The file is one uncompressed 16-bit CFA IFD (Adobe, "Digital Negative
Specification" 1.4.0.0, chapter 4 tags; TIFF/EP ISO 12234-2 for the CFA
tags; NewRawImageDigest so that a reader can tell a damaged file) written
with tifffile, plus an EXIF IFD (CIPA DC-008 Exif 2.32) with
ExposureTime and ISOSpeedRatings, which LibRaw reads only from there.

Colour: the simulated camera's RGB is linear Rec.709 (ITU-R BT.709 primaries,
D65 white), so ColorMatrix1 (XYZ → camera) is the Rec.709 XYZ → RGB matrix
under CalibrationIlluminant1 = D65 and AsShotNeutral is the camera's response
to D65 white, (1, 1, 1) for equal channel sensitivities.  A DNG reader's
camera → XYZ → Rec.709 transform is then the identity.

:func:`write_dng` writes it to a temporary name beside ``path``, fsyncs and
renames it, so a reader never sees half a file and an existing file is
replaced whole.
"""

from __future__ import annotations

import hashlib
import io
import struct
from fractions import Fraction
from pathlib import Path

import colour
import numpy as np
import tifffile

from ...store.atomic import atomic_write_bytes
from .sensor import SensorModel

__all__ = ["dng_bytes", "write_dng", "rec709_xyz_to_rgb", "raw_image_digest", "DNG_VERSION", "NEW_RAW_IMAGE_DIGEST"]

DNG_VERSION = (1, 4, 0, 0)
NEW_RAW_IMAGE_DIGEST = 51111  # 0xC7A7, DNG 1.4
_D65 = 21  # EXIF LightSource code of CIE D65
_RATIONAL_DENOMINATOR = 1_000_000


def rec709_xyz_to_rgb() -> np.ndarray:
    """The XYZ → linear Rec.709 RGB matrix (D65 white maps to RGB (1, 1, 1));
    colour-science's sRGB colourspace, which has the BT.709 primaries."""
    return np.array(colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB, dtype=np.float64)


def raw_image_digest(raw) -> bytes:
    """NewRawImageDigest (DNG 1.4.0.0, tag 0xC7A7): MD5 of the raw pixels in
    row-scan order, each zero-padded to 16 bits and stored little-endian."""
    return hashlib.md5(np.ascontiguousarray(raw, dtype="<u2").tobytes()).digest()


def _srational(values) -> list[int]:
    out = []
    for v in np.asarray(values, dtype=np.float64).ravel():
        out += [int(round(v * _RATIONAL_DENOMINATOR)), _RATIONAL_DENOMINATOR]
    return out


def _rational(value: float) -> tuple[int, int]:
    f = Fraction(value).limit_denominator(1_000_000)
    if f.numerator > 0xFFFFFFFF:
        raise ValueError(f"{value} does not fit a TIFF RATIONAL")
    return f.numerator, f.denominator


def _exif_ifd(offset: int, exposure_s: float, iso: int) -> bytes:
    """A little-endian EXIF IFD placed at file offset ``offset``."""
    n = 3
    data_offset = offset + 2 + 12 * n + 4
    ifd = struct.pack("<H", n)
    ifd += struct.pack("<HHII", 33434, 5, 1, data_offset)  # ExposureTime, RATIONAL
    ifd += struct.pack("<HHIHH", 34855, 3, 1, iso, 0)  # ISOSpeedRatings, SHORT
    ifd += struct.pack("<HHI4s", 36864, 7, 4, b"0232")  # ExifVersion, UNDEFINED
    ifd += struct.pack("<I", 0)
    return ifd + struct.pack("<II", *_rational(exposure_s))


def _tiff_bytes(mosaic, extratags) -> bytes:
    buf = io.BytesIO()
    with tifffile.TiffWriter(buf, byteorder="<") as tw:
        tw.write(
            mosaic,
            photometric="cfa",
            compression=None,
            software="btfkit",
            metadata=None,
            extratags=extratags,
        )
    return buf.getvalue()


def dng_bytes(
    mosaic,
    sensor: SensorModel,
    *,
    exposure_s: float,
    iso: int,
    make: str = "btfkit",
    model: str = "SimCam",
    serial: str = "SIM0001",
    colour_matrix=None,
    as_shot_neutral=None,
) -> bytes:
    """The DNG file (bytes) of the raw frame ``mosaic`` (sensor.height, sensor.width) uint16.

    ``colour_matrix`` is ColorMatrix1 (3×3, XYZ → camera under D65); the
    default is diag(s / max s) · M₇₀₉ with s the sensor's channel
    sensitivities and M₇₀₉ from :func:`rec709_xyz_to_rgb`, and AsShotNeutral
    is s / max s unless ``as_shot_neutral`` (3,) gives it (a camera whose
    channels see a white light unequally).  The same inputs always give the
    same bytes.
    """
    data = np.asarray(mosaic)
    if data.dtype != np.uint16:
        raise ValueError(f"mosaic must be uint16, got {data.dtype}")
    if data.shape != (sensor.height, sensor.width):
        raise ValueError(f"mosaic is {data.shape}, sensor is {(sensor.height, sensor.width)}")
    if not (np.isfinite(exposure_s) and exposure_s > 0):
        raise ValueError(f"exposure must be positive, got {exposure_s}")
    if not 0 < int(iso) <= 65535:
        raise ValueError(f"ISO must be in 1..65535, got {iso}")
    neutral = np.asarray(sensor.sensitivity) / max(sensor.sensitivity)
    if colour_matrix is None:
        if as_shot_neutral is not None:
            raise ValueError("as_shot_neutral needs the colour_matrix it belongs to")
        colour_matrix = np.diag(neutral) @ rec709_xyz_to_rgb()
    cm = np.asarray(colour_matrix, dtype=np.float64)
    if cm.shape != (3, 3) or not np.all(np.isfinite(cm)):
        raise ValueError("colour_matrix must be a finite 3×3 matrix")
    if as_shot_neutral is not None:
        neutral = np.asarray(as_shot_neutral, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(neutral)) and np.all(neutral > 0)):
            raise ValueError("as_shot_neutral must be three positive numbers")

    def tags(exif_offset: int):
        return [
            (271, "s", 0, make, True),
            (272, "s", 0, model, True),
            (274, "H", 1, 1, True),  # Orientation: top-left
            (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
            (33422, "B", 4, tuple(int(v) for v in sensor.cfa.ravel()), True),  # CFAPattern
            # By name: tifffile drops IFD-pointer tags given by number.
            ("ExifTag", "I", 1, exif_offset, True),
            (50706, "B", 4, DNG_VERSION, True),
            (50707, "B", 4, (1, 1, 0, 0), True),  # DNGBackwardVersion
            (50708, "s", 0, f"{make} {model}", True),  # UniqueCameraModel
            (50710, "B", 3, (0, 1, 2), True),  # CFAPlaneColor: R, G, B
            (50711, "H", 1, 1, True),  # CFALayout: rectangular
            (50713, "H", 2, (1, 1), True),  # BlackLevelRepeatDim
            (50714, "I", 1, int(sensor.black_level), True),
            (50717, "I", 1, int(sensor.white_level), True),
            (50721, "2i", 9, _srational(cm), True),  # ColorMatrix1
            (50728, "2I", 3, [x for v in neutral for x in _rational(v)], True),  # AsShotNeutral
            (50735, "s", 0, serial, True),  # CameraSerialNumber
            (50778, "H", 1, _D65, True),  # CalibrationIlluminant1
            (NEW_RAW_IMAGE_DIGEST, "B", 16, tuple(raw_image_digest(data)), True),
        ]

    # The EXIF IFD goes after tifffile's output; its offset is an inline value,
    # so a first pass with a placeholder fixes the length of everything before it.
    first = _tiff_bytes(data, tags(0))
    exif_offset = len(first) + (len(first) & 1)
    body = _tiff_bytes(data, tags(exif_offset))
    if len(body) != len(first):
        raise RuntimeError("tifffile layout changed between passes")
    return body + b"\0" * (exif_offset - len(body)) + _exif_ifd(exif_offset, exposure_s, int(iso))


def write_dng(path, mosaic, sensor: SensorModel, **kwargs) -> Path:
    """Write :func:`dng_bytes` to ``path`` atomically (temp name, fsync, rename)."""
    path = Path(path)
    atomic_write_bytes(path, dng_bytes(mosaic, sensor, **kwargs))
    return path


