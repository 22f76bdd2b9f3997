"""Import the Bonn UBO2003 BTF database format: 81 × 81 sRGB JPEG images.

A UBO2003 material is a zip file or a folder of 6561 JPEG images (81 lights
× 81 views, 256 × 256 texels, 8-bit sRGB) named like
``UBO2003/MANYFILES/tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg`` or
``WoolPKNT256_00084_tl015_pl000_tv015_pv120.jpg``.  The light (``tl``,
``pl``) and view (``tv``, ``pv``) angles in degrees are parsed from the end
of each name (the separators vary); the direction sets are the distinct
angles found, ordered ring by ring (θ ascending) and φ ascending within a
ring, which for the full set is the Bonn 81 order (DESIGN.md).

Values.  A pixel is what the camera recorded of the rectified sample:
reflected radiance up to an unknown factor, so it *includes* cos θ_i (the
irradiance on the sample falls with the light's inclination).  It is
decoded with OpenCV's JPEG decoder (EXIF orientation ignored) and
linearised with the sRGB EOTF of IEC 61966-2-1 (colour-science's
``eotf_sRGB``); the cube stores those linear values in [0, 1] with
``cos_included = true`` and ``units`` marked relative.  Pixels at code 255
in any channel are masked saturated (value 0).

Frames.  Image row r becomes cube row r and column c cube column c, so the
sample frame's x runs along image columns and y down the image rows
(DESIGN.md); φ from the names is used as DESIGN.md's φ (from +x towards +y)
with ``spherical_to_vector``.  Directions are the same for every texel
(the rectified images assume a distant camera and light).
"""

from __future__ import annotations

import os
import re
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from ...errors import ConfigError, FormatError
from ...geometry import spherical_to_vector
from ...store.cube import MASK_SATURATED, create_cube
from ...store.export import bonn_angle, direction_file_name, parse_direction_name
from .common import DEFAULT_PITCH_M, nominal_theta_phi_deg

__all__ = ["parse_ubo2003_name", "scan_ubo2003", "import_ubo2003", "write_ubo2003", "srgb_to_linear_lut", "jpeg_size"]

#: Larger entries are refused before they are read (a 256² JPEG is ~50 kB).
MAX_IMAGE_BYTES = 64 << 20
#: Larger frame headers are refused before decoding (UBO2003 images are 256²;
#: decoding takes 15 bytes a pixel: 3 codes and 3 float32 values).
MAX_IMAGE_PIXELS = 4096 * 4096

_JPEG_SUFFIXES = (".jpg", ".jpeg")


def shown_name(name: str) -> str:
    """``name`` as it can appear in a one-line message (control characters escaped)."""
    return name if name.isprintable() else ascii(name)[1:-1]


def parse_ubo2003_name(name: str) -> tuple[float, float, float, float]:
    """(θ_l, φ_l, θ_v, φ_v) in degrees from the end of a UBO2003 file name.

    Raises FormatError naming the file when the four fields are missing or
    an angle is out of range (θ ∈ [0, 90], φ ∈ [0, 360]).
    """
    angles = parse_direction_name(name)
    if angles is None or PurePosixPath(name).suffix.lower() not in _JPEG_SUFFIXES:
        raise FormatError(f"{shown_name(name)}: not a UBO2003 image name (expected it to end like 'tl015 pl060 tv000 pv000.jpg')")
    tl, pl, tv, pv = angles
    for label, v, hi in (("tl", tl, 90.0), ("pl", pl, 360.0), ("tv", tv, 90.0), ("pv", pv, 360.0)):
        if v > hi:
            raise FormatError(f"{shown_name(name)}: angle {label}{v:g} is out of range (0–{hi:g}°)")
    return tl, pl % 360.0, tv, pv % 360.0


def srgb_to_linear_lut() -> np.ndarray:
    """float32[256]: the sRGB EOTF (IEC 61966-2-1, via colour-science) at
    every 8-bit code value v/255."""
    import colour

    return np.asarray(colour.models.eotf_sRGB(np.arange(256) / 255.0), dtype=np.float32)


