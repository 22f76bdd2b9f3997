"""Tests of the per-texel Lafortune fit against known parameters.

Data are rendered with ``reflectance.btf_value`` from ground-truth
parameters, seen under two direction sets: a small dome (5 cameras × 12
lights) and a seeded subsample of the Bonn 81 × 81 pairs.
"""

import numpy as np
import pytest
from scipy import optimize, stats

from btfkit.errors import FitError
from btfkit.fitting import lafortune_fit as lf
from btfkit.fitting import problem as pr
from btfkit.fitting.lafortune_fit import FitOptions, FitStatus, fit_texel, fit_texels, n_parameters
from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.reflectance import LafortuneParams, btf_value, lobe_value_and_grad


def small_dome():
    """5 cameras at different θ and φ, 12 lights: 4 near the cameras' mirror
    directions (a dome must see a specular lobe somewhere) and two rings."""
    cams = spherical_to_vector(np.deg2rad([0, 18, 36, 54, 72]), np.deg2rad([0, 30, 100, 200, 290]))
    lights = spherical_to_vector(
        np.deg2rad([20, 38, 52, 70, 30, 30, 30, 30, 60, 60, 60, 60]),
        np.deg2rad([212, 283, 18, 112, 0, 90, 180, 270, 45, 135, 225, 315]),
    )
    return np.tile(lights, (5, 1)), np.repeat(cams, 12, axis=0)


