"""Import the Bonn UBO2014 ``.btf`` binary formats (little-endian).

Layout (from the public readers btflib, btf.hh and pysmtb; see
docs/import.md):

- signature: ``!DFMF08FCR`` (DFMF), ``!FMF12FCER`` / ``!FMF06FCR`` /
  ``!FMF06FC`` (FMF), ``!PVF06FCR`` / ``!PVF06FC`` (PVF), ``!BDIF06R2!``
  (BDI); a trailing ``R`` (``R2!`` for BDI) means rotations are stored.
- common header: u32 size (counted from the size field itself), u32
  version, char[80] × 3 (measurement setup, image sensor, light source), f32
  pixels per mm, f32[3] RGB scale; version > 1: u32 cosine flag (cos θ_light
  already multiplied in); > 2: u32 length + XML; > 3: u32 channel count, then
  per channel u32 length + name.  The bytes read must equal ``size``.
- sampling: u32 nV; per view f32 θ, f32 φ (radians), u32 nL and nL pairs
  f32 θ, φ (the same light set written again for every view); then u32
  width, u32 height; with rotations (not BDI): u32 n, n 3×3 f32 matrices.
- DFMF: u32 component count, i32 colour model, f32[3] mean, f32[3×3]
  transform; per channel u8 scalar size (2 half, 4 float, 8 double), u32
  components k, u32 rows (= nV·nL), u32 cols (= W·H), then S (k), U (rows ×
  k), S·V (cols × k), row-major.  Channel value at (lv, xy) = Σ_j U[lv, j]
  SxV[xy, j] with lv = view·nL + light and xy = y·W + x.
- BDI: u32 scan lines per chunk, u8 compression (0 full, 1 bzip2, 2 sparse),
  u8[W·H] mask (row-major, non-zero = stored), with rotations u32 n + n 3×3
  f32, then chunks: u32 byte count + the chunk's ABRDFs (half floats, each
  nV·nL·C values, channel fastest, then light, then view), W·scan-lines
  stored ABRDFs per chunk in texel order.

Every count is checked against the bytes left in the file before it is
used (:class:`~.binary.BoundedReader`), so a corrupt or hostile header fails
with the field and its byte offset and nothing large is allocated.  Data
are read tile by tile (DFMF: U held, the tile's rows of S·V read from a
memory map; BDI: the tile's ABRDFs read from the file), so memory is one
cube chunk plus U.

Values are stored as the file has them (after the colour model); the
cube's ``cos_included`` is the file's cosine flag (false when the header
predates it).  The RGB scale is recorded, not applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import FormatError
from ...geometry import spherical_to_vector
from ...store.cube import MASK_INVALID, MASK_UNSEEN, create_cube
from .binary import BoundedReader
from .common import DEFAULT_PITCH_M, nominal_theta_phi_deg

__all__ = [
    "SIGNATURES",
    "YUV_TO_RGB",
    "DRR_EPS",
    "Ubo2014Header",
    "Ubo2014Layout",
    "read_ubo2014_layout",
    "import_ubo2014",
]

#: signature → (variant, rotations stored)
SIGNATURES = {
    b"!DFMF08FCR": ("DFMF", True),
    b"!FMF12FCER": ("FMF", True),
    b"!FMF06FCR": ("FMF", True),
    b"!FMF06FC": ("FMF", False),
    b"!PVF06FCR": ("PVF", True),
    b"!PVF06FC": ("PVF", False),
    b"!BDIF06R2!": ("BDI", True),
}
_SUPPORTED = ("DFMF", "BDI")

#: YUV → RGB of the Bonn decoders (rows R, G, B; BT.601 analogue YUV).
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
#: The dynamic-range offset of the log colour models (not stored in the file).
DRR_EPS = 1e-5
#: Colour models decoded here: 0 RGB as stored, 1 YUV, 11 log Y with U/Y, V/Y.
COLOUR_MODELS = {0: "RGB", 1: "YUV", 11: "Ylog_UdivY_VdivY"}
_SCALARS = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
_MIN_HEADER = 4 + 4 + 3 * 80 + 4 + 12


@dataclass
class Ubo2014Header:
    version: int
    measurement_setup: str
    image_sensor: str
    light_source: str
    pixels_per_mm: float
    rgb_scale: tuple[float, float, float]
    cosine_flag: bool | None  # None: the header predates the flag
    xml: str
    channel_names: list[str]


@dataclass
class _DfmfChannel:
    scalar: np.dtype
    components: int
    u_offset: int
    sxv_offset: int


@dataclass
class Ubo2014Layout:
    """Everything a `.btf` file's headers say, with byte offsets of the data."""

    path: Path
    signature: str
    variant: str
    header: Ubo2014Header
    views: np.ndarray  # (nV, 2) θ, φ radians
    lights: np.ndarray  # (nL, 2)
    width: int
    height: int
    n_rotations: int
    file_size: int
    offsets: dict = field(default_factory=dict)  # field name → byte offset
    # DFMF
    colour_model: int | None = None
    channels: list = field(default_factory=list)
    # BDI
    scan_lines: int = 0
    compression: int = 0
    mask: np.ndarray | None = None  # (H, W) bool
    chunk_begin: int = 0

    @property
    def n_channels(self) -> int:
        return len(self.header.channel_names)


