"""The residual term: interpolation between measured directions, GL against
CPU, and the render against the measured cube."""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.geometry import bonn81, dome_rings, spherical_to_vector
from btfkit.reflectance import MAX_LOBES, btf_value
from btfkit.store.fit import read_fit
from btfkit.viewer.material import Residual, cube_directions, load_material
from btfkit.viewer.render import evaluate_texels_gl
from btfkit.viewer.residual import (
    WALK_TOLERANCE, build_lookup, equal_area, interpolate_basis, interpolation_weights, residual_value,
)

from .test_render import ULP, U, gamma, random_case, shader_error_bound


def test_weights_are_exact_at_measured_directions_and_sum_to_one():
    d = bonn81().vectors
    lookup = build_lookup(d)
    idx, w = interpolation_weights(lookup, d)
    hit = idx[np.arange(len(d)), np.argmax(w, axis=1)]
    np.testing.assert_array_equal(hit, np.arange(len(d)))
    np.testing.assert_allclose(w.max(axis=1), 1.0, atol=1e-12)
    rng = np.random.default_rng(0)
    any_dir = spherical_to_vector(np.arccos(rng.uniform(-0.2, 1, 2000)), rng.uniform(0, 2 * np.pi, 2000))
    _, w = interpolation_weights(lookup, any_dir)
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0, atol=1e-12)


def test_interpolation_is_linear_in_the_projection_and_continuous():
    """H linear in q is reproduced exactly inside the measured range (a
    piecewise-linear interpolant reproduces linear functions); stepping by
    1e-6 anywhere, rim and horizon included, moves H by O(1e-6)."""
    d = dome_rings("rings", [(0, 1), (20, 8), (40, 12), (60, 16), (80, 20)]).vectors
    lookup = build_lookup(d)
    q = equal_area(d)
    h = (1.0 + 2.0 * q[:, 0] - 0.5 * q[:, 1])[None, :, None] * np.ones((1, 1, len(d)))  # depends on view only
    rng = np.random.default_rng(1)
    theta = np.arccos(rng.uniform(np.cos(np.deg2rad(78)), 1, 500))
    views = spherical_to_vector(theta, rng.uniform(0, 2 * np.pi, 500))
    lights = d[rng.integers(0, len(d), 500)]
    got = interpolate_basis(h, lookup, lookup, lights, views)[:, 0]
    qv = equal_area(views)
    np.testing.assert_allclose(got, 1.0 + 2.0 * qv[:, 0] - 0.5 * qv[:, 1], atol=1e-12)
    h_rand = rng.normal(size=(2, len(d), len(d)))
    everywhere = spherical_to_vector(np.arccos(rng.uniform(-0.1, 1, 3000)), rng.uniform(0, 2 * np.pi, 3000))
    step = everywhere + rng.normal(0, 1e-6, everywhere.shape)
    a = interpolate_basis(h_rand, lookup, lookup, everywhere, everywhere)
    b = interpolate_basis(h_rand, lookup, lookup, step, step)
    # |∇w| ≤ max|T|·|∇q| with |∇q| ≤ 2 on the hemisphere; 4 weights move.
    slope = 4 * np.abs(lookup.transform).max() * 2 * np.abs(h_rand).max()
    assert np.max(np.abs(a - b)) <= slope * 1e-5


def _residual_bound(res: Residual, s, wi, wr):
    """|GL − CPU| of s·H: the weights' float32 error times Σ_k |s_k| max|H_k|
    plus the roundings of the sums.

    q = xy·√(2/(1+z)): one sum, a division (2.5 ulp), a square root (3 ulp,
    GLSL 4.50 §4.7.1) and a product: δq ≤ 10 ulp·|q|.  Barycentrics T·(q − r)
    add γ_3 of Σ|T||q − r|; which of two triangles sharing an edge the walk
    stops in does not matter (the interpolant is continuous), so the
    largest |T| of the table bounds the slope; the walk tolerance and the
    clamping add 3·tol per direction.  The 9 pair products, the 4-term dot
    and the groups' sum are ≤ 16 roundings of Σ|s||H|.
    """
    def weight_error(lookup, w):
        q = np.abs(equal_area(w))
        t_max = np.abs(lookup.transform).max()
        dq = 10 * ULP * q.sum(-1) + 2 * U * (q.sum(-1) + np.abs(lookup.origin).max() * 2)
        return 3 * (2 * t_max * dq + gamma(3) * 2 * t_max * 4.0 + 3 * WALK_TOLERANCE)

    h32 = res.h.astype(np.float32).astype(np.float64)
    scale = np.einsum("...ck,k->...c", np.abs(s), np.abs(h32).reshape(len(h32), -1).max(axis=1))
    dw = weight_error(res.lights, wi) + weight_error(res.views, wr)
    return scale * dw[..., None] + gamma(16) * scale


