"""The out-of-core factorization against numpy, its errors, held-out
directions, guides, Dask, and the extremes.

Cubes are built from known factors, so the answers are known: a cube of
exact rank r is reproduced to float32 rounding (the tile products run in
float32: relative 2⁻²³ per product, summed over D ≈ 10³ terms, so 1e-4 of
the largest value bounds every comparison below), and a noisy one at the
Eckart–Young optimum of numpy's full SVD.
"""

import numpy as np
import pytest

from btfkit.errors import ConfigError
from btfkit.fitting.factorize import factorize_cube, holdout_split
from btfkit.geometry import bonn81, mean_directions
from btfkit.geometry.interpolation import build_lookup, pair_weights
from btfkit.reflectance import LafortuneParams, btf_value
from btfkit.reflectance.basis import interpolated_values, table_values
from btfkit.store.cube import MASK_SATURATED, write_cube

DIRS = bonn81().vectors[::4]  # 21 directions: 441 pairs
ROWS, COLS = 8, 6  # non-square: catches transposed texel axes
FLOAT32_REL = 1e-4


def _cube(path, values, mask=None, tile=4):
    V, L, R, C, _ = values.shape
    mask = np.zeros((V, L, R, C), np.uint8) if mask is None else mask
    vd = np.broadcast_to(np.asarray(DIRS[:V], np.float32)[:, None, None], (V, R, C, 3))
    ld = np.broadcast_to(np.asarray(DIRS[:L], np.float32)[:, None, None], (L, R, C, 3))
    attrs = {"working_space": "sRGB", "cos_included": True, "pitch_m": 1e-4, "source": "test"}
    return write_cube(path, values, mask, np.ascontiguousarray(vd), np.ascontiguousarray(ld), attrs, tile=tile)


def _low_rank(rank, seed=0, noise=0.0, colour_rank=None):
    """Values (V, L, R, C, 3) = Σ_k s_k(x, c)·H_k(v, l) (+ noise): exact rank
    ``rank`` as a (texel·channel) × pair matrix."""
    rng = np.random.default_rng(seed)
    V = L = len(DIRS)
    h = rng.normal(size=(rank, V, L)) * (0.5 ** np.arange(rank))[:, None, None]
    s = rng.normal(size=(ROWS, COLS, 3, rank))
    v = np.einsum("rcnk,kvl->vlrcn", s, h)
    if noise:
        v = v + rng.normal(scale=noise * np.sqrt(np.mean(v**2)), size=v.shape)
    return v.astype(np.float32)


def _matrix(values):
    """(texel·channel, pair) rows as the rgb factorization sees them."""
    V, L, R, C, _ = values.shape
    return np.moveaxis(np.asarray(values, np.float64), (2, 3, 4), (0, 1, 2)).reshape(R * C * 3, V * L)


def test_exact_rank_cube_matches_numpy_svd(tmp_path):
    values = _low_rank(3)
    cube = _cube(tmp_path / "c.zarr", values)
    fr = factorize_cube(cube, ranks=(3,), workers=1)
    u, sv, vt = np.linalg.svd(_matrix(values), full_matrices=False)
    np.testing.assert_allclose(fr.singular_values[0][0][:3], sv[:3], rtol=FLOAT32_REL)
    # the same subspace: projectors agree (signs and rotations within equal σ do not matter)
    h = fr.bases[0][0][:3]
    np.testing.assert_allclose(h.T @ h, vt[:3].T @ vt[:3], atol=FLOAT32_REL)
    # reconstruction at the table directions equals the cube
    rec = table_values(fr.term((3,)))
    assert np.max(np.abs(rec - values)) <= FLOAT32_REL * np.max(np.abs(values))
    assert fr.rel_error((3,)) <= FLOAT32_REL


def test_noisy_cube_error_at_the_eckart_young_optimum(tmp_path):
    values = _low_rank(6, seed=1, noise=0.05)
    cube = _cube(tmp_path / "c.zarr", values)
    fr = factorize_cube(cube, ranks=(6,), workers=1, passes=4)
    sv = np.linalg.svd(_matrix(values), compute_uv=False)
    total = float(np.sum(_matrix(values) ** 2))
    for k in range(1, 7):
        optimum = float(np.sum(sv[k:] ** 2))
        got = float(fr.error((k,)).sum())
        # randomized subspace iteration: never below the optimum, and within
        # (σ_{k+oversample+1}/σ_k)^(2·(passes−1)) of it (Halko et al. 2011, Thm 9.2 with power
        # iterations), far below 1e-3 here; plus float32 rounding of the total
        assert optimum * (1 - FLOAT32_REL) - 1e-6 * total <= got <= optimum * 1.001 + FLOAT32_REL * total