_SOF_MARKERS = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_ARITHMETIC_SOF = {0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes, name: str) -> tuple[int, int, int, int]:
    """(height, width, components, bits) from a JPEG's frame header, read
    without decoding (ITU-T T.81 B.2: markers, then the SOFn segment)."""
    return _jpeg_frame(data, name)[:4]


def _jpeg_frame(data: bytes, name: str) -> tuple[int, int, int, int, int]:
    """:func:`jpeg_size` and the SOFn marker (0xC0 baseline, 0xC2 progressive, …)."""
    if data[:2] != b"\xff\xd8":
        raise FormatError(f"{name}: not a JPEG file (no SOI marker at byte 0)")
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise FormatError(f"{name}: corrupt JPEG (no marker at byte {i})")
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m == 0x01 or 0xD0 <= m <= 0xD7:  # markers without a length
            i += 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if m in _SOF_MARKERS:
            if i + 10 > n:
                break
            bits = data[i + 4]
            h = int.from_bytes(data[i + 5:i + 7], "big")
            w = int.from_bytes(data[i + 7:i + 9], "big")
            return h, w, data[i + 9], bits, m
        if m in (0xDA, 0xD9):  # scan data or end of image before a frame header
            break
        i += 2 + seg
    raise FormatError(f"{name}: corrupt or truncated JPEG (no frame header)")


@dataclass(frozen=True)
class _Image:
    name: str  # shown in messages
    key: object  # zip member name or Path
    size: int  # bytes
    angles: tuple[float, float, float, float]


class _Source:
    """The JPEG entries of a UBO2003 folder or zip file."""

    def __init__(self, path):
        self.path = Path(path)
        self._zip = None
        if self.path.is_dir():
            self.entries = self._folder_entries()
        elif self.path.is_file():
            try:
                self._zip = zipfile.ZipFile(self.path)
            except (zipfile.BadZipFile, OSError) as e:
                raise FormatError(f"{self.path}: not a readable zip file ({e})") from None
            self.entries = self._zip_entries()
        else:
            raise FormatError(f"{self.path}: no such file or folder")

    def _folder_entries(self):
        root = self.path.resolve()
        out = []
        for p in sorted(self.path.rglob("*")):
            if p.suffix.lower() not in _JPEG_SUFFIXES or _is_metadata(p.as_posix()) or p.is_dir():
                continue
            real = p.resolve()
            if root not in real.parents:
                raise FormatError(f"{shown_name(str(p))}: links outside {self.path} (refused)")
            try:
                size = real.stat().st_size
            except OSError as e:
                raise FormatError(f"{shown_name(str(p))}: unreadable ({e.strerror})") from None
            out.append((shown_name(str(p)), p, size))
        return out

    def _zip_entries(self):
        out = []
        for info in self._zip.infolist():
            name = info.filename
            if info.is_dir() or PurePosixPath(name).suffix.lower() not in _JPEG_SUFFIXES or _is_metadata(name):
                continue
            parts = PurePosixPath(name.replace("\\", "/")).parts
            if name.startswith(("/", "\\")) or ".." in parts or re.match(r"^[A-Za-z]:", name):
                raise FormatError(f"{self.path}: member {name!r} has an absolute or '..' path (refused)")
            out.append((shown_name(f"{self.path}:{name}"), name, info.file_size))
        return out

    def read(self, img: _Image) -> bytes:
        if img.size > MAX_IMAGE_BYTES:
            raise FormatError(f"{img.name}: {img.size} bytes is too large for a UBO2003 image (limit {MAX_IMAGE_BYTES})")
        try:
            if self._zip is not None:
                with self._zip.open(img.key) as f:
                    data = f.read(MAX_IMAGE_BYTES + 1)
            else:
                data = Path(img.key).read_bytes()
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, RuntimeError, NotImplementedError) as e:
            # RuntimeError: an encrypted member; NotImplementedError: an unknown compression method
            raise FormatError(f"{img.name}: unreadable ({e})") from None
        if len(data) > MAX_IMAGE_BYTES:
            raise FormatError(f"{img.name}: larger than the {MAX_IMAGE_BYTES}-byte limit for a UBO2003 image")
        return data

    def close(self):
        if self._zip is not None:
            self._zip.close()


