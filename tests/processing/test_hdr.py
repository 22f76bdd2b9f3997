import numpy as np

from btfkit.processing.hdr import merge_exposures


def _simulate(rate, times, gain, read_dn, white, rng):
    imgs, sats = [], []
    for t in times:
        e = rng.poisson(rate * t * gain)
        d = e / gain + rng.normal(0, read_dn, rate.shape)
        sat = d >= white
        imgs.append(np.minimum(d, white))
        sats.append(np.any(sat, axis=-1))
    return imgs, sats


def test_merge_is_unbiased_across_bracket_seams():
    """A ramp of rates spanning 3 brackets: the merged rate has no bias at
    the seams beyond the standard error of the mean."""
    rng = np.random.default_rng(0)
    gain, read_dn, white = 1.5, 2.0, 15000.0
    times = [0.125, 0.125 / 16, 0.125 / 256]
    rates = np.geomspace(1e3, 1e7, 41)  # DN/s
    n = 4000
    rate = np.repeat(rates[:, None], n, axis=1)[..., None].repeat(3, axis=-1)
    imgs, sats = _simulate(rate, times, gain, read_dn, white, rng)
    merged, all_sat, used = merge_exposures(imgs, sats, times, gain_e_per_dn=gain, read_noise_dn=read_dn)
    assert not all_sat.any()
    mean = merged.mean(axis=1)[:, 0]
    # predicted variance of the best single exposure bounds the merged variance
    sd = merged.std(axis=1)[:, 0]
    sem = sd / np.sqrt(n)
    assert np.all(np.abs(mean - rates) < 5 * sem + 1e-6 * rates)


def test_merge_variance_beats_single_exposure():
    rng = np.random.default_rng(1)
    gain, read_dn, white = 1.5, 3.0, 1e9
    times = [0.1, 0.05]
    rate = np.full((20000, 1, 3), 2e4)
    imgs, sats = _simulate(rate, times, gain, read_dn, white, rng)
    merged, _, _ = merge_exposures(imgs, sats, times, gain_e_per_dn=gain, read_noise_dn=read_dn)
    var_merged = merged.var()
    var_long = (imgs[0] / times[0]).var()
    # inverse-variance weighting: 1/var = Σ 1/var_k
    var_k = [(2e4 * t / gain + read_dn**2) / t**2 for t in times]
    expected = 1 / sum(1 / v for v in var_k)
    assert var_merged < var_long
    # relative standard error of a sample variance of N near-Gaussian values: √(2/(N−1))
    assert abs(var_merged / expected - 1) < 4 * np.sqrt(2 / (merged.size - 1))


def test_all_saturated_and_nan_are_flagged():
    times = [0.1, 0.01]
    img = np.full((2, 2, 3), 100.0)
    sat_all = np.ones((2, 2), bool)
    bad = img.copy()
    bad[0, 0, 1] = np.nan
    merged, all_sat, used = merge_exposures([img, bad], [sat_all, np.zeros((2, 2), bool)], times)
    assert all_sat[0, 0] and not all_sat[1, 1]
    assert np.isfinite(merged).all()
    np.testing.assert_allclose(merged[1, 1], 100.0 / 0.01)
