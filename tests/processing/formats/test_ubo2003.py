"""UBO2003 import: JPEG round trips against the source codes, directions from
the names, and malformed archives."""

import tracemalloc
import zipfile

import colour
import cv2
import numpy as np
import pytest

from btfkit.errors import FormatError
from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.processing.formats.ubo2003 import import_ubo2003, parse_ubo2003_name, write_ubo2003
from btfkit.store.cube import MASK_SATURATED, open_cube, write_cube



def leftovers(folder, out):
    """Anything an import left beside ``out`` (temporary or staging folders)."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{out.name}."))

# JFIF YCbCr → RGB (ITU-T T.871 §7), the conversion of the decoder.
YCC_TO_RGB = np.array([[1.0, 0.0, 1.402], [1.0, -0.344136, -0.714136], [1.0, 1.772, 0.0]])


def dct_basis():
    """Orthonormal 8-point DCT-II basis b[u, x] (ITU-T T.81 A.3.3)."""
    u, x = np.arange(8)[:, None], np.arange(8)[None, :]
    c = np.where(u == 0, np.sqrt(0.5), 1.0)
    return 0.5 * c * np.cos((2 * x + 1) * u * np.pi / 16)


def jpeg_q100_error_model():
    """Per RGB channel: (worst-case |error|, predicted RMS error) in 8-bit
    levels for baseline JPEG at quality 100 with 4:4:4 chroma.

    At quality 100 the IJG tables scale to 1 everywhere, so every DCT
    coefficient is off by at most 1/2.  Worst case per YCbCr sample:
    ½·max Σ_uv |b_u(x) b_v(y)| from quantisation, plus ½ for the colour
    conversion's rounding and 1 for the IDCT (IEEE 1180 peak error, output
    rounding included); then through |YCbCr→RGB| plus ½ for the final
    rounding.  RMS: quantisation errors uniform in ±½ (variance 1/12 each,
    preserved by the orthonormal DCT) plus two roundings of 1/12 each per
    YCbCr sample, propagated through the matrix, plus the final 1/12.
    """
    s = np.abs(dct_basis()).sum(axis=0).max()
    worst_ycc = 0.5 * s * s + 0.5 + 1.0
    worst = np.abs(YCC_TO_RGB).sum(axis=1) * worst_ycc + 0.5
    var_ycc = 3.0 / 12.0
    rms = np.sqrt((YCC_TO_RGB**2).sum(axis=1) * var_ycc + 1.0 / 12.0)
    return worst, rms


def codes_of(cube):
    """The cube's linear values back as sRGB code values (IEC 61966-2-1 OETF)."""
    return colour.models.eotf_inverse_sRGB(np.asarray(cube.data[...], dtype=np.float64)) * 255.0


# ------------------------------------------------------------------ names


@pytest.mark.parametrize(
    "name, angles",
    [
        ("UBO2003/MANYFILES/tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg", (0, 0, 30, 30)),
        ("WoolPKNT256_00084_tl015_pl000_tv015_pv120.jpg", (15, 0, 15, 120)),
        ("x tl010 pl340 tv075 pv345.JPG", (10, 340, 75, 345)),
        ("a_tl023.5_pl007.5_tv011_pv360.jpeg", (23.5, 7.5, 11, 0)),
    ],
)
def test_names_parse_from_the_end(name, angles):
    assert parse_ubo2003_name(name) == tuple(float(a) for a in angles)


@pytest.mark.parametrize("name", ["foo.jpg", "tl015 pl060 tv000.jpg", "x tl015 pl060 tv000 pv000.png", "x tl095 pl0 tv0 pv0.jpg"])
def test_bad_names_are_refused_with_the_name(name):
    with pytest.raises(FormatError, match="not a UBO2003 image name|out of range") as e:
        parse_ubo2003_name(name)
    assert name in str(e.value) and "\n" not in str(e.value)


# ------------------------------------------------------------ round trips


def assert_within_jpeg_bound(cube, codes):
    """cube[v, l] against the image written for (v, l), per channel: the
    worst error and the RMS error within :func:`jpeg_q100_error_model`."""
    assert not np.asarray(cube.mask[...]).any()  # no code reached 255
    err = codes_of(cube) - codes
    worst, rms = jpeg_q100_error_model()
    for c in range(3):
        e = err[..., c]
        assert np.abs(e).max() <= worst[c], (c, np.abs(e).max(), worst[c])
        assert np.sqrt(np.mean(e**2)) <= rms[c], (c, np.sqrt(np.mean(e**2)), rms[c])