@pytest.mark.parametrize("k", range(MAX_LOBES + 1))
def test_gl_with_residual_matches_cpu(gl_ctx, k):
    params, wi, wr = random_case(seed=200 + k, k=k, rows=16, cols=24)
    rng = np.random.default_rng(k)
    lights = bonn81().vectors
    views = dome_rings("views", [(0, 1), (20, 6), (40, 10), (65, 14)]).vectors
    rank = 5  # two RGBA groups, the second partly empty
    h = rng.normal(0, 1, (rank, len(views), len(lights))).astype(np.float32).astype(np.float64)
    s = rng.normal(0, 0.05, params.rho_d.shape + (rank,)).astype(np.float16).astype(np.float64)
    res = Residual(s, h, build_lookup(lights), build_lookup(views))
    # a quarter of the texels exactly at measured directions
    at = rng.random(wi.shape[:2]) < 0.25
    wi[at] = lights[rng.integers(0, len(lights), at.sum())].astype(np.float32)
    wr[at] = views[rng.integers(0, len(views), at.sum())].astype(np.float32)
    gl = evaluate_texels_gl(params, wi, wr, residual=res, ctx=gl_ctx)
    lit = (wi[..., 2] > 0)[..., None]
    ref = btf_value(params, wi, wr) + lit * residual_value(s, h, res.lights, res.views, wi, wr)
    bound = shader_error_bound(params, wi, wr) + lit * _residual_bound(res, s, wi, wr)
    excess = np.abs(gl - ref) / bound
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 1.0, f"texel {worst[:2]}: GL {gl[worst]!r}, CPU {ref[worst]!r}, bound {bound[worst]!r}"
    # The residual is really there: it is large against the bound.
    resid = np.abs(residual_value(s, h, res.lights, res.views, wi, wr))
    assert np.median((resid / bound)[lit[..., 0]]) > 10
    assert np.all(gl[wi[..., 2] < 0] == 0.0)


def test_render_reproduces_cube_at_measured_directions(gl_ctx, fitted):
    """For every texel and measured (view, light) pair, the GL value at that
    texel's own cube directions.  Per texel, RMS over the pairs:
    ‖GL − cube‖ ≤ ‖cube − model‖ (the fit's RMSE) + ‖model − model16‖ (float16
    storage of the parameters) + ‖model16 − GL‖ (float32 arithmetic)."""
    cube, fit_path = fitted
    fit = read_fit(fit_path)
    material = load_material(fit_path)
    assert material.residual is not None and material.residual.rank == 2
    V, L, R, C, _ = cube.shape
    data = np.asarray(cube.data[...], dtype=np.float64)
    wi = np.broadcast_to(cube.light_dirs[None], (V, L, R, C, 3)).astype(np.float64)
    wr = np.broadcast_to(cube.view_dirs[:, None], (V, L, R, C, 3)).astype(np.float64)

    def as_map(a):  # (V, L, R, C, …) → (V·R, L·C, …): one texel per (pair, texel)
        return np.ascontiguousarray(np.moveaxis(a, 2, 1).reshape((V * R, L * C) + a.shape[4:]))

    def tiled(x):
        return np.tile(np.asarray(x), (V, L) + (1,) * (np.ndim(x) - 2))

    p = material.params
    big = type(p)(tiled(p.rho_d), tiled(p.rho_s), tiled(p.lobe_c), tiled(p.lobe_n))
    res = material.residual
    big_res = Residual(tiled(res.s), res.h, res.lights, res.views)
    gl = evaluate_texels_gl(big, as_map(wi), as_map(wr), residual=big_res, ctx=gl_ctx)
    without = evaluate_texels_gl(big, as_map(wi), as_map(wr), ctx=gl_ctx)
    y = as_map(data)
    # at measured directions the interpolated H is H itself
    model = btf_value(p[None, None], wi, wr) + np.einsum("rcak,kvl->vlrca", res.s, res.h)

    def texel_rms(a):  # (V·R, L·C, 3) → (R, C)
        a = np.moveaxis(a.reshape(V, R, L, C, 3), 2, 1)
        return np.sqrt(np.mean(a**2, axis=(0, 1, 4)))

    # What the GPU is given: float16 parameters and s, float32 H.
    p16 = p.astype(np.float16).astype(np.float64)
    s16 = res.s.astype(np.float16).astype(np.float64)
    h32 = res.h.astype(np.float32).astype(np.float64)
    model16 = btf_value(p16[None, None], wi, wr) + np.einsum("rcak,kvl->vlrca", s16, h32)
    to_model16 = texel_rms(gl - as_map(model16))
    storage = texel_rms(as_map(model16 - model))
    to_cube = texel_rms(gl - y)
    # float32 shader arithmetic (bounded per value in the tests above) is far
    # below the float16 storage error, which is below the fit's own error.
    assert np.all(to_model16 <= 1e-2 * storage + 1e-6 * texel_rms(y))
    assert np.median(storage) < 0.5 * np.median(fit.rmse)
    assert np.all(to_cube <= fit.rmse * (1 + 1e-5) + storage + to_model16)
    # ... and the residual matters: without it the render is further off.
    assert np.median(texel_rms(without - y)) > 1.5 * np.median(to_cube)


