"""The DNG writer: LibRaw (rawpy) and tifffile read back what was written."""

import numpy as np
import pytest
import rawpy
import tifffile

from btfkit.rig.sim.dng import rec709_xyz_to_rgb, write_dng
from btfkit.rig.sim.sensor import SensorModel, expose


@pytest.fixture
def sensor():
    return SensorModel(width=96, height=64)


def noisy_frame(sensor, seed, level=0.2):
    rad = np.full((sensor.height, sensor.width, 3), level)
    rad[:, :8] = 50.0  # a saturated band
    return expose(rad, 0.01, sensor, np.random.default_rng(seed))


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_rawpy_reads_what_was_written(tmp_path, pattern):
    s = SensorModel(width=96, height=64, pattern=pattern)
    frame = noisy_frame(s, 1)
    path = write_dng(tmp_path / "f.dng", frame, s, exposure_s=1 / 125, iso=200, serial="SN42")
    with rawpy.imread(str(path)) as raw:
        assert np.array_equal(raw.raw_image, frame)
        assert np.array_equal(raw.raw_image_visible, frame)
        desc = raw.color_desc.decode()
        letters = [[desc[i] for i in row] for row in raw.raw_pattern]
        assert "".join(letters[0] + letters[1]) == pattern
        assert raw.num_colors == 3
        assert list(raw.black_level_per_channel) == [512] * 4
        assert raw.white_level == 16383
        assert raw.other.iso_speed == 200
        assert raw.other.shutter_speed == pytest.approx(1 / 125, rel=1e-6)  # float32 in LibRaw
        # LibRaw turns ColorMatrix1 into camera → sRGB (``color_matrix``); for a
        # camera whose RGB is Rec.709 that is the identity up to the rounding
        # of the two libraries' sRGB matrices (4 decimals in IEC 61966-2-1).
        assert np.allclose(np.asarray(raw.color_matrix)[:, :3], np.eye(3), atol=3e-4)
        # AsShotNeutral (1, 1, 1): LibRaw's as-shot white balance is neutral.
        assert np.allclose(raw.camera_whitebalance[:3], 1.0)
        # rgb_xyz_matrix is LibRaw's table for cameras it knows; a DNG's
        # ColorMatrix1 does not go there (see processing.raw), so it is 0 here.
        assert not np.any(raw.rgb_xyz_matrix)


def test_tags_as_written(tmp_path, sensor):
    frame = noisy_frame(sensor, 1)
    cm = rec709_xyz_to_rgb()
    path = write_dng(tmp_path / "f.dng", frame, sensor, exposure_s=0.004, iso=100, make="Lab", model="X1", serial="S7")
    with tifffile.TiffFile(path) as tf:
        page = tf.pages.first
        assert page.is_dng and len(tf.pages) == 1
        t = page.tags
        assert t["DNGVersion"].value == b"\x01\x04\x00\x00"
        assert t["PhotometricInterpretation"].value == 32803
        assert t["CFARepeatPatternDim"].value == (2, 2)
        assert bytes(t["CFAPattern"].value) == bytes([0, 1, 1, 2])
        assert t["BlackLevel"].value == 512 and t["WhiteLevel"].value == 16383
        assert t["CalibrationIlluminant1"].value == 21
        assert t["UniqueCameraModel"].value == "Lab X1"
        assert t["CameraSerialNumber"].value == "S7"
        assert t["Make"].value == "Lab" and t["Model"].value == "X1"
        m = np.asarray(t["ColorMatrix1"].value, dtype=float)
        assert np.allclose(m[0::2] / m[1::2], cm.ravel(), atol=5e-7)  # 1e-6 rationals
        n = np.asarray(t["AsShotNeutral"].value, dtype=float)
        assert np.allclose(n[0::2] / n[1::2], 1.0)
        exif = t["ExifTag"].value
        assert exif["ExposureTime"] == (1, 250) and exif["ISOSpeedRatings"] == 100
        assert np.array_equal(page.asarray(), frame)


def test_colour_matrix_maps_d65_white_to_the_neutral():
    # XYZ of D65 (Y = 1) gives camera (1, 1, 1): AsShotNeutral is consistent.
    d65 = np.array([0.95047, 1.0, 1.08883])
    assert np.allclose(rec709_xyz_to_rgb() @ d65, 1.0, atol=2e-4)


def test_same_seed_same_bytes_other_seed_other_noise(tmp_path, sensor):
    a = write_dng(tmp_path / "a.dng", noisy_frame(sensor, 5), sensor, exposure_s=0.01, iso=100)
    b = write_dng(tmp_path / "b.dng", noisy_frame(sensor, 5), sensor, exposure_s=0.01, iso=100)
    c = write_dng(tmp_path / "c.dng", noisy_frame(sensor, 6), sensor, exposure_s=0.01, iso=100)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    with rawpy.imread(str(a)) as ra, rawpy.imread(str(c)) as rc:
        assert not np.array_equal(ra.raw_image, rc.raw_image)


def test_replaces_atomically_and_leaves_no_temporary(tmp_path, sensor):
    path = tmp_path / "f.dng"
    path.write_bytes(b"old")
    write_dng(path, noisy_frame(sensor, 1), sensor, exposure_s=0.01, iso=100)
    assert [p.name for p in tmp_path.iterdir()] == ["f.dng"]
    with rawpy.imread(str(path)) as raw:
        assert raw.raw_image.shape == (64, 96)


def test_bad_arguments_write_nothing(tmp_path, sensor):
    path = tmp_path / "f.dng"
    frame = noisy_frame(sensor, 1)
    with pytest.raises(ValueError):
        write_dng(path, frame.astype(np.int32), sensor, exposure_s=0.01, iso=100)
    with pytest.raises(ValueError):
        write_dng(path, frame[:, :-2], sensor, exposure_s=0.01, iso=100)
    with pytest.raises(ValueError):
        write_dng(path, frame, sensor, exposure_s=0.0, iso=100)
    with pytest.raises(ValueError):
        write_dng(path, frame, sensor, exposure_s=0.01, iso=0)
    assert not any(tmp_path.iterdir())