def test_zip_round_trip_within_the_jpeg_quantisation_bound(ubo2003_zip, bonn81_codes, tmp_path):
    """81 × 81 directions at 8 × 8 texels from a zip file."""
    cube = import_ubo2003(ubo2003_zip, tmp_path / "c.zarr", tile=4)
    assert cube.shape == (81, 81, 8, 8, 3) and cube.data.chunks == (81, 81, 4, 4, 3)
    assert cube.cos_included and cube.attrs["working_space"] == "sRGB"
    assert_within_jpeg_bound(cube, bonn81_codes)
    # directions: those of the names, which are the Bonn 81 (float32 rounding)
    b = bonn81()
    np.testing.assert_allclose(cube.view_dirs[:, 3, 5], b.vectors, atol=1e-7)
    np.testing.assert_allclose(cube.light_dirs[:, 0, 0], b.vectors, atol=1e-7)
    assert np.ptp(cube.view_dirs, axis=(1, 2)).max() == 0.0  # the same for every texel
    np.testing.assert_allclose(np.asarray(cube.attrs["view_theta_phi_deg"]),
                               np.rad2deg(np.stack([b.theta, b.phi], -1)), atol=1e-6)
    assert cube.attrs["view_ids"][1] == "tv015_pv000" and cube.attrs["light_ids"][80] == "tl075_pl345"
    assert leftovers(tmp_path, tmp_path / "c.zarr") == []


def test_folder_round_trip_with_angles_not_in_a_table(tmp_path):
    """A folder (underscore names, per-view subfolders) whose light ring sits
    at θ = 10° (as in one public archive): the directions are those of the
    names, ordered ring by ring, φ ascending."""
    views = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 120.0], [15.0, 240.0]])
    lights = np.array([[10.0, 90.0], [10.0, 270.0], [0.0, 0.0]])  # not in ring order on purpose
    codes = np.random.default_rng(9).integers(1, 251, size=(4, 3, 8, 8, 3), dtype=np.uint8)
    folder = write_ubo2003(tmp_path / "Wool", codes, views, lights, sep="_", prefix="WoolPKNT256")
    assert (folder / "tv015_pv120").is_dir()
    cube = import_ubo2003(folder, tmp_path / "c.zarr")
    order = [2, 0, 1]  # lights sorted (θ, φ)
    assert_within_jpeg_bound(cube, codes[:, order])
    th, ph = np.deg2rad(lights[order]).T
    np.testing.assert_allclose(cube.light_dirs[:, 4, 4], spherical_to_vector(th, ph), atol=1e-7)


def test_streaming_one_tile_at_a_time_gives_the_same_cube(small_zip, tmp_path):
    """A memory budget below one tile forces one-tile staging blocks; the
    cube is identical to the one built with the whole texture in one block."""
    a = import_ubo2003(small_zip, tmp_path / "a.zarr", tile=3)
    b = import_ubo2003(small_zip, tmp_path / "b.zarr", tile=3, memory_bytes=1)
    assert a.data.chunks == (7, 7, 3, 3, 3)
    np.testing.assert_array_equal(np.asarray(a.data[...]), np.asarray(b.data[...]))
    np.testing.assert_array_equal(np.asarray(a.mask[...]), np.asarray(b.mask[...]))


def test_saturated_and_black_images(tmp_path, small_set):
    """Code 255 in any channel is masked saturated with value 0; code 0 is a
    valid value 0 (the EOTF of 0)."""
    codes = np.full((7, 7, 8, 8, 3), 128, np.uint8)
    codes[2, 3] = 255
    codes[4, 1] = 0
    write_ubo2003(tmp_path / "s.zip", codes, small_set, small_set, as_zip=True)
    cube = import_ubo2003(tmp_path / "s.zip", tmp_path / "s.zarr")
    data, mask = np.asarray(cube.data[...]), np.asarray(cube.mask[...])
    assert np.all(mask[2, 3] == MASK_SATURATED) and np.all(data[2, 3] == 0)
    assert np.all(mask[4, 1] == 0) and np.all(data[4, 1] == 0)
    other = np.ones((7, 7), bool)
    other[2, 3] = other[4, 1] = False
    assert not mask[other].any()
    # a flat grey block is exact in JPEG (DC only, step 1): 128 → EOTF(128/255)
    np.testing.assert_allclose(data[other], colour.models.eotf_sRGB(128 / 255), rtol=1e-6)


# ------------------------------------------------------------- bad input


def rewrite_zip(src, dst, drop=None, add=None, replace=None):
    """Copy a zip, dropping the member ending ``drop``, adding (name, bytes),
    or replacing (suffix, bytes)."""
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for info in zi.infolist():
            if drop and info.filename.endswith(drop):
                continue
            data = zi.read(info)
            if replace and info.filename.endswith(replace[0]):
                data = replace[1]
            zo.writestr(info.filename, data)
        if add:
            zo.writestr(*add)
    return dst


@pytest.fixture
def small_zip(tmp_path, small_set):
    codes = np.random.default_rng(5).integers(0, 256, size=(7, 7, 8, 8, 3), dtype=np.uint8)
    return write_ubo2003(tmp_path / "small.zip", codes, small_set, small_set, as_zip=True)