def _is_metadata(name: str) -> bool:
    """macOS archive metadata (``__MACOSX/``, AppleDouble ``._`` files), not images."""
    parts = PurePosixPath(name.replace("\\", "/")).parts
    return "__MACOSX" in parts or parts[-1].startswith("._")


def _ring_order(pairs):
    """Distinct (θ, φ) pairs sorted ring by ring, φ ascending."""
    return sorted(set(pairs))


def _describe(pair) -> str:
    return f"θ {pair[0]:g}°, φ {pair[1]:g}°"


@dataclass
class Ubo2003Layout:
    """What the names of a UBO2003 source say: direction sets (degrees) and
    the image of every (view, light) pair."""

    source: Path
    views_deg: list[tuple[float, float]]
    lights_deg: list[tuple[float, float]]
    images: dict  # (view index, light index) -> _Image


def scan_ubo2003(src: _Source) -> Ubo2003Layout:
    """Parse every JPEG name; check that each (view, light) pair has exactly one image."""
    imgs = []
    for name, key, size in src.entries:
        imgs.append(_Image(name, key, size, parse_ubo2003_name(name)))
    if not imgs:
        raise FormatError(f"{src.path}: no JPEG images found")
    views = _ring_order((a[2], a[3]) for a in (i.angles for i in imgs))
    lights = _ring_order((a[0], a[1]) for a in (i.angles for i in imgs))
    vi = {p: k for k, p in enumerate(views)}
    li = {p: k for k, p in enumerate(lights)}
    by_pair: dict = {}
    for img in imgs:
        tl, pl, tv, pv = img.angles
        k = (vi[(tv, pv)], li[(tl, pl)])
        if k in by_pair:
            raise FormatError(f"{img.name}: duplicate image for the same directions as {by_pair[k].name}")
        by_pair[k] = img
    expected = len(views) * len(lights)
    if len(by_pair) != expected:
        for v, view in enumerate(views):
            for l, light in enumerate(lights):
                if (v, l) not in by_pair:
                    want = direction_file_name(l * len(views) + v, light, view, ".jpg", sep=" ").split(" ", 1)[1]
                    raise FormatError(
                        f"{src.path}: {expected - len(by_pair)} of {expected} images missing; first: light "
                        f"{_describe(light)} × view {_describe(view)} (a name ending {want!r})"
                    )
    return Ubo2003Layout(src.path, views, lights, by_pair)