def bonn_subsample(n_pairs=400, seed=0):
    """A seeded random subset of the Bonn 81 (light, view) pairs."""
    v = bonn81().vectors
    idx = np.random.default_rng(seed).choice(81 * 81, n_pairs, replace=False)
    return v[idx // 81], v[idx % 81]


def material(rho_d, rho_s, c, n):
    return LafortuneParams(np.array(rho_d, float), np.array(rho_s, float), np.array([c], float), np.array([n], float))


# C has a unique largest |C_k| (= 1), so the normalised form is unambiguous.
MATTE = material([0.5, 0.3, 0.2], [0.3, 0.3, 0.3], [-0.9, -0.9, 1.0], 3.0)
GLOSSY = material([0.1, 0.08, 0.05], [20.0, 18.0, 15.0], [-0.95, -0.95, 1.0], 300.0)
ANISO = material([0.2, 0.15, 0.1], [3.0, 2.5, 2.0], [-0.9, -0.5, 1.0], 30.0)
DIRECTIONS = {"dome": small_dome, "bonn": bonn_subsample}
MATERIALS = {"matte": MATTE, "glossy": GLOSSY, "aniso": ANISO}
ACCURATE = FitOptions(xtol_rel=1e-10, max_evals=1000)


# --- the Fisher information of the model in gauge-fixed coordinates -----------


def _theta(params):
    """(ρ_d, ρ_s, the two C_k other than the largest, log n) and the gauge."""
    c = params.lobe_c[0]
    k = int(np.argmax(np.abs(c)))
    free = [i for i in range(3) if i != k]
    theta = np.concatenate([params.rho_d, params.rho_s, c[free], [np.log(params.lobe_n[0])]])
    return theta, (k, free, np.sign(c[k]))


def _params(theta, gauge, n_ch=3):
    k, free, sign = gauge
    c = np.zeros(3)
    c[k] = sign
    c[free] = theta[2 * n_ch : 2 * n_ch + 2]
    return LafortuneParams(theta[:n_ch], theta[n_ch : 2 * n_ch], c[None], np.exp(theta[-1:]))


def _jacobian(params, wi, wr):
    """d(values)/dθ by central differences (step 1e-6: error ~1e-12 relative)."""
    theta, gauge = _theta(params)
    cols = []
    for i in range(theta.size):
        h = 1e-6 * max(1.0, abs(theta[i]))
        e = np.zeros(theta.size)
        e[i] = h
        hi = btf_value(_params(theta + e, gauge), wi, wr)
        lo = btf_value(_params(theta - e, gauge), wi, wr)
        cols.append(((hi - lo) / (2 * h)).ravel())
    return np.array(cols).T, theta


# --- noise-free recovery ----------------------------------------------------------


@pytest.mark.parametrize("dirs", DIRECTIONS)
@pytest.mark.parametrize("name", MATERIALS)
def test_noise_free_parameters_are_recovered(dirs, name):
    wi, wr = DIRECTIONS[dirs]()
    truth = MATERIALS[name]
    y = btf_value(truth, wi, wr)
    fit = fit_texel(y, wi, wr, options=ACCURATE)
    assert fit.status == FitStatus.CONVERGED
    assert fit.n_valid == len(y)
    model = btf_value(fit.params, wi, wr)
    # values: 1e-6 relative to the brightest sample
    assert np.max(np.abs(model - y)) <= 1e-6 * np.max(y)
    # Parameters: in the linear regime θ̂ − θ = J⁺ Δy, so by Cauchy–Schwarz
    # |Δθ_i| ≤ √((JᵀJ)⁻¹_ii)·‖Δy‖.  Factor 2 for the non-linearity; the
    # floor is the float64 evaluation noise of a lobe, ≈ n·4ε·‖y‖.
    jac, theta = _jacobian(truth, wi, wr)
    cov = np.linalg.inv(jac.T @ jac)
    theta_fit, _ = _theta(fit.params)
    dy = max(np.linalg.norm(model - y), truth.lobe_n[0] * 4 * np.finfo(float).eps * np.linalg.norm(y))
    np.testing.assert_array_less(np.abs(theta_fit - theta), 2 * np.sqrt(np.diag(cov)) * dy)
    # With xtol_rel = 1e-10 that puts every parameter within 1e-6 of the
    # truth (relative for ρ and n, absolute for C), even for the worst-
    # conditioned case here (glossy on the dome, cond(J) ≈ 7e5).
    np.testing.assert_allclose(fit.params.rho_d, truth.rho_d, rtol=1e-6)
    np.testing.assert_allclose(fit.params.rho_s, truth.rho_s, rtol=1e-6)
    np.testing.assert_allclose(fit.params.lobe_c, truth.lobe_c, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fit.params.lobe_n, truth.lobe_n, rtol=1e-6)


@pytest.mark.parametrize("n", [0.5, 1e4])
def test_exponents_at_the_bounds(n):
    wi, wr = bonn_subsample()
    # ρ_s within the default albedo bound: α = ρ_s·2π/(n + 2) ≤ 1
    truth = material([0.2, 0.1, 0.1], [0.3, 0.25, 0.2], [-1.0, -1.0, 1.0], n)
    y = btf_value(truth, wi, wr)
    fit = fit_texel(y, wi, wr, options=ACCURATE)
    for a in (fit.params.rho_d, fit.params.rho_s, fit.params.lobe_c, fit.params.lobe_n):
        assert np.all(np.isfinite(a))
    assert np.max(np.abs(btf_value(fit.params, wi, wr) - y)) <= 1e-6 * np.max(y)


def test_grazing_directions():
    """Lights and views at 89° (cos θ ≈ 0.017) beside the small dome."""
    wi, wr = small_dome()
    phi = np.deg2rad(np.arange(0, 360, 45))
    graze = spherical_to_vector(np.full(8, np.deg2rad(89.0)), phi)
    # grazing light and view together, then a grazing view under normal light
    wi = np.concatenate([wi, graze, np.tile(wi[:1], (8, 1))])
    wr = np.concatenate([wr, np.roll(graze, 4, axis=0), graze])
    for cos_included in (True, False):
        y = btf_value(ANISO, wi, wr, cos_included=cos_included)
        fit = fit_texel(y, wi, wr, options=FitOptions(xtol_rel=1e-10, max_evals=1000, cos_included=cos_included))
        model = btf_value(fit.params, wi, wr, cos_included=cos_included)
        assert np.max(np.abs(model - y)) <= 1e-6 * np.max(y)
        np.testing.assert_allclose(fit.params.lobe_n, ANISO.lobe_n, rtol=1e-6)


def test_value_scale_does_not_matter():
    """Dark and bright texels (1e-8, 1e4, and 1e∓300 where squares leave the
    float range): ρ scales, the lobe shape does not.  (The albedo bound is in
    absolute units, so it is lifted here.)"""
    wi, wr = small_dome()
    y = btf_value(ANISO, wi, wr)
    unbounded = FitOptions(xtol_rel=1e-10, max_evals=1000, max_lobe_albedo=None)
    ref = fit_texel(y, wi, wr, options=unbounded)
    for k in (1e-8, 1e4, 1e-300, 1e300):
        fit = fit_texel(k * y, wi, wr, options=unbounded)
        # both fits stop within solver tolerance of the same optimum
        np.testing.assert_allclose(fit.params.rho_d, k * ref.params.rho_d, rtol=1e-6)
        np.testing.assert_allclose(fit.params.rho_s, k * ref.params.rho_s, rtol=1e-6)
        np.testing.assert_allclose(fit.params.lobe_c, ref.params.lobe_c, atol=1e-6)
        np.testing.assert_allclose(fit.params.lobe_n, ref.params.lobe_n, rtol=1e-6)
        assert fit.rmse == pytest.approx(k * ref.rmse, rel=1e-3, abs=k * 1e-9 * np.max(y))
    # weights far from 1 only change the objective by a constant factor
    huge = fit_texel(y, wi, wr, options=unbounded, weights=np.full(len(y), 1e300))
    np.testing.assert_allclose(huge.params.rho_s, ref.params.rho_s, rtol=1e-6)


# --- noise --------------------------------------------------------------------


@pytest.mark.parametrize("name", ["matte", "aniso"])
def test_noise_rmse_and_parameter_errors(name):
    """Gaussian noise σ on every value of T texels of one material.

    σ is 1% of the rms value, where every parameter's standard deviation is
    below 1% of its size, so the linearised statistics below hold.
    """
    wi, wr = small_dome()
    truth = MATERIALS[name]
    y = btf_value(truth, wi, wr)
    sigma = 0.01 * np.sqrt(np.mean(y**2))
    n_tex = 200
    rng = np.random.default_rng(42)
    values = y[None] + rng.normal(0.0, sigma, (n_tex,) + y.shape)
    params, rmse, info = fit_texels(values, wi, wr, options=FitOptions(seed=1))
    assert np.all(info["status"] != FitStatus.STOPPED)

    n_values, p = y.size, n_parameters(1, 3)
    dof = n_values - p
    # RSS/σ² ~ χ²(N − p) per texel.  Mean over T texels: 1 ± √(2/(T·dof)); 4
    # standard errors.  (p = 0 would shift the mean by p/dof = 5%, > 4·1.1%.)
    rss = rmse.astype(float) ** 2 * n_values / sigma**2
    assert abs(np.mean(rss) / dof - 1) < 4 * np.sqrt(2 / (n_tex * dof))
    # no texel stuck in a wrong basin: every RSS below the χ² 1 − 1e-6 quantile
    assert np.max(rss) < stats.chi2.ppf(1 - 1e-6, dof)

    # Parameter errors against the Fisher covariance σ²(JᵀJ)⁻¹: the squared
    # Mahalanobis distance ~ χ²(p), mean over T texels: p·(1 ± √(2/(p·T))).
    jac, theta = _jacobian(truth, wi, wr)
    info_matrix = jac.T @ jac / sigma**2
    d2 = []
    for t in range(n_tex):
        theta_t, _ = _theta(params[t])
        delta = theta_t - theta
        d2.append(delta @ info_matrix @ delta)
    assert abs(np.mean(d2) / p - 1) < 4 * np.sqrt(2 / (p * n_tex))


# --- degenerate input ------------------------------------------------------------


def _assert_finite(fit):
    for a in (fit.params.rho_d, fit.params.rho_s, fit.params.lobe_c, fit.params.lobe_n, fit.rmse):
        assert np.all(np.isfinite(a))


def test_black_texel():
    wi, wr = small_dome()
    fit = fit_texel(np.zeros((len(wi), 3)), wi, wr)
    _assert_finite(fit)
    assert fit.status == FitStatus.BLACK
    np.testing.assert_array_equal(fit.params.rho_d, 0.0)
    np.testing.assert_array_equal(fit.params.rho_s, 0.0)
    assert fit.rmse == 0.0 and fit.n_evals == 0
    assert fit.params.lobe_c.shape == (1, 3) and fit.params.lobe_n.shape == (1,)
    # dark noise around zero: still no positive signal to fit
    noise = -np.abs(np.random.default_rng(0).normal(0, 1e-3, (len(wi), 3)))
    fit = fit_texel(noise, wi, wr)
    assert fit.status == FitStatus.BLACK
    np.testing.assert_array_equal(fit.params.rho_d, 0.0)
    assert fit.rmse == pytest.approx(np.sqrt(np.mean(noise**2)), rel=1e-12)


def test_no_valid_sample():
    wi, wr = small_dome()
    y = btf_value(MATTE, wi, wr)
    for fit in (
        fit_texel(y, wi, wr, valid=np.zeros(len(y), bool)),
        fit_texel(np.full_like(y, np.nan), wi, wr),
        fit_texel(y, np.full_like(wi, np.inf), wr),
    ):
        _assert_finite(fit)
        assert fit.status == FitStatus.NO_DATA and fit.n_valid == 0
        np.testing.assert_array_equal(fit.params.rho_d, 0.0)


def test_masked_and_non_finite_samples_are_excluded():
    wi, wr = small_dome()
    y = btf_value(ANISO, wi, wr)
    rng = np.random.default_rng(7)
    valid = np.zeros(len(y), bool)
    valid[rng.choice(len(y), len(y) // 2, replace=False)] = True
    dirty = y.copy()
    dirty[~valid] = rng.choice([1e30, -5.0, np.nan, np.inf], size=((~valid).sum(), 3))
    # a NaN in one channel of a sample marked valid drops that sample too
    nan_at = np.flatnonzero(valid)[:3]
    dirty[nan_at, 1] = np.nan
    used = valid.copy()
    used[nan_at] = False
    fit = fit_texel(dirty, wi, wr, valid=valid, options=ACCURATE)
    clean = fit_texel(y[used], wi[used], wr[used], options=ACCURATE)
    assert fit.n_valid == used.sum() == clean.n_valid
    # the same samples in the same order: the same arithmetic, bit for bit
    for a, b in zip(
        (fit.params.rho_d, fit.params.rho_s, fit.params.lobe_c, fit.params.lobe_n),
        (clean.params.rho_d, clean.params.rho_s, clean.params.lobe_c, clean.params.lobe_n),
    ):
        np.testing.assert_array_equal(a, b)
    assert fit.rmse == clean.rmse
    # 27 samples of an anisotropic lobe still pin it down, noise-free
    assert np.max(np.abs(btf_value(fit.params, wi, wr) - y)) <= 1e-6 * np.max(y)


def test_float16_values_are_fitted_in_float64():
    wi, wr = small_dome()
    y16 = btf_value(MATTE, wi, wr).astype(np.float16)
    fit = fit_texel(y16, wi, wr)
    ref = fit_texel(y16.astype(np.float64), wi, wr)
    _assert_finite(fit)
    assert fit.params.rho_d.dtype == np.float64
    np.testing.assert_array_equal(fit.params.rho_d, ref.params.rho_d)
    np.testing.assert_array_equal(fit.params.lobe_n, ref.params.lobe_n)
    # float16 rounding (rel 2^-11) is the noise: the rmse is at that level
    assert fit.rmse <= 2.0**-11 * np.max(y16.astype(float))
    fit32 = fit_texel(y16, wi, wr, options=FitOptions(dtype="float32"))
    assert fit32.params.rho_d.dtype == np.float32 and fit32.params.lobe_c.dtype == np.float32
    np.testing.assert_allclose(fit32.params.rho_d, ref.params.rho_d, rtol=1e-6)


def test_too_few_samples_give_a_diffuse_fit():
    wi, wr = small_dome()
    truth = material([0.4, 0.3, 0.2], [0.0, 0.0, 0.0], [-1, -1, 1], 10.0)
    y = btf_value(truth, wi, wr)
    needed = 2 + 3  # ρ_d, ρ_s of one channel and the first lobe's shape
    valid = np.zeros(len(y), bool)
    valid[: needed - 1] = True
    fit = fit_texel(y, wi, wr, valid=valid)
    assert fit.status == FitStatus.DIFFUSE_ONLY and fit.n_valid == needed - 1
    np.testing.assert_array_equal(fit.params.rho_s, 0.0)
    np.testing.assert_allclose(fit.params.rho_d, truth.rho_d, rtol=1e-14)
    valid[needed - 1] = True
    assert fit_texel(y, wi, wr, valid=valid).status != FitStatus.DIFFUSE_ONLY


def test_diffuse_model_is_weighted_least_squares():
    wi, wr = bonn_subsample(100)
    rng = np.random.default_rng(3)
    y = btf_value(MATTE, wi, wr) + rng.normal(0, 0.01, (100, 3))
    w = rng.uniform(0.5, 2.0, (100, 3))
    fit = fit_texel(y, wi, wr, options=FitOptions(n_lobes=0), weights=w)
    assert fit.status == FitStatus.DIFFUSE_ONLY
    assert fit.params.lobe_c.shape == (0, 3) and fit.params.lobe_n.shape == (0,)
    a = wi[:, 2]
    for ch in range(3):
        # lstsq on √w-scaled rows is the weighted least-squares solution
        sw = np.sqrt(w[:, ch])
        expected = np.linalg.lstsq((sw * a)[:, None], sw * y[:, ch], rcond=None)[0][0]
        assert fit.params.rho_d[ch] == pytest.approx(expected, rel=1e-12)


# --- weights ------------------------------------------------------------------


def test_integer_weights_equal_repeated_samples():
    wi, wr = small_dome()
    rng = np.random.default_rng(5)
    y = btf_value(ANISO, wi, wr) + rng.normal(0, 0.02, (len(wi), 3))
    w = np.ones(len(y))
    w[::3] = 2.0
    rep = np.concatenate([np.arange(len(y)), np.arange(len(y))[::3]])
    weighted = fit_texel(y, wi, wr, options=ACCURATE, weights=w)
    repeated = fit_texel(y[rep], wi[rep], wr[rep], options=ACCURATE)
    plain = fit_texel(y, wi, wr, options=ACCURATE)
    # the two objectives differ by a constant factor: the same optimum
    np.testing.assert_allclose(weighted.params.rho_s, repeated.params.rho_s, rtol=1e-6)
    np.testing.assert_allclose(weighted.params.lobe_c, repeated.params.lobe_c, atol=1e-6)
    np.testing.assert_allclose(weighted.params.lobe_n, repeated.params.lobe_n, rtol=1e-6)
    # and the weights matter at this noise level
    assert np.max(np.abs(weighted.params.rho_s - plain.params.rho_s)) > 1e-4
    # per-channel weights of (D, C) shape; zero or NaN weight drops a sample
    w2 = np.tile(w[:, None], (1, 3))
    w2[0, 0] = 0.0
    w2[1, 2] = np.nan
    fit = fit_texel(y, wi, wr, weights=w2)
    assert fit.n_valid == len(y) - 2


# --- internals: the 2-unknown NNLS, the projected gradient, the lobe kernel --------


def test_nnls2_matches_scipy():
    """The closed-form 2-unknown bounded least squares against scipy's BVLS."""
    rng = np.random.default_rng(11)
    for trial in range(300):
        d = 12
        a = rng.uniform(0, 1, d)
        lobe = rng.uniform(0, 2, d) ** rng.uniform(0.5, 8)
        if trial % 10 == 0:
            lobe = np.full(d, 0.7)  # collinear with the diffuse column
        if trial % 10 == 1:
            lobe = np.zeros(d)  # the lobe misses every sample
        w = rng.uniform(0.1, 2, d)
        y = rng.normal(0, 1, d) + rng.uniform(-1, 2) * a + rng.uniform(-1, 2) * a * lobe
        s_max = np.inf if trial % 3 == 0 else rng.uniform(0, 2)
        s = a * lobe
        got = pr.nnls2(w @ (a * a), w @ (a * s), w @ (s * s), w @ (a * y), w @ (s * y), s_max)
        sw = np.sqrt(w)
        design = np.column_stack([sw * a, sw * s])
        ref = optimize.lsq_linear(design, sw * y, bounds=([0, 0], [np.inf, s_max]), method="bvls", tol=1e-14).x
        # Compare objective values (the minimiser is not unique when the
        # columns are collinear); the closed form is exact up to rounding.
        cost = lambda x: np.sum((design @ np.asarray(x) - sw * y) ** 2)
        assert got[0] >= 0 and 0 <= got[1] <= s_max
        assert cost(got) <= cost(ref) * (1 + 1e-12) + 1e-12
        if np.linalg.cond(design) < 1e6:
            np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-10)


def test_lobe_albedo_bound():
    """A glossy texel whose specular samples are masked (as saturation does):
    nothing in the data limits ρ_s, the energy bound does."""
    wi, wr = small_dome()
    y = btf_value(GLOSSY, wi, wr)
    lobe = btf_value(LafortuneParams(np.zeros(3), np.ones(3), GLOSSY.lobe_c, GLOSSY.lobe_n), wi, wr)[:, 0]
    valid = lobe < 0.1 * np.max(lobe)
    rng = np.random.default_rng(4)
    noisy = y + rng.normal(0, 0.002, y.shape)
    bounded = fit_texel(noisy, wi, wr, valid=valid)
    free = fit_texel(noisy, wi, wr, valid=valid, options=FitOptions(max_lobe_albedo=None))
    for fit in (bounded, free):
        _assert_finite(fit)
    g = (bounded.params.lobe_n[0] + 2) / (2 * np.pi)
    assert np.all(bounded.params.rho_s <= g * (1 + 1e-12))
    # without the bound the fit runs off to a lobe that peaks between samples
    g_free = (free.params.lobe_n[0] + 2) / (2 * np.pi)
    assert np.max(free.params.rho_s / g_free) > 10
    # the bound holds whatever the data: here with a tighter one
    tight = fit_texel(y, wi, wr, options=FitOptions(max_lobe_albedo=0.1))
    g = (tight.params.lobe_n[0] + 2) / (2 * np.pi)
    assert np.all(tight.params.rho_s <= 0.1 * g * (1 + 1e-12))


@pytest.mark.parametrize("n_lobes,albedo_max", [(1, np.inf), (2, np.inf), (1, 0.2), (2, 0.2)])
def test_projected_gradient_matches_finite_differences(n_lobes, albedo_max):
    wi, wr = bonn_subsample(200)
    rng = np.random.default_rng(n_lobes)
    y = btf_value(ANISO, wi, wr) + rng.normal(0, 0.05, (len(wi), 3))
    w = rng.uniform(0.5, 2.0, (len(wi), 3))
    yv, wv, a, p = pr.prepare_samples(y, wi, wr, None, w, True)
    # with albedo_max = 0.2 the bound is active in some channels at some points
    problem = pr.TexelProblem(yv, wv, a, p, n_lobes, albedo_max)
    checked = at_bound = 0
    for _ in range(20):
        x = np.concatenate(
            [[*rng.uniform(-1.5, 1.5, 3), rng.uniform(0, 4)]]
            + [[*rng.uniform(-1, 1, 3), rng.uniform(0, 3)] for _ in range(n_lobes - 1)]
        )
        c, n, _, _ = problem.lobes(x)
        rho_d, albedo = problem.albedos(problem.lobe_terms(c, n)[0].sum(axis=0) * (n[0] + 2) / (2 * np.pi))
        if not np.all(albedo > 0):
            continue  # the lobe shape has no influence where ρ_s = 0
        at_bound += int(np.any(albedo == albedo_max))
        grad = np.zeros(x.size)
        problem.objective(x, grad)
        fd = np.zeros(x.size)
        for i in range(x.size):
            h = 1e-6
            e = np.zeros(x.size)
            e[i] = h
            fd[i] = (problem.objective(x + e, np.zeros(0)) - problem.objective(x - e, np.zeros(0))) / (2 * h)
        # Central differences with h = 1e-6: truncation ~h²·f''' ≈ 1e-12 and
        # round-off ~ε·f/h ≈ 1e-10·f; 1e-5 of the gradient's norm is far above
        # both and far below any error in the analytic expression.
        np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-5 * np.linalg.norm(fd) + 1e-9)
        checked += 1
    assert checked >= 5
    assert at_bound > 0 or albedo_max == np.inf


def test_inline_lobe_kernel_matches_reflectance():
    rng = np.random.default_rng(13)
    wi, wr = bonn_subsample(300)
    theta = np.deg2rad(rng.uniform(0, 89, (50, 2)))
    wi = np.concatenate([wi, spherical_to_vector(theta[:, 0], rng.uniform(0, 7, 50))])
    wr = np.concatenate([wr, spherical_to_vector(theta[:, 1], rng.uniform(0, 7, 50))])
    problem = pr.TexelProblem(np.ones((len(wi), 1)), np.ones((len(wi), 1)), wi[:, 2], wi * wr, 3)
    c = rng.uniform(-1, 1, (3, 3))
    n = np.array([0.5, 37.0, 1e4])
    v, _, _ = problem.lobe_terms(c, n)
    ref, _, _ = lobe_value_and_grad(c[:, None, :], n[:, None], wi[None], wr[None])
    # b is summed in another order: its rounding, ε·Σ|C_k P_k| (large relative
    # to b where the terms cancel), the power multiplies by n/b.
    p = wi * wr
    b = np.abs(c @ p.T)
    spread = np.abs(c) @ np.abs(p).T
    # values below exp(LOG_VALUE_MIN) ≈ 1e-304 are flushed to zero (the slow
    # path of exp for subnormal results is avoided); above, the bound holds
    tiny = ref < np.exp(pr.LOG_VALUE_MIN) * (1 + 1e-9)
    assert np.all(v[tiny] <= np.exp(pr.LOG_VALUE_MIN) * (1 + 1e-9))
    rel = np.abs(v - ref) / np.where(ref > 0, ref, 1.0)
    bound = 4 * np.finfo(float).eps * (1 + n[:, None] * spread / np.maximum(b, 1e-300))
    np.testing.assert_array_less(rel[~tiny], bound[~tiny])
    assert np.array_equal((v == 0)[~tiny], (ref == 0)[~tiny])


# --- fit_texels, options ------------------------------------------------------------


def test_fit_texels_matches_fit_texel_and_reports_progress():
    wi, wr = small_dome()
    truths = [MATTE, ANISO, MATTE, ANISO, MATTE]
    values = np.stack([btf_value(t, wi, wr) for t in truths])
    values[2] = 0.0  # a black texel inside a tile
    valid = np.ones(values.shape[:2], bool)
    valid[4, ::2] = False
    done = []
    params, rmse, info = fit_texels(values, wi, wr, valid, FitOptions(dtype="float32"), progress=done.append, progress_every=2)
    assert done == [2, 4, 5]
    assert params.rho_d.shape == (5, 3) and params.lobe_c.shape == (5, 1, 3) and params.lobe_n.shape == (5, 1)
    assert params.rho_d.dtype == np.float32 and rmse.dtype == np.float32
    assert info["status"].dtype == np.int8
    assert info["status"][2] == FitStatus.BLACK
    assert info["n_valid"].tolist() == [60, 60, 60, 60, 30]
    per_texel = np.broadcast_to(wi, (5,) + wi.shape)
    params2, rmse2, _ = fit_texels(values, per_texel, np.broadcast_to(wr, per_texel.shape), valid, FitOptions(dtype="float32"))
    np.testing.assert_array_equal(params.lobe_n, params2.lobe_n)
    for t in (0, 4):
        single = fit_texel(values[t], wi, wr, valid[t])
        np.testing.assert_allclose(params.rho_d[t], single.params.rho_d, rtol=1e-6)  # float32 rounding


def test_results_are_deterministic():
    wi, wr = small_dome()
    rng = np.random.default_rng(0)
    y = btf_value(ANISO, wi, wr) + rng.normal(0, 0.05, (len(wi), 3))
    opts = FitOptions(random_starts=3, n_refine=3, seed=9)
    a, b = fit_texel(y, wi, wr, options=opts), fit_texel(y, wi, wr, options=opts)
    np.testing.assert_array_equal(a.params.lobe_c, b.params.lobe_c)
    assert a.n_evals == b.n_evals
    starts_9 = pr.start_vectors(opts)
    starts_10 = pr.start_vectors(FitOptions(random_starts=3, seed=10))
    assert len(starts_9) == len(lf.DEFAULT_STARTS) + 3
    assert not np.allclose(starts_9[-1], starts_10[-1])


def test_two_lobes():
    """A specular and a retro-reflective lobe, noise-free, every start refined."""
    wi, wr = small_dome()
    truth = LafortuneParams(
        np.array([0.2, 0.15, 0.1]),
        np.array([2.0, 1.8, 1.5]),
        np.array([[-0.95, -0.95, 1.0], [0.7, 0.7, 0.7]]),
        np.array([20.0, 5.0]),
    )
    y = btf_value(truth, wi, wr)
    one = fit_texel(y, wi, wr, options=FitOptions(n_lobes=1))
    opts = FitOptions(n_lobes=2, n_refine=len(lf.DEFAULT_STARTS), xtol_rel=1e-10, max_evals=1000)
    two = fit_texel(y, wi, wr, options=opts)
    _assert_finite(two)
    assert two.params.lobe_c.shape == (2, 3)
    assert np.max(np.abs(two.params.lobe_c[0])) == pytest.approx(1.0, abs=1e-15)
    assert np.max(np.abs(btf_value(two.params, wi, wr) - y)) <= 1e-6 * np.max(y)
    # one lobe cannot explain both: its residual is far above the fit's
    assert one.rmse > 1e3 * two.rmse


def test_n_parameters():
    assert n_parameters(0, 3) == 3
    assert n_parameters(1, 3) == 9
    assert n_parameters(2, 3) == 13
    assert n_parameters(1, 1) == 5


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_lobes": -1},
        {"n_lobes": 4},
        {"algorithm": "GN_DIRECT"},
        {"algorithm": "NOT_AN_ALGORITHM"},
        {"xtol_rel": 0.0},
        {"max_evals": 0},
        {"n_refine": 0},
        {"algorithm": "LD_AUGLAG"},
        {"dtype": "float16"},
        {"dtype": "double precision"},
        {"starts": (((0.0, 0.0, 0.0), 10.0),)},
        {"starts": (((-1.0, -1.0, 1.0), 1e5),)},
        {"starts": ((1.0, 2.0),)},
        {"starts": ()},
    ],
)
def test_bad_options_raise_fit_error(kwargs):
    with pytest.raises(FitError):
        FitOptions(**kwargs)


def test_bad_shapes_raise_fit_error():
    wi, wr = small_dome()
    y = btf_value(MATTE, wi, wr)
    with pytest.raises(FitError, match="values"):
        fit_texel(y[:, 0], wi, wr)
    with pytest.raises(FitError, match="wi"):
        fit_texel(y, wi[:-1], wr)
    with pytest.raises(FitError, match="valid"):
        fit_texel(y, wi, wr, valid=np.ones(3, bool))
    with pytest.raises(FitError, match="weights"):
        fit_texel(y, wi, wr, weights=np.ones((len(y), 2)))
    with pytest.raises(FitError, match="values"):
        fit_texels(y, wi, wr)
    with pytest.raises(FitError, match="wr"):
        fit_texels(y[None], wi, wr[None, :-1])
