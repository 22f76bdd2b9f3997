"""Every mode against ground truth: noise-free recovery, noise level, extremes.

Data are ``reflectance.btf_value`` of known parameters on a seeded subset
of the Bonn 81 × 81 pairs; a tile is a small grid of texels so the fast
solver's neighbour pass runs.
"""

import numpy as np
import pytest
from scipy import stats

from btfkit.fitting import FitOptions, FitStatus, fit_tile_samples, tile_samples
from btfkit.fitting import batched as bt
from btfkit.fitting.options import DEFAULT_STARTS, GRID_STARTS
from btfkit.fitting import lafortune_fit as lf
from btfkit.fitting import problem as pr
from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.reflectance import LafortuneParams, btf_value

MODES = [("fast", 0), ("fast", 2), ("balanced", 0), ("accurate", 0)]


def bonn_pairs(n_pairs=400, seed=0):
    v = bonn81().vectors
    idx = np.random.default_rng(seed).choice(81 * 81, n_pairs, replace=False)
    return v[idx // 81], v[idx % 81]


def two_materials(rows=3, cols=4, seed=0):
    """Left half glossy-anisotropic, right half a broad lobe; ρ_d varies per texel."""
    rng = np.random.default_rng(seed)
    t = rows * cols
    right = (np.arange(t) % cols) >= cols // 2
    rho_d = rng.uniform(0.05, 0.3, (t, 1)) * np.array([1.0, 0.8, 0.6])
    n = np.where(right, 8.0, 120.0)
    alb = np.where(right, 0.3, 0.7)[:, None] * np.array([1.0, 0.9, 0.8])
    c = np.where(right[:, None], [-0.9, -0.9, 1.0], [-1.0, -0.6, 1.0])[:, None, :]
    return LafortuneParams(rho_d, alb * (n[:, None] + 2) / (2 * np.pi), c, n[:, None])


def values_of(params, wi, wr):
    return btf_value(params[:, None], wi[None], wr[None])


#: pairs per texel: fewer than the fast passes' 256 + 256 (every pass takes all
#: directions), and more (the reduced passes, then the all-direction check)
PAIRS = [400, 1500]


def options(mode, clusters, **kw):
    """Tight tolerances for noise-free data; the fast mode's all-direction
    steps (which noise-free data always takes) get room to converge."""
    kw.setdefault("fast_refine_iterations", 20)
    return FitOptions(mode=mode, clusters=clusters, xtol_rel=1e-10, max_evals=1000, fast_iterations=80, **kw)


@pytest.mark.parametrize("n_pairs", PAIRS)
@pytest.mark.parametrize("mode,clusters", MODES)
def test_noise_free_data_is_recovered_in_every_mode(mode, clusters, n_pairs):
    wi, wr = bonn_pairs(n_pairs)
    truth = two_materials()
    y = values_of(truth, wi, wr)
    fit = fit_tile_samples(tile_samples(y, wi, wr, shape=(3, 4)), options(mode, clusters))
    assert np.all(fit.status == FitStatus.CONVERGED)
    # xtol 1e-10 on the lobe shape: values to 1e-7 of the texel's rms (the
    # lobe's derivative n·b^(n−1) amplifies a shape error by up to n ≈ 120)
    assert np.max(fit.rel_rmse) < 1e-7
    np.testing.assert_allclose(fit.params.lobe_n, truth.lobe_n, rtol=1e-6)
    np.testing.assert_allclose(fit.params.lobe_c, truth.lobe_c, atol=1e-6)
    np.testing.assert_allclose(fit.params.rho_s, truth.rho_s, rtol=1e-6)
    np.testing.assert_allclose(fit.params.rho_d, truth.rho_d, rtol=1e-6)


@pytest.mark.parametrize("n_pairs", PAIRS)
@pytest.mark.parametrize("mode,clusters", MODES)
def test_noisy_error_sits_at_the_noise_level(mode, clusters, n_pairs):
    """Σ r²/σ² of a least-squares fit is χ² with N − p degrees of freedom:
    every texel must lie inside its two-sided 99.9% interval (12 texels: a
    false alarm has probability ≈ 1.2%)."""
    wi, wr = bonn_pairs(n_pairs, seed=1)
    truth = two_materials(seed=1)
    y = values_of(truth, wi, wr)
    sigma = 0.01 * np.sqrt(np.mean(y**2))
    yn = y + np.random.default_rng(2).normal(0, sigma, y.shape)
    fit = fit_tile_samples(tile_samples(yn, wi, wr, shape=(3, 4)), FitOptions(mode=mode, clusters=clusters))
    n_obs = y.shape[1] * 3
    dof = n_obs - lf.n_parameters(1, 3)
    chi2 = fit.rmse.astype(float) ** 2 * n_obs / sigma**2
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], dof)
    assert np.all(chi2 > lo) and np.all(chi2 < hi), chi2 / dof