def expect_refused(src, tmp_path, *needles):
    out = tmp_path / "out.zarr"
    with pytest.raises(FormatError) as e:
        import_ubo2003(src, out)
    msg = str(e.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, msg
    assert not out.exists() and leftovers(tmp_path, out) == []
    return msg


def test_missing_image_is_named(small_zip, tmp_path):
    z = rewrite_zip(small_zip, tmp_path / "m.zip", drop="tl015 pl060 tv015 pv120.jpg")
    expect_refused(z, tmp_path, "m.zip", "1 of 49 images missing", "tl015 pl060 tv015 pv120.jpg")


def test_duplicate_image_names_both_files(small_zip, tmp_path):
    with zipfile.ZipFile(small_zip) as z:
        first = z.namelist()[0]
        data = z.read(first)
    d = rewrite_zip(small_zip, tmp_path / "d.zip", add=("copy/99999 tl000 pl000 tv000 pv000.jpg", data))
    expect_refused(d, tmp_path, "duplicate", "99999 tl000 pl000 tv000 pv000.jpg", first)


def test_unparsable_name_and_path_tricks(small_zip, tmp_path):
    u = rewrite_zip(small_zip, tmp_path / "u.zip", add=("extra/readme.jpg", b"x"))
    expect_refused(u, tmp_path, "readme.jpg", "not a UBO2003 image name")
    t = rewrite_zip(small_zip, tmp_path / "t.zip", add=("../../evil tl000 pl000 tv000 pv000.jpg", b"x"))
    expect_refused(t, tmp_path, "'..' path")


def test_image_sizes_that_disagree(small_zip, tmp_path):
    _, small = cv2.imencode(".jpg", np.zeros((6, 8, 3), np.uint8))
    s = rewrite_zip(small_zip, tmp_path / "s.zip", replace=("tl015 pl300 tv015 pv060.jpg", small.tobytes()))
    expect_refused(s, tmp_path, "tl015 pl300 tv015 pv060.jpg", "8×6", "8×8")


def test_corrupt_jpeg_keeps_the_previous_cube(small_zip, tmp_path):
    """A JPEG cut short is named; a cube already at the output path survives."""
    out = tmp_path / "out.zarr"
    old = np.ones((1, 1, 2, 2, 3), np.float32)
    write_cube(out, old, np.zeros((1, 1, 2, 2), np.uint8), np.zeros((1, 2, 2, 3), np.float32),
               np.zeros((1, 2, 2, 3), np.float32), {"working_space": "sRGB", "cos_included": True})
    with zipfile.ZipFile(small_zip) as z:
        name = [n for n in z.namelist() if n.endswith("tl015 pl000 tv015 pv180.jpg")][0]
        data = z.read(name)
    c = rewrite_zip(small_zip, tmp_path / "c.zip", replace=(name, data[: len(data) // 3]))
    with pytest.raises(FormatError, match="tl015 pl000 tv015 pv180.jpg"):
        import_ubo2003(c, out)
    np.testing.assert_array_equal(np.asarray(open_cube(out).data[...]), old)
    assert leftovers(tmp_path, out) == []
    (tmp_path / "sub").mkdir()
    not_zip = tmp_path / "sub" / "n.zip"
    not_zip.write_bytes(b"PK\x03\x04 not really")
    expect_refused(not_zip, tmp_path / "sub", "n.zip", "zip")


def test_folder_symlink_out_of_the_folder_is_refused(tmp_path, small_set):
    codes = np.zeros((7, 7, 8, 8, 3), np.uint8)
    folder = write_ubo2003(tmp_path / "f", codes, small_set, small_set)
    victim = next(folder.rglob("*.jpg"))
    outside = tmp_path / "outside.jpg"
    victim.rename(outside)
    victim.symlink_to(outside)
    expect_refused(folder, tmp_path, victim.name, "links outside")


def test_macos_metadata_entries_are_skipped(small_zip, tmp_path):
    z = rewrite_zip(small_zip, tmp_path / "mac.zip",
                    add=("__MACOSX/tv000_pv000/._sample 00000 tl000 pl000 tv000 pv000.jpg", b"\0\5\26\7"))
    assert import_ubo2003(z, tmp_path / "c.zarr").shape == (7, 7, 8, 8, 3)


def test_frame_header_claiming_a_huge_image_is_refused_before_decoding(small_zip, tmp_path):
    """The first image's SOF0 says 65535 × 65535 (12 GB decoded): refused from
    the header, with a traced peak allocation far below one such image."""
    with zipfile.ZipFile(small_zip) as z:
        name = [n for n in z.namelist() if n.endswith("tl000 pl000 tv000 pv000.jpg")][0]
        data = bytearray(z.read(name))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = b"\xff\xff\xff\xff"
    bomb = rewrite_zip(small_zip, tmp_path / "bomb.zip", replace=(name, bytes(data)))
    tracemalloc.start()
    try:
        expect_refused(bomb, tmp_path, "tl000 pl000 tv000 pv000.jpg", "65535×65535")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, peak
