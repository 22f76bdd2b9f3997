"""Benchmark materials of several families: the microfacet formulas against
their published identities, numerical safety at the extremes, the height
field's shadowing and masking, and the contract every material keeps."""

import numpy as np
import pytest
from scipy import integrate

from btfkit.geometry import SampleGrid, bonn81, spherical_to_vector
from btfkit.reflectance import btf_value
from btfkit.reflectance import materials as mm
from btfkit.reflectance.materials import (
    HeightFieldMaterial,
    LafortuneMaterial,
    MicrofacetMaterial,
    default_material,
    ggx_distribution,
    lafortune_material,
    microfacet_brdf,
    schlick_fresnel,
    smith_g2,
)

GRAZING = np.deg2rad(89.99)
ALPHAS = [1e-3, 0.05, 0.3, 1.0]


def _dirs(theta_deg, phi_deg):
    return spherical_to_vector(np.deg2rad(theta_deg), np.deg2rad(phi_deg))


def _test_directions():
    """Every 4th Bonn direction plus a near-grazing one: 22 directions."""
    d = bonn81().vectors[::4]
    return np.concatenate([d, spherical_to_vector(GRAZING, 0.7)[None]])


# -- GGX distribution, Smith masking, Schlick Fresnel ------------------------


@pytest.mark.parametrize("alpha", [1e-3, 0.01, 0.1, 0.5, 1.0])
def test_ggx_is_normalised_over_projected_microfacet_area(alpha):
    """∫ D(ω_h) cos θ_h dω_h = 1 (Walter et al. 2007, eq. 4), by adaptive
    quadrature in θ_h with breakpoints on the lobe's scale α; the tolerance
    is quad's own error estimate, which is itself checked to be small."""
    pts = [p for p in (alpha / 4, alpha, 4 * alpha, 16 * alpha) if p < np.pi / 2]
    value, err = integrate.quad(
        lambda t: 2 * np.pi * ggx_distribution(np.cos(t), alpha) * np.cos(t) * np.sin(t),
        0.0, np.pi / 2, points=pts, limit=400, epsabs=1e-13, epsrel=1e-12,
    )
    assert err < 1e-9
    assert abs(value - 1.0) <= 10 * err + 1e-12


def _clipped_cosine_ring(a, b):
    """∫_0^{2π} max(0, a cos φ + b) dφ for a ≥ 0 (closed form)."""
    if b >= a:
        return 2 * np.pi * b
    if b <= -a:
        return 0.0
    p0 = np.arccos(-b / a)
    return 2 * (b * p0 + a * np.sin(p0))