@pytest.mark.parametrize("n_pairs", PAIRS)
@pytest.mark.parametrize("mode,clusters", MODES)
def test_masked_non_finite_black_and_empty_texels(mode, clusters, n_pairs):
    wi, wr = bonn_pairs(n_pairs, seed=3)
    truth = two_materials(2, 4, seed=3)
    y = values_of(truth, wi, wr).astype(np.float32)
    valid = np.ones(y.shape[:2], bool)
    valid[1, ::2] = False  # half the samples masked
    y[2, :10] = np.nan
    y[2, 10:20] = np.inf  # non-finite samples are excluded
    y[5] = 0.0  # black
    valid[6] = False  # no valid sample
    fit = fit_tile_samples(tile_samples(y, wi, wr, valid, shape=(2, 4)), options(mode, clusters))
    for a in (fit.params.rho_d, fit.params.rho_s, fit.params.lobe_c, fit.params.lobe_n, fit.rmse):
        assert np.all(np.isfinite(a))
    assert fit.status[5] == FitStatus.BLACK and fit.status[6] == FitStatus.NO_DATA
    assert np.all(fit.params.rho_d[[5, 6]] == 0) and np.all(fit.params.rho_s[[5, 6]] == 0)
    assert fit.n_valid[1] == y.shape[1] // 2 and fit.n_valid[2] == y.shape[1] - 20 and fit.n_valid[6] == 0
    for i in (0, 1, 2):
        # float32 values: relative rounding 6e-8, well below 1e-6
        assert fit.rel_rmse[i] < 1e-6, (i, fit.rel_rmse[i])


@pytest.mark.parametrize("n_pairs", PAIRS)
@pytest.mark.parametrize("mode", ["fast", "balanced"])
def test_float16_cube_values(mode, n_pairs):
    """float16 stores values with relative rounding ≤ 2⁻¹¹ ≈ 4.9e-4: the fit's
    relative rms error cannot be below the rounding's rms (≈ 2⁻¹¹/√3) and
    must not exceed that bound."""
    wi, wr = bonn_pairs(n_pairs, seed=4)
    truth = two_materials(2, 2, seed=4)
    y = values_of(truth, wi, wr).astype(np.float16)
    fit = fit_tile_samples(tile_samples(y, wi, wr, shape=(2, 2)), FitOptions(mode=mode))
    assert np.all(fit.status == FitStatus.CONVERGED)
    assert np.all(fit.rel_rmse < 2.0**-11)
    np.testing.assert_allclose(fit.params.lobe_n, truth.lobe_n, rtol=0.02)


