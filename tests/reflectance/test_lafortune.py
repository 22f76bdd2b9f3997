"""Tests of the Lafortune lobe model: gradients, extremes, invariances."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.reflectance import (
    BASE_MIN,
    EXPONENT_MAX,
    EXPONENT_MIN,
    LafortuneParams,
    brdf,
    btf_value,
    lobe_base,
    lobe_value,
    lobe_value_and_grad,
    normalise_first_lobe,
)


def _random_directions(rng, n, theta_max_deg=89.0):
    theta = np.deg2rad(rng.uniform(0.0, theta_max_deg, n))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    return spherical_to_vector(theta, phi)


def _random_params(rng, n_texels, n_lobes, n_channels=3):
    return LafortuneParams(
        rho_d=rng.uniform(0.0, 1.0, (n_texels, n_channels)),
        rho_s=rng.uniform(0.0, 5.0, (n_texels, n_channels)),
        lobe_c=rng.uniform(-1.5, 1.5, (n_texels, n_lobes, 3)),
        lobe_n=np.exp(rng.uniform(np.log(1.0), np.log(200.0), (n_texels, n_lobes))),
    )


# --- gradients ---------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log_n=st.floats(np.log(0.5), np.log(1e4)))
def test_gradient_matches_central_differences(seed, log_n):
    rng = np.random.default_rng(seed)
    # keep n off the clamp so the function is smooth in n around it
    n = float(np.clip(np.exp(log_n), EXPONENT_MIN * 1.01, EXPONENT_MAX / 1.01))
    wi = _random_directions(rng, 256)
    wr = _random_directions(rng, 256)
    c = rng.uniform(-1.0, 1.0, 3)
    b = lobe_base(c, wi, wr)
    # Where the function is smooth: the base well above zero, and the value
    # a normal float (n·log b > −600).
    keep = (b > 0.05) & (n * np.log(np.maximum(b, 1e-300)) > -600)
    if not keep.any():
        return
    wi, wr, b = wi[keep], wr[keep], b[keep]
    p = wi * wr
    logb = np.log(b)
    value, d_c, d_n = lobe_value_and_grad(c, n, wi, wr)
    # Central differences: the truncation error relative to the derivative
    # is h²·|f'''/f'|/6.  For C_k, f'''/f' = (n−1)(n−2)·(P_k/b)², so the step
    # h = 5e-4·b/(max(n,1)·|P_k|) keeps it below 5e-8; for n, f'''/f' = log²b,
    # so h = 5e-4/|log b| does the same.  Round-off, ε·f/(h·f'), is then about
    # ε/5e-4 ≈ 5e-13.  Each derivative is a single product (no cancellation),
    # so it is compared relative to itself: rel 1e-6.
    for k in range(3):
        h = 5e-4 * b / (max(n, 1.0) * np.maximum(np.abs(p[:, k]), 1e-12))
        step = np.zeros((b.size, 3))
        step[:, k] = h
        fd = (lobe_value(c + step, n, wi, wr) - lobe_value(c - step, n, wi, wr)) / (2 * h)
        np.testing.assert_allclose(d_c[:, k], fd, rtol=1e-6, atol=0)
    room = 0.5 * min(n - EXPONENT_MIN, EXPONENT_MAX - n)
    h = np.minimum(5e-4 / np.maximum(np.abs(logb), 1e-12), room)
    fd = (lobe_value(c, n + h, wi, wr) - lobe_value(c, n - h, wi, wr)) / (2 * h)
    np.testing.assert_allclose(d_n, fd, rtol=1e-6, atol=0)
    np.testing.assert_allclose(value, np.exp(n * logb), rtol=1e-12)


def test_gradient_wrt_n_is_zero_where_clamped():
    wi = spherical_to_vector(0.3, 0.0)
    wr = spherical_to_vector(0.3, np.pi)
    c = np.array([-1.0, -1.0, 1.0])
    for n in (0.1, EXPONENT_MIN - 1e-9, EXPONENT_MAX + 1.0, 1e6):
        value, d_c, d_n = lobe_value_and_grad(c, n, wi, wr)
        assert d_n == 0.0
        assert value == lobe_value(c, np.clip(n, EXPONENT_MIN, EXPONENT_MAX), wi, wr)


def test_value_and_grad_value_equals_lobe_value():
    rng = np.random.default_rng(3)
    wi = _random_directions(rng, 200)
    wr = _random_directions(rng, 200)
    c = rng.uniform(-1, 1, (200, 3))
    n = np.exp(rng.uniform(np.log(0.5), np.log(1e4), 200))
    value, _, _ = lobe_value_and_grad(c, n, wi, wr)
    np.testing.assert_array_equal(value, lobe_value(c, n, wi, wr))


# --- extremes ----------------------------------------------------------------


def _extreme_cases():
    """Directions up to 89°, exponents 0.5 and 1e4, bases around 0 and BASE_MIN."""
    theta = np.deg2rad([0.0, 30.0, 60.0, 85.0, 89.0])
    phi = np.deg2rad([0.0, 45.0, 180.0, 270.0])
    t_i, p_i, t_r, p_r = np.meshgrid(theta, phi, theta, phi, indexing="ij")
    wi = spherical_to_vector(t_i.ravel(), p_i.ravel())
    wr = spherical_to_vector(t_r.ravel(), p_r.ravel())
    return wi, wr


def _working(dtype):
    """Lobes are evaluated and returned in at least float32."""
    return np.promote_types(dtype, np.float32)


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
@pytest.mark.parametrize("n", [EXPONENT_MIN, 1.0, 300.0, EXPONENT_MAX])
def test_extreme_directions_and_exponents_are_finite(dtype, n):
    wi, wr = _extreme_cases()
    wi, wr = wi.astype(dtype), wr.astype(dtype)
    # Rounded directions are not exactly unit length; with |C_k| ≤ 1 the base
    # is at most Σ|ω_i,k ω_r,k| ≤ |ω_i|·|ω_r| (Cauchy–Schwarz).
    norm = np.linalg.norm(wi.astype(np.float64), axis=-1) * np.linalg.norm(wr.astype(np.float64), axis=-1)
    eps = np.finfo(_working(dtype)).eps
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow even in intermediates
        for c in ([-1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [-1.0, 0.3, 0.2], [0.0, 0.0, -1.0]):
            c = np.asarray(c, dtype=dtype)
            value, d_c, d_n = lobe_value_and_grad(c, n, wi, wr)
            for a in (value, d_c, d_n):
                assert a.dtype == _working(dtype)
                assert np.all(np.isfinite(a))
            b = lobe_base(c.astype(np.float64), wi.astype(np.float64), wr.astype(np.float64))
            # b computed in float64 from the same inputs; the working-precision
            # b differs by a few ε, so only clearly negative or zero bases are
            # required to give exactly zero.
            off = b <= -4 * eps
            assert np.all(value[off] == 0)
            assert np.all(d_c[off] == 0) and np.all(d_n[off] == 0)
            assert np.all(value[b == 0] == 0)
            assert np.all(value >= 0)
            assert np.all(value <= norm**n * (1 + 8 * n * eps))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_bases_around_zero_and_base_min(dtype):
    # P = wi*wr = (0, 0, 1) for normal incidence and view; C_z sets the base.
    wi = np.array([0.0, 0.0, 1.0], dtype=dtype)
    wr = wi.copy()
    tiny = np.finfo(dtype).smallest_subnormal
    bases = np.array(
        [-1.0, -BASE_MIN, -tiny, 0.0, tiny, BASE_MIN / 2, BASE_MIN, BASE_MIN * 2, 1e-30, 1e-8],
        dtype=dtype,
    )
    c = np.zeros((bases.size, 3), dtype=dtype)
    c[:, 2] = bases
    for n in (EXPONENT_MIN, 1.0, EXPONENT_MAX):
        value, d_c, d_n = lobe_value_and_grad(c, n, wi, wr)
        assert np.all(np.isfinite(value)) and np.all(np.isfinite(d_c)) and np.all(np.isfinite(d_n))
        off = bases <= dtype(BASE_MIN)
        assert np.all(value[off] == 0) and np.all(d_c[off] == 0) and np.all(d_n[off] == 0)
        on = ~off
        expected = np.exp(n * np.log(bases[on].astype(np.float64)))
        # The value rounds to zero only where the exact value is below the
        # dtype's smallest subnormal.
        got = value[on].astype(np.float64)
        rel = np.abs(got - expected) / np.where(expected > 0, expected, 1)
        rep = expected > np.finfo(dtype).tiny
        # exp(n·log b): log b carries a relative error ε, which the power
        # turns into a relative error of about ε·n·|log b| in the value.
        bound = 4 * np.finfo(dtype).eps * (1 + n * np.abs(np.log(bases[on].astype(np.float64))))
        np.testing.assert_array_less(rel[rep], bound[rep])
        assert np.all(got[~rep] <= expected[~rep] * 2 + np.finfo(dtype).smallest_subnormal)


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
def test_values_across_magnitudes(dtype):
    """Lobe values from 1e-8 to 1e4 (bases above 1 for unnormalised C)."""
    info = np.finfo(dtype)
    wi = np.array([0.0, 0.0, 1.0], dtype=dtype)
    targets = np.array([1e-8, 1e-4, 1e-1, 1.0, 1e2, 1e4])
    for n in (EXPONENT_MIN, 10.0, EXPONENT_MAX):
        bases = targets ** (1.0 / n)
        # only bases the dtype can hold as normal numbers
        bases = bases[(bases > info.tiny) & (bases < info.max)]
        c = np.zeros((bases.size, 3))
        c[:, 2] = bases
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            value, d_c, d_n = lobe_value_and_grad(c.astype(dtype), n, wi, wi)
        assert value.dtype == _working(dtype)
        b = bases.astype(dtype).astype(np.float64)
        expected = b**n
        exact_dc = n * expected / b
        exact_dn = expected * np.log(b)
        for a, exact in ((value, expected), (d_c[:, 2], exact_dc), (d_n, exact_dn)):
            assert np.all(np.isfinite(a))
            assert np.all(np.sign(a) == np.sign(exact) * (np.abs(exact) > 0))
        # Error budget: exp(n·log b) with log b rounded (rel ε of the working
        # dtype) and the product rounded: about ε·(1 + n·|log b|).
        work = np.finfo(_working(dtype))
        rel = np.abs(value.astype(np.float64) - expected) / expected
        ok = expected >= work.tiny
        bound = 4 * work.eps * (1 + n * np.abs(np.log(b)))
        np.testing.assert_array_less(rel[ok], bound[ok])


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_low_precision_inputs_agree_with_float64(dtype):
    rng = np.random.default_rng(11)
    wi = _random_directions(rng, 500)
    wr = _random_directions(rng, 500)
    c = np.array([-0.9, -0.7, 1.0])
    n = 20.0
    v64 = lobe_value(c, n, wi, wr)
    v = lobe_value(c.astype(dtype), n, wi.astype(dtype), wr.astype(dtype))
    assert v.dtype == np.float32
    assert np.all(np.isfinite(v))
    b = lobe_base(c, wi, wr)
    assert np.all(v[lobe_base(c.astype(dtype), wi.astype(dtype), wr.astype(dtype)) <= 0] == 0)
    # Rounding each input to the dtype (rel ε/2) moves each term C_k·P_k by
    # 1.5ε and the float32 products and sum add about 3·ε32: the base moves
    # by δb ≤ (1.5ε + 3ε32)·Σ|C_k P_k|, the value by n·δb/b relative, plus
    # the float32 log and exp: about 4·ε32·(1 + n·|log b|).
    eps = float(np.finfo(dtype).eps)
    eps32 = float(np.finfo(np.float32).eps)
    db = (1.5 * eps + 3 * eps32) * np.sum(np.abs(c * wi * wr), axis=-1)
    big = b > 0.1
    tol = (n * db[big] / b[big] + 4 * eps32 * (1 + n * np.abs(np.log(b[big])))) * v64[big]
    np.testing.assert_array_less(np.abs(v[big].astype(np.float64) - v64[big]), tol)


# --- invariances -------------------------------------------------------------


@pytest.mark.parametrize("n_lobes", [1, 2, 3])
def test_normalise_first_lobe_keeps_brdf(n_lobes):
    rng = np.random.default_rng(100 + n_lobes)
    params = _random_params(rng, 50, n_lobes)
    wi = _random_directions(rng, 40)
    wr = _random_directions(rng, 40)
    norm = normalise_first_lobe(params)
    m = np.max(np.abs(norm.lobe_c[:, 0, :]), axis=-1)
    np.testing.assert_allclose(m, 1.0, rtol=1e-15)
    expand = lambda p: LafortuneParams(
        p.rho_d[:, None], p.rho_s[:, None], p.lobe_c[:, None], p.lobe_n[:, None]
    )
    before = brdf(expand(params), wi, wr)
    after = brdf(expand(norm), wi, wr)
    # Each lobe value b^n is recomputed from a base rescaled by m: the power
    # amplifies the rounding of C by n (here ≤ 200), so rel 1e-12 holds with a
    # margin of ~20 over 200·ε.
    np.testing.assert_allclose(after, before, rtol=1e-12, atol=0)


def test_normalise_first_lobe_edge_cases():
    zero_first = LafortuneParams(
        np.ones(3), np.ones(3), np.zeros((2, 3)), np.array([10.0, 5.0])
    )
    out = normalise_first_lobe(zero_first)
    np.testing.assert_array_equal(out.lobe_c, 0.0)
    np.testing.assert_array_equal(out.rho_s, 1.0)
    diffuse = LafortuneParams(np.ones(3), np.zeros(3), np.zeros((0, 3)), np.zeros(0))
    assert normalise_first_lobe(diffuse).n_lobes == 0
    # A first lobe with max|C| = 1e-3 at n = 1e4: m^n underflows; ρ_s must
    # stay finite (it is clipped in the log domain rather than becoming 0·inf).
    tiny = LafortuneParams(np.ones(3), np.ones(3), np.full((1, 3), 1e-3), np.array([1e4]))
    out = normalise_first_lobe(tiny)
    assert np.all(np.isfinite(out.rho_s)) and np.all(np.isfinite(out.lobe_c))


def test_btf_value_includes_cosine_only_when_asked():
    rng = np.random.default_rng(8)
    params = _random_params(rng, 1, 1)[0]
    wi = _random_directions(rng, 30)
    wr = _random_directions(rng, 30)
    f = brdf(params, wi, wr)
    np.testing.assert_array_equal(btf_value(params, wi, wr, cos_included=False), f)
    np.testing.assert_allclose(
        btf_value(params, wi, wr, cos_included=True), f * wi[:, 2:3], rtol=1e-15
    )
    # below the horizon the light contributes nothing
    below = wi * np.array([1.0, 1.0, -1.0])
    np.testing.assert_array_equal(btf_value(params, below, wr, cos_included=True), 0.0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_lobes=st.integers(0, 3))
def test_brdf_is_reciprocal(seed, n_lobes):
    rng = np.random.default_rng(seed)
    params = _random_params(rng, 1, n_lobes)[0]
    wi = _random_directions(rng, 50)
    wr = _random_directions(rng, 50)
    # b is symmetric in (ω_i, ω_r) term by term; only the order of the
    # products C·ω_i·ω_r changes, so the two agree to rounding (n·few ε).
    np.testing.assert_allclose(brdf(params, wi, wr), brdf(params, wr, wi), rtol=1e-13, atol=0)


def test_brdf_shapes_and_diffuse_only():
    rng = np.random.default_rng(9)
    wi = _random_directions(rng, 7)
    wr = _random_directions(rng, 7)
    params = _random_params(rng, 4, 2)
    expanded = LafortuneParams(
        params.rho_d[:, None], params.rho_s[:, None], params.lobe_c[:, None], params.lobe_n[:, None]
    )
    out = brdf(expanded, wi, wr)
    assert out.shape == (4, 7, 3)
    for t in range(4):
        np.testing.assert_array_equal(out[t], brdf(params[t], wi, wr))
    diffuse = LafortuneParams(params.rho_d[0], params.rho_s[0], np.zeros((0, 3)), np.zeros(0))
    np.testing.assert_array_equal(brdf(diffuse, wi, wr), np.broadcast_to(params.rho_d[0], (7, 3)))


def test_specular_peak_of_standard_lobe():
    """C = (−1, −1, 1) peaks in the mirror direction with value 1."""
    c = np.array([-1.0, -1.0, 1.0])
    for theta in np.deg2rad([0.0, 20.0, 60.0, 89.0]):
        wi = spherical_to_vector(theta, 0.7)
        mirror = wi * np.array([-1.0, -1.0, 1.0])
        assert lobe_value(c, 1e4, wi, mirror) == pytest.approx(1.0, rel=1e-12)
        off = spherical_to_vector(theta + 0.01, 0.7 + np.pi)
        assert lobe_value(c, 1e4, wi, off) < lobe_value(c, 1e4, wi, mirror)


# --- Bonn 81 -----------------------------------------------------------------


def test_bonn81_rings():
    d = bonn81()
    assert len(d) == 81
    rings = [(0.0, 1), (15.0, 6), (30.0, 12), (45.0, 18), (60.0, 20), (75.0, 24)]
    start = 0
    for theta_deg, count in rings:
        sl = slice(start, start + count)
        np.testing.assert_allclose(np.rad2deg(d.theta[sl]), theta_deg, atol=1e-12)
        np.testing.assert_allclose(np.rad2deg(d.phi[sl]), 360.0 * np.arange(count) / count, atol=1e-12)
        start += count
    v = d.vectors
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, rtol=1e-15)
    assert np.all(v[:, 2] > 0)