@pytest.mark.parametrize("alpha", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("theta_o_deg", [0.0, 30.0, 60.0, 85.0])
def test_smith_g1_conserves_projected_area(alpha, theta_o_deg):
    """G1(ω_o) ∫ max(0, ω_o·ω_m) D(ω_m) dω_m = cos θ_o (Heitz 2014, eq. 20,
    which Smith's G1 = 1/(1 + Λ) satisfies exactly for GGX); G1 is smith_g2
    with cos θ_r = 1.  The φ integral is closed form, the θ one adaptive
    (breakpoint where the clipped cosine starts to bite, θ_m = 90° − θ_o)."""
    to = np.deg2rad(theta_o_deg)

    def ring(t):
        return _clipped_cosine_ring(np.sin(to) * np.sin(t), np.cos(to) * np.cos(t))

    pts = sorted(p for p in (alpha / 4, alpha, 4 * alpha, np.pi / 2 - to) if 0 < p < np.pi / 2)
    value, err = integrate.quad(lambda t: ggx_distribution(np.cos(t), alpha) * ring(t) * np.sin(t),
                                0.0, np.pi / 2, points=pts, limit=400, epsabs=1e-13, epsrel=1e-12)
    g1 = smith_g2(np.cos(to), 1.0, alpha)
    assert err < 1e-9
    assert abs(g1 * value - np.cos(to)) <= 10 * err + 1e-12


def test_smith_g2_bounds_and_normal_incidence():
    """0 ≤ G1(i)·G1(r) ≤ G2 ≤ min(G1(i), G1(r)) ≤ 1 (height correlation lies
    between independence and full correlation, Heitz 2014 §6), and G2 = 1
    when both directions are normal.  Slack: a few ulps of rounding."""
    c = np.cos(np.deg2rad(np.linspace(0.0, 90.0, 91)))
    ci, cr = np.meshgrid(c, c, indexing="ij")
    for alpha in ALPHAS:
        g2 = smith_g2(ci, cr, alpha)
        g1i, g1r = smith_g2(ci, 1.0, alpha), smith_g2(cr, 1.0, alpha)
        assert np.all(np.isfinite(g2)) and np.all((g2 >= 0.0) & (g2 <= 1.0))
        assert np.all(g2 >= g1i * g1r * (1 - 1e-14))
        assert np.all(g2 <= np.minimum(g1i, g1r) * (1 + 1e-14))
        assert smith_g2(1.0, 1.0, alpha) == 1.0
        assert np.all(smith_g2(0.0, c, alpha) == 0.0)
    assert np.all(smith_g2(-0.3, 0.8, 0.3) == 0.0)
    # small α: barely any masking away from grazing
    assert smith_g2(np.cos(np.deg2rad(60)), np.cos(np.deg2rad(60)), 1e-3) > 1 - 1e-5


def test_schlick_end_points():
    f0 = np.array([0.04, 0.5, 0.97])
    assert np.array_equal(schlick_fresnel(1.0, f0), f0)
    assert np.array_equal(schlick_fresnel(0.0, f0), np.ones(3))
    f = schlick_fresnel(np.linspace(0, 1, 11), f0)
    assert f.shape == (11, 3) and np.all(np.diff(f, axis=0) <= 0)  # falls toward normal incidence


# -- the microfacet BRDF ---------------------------------------------------------


def _directional_albedo(theta_r, alpha, n_theta, n_phi):
    """E(ω_r) = ∫ f(ω_i, ω_r) cos θ_i dω_i of a white metal, integrated over
    the half vector: ω_i = 2(ω_r·h)h − ω_r, dω_i = 4 (ω_r·h) dω_h (Walter et
    al. 2007, eq. 14).  θ_h: Gauss–Legendre with n_theta nodes on each of
    geometrically growing sub-intervals (the lobe's scale is α); φ_h:
    midpoint rule with n_phi nodes."""
    edges = [0.0] + [e for e in alpha * 2.0 ** np.arange(-3, 12) if e < np.pi / 2] + [np.pi / 2]
    x, w = np.polynomial.legendre.leggauss(n_theta)
    th, wt = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        th.append((a + b) / 2 + (b - a) / 2 * x)
        wt.append((b - a) / 2 * w)
    th, wt = np.concatenate(th), np.concatenate(wt)
    ph = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    h = spherical_to_vector(th[:, None], ph[None, :])
    wr = spherical_to_vector(theta_r, 0.0)
    rh = h @ wr
    wi = 2 * rh[..., None] * h - wr
    f = microfacet_brdf(wi, wr, np.ones(3), alpha, 1.0)[..., 0]
    integrand = np.where(rh > 0, f * np.maximum(wi[..., 2], 0.0) * 4 * rh, 0.0) * np.sin(th)[:, None]
    return float(np.sum(integrand * wt[:, None]) * 2 * np.pi / n_phi)


@pytest.mark.parametrize("alpha", [0.05, 0.2, 0.6, 1.0])
@pytest.mark.parametrize("theta_r_deg", [0.0, 45.0, 80.0])
def test_white_furnace_single_scattering_loses_energy(alpha, theta_r_deg):
    """A white metal (F = 1) reflects at most all the light: E(ω_r) ≤ 1.
    The quadrature error is estimated by doubling both resolutions
    (|E_2n − E_n| bounds the error of E_2n for any order ≥ 1)."""
    tr = np.deg2rad(theta_r_deg)
    coarse = _directional_albedo(tr, alpha, 12, 192)
    fine = _directional_albedo(tr, alpha, 24, 384)
    tol = abs(fine - coarse) + 1e-12
    assert fine <= 1.0 + tol
    if alpha <= 0.05 and theta_r_deg == 0.0:
        # D's mass beyond θ_h = 45° (where ω_i leaves the hemisphere) is
        # α²/(α² + 1) = 0.25 %, and masking at tan θ_i ≈ 2α is ~α⁴: E ≈ 1.
        assert fine >= 0.99 - tol


@pytest.mark.parametrize("theta_r_deg", [0.0, 30.0, 60.0, 80.0])
def test_white_metal_albedo_at_alpha_one_has_a_closed_form(theta_r_deg):
    """At α = 1, D = 1/π and the height-correlated G2 = 2 c_i c_r/(c_i + c_r)
    (Heitz 2014, eq. 99 with Λ = (1/c − 1)/2), so with F = 1
    f = 1/(2π (c_i + c_r)) and E(μ) = ∫_0^1 c/(c + μ) dc = 1 − μ ln(1 + 1/μ).
    The integrand is smooth in θ_i: Gauss–Legendre converges fast; the
    tolerance is the change on doubling the nodes."""
    mu = np.cos(np.deg2rad(theta_r_deg))
    wr = _dirs(theta_r_deg, 0.0)

    def albedo(n):
        x, w = np.polynomial.legendre.leggauss(n)
        th, wt = (x + 1) * np.pi / 4, w * np.pi / 4
        ph = (np.arange(2 * n) + 0.5) * np.pi / n
        wi = spherical_to_vector(th[:, None], ph[None, :])
        f = microfacet_brdf(wi, wr, np.ones(3), 1.0, 1.0)[..., 0]
        return float(np.sum(f * (np.cos(th) * np.sin(th) * wt)[:, None]) * np.pi / n)

    coarse, fine = albedo(48), albedo(96)
    assert abs(fine - (1 - mu * np.log1p(1 / mu))) <= abs(fine - coarse) + 1e-12


def test_microfacet_brdf_is_reciprocal():
    rng = np.random.default_rng(5)
    wi = spherical_to_vector(rng.uniform(0, np.pi / 2, 500), rng.uniform(0, 2 * np.pi, 500))
    wr = spherical_to_vector(rng.uniform(0, np.pi / 2, 500), rng.uniform(0, 2 * np.pi, 500))
    albedo = rng.uniform(0, 1, (500, 3))
    alpha = rng.uniform(0.01, 1.0, 500)
    metal = rng.uniform(0, 1, 500)
    a = microfacet_brdf(wi, wr, albedo, alpha, metal)
    b = microfacet_brdf(wr, wi, albedo, alpha, metal)
    # ω_i·h and ω_r·h agree only up to rounding; F's 5th power amplifies ×5
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=0)


