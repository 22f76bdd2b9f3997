"""The fast solver's reduced problems: the stratified subset, the direction
groups and their pseudo-samples, the exact-gradient check and the
all-direction steps, the cube tile layout sorted by group, and the
benchmark.

Tiles here have more directions than ``fast_directions`` +
``fast_highlight_directions``, so the reduced passes run (the tests of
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
from btfkit.fitting import problem as pr
from btfkit.fitting import residual as res
from btfkit.fitting.samples import cube_tile_samples, direction_groups, stratified_directions
from btfkit.geometry import bonn81
from btfkit.reflectance import btf_value

from .test_modes import bonn_pairs, two_materials

SUBSETS = dict(fast_directions=128, fast_highlight_directions=128)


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
    wbin = bt.strata_weights(s.valid, bins, chosen, 24)
    est = np.sum(wbin[:, bins[chosen]] * (f[chosen] * s.valid[:, chosen]), axis=1)
    np.testing.assert_allclose(est, np.sum(f * s.valid, axis=1), rtol=1e-12)
    assert stratified_directions(s, 2000, seed=0) is None


def _noisy_tile(n_pairs, seed, rows=2, cols=2, valid_frac=0.9):
    wi, wr = bonn_pairs(n_pairs, seed=seed)
    truth = two_materials(rows, cols, seed=seed)
    rng = np.random.default_rng(seed)
    y = btf_value(truth[:, None], wi[None], wr[None]) + rng.normal(0, 0.01, (rows * cols, n_pairs, 3))
    valid = rng.random((rows * cols, n_pairs)) < valid_frac
    return tile_samples(y, wi, wr, valid=valid, shape=(rows, cols))


def _random_lobes(t, k, seed, iso=False):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.3, 0.3, (t, k, 3)) + [-0.9, -0.8, 1.0]
    x = np.concatenate([c, np.log(rng.uniform(3, 60, (t, k, 1)))], axis=2)
    if iso:
        x[..., 1] = x[..., 0]
    return bt.normalise(x)


def test_direction_groups_cover_the_directions_and_are_seeded_by_geometry_alone():
    s = _noisy_tile(3000, seed=11)
    labels = direction_groups(s, 256)
    g = int(labels.max()) + 1
    assert np.array_equal(np.unique(labels), np.arange(g))  # every label used
    assert 200 <= g <= 320  # about the number asked for (a grid's cell count moves in steps)
    # the groups are compact in p: a random partition would leave each group
    # the spread of all directions (ratio ≈ 1); grid cells of a volume split
    # into G cells have about G^(-1/3) of it (0.16 for 256) where p fills space
    pm = s.p.mean(axis=0)
    within = np.mean([pm[labels == j].std(axis=0).max() for j in range(g) if np.sum(labels == j) > 1])
    assert within < 0.5 * pm.std(axis=0).max()
    assert direction_groups(s, 3000) is None


@pytest.mark.parametrize("k", [1, 2])
def test_pseudo_samples_of_single_direction_groups_give_the_exact_cost(k):
    """One direction per group: the pseudo-samples are the samples (at ≥ 0:
    at = √at², yt = at·yt/at), so the cost at any x is the exact one, also
    with some directions taken one by one."""
    s = _noisy_tile(700, seed=12)
    opts = FitOptions(mode="fast", n_lobes=k)
    idx = np.arange(s.n_texels)
    layout = pr.Layout(k, False)
    exact, _, _ = bt.texel_batch(s, opts, idx, k, layout)
    grouped = bt.GroupSums(s, idx, np.arange(s.n_directions))
    high = np.stack([np.random.default_rng(i).choice(s.n_directions, 50, replace=False) for i in idx])
    x = _random_lobes(len(idx), k, seed=13)
    f = exact.cost(x)[0]
    for h in (None, high):
        np.testing.assert_allclose(grouped.batch(s, opts, k, layout, h).cost(x)[0], f, rtol=1e-10)


def test_pseudo_samples_give_the_exact_cost_where_the_lobe_is_constant_over_groups():
    """Coarse groups: with a lobe that is 0 at every sample (its base C·p < 0)
    the model is the diffuse term alone, and the group sums reproduce the cost
    exactly (the offset keeps Σ yt² of the values a pseudo-sample stands for);
    with a lobe the difference shrinks as the groups do."""
    s = _noisy_tile(3000, seed=14)
    opts = FitOptions(mode="fast")
    idx = np.arange(s.n_texels)
    layout = pr.Layout(1, False)
    exact, _, _ = bt.texel_batch(s, opts, idx, 1, layout)
    dark = np.tile([[[0.0, 0.0, -1.0, np.log(5.0)]]], (len(idx), 1, 1))
    x = _random_lobes(len(idx), 1, seed=15)
    diffs = []
    for n_groups in (64, 512):
        grouped = bt.GroupSums(s, idx, direction_groups(s, n_groups))
        batch = grouped.batch(s, opts, 1, layout)
        np.testing.assert_allclose(batch.cost(dark)[0], exact.cost(dark)[0], rtol=1e-10)
        diffs.append(np.abs(batch.cost(x)[0] - exact.cost(x)[0]))
    assert np.all(diffs[1] < diffs[0])


@pytest.mark.parametrize("k,iso", [(1, False), (1, True), (2, False)])
def test_exact_gradient_pass_is_the_normal_equations_gradient(k, iso):
    """Jᵀr from the one-pass gradient equals that of the full normal
    equations (whose gradient test_modes checks against finite differences)
    wherever the albedos solve the linear part."""
    s = _noisy_tile(600, seed=16)
    opts = FitOptions(mode="fast", n_lobes=k)
    idx = np.arange(s.n_texels)
    batch, _, _ = bt.texel_batch(s, opts, idx, k, pr.Layout(k, iso))
    x = _random_lobes(len(idx), k, seed=17, iso=iso)
    _, rd, al, col, terms = batch.cost(x, keep=True)
    np.testing.assert_allclose(batch.gradient(x, rd, al, col, terms), batch.step_system(x)[1], rtol=1e-9,
                               atol=1e-12 * np.abs(batch.step_system(x)[1]).max())


def test_cube_tile_samples_sorted_by_group_are_the_cube_columns_permuted():
    """The reader's sorted columns hold the same samples (``order`` maps them
    to the cube's directions), the groups are contiguous, and the residual
    matrix comes back in the cube's direction order."""
    rng = np.random.default_rng(3)
    V, L, tr, tc = 9, 8, 2, 3
    values = rng.uniform(0.01, 1, (V, L, tr, tc, 3)).astype(np.float32)
    values[1, 2, 0, 1, 0] = np.nan
    mask = (rng.random((V, L, tr, tc)) < 0.1).astype(np.uint8)
    v, lt = bonn81().vectors[rng.choice(81, V, replace=False)], bonn81().vectors[rng.choice(81, L, replace=False)]
    wr = np.broadcast_to(v[:, None, None], (V, tr, tc, 3)) + rng.normal(0, 0.01, (V, tr, tc, 3))
    wi = np.broadcast_to(lt[:, None, None], (L, tr, tc, 3)) + rng.normal(0, 0.01, (L, tr, tc, 3))
    wi[3, 1, 2] = np.inf
    for cos_included in (True, False):
        plain = cube_tile_samples(values, mask, wi, wr, cos_included=cos_included)
        srt = cube_tile_samples(values, mask, wi, wr, cos_included=cos_included, n_groups=12)
        assert sorted(srt.order) == list(range(V * L)) and np.all(np.diff(srt.groups) >= 0)
        for a, b in [(plain.y, srt.y), (plain.w, srt.w), (plain.a, srt.a), (plain.p, srt.p)]:
            np.testing.assert_array_equal(a[:, srt.order], b)
        truth = two_materials(tr, tc, seed=3)
        np.testing.assert_allclose(res.residual_matrix(truth, srt), res.residual_matrix(truth, plain), rtol=0,
                                   atol=1e-12)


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
        vals, wi_t, wr_t, valid = _texel_major(values, mask, wi, wr)
        with np.errstate(invalid="ignore"):
            ref = tile_samples(vals, wi_t, wr_t, valid, cos_included=cos_included, shape=(tr, tc))
        for a, b in [(got.y, ref.y), (got.w, ref.w), (got.a, ref.a), (got.p, ref.p)]:
            np.testing.assert_array_equal(a, b)
        assert got.shape == ref.shape