def min_jpeg_bytes(height: int, width: int) -> int:
    """The fewest bytes a Huffman-coded JPEG of height × width can have:
    every 8×8 block of the luma component codes at least its DC difference,
    one bit or more (ITU-T T.81 F.1.2.1; progressive DC scans too), so the
    scan data holds at least one bit per block."""
    return -(-height // 8) * -(-width // 8) // 8


class _LibjpegMessages:
    """libjpeg(-turbo) reports recoverable damage ("Corrupt JPEG data: …",
    "Premature end of JPEG file") only by printing to the C stderr, and
    OpenCV's decoder returns the damaged image as if whole.  This captures
    file descriptor 2 around a decode so the warnings can be acted on;
    anything else written there meanwhile is passed on."""

    _PATTERNS = ("Corrupt JPEG", "Premature end", "Bogus", "Invalid", "Inconsistent", "Huffman", "JPEG")

    def __init__(self):
        self._file = tempfile.TemporaryFile()

    def decode(self, fn):
        """``fn()`` with stderr captured; returns (its result, libjpeg's messages)."""
        import sys

        sys.stderr.flush()
        self._file.seek(0)
        self._file.truncate()
        saved = os.dup(2)
        try:
            os.dup2(self._file.fileno(), 2)
            result = fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        self._file.seek(0)
        text = self._file.read(1 << 16).decode("utf-8", "replace")
        ours, others = [], []
        for line in text.splitlines(keepends=True):
            (ours if any(p in line for p in self._PATTERNS) else others).append(line)
        if others:
            os.write(2, "".join(others).encode())
        return result, "; ".join(line.strip() for line in ours)

    def close(self):
        self._file.close()


def _decode(src: _Source, img: _Image, lut: np.ndarray, shape, *, max_pixels: int = MAX_IMAGE_PIXELS,
            messages: "_LibjpegMessages | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """One image → (linear RGB float32 (H, W, 3), saturated (H, W) bool or
    None when no pixel reached code 255).  The frame header is checked
    before decoding: its size against the first image's, ``max_pixels``
    and what the file's length can hold; damage libjpeg
    reports while decoding refuses the image."""
    import cv2

    data = src.read(img)
    h, w, ncomp, bits, sof = _jpeg_frame(data, img.name)
    if bits != 8:
        raise FormatError(f"{img.name}: {bits}-bit JPEG (UBO2003 images are 8-bit)")
    if sof in _ARITHMETIC_SOF:
        raise FormatError(f"{img.name}: arithmetic-coded JPEG (SOF 0x{sof:02X}; UBO2003 images are Huffman-coded)")
    if shape is not None and (h, w) != shape:
        raise FormatError(f"{img.name}: image is {w}×{h}, the first image was {shape[1]}×{shape[0]}")
    if h * w > max_pixels or h == 0 or w == 0:
        raise FormatError(f"{img.name}: frame header claims {w}×{h} pixels (refused; the limit is {max_pixels})")
    if len(data) < min_jpeg_bytes(h, w):
        raise FormatError(f"{img.name}: frame header claims {w}×{h} pixels, which take at least "
                          f"{min_jpeg_bytes(h, w)} bytes of JPEG data; the file has {len(data)} (corrupt header)")
    decode = lambda: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION)
    codes, warning = messages.decode(decode) if messages is not None else (decode(), "")
    if codes is None or codes.shape[:2] != (h, w):
        raise FormatError(f"{img.name}: corrupt JPEG (OpenCV could not decode it)")
    if warning:
        raise FormatError(f"{img.name}: corrupt JPEG data (libjpeg: {warning[:200]}); refused, not imported")
    if codes.max() < 255:  # the common case, without the per-pixel test
        return lut[codes], None
    return lut[codes], (codes[..., 0] == 255) | (codes[..., 1] == 255) | (codes[..., 2] == 255)


def _stage_images(src, layout, lut, writer, progress, total, messages=None) -> None:
    """Decode every image, one at a time, into the writer's staging file."""
    V, L, H, W, _ = writer.shape
    no_mask = np.zeros((H, W), dtype=np.uint8)
    done = 0
    for v in range(V):
        for l in range(L):
            rgb, sat = _decode(src, layout.images[(v, l)], lut, (H, W), messages=messages)
            mask = no_mask
            if sat is not None:  # masked values are stored as 0 (docs/formats.md)
                rgb[sat] = 0.0
                mask = np.where(sat, MASK_SATURATED, np.uint8(0))
            writer.write_image(v, l, rgb, mask)
            done += 1
            if progress:
                progress(done, total)


def _cube_attrs(layout: Ubo2003Layout, vvec, lvec, pitch_m) -> dict:
    return {
        "working_space": "sRGB",
        "cos_included": True,
        "units": "relative (linear sRGB-decoded pixel values in [0, 1]; proportional to sr^-1, scale unknown)",
        "pitch_m": float(pitch_m) if pitch_m else DEFAULT_PITCH_M,
        "pitch_source": "given" if pitch_m else "assumed (UBO2003 does not state a texel pitch)",
        "view_ids": [f"tv{bonn_angle(t)}_pv{bonn_angle(p)}" for t, p in layout.views_deg],
        "light_ids": [f"tl{bonn_angle(t)}_pl{bonn_angle(p)}" for t, p in layout.lights_deg],
        "view_theta_phi_deg": nominal_theta_phi_deg(vvec),
        "light_theta_phi_deg": nominal_theta_phi_deg(lvec),
        "source": str(layout.source),
        "source_format": "UBO2003",
        "session_id": layout.source.stem,
    }


def import_ubo2003(
    source,
    out,
    *,
    tile: int = 32,
    pitch_m: float | None = None,
    memory_bytes: int = 256 << 20,
    progress=None,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
):
    """Import a UBO2003 zip file or folder into a cube at ``out``; return it opened.

    Images are decoded one at a time into the cube writer's staging file
    (:func:`btfkit.store.cube.create_cube`), which is then rechunked into
    the cube a block of tiles at a time (a block: at most ``memory_bytes``,
    at least one tile of every direction) and removed.  ``pitch_m`` is
    recorded as the texel pitch (UBO2003 does not state one; default
    0.1 mm).  ``progress(done, total)`` counts images and then blocks.
    An image whose frame header declares more than ``max_image_pixels`` or
    more than its file can hold is refused before it is decoded; one libjpeg reports damage in is refused.
    A refused import leaves nothing at ``out``.
    """
    if pitch_m is not None and not pitch_m > 0:
        raise ConfigError(f"texel pitch must be positive, got {pitch_m!r} m")
    src = _Source(source)
    messages = _LibjpegMessages()
    try:
        layout = scan_ubo2003(src)
        V, L = len(layout.views_deg), len(layout.lights_deg)
        lut = srgb_to_linear_lut()
        first, _ = _decode(src, layout.images[(0, 0)], lut, None, max_pixels=max_image_pixels, messages=messages)
        H, W = first.shape[:2]
        vdeg, ldeg = np.deg2rad(layout.views_deg), np.deg2rad(layout.lights_deg)
        vvec = spherical_to_vector(vdeg[:, 0], vdeg[:, 1])
        lvec = spherical_to_vector(ldeg[:, 0], ldeg[:, 1])
        attrs = _cube_attrs(layout, vvec, lvec, pitch_m)
        with create_cube(out, (V, L, H, W, 3), tile=tile, attrs=attrs, block_bytes=memory_bytes) as w:
            total = V * L + len(w.staging.blocks)
            _stage_images(src, layout, lut, w, progress, total, messages)
            w.write_directions(vvec, lvec)
            return w.commit((lambda d, _t: progress(V * L + d, total)) if progress else None)
    finally:
        messages.close()
        src.close()


def write_ubo2003(dest, codes: np.ndarray, views_deg, lights_deg, *, quality: int = 100, as_zip: bool = False,
                  sep: str = " ", prefix: str = "sample") -> Path:
    """Write a UBO2003-style dataset: ``codes`` uint8 (V, L, H, W, 3) sRGB
    code values, one JPEG per (view, light) named like the Bonn files
    (``{prefix}{sep}00008{sep}tl000{sep}pl000{sep}tv030{sep}pv030.jpg``,
    index = light·V + view) in per-view folders ``tv030_pv030/``; a zip
    file instead of a folder with ``as_zip``.  JPEGs are written by OpenCV
    with 4:4:4 chroma (no subsampling) at ``quality``.  Returns ``dest``.
    """
    import cv2

    dest = Path(dest)
    codes = np.asarray(codes, dtype=np.uint8)
    V, L = codes.shape[:2]
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    zf = zipfile.ZipFile(dest, "w", zipfile.ZIP_STORED) if as_zip else None
    try:
        for v, view in enumerate(views_deg):
            folder = f"tv{bonn_angle(view[0])}_pv{bonn_angle(view[1])}"
            for l, light in enumerate(lights_deg):
                ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(codes[v, l, ..., ::-1]), params)
                if not ok:
                    raise RuntimeError("OpenCV could not encode a JPEG")
                name = direction_file_name(l * V + v, light, view, ".jpg", prefix=prefix + sep, sep=sep)
                if zf is not None:
                    zf.writestr(f"{folder}/{name}", buf.tobytes())
                else:
                    (dest / folder).mkdir(parents=True, exist_ok=True)
                    (dest / folder / name).write_bytes(buf.tobytes())
    finally:
        if zf is not None:
            zf.close()
    return dest