def test_microfacet_brdf_mirror_peak_and_diffuse_floor():
    """At normal incidence and view, D = 1/(π α²), G2 = 1, F = F0: the
    specular term is F0/(4π α²); a dielectric adds albedo/π."""
    z = np.array([0.0, 0.0, 1.0])
    for alpha in ALPHAS:
        f = microfacet_brdf(z, z, np.array([0.2, 0.5, 0.8]), alpha, 0.0)
        np.testing.assert_allclose(f, np.array([0.2, 0.5, 0.8]) / np.pi + 0.04 / (4 * np.pi * alpha**2), rtol=1e-14)
        g = microfacet_brdf(z, z, np.array([0.2, 0.5, 0.8]), alpha, 1.0)
        np.testing.assert_allclose(g, np.array([0.2, 0.5, 0.8]) / (4 * np.pi * alpha**2), rtol=1e-14)


@pytest.mark.parametrize("alpha", [1e-3, 1.0, 0.0])
def test_microfacet_is_finite_at_grazing_and_zero_below_the_horizon(alpha):
    phis = np.deg2rad(np.arange(0, 360, 45.0))
    thetas = np.deg2rad([0.0, 45.0, 89.99, 90.0, 90.5, 120.0, 180.0])
    d = spherical_to_vector(thetas[:, None], phis[None, :]).reshape(-1, 3)
    wi, wr = d[:, None, :], d[None, :, :]
    f = microfacet_brdf(wi, wr, np.full(3, 0.7), alpha, 0.5)
    assert np.all(np.isfinite(f)) and np.all(f >= 0)
    below = (wi[..., 2] <= 0) | (wr[..., 2] <= 0)
    assert np.all(f[below] == 0.0)
    assert np.all(f[~below] > 0.0)
    # both at 89.99° in the plane of incidence: the half vector is the normal
    g = microfacet_brdf(_dirs(89.99, 0), _dirs(89.99, 180), np.ones(3), alpha, 1.0)
    assert np.all(np.isfinite(g))
    assert np.all(np.isfinite(ggx_distribution(np.array([0.0, 1e-9, 0.5, 1.0]), alpha)))


