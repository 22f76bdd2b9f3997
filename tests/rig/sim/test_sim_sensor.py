"""The sensor model: CFA sampling, noise statistics, saturation, determinism."""

import numpy as np
import pytest

from btfkit.rig.sim.sensor import SensorModel, cfa_indices, expected_dn, expose


def small_sensor(**kw):
    return SensorModel(width=64, height=48, **kw)


def test_cfa_indices_of_the_four_bayer_layouts():
    assert cfa_indices("RGGB").tolist() == [[0, 1], [1, 2]]
    assert cfa_indices("BGGR").tolist() == [[2, 1], [1, 0]]
    assert cfa_indices("GRBG").tolist() == [[1, 0], [2, 1]]
    assert cfa_indices("gbrg").tolist() == [[1, 2], [0, 1]]
    for bad in ("RGB", "RRGB", "RGGX", "RGGBR"):
        with pytest.raises(ValueError):
            cfa_indices(bad)


def test_mosaic_picks_each_pixels_channel():
    s = small_sensor(pattern="GRBG")
    rad = np.zeros((48, 64, 3))
    rad[..., 0], rad[..., 1], rad[..., 2] = 1.0, 2.0, 3.0
    m = s.mosaic(rad)
    assert np.all(m[0::2, 0::2] == 2.0) and np.all(m[1::2, 1::2] == 2.0)
    assert np.all(m[0::2, 1::2] == 1.0) and np.all(m[1::2, 0::2] == 3.0)
    with pytest.raises(ValueError):
        s.mosaic(rad[:, :-2])


def test_sensor_rejects_bad_settings():
    with pytest.raises(ValueError):
        SensorModel(width=63, height=48)
    with pytest.raises(ValueError):
        SensorModel(black_level=20000)
    with pytest.raises(ValueError):
        SensorModel(sensitivity=(1.0, 0.0, 1.0))


def test_expected_dn_is_linear_in_radiance_and_exposure():
    s = small_sensor()
    rad = np.full((48, 64, 3), 0.25)
    e1 = expected_dn(rad, 0.01, s) - s.black_level
    assert np.allclose(e1, 0.25 * 4.0e6 * 0.01 / 1.5)
    assert np.allclose(expected_dn(2 * rad, 0.01, s) - s.black_level, 2 * e1)
    assert np.allclose(expected_dn(rad, 0.03, s) - s.black_level, 3 * e1)


@pytest.mark.parametrize("level_dn", [0.0, 40.0, 3000.0, 12000.0])
def test_noise_mean_and_variance_follow_the_model(level_dn):
    """Over N pixels the sample mean lies within 4 standard errors σ/√N of the
    expected DN and the sample variance within 4 standard errors σ²√(2/(N−1))
    of σ² (Gaussian approximation, good here: ≥ 40 DN has ≥ 60 electrons plus
    2 DN read noise)."""
    s = SensorModel(width=256, height=256)
    t = 0.01
    rad = np.full((256, 256, 3), level_dn * s.gain_e_per_dn / (s.sensitivity[0] * t))
    frame = expose(rad, t, s, np.random.default_rng(7)).astype(np.float64) - s.black_level
    n = frame.size
    sigma = float(s.noise_sigma_dn(level_dn))
    assert abs(frame.mean() - level_dn) < 4 * sigma / np.sqrt(n)
    assert abs(frame.var(ddof=1) - sigma**2) < 4 * sigma**2 * np.sqrt(2.0 / (n - 1))


def test_same_seed_same_frame_other_seed_other_noise():
    s = small_sensor()
    rad = np.full((48, 64, 3), 0.3)
    a = expose(rad, 0.01, s, np.random.default_rng(3))
    b = expose(rad, 0.01, s, np.random.default_rng(3))
    c = expose(rad, 0.01, s, np.random.default_rng(4))
    assert a.dtype == np.uint16 and np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_saturation_clips_at_white_including_inf_and_huge_values():
    s = small_sensor()
    rad = np.full((48, 64, 3), 0.1)
    rad[:4] = 1e3  # 2.7e7 DN expected: far above white
    rad[4:8] = np.inf
    rad[8:12] = 1e300
    f = expose(rad, 0.01, s, np.random.default_rng(0))
    assert np.all(f[:12] == s.white_level)
    assert np.all(f[12:] < s.white_level)


def test_black_frame_sits_at_black_level_and_clips_at_zero():
    s = small_sensor()
    f = expose(np.zeros((48, 64, 3)), 0.01, s, np.random.default_rng(0)).astype(float)
    # read noise only: σ = √((3/1.5)² + 1/12) DN around 512
    sigma = float(s.noise_sigma_dn(0.0))
    assert abs(f.mean() - s.black_level) < 4 * sigma / np.sqrt(f.size)
    s0 = small_sensor(black_level=0)
    f0 = expose(np.zeros((48, 64, 3)), 0.01, s0, np.random.default_rng(0))
    assert f0.min() == 0 and (f0 == 0).mean() > 0.4  # half the read noise is clipped away


def test_bad_radiance_is_refused():
    s = small_sensor()
    rad = np.full((48, 64, 3), 0.1)
    rad[3, 3, 0] = np.nan
    rad[2, 2, 1] = np.nan  # a NaN on a pixel's own channel
    with pytest.raises(ValueError, match="NaN"):
        expose(rad, 0.01, s, np.random.default_rng(0))
    with pytest.raises(ValueError, match="non-negative"):
        expose(np.full((48, 64, 3), -0.1), 0.01, s, np.random.default_rng(0))
    with pytest.raises(ValueError):
        expose(np.full((48, 64, 3), 0.1), 0.0, s, np.random.default_rng(0))