@pytest.mark.parametrize("n_pairs", PAIRS)
@pytest.mark.parametrize("mode", ["fast", "balanced", "accurate"])
@pytest.mark.parametrize("n", [0.5, 1e4])
def test_exponents_at_the_bounds(mode, n, n_pairs):
    wi, wr = bonn_pairs(n_pairs, seed=5)
    truth = LafortuneParams(np.array([[0.2, 0.1, 0.1]]), np.array([[0.3, 0.25, 0.2]]),
                            np.array([[[-1.0, -1.0, 1.0]]]), np.array([[n]]))
    y = values_of(truth, wi, wr)
    fit = fit_tile_samples(tile_samples(y, wi, wr), options(mode, 0))
    for a in (fit.params.rho_d, fit.params.rho_s, fit.params.lobe_c, fit.params.lobe_n):
        assert np.all(np.isfinite(a))
    assert fit.params.lobe_n.min() >= 0.5 and fit.params.lobe_n.max() <= 1e4
    # n = 1e4: the lobe (width ≈ 0.6°) is seen by no sample; what is seen is fitted
    assert fit.rel_rmse[0] < 1e-6


@pytest.mark.parametrize("n_pairs", PAIRS)
@pytest.mark.parametrize("mode", ["fast", "balanced"])
@pytest.mark.parametrize("scale", [1e-8, 1e4])
def test_value_scale_extremes(mode, scale, n_pairs):
    """Values of 1e-8 and 1e4 (ρ_s bounded by the lobe albedo: the bound
    scales with the values, so it is lifted here) fit like values of 1."""
    wi, wr = bonn_pairs(n_pairs, seed=6)
    truth = two_materials(2, 2, seed=6)
    y = values_of(truth, wi, wr)
    opt = options(mode, 0, max_lobe_albedo=None)
    ref = fit_tile_samples(tile_samples(y, wi, wr, shape=(2, 2)), opt)
    fit = fit_tile_samples(tile_samples(y * scale, wi, wr, shape=(2, 2)), opt)
    np.testing.assert_allclose(fit.rel_rmse, ref.rel_rmse, atol=1e-7)
    np.testing.assert_allclose(fit.params.lobe_n, ref.params.lobe_n, rtol=1e-5)
    np.testing.assert_allclose(fit.params.rho_d / scale, ref.params.rho_d, rtol=1e-5)


