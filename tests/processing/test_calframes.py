"""Dark frames and flat fields against a synthetic sensor with a fixed dark
pattern and cos⁴ vignetting (DNGs written with the simulator's writer)."""

import numpy as np
import pytest

from btfkit.errors import DataError
from btfkit.processing.calframes import load_calibration_frames
from btfkit.processing.raw import decode_raw
from btfkit.rig.sim.dng import write_dng
from btfkit.rig.sim.sensor import SensorModel, expose

W, H, T = 96, 64, 0.01
SENSOR = SensorModel(width=W, height=H)


def _vignetting():
    """cos⁴ of the off-axis angle for a lens with f = 60 px (corners at ≈ 0.44)."""
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = (xx - (W - 1) / 2) ** 2 + (yy - (H - 1) / 2) ** 2
    return (60.0**2 / (60.0**2 + r2)) ** 2


def _dark_pattern():
    """Fixed dark signal (DN): a ramp plus hot photosites."""
    yy, xx = np.mgrid[0:H, 0:W]
    p = 30.0 * xx / W
    p[::7, ::11] += 400
    return p


def _frames(tmp_path, name, level_dn, n, seed, vignette=True):
    """n frames of a uniform scene at ``level_dn`` (DN above black at the
    centre) with the dark pattern added."""
    rad = np.full((H, W, 3), level_dn * SENSOR.gain_e_per_dn / (SENSOR.sensitivity[0] * T))
    if vignette:
        rad = rad * _vignetting()[..., None]
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        raw = expose(rad, T, SENSOR, rng).astype(np.float64) + np.rint(_dark_pattern())
        paths.append(write_dng(tmp_path / f"{name}{i}.dng", raw.astype(np.uint16), SENSOR, exposure_s=T, iso=100))
    return paths


def test_dark_and_flat_correction_restore_a_uniform_image(tmp_path):
    """After (raw − dark)/flat every image region has the centre's mean
    within 5 standard errors (the errors of region means add the dark's and
    the flat's noise), where uncorrected corners are 50 % low."""
    darks = _frames(tmp_path, "dark", 0.0, 8, 1)
    flats = _frames(tmp_path, "flat", 8000.0, 8, 2)
    cf = load_calibration_frames(darks, flats, source="test")
    img = decode_raw(_frames(tmp_path, "img", 3000.0, 1, 3)[0])
    corrected = cf.divide_flat(cf.subtract_dark(img.rgb, T, "img"), "img").astype(np.float64)
    h, w = H // 2, W // 2
    centre = corrected[h // 2 - 4:h // 2 + 4, w // 2 - 4:w // 2 + 4]
    for block in (corrected[:6, :6], corrected[-6:, -6:], corrected[:6, -6:], corrected[h // 2 - 3:h // 2 + 3, :6]):
        for c in range(3):
            a, b = block[..., c].ravel(), centre[..., c].ravel()
            se = np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
            assert abs(a.mean() - b.mean()) < 5 * se, (c, a.mean(), b.mean(), se)
    raw_corner = img.rgb[:6, :6, 1].mean() / img.rgb[h // 2 - 4:h // 2 + 4, w // 2 - 4:w // 2 + 4, 1].mean()
    assert raw_corner < 0.6
    # the flat is the relative response: 1 at the centre, ≈ cos⁴ in the corner (2×2 binned)
    np.testing.assert_allclose(np.nanmean(cf.flat[h // 2 - 3:h // 2 + 3, w // 2 - 3:w // 2 + 3]), 1.0, atol=0.01)
    # the dark mean is the fixed pattern (red photosites) within 5σ of an
    # 8-frame mean of read + quantisation noise
    sigma = np.sqrt((SENSOR.read_noise_e / SENSOR.gain_e_per_dn) ** 2 + 1 / 12) / np.sqrt(8)
    assert np.all(np.abs(cf.dark_for(T)[..., 0] - np.rint(_dark_pattern())[0::2, 0::2]) < 5 * sigma)


def test_missing_dark_exposure_is_an_error(tmp_path):
    cf = load_calibration_frames(_frames(tmp_path, "dark", 0.0, 1, 1), ())
    with pytest.raises(DataError, match=r"img\.dng: no dark frame at exposure 0\.02 s \(darks at 0\.01 s"):
        cf.dark_for(0.02, "img.dng")


def test_dead_flat_pixels_become_nan(tmp_path):
    """A flat photosite with no response (< 5 % of the centre) gives NaN,
    which the cube masks as invalid, instead of a huge value."""
    import tifffile

    flats = _frames(tmp_path, "flat", 8000.0, 1, 2, vignette=False)
    assert not np.isnan(load_calibration_frames((), flats).flat).any()
    data = tifffile.imread(flats[0]).copy()
    data[10, 10] = SENSOR.black_level  # dead photosite
    p = write_dng(tmp_path / "dead.dng", data, SENSOR, exposure_s=T, iso=100)
    flat = load_calibration_frames((), [p]).flat
    nan = np.isnan(flat)
    assert nan[5, 5, 0] and nan.sum() == 1  # the red photosite of block (5, 5), nothing else