def test_error_by_rank_equals_explicit_reconstruction_luma_chroma_and_masks(tmp_path):
    """Every (k_Y, k_C) scored in the final pass equals the error of the
    representation built from it, with masked samples solved by least
    squares on the valid ones (orthonormal colour transform: groups add)."""
    values = _low_rank(5, seed=2, noise=0.02)
    rng = np.random.default_rng(3)
    mask = (rng.random(values.shape[:4]) < 0.05).astype(np.uint8) * MASK_SATURATED
    cube = _cube(tmp_path / "c.zarr", values, mask)
    fr = factorize_cube(cube, colour="luma-chroma", ranks=(4, 2), workers=1)
    assert fr.partial
    valid = (mask == 0)[..., None]
    for ranks in [(1, 0), (2, 1), (4, 2)]:
        # coefficients at these ranks, solved per texel on its valid samples (explicitly)
        from btfkit.fitting.represent import _Family, _refit, Candidate
        from btfkit.fitting.factorize import job_runner

        with job_runner(1) as run:
            cand = Candidate("factorized", "luma-chroma", ranks, grid_ranks=ranks)
            fr_k = _refit(cube, fr, cand, _Family("factorized", fr, None, None), {"run": run})
        rec = table_values(fr_k.term(ranks))
        explicit = float(np.sum(((rec - values) * valid) ** 2))
        assert np.isclose(float(fr_k.error(ranks).sum()), explicit, rtol=1e-6, atol=1e-9)
        # the largest factorization scored every rank in its own pass, masked texels solved at each rank
        assert np.isclose(float(fr.error(ranks).sum()), explicit, rtol=1e-6, atol=1e-9)


def test_exact_rank_is_recovered_at_masked_samples(tmp_path):
    """Masked samples are imputed from the current subspace each pass (EM):
    a cube of exact rank with garbage at its masked samples is reproduced
    there too, the error shrinking pass by pass until float32 rounding: the
    coefficients are stored as float32, so the reconstruction of a
    2-term value carries a few units of its rounding (bound: 8 ε₃₂ of the
    largest value)."""
    values = _low_rank(2, seed=4)
    rng = np.random.default_rng(5)
    mask = (rng.random(values.shape[:4]) < 0.1).astype(np.uint8) * MASK_SATURATED
    damaged = np.where(mask[..., None] > 0, 1e3, values).astype(np.float32)  # garbage where masked
    cube = _cube(tmp_path / "c.zarr", damaged, mask)
    errs = []
    for passes in (7, 10, 16, 25):
        fr = factorize_cube(cube, ranks=(2,), workers=1, passes=passes)
        rec = table_values(fr.term((2,)))
        errs.append(float(np.max(np.abs(rec - values)[mask > 0]) / np.max(np.abs(values))))
    assert errs[0] > errs[1] > errs[2] >= errs[3]
    assert errs[3] <= 8 * np.finfo(np.float32).eps
    assert fr.rel_error((2,)) <= FLOAT32_REL  # on the valid samples: exact


def test_holdout_split_seeded_disjoint_and_complete():
    a = holdout_split(81, 81, 0.1, seed=3)
    b = holdout_split(81, 81, 0.1, seed=3)
    c = holdout_split(81, 81, 0.1, seed=4)
    assert a == b and a != c
    assert len(a.train_views) == 81 - 8 and len(a.train_lights) == 81 - 8
    train = a.train_pairs()
    held_v = np.setdiff1d(np.arange(81), a.views)
    held_l = np.setdiff1d(np.arange(81), a.lights)
    expect = np.zeros((81, 81), bool)
    expect[held_v] = True
    expect[:, held_l] = True
    np.testing.assert_array_equal(~train, expect)  # held out: every pair with a held-out view or light
    assert a.n_holdout_pairs == int((~train).sum())
    assert len(holdout_split(4, 4, 0.9).train_views) == 3  # at least 3 stay, so they triangulate
    with pytest.raises(ConfigError):
        holdout_split(10, 10, 1.0)


