"""Every representation a fit holds, drawn by the shaders: factorized and
local (clustered) bases without lobes, hybrids of lobes and a basis,
guided fits (a factorization whose interpolation the lobes guide), the
rank limit, and refusal of bases the GPU cannot hold.

Fits are built by hand (8 × 8 texels, every 6th Bonn 81 direction as views
and lights, the luma-chroma transform with groups (Y), (B − Y, R − Y)),
written with ``write_fit`` and loaded with ``load_material``; the CPU
reference is :func:`btfkit.reflectance.basis.interpolated_values` of the
basis as stored; for a guided fit :func:`btfkit.fitting.evaluate.evaluate`
and its per-texel form in ``btfkit.viewer.residual``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from btfkit.errors import DataError, FormatError
from btfkit.fitting.evaluate import evaluate
from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.reflectance import LafortuneParams, btf_value
from btfkit.reflectance.basis import LUMA_CHROMA, BasisTerm, basis_term, interpolated_values, table_values
from btfkit.store.fit import FitResult, read_fit, write_fit
from btfkit.viewer.material import Material, Residual, load_material
from btfkit.viewer.mesh import plane_mesh
from btfkit.viewer.render import evaluate_texels_gl
from btfkit.viewer.residual import (
    MAX_RESIDUAL_RANK, WALK_TOLERANCE, equal_area, filter_taps, guide_table_value, interpolation_weights,
    residual_value,
)
from btfkit.viewer.scene import Light, render_mesh

from .test_render import ULP, U, gamma, shader_error_bound

ROWS = COLS = 8
GROUPS = ((0,), (1, 2))
U16 = 2.0**-11  # float16 unit roundoff
SUB16 = 2.0**-25  # half the smallest float16 subnormal: the absolute rounding error below 2^-14


def _dirs():
    return bonn81().vectors[::6]  # 14 directions over every ring


def make_term(seed: int, clusters: int = 1, ranks=(3, 2)) -> BasisTerm:
    """A random basis in luma-chroma space: mostly positive bases and luma
    coefficients (so renders are visible), chroma coefficients of both
    signs, clusters in blocks with a few strays (borders inside the map)."""
    rng = np.random.default_rng(seed)
    d = _dirs()
    V = L = len(d)
    h = tuple(rng.uniform(-0.3, 1.0, (clusters, k, V, L)) for k in ranks)
    for hg in h:
        hg[:, 0] = rng.uniform(0.3, 1.0, hg[:, 0].shape)  # a positive first function per group
    s = (np.concatenate([rng.uniform(0.05, 0.6, (ROWS, COLS, 1, 1)),
                         rng.normal(0, 0.1, (ROWS, COLS, 1, ranks[0] - 1))], axis=-1),
         rng.normal(0, 0.05, (ROWS, COLS, 2, ranks[1])))
    rows, cols = np.mgrid[:ROWS, :COLS]
    cluster = ((rows // 3) + 2 * (cols // 4)) % clusters
    stray = rng.random((ROWS, COLS)) < 0.15
    cluster[stray] = rng.integers(0, clusters, stray.sum())
    return BasisTerm(LUMA_CHROMA, GROUPS, h, s, cluster.astype(np.int32), d, d)


def lobes(seed: int, k: int) -> LafortuneParams:
    """float16-exact Lafortune maps (no storage error to account for)."""
    rng = np.random.default_rng(seed)
    if k == 0:
        z = np.zeros((ROWS, COLS, 3))
        return LafortuneParams(z, z.copy(), np.zeros((ROWS, COLS, 0, 3)), np.zeros((ROWS, COLS, 0)))
    c = np.broadcast_to(np.array([-1.0, -1.0, 1.0]), (ROWS, COLS, k, 3)) * rng.uniform(0.7, 1.0, (ROWS, COLS, k, 1))
    p = LafortuneParams(rng.uniform(0, 0.3, (ROWS, COLS, 3)), rng.uniform(0.1, 1, (ROWS, COLS, 3)), c,
                        rng.uniform(5, 50, (ROWS, COLS, k)))
    return p.astype(np.float16).astype(np.float64)


def write(path, model: str, term: BasisTerm, n_lobes: int = 0, cos_included: bool = True, seed: int = 0):
    z = np.zeros((ROWS, COLS))
    attrs = {"model": model, "pitch_m": 1e-3, "cos_included": cos_included, "n_lobes": n_lobes}
    p = lobes(seed, n_lobes)  # a guided fit's guide: ρ_d and ρ_s as derived from its table, C and n
    write_fit(path, FitResult(p, z, z.copy(), attrs, basis=term))
    return path


@pytest.fixture(scope="module")
def fits(tmp_path_factory):
    root = tmp_path_factory.mktemp("representations")
    return {
        "factorized": write(root / "factorized", "factorized", make_term(1, 1, (4, 3))),
        "local": write(root / "local", "local", make_term(2, 3, (3, 2))),
        "hybrid": write(root / "hybrid", "hybrid", make_term(3, 2, (2, 2)), n_lobes=1, seed=3),
        "guided": write(root / "guided", "guided", make_term(4, 1, (3, 2)), n_lobes=1, seed=4),
    }


# --- the bound ------------------------------------------------------------------


def _weight_error(lookup, w):
    """Float32 error of one direction's interpolation weights, times 3
    vertices (tests/viewer/test_residual.py derives it: q's ≤ 10 ulp, the
    barycentric transform's γ_3, the walk tolerance and the clamping)."""
    q = np.abs(equal_area(w))
    t_max = np.abs(lookup.transform).max()
    dq = 10 * ULP * q.sum(-1) + 2 * U * (q.sum(-1) + np.abs(lookup.origin).max() * 2)
    return 3 * (2 * t_max * dq + gamma(3) * 2 * t_max * 4.0 + 3 * WALK_TOLERANCE)


def basis_bound(res: Residual, s, cluster, wi, wr):
    """|GL − CPU| of s·H_c for float64 s (..., 3, K) and H as stored, per
    channel: the float16 rounding of s (u16 relative, 2^-25 absolute below
    the normal range), the float32 rounding of H (U relative), both against
    max|H_c,k| (the interpolation is convex); then the shader's float32
    weights and sums on Σ_k |s_k| max|H_c,k|: 3 products and 2 sums per
    direction axis, a 4-term dot, the groups' sum and ≤ 4 clusters:
    γ(14 + G) of it."""
    s = np.asarray(s, dtype=np.float64)
    s16 = s.astype(np.float16).astype(np.float64)
    hmax = np.abs(res.bases).max(axis=(2, 3))[np.asarray(cluster)]  # (..., K)
    storage = np.einsum("...ck,...k->...c", np.abs(s - s16), hmax) \
        + np.einsum("...ck,...k->...c", np.abs(s16), U * hmax)
    scale = np.einsum("...ck,...k->...c", np.abs(s16), hmax * (1 + U))
    dw = _weight_error(res.lights, wi) + _weight_error(res.views, wr)
    groups = -(-res.rank // 4)
    return storage + scale * dw[..., None] + gamma(14 + groups) * scale + 1e-30


def _hemisphere(rng, n, max_deg=80.0):
    theta = np.arccos(rng.uniform(np.cos(np.deg2rad(max_deg)), 1.0, n))
    return spherical_to_vector(theta, rng.uniform(0, 2 * np.pi, n)).astype(np.float32).astype(np.float64)


def _grid(material: Material, views, lights):
    """The material tiled so that texel (v·R + r, l·C + c) is texel (r, c)
    seen from views[v] under lights[l]: (params, residual, wi, wr, to_map)."""
    V, L = len(views), len(lights)

    def tiled(x):
        return np.tile(np.asarray(x), (V, L) + (1,) * (np.ndim(x) - 2))

    def to_map(a):  # (V, L, R, C, …) → (V·R, L·C, …)
        return np.ascontiguousarray(np.moveaxis(a, 2, 1).reshape((V * ROWS, L * COLS) + a.shape[4:]))

    p = material.params
    big = LafortuneParams(tiled(p.rho_d), tiled(p.rho_s), tiled(p.lobe_c), tiled(p.lobe_n))
    r = material.residual
    big_res = dataclasses.replace(r, s=tiled(r.s), cluster=None if r.cluster is None else tiled(r.cluster))
    wi = np.broadcast_to(lights[None, :, None, None], (V, L, ROWS, COLS, 3))
    wr = np.broadcast_to(views[:, None, None, None], (V, L, ROWS, COLS, 3))
    return big, big_res, to_map(wi), to_map(wr), to_map


def _cluster_map(res: Residual):
    return np.zeros((ROWS, COLS), np.int64) if res.cluster is None else np.asarray(res.cluster)


# --- GL against the CPU reference ---------------------------------------------------


@pytest.mark.parametrize("model", ["factorized", "local", "hybrid"])
@pytest.mark.parametrize("where", ["measured", "between"])
def test_gl_matches_interpolated_values(gl_ctx, fits, model, where):
    """Every texel at every (view, light) pair: GL − (lobes + interpolated_values)
    within the float16/float32 bound, and the values large against it."""
    path = fits[model]
    term = read_fit(path).basis
    material = load_material(path)
    assert material.model == model and material.residual.rank == term.rank
    assert material.residual.n_clusters == term.n_clusters
    if where == "measured":
        views = term.view_dirs.astype(np.float32).astype(np.float64)
        lights = term.light_dirs.astype(np.float32).astype(np.float64)
    else:
        rng = np.random.default_rng(11)
        views, lights = _hemisphere(rng, 9), _hemisphere(rng, 9)
    big, big_res, wi, wr, to_map = _grid(material, views, lights)
    gl = evaluate_texels_gl(big, wi, wr, residual=big_res, ctx=gl_ctx)
    basis = to_map(interpolated_values(term, views, lights))
    if where == "measured":  # at the table's own directions the interpolation is the table
        unit = [d / np.linalg.norm(d, axis=1, keepdims=True) for d in (term.view_dirs, term.light_dirs)]
        np.testing.assert_allclose(interpolated_values(term, *unit), table_values(term), rtol=0, atol=1e-12)
    ref = btf_value(big, wi, wr) + basis
    cl = np.tile(_cluster_map(material.residual), (len(views), len(lights)))
    # the viewer's CPU reference of a texel is the basis module's
    np.testing.assert_allclose(residual_value(big_res.s, big_res.h, big_res.lights, big_res.views, wi, wr,
                                              big_res.cluster), basis, rtol=1e-12, atol=1e-12)
    # + U|ref|: the rounding of lobes + basis
    bound = shader_error_bound(big, wi, wr) + basis_bound(big_res, big_res.s, cl, wi, wr) + U * np.abs(ref)
    assert np.isfinite(gl).all()
    excess = np.abs(gl - ref) / bound
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 1.0, f"texel {worst[:2]}: GL {gl[worst]!r}, CPU {ref[worst]!r}, bound {bound[worst]!r}"
    assert np.median(np.abs(basis) / bound) > 50  # the basis is really there


def test_local_fit_nearest_texels_equal_per_cluster_evaluation(gl_ctx, fits):
    """Nearest filtering through the mesh path (texel_at_uv) at random points
    inside texels: each fragment is its texel's coefficients on its own
    cluster's basis — as a single-basis material of that cluster renders it
    and as the CPU evaluates that cluster's term."""
    term = read_fit(fits["local"]).basis
    material = load_material(fits["local"])
    res = material.residual
    rng = np.random.default_rng(5)
    n = 48
    texel = rng.integers(0, [ROWS, COLS], (n, n, 2))
    inside = (rng.integers(1, 64, (n, n, 2)) / 64.0)  # dyadic: exact in float32
    uv = (texel[..., ::-1] + inside) / np.array([COLS, ROWS])
    wi = _hemisphere(rng, n * n).reshape(n, n, 3)
    wr = _hemisphere(rng, n * n).reshape(n, n, 3)
    # the same directions in every fragment of a texel are not needed: each
    # fragment carries its own
    gl = evaluate_texels_gl(material.params, wi, wr, residual=res, uv=uv, linear=False, repeat=True, ctx=gl_ctx)
    s_rgb, h = term.rgb_form()
    r, c = texel[..., 0], texel[..., 1]
    cl = term.cluster[r, c]
    assert len(np.unique(cl)) == term.n_clusters
    ref = np.zeros((n, n, 3))
    per_cluster_gl = np.zeros((n, n, 3))
    lookups = (res.lights, res.views)
    for q in range(term.n_clusters):
        one = basis_term(s_rgb, h[q], term.view_dirs, term.light_dirs)  # every texel on cluster q's basis
        at = cl == q
        vals = np.stack([interpolated_values(one, wr[i, j], wi[i, j], rows=slice(r[i, j], r[i, j] + 1),
                                             lookups=lookups)[0, 0, 0, c[i, j]] for i, j in zip(*np.nonzero(at))])
        ref[at] = vals
        single = Residual(res.s, res.bases[q], res.lights, res.views)
        per_cluster_gl[at] = evaluate_texels_gl(material.params, wi, wr, residual=single, uv=uv, linear=False,
                                                repeat=True, ctx=gl_ctx)[at]
    bound = basis_bound(res, s_rgb[r, c], cl, wi, wr)
    assert np.all(np.abs(gl - ref) <= bound)
    assert np.all(np.abs(gl - per_cluster_gl) <= bound)
    assert np.median(np.abs(ref) / bound) > 50


@pytest.mark.parametrize("repeat", [False, True])
def test_linear_filter_blends_values_not_coefficients_across_clusters(gl_ctx, fits, repeat):
    """Bilinear filtering of a clustered material is the bilinear blend of
    the four taps' *values*, each on its own cluster's basis (filter_taps:
    GL's footprint, wrapped or clamped); blending coefficients across a
    border and using one cluster's basis would be far outside the bound."""
    term = read_fit(fits["local"]).basis
    material = load_material(fits["local"])
    res = material.residual
    rng = np.random.default_rng(6 + repeat)
    n = 56
    lo, hi = (-0.3, 1.3) if repeat else (-0.1, 1.1)
    uv = rng.integers(int(lo * 256), int(hi * 256), (n, n, 2)) / 256.0  # dyadic: exact weights in float32
    wi = _hemisphere(rng, n * n).reshape(n, n, 3)
    wr = _hemisphere(rng, n * n).reshape(n, n, 3)
    gl = evaluate_texels_gl(material.params, wi, wr, residual=res, uv=uv, linear=True, repeat=repeat, ctx=gl_ctx)
    rows, cols, w = filter_taps(uv, (ROWS, COLS), linear=True, repeat=repeat)
    s_rgb = np.asarray(res.s)
    cl = term.cluster[rows, cols]  # (n, n, 4)
    taps = np.stack([residual_value(s_rgb[rows[..., t], cols[..., t]], res.h, res.lights, res.views, wi, wr,
                                    cl[..., t]) for t in range(4)], axis=-2)  # (n, n, 4, 3)
    ref = np.einsum("...t,...tc->...c", w, taps)
    tap_bounds = np.stack([basis_bound(res, s_rgb[rows[..., t], cols[..., t]], cl[..., t], wi, wr)
                           for t in range(4)], axis=-2)
    scale = np.stack([np.einsum("...ck,...k->...c", np.abs(s_rgb[rows[..., t], cols[..., t]]),
                                np.abs(res.bases).max(axis=(2, 3))[cl[..., t]]) for t in range(4)], axis=-2)
    bound = np.einsum("...t,...tc->...c", w, tap_bounds + gamma(4) * scale)  # + the blend's roundings
    excess = np.abs(gl - ref) / bound
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 1.0, f"fragment {worst[:2]}: GL {gl[worst]!r}, CPU {ref[worst]!r}, bound {bound[worst]!r}"
    # fragments whose footprint spans clusters (weights > 0 on two of them)
    mixed = np.array([[len(set(cl[i, j][w[i, j] > 0])) > 1 for j in range(n)] for i in range(n)])
    assert mixed.sum() > 100
    nearest = np.argmax(w, axis=-1)
    c_near = np.take_along_axis(cl, nearest[..., None], -1)[..., 0]
    blended_s = np.einsum("...t,...tck->...ck", w, np.stack([s_rgb[rows[..., t], cols[..., t]] for t in range(4)], -3))
    wrong = residual_value(blended_s, res.h, res.lights, res.views, wi, wr, c_near)
    assert np.median((np.abs(wrong - ref) / bound)[mixed].max(axis=-1)) > 10
    # and inside one cluster the value blend is the coefficient blend
    np.testing.assert_allclose(wrong[~mixed], ref[~mixed], rtol=1e-9, atol=1e-12)


# --- guided fits: lobes guide the interpolation of the basis ---------------------------


def guide_bound(material: Material, big: LafortuneParams, wi, wr):
    """|GL − CPU| of Σ_a Σ_b w_a w_b g(L_a, V_b), per channel: each of the 9
    lobe values within shader_error_bound (float16 parameters, the float32
    table directions the shader reads), the float32 weights (the basis's
    _weight_error on both axes) against max|g| over the whole table (a
    vertex of another triangle on an edge or at a table direction has a
    weight of about 0 but any value), and 2 products and 2 sums per axis:
    γ(8) of Σ w|g|."""
    res = material.residual
    ld, vd = res.table_directions()
    li, lw = interpolation_weights(res.lights, wi)
    vi, vw = interpolation_weights(res.views, wr)
    err = np.zeros(wi.shape[:-1] + (3,))
    total = np.zeros_like(err)
    for a in range(3):
        for b in range(3):
            w = (lw[..., a] * vw[..., b])[..., None]
            la, vb = ld[li[..., a]], vd[vi[..., b]]
            err += w * shader_error_bound(big, la, vb)
            total += w * np.abs(btf_value(big, la, vb))
    p = material.params[:, :, None, None]
    g_table = np.abs(btf_value(p, ld[None], vd[:, None])).max(axis=(2, 3))  # (R, C, 3) max over the table
    n_v, n_l = wi.shape[0] // ROWS, wi.shape[1] // COLS
    g_max = np.tile(g_table, (n_v, n_l, 1))
    dw = _weight_error(res.lights, wi) + _weight_error(res.views, wr)
    return err + dw[..., None] * g_max + gamma(8) * total


@pytest.mark.parametrize("where", ["measured", "between"])
def test_gl_draws_guided_fits_as_evaluate(gl_ctx, fits, where):
    """value = g(ω) + s·H(ω) − Σ w·g(table): GL within the bound of the
    fitting's own evaluation (at the table: the table itself), the viewer's
    per-texel CPU form equal to it, and the hybrid's sum (no correction) far
    outside the bound."""
    path = fits["guided"]
    fit = read_fit(path)
    term = fit.basis
    material = load_material(path)
    res = material.residual
    assert material.model == "guided" and res.guided and res.n_clusters == 1
    assert material.describe() == f"guided (1 lobe, basis rank {term.rank})"
    np.testing.assert_array_equal(res.table_directions()[0], term.light_dirs)  # as stored, not renormalised
    if where == "measured":
        views, lights = term.view_dirs, term.light_dirs  # float32 values, as stored
    else:
        rng = np.random.default_rng(12)
        lights = _hemisphere(rng, 9, max_deg=70.0)
        views = np.concatenate([_hemisphere(rng, 5), lights[:4] * [-1.0, -1.0, 1.0]])  # 4 mirror pairs: the peaks
    big, big_res, wi, wr, to_map = _grid(material, views, lights)
    assert big_res.guided
    gl = evaluate_texels_gl(big, wi, wr, residual=big_res, ctx=gl_ctx)
    ref = to_map(evaluate(fit, views, lights))
    g = btf_value(big, wi, wr)
    basis = residual_value(big_res.s, big_res.h, big_res.lights, big_res.views, wi, wr)
    corr = guide_table_value(big, big_res.lights, big_res.views, wi, wr, light_dirs=term.light_dirs,
                             view_dirs=term.view_dirs)
    if where == "measured":
        np.testing.assert_array_equal(ref, to_map(table_values(term)))
        # the formula's weights are (1, 0, 0) up to the rounding of the stored directions
        np.testing.assert_allclose(g + basis - corr, ref, rtol=0, atol=1e-6)
    else:
        np.testing.assert_allclose(g + basis - corr, ref, rtol=1e-12, atol=1e-12)
    cl = np.zeros(wi.shape[:2], np.int64)
    bound = (shader_error_bound(big, wi, wr) + basis_bound(big_res, big_res.s, cl, wi, wr)
             + guide_bound(material, big, wi, wr) + gamma(2) * (np.abs(g) + np.abs(basis) + np.abs(corr))
             + np.abs(g + basis - corr - ref))  # at the table: evaluate snaps to it (≤ 1e-6, above)
    assert np.isfinite(gl).all()
    excess = np.abs(gl - ref) / bound
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 1.0, f"texel {worst[:2]}: GL {gl[worst]!r}, CPU {ref[worst]!r}, bound {bound[worst]!r}"
    assert np.median(np.abs(ref) / bound) > 50
    # the correction is drawn: lobes + interpolated basis (a hybrid's value) is far off
    off = np.abs(g + basis - ref) / bound
    assert (off > 50).mean() > 0.05
    if where == "between":  # at the mirror pairs the lobe and its interpolated table differ most
        peaks = np.stack([off[(5 + k) * ROWS:(6 + k) * ROWS, k * COLS:(k + 1) * COLS] for k in range(4)])
        assert (peaks > 50).mean() > 0.25  # (texels of high n and |C| < 1 have hardly any lobe)


def test_guided_fit_draws_nothing_below_the_horizon_and_renders_on_a_mesh(gl_ctx, fits):
    material = load_material(fits["guided"])
    rng = np.random.default_rng(3)
    views, lights = _hemisphere(rng, 3), np.array([spherical_to_vector(np.deg2rad(95.0), 0.4)])
    big, big_res, wi, wr, _ = _grid(material, views, lights)
    assert np.all(evaluate_texels_gl(big, wi, wr, residual=big_res, ctx=gl_ctx) == 0.0)
    img = render_mesh(material, plane_mesh(*material.tile_size_m), [Light.distant(0.5, 1.0)], view_theta=0.6,
                      view_phi=0.2, size=(32, 32), ctx=gl_ctx)
    assert np.isfinite(img).all() and img.max() > 0


def test_guided_fit_without_a_basis_is_refused(tmp_path):
    z = np.zeros((ROWS, COLS))
    path = tmp_path / "nobasis"
    write_fit(path, FitResult(lobes(0, 1), z, z.copy(), {"model": "guided", "pitch_m": 1e-3, "cos_included": True}))
    with pytest.raises(DataError, match="nobasis: a guided fit without a basis"):
        load_material(path)


# --- factorized fits: no lobes --------------------------------------------------------


@pytest.mark.parametrize("cos_included", [True, False])
def test_factorized_fit_renders_exactly_its_basis(gl_ctx, tmp_path, cos_included):
    """n_lobes = 0 and ρ = 0: the render is the basis term and nothing else
    (no NaN from the empty lobe maps); below the horizon it is 0 when the
    cube includes cos θ_i; on a mesh it is finite and lit."""
    term = make_term(21, 1, (3, 3))
    path = write(tmp_path / "f", "factorized", term, cos_included=cos_included)
    material = load_material(path)
    assert material.params.n_lobes == 0 and not np.any(material.params.rho_d) and not np.any(material.params.rho_s)
    term = read_fit(path).basis
    rng = np.random.default_rng(2)
    views, lights = _hemisphere(rng, 6), _hemisphere(rng, 6, max_deg=89.0)
    lights[0] = spherical_to_vector(np.deg2rad(95.0), 0.4)  # below the horizon
    big, big_res, wi, wr, to_map = _grid(material, views, lights)
    gl = evaluate_texels_gl(big, wi, wr, cos_included=cos_included, residual=big_res, ctx=gl_ctx)
    basis = to_map(interpolated_values(term, views, lights))
    lit = (wi[..., 2] > 0) if cos_included else np.ones(wi.shape[:2], bool)
    assert np.isfinite(gl).all()
    assert np.all(gl[~lit] == 0.0)
    cl = np.zeros(gl.shape[:2], np.int64)
    bound = basis_bound(big_res, big_res.s, cl, wi, wr)
    assert np.all(np.abs(gl - basis)[lit] <= bound[lit])
    img = render_mesh(material, plane_mesh(*material.tile_size_m), [Light.distant(0.5, 1.0)], view_theta=0.6,
                      view_phi=0.2, size=(32, 32), ctx=gl_ctx)
    assert np.isfinite(img).all() and img.max() > 0


# --- limits and refusals -----------------------------------------------------------


def test_rank_32_renders_and_33_is_refused(gl_ctx, tmp_path):
    assert MAX_RESIDUAL_RANK == 32
    term = make_term(31, 2, (12, 20))
    assert term.rank == 32
    path = write(tmp_path / "r32", "local", term)
    material = load_material(path)
    term = read_fit(path).basis
    views = term.view_dirs[::3].astype(np.float32).astype(np.float64)
    rng = np.random.default_rng(0)
    lights = _hemisphere(rng, 4)
    big, big_res, wi, wr, to_map = _grid(material, views, lights)
    gl = evaluate_texels_gl(big, wi, wr, residual=big_res, ctx=gl_ctx)
    ref = to_map(interpolated_values(term, views, lights))
    cl = np.tile(term.cluster, (len(views), len(lights)))
    assert np.all(np.abs(gl - ref) <= basis_bound(big_res, big_res.s, cl, wi, wr))
    # rank 33: a one-line DataError naming the fit and the rank beyond the limit
    bad = write(tmp_path / "r33", "factorized", make_term(32, 1, (13, 20)))
    with pytest.raises(DataError, match=r"r33: factorized fit of basis rank 33 .*1 beyond the viewer's 32") as e:
        load_material(bad)
    assert "\n" not in str(e.value)
    with pytest.raises(DataError, match="rank 33"):
        evaluate_texels_gl(material.params, wi[:ROWS, :COLS], wr[:ROWS, :COLS], ctx=gl_ctx,
                           residual=Residual(np.zeros((ROWS, COLS, 3, 33)), np.zeros((33, 14, 14)),
                                             material.residual.lights, material.residual.views))
    p = subprocess.run([sys.executable, "-m", "btfkit", "render", str(bad), "-o", str(tmp_path / "x.png")],
                       capture_output=True, text=True, timeout=120)
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert p.returncode != 0 and "Traceback" not in p.stderr and len(lines) == 1, p.stderr
    assert str(bad) in lines[0] and "33" in lines[0]
    assert not (tmp_path / "x.png").exists()


def test_non_finite_basis_is_refused(gl_ctx, tmp_path):
    """In a fit folder (the reader names the array) and in memory (the viewer
    names the value): NaN/inf bases and coefficients, H beyond float32, s
    beyond float16, cluster ids outside the bases."""
    for name, where in (("h", 0), ("s", 1)):
        term = make_term(41, 2)
        arrays = [list(term.h), list(term.s)][where]
        arrays[1] = arrays[1].copy()
        arrays[1][(0,) * arrays[1].ndim] = np.nan
        bad = BasisTerm(term.transform, term.groups, *((arrays, term.s) if where == 0 else (term.h, arrays)),
                        term.cluster, term.view_dirs, term.light_dirs)
        path = write(tmp_path / f"nan_{name}", "local", bad)
        with pytest.raises(FormatError, match=rf"basis_{name}1 holds non-finite values"):
            load_material(path)
    material = load_material(write(tmp_path / "ok", "local", make_term(42, 2)))
    res = material.residual
    w = np.tile([0.0, 0.0, 1.0], (ROWS, COLS, 1))

    def render(**changes):
        r = Residual(**{"s": res.s, "h": res.h, "lights": res.lights, "views": res.views, "cluster": res.cluster,
                        **changes})
        return evaluate_texels_gl(material.params, w, w, residual=r, ctx=gl_ctx)

    assert np.isfinite(render()).all()
    h = res.bases.copy()
    h[1, 2, 3, 4] = np.inf
    with pytest.raises(DataError, match=r"basis h\[1, 2, 3, 4\] is not finite"):
        render(h=h)
    h[1, 2, 3, 4] = 1e39
    with pytest.raises(DataError, match=r"basis h\[1, 2, 3, 4\] = 1e\+39 overflows float32"):
        render(h=h)
    s = np.array(res.s)
    s[2, 3, 1, 0] = 7e4
    with pytest.raises(DataError, match=r"residual_s\[2, 3, 1, 0\] = 70000.0 is not finite in float16"):
        render(s=s)
    s[2, 3, 1, 0] = np.nan
    with pytest.raises(DataError, match=r"residual_s\[2, 3, 1, 0\]"):
        render(s=s)
    cl = np.array(res.cluster)
    cl[0, 5] = 2
    with pytest.raises(DataError, match=r"cluster\[0, 5\] = 2, outside 0..1"):
        render(cluster=cl)
    with pytest.raises(DataError, match="no cluster map"):
        render(cluster=None)


# --- the commands -------------------------------------------------------------------


@pytest.mark.parametrize("model", ["factorized", "local", "hybrid", "guided"])
def test_render_command_draws_and_names_every_model(fits, tmp_path, model, capsys):
    import argparse

    from btfkit.cli.viewer import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / f"{model}.png"
    a = parser.parse_args(["render", str(fits[model]), "--mesh", "sphere", "--size", "32x24", "--light", "20,0",
                           "-o", str(out)])
    assert a.run(a) == 0
    printed = capsys.readouterr().out
    assert f"{model} (" in printed and "basis rank" in printed
    assert ("clusters" in printed) == (model in ("local", "hybrid"))
    png = cv2.imread(str(out))
    assert png.shape == (24, 32, 3) and png.max() > 0


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="Xvfb is not installed")
@pytest.mark.parametrize("model", ["factorized", "local", "hybrid", "guided"])
def test_view_command_under_xvfb(fits, tmp_path, model):
    shot = tmp_path / "shot.png"
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    cmd = ["xvfb-run", "-a", "-s", "-screen 0 320x240x24", sys.executable, "-m", "btfkit", "view",
           str(fits[model]), "--size", "96x64", "--view", "0,0", "--light", "20,0", "--frames", "3",
           "--screenshot", str(shot)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"{model} (" in out.stdout and "FPS" in out.stdout
    img = cv2.imread(str(shot))
    centre = img[24:40, 40:56].astype(int).sum(-1)
    assert img.shape == (64, 96, 3) and np.mean(centre > 0) > 0.9
