"""decode_raw: DNG round trips against the noise model, the real Kodak file,
and damaged files."""

from pathlib import Path

import numpy as np
import pytest
import tifffile

from btfkit.errors import DataError
from btfkit.processing.raw import decode_raw
from btfkit.rig.sim.dng import rec709_xyz_to_rgb, write_dng
from btfkit.rig.sim.sensor import SensorModel, expected_dn, expose

SHARED_RAW = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "raw"
EXPOSURE = 0.01


def radiance_for_dn(sensor, dn):
    """Radiance that gives ``dn`` above black on average at EXPOSURE."""
    return np.asarray(dn, dtype=float) * sensor.gain_e_per_dn / (np.asarray(sensor.sensitivity) * EXPOSURE)


def photosites(full):
    """The four photosites of every 2×2 block: R, G, G, B for RGGB."""
    return full[0::2, 0::2], full[0::2, 1::2], full[1::2, 0::2], full[1::2, 1::2]


def write_frame(tmp_path, sensor, radiance, seed, name="f.dng"):
    frame = expose(radiance, EXPOSURE, sensor, np.random.default_rng(seed))
    return frame, write_dng(tmp_path / name, frame, sensor, exposure_s=EXPOSURE, iso=100)


# ---------------------------------------------------------------- round trips


def test_flat_field_mean_and_variance_match_the_noise_model(tmp_path):
    """Per channel over N half-size pixels: the mean within 4 standard errors
    of expected − black, and the variance within 4 standard errors of the
    model's, where a green value averages two photosites (variance σ²/2)."""
    s = SensorModel(width=320, height=240)
    levels = np.array([2000.0, 6000.0, 11000.0])
    rad = np.broadcast_to(radiance_for_dn(s, levels), (240, 320, 3))
    _, path = write_frame(tmp_path, s, rad, seed=11)
    img = decode_raw(path)
    assert img.rgb.shape == (120, 160, 3) and img.rgb.dtype == np.float32
    assert not img.saturated.any()
    n = 120 * 160
    for c, photosites in zip(range(3), (1, 2, 1)):
        values = img.rgb[..., c].astype(np.float64)
        var = float(s.noise_sigma_dn(levels[c])) ** 2 / photosites
        assert abs(values.mean() - levels[c]) < 4 * np.sqrt(var / n)
        assert abs(values.var(ddof=1) - var) < 4 * var * np.sqrt(2.0 / (n - 1))


def test_gradient_with_saturation_matches_expected_dn(tmp_path):
    """A ramp from 1 % to 130 % of full scale: the standardised residuals
    (decoded − expected)/σ of unsaturated pixels have mean 0 and variance 1
    within 4 standard errors; the saturated flag is set exactly where a
    photosite reached the white level."""
    s = SensorModel(width=320, height=240)
    full = s.white_level - s.black_level
    x = np.arange(320) / 319.0
    y = np.arange(240)[:, None] / 239.0
    dn = full * (0.01 + 1.29 * x) * (0.8 + 0.2 * y)
    rad = radiance_for_dn(s, dn[..., None] * np.array([1.0, 0.7, 0.4]))
    frame, path = write_frame(tmp_path, s, rad, seed=12)
    img = decode_raw(path)

    assert np.array_equal(img.saturated, np.logical_or.reduce(photosites(frame >= s.white_level)))
    e = expected_dn(rad, EXPOSURE, s) - s.black_level
    sigma = s.noise_sigma_dn(e)
    # 6σ below white no photosite of the block can have saturated
    sure_unsat = np.logical_and.reduce(photosites(e + s.black_level + 6 * sigma < s.white_level))
    assert sure_unsat.mean() > 0.4 and not img.saturated[sure_unsat].any()
    assert img.saturated.mean() > 0.1

    r, g1, g2, b = photosites(e)
    vr, vg1, vg2, vb = photosites(sigma**2)
    exp = (r, 0.5 * (g1 + g2), b)
    var = (vr, 0.25 * (vg1 + vg2), vb)  # the green is the mean of two photosites
    ok = ~img.saturated
    for c in range(3):
        z = (img.rgb[..., c][ok] - exp[c][ok]) / np.sqrt(var[c][ok])
        n = z.size
        assert abs(z.mean()) < 4 / np.sqrt(n)
        assert abs(z.var(ddof=1) - 1.0) < 4 * np.sqrt(2.0 / (n - 1))
    assert np.allclose(img.white_dn, s.white_level - s.black_level)


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_every_bayer_layout_lands_in_the_right_channel(tmp_path, pattern):
    s = SensorModel(width=64, height=48, pattern=pattern)
    rad = np.broadcast_to(radiance_for_dn(s, [1000.0, 5000.0, 9000.0]), (48, 64, 3))
    _, path = write_frame(tmp_path, s, rad, seed=1)
    img = decode_raw(path)
    assert np.array_equal(img.pattern, s.cfa)
    means = img.rgb.reshape(-1, 3).mean(axis=0)
    assert np.all(np.abs(means - [1000, 5000, 9000]) < 4 * s.noise_sigma_dn([1000, 5000, 9000]) / np.sqrt(24 * 32))