def test_microfacet_material_matches_the_brdf_and_spans_its_ranges():
    m = MicrofacetMaterial(24, 20, seed=1)
    assert set(np.unique(m.regions)) <= set(mm.MICROFACET_REGIONS) and len(np.unique(m.regions)) >= 2
    assert 0.08 <= m.alpha.min() and m.alpha.max() <= 0.6
    assert np.all((m.albedo >= 0) & (m.albedo <= 1))
    d = _test_directions()
    got = m.values(d, d, rows=slice(5, 9))
    want = microfacet_brdf(d[None, :, None, None, :], d[:, None, None, None, :], m.albedo[5:9], m.alpha[5:9],
                           m.metalness[5:9]) * np.maximum(d[None, :, 2], 0)[:, :, None, None, None]
    # the material forms D·G2·F/(4 cos θ_r), the BRDF D·G2·F/(4 cos θ_i cos θ_r)·cos θ_i
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300)
    assert np.all(np.isfinite(got))


def test_microfacet_material_extremes():
    m = MicrofacetMaterial(4, 6, seed=0)
    m.alpha[:2] = 1e-3
    m.alpha[2:] = 1.0
    d = np.concatenate([_dirs(np.array([0, 89.99, 90, 95]), np.array([0, 30, 60, 90])), bonn81().vectors[:3]])
    v = m.values(d, d)
    assert np.all(np.isfinite(v)) and np.all(v >= 0)
    below = (d[:, 2] <= 0)
    assert np.all(v[below] == 0) and np.all(v[:, below] == 0)


# -- the height field ----------------------------------------------------------


def test_flat_height_field_is_its_local_brdf_times_cos():
    """Round trip: no relief → no shift, no shadow, normal = z, so the value is
    microfacet_brdf(metalness 0)·cos θ_i of each texel's albedo and α."""
    rng = np.random.default_rng(2)
    rows, cols = 5, 7
    albedo = rng.uniform(0.05, 0.95, (rows, cols, 3))
    alpha = rng.uniform(0.05, 0.8, (rows, cols))
    hf = HeightFieldMaterial(rows, cols, height=np.full((rows, cols), 0.1), albedo=albedo, alpha=alpha)
    d = _test_directions()
    got = hf.values(d, d)
    want = microfacet_brdf(d[None, :, None, None, :], d[:, None, None, None, :], albedo, alpha, 0.0)
    want = want * d[None, :, 2, None, None, None]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300)
    assert np.array_equal(hf.visible_points(d)[..., 1], np.broadcast_to(np.arange(cols), (len(d), rows, cols)))


def _ridge(rows=4, cols=64, c0=20, height=4.0, half_width=2.0):
    x = np.arange(cols, dtype=float)
    h = height * np.maximum(0.0, 1.0 - np.abs(x - c0) / half_width)
    return HeightFieldMaterial(rows, cols, height=np.broadcast_to(h, (rows, cols)), albedo=0.5, alpha=0.3)


def test_ridge_shadows_a_texel_behind_it_under_a_grazing_light():
    """Ridge 4 texels tall at column 20 (base 18–22); texel 24 lies 4 texels
    to its +x side.  A light at 80° from −x reaches height 4·cot 80° = 0.7
    over the ridge: shadowed (no ambient: exactly 0).  From +x the ray
    wraps round the 64-texel tile and meets the ridge 58 texels on, at
    height 10 > 4: lit, the flat-ground value."""
    hf = _ridge()
    normal = np.array([[0.0, 0.0, 1.0]])
    from_ridge, from_open = _dirs(80.0, 180.0), _dirs(80.0, 0.0)
    v = hf.values(normal, np.stack([from_ridge, from_open]))
    assert np.all(v[0, 0, :, 24] == 0.0)
    flat = microfacet_brdf(from_open, normal[0], np.full(3, 0.5), 0.3, 0.0) * from_open[2]
    np.testing.assert_allclose(v[0, 1, :, 24], np.broadcast_to(flat, (4, 3)), rtol=1e-12)
    maps = hf.shadow_maps(np.stack([from_ridge, from_open]))
    # the crest's shadow reaches 4·tan 80° = 22.7 texels: texel 42 sees the
    # crest 0.12 texels above its ray, texel 43 0.06 below; the lit face
    # (18–20) and the ground on the light's side are lit
    assert np.all(maps[0, :, 21:43] == 0)
    assert np.all(maps[0, :, 43:] == 1) and np.all(maps[0, :, :21] == 1)
    # from +x texels 62, 63 see the crest across the tile's wrap, 22 and 21
    # texels on, below 3.9 < 4: shadowed; texel 61 (23 texels, 4.06) is lit
    assert np.all(maps[1, :, 20:62] == 1) and np.all(maps[1, :, 62:] == 0)