@pytest.mark.parametrize("n_dirs", [300, 1500])
@pytest.mark.parametrize("mode", ["fast", "balanced"])
def test_grazing_directions(mode, n_dirs):
    """Lights and views up to θ = 89° (cos θ ≈ 0.017)."""
    rng = np.random.default_rng(7)
    th = np.deg2rad(rng.uniform(0, 89, (n_dirs, 2)))
    th[: n_dirs // 8] = np.deg2rad(rng.uniform(85, 89, (n_dirs // 8, 2)))
    ph = rng.uniform(0, 2 * np.pi, (n_dirs, 2))
    wi, wr = spherical_to_vector(th[:, 0], ph[:, 0]), spherical_to_vector(th[:, 1], ph[:, 1])
    truth = two_materials(1, 2, seed=7)
    y = values_of(truth, wi, wr)
    fit = fit_tile_samples(tile_samples(y, wi, wr, shape=(1, 2)), options(mode, 0))
    assert np.all(np.isfinite(fit.params.lobe_n))
    assert np.max(fit.rel_rmse) < 1e-6


@pytest.mark.parametrize("mode", ["fast", "balanced"])
def test_two_and_three_lobes_and_isotropy(mode):
    """Noise-free texels of 3 lobes (one anisotropic) fit exactly with 3
    anisotropic lobes; an isotropic fit keeps C_x = C_y exactly."""
    wi, wr = bonn_pairs(600, seed=8)
    truth = LafortuneParams(np.array([[0.2, 0.15, 0.1]]), np.array([[6.0, 5.5, 5.0]]),
                            np.array([[[-1.0, -1.0, 1.0], [0.85, 0.85, 0.85], [-0.97, -0.6, 0.97]]]),
                            np.array([[80.0, 12.0, 25.0]]))
    y = values_of(truth, wi, wr)
    s = tile_samples(y, wi, wr)
    three = fit_tile_samples(s, FitOptions(mode=mode, n_lobes=3, n_refine=7, xtol_rel=1e-10, max_evals=2000,
                                           fast_iterations=200))
    assert three.rel_rmse[0] < 1e-4
    iso = fit_tile_samples(s, FitOptions(mode=mode, n_lobes=2, isotropic=True))
    c = iso.params.lobe_c[0]
    assert np.all(c[:, 0] == c[:, 1])


def test_batched_gradient_matches_finite_differences():
    """2·Jᵀr of the batched system is the gradient of the projected cost
    (Kaufman's J is exact in that product since Aᵀr = 0 at the optimal ρ)."""
    wi, wr = bonn_pairs(200, seed=9)
    rng = np.random.default_rng(9)
    truth = two_materials(1, 2, seed=9)
    y = values_of(truth, wi, wr) + rng.normal(0, 0.02, (2, 200, 3))
    s = tile_samples(y, wi, wr)
    checked = 0
    for k, iso in [(1, False), (1, True), (2, False), (3, True)]:
        layout = pr.Layout(k, iso)
        b = bt.texel_batch(s, FitOptions(), np.array([0]), k, layout)[0]
        for _ in range(8):
            x = np.concatenate([[*rng.uniform(-1, 1, 3), rng.uniform(0, 4)] for _ in range(k)])
            x = bt.normalise(layout.expand(layout.reduce(x)).reshape(1, k, 4))
            z = layout.reduce(x.ravel())
            _, _, al, _ = b.cost(x)
            if not np.all(al > 0):
                continue  # no lobe influence where ρ_s = 0
            _, jtr = b.step_system(x)

            def cost(zz):
                return b.cost(bt.normalise(layout.expand(zz).reshape(1, k, 4)))[0][0]

            fd = np.array([(cost(z + e) - cost(z - e)) / 2e-6 for e in np.eye(z.size) * 1e-6])
            # central differences, h = 1e-6: error ~h²f''' + ε f/h ≈ 1e-10 relative
            np.testing.assert_allclose(2 * jtr[0], fd, atol=1e-5 * np.linalg.norm(fd) + 1e-8)
            checked += 1
    assert checked >= 8


def test_batched_nnls_matches_the_scalar_one():
    rng = np.random.default_rng(10)
    args = []
    for _ in range(300):
        a = rng.normal(size=(20, 2))
        a[:, 1] *= rng.choice([1e-3, 1.0, 1e3])
        y = rng.normal(size=20) + rng.uniform(-1, 2) * a[:, 0]
        g, t = a.T @ a, a.T @ y
        args.append((g[0, 0], g[0, 1], g[1, 1], t[0], t[1], rng.choice([np.inf, 0.5, 1e-3])))
    arr = np.array(args).T
    d, s = bt.nnls2_batched(*arr)
    for i, row in enumerate(args):
        d1, s1 = pr.nnls2(*row)
        assert d[i] == pytest.approx(d1, rel=1e-9, abs=1e-12) and s[i] == pytest.approx(s1, rel=1e-9, abs=1e-12)


def test_results_do_not_depend_on_the_tile_split_for_per_texel_modes():
    """accurate mode is per texel: a tile fitted whole or texel by texel agrees."""
    wi, wr = bonn_pairs(seed=11)
    truth = two_materials(1, 3, seed=11)
    y = values_of(truth, wi, wr) + np.random.default_rng(11).normal(0, 0.01, (3, 400, 3))
    whole = fit_tile_samples(tile_samples(y, wi, wr, shape=(1, 3)), FitOptions(mode="accurate"))
    for i in range(3):
        one = fit_tile_samples(tile_samples(y[i : i + 1], wi, wr), FitOptions(mode="accurate"))
        np.testing.assert_array_equal(one.params.lobe_n[0], whole.params.lobe_n[i])
        # the tile modes screen the grid starts too: fit_texel given the same
        # starts agrees, up to the LM polish the tile modes add, which only
        # ever lowers the cost (here by moving n within its last digits)
        single = lf.fit_texel(y[i], wi, wr, options=FitOptions(starts=DEFAULT_STARTS + GRID_STARTS))
        np.testing.assert_allclose(single.params.lobe_n, whole.params.lobe_n[i], rtol=1e-6)
        assert whole.rmse[i] <= single.rmse * (1 + 1e-12)