def _text(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("latin-1").strip()


def _identify(r: BoundedReader) -> tuple[str, str, bool]:
    head = r.read_at(0, min(16, r.size), "signature") if r.size else b""
    for sig in sorted(SIGNATURES, key=len, reverse=True):
        if head.startswith(sig):
            r.offset = len(sig)
            variant, rot = SIGNATURES[sig]
            return sig.decode(), variant, rot
    raise FormatError(
        f"{r.path}: unknown signature {head[:10]!r} at byte 0 (not a Bonn .btf file; known: "
        + ", ".join(s.decode() for s in SIGNATURES) + ")"
    )


def _read_header(r: BoundedReader, offsets: dict) -> Ubo2014Header:
    start = r.offset
    offsets["header size"] = start
    size = r.u32("header size")
    if size < _MIN_HEADER:
        r.fail("header size", f"is {size}, less than the {_MIN_HEADER} bytes of its fixed fields", start)
    r.need(size - 4, f"header (size {size})")
    end = start + size

    def within(n, name):  # a field must not run past the header's own end
        if r.offset + n > end:
            r.fail(name, f"needs {n} bytes but the header (size {size}) ends at byte {end}")

    offsets["header version"] = r.offset
    version = r.u32("header version")
    if not 1 <= version <= 4:
        r.fail("header version", f"is {version}; versions 1–4 are known", r.offset - 4)
    setup, sensor, light = (_text(r.raw(80, name)) for name in ("measurement setup", "image sensor", "light source"))
    ppmm = r.f32("pixels per mm")
    rgb = tuple(float(x) for x in r.array("f4", 3, "RGB scale"))
    cos_flag = None
    if version > 1:
        within(4, "cosine flag")
        offsets["cosine flag"] = r.offset
        cos_flag = bool(r.u32("cosine flag"))
    xml = ""
    if version > 2:
        within(4, "XML length")
        offsets["XML length"] = r.offset
        n = r.u32("XML length")
        within(n, f"XML ({n} bytes)")
        xml = r.raw(n, "XML").decode("utf-8", "replace")
    names = ["R", "G", "B"]
    if version > 3:
        within(4, "channel count")
        offsets["channel count"] = r.offset
        nch = r.u32("channel count")
        if nch < 1 or 4 * nch > end - r.offset:
            r.fail("channel count", f"is {nch}; the header has room for at most {(end - r.offset) // 4}", r.offset - 4)
        names = []
        for c in range(nch):
            within(4, f"channel {c} name length")
            n = r.u32(f"channel {c} name length")
            within(n, f"channel {c} name ({n} bytes)")
            names.append(_text(r.raw(n, f"channel {c} name")) or f"c{c}")
    if r.offset != end:
        r.fail("header size", f"says {size} bytes but its fields take {r.offset - start}", start)
    return Ubo2014Header(version, setup, sensor, light, ppmm, rgb, cos_flag, xml, names)


def _read_sampling(r: BoundedReader, offsets: dict) -> tuple[np.ndarray, np.ndarray]:
    offsets["view count"] = r.offset
    nv = r.u32("view count")
    if nv < 1:
        r.fail("view count", "is 0", r.offset - 4)
    r.need(nv * 12, f"sampling of {nv} views")
    block_start = r.offset
    offsets["light count"] = r.offset + 8
    nl = int.from_bytes(r.read_at(r.offset + 8, 4, "light count"), "little")
    if nl < 1:
        r.fail("light count", "is 0", r.offset + 8)
    per_view = 12 + 8 * nl
    r.need(nv * per_view, f"sampling of {nv} views × {nl} lights")
    rec = np.dtype([("theta", "<f4"), ("phi", "<f4"), ("nl", "<u4"), ("lights", "<f4", (nl, 2))])
    block = np.frombuffer(r.raw(nv * per_view, "sampling"), dtype=rec)
    bad = np.flatnonzero(block["nl"] != nl)
    if bad.size:
        k = int(bad[0])
        r.fail(f"light count of view {k}", f"is {int(block['nl'][k])}, view 0 has {nl} (only one light set is supported)",
               block_start + k * per_view + 8)
    views = np.stack([block["theta"], block["phi"]], -1).astype(np.float64)
    lights = np.asarray(block["lights"][0], dtype=np.float64)
    for what, a, base in (("view", views, lambda k: block_start + k * per_view),
                          ("light", lights, lambda k: block_start + 12 + 8 * k)):
        ok = np.isfinite(a).all(-1) & (a[:, 0] >= 0) & (a[:, 0] <= math.pi / 2 + 1e-6)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            r.fail(f"{what} {k} direction", f"(θ, φ) = ({a[k, 0]:g}, {a[k, 1]:g}) rad is not on the upper hemisphere",
                   base(k))
    return views, lights


def _read_size(r: BoundedReader, offsets: dict) -> tuple[int, int]:
    offsets["width"] = r.offset
    w = r.u32("width")
    offsets["height"] = r.offset
    h = r.u32("height")
    if w < 1 or h < 1:
        r.fail("width/height", f"{w}×{h} is empty", r.offset - 8)
    return w, h


def _skip_rotations(r: BoundedReader, offsets: dict) -> int:
    offsets["rotation count"] = r.offset
    n = r.u32("rotation count")
    r.need(n * 36, f"{n} rotation matrices")
    r.skip(n * 36, "rotations")
    return n


def _read_dfmf(r: BoundedReader, lay: Ubo2014Layout) -> None:
    off = lay.offsets
    off["component count"] = r.offset
    ncomp = r.u32("component count")
    off["colour model"] = r.offset
    model = r.i32("colour model")
    r.skip(12 + 36, "colour mean and transform")
    if model not in COLOUR_MODELS:
        r.fail("colour model", f"{model} is not supported (supported: "
               + ", ".join(f"{k} {v}" for k, v in COLOUR_MODELS.items()) + ")", off["colour model"])
    C = lay.n_channels
    if model != 0 and C != 3:
        r.fail("colour model", f"{model} needs 3 channels, the header names {C}", off["colour model"])
    rows, cols = len(lay.views) * len(lay.lights), lay.width * lay.height
    for c in range(C):
        off[f"channel {c} scalar size"] = r.offset
        s = r.u8(f"channel {c} scalar size")
        if s not in _SCALARS:
            r.fail(f"channel {c} scalar size", f"is {s} (2, 4 or 8 expected)", r.offset - 1)
        off[f"channel {c} component count"] = r.offset
        k = r.u32(f"channel {c} component count")
        if not 1 <= k <= max(ncomp, 1):
            r.fail(f"channel {c} component count", f"is {k}, the file's component count is {ncomp}", r.offset - 4)
        off[f"channel {c} rows"] = r.offset
        nr = r.u32(f"channel {c} rows")
        if nr != rows:
            r.fail(f"channel {c} rows", f"is {nr}, the sampling needs views × lights = {rows}", r.offset - 4)
        off[f"channel {c} cols"] = r.offset
        nc = r.u32(f"channel {c} cols")
        if nc != cols:
            r.fail(f"channel {c} cols", f"is {nc}, the texture needs width × height = {cols}", r.offset - 4)
        r.need((k + rows * k + cols * k) * s, f"channel {c} matrices (S {k}, U {rows}×{k}, SxV {cols}×{k} of {s}-byte scalars)")
        r.skip(k * s, f"channel {c} S")
        u_off = r.skip(rows * k * s, f"channel {c} U")
        sxv_off = r.skip(cols * k * s, f"channel {c} SxV")
        lay.channels.append(_DfmfChannel(_SCALARS[s], k, u_off, sxv_off))
    if r.left:
        r.fail("end of file", f"{r.left} unexpected bytes after the last channel")
    lay.colour_model = model


def _read_bdi(r: BoundedReader, lay: Ubo2014Layout) -> None:
    off = lay.offsets
    off["scan lines per chunk"] = r.offset
    lines = r.u32("scan lines per chunk")
    if not 1 <= lines <= lay.height:
        r.fail("scan lines per chunk", f"is {lines} (1–{lay.height} expected)", r.offset - 4)
    off["compression"] = r.offset
    comp = r.u8("compression")
    if comp == 1:
        r.fail("compression", "bzip2-compressed BDI (type 1) is not supported", r.offset - 1)
    if comp not in (0, 2):
        r.fail("compression", f"is {comp} (0 full, 1 bzip2, 2 sparse)", r.offset - 1)
    off["mask"] = r.offset
    W, H = lay.width, lay.height
    mask = np.frombuffer(r.raw(W * H, f"texel mask ({W}×{H} bytes)"), dtype=np.uint8).reshape(H, W) != 0
    if comp == 0:
        mask = np.ones((H, W), dtype=bool)
    lay.n_rotations = _skip_rotations(r, off)
    C = lay.n_channels
    abrdf_bytes = len(lay.views) * len(lay.lights) * C * 2
    stored = int(mask.sum())
    if stored == 0:
        r.fail("texel mask", "stores no texel (every ABRDF is missing)", off["mask"])
    per_chunk = W * lines
    n_chunks = -(-stored // per_chunk)
    r.need(stored * abrdf_bytes + 4 * n_chunks, f"{stored} ABRDFs of {abrdf_bytes} bytes in {n_chunks} chunks")
    lay.chunk_begin = r.offset
    for j in range(n_chunks):
        n = min(per_chunk, stored - j * per_chunk)
        at = r.offset
        got = r.u32(f"chunk {j} byte count")
        if got != n * abrdf_bytes:
            r.fail(f"chunk {j} byte count", f"is {got}, {n} ABRDFs need {n * abrdf_bytes}", at)
        r.skip(got, f"chunk {j}")
    if r.left:
        r.fail("end of file", f"{r.left} unexpected bytes after the last chunk")
    lay.scan_lines, lay.compression, lay.mask = lines, comp, mask


def read_ubo2014_layout(path) -> Ubo2014Layout:
    """Parse and validate every header of a `.btf` file (no bulk data read).

    Raises FormatError naming the field and byte offset for a corrupt or
    truncated file and for the variants not decoded here (FMF, PVF).
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    with BoundedReader(path) as r:
        sig, variant, rotations = _identify(r)
        if variant not in _SUPPORTED:
            raise FormatError(f"{path}: {sig} ({variant}) files are not supported; only DFMF and BDI can be imported")
        offsets: dict = {}
        header = _read_header(r, offsets)
        views, lights = _read_sampling(r, offsets)
        width, height = _read_size(r, offsets)
        lay = Ubo2014Layout(path, sig, variant, header, views, lights, width, height, 0, r.size, offsets)
        if variant == "DFMF":
            if rotations:
                lay.n_rotations = _skip_rotations(r, offsets)
            _read_dfmf(r, lay)
        else:
            _read_bdi(r, lay)
    return lay


# ------------------------------------------------------------------ decoding


def _undecorrelate(values: np.ndarray, model: int) -> np.ndarray:
    """(…, C) decoded channels → RGB for colour model ``model`` (btflib's
    ``undecorrelate``: 1 YUV; 11 Y = exp(c0) − ε, U = c1 (Y + ε), V = c2 (Y + ε))."""
    if model == 0:
        return values
    if model == 11:
        with np.errstate(over="ignore", invalid="ignore"):
            y = np.exp(values[..., 0]) - DRR_EPS
            values = np.stack([y, values[..., 1] * (y + DRR_EPS), values[..., 2] * (y + DRR_EPS)], -1)
    with np.errstate(over="ignore", invalid="ignore"):
        return values @ YUV_TO_RGB.T


def _dfmf_tiles(lay: Ubo2014Layout, writer, progress):
    nV, nL, W = len(lay.views), len(lay.lights), lay.width
    us, sxvs = [], []
    with BoundedReader(lay.path) as r:
        for c, ch in enumerate(lay.channels):
            b = r.read_at(ch.u_offset, nV * nL * ch.components * ch.scalar.itemsize, f"channel {c} U")
            us.append(np.frombuffer(b, dtype=ch.scalar).reshape(nV * nL, ch.components).astype(np.float64))
            sxvs.append(np.memmap(lay.path, dtype=ch.scalar, mode="r", offset=ch.sxv_offset,
                                  shape=(lay.width * lay.height, ch.components)))
    tiles = list(writer.tiles())
    for i, (r0, r1, c0, c1) in enumerate(tiles):
        yy, xx = np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), indexing="ij")
        xy = (yy * W + xx).reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):
            chans = [u @ np.asarray(s[xy], dtype=np.float64).T for u, s in zip(us, sxvs)]
        vals = _undecorrelate(np.stack(chans, -1), lay.colour_model)  # (nV·nL, texels, C)
        vals = vals.reshape(nV, nL, r1 - r0, c1 - c0, -1)
        _write_checked(writer, r0, c0, vals, np.zeros(vals.shape[:4], dtype=np.uint8))
        if progress:
            progress(i + 1, len(tiles))


def _bdi_tiles(lay: Ubo2014Layout, writer, progress):
    nV, nL, C, W = len(lay.views), len(lay.lights), lay.n_channels, lay.width
    per_abrdf = nV * nL * C
    abrdf_bytes = per_abrdf * 2
    mask_all = lay.mask
    # storage index of the first stored texel of each row (texels are stored row-major)
    row_base = np.concatenate([[0], np.cumsum(mask_all.sum(axis=1, dtype=np.int64))[:-1]])
    per_chunk = W * lay.scan_lines
    tiles = list(writer.tiles())
    with BoundedReader(lay.path) as r:
        for i, (r0, r1, c0, c1) in enumerate(tiles):
            tr, tc = r1 - r0, c1 - c0
            vals = np.zeros((tr, tc, nV, nL, C), dtype=np.float32)
            mask = np.full((tr, tc), MASK_UNSEEN, dtype=np.uint8)
            for y in range(r0, r1):
                row = mask_all[y]
                xs = np.flatnonzero(row[c0:c1]) + c0
                if xs.size == 0:
                    continue
                s = row_base[y] + np.count_nonzero(row[:c0]) + np.arange(xs.size)
                offs = lay.chunk_begin + 4 * (s // per_chunk + 1) + s * abrdf_bytes
                # runs of ABRDFs that follow each other in the file
                cuts = np.flatnonzero(np.diff(offs) != abrdf_bytes) + 1
                for run_x, run_off in zip(np.split(xs, cuts), np.split(offs, cuts)):
                    b = r.read_at(int(run_off[0]), run_x.size * abrdf_bytes, f"ABRDFs of row {y}")
                    a = np.frombuffer(b, dtype="<f2").reshape(run_x.size, nV, nL, C)
                    vals[y - r0, run_x - c0] = a
                    mask[y - r0, run_x - c0] = 0
            vals = np.moveaxis(vals, (0, 1), (2, 3))  # (nV, nL, tr, tc, C)
            _write_checked(writer, r0, c0, vals, np.broadcast_to(mask, (nV, nL, tr, tc)).copy())
            if progress:
                progress(i + 1, len(tiles))


def _write_checked(writer, r0, c0, vals, mask):
    """Mask NaN/inf (also values beyond float32) as invalid, value 0, and write the tile."""
    with np.errstate(over="ignore"):
        vals = np.asarray(vals, dtype=np.float32)
    bad = ~np.isfinite(vals).all(-1)
    mask[bad] |= MASK_INVALID
    vals = np.where(bad[..., None], np.float32(0.0), vals)
    writer.write_tile(r0, c0, vals, mask)


#: Default bound on the memory one tile of every direction may take while importing.
DEFAULT_MEMORY_BYTES = 1 << 30


def tile_memory_bytes(lay: Ubo2014Layout, tile: int) -> int:
    """About how much memory decoding one ``tile``² tile of ``lay`` takes:
    the tile of every direction in float64 (DFMF) or float32 (BDI), and the
    copies masking and writing it make (four in all)."""
    t = min(tile, lay.height) * min(tile, lay.width)
    return 4 * t * len(lay.views) * len(lay.lights) * lay.n_channels * (8 if lay.variant == "DFMF" else 4)


def import_ubo2014(source, out, *, tile: int = 16, progress=None, memory_bytes: int = DEFAULT_MEMORY_BYTES):
    """Import a UBO2014 `.btf` file (DFMF or BDI) into a cube at ``out``; return it opened.

    Every header is validated first (:func:`read_ubo2014_layout`); then the
    cube is written one tile at a time (:func:`btfkit.store.cube.create_cube`).  Memory: U of every channel
    (nV·nL·k doubles) and one tile of every direction in float64 (DFMF), or
    one tile of ABRDFs (BDI): at the default ``tile`` = 16 and 151 × 151
    directions a few copies of 140 MB, about 0.5 GB.  A header whose
    direction counts would need more than ``memory_bytes`` for one tile
    (:func:`tile_memory_bytes`) is refused before anything is allocated or
    written.
    """
    lay = read_ubo2014_layout(source)
    nV, nL = len(lay.views), len(lay.lights)
    need = tile_memory_bytes(lay, tile)
    if need > memory_bytes:
        raise FormatError(
            f"{lay.path}: the header declares {nV} views × {nL} lights × {lay.n_channels} channels: one "
            f"{tile}×{tile}-texel tile needs about {need / 2**20:.0f} MiB, over the {memory_bytes / 2**20:.0f} MiB "
            "limit (import with a smaller --tile or a larger --memory-mb)")
    shape = (nV, nL, lay.height, lay.width, lay.n_channels)
    vvec = spherical_to_vector(lay.views[:, 0], lay.views[:, 1])
    lvec = spherical_to_vector(lay.lights[:, 0], lay.lights[:, 1])
    ppmm = lay.header.pixels_per_mm
    pitch_ok = math.isfinite(ppmm) and ppmm > 0
    h = lay.header
    attrs = {
        "working_space": "sRGB",
        "cos_included": bool(h.cosine_flag),
        "pitch_m": 1e-3 / ppmm if pitch_ok else DEFAULT_PITCH_M,
        "pitch_source": "header pixels per mm" if pitch_ok else "assumed (the header states no pixel pitch)",
        "view_ids": [f"v{k:03d}" for k in range(nV)],
        "light_ids": [f"l{k:03d}" for k in range(nL)],
        "view_theta_phi_deg": nominal_theta_phi_deg(vvec),
        "light_theta_phi_deg": nominal_theta_phi_deg(lvec),
        "source": str(lay.path),
        "source_format": f"UBO2014 {lay.variant} ({lay.signature})",
        "session_id": lay.path.stem,
        "ubo2014": {
            "header_version": h.version,
            "measurement_setup": h.measurement_setup,
            "image_sensor": h.image_sensor,
            "light_source": h.light_source,
            "pixels_per_mm": ppmm if math.isfinite(ppmm) else None,
            "rgb_scale": [x if math.isfinite(x) else None for x in h.rgb_scale],
            "cosine_flag": h.cosine_flag,
            "channel_names": h.channel_names,
            "colour_model": lay.colour_model,
            "rotations": lay.n_rotations,
        },
    }
    with create_cube(out, shape, tile=tile, attrs=attrs) as w:
        (_dfmf_tiles if lay.variant == "DFMF" else _bdi_tiles)(lay, w, progress)
        w.write_directions(vvec, lvec)
        return w.commit()