def _texel_major(values, mask, wi, wr):
    """The reference rearrangement of a tile, by moving axes: values
    (V, L, tr, tc, C), mask (V, L, tr, tc), wi (L, tr, tc, 3), wr (V, tr,
    tc, 3) → values (T, D, C), wi, wr (T, D, 3), valid (T, D) with T = tr·tc
    row-major and D = V·L view-major."""
    V, L, tr, tc, C = values.shape
    T, D = tr * tc, V * L
    vals = np.moveaxis(values, (2, 3), (0, 1)).reshape(T, D, C)
    valid = np.moveaxis(mask == 0, (2, 3), (0, 1)).reshape(T, D)
    wi_t = np.moveaxis(np.broadcast_to(wi[None], (V, L, tr, tc, 3)), (2, 3), (0, 1)).reshape(T, D, 3)
    wr_t = np.moveaxis(np.broadcast_to(wr[:, None], (V, L, tr, tc, 3)), (2, 3), (0, 1)).reshape(T, D, 3)
    return vals, wi_t.astype(np.float64), wr_t.astype(np.float64), valid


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


@pytest.mark.parametrize("n_pairs,sizes", [(1500, SUBSETS), (81 * 81, {})])
def test_noisy_error_through_the_reduced_passes_sits_at_the_noise_level(n_pairs, sizes):
    """As in test_modes: Σ r²/σ² of every texel inside the χ² 99.9% interval
    (12 texels, false alarm ≈ 1.2%).  The strong broad lobe (n = 8, albedo
    0.3) varies over a group by much more than the noise, so the grouped
    pass alone ends several standard errors away (χ²/N ≈ 1.2–1.5 here); the
    exact-gradient check sends those texels to the all-direction steps."""
    wi, wr = bonn_pairs(n_pairs, seed=4)
    truth = two_materials(3, 4, seed=4)
    y = btf_value(truth[:, None], wi[None], wr[None])
    sigma = 0.01 * np.sqrt(np.mean(y**2))
    yn = y + np.random.default_rng(5).normal(0, sigma, y.shape)
    opts = FitOptions(mode="fast", **sizes)
    fit = fit_tile_samples(tile_samples(yn, wi, wr, shape=(3, 4)), opts)
    n_obs = y.shape[1] * 3
    chi2 = fit.rmse.astype(float) ** 2 * n_obs / sigma**2
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n_obs - lf.n_parameters(1, 3))
    assert np.all(chi2 > lo) and np.all(chi2 < hi), chi2 / n_obs