def test_holdout_errors_are_the_interpolated_predictions(tmp_path):
    values = _low_rank(3, seed=6, noise=0.01)
    cube = _cube(tmp_path / "c.zarr", values)
    split = holdout_split(cube.n_views, cube.n_lights, 0.2, seed=1)
    fr = factorize_cube(cube, ranks=(3,), split=split, workers=1)
    term = fr.term((3,))
    dirs = np.asarray(DIRS, np.float32).astype(np.float64)
    pred = interpolated_values(term, dirs, dirs)  # every pair, basis interpolated between fitted ones
    hold = ~split.train_pairs()
    explicit = float(np.sum((pred - values)[hold] ** 2))
    assert np.isclose(float(fr.error((3,), "hold").sum()), explicit, rtol=1e-5)
    # the fitted pairs themselves are reproduced from the table (weights (1, 0, 0))
    # the fitted pairs themselves are reproduced from the table (weights (1, 0, 0) up to the
    # float32 rounding of the stored directions, which moves a weight by ~1e-7)
    fit_pred = pred[np.ix_(split.views, split.lights)]
    np.testing.assert_allclose(fit_pred, table_values(term), atol=1e-5 * np.max(np.abs(values)))


def test_guided_holdout_error_follows_its_formula(tmp_path):
    """value(ω) = g(ω) + Σ w·(s·H − g)(table), g = ρ_d·D + ρ_s·G with the
    amplitudes the least-squares fit of the guide's functions to the
    texel's table: the engine's held-out error equals that formula
    evaluated here; a lobe the table cannot interpolate is predicted far
    better with a guide of a slightly wrong shape, and exactly with the
    right one."""
    dirs = np.asarray(DIRS, np.float32).astype(np.float64)
    rng = np.random.default_rng(7)
    R, C = ROWS, COLS
    params = LafortuneParams(np.full((R, C, 3), 0.05), rng.uniform(1, 3, (R, C, 3)),
                             np.broadcast_to([-1.0, -1.0, 1.0], (R, C, 1, 3)).copy(), np.full((R, C, 1), 200.0))
    vals = btf_value(params[(slice(None), slice(None), None, None)], dirs[None, :, :], dirs[:, None, :])
    values = np.moveaxis(vals, (0, 1), (2, 3)).astype(np.float32)
    cube = _cube(tmp_path / "c.zarr", values)
    split = holdout_split(cube.n_views, cube.n_lights, 0.2, seed=2)
    zero = np.zeros((R, C, 3))
    wrong = LafortuneParams(zero, zero, params.lobe_c * 0.99, np.full((R, C, 1), 150.0))  # a shape, no amplitude
    right = LafortuneParams(zero, zero, params.lobe_c, params.lobe_n)
    fr = factorize_cube(cube, colour="luma-chroma", ranks=(6, 2), split=split, guides={"g": wrong, "r": right},
                        workers=1)
    g = fr.guided["g"]
    term = fr.term((6, 2))
    hold = ~split.train_pairs()
    vi, li = np.nonzero(hold)
    vd, ld = mean_directions(cube.view_dirs), mean_directions(cube.light_dirs)
    w = pair_weights(build_lookup(ld[split.lights]), build_lookup(vd[split.views]), ld[li], vd[vi]).toarray()
    sh = table_values(term).reshape(len(split.views) * len(split.lights), R, C, 3)
    tv = np.repeat(split.views, len(split.lights))
    tl = np.tile(split.lights, len(split.views))

    def unit(rho_d, rho_s, wv, wl):  # one of the guide's functions at pairs (wv, wl): (D, R, C)
        p = LafortuneParams(np.full((R, C, 3), rho_d), np.full((R, C, 3), rho_s), wrong.lobe_c, wrong.lobe_n)
        return np.moveaxis(btf_value(p[(slice(None), slice(None), None)], wl[None, None], wv[None, None]), 2, 0)[..., 0]

    b_table = np.stack([unit(1.0, 0.0, dirs[tv], dirs[tl]), unit(0.0, 1.0, dirs[tv], dirs[tl])], -1)  # (D, R, C, 2)
    b_hold = np.stack([unit(1.0, 0.0, dirs[vi], dirs[li]), unit(0.0, 1.0, dirs[vi], dirs[li])], -1)
    rho = np.zeros((R, C, 2, 3))
    for r in range(R):
        for c in range(C):
            rho[r, c] = np.linalg.lstsq(b_table[:, r, c], sh[:, r, c], rcond=None)[0]
    g_table = np.einsum("drcm,rcmn->drcn", b_table, rho)
    g_hold = np.einsum("drcm,rcmn->drcn", b_hold, rho)
    pred = g_hold + np.einsum("hd,drcn->hrcn", w, sh - g_table)
    explicit = float(np.sum((pred - values[vi, li]) ** 2))
    assert np.isclose(float(g.error((6, 2), "hold").sum()), explicit, rtol=1e-4)
    assert g.rel_error((6, 2), "hold") < 0.2 * fr.rel_error((6, 2), "hold")
    # the right shape: the table's own amplitudes make the guide the material itself (float32 storage)
    assert fr.guided["r"].rel_error((6, 2), "hold") < 1e-5
    # the amplitudes the fit folder stores for the viewer are these
    rho_d, rho_s = g.guide_amplitudes((6, 2))
    np.testing.assert_allclose(np.stack([rho_d, rho_s], -2), rho, rtol=1e-6, atol=1e-9 * np.abs(rho).max())


