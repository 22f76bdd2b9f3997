"""UBO2014 `.btf` import: DFMF and BDI round trips with known content, and
corrupt, truncated and hostile files."""

import os
import struct
import tracemalloc

import numpy as np
import pytest

from btfkit.errors import FormatError
from btfkit.geometry import spherical_to_vector
from btfkit.processing.formats import detect_format, import_source
from btfkit.processing.formats.ubo2014 import DRR_EPS, YUV_TO_RGB, import_ubo2014, read_ubo2014_layout
from btfkit.processing.formats.ubo2014_write import write_bdi, write_dfmf
from btfkit.store.cube import MASK_INVALID, MASK_UNSEEN, open_cube, write_cube

# nV ≠ nL and W ≠ H so that a swapped index shows
NV, NL, W, H = 5, 7, 6, 4
EPS32 = 2.0**-24  # float32 unit roundoff


def leftovers(folder, out):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{out.name}."))


@pytest.fixture
def sampling():
    rng = np.random.default_rng(14)
    views = np.stack([rng.uniform(0, np.deg2rad(75), NV), rng.uniform(-np.pi, np.pi, NV)], -1)
    lights = np.stack([rng.uniform(0, np.deg2rad(75), NL), rng.uniform(-np.pi, np.pi, NL)], -1)
    return views, lights


def low_rank(rng, k, dtype):
    """(U, SxV) per channel, already rounded to the file's scalar type."""
    U = [rng.normal(size=(NV * NL, k)).astype(dtype) for _ in range(3)]
    S = [rng.normal(size=(W * H, k)).astype(dtype) for _ in range(3)]
    return U, S


def as_cube_order(chans):
    """[(nV·nL, W·H)] × C → (nV, nL, H, W, C) with lv = v·nL + l, xy = y·W + x."""
    return np.stack(chans, -1).reshape(NV, NL, H, W, -1)


# ------------------------------------------------------------ round trips


@pytest.mark.parametrize("scalar_size, dtype", [(2, np.float16), (4, np.float32)])
def test_dfmf_low_rank_exact_to_float_precision(tmp_path, sampling, scalar_size, dtype):
    """value = Σ_k U[lv, k] SxV[xy, k] computed from the stored scalars: the
    cube holds it rounded once to float32 (|error| ≤ u·|value| plus the
    float64 sum's k·2⁻⁵³·Σ|terms|)."""
    views, lights = sampling
    U, S = low_rank(np.random.default_rng(1), 4, dtype)
    f = write_dfmf(tmp_path / "m_W6xH4_L7xV5.btf", U, S, views, lights, W, H, scalar_size=scalar_size,
                   cosine_flag=1, pixels_per_mm=20.0)
    cube = import_ubo2014(f, tmp_path / "c.zarr", tile=4)
    assert cube.shape == (NV, NL, H, W, 3) and cube.data.chunks == (NV, NL, 4, 4, 3)
    expect = as_cube_order([u.astype(np.float64) @ s.astype(np.float64).T for u, s in zip(U, S)])
    scale = as_cube_order([np.abs(u.astype(np.float64)) @ np.abs(s.astype(np.float64)).T for u, s in zip(U, S)])
    got = np.asarray(cube.data[...], dtype=np.float64)
    assert np.all(np.abs(got - expect) <= EPS32 * np.abs(expect) + 4 * 2.0**-53 * scale + 1e-45)
    assert not np.asarray(cube.mask[...]).any()
    # directions: the sampling block's angles (float32 in the file)
    v32, l32 = views.astype(np.float32).astype(np.float64), lights.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(cube.view_dirs[:, 2, 3], spherical_to_vector(v32[:, 0], v32[:, 1]), atol=1e-7)
    np.testing.assert_allclose(cube.light_dirs[:, 0, 5], spherical_to_vector(l32[:, 0], l32[:, 1]), atol=1e-7)
    assert cube.cos_included  # the header's cosine flag
    assert cube.attrs["pitch_m"] == pytest.approx(1e-3 / 20.0)
    assert cube.attrs["source_format"].startswith("UBO2014 DFMF")