def test_cli_fit_bench_smoke(tmp_path):
    plot = tmp_path / "pareto.png"
    p = subprocess.run([sys.executable, "-m", "btfkit", "bench", "fit", "--smoke", "--workers", "1", "--json",
                        "--plot", str(plot)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    both = json.loads(p.stdout.strip().splitlines()[-1])
    out = both["modes"]
    # the representations suite ran too: every material, a Pareto plot each
    mats = both["representations"]["materials"]
    assert [m["name"] for m in mats] == ["lafortune", "microfacet", "heightfield"]
    for m in mats:
        assert m["candidates"] and m["baseline"] and (tmp_path / f"pareto_{m['name']}.png").stat().st_size > 0
    rows = {r["method"] + str(r["knobs"]): r for r in out["rows"]}
    acc = rows["accurate{}"]
    for r in out["rows"]:
        assert r["texels_per_s"] > 0 and np.isfinite(r["rel_rmse"]) and np.isfinite(r["psnr"])
    # 1% noise on 14×14 directions: every least-squares fit of the true model
    # lands near the noise level, the 10-float PCA (no model) far above it
    assert acc["rel_rmse"] < 0.01
    assert rows["pca{'floats_per_texel': 10}"]["rel_rmse"] > 2 * acc["rel_rmse"]
    assert plot.stat().st_size > 0 and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_probe_screening_picks_what_screening_every_texel_picks_on_piecewise_materials():
    """Starts screened on every other row and column, then every texel on the
    probe's choices only: on a tile of two materials (each patch wider than
    the probe's stride) every texel ends with the start full screening picks."""
    wi, wr = bonn_pairs(900, seed=18)
    truth = two_materials(4, 6, seed=18)
    y = btf_value(truth[:, None], wi[None], wr[None]) + np.random.default_rng(18).normal(0, 0.005, (24, 900, 3))
    s = tile_samples(y, wi, wr, shape=(4, 6))
    opts = FitOptions(mode="fast")
    idx = np.arange(s.n_texels)
    batch, _, _ = bt.texel_batch(s, opts, idx, 1, pr.Layout(1, False))
    cands = bt.candidates(opts, 1)
    rows, cols = np.divmod(idx, 6)
    probe = np.flatnonzero((rows % 2 == 0) & (cols % 2 == 0))
    full = bt.screen(batch, cands)
    probed = bt.screen(batch, cands, probe)
    np.testing.assert_array_equal(probed[0], full[0])
    assert len(np.unique(full[2])) >= 2  # the two materials chose different starts


def test_a_batch_subset_is_the_batch_of_those_texels():
    """``Batch.subset`` keeps the sums it was built with: the subset's cost,
    albedos and normal equations are those of a batch built from the
    subset's texels alone, to the last bit (the same products, in the same
    order)."""
    s = _noisy_tile(600, seed=19, rows=2, cols=3)
    opts = FitOptions(mode="fast")
    layout = pr.Layout(1, False)
    whole, _, _ = bt.texel_batch(s, opts, np.arange(s.n_texels), 1, layout)
    some = np.array([1, 4, 5])
    alone, _, _ = bt.texel_batch(s, opts, some, 1, layout)
    x = _random_lobes(s.n_texels, 1, seed=20)
    sub = whole.subset(some)
    assert sub.n_texels == 3
    for a, b in zip(sub.cost(x[some]), alone.cost(x[some])):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(sub.step_system(x[some]), alone.step_system(x[some])):
        np.testing.assert_array_equal(a, b)


def test_screening_costs_are_the_cost_of_each_shape(monkeypatch):
    """``Batch.costs`` evaluates S shapes per texel at once, a block of
    shapes at a time: each column is ``Batch.cost`` of that shape (a noisy
    tile, where the normal-equation form loses ~1e−12 of the cost)."""
    s = _noisy_tile(600, seed=21, rows=2, cols=3)
    opts = FitOptions(mode="fast")
    for k, block in ((1, 1 << 18), (2, 1)):  # one block of shapes, and one shape per block
        monkeypatch.setattr(sys.modules["btfkit.fitting.batched.lm"], "_SHAPES_BLOCK", block)
        batch, _, _ = bt.texel_batch(s, opts, np.arange(s.n_texels), k, pr.Layout(k, False))
        xs = np.stack([_random_lobes(s.n_texels, k, seed=22 + j) for j in range(5)], axis=1)
        want = np.stack([batch.cost(xs[:, j])[0] for j in range(5)], axis=1)
        np.testing.assert_allclose(batch.costs(xs), want, rtol=1e-9)


def test_normal_equations_are_the_same_with_weights_shared_or_per_channel():
    """Shared weights form Jᵀr as [G Q]ᵀyt less the linear terms (no
    residual), weights per channel from the residual: given the same
    weight in every channel, the two step systems agree."""
    wi, wr = bonn_pairs(500, seed=23)
    truth = two_materials(2, 2, seed=23)
    rng = np.random.default_rng(23)
    y = btf_value(truth[:, None], wi[None], wr[None]) + rng.normal(0, 0.01, (4, 500, 3))
    w = rng.uniform(0.5, 2.0, (4, 500))
    shared = tile_samples(y, wi, wr, weights=w)
    per = tile_samples(y, wi, wr, weights=np.repeat(w[..., None], 3, axis=2))
    for k, iso in ((1, False), (2, True)):
        layout = pr.Layout(k, iso)
        a = bt.texel_batch(shared, FitOptions(), np.arange(4), k, layout)[0]
        b = bt.texel_batch(per, FitOptions(), np.arange(4), k, layout)[0]
        assert a.at.shape[1] == 1 and b.at.shape[1] == 3
        x = _random_lobes(4, k, seed=24, iso=iso)
        for p, q in zip(a.step_system(x), b.step_system(x)):
            np.testing.assert_allclose(p, q, rtol=1e-9, atol=1e-12 * np.abs(q).max())


def test_the_readers_mean_products_are_those_of_its_samples():
    """With every sample valid the reader takes each direction's mean p from
    the worker's direction tables; it is the mean over the tile's samples
    (what the stratified subset is binned by).  A masked sample leaves it
    to be formed from the samples."""
    rng = np.random.default_rng(25)
    V, L, tr, tc = 9, 8, 2, 3
    values = rng.uniform(0.01, 1, (V, L, tr, tc, 3)).astype(np.float32)
    v, lt = bonn81().vectors[rng.choice(81, V, replace=False)], bonn81().vectors[rng.choice(81, L, replace=False)]
    wr = np.broadcast_to(v[:, None, None], (V, tr, tc, 3)) + rng.normal(0, 0.01, (V, tr, tc, 3))
    wi = np.broadcast_to(lt[:, None, None], (L, tr, tc, 3)) + rng.normal(0, 0.01, (L, tr, tc, 3))
    mask = np.zeros((V, L, tr, tc), np.uint8)
    srt = cube_tile_samples(values, mask, wi, wr, n_groups=12)
    np.testing.assert_allclose(srt.mean_p, srt.p.mean(axis=0), rtol=1e-12, atol=1e-15)
    mask[2, 3, 1, 1] = 1
    assert cube_tile_samples(values, mask, wi, wr, n_groups=12).mean_p is None
