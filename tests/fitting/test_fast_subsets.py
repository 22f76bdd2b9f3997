"""The fast solver's direction subsets: stratification, its weights, the
highlight and all-direction passes, the cube tile layout, and the benchmark.

Tiles here have more directions than ``fast_directions`` +
``fast_highlight_directions``, so the subset passes run (the tests of
test_modes.py use fewer, where every pass takes all directions).
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from btfkit.fitting import FitOptions, FitStatus, fit_tile_samples, tile_samples
from btfkit.fitting import batched as bt
from btfkit.fitting import lafortune_fit as lf
from btfkit.fitting.driver import tile_samples as cube_to_texel_major
from btfkit.fitting.samples import cube_tile_samples, stratified_directions
from btfkit.geometry import bonn81
from btfkit.reflectance import LafortuneParams, btf_value

SUBSETS = dict(fast_directions=128, fast_highlight_directions=128)


def bonn_pairs(n_pairs, seed=0):
    v = bonn81().vectors
    idx = np.random.default_rng(seed).choice(81 * 81, n_pairs, replace=False)
    return v[idx // 81], v[idx % 81]


def two_materials(rows, cols, seed=0):
    """Left half a glossy anisotropic lobe, right half a broad one."""
    rng = np.random.default_rng(seed)
    t = rows * cols
    right = (np.arange(t) % cols) >= cols // 2
    rho_d = rng.uniform(0.05, 0.3, (t, 1)) * np.array([1.0, 0.8, 0.6])
    n = np.where(right, 8.0, 120.0)
    alb = np.where(right, 0.3, 0.7)[:, None] * np.array([1.0, 0.9, 0.8])
    c = np.where(right[:, None], [-0.9, -0.9, 1.0], [-1.0, -0.6, 1.0])[:, None, :]
    return LafortuneParams(rho_d, alb * (n[:, None] + 2) / (2 * np.pi), c, n[:, None])


def test_stratified_subset_is_seeded_and_its_weights_sum_exactly_per_bin():
    wi, wr = bonn_pairs(2000)
    s = tile_samples(np.ones((3, 2000, 3)), wi, wr, valid=np.random.default_rng(1).random((3, 2000)) > 0.2)
    chosen, bins = stratified_directions(s, 300, seed=4)
    again, _ = stratified_directions(s, 300, seed=4)
    other, _ = stratified_directions(s, 300, seed=5)
    np.testing.assert_array_equal(chosen, again)
    assert not np.array_equal(chosen, other)
    assert 300 <= chosen.size <= 300 + 24 and np.all(np.diff(chosen) > 0)
    # equal shares per bin (a bin smaller than its share is taken whole), so
    # the few pairs near the mirror direction, where a specular lobe peaks,
    # are over-represented against a uniform subset
    pop = np.bincount(bins, minlength=24)
    got = np.bincount(bins[chosen], minlength=24)
    part = got < pop
    assert np.all(got[part] >= got[part].max() - 1)
    assert np.all(got[~part] <= got[part].max())
    assert got[0] / pop[0] > 2 * chosen.size / bins.size
    # a function constant in each bin: the weighted subset sum is the full sum
    f = np.cos(bins.astype(float))
    wbin = bt._strata_weights(s.valid, bins, chosen, 24)
    est = np.sum(wbin[:, bins[chosen]] * (f[chosen] * s.valid[:, chosen]), axis=1)
    np.testing.assert_allclose(est, np.sum(f * s.valid, axis=1), rtol=1e-12)
    assert stratified_directions(s, 2000, seed=0) is None


def test_cube_tile_samples_match_the_texel_major_build():
    rng = np.random.default_rng(2)
    V, L, tr, tc = 5, 7, 2, 3
    values = rng.uniform(-0.1, 1, (V, L, tr, tc, 3)).astype(np.float32)
    values[1, 2, 0, 1, 0] = np.nan
    mask = (rng.random((V, L, tr, tc)) < 0.1).astype(np.uint8)
    wi = rng.normal(size=(L, tr, tc, 3))
    wr = rng.normal(size=(V, tr, tc, 3))
    wi[3, 1, 2] = np.inf
    for cos_included in (True, False):
        got = cube_tile_samples(values, mask, wi, wr, cos_included=cos_included)
        vals, wi_t, wr_t, valid = cube_to_texel_major(values, mask, wi, wr)
        with np.errstate(invalid="ignore"):
            ref = tile_samples(vals, wi_t, wr_t, valid, cos_included=cos_included, shape=(tr, tc))
        for a, b in [(got.y, ref.y), (got.w, ref.w), (got.a, ref.a), (got.p, ref.p)]:
            np.testing.assert_array_equal(a, b)
        assert got.shape == ref.shape


def test_noise_free_data_is_recovered_through_the_subset_passes():
    wi, wr = bonn_pairs(1500, seed=3)
    truth = two_materials(2, 4, seed=3)
    y = btf_value(truth[:, None], wi[None], wr[None])
    opts = FitOptions(mode="fast", xtol_rel=1e-10, fast_iterations=80, fast_refine_iterations=40, **SUBSETS)
    fit = fit_tile_samples(tile_samples(y, wi, wr, shape=(2, 4)), opts)
    assert np.all(fit.status == FitStatus.CONVERGED)
    # as test_modes: xtol 1e-10 on the lobe shape, values to 1e-7 of the rms
    assert np.max(fit.rel_rmse) < 1e-7
    np.testing.assert_allclose(fit.params.lobe_n, truth.lobe_n, rtol=1e-6)
    np.testing.assert_allclose(fit.params.lobe_c, truth.lobe_c, atol=1e-6)
    np.testing.assert_allclose(fit.params.rho_s, truth.rho_s, rtol=1e-6)


@pytest.mark.parametrize("refine", [0, 3])
def test_noisy_error_through_the_subset_passes_sits_at_the_noise_level(refine):
    """As in test_modes: Σ r²/σ² of every texel inside the χ² 99.9% interval
    (12 texels, false alarm ≈ 1.2%), with and without the all-direction pass."""
    wi, wr = bonn_pairs(1500, seed=4)
    truth = two_materials(3, 4, seed=4)
    y = btf_value(truth[:, None], wi[None], wr[None])
    sigma = 0.01 * np.sqrt(np.mean(y**2))
    yn = y + np.random.default_rng(5).normal(0, sigma, y.shape)
    opts = FitOptions(mode="fast", fast_refine_iterations=refine, **SUBSETS)
    fit = fit_tile_samples(tile_samples(yn, wi, wr, shape=(3, 4)), opts)
    n_obs = y.shape[1] * 3
    chi2 = fit.rmse.astype(float) ** 2 * n_obs / sigma**2
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n_obs - lf.n_parameters(1, 3))
    assert np.all(chi2 > lo) and np.all(chi2 < hi), chi2 / n_obs


def test_cli_fit_bench_smoke(tmp_path):
    plot = tmp_path / "pareto.png"
    p = subprocess.run([sys.executable, "-m", "btfkit", "fit", "bench", "--smoke", "--workers", "1", "--json",
                        "--plot", str(plot)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    rows = {r["method"] + str(r["knobs"]): r for r in out["rows"]}
    acc = rows["accurate{}"]
    for r in out["rows"]:
        assert r["texels_per_s"] > 0 and np.isfinite(r["rel_rmse"]) and np.isfinite(r["psnr"])
    # 1% noise on 14×14 directions: every least-squares fit of the true model
    # lands near the noise level, the 10-float PCA (no model) far above it
    assert acc["rel_rmse"] < 0.01
    assert rows["pca{'floats_per_texel': 10}"]["rel_rmse"] > 2 * acc["rel_rmse"]
    assert plot.stat().st_size > 0 and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