@pytest.mark.parametrize("model", [1, 11])
def test_dfmf_colour_models_give_back_rgb(tmp_path, sampling, model):
    """Known RGB → the decorrelated channels of colour model 1 (YUV) or 11
    (c0 = ln(Y + ε), c1 = U/(Y + ε), c2 = V/(Y + ε)), stored exactly as a
    full-rank factorisation (U = the matrix, SxV = identity) in float32 →
    the import gives the RGB back.  Bound: each stored value carries a
    relative float32 rounding u = 2⁻²⁴; through exp and the products this is
    a relative error ≤ (|c0| + 2)·u on Y, U, V, then |YUV→RGB| and the final
    float32 rounding."""
    views, lights = sampling
    rng = np.random.default_rng(3)
    rgb = rng.uniform(0.01, 2.0, size=(NV * NL, W * H, 3))
    yuv = rgb @ np.linalg.inv(YUV_TO_RGB).T
    if model == 1:
        chans = [yuv[..., c] for c in range(3)]
        rel = np.full(yuv.shape[:2], 2.0)
    else:
        y = yuv[..., 0] + DRR_EPS
        chans = [np.log(y), yuv[..., 1] / y, yuv[..., 2] / y]
        rel = np.abs(chans[0]) + 2.0
    U = [c.astype(np.float32) for c in chans]
    S = [np.eye(W * H, dtype=np.float32)] * 3
    f = write_dfmf(tmp_path / "c.btf", U, S, views, lights, W, H, scalar_size=4, colour_model=model)
    got = np.asarray(import_ubo2014(f, tmp_path / "c.zarr").data[...], dtype=np.float64)
    bound = (np.abs(yuv) * (rel * EPS32)[..., None]) @ np.abs(YUV_TO_RGB).T + EPS32 * np.abs(rgb) + 1e-12
    assert np.all(np.abs(got - as_cube_order([rgb[..., c] for c in range(3)])) <= as_cube_order(
        [bound[..., c] for c in range(3)]))


@pytest.mark.parametrize("scan_lines", [1, 3])
def test_bdi_round_trip_exact_with_sparse_mask(tmp_path, sampling, scan_lines):
    """Half-float ABRDFs come back exactly; texels the mask leaves out are
    masked unseen (value 0); chunks of ``scan_lines`` × W stored ABRDFs split
    rows where the mask is sparse; NaN/inf are masked invalid."""
    views, lights = sampling
    rng = np.random.default_rng(4)
    abrdfs = rng.normal(size=(H, W, NV, NL, 3)).astype(np.float16)
    abrdfs[1, 2, 3, 4, 0] = np.inf
    abrdfs[2, 5, 0, 6, 2] = np.nan
    mask = rng.random((H, W)) > 0.35
    mask[1, 2] = mask[2, 5] = True
    f = write_bdi(tmp_path / "b.btf", abrdfs, views, lights, mask=mask, scan_lines=scan_lines, version=2, cosine_flag=0)
    cube = import_ubo2014(f, tmp_path / "b.zarr", tile=4)
    data, m = np.asarray(cube.data[...]), np.asarray(cube.mask[...])
    expect = np.moveaxis(abrdfs.astype(np.float32), (0, 1), (2, 3))  # (nV, nL, H, W, C)
    bad = ~np.isfinite(expect).all(-1)
    valid = mask[None, None] & ~bad
    np.testing.assert_array_equal(data[valid], expect[valid])
    assert np.all(m[:, :, ~mask] == MASK_UNSEEN) and np.all(data[:, :, ~mask] == 0)
    assert m[3, 4, 1, 2] == MASK_INVALID and m[0, 6, 2, 5] == MASK_INVALID and data[3, 4, 1, 2].tolist() == [0, 0, 0]
    assert np.count_nonzero(m[:, :, mask]) == 2
    assert not cube.cos_included
    np.testing.assert_allclose(cube.view_dirs[:, 0, 0], spherical_to_vector(*views.astype(np.float32).T), atol=1e-7)