def test_ridge_masks_the_ground_behind_it_from_a_grazing_view():
    """Texel 17 lies 3 texels to the −x side of the ridge's crest (ground at
    the mean plane's −0.125).  Viewed at 80° from +x its ray passes x = 20 at
    height 0.53 < 4: it shows the ridge's +x face, x ∈ [20, 22]; viewed from
    −x it shows the ground, which lies below the reference plane and so
    0.125·tan 80° = 0.7 texels away from the camera, toward +x."""
    hf = _ridge()
    pts = hf.visible_points(np.stack([_dirs(80.0, 0.0), _dirs(80.0, 180.0), [0.0, 0.0, 1.0]]))
    assert np.all((pts[0, :, 17, 1] >= 20.0) & (pts[0, :, 17, 1] <= 22.0))
    mean = 4.0 * 2.0 / 64  # the ridge's cross-section over the tile width
    np.testing.assert_allclose(pts[1, :, 17, 1], 17.0 + mean * np.tan(np.deg2rad(80.0)), atol=1e-9)
    assert np.array_equal(pts[2, ..., 1], np.broadcast_to(np.arange(64.0), (4, 64)))
    # the face seen is lit from +x and darker than flat ground at normal light
    v = hf.values(np.stack([_dirs(80.0, 0.0), [0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]]))
    assert np.all(v[0, 0, :, 17] < v[1, 0, :, 17])


def test_default_weave_has_relief_shadows_and_parallax_and_wraps():
    hf = HeightFieldMaterial(32, 32, seed=0)
    assert hf.height.shape == (64, 64) and abs(hf.height.mean()) < 1e-12
    assert 1.5 < hf.height.max() - hf.height.min() < 5.0
    d = bonn81().vectors
    maps = hf.shadow_maps(d)
    assert np.all(maps[0] == 1) and 0.05 < 1 - maps[-1].mean() < 0.9  # grazing lights cast shadows
    pts = hf.visible_points(d[[0, -1]])
    assert np.abs(pts[1, ..., 1] - np.arange(32)).max() > 1.0  # oblique views shift the texture
    # periodic: a texel's neighbourhood across the tile edge is continuous
    h = hf.height
    assert np.abs(h[:, 0] - h[:, -1]).max() <= np.abs(np.diff(h, axis=1)).max()
    assert np.abs(h[0] - h[-1]).max() <= np.abs(np.diff(h, axis=0)).max()


def test_height_field_is_finite_at_grazing_and_zero_below_the_horizon():
    hf = HeightFieldMaterial(16, 16, seed=3)
    d = np.concatenate([_dirs(np.array([0.0, 60.0, 89.99, 90.0, 100.0]), np.array([10.0, 100.0, 200.0, 0.0, 0.0]))])
    v = hf.values(d, d)
    assert np.all(np.isfinite(v)) and np.all(v >= 0)
    assert np.all(v[d[:, 2] <= 0] == 0) and np.all(v[:, d[:, 2] <= 0] == 0)


def test_shadow_memo_does_not_change_values():
    d = _test_directions()
    hf = HeightFieldMaterial(12, 16, seed=1)
    a = hf.values(d, d[::-1])
    b = hf.values(d, d)
    fresh = HeightFieldMaterial(12, 16, seed=1).values(d, d)
    assert np.array_equal(b, fresh)
    assert np.array_equal(a[:, ::-1], fresh)


# -- every material -----------------------------------------------------------

MAKERS = {
    "lafortune": lambda rows, cols, seed: lafortune_material(rows, cols, seed),
    "microfacet": MicrofacetMaterial,
    "heightfield": HeightFieldMaterial,
}