def test_dask_cluster_gives_identical_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    values = _low_rank(4, seed=8, noise=0.01)
    cube = _cube(tmp_path / "c.zarr", values)
    a = factorize_cube(cube, colour="luma-chroma", ranks=(3, 2), workers=1)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as lc, distributed.Client(lc) as client:
        b = factorize_cube(cube, colour="luma-chroma", ranks=(3, 2), scheduler=client)
    for ga, gb in zip(a.bases, b.bases):
        np.testing.assert_array_equal(ga[0], gb[0])
    for sa, sb in zip(a.s, b.s):
        np.testing.assert_array_equal(sa, sb)
    np.testing.assert_array_equal(a.error((3, 2)), b.error((3, 2)))


def test_local_bases_per_cluster(tmp_path):
    """Two texel populations of rank 1 each on different bases: two
    clusters of rank 1 are exact where one global basis needs rank 2."""
    rng = np.random.default_rng(9)
    V = L = len(DIRS)
    h = rng.normal(size=(2, V, L))
    s = rng.uniform(0.5, 1.5, size=(ROWS, COLS, 3))
    left = (np.arange(COLS) < COLS // 2)[None, :, None]
    vals = np.where(left[..., None, None], s[..., None, None] * h[0], s[..., None, None] * h[1])
    values = np.moveaxis(vals, (0, 1, 2), (2, 3, 4)).astype(np.float32)
    cube = _cube(tmp_path / "c.zarr", values)
    loc = factorize_cube(cube, ranks=(1,), clusters=2, workers=1)
    glob = factorize_cube(cube, ranks=(1,), workers=1)
    assert loc.rel_error((1,)) <= FLOAT32_REL
    assert glob.rel_error((1,)) > 0.3
    assert set(np.unique(loc.cluster[:, : COLS // 2])) != set(np.unique(loc.cluster[:, COLS // 2:]))


@pytest.mark.parametrize("case", ["black", "float16", "nonfinite"])
def test_extremes(tmp_path, case):
    values = _low_rank(2, seed=10)
    mask = None
    if case == "black":
        values = np.zeros_like(values)
    elif case == "float16":
        # from the float16 maximum down to its smallest normal: relative error stays at rounding
        values = (values / np.max(np.abs(values)) * 6.5e4).astype(np.float32)
        values[:, :, :, : COLS // 2] *= 6.1e-5 / 6.5e4 * 1e4
    else:
        mask = np.zeros(values.shape[:4], np.uint8)
        values = values.copy()
        values[0, 0, 0, 0, 0] = np.nan
        values[1, 2, 3, 4, 1] = np.inf
    cube = _cube(tmp_path / "c.zarr", values, mask)
    fr = factorize_cube(cube, colour="luma-chroma", ranks=(2, 2), workers=1)
    for g in range(2):
        assert np.isfinite(fr.bases[g][0]).all() and np.isfinite(fr.s[g]).all()
    if case == "black":
        assert fr.rel_error((2, 2)) == 0.0 or np.isnan(fr.rel_error((2, 2)))
        assert float(fr.error((2, 2)).sum()) == 0.0
    elif case == "float16":
        assert fr.rel_error((2, 2)) <= FLOAT32_REL
    else:  # non-finite samples are invalid: left out, not spread
        assert fr.partial
        rec = table_values(fr.term((2, 2)))
        good = np.isfinite(values)
        assert np.max(np.abs(rec - values)[good]) < 1e-2 * np.max(np.abs(values[good]))


def test_bad_arguments(tmp_path):
    cube = _cube(tmp_path / "c.zarr", _low_rank(1))
    with pytest.raises(ConfigError, match="colour space"):
        factorize_cube(cube, colour="hsv", ranks=(1,), workers=1)
    with pytest.raises(ConfigError, match="needs 2"):
        factorize_cube(cube, colour="luma-chroma", ranks=(1,), workers=1)
    with pytest.raises(ConfigError, match="exceeds"):
        factorize_cube(cube, ranks=(10_000,), workers=1)