def test_format_detection(tmp_path, sampling):
    views, lights = sampling
    U, S = low_rank(np.random.default_rng(0), 2, np.float32)
    f = write_dfmf(tmp_path / "a.btf", U, S, views, lights, W, H)
    assert detect_format(f) == "ubo2014" and detect_format(tmp_path) == "ubo2003"
    assert import_source(f, tmp_path / "a.zarr").shape == (NV, NL, H, W, 3)
    (tmp_path / "x.bin").write_bytes(b"hello world")
    with pytest.raises(FormatError, match="x.bin: neither"):
        detect_format(tmp_path / "x.bin")


# ------------------------------------------------------------- bad input


@pytest.fixture
def dfmf_file(tmp_path, sampling):
    views, lights = sampling
    U, S = low_rank(np.random.default_rng(2), 3, np.float16)
    return write_dfmf(tmp_path / "good.btf", U, S, views, lights, W, H, scalar_size=2, xml="<m/>",
                      rotations=np.eye(3)[None].repeat(2, 0))


@pytest.fixture
def bdi_file(tmp_path, sampling):
    views, lights = sampling
    a = np.random.default_rng(3).normal(size=(H, W, NV, NL, 3))
    return write_bdi(tmp_path / "good_bdi.btf", a, views, lights, mask=np.arange(W * H).reshape(H, W) % 3 > 0,
                     scan_lines=2)


def refused(path, out, *needles):
    with pytest.raises(FormatError) as e:
        import_ubo2014(path, out)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    for n in needles:
        assert n in msg, msg
    assert not out.exists()
    return msg


@pytest.mark.parametrize("which", ["dfmf_file", "bdi_file"])
def test_truncated_at_every_offset(which, request, tmp_path):
    """Prefixes of a valid file (every length through the headers, every 7th
    byte and the last one through the data) are refused with a FormatError
    that names the file and a byte offset, and nothing is written."""
    good = request.getfixturevalue(which)
    data = good.read_bytes()
    lay = read_ubo2014_layout(good)
    data_start = lay.chunk_begin + 4 if lay.variant == "BDI" else lay.channels[0].u_offset
    lengths = sorted(set(range(data_start)) | set(range(data_start, len(data), 7)) | {len(data) - 1})
    cut = tmp_path / "cut.btf"
    out = tmp_path / "cut.zarr"
    cut.write_bytes(data)
    for n in reversed(lengths):  # shrink one file in place (cheaper than rewriting it)
        os.truncate(cut, n)
        msg = refused(cut, out)
        assert "byte" in msg or "unknown signature" in msg, (n, msg)
    assert leftovers(tmp_path, out) == []


def patched(src, dst, offset, fmt, value):
    b = bytearray(src.read_bytes())
    struct.pack_into("<" + fmt, b, offset, value)
    dst.write_bytes(bytes(b))
    return dst


DFMF_LIES = [
    # (field, struct format, value, words the message must contain)
    ("header size", "I", 10**9, ["header (size 1000000000)", "needs"]),
    ("header size", "I", 300, ["header size", "says 300 bytes"]),
    ("header version", "I", 9, ["header version", "is 9"]),
    ("XML length", "I", 10**9, ["XML", "1000000000"]),
    ("channel count", "I", 10**9, ["channel count", "1000000000"]),
    ("view count", "I", 10**9, ["sampling of 1000000000 views", "needs"]),
    ("light count", "I", 10**9, ["1000000000 lights", "needs"]),
    ("width", "I", 10**6, ["channel 0 cols", "width × height"]),
    ("rotation count", "I", 10**9, ["1000000000 rotation matrices", "needs"]),
    ("channel 0 component count", "I", 10**9, ["channel 0 component count", "1000000000"]),
    ("channel 0 rows", "I", 10**9, ["channel 0 rows", "views × lights = 35"]),
    ("channel 1 scalar size", "B", 3, ["channel 1 scalar size", "is 3"]),
    ("colour model", "i", 7, ["colour model", "7 is not supported"]),
]