@pytest.mark.parametrize("name", list(MAKERS))
def test_material_contract_stripes_and_seeds(name):
    make = MAKERS[name]
    d = _test_directions()
    m = make(12, 16, 4)
    assert m.name == name and (m.rows, m.cols) == (12, 16)
    whole = m.values(d, d)
    assert whole.shape == (len(d), len(d), 12, 16, 3) and whole.dtype == np.float64
    assert np.all(np.isfinite(whole)) and np.all(whole >= 0)
    for r0, r1 in [(0, 5), (5, 12), (11, 12)]:
        np.testing.assert_allclose(make(12, 16, 4).values(d, d, rows=slice(r0, r1)), whole[:, :, r0:r1],
                                   rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(m.values(d[:5], d[3:9]), whole[:5, 3:9], rtol=1e-12, atol=1e-300)
    assert np.array_equal(make(12, 16, 4).values(d, d), whole)
    assert not np.allclose(make(12, 16, 5).values(d, d), whole)
    # numerical rank of the (direction pair × texel) matrix, far above
    # rounding (~1e-13): the Lafortune material is exactly rank ≤ 4 (cos θ_i
    # times ρ_d, plus one fixed lobe per region); the others are not low rank
    s = np.linalg.svd(whole[..., 1].reshape(len(d) ** 2, -1), compute_uv=False)
    if name == "lafortune":
        assert s[4] <= 1e-10 * s[0]
    else:
        assert s[5] > 1e-6 * s[0]
    if name == "heightfield":
        assert s[10] > 1e-2 * s[0]


def test_lafortune_material_is_btf_value():
    params, _ = default_material(SampleGrid(9, 12, 1e-4), seed=2)
    m = lafortune_material(9, 12, seed=2)
    assert np.array_equal(m.params.rho_d, params.rho_d)
    d = bonn81().vectors[::3]
    got = m.values(d, d, rows=slice(2, 6))
    p = params[2:6][:, :, None, None]
    want = np.moveaxis(btf_value(p, d[None, :, :], d[:, None, :], cos_included=True), (0, 1), (2, 3))
    np.testing.assert_array_equal(got, want)
    assert LafortuneMaterial(params, name="x").name == "x"
    below = m.values(_dirs(np.array([100.0]), np.array([0.0])), d)
    assert np.all(below == 0)


def test_rig_sim_material_re_exports_the_definition():
    from btfkit.rig.sim import material as sim

    for name in ("REGIONS", "region_map", "default_material", "material_region_interior"):
        assert getattr(sim, name) is getattr(mm, name)
    p, regions = sim.default_material(SampleGrid(6, 9, 1e-4), 0)
    assert p.rho_d.shape == (6, 9, 3) and set(np.unique(regions)) == set(sim.REGIONS)


def test_bad_directions_are_refused():
    m = MicrofacetMaterial(4, 4)
    with pytest.raises(ValueError):
        m.values(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        HeightFieldMaterial(4, 4, height=np.zeros((5, 4)))


# -- render_material_cube ------------------------------------------------------


def test_render_material_cube_round_trip_and_noise(tmp_path):
    from btfkit.fitting.synthetic import material_rms, render_material_cube
    from btfkit.store.cube import open_cube

    m = MicrofacetMaterial(20, 12, seed=3)
    d = bonn81().vectors[::5]
    values = m.values(d, d)
    cube = render_material_cube(tmp_path / "clean.zarr", m, d, d, tile=8)
    again = open_cube(tmp_path / "clean.zarr")
    assert again.shape == values.shape and again.attrs["source"] == "synthetic:microfacet" and again.cos_included
    data = np.asarray(again.data[:])
    # float32 storage: half an ulp, 2⁻²⁴ relative
    np.testing.assert_allclose(data, values, rtol=2.0**-24, atol=1e-45)
    assert not np.asarray(cube.mask[:]).any()
    np.testing.assert_allclose(again.view_dirs[:, 3, 4], d.astype(np.float32))

    sigma = 0.01
    noisy = np.asarray(render_material_cube(tmp_path / "noisy.zarr", m, d, d, tile=8, noise_sigma=sigma,
                                            seed=7).data[:])
    # the noise of stripe i is default_rng([7, i]) over the stripe's values
    want = values.copy()
    for i, r0 in enumerate(range(0, 20, 8)):
        r1 = min(r0 + 8, 20)
        want[:, :, r0:r1] += np.random.default_rng([7, i]).normal(0.0, sigma, want[:, :, r0:r1].shape)
    np.testing.assert_allclose(noisy, want, rtol=2.0**-24, atol=1e-45)
    e = (noisy - values).ravel()
    n = e.size
    assert abs(e.mean()) < 5 * sigma / np.sqrt(n)
    assert abs(e.std() / sigma - 1) < 5 / np.sqrt(2 * n)
    assert material_rms(m, d, d, rows_per_block=7) == pytest.approx(np.sqrt(np.mean(values**2)), rel=1e-12)
