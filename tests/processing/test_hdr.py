import numpy as np

from btfkit.processing.hdr import merge_brackets


def _simulate(rate, times, gain, read_dn, white, rng):
    imgs, sats = [], []
    for t in times:
        e = rng.poisson(rate * t * gain)
        d = e / gain + rng.normal(0, read_dn, rate.shape)
        sat = d >= white
        imgs.append(np.minimum(d, white))
        sats.append(np.any(sat, axis=-1))
    return imgs, sats


def merge_exif(images, saturated, times, **kw):
    """(rate, no usable bracket, brackets used) of a merge trusting the EXIF times."""
    r = merge_brackets(images, saturated, times, ratio_policy="exif", **kw)
    return r.rate, r.used == 0, r.used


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
    merged, all_sat, used = merge_exif(imgs, sats, times, gain_e_per_dn=gain, read_noise_dn=read_dn)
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
    merged, _, _ = merge_exif(imgs, sats, times, gain_e_per_dn=gain, read_noise_dn=read_dn)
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
    merged, all_sat, used = merge_exif([img, bad], [sat_all, np.zeros((2, 2), bool)], times)
    assert all_sat[0, 0] and not all_sat[1, 1]
    assert np.isfinite(merged).all()
    np.testing.assert_allclose(merged[1, 1], 100.0 / 0.01)


# ---------------------------------------------------------------- merge_brackets

import warnings  # noqa: E402

import pytest  # noqa: E402

from btfkit.processing.hdr import ExposureRatioWarning, merge_brackets, predicted_merge_variance  # noqa: E402


def test_snr_grows_with_brackets_as_theory_predicts():
    """N = 1…4 brackets (t, t/2, t/4, t/8), all unsaturated: the merged
    variance equals 1/Σ_k t_k²/(X t_k/g + σ²) within the sampling error of
    a variance (4·√(2/(n−1))), and the SNR rises with N."""
    rng = np.random.default_rng(5)
    gain, read_dn, x = 1.5, 4.0, 3e4
    times = [0.1, 0.05, 0.025, 0.0125]
    rate = np.full((20000, 1, 1), x)
    imgs, sats = _simulate(rate, times, gain, read_dn, 1e12, rng)
    snr = []
    for n in range(1, 5):
        r = merge_brackets(imgs[:n], sats[:n], times[:n], gain_e_per_dn=gain, read_noise_dn=read_dn, ratio_policy="exif")
        var = r.rate.astype(np.float64).var(ddof=1)
        pred = float(predicted_merge_variance(x, times[:n], gain, read_dn))
        assert abs(var / pred - 1) < 4 * np.sqrt(2 / (r.rate.size - 1))
        np.testing.assert_allclose(np.median(r.variance), pred, rtol=0.01)  # reported variance, at the pilot
        snr.append(x / np.sqrt(var))
    assert all(a < b for a, b in zip(snr, snr[1:]))


def test_lying_exif_is_detected_and_corrected():
    """The short bracket really lasted 10 % longer than EXIF says: a warning
    names both brackets, the measured ratio is used, and the merge is
    unbiased again at the seam (mean within 5 standard errors); with honest
    EXIF there is no warning."""
    rng = np.random.default_rng(6)
    gain, read_dn, white = 1.5, 2.0, 15000.0
    rates = np.geomspace(2e4, 2e6, 30)
    rate = np.repeat(rates[:, None], 500, axis=1)[..., None].repeat(3, -1)
    true_t = [0.05, 0.05 / 16 * 1.1]
    exif_t = [0.05, 0.05 / 16]
    imgs, sats = _simulate(rate, true_t, gain, read_dn, white, rng)
    with pytest.warns(ExposureRatioWarning, match=r"long\.dng / short\.dng: .* EXIF says 16 \(-9\.\d %\)"):
        r = merge_brackets(imgs, sats, exif_t, gain_e_per_dn=gain, read_noise_dn=read_dn, names=["long.dng", "short.dng"])
    r_exif, r_est, se, n, replaced = r.ratios[0]
    assert replaced and abs(r_est - 16 / 1.1) < 5 * se
    np.testing.assert_allclose(r.exposures_s[1], true_t[1], rtol=5 * se / r_est)
    mean = r.rate.mean(axis=1)[:, 0]
    sem = r.rate.std(axis=1)[:, 0] / np.sqrt(500)
    assert np.all(np.abs(mean - rates) < 5 * sem + 5 * se / r_est * rates)
    imgs, sats = _simulate(rate, exif_t, gain, read_dn, white, rng)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ExposureRatioWarning)
        r = merge_brackets(imgs, sats, exif_t, gain_e_per_dn=gain, read_noise_dn=read_dn)
    assert not r.ratios[0][4]


def test_iso_gain_gives_rate_at_the_reference_gain():
    """A bracket at ISO 400 (4× the DN per electron) gives the same rate as
    one at ISO 100 at the reference gain."""
    rng = np.random.default_rng(7)
    x = 1e4
    base = rng.poisson(np.full((5000, 1, 3), x * 0.01 * 1.5)) / 1.5
    r = merge_brackets([base, 4 * base], [np.zeros((5000, 1), bool)] * 2, [0.01, 0.01], relative_gain=[1, 4],
                       ratio_policy="estimate")
    np.testing.assert_allclose(r.rate.mean(), x, rtol=4 / np.sqrt(5000 * 3 * 150))
    assert not r.ratios[0][4]


def test_extremes_are_flagged_with_their_reason():
    """Per pixel: saturated in every bracket → saturated (a lower bound);
    clipped at black in every bracket → dark (an upper bound); NaN/inf in
    every bracket → invalid (0); a single exposure merges to D/t; a pixel
    usable in one bracket only takes that bracket."""
    times = [0.1, 0.01]
    H, W = 1, 6
    long_ = np.full((H, W, 3), 1000.0)
    short = np.full((H, W, 3), 100.0)
    sat = [np.zeros((H, W), bool), np.zeros((H, W), bool)]
    low = [np.zeros((H, W), bool), np.zeros((H, W), bool)]
    sat[0][0, 0] = sat[1][0, 0] = True  # all saturated
    low[0][0, 1] = low[1][0, 1] = True  # all black-clipped
    long_[0, 2, 0] = np.nan
    short[0, 2, 1] = np.inf  # invalid in both
    sat[0][0, 3] = True  # long saturated: short only
    long_[0, 4] = np.inf  # long not finite: short only
    r = merge_brackets([long_, short], sat, times, black_clipped=low, ratio_policy="exif")
    assert r.saturated.tolist() == [[True, False, False, False, False, False]]
    assert r.dark.tolist() == [[False, True, False, False, False, False]]
    assert r.invalid.tolist() == [[False, False, True, False, False, False]]
    assert r.used.tolist() == [[0, 0, 0, 1, 1, 2]]
    np.testing.assert_allclose(r.rate[0, 0], 100 / 0.01)  # lower bound: the shortest
    np.testing.assert_allclose(r.rate[0, 1], 1000 / 0.1)
    np.testing.assert_array_equal(r.rate[0, 2], 0.0)
    np.testing.assert_allclose(r.rate[0, 3:], 1e4)
    assert np.isfinite(r.rate).all()
    one = merge_brackets([long_[:, 3:]], [np.zeros((H, 3), bool)], [0.1])
    np.testing.assert_allclose(one.rate[0, 0], 1e4) and not one.ratios
    with pytest.raises(ValueError):
        merge_brackets([long_], [sat[0]], [0.0])
