"""Write UBO2014 `.btf` files (DFMF and BDI) with the published layout.

For round-trip tests and benchmarks of the importer: a file written here
with known content must import to exactly that content.  The layout is the
one :mod:`.ubo2014` reads (and documents); header version 4 by default.

:func:`export_fit_ubo2014` writes a factorized fit as a DFMF file (the
matrices from :func:`btfkit.store.export_fit.dfmf_factors`).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ...errors import DataError
from ...store.atomic import atomic_path

__all__ = ["write_dfmf", "write_bdi", "encode_header", "encode_dfmf", "export_fit_ubo2014"]


def _fixed(text: str) -> bytes:
    b = text.encode("latin-1")[:80]
    return b + b"\0" * (80 - len(b))


def encode_header(*, version: int = 4, cosine_flag: int = 0, channel_names=("R", "G", "B"), pixels_per_mm: float = 10.0,
                  rgb_scale=(1.0, 1.0, 1.0), xml: str = "", measurement_setup: str = "btfkit synthetic",
                  image_sensor: str = "", light_source: str = "") -> bytes:
    """The common header (size first, counted from the size field itself)."""
    body = struct.pack("<I", version) + _fixed(measurement_setup) + _fixed(image_sensor) + _fixed(light_source)
    body += struct.pack("<f3f", pixels_per_mm, *rgb_scale)
    if version > 1:
        body += struct.pack("<I", cosine_flag)
    if version > 2:
        x = xml.encode("utf-8")
        body += struct.pack("<I", len(x)) + x
    if version > 3:
        body += struct.pack("<I", len(channel_names))
        for n in channel_names:
            e = n.encode("latin-1")
            body += struct.pack("<I", len(e)) + e
    return struct.pack("<I", 4 + len(body)) + body


def _sampling(views_rad, lights_rad, width: int, height: int) -> bytes:
    views = np.asarray(views_rad, dtype="<f4").reshape(-1, 2)
    lights = np.asarray(lights_rad, dtype="<f4").reshape(-1, 2)
    out = [struct.pack("<I", len(views))]
    for v in views:
        out += [v.tobytes(), struct.pack("<I", len(lights)), lights.tobytes()]
    out.append(struct.pack("<II", width, height))
    return b"".join(out)


def _rotations(rotations) -> bytes:
    rot = np.zeros((0, 3, 3), "<f4") if rotations is None else np.asarray(rotations, dtype="<f4").reshape(-1, 3, 3)
    return struct.pack("<I", len(rot)) + rot.tobytes()


def write_dfmf(path, U, SxV, views_rad, lights_rad, width: int, height: int, *, scalar_size: int = 4,
               colour_model: int = 0, rotations=None, **header) -> Path:
    """Write a ``!DFMF08FCR`` file.

    ``U[c]`` is (nV·nL, k_c) with row lv = view·nL + light, ``SxV[c]`` is
    (width·height, k_c) with row xy = y·width + x; channel c decodes to
    U[c] @ SxV[c].T before the colour model.  Scalars are written with
    ``scalar_size`` bytes (2 half, 4 float, 8 double).
    """
    data = encode_dfmf(U, SxV, views_rad, lights_rad, width, height, scalar_size=scalar_size,
                       colour_model=colour_model, rotations=rotations, **header)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def encode_dfmf(U, SxV, views_rad, lights_rad, width: int, height: int, *, scalar_size: int = 4,
                colour_model: int = 0, rotations=None, **header) -> bytes:
    """The bytes of the ``!DFMF08FCR`` file :func:`write_dfmf` writes."""
    dt = {2: "<f2", 4: "<f4", 8: "<f8"}[scalar_size]
    names = header.pop("channel_names", tuple("RGB"[: len(U)]) if len(U) <= 3 else tuple(f"c{i}" for i in range(len(U))))
    parts = [b"!DFMF08FCR", encode_header(channel_names=names, **header),
             _sampling(views_rad, lights_rad, width, height), _rotations(rotations)]
    k_max = max(np.shape(u)[1] for u in U)
    parts.append(struct.pack("<Ii", k_max, colour_model) + np.zeros(3 + 9, "<f4").tobytes())
    for u, s in zip(U, SxV):
        u = np.asarray(u, dtype=dt)
        s = np.asarray(s, dtype=dt)
        k = u.shape[1]
        parts.append(struct.pack("<BIII", scalar_size, k, u.shape[0], s.shape[0]))
        parts += [np.ones(k, dt).tobytes(), np.ascontiguousarray(u).tobytes(), np.ascontiguousarray(s).tobytes()]
    return b"".join(parts)


def export_fit_ubo2014(fit, out, *, scalar: str = "half") -> Path:
    """Write a factorized fit (a fit folder or a FitResult) as a DFMF `.btf` file at ``out``.

    Colour model 0, channels R, G, B, one U per channel (the fit's basis,
    the same for each) and S·V its RGB coefficients, stored as ``scalar``
    ("half", 2 bytes, or "float", 4 bytes); the cosine flag is the fit's
    ``cos_included`` and pixels per mm 1 mm / ``pitch_m``, so that
    :func:`.ubo2014.import_ubo2014` gives back the fit's values in the
    fit's convention at the same texel and directions
    (:mod:`btfkit.store.export_fit` has the layout).  A fit that DFMF cannot
    represent (lobes, clusters, values beyond the scalar's range) raises
    DataError before anything is written; the file is written to a
    temporary name, its headers validated by the reader, and renamed, so an
    existing file at ``out`` is replaced only by a complete one.
    """
    from ...store.export_fit import dfmf_factors
    from .ubo2014 import read_ubo2014_layout

    f = dfmf_factors(fit, scalar=scalar)
    data = encode_dfmf(f.U, f.SxV, f.views_rad, f.lights_rad, f.width, f.height, scalar_size=f.scalar_size,
                       colour_model=0, **f.header)
    out = Path(out)
    if out.is_dir():
        raise DataError(f"{out}: is a folder; give the .btf file to write")
    with atomic_path(out) as tmp:
        tmp.write_bytes(data)
        read_ubo2014_layout(tmp)  # the reader's own checks, before the name is taken
    return out


def write_bdi(path, abrdfs, views_rad, lights_rad, *, mask=None, scan_lines: int = 4, rotations=None, **header) -> Path:
    """Write a ``!BDIF06R2!`` file (sparse uncompressed, type 2).

    ``abrdfs`` is (height, width, nV, nL, C), stored as half floats; texels
    where ``mask`` (height, width) is false are not stored.
    """
    a = np.asarray(abrdfs, dtype="<f2")
    H, W, nV, nL, C = a.shape
    mask = np.ones((H, W), bool) if mask is None else np.asarray(mask, bool)
    names = header.pop("channel_names", tuple("RGB"[:C]) if C <= 3 else tuple(f"c{i}" for i in range(C)))
    parts = [b"!BDIF06R2!", encode_header(channel_names=names, **header), _sampling(views_rad, lights_rad, W, H),
             struct.pack("<IB", scan_lines, 2), mask.astype(np.uint8).tobytes(), _rotations(rotations)]
    stored = a[mask]  # row-major texel order
    per_chunk = W * scan_lines
    for j in range(0, len(stored), per_chunk):
        chunk = np.ascontiguousarray(stored[j:j + per_chunk]).tobytes()
        parts += [struct.pack("<I", len(chunk)), chunk]
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"".join(parts))
    return path