def test_half_size_pixel_centre_is_at_2j_plus_half(tmp_path):
    """A noise-free plane a + b·x + c·y: the averaged greens of block (i, j)
    sample it exactly at (x, y) = (2j + ½, 2i + ½); red and blue sit half a
    pixel before and after (RGGB)."""
    s = SensorModel(width=64, height=48)
    yy, xx = np.mgrid[0:48, 0:64].astype(float)
    frame = (1000 + 3 * xx + 5 * yy).astype(np.uint16)
    img = decode_raw(write_dng(tmp_path / "ramp.dng", frame, s, exposure_s=EXPOSURE, iso=100))
    i, j = np.mgrid[0:24, 0:32].astype(float)
    plane = lambda x, y: 1000 + 3 * x + 5 * y - s.black_level  # noqa: E731
    assert np.array_equal(img.rgb[..., 1], plane(2 * j + 0.5, 2 * i + 0.5).astype(np.float32))
    assert np.array_equal(img.rgb[..., 0], plane(2 * j, 2 * i).astype(np.float32))
    assert np.array_equal(img.rgb[..., 2], plane(2 * j + 1, 2 * i + 1).astype(np.float32))


def test_black_pixels_stay_unbiased_below_zero(tmp_path):
    s = SensorModel(width=64, height=48)
    frame = np.full((48, 64), s.black_level, np.uint16)
    frame[::2] -= 3  # photosites below black by read noise
    img = decode_raw(write_dng(tmp_path / "dark.dng", frame, s, exposure_s=EXPOSURE, iso=100))
    assert img.rgb[..., 0].min() == -3.0 and img.rgb[..., 2].max() == 0.0
    assert np.all(img.rgb[..., 1] == -1.5)


def test_colour_metadata_of_a_sim_dng(tmp_path):
    s = SensorModel(width=64, height=48)
    _, path = write_frame(tmp_path, s, np.full((48, 64, 3), 0.1), seed=1)
    img = decode_raw(path)
    assert img.colour_desc == "RGBG"
    assert np.allclose(img.rgb_xyz_matrix, rec709_xyz_to_rgb(), atol=5e-7)  # 1e-6 rationals
    assert img.exposure_s == pytest.approx(EXPOSURE, rel=1e-6)
    assert img.iso == 100
    assert img.path == path


# ---------------------------------------------------------------- a real file


def test_real_kodak_dc50():
    path = SHARED_RAW / "kodak_dc50.kdc"
    if not path.exists():
        pytest.skip(f"shared test data not found at {path} (see ../shared/data/README.md)")
    import rawpy

    img = decode_raw(path)
    assert img.rgb.shape == (256, 384, 3)
    assert img.rgb_xyz_matrix is None  # no colour matrix in the file
    assert np.allclose(img.white_dn, 16383)
    assert img.colour_desc == "RGBG" and img.pattern.tolist() == [[1, 0], [2, 1]]  # GRBG
    with rawpy.imread(str(path)) as raw:
        full = raw.raw_image_visible.astype(np.float32)
    # GRBG: R at (even row, odd col), B at (odd, even), greens on the diagonal.
    assert np.array_equal(img.rgb[..., 0], full[0::2, 1::2])
    assert np.array_equal(img.rgb[..., 2], full[1::2, 0::2])
    assert np.array_equal(img.rgb[..., 1], 0.5 * (full[0::2, 0::2] + full[1::2, 1::2]))
    sat = full >= 16383
    assert np.array_equal(img.saturated, sat[0::2, 0::2] | sat[0::2, 1::2] | sat[1::2, 0::2] | sat[1::2, 1::2])


# ---------------------------------------------------------------- bad input


@pytest.fixture
def good_dng(tmp_path):
    s = SensorModel(width=96, height=64)
    _, path = write_frame(tmp_path, s, np.full((64, 96, 3), 0.1), seed=2, name="good.dng")
    return path


def expect_data_error(path, *words):
    with pytest.raises(DataError) as e:
        decode_raw(path)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg
    for w in words:
        assert w in msg
    return msg


def test_missing_file_and_folder(tmp_path):
    expect_data_error(tmp_path / "nope.dng", "no such file")
    expect_data_error(tmp_path, "not a regular file")


def test_empty_file(tmp_path):
    p = tmp_path / "empty.dng"
    p.write_bytes(b"")
    expect_data_error(p, "empty")


@pytest.mark.parametrize("keep", [0.999, 0.5, 0.01])
def test_truncated_dng_names_where_it_ends(tmp_path, good_dng, keep):
    data = good_dng.read_bytes()
    p = tmp_path / "cut.dng"
    p.write_bytes(data[: int(len(data) * keep)])
    expect_data_error(p, "past the end of the file", f"{p.stat().st_size} bytes")


def test_corrupt_bytes(tmp_path, good_dng):
    rng = np.random.default_rng(0)
    p = tmp_path / "noise.dng"
    p.write_bytes(rng.bytes(20000))
    expect_data_error(p, "not a raw file")
    data = bytearray(good_dng.read_bytes())
    data[8:200] = rng.bytes(192)  # the IFD
    p = tmp_path / "bad_ifd.dng"
    p.write_bytes(bytes(data))
    expect_data_error(p)
    data = bytearray(good_dng.read_bytes())
    data[0:4] = b"\x00\x01\x02\x03"  # the TIFF header
    p = tmp_path / "bad_header.dng"
    p.write_bytes(bytes(data))
    expect_data_error(p, "not a raw file")


def test_text_and_plain_tiff_are_not_raw(tmp_path):
    p = tmp_path / "notes.dng"
    p.write_text("not an image\n" * 100)
    expect_data_error(p, "not a raw file")
    p = tmp_path / "grey.tif"
    tifffile.imwrite(p, np.zeros((64, 64), np.uint16))
    expect_data_error(p, "plain TIFF")


def test_non_bayer_dng_is_refused(tmp_path):
    p = tmp_path / "linear.dng"
    tifffile.imwrite(
        p, np.full((64, 64, 3), 1000, np.uint16), photometric=34892,
        extratags=[(50706, "B", 4, (1, 4, 0, 0), True), (50717, "I", 1, 16383, True)],
    )
    expect_data_error(p, "not a Bayer")