def test_missing_source_cube_renders_without_residual(fitted, tmp_path, caplog):
    """A fit without its residual's direction tables (written before they were
    stored) whose cube is gone: rendered without the residual, with a warning."""
    from btfkit.errors import DataError
    from btfkit.store.fit import FitResult, read_fit, write_fit

    _, fit_path = fitted
    copy = tmp_path / "fit"
    f = read_fit(fit_path)
    attrs = {**f.attrs, "source": str(tmp_path / "gone.zarr")}
    attrs.pop("basis_groups")
    # the residual as fits stored it before the direction tables travelled with it
    write_fit(copy, FitResult(f.params, f.rmse, f.rel_rmse, attrs, f.maps, f.residual_h, f.residual_s))
    assert read_fit(copy).basis is None
    assert load_material(copy).residual is None
    assert "without the residual" in caplog.text
    with pytest.raises(DataError, match="no such cube"):
        load_material(copy, tmp_path / "gone.zarr")


def test_cube_directions_are_the_mean_directions(fitted):
    cube, _ = fitted
    lights, views = cube_directions(cube)
    np.testing.assert_allclose(lights, cube.light_dirs[:, 0, 0], atol=1e-6)
    np.testing.assert_allclose(views, cube.view_dirs[:, 0, 0], atol=1e-6)


def test_fit_with_residual_carries_its_direction_tables(fitted, tmp_path):
    """A fit's residual renders without its cube: the fit stores the direction tables."""
    import shutil

    from btfkit.store.fit import read_fit
    from btfkit.viewer.material import load_material

    cube, fit_dir = fitted
    f = read_fit(fit_dir)
    assert f.residual_rank > 0
    assert f.view_dirs.shape == (cube.n_views, 3) and f.light_dirs.shape == (cube.n_lights, 3)
    np.testing.assert_allclose(np.linalg.norm(f.view_dirs, axis=1), 1.0, atol=1e-6)
    moved = tmp_path / "fit"
    shutil.copytree(fit_dir, moved)
    import zarr

    g = zarr.open_group(store=str(moved / "params.zarr"), mode="r+")
    g.attrs["source"] = str(tmp_path / "no-such-cube.zarr")  # the fit alone: its cube out of reach
    mat = load_material(moved)
    assert mat.residual is not None


def test_direction_cells_give_the_walks_triangle():
    """Where the cell table says a cell lies inside triangle t, every
    direction in that cell is interpolated over t's vertices, as the walk
    finds; most of the hemisphere is such cells, so the shaders rarely walk."""
    from btfkit.viewer.residual import CELL_TABLE_SIZE, direction_cells

    lookup = build_lookup(bonn81().vectors)
    cells = direction_cells(lookup)
    assert cells.shape == (CELL_TABLE_SIZE, CELL_TABLE_SIZE) and cells.dtype == np.float32
    rng = np.random.default_rng(0)
    w = rng.normal(size=(20000, 3))
    w[:, 2] = np.abs(w[:, 2])
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    q = equal_area(w)
    cell = np.clip(np.floor((q / np.sqrt(2) + 1) * CELL_TABLE_SIZE / 2).astype(int), 0, CELL_TABLE_SIZE - 1)
    entry = cells[cell[:, 1], cell[:, 0]]
    inside = entry >= 0
    assert inside.mean() > 0.75
    index, _ = interpolation_weights(lookup, w)
    np.testing.assert_array_equal(np.sort(lookup.triangles[entry[inside].astype(int)], 1), np.sort(index[inside], 1))
    # elsewhere: a start for the walk, a valid triangle
    start = -1 - entry[~inside]
    assert np.all((start >= 0) & (start < len(lookup.triangles)) & (start == np.round(start)))