@pytest.mark.parametrize("field, fmt, value, words", DFMF_LIES, ids=[f"{f}={v}" for f, _, v, _ in DFMF_LIES])
def test_lying_dfmf_header_fails_fast_naming_field_and_offset(dfmf_file, tmp_path, field, fmt, value, words):
    """A header field that lies is refused naming the field and a byte
    offset, before anything large is allocated (peak traced allocation
    below 1 MiB, while the counts claim gigabytes)."""
    at = read_ubo2014_layout(dfmf_file).offsets[field]
    bad = patched(dfmf_file, tmp_path / "bad.btf", at, fmt, value)
    tracemalloc.start()
    try:
        msg = refused(bad, tmp_path / "bad.zarr", *words)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "at byte " in msg
    assert peak < 1 << 20, peak


def test_global_component_count_cannot_license_a_huge_channel(dfmf_file, tmp_path):
    lay = read_ubo2014_layout(dfmf_file)
    bad = patched(dfmf_file, tmp_path / "b1.btf", lay.offsets["component count"], "I", 10**9)
    bad = patched(bad, tmp_path / "b2.btf", lay.offsets["channel 0 component count"], "I", 10**9)
    refused(bad, tmp_path / "o.zarr", "channel 0 matrices", "needs")


BDI_LIES = [
    ("scan lines per chunk", "I", 0, ["scan lines per chunk", "is 0"]),
    ("compression", "B", 1, ["bzip2", "not supported"]),
    ("compression", "B", 7, ["compression", "is 7"]),
    ("width", "I", 10**6, ["texel mask", "needs"]),
]


@pytest.mark.parametrize("field, fmt, value, words", BDI_LIES, ids=[f"{f}={v}" for f, _, v, _ in BDI_LIES])
def test_lying_bdi_header(bdi_file, tmp_path, field, fmt, value, words):
    at = read_ubo2014_layout(bdi_file).offsets[field]
    msg = refused(patched(bdi_file, tmp_path / "bad.btf", at, fmt, value), tmp_path / "bad.zarr", *words)
    assert "at byte " in msg


def test_bdi_chunk_size_that_lies(bdi_file, tmp_path):
    lay = read_ubo2014_layout(bdi_file)
    msg = refused(patched(bdi_file, tmp_path / "bad.btf", lay.chunk_begin, "I", 12), tmp_path / "o.zarr",
                  "chunk 0 byte count", "is 12")
    assert f"at byte {lay.chunk_begin}" in msg


def test_signatures_and_trailing_bytes(dfmf_file, tmp_path):
    """Unknown signatures, the variants not decoded here and bytes after the
    data are each refused with their own message."""
    data = dfmf_file.read_bytes()
    (tmp_path / "u.btf").write_bytes(b"!XYZ" + data[4:])
    refused(tmp_path / "u.btf", tmp_path / "o.zarr", "unknown signature", "byte 0")
    for sig in (b"!FMF12FCER", b"!FMF06FC", b"!PVF06FCR"):
        (tmp_path / "f.btf").write_bytes(sig + data[10:])
        refused(tmp_path / "f.btf", tmp_path / "o.zarr", sig.decode(), "not supported")
    (tmp_path / "t.btf").write_bytes(data + b"\0\0\0")
    refused(tmp_path / "t.btf", tmp_path / "o.zarr", "3 unexpected bytes", f"at byte {len(data)}")
    refused(tmp_path / "missing.btf", tmp_path / "o.zarr", "no such file")


def test_failed_import_keeps_the_previous_cube(dfmf_file, tmp_path):
    out = tmp_path / "c.zarr"
    old = np.full((1, 1, 2, 2, 3), 7.0, np.float32)
    write_cube(out, old, np.zeros((1, 1, 2, 2), np.uint8), np.zeros((1, 2, 2, 3), np.float32),
               np.zeros((1, 2, 2, 3), np.float32), {"working_space": "sRGB", "cos_included": True})
    (tmp_path / "cut.btf").write_bytes(dfmf_file.read_bytes()[:-1])
    with pytest.raises(FormatError):
        import_ubo2014(tmp_path / "cut.btf", out)
    np.testing.assert_array_equal(np.asarray(open_cube(out).data[...]), old)
    assert leftovers(tmp_path, out) == []
