"""Choosing a representation: the known-best candidate on constructed cubes,
the rules of the choice, the fit folder and report it writes, the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from btfkit.errors import ConfigError
from btfkit.fitting.represent import Candidate, choose, factorization_floor, fit_representation, max_ranks, rank_grid
from btfkit.fitting.synthetic import render_cube
from btfkit.geometry import bonn81
from btfkit.reflectance import LafortuneParams
from btfkit.store.cube import write_cube
from btfkit.store.fit import read_fit

DIRS = bonn81().vectors[::4]
R, C = 8, 6


def _cube(path, values):
    V, L, R, C = values.shape[:4]
    vd = np.broadcast_to(np.asarray(DIRS, np.float32)[:, None, None], (V, R, C, 3))
    ld = np.broadcast_to(np.asarray(DIRS, np.float32)[:, None, None], (L, R, C, 3))
    attrs = {"working_space": "sRGB", "cos_included": True, "pitch_m": 1e-4, "source": "test"}
    return write_cube(path, values.astype(np.float32), np.zeros(values.shape[:4], np.uint8),
                      np.ascontiguousarray(vd), np.ascontiguousarray(ld), attrs, tile=4)


def test_rank_grid_and_max_ranks():
    assert rank_grid((3,)) == [(1,), (2,), (3,)]
    assert (2, 0) in rank_grid((2, 1)) and (1, 1) in rank_grid((2, 1)) and len(rank_grid((2, 1))) == 4
    # rgb: 3 coefficients and D/T basis floats per rank
    assert max_ranks("rgb", 30, texels=100, directions=100) == (7,)
    ky, kc = max_ranks("luma-chroma", 30, texels=100, directions=100)
    assert ky == 15 and kc == 5  # the colour differences get at most half the budget


def test_choose_rules():
    a = Candidate("factorized", "rgb", (2,), floats_per_texel=10, rel_fit=0.02, rel_all=0.10)
    b = Candidate("guided", "luma-chroma", (2, 1), lobes=1, floats_per_texel=20, rel_fit=0.01, rel_all=0.0500)
    c = Candidate("guided", "luma-chroma", (4, 1), lobes=1, floats_per_texel=25, rel_fit=0.001, rel_all=0.0502)
    d = Candidate("lafortune", lobes=1, floats_per_texel=10, rel_fit=0.2, rel_all=0.2)
    cands = [a, b, c, d]
    assert choose(cands, budget=12) is a  # the least score within the budget
    # scores within 1 % of the best: the lower fitted error decides (no values per texel: no C_p charge)
    assert choose(cands, budget=30) is c
    assert choose(cands, tolerance=0.06) is b  # fewest floats meeting the tolerance
    assert choose(cands, tolerance=1e-9, budget=12) is a  # nothing meets it: as without a target
    with pytest.raises(ConfigError, match="no representation fits in 5"):
        choose(cands, budget=5)


def test_exact_low_rank_cube_chooses_the_smallest_exact_factorization(tmp_path):
    """A cube that is exactly rank 2 per channel with grey bases: the
    tolerance picks the fewest floats that reproduce it, a factorization
    of total rank 2, not a bigger one and not lobes."""
    rng = np.random.default_rng(0)
    V = L = len(DIRS)
    h = np.abs(rng.normal(size=(2, V, L)))
    s = rng.uniform(0.2, 1.0, size=(R, C, 3, 2))
    values = np.einsum("rcnk,kvl->vlrcn", s, h)
    cube = _cube(tmp_path / "c.zarr", values)
    res = fit_representation(cube, tmp_path / "fit", representation="auto", tolerance=1e-4, workers=1,
                             clusters=2)
    s_ = res.attrs["summary"]
    assert res.model == "factorized"
    assert sum(res.basis.ranks) == 2
    assert s_["rel_rmse"] <= 1e-4
    # nothing smaller met it
    smaller = [c for c in s_["candidates"] if c["floats_per_texel"] < s_["floats_per_texel"]]
    assert smaller and all(c["rel_fit"] > 1e-4 for c in smaller)
    report = (tmp_path / "fit" / "report.md").read_text()
    assert "Chosen: **factorized" in report and "candidates.png" in report
    assert (tmp_path / "fit" / "candidates.png").stat().st_size > 0
    back = read_fit(tmp_path / "fit")
    assert back.model == "factorized" and back.basis.rank == 2


def test_lafortune_cube_chooses_lobes_with_a_budget(tmp_path):
    """Few texels make every shared basis expensive per texel, and the cube
    is one lobe exactly: within 12 floats per texel the lobes win."""
    rng = np.random.default_rng(1)
    n = rng.uniform(5, 40, (R, C, 1))
    # lobe albedo a = ρ_s·2π/(n + 2) within the fit's energy bound (a ≤ 1)
    p = LafortuneParams(rng.uniform(0.05, 0.2, (R, C, 3)), rng.uniform(0.2, 0.8, (R, C, 3)) * (n + 2) / (2 * np.pi),
                        np.broadcast_to([-1.0, -1.0, 1.0], (R, C, 1, 3)).copy(), n)
    cube = render_cube(tmp_path / "c.zarr", p, DIRS, DIRS, noise_rel=0.001, tile=4)
    res = fit_representation(cube, tmp_path / "fit", representation="auto", budget=12, holdout=0.15, workers=1,
                             clusters=2)
    assert res.model == "lafortune"
    assert res.attrs["summary"]["floats_per_texel"] == 10
    assert res.attrs["summary"]["rel_rmse"] < 0.01
    assert res.attrs["summary"]["holdout_views"]  # the hold-out is recorded


def test_local_cube_chooses_local_bases(tmp_path):
    """Two texel populations, each exactly rank 1 on its own basis: two
    local bases of rank 1 reproduce it with fewer floats than a global
    basis of rank 2 when the texels outnumber the directions."""
    rng = np.random.default_rng(2)
    V = L = len(DIRS)
    h = np.abs(rng.normal(size=(2, V, L)))
    s = rng.uniform(0.5, 1.5, size=(R, C, 3))
    left = (np.arange(C) < C // 2)[None, :, None]
    vals = np.where(left[..., None, None], s[..., None, None] * h[0], s[..., None, None] * h[1])
    values = np.moveaxis(vals, (0, 1, 2), (2, 3, 4))
    cube = _cube(tmp_path / "c.zarr", values)
    res = fit_representation(cube, tmp_path / "fit", representation="local", colour="rgb", ranks=(1,), clusters=2,
                             workers=1)
    assert res.model == "local" and res.basis.n_clusters == 2
    assert res.attrs["summary"]["rel_rmse"] < 1e-4


def test_no_lobes_everywhere(tmp_path):
    """--lobes 0: lobe fits are diffuse only, hybrids and guides carry no
    lobe, and every family still runs."""
    rng = np.random.default_rng(3)
    p = LafortuneParams(rng.uniform(0.05, 0.2, (R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)),
                        np.zeros((R, C, 0)))
    cube = render_cube(tmp_path / "c.zarr", p, DIRS, DIRS, noise_rel=0.001, tile=4)
    res = fit_representation(cube, tmp_path / "fit", representation="auto", lobes=0, budget=20, holdout=0.1,
                             workers=1, clusters=2)
    fams = {c["family"] for c in res.attrs["summary"]["candidates"]}
    assert {"lafortune", "factorized", "local", "hybrid", "guided"} <= fams
    assert read_fit(tmp_path / "fit").params.n_lobes == 0


def _btfkit(*args):
    return subprocess.run([sys.executable, "-m", "btfkit", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_cli_budget_holdout_and_errors(tmp_path):
    rng = np.random.default_rng(4)
    p = LafortuneParams(rng.uniform(0.05, 0.2, (R, C, 3)), rng.uniform(0.5, 2.0, (R, C, 3)),
                        np.broadcast_to([-1.0, -1.0, 1.0], (R, C, 1, 3)).copy(), rng.uniform(5, 40, (R, C, 1)))
    cube = tmp_path / "c.zarr"
    render_cube(cube, p, DIRS, DIRS, noise_rel=0.01, tile=4)
    r = _btfkit("--quiet", "fit", cube, "--out", tmp_path / "f", "--budget", "40", "--holdout", "0.1",
                "--workers", "1", "--basis-clusters", "2", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["floats_per_texel"] <= 40 and s["chosen"] and s["candidates"]
    r = _btfkit("fit", cube, "--out", tmp_path / "g", "--representation", "factorized", "--colour", "luma-chroma",
                "--rank", "3", "--workers", "1")
    assert r.returncode != 0 and "needs 2 rank(s)" in r.stderr and "Traceback" not in r.stderr
    r = _btfkit("fit", cube, "--out", tmp_path / "g", "--budget", "1", "--workers", "1")
    assert r.returncode != 0 and "no representation fits in 1 floats per texel" in r.stderr
    assert "Traceback" not in r.stderr


def test_lobe_fit_holdout_masks_exactly_the_held_out_pairs(tmp_path):
    from btfkit.fitting.driver import fit_cube
    from btfkit.fitting.factorize import holdout_split
    from btfkit.fitting.options import FitOptions

    rng = np.random.default_rng(5)
    p = LafortuneParams(rng.uniform(0.05, 0.2, (R, C, 3)), rng.uniform(0.5, 2.0, (R, C, 3)),
                        np.broadcast_to([-1.0, -1.0, 1.0], (R, C, 1, 3)).copy(), rng.uniform(5, 40, (R, C, 1)))
    cube = render_cube(tmp_path / "c.zarr", p, DIRS, DIRS, tile=4)
    res = fit_cube(cube, tmp_path / "f", FitOptions(mode="fast", holdout=0.2, holdout_seed=3), workers=1,
                   report=False)
    split = holdout_split(len(DIRS), len(DIRS), 0.2, 3)
    assert np.all(res.maps["n_valid"] == len(split.train_views) * len(split.train_lights))


def test_subtract_basis_lets_lobes_fit_what_the_basis_leaves(tmp_path):
    """A cube of lobes plus a known tabulated term: with that term
    subtracted the lobe fit is exact again (the hybrid's alternation)."""
    from btfkit.fitting.driver import fit_cube
    from btfkit.fitting.options import FitOptions
    from btfkit.reflectance.basis import basis_term, table_values
    from btfkit.store.fit import FitResult, write_fit

    rng = np.random.default_rng(6)
    n = rng.uniform(5, 40, (R, C, 1))
    p = LafortuneParams(rng.uniform(0.05, 0.2, (R, C, 3)), rng.uniform(0.2, 0.8, (R, C, 3)) * (n + 2) / (2 * np.pi),
                        np.broadcast_to([-1.0, -1.0, 1.0], (R, C, 1, 3)).copy(), n)
    V = L = len(DIRS)
    term = basis_term(rng.uniform(0, 0.05, (R, C, 3, 2)), np.abs(rng.normal(size=(2, V, L))), DIRS, DIRS)
    from btfkit.fitting.synthetic import render_values

    values = render_values(p, DIRS, DIRS) + table_values(term)
    cube = _cube(tmp_path / "c.zarr", values)
    zero = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)), np.zeros((R, C, 0)))
    write_fit(tmp_path / "b", FitResult(zero, np.zeros((R, C)), np.zeros((R, C)),
                                        {"cos_included": True, "pitch_m": 0.0}, basis=term))
    plain = fit_cube(cube, tmp_path / "f0", FitOptions(mode="fast"), workers=1, report=False)
    sub = fit_cube(cube, tmp_path / "f1", FitOptions(mode="fast", subtract_basis=str(tmp_path / "b")), workers=1,
                   report=False)
    assert np.median(sub.rel_rmse) < 1e-4 < np.median(plain.rel_rmse)
    np.testing.assert_allclose(sub.params.lobe_n, n, rtol=1e-3)


def test_local_sizes_per_cluster(tmp_path):
    """Two texel populations, one exactly rank 1 and one exactly rank 3 on
    bases of their own: with a tolerance each cluster gets the fewest
    functions that reproduce it (1 and 3), fewer floats than the same rank
    everywhere; the written fit reproduces the cube, and a budget of that
    size finds the same split greedily."""
    from btfkit.fitting.evaluate import evaluate
    from btfkit.fitting.factorize import factorize_cube
    from btfkit.fitting.represent import allocate_cluster_ranks
    from btfkit.store.cube import open_cube

    rng = np.random.default_rng(5)
    V = L = len(DIRS)
    R, C = 24, 24  # texels enough that a cluster's basis costs less than its coefficients
    h = np.abs(rng.normal(size=(4, V, L)))
    s1 = rng.uniform(0.5, 1.5, size=(R, C, 3))
    s3 = rng.uniform(0.2, 1.0, size=(R, C, 3, 3))
    left = (np.arange(C) < C // 2)[None, :, None, None, None]
    vals = np.where(left, s1[..., None, None] * h[0], np.einsum("rcnk,kvl->rcnvl", s3, h[1:]))
    values = np.moveaxis(vals, (0, 1, 2), (2, 3, 4))
    cube = _cube(tmp_path / "c.zarr", values)
    res = fit_representation(cube, tmp_path / "fit", representation="local", colour="rgb", clusters=2,
                             tolerance=1e-4, workers=1, cap=40)
    s_ = res.attrs["summary"]
    chosen = next(c for c in s_["candidates"] if c["chosen"])
    assert sorted(map(list, chosen["cluster_ranks"])) == [[1], [3]], chosen["label"]
    uniform = [c for c in s_["candidates"] if not c["cluster_ranks"] and c["rel_fit"] <= 1e-4]
    assert uniform and chosen["floats_per_texel"] < min(c["floats_per_texel"] for c in uniform)
    # the stored fit: zero functions above each cluster's rank, and it reproduces the cube
    back = read_fit(tmp_path / "fit")
    cube = open_cube(tmp_path / "c.zarr")
    pred = evaluate(back, np.asarray(DIRS), np.asarray(DIRS))  # (V, L, R, C, 3)
    rel = np.linalg.norm(pred - values) / np.linalg.norm(values)
    assert rel <= 1e-4 and abs(rel - s_["rel_rmse"]) <= 1e-5
    # a budget of exactly that size: the greedy allocation finds the same split
    fr = factorize_cube(cube, colour="rgb", ranks=(4,), clusters=2, workers=1)
    by_budget = allocate_cluster_ranks(fr, budget=chosen["floats_per_texel"])
    assert sorted(by_budget[:, 0].tolist()) == [1, 3]
    assert allocate_cluster_ranks(fr, budget=0.5) is None  # not even rank 1 everywhere fits


def test_choose_prefers_the_smaller_model_at_the_noise_floor():
    """Two candidates whose scores and fitted errors differ by less than the
    margin (a bigger model fitting the noise slightly better): the smaller
    wins; a fitted error lower by more than the margin still decides."""
    n = 3 * 41 * 41  # values per texel
    small = Candidate("lafortune", lobes=1, floats_per_texel=10, rel_fit=0.00300, rel_all=0.00301, values_per_texel=n)
    big = Candidate("guided", "luma-chroma", (14, 6), lobes=1, floats_per_texel=59, rel_fit=0.00298, rel_all=0.00300,
                    values_per_texel=n)
    # C_p: 49 more floats fit the noise by ≈ σ²·49/n; the gain (0.00300² − 0.00298²) is below twice that
    assert 0.00300 ** 2 - 0.00298 ** 2 < 2 * 0.00298 ** 2 * 49 / n
    assert choose([small, big], budget=60) is small
    # a gain above it decides for the bigger model
    bigger = Candidate("guided", "luma-chroma", (14, 6), lobes=1, floats_per_texel=59, rel_fit=0.00290,
                       rel_all=0.00300, values_per_texel=n)
    assert 0.00300 ** 2 - 0.00290 ** 2 > 2 * 0.00290 ** 2 * 49 / n
    assert choose([small, bigger], budget=60) is bigger
    better = Candidate("factorized", "rgb", (12,), floats_per_texel=50, rel_fit=0.0020, rel_all=0.00300,
                       values_per_texel=n)
    assert choose([small, big, better], budget=60) is better


@pytest.mark.parametrize("rep", ["factorized", "guided"])
def test_reported_holdout_error_is_what_the_viewer_shows_there(tmp_path, rep):
    """The held-out error a fit reports is the error of the evaluation the
    viewer and reconstruct use (``fitting.evaluate``) at the held-out pairs,
    on a material of another family (microfacet): measured, not assumed."""
    import math

    from btfkit.fitting.bench_representations import render_material_cube
    from btfkit.fitting.evaluate import evaluate
    from btfkit.fitting.factorize import holdout_split
    from btfkit.geometry import mean_directions
    from btfkit.reflectance.materials import MicrofacetMaterial

    dirs = np.asarray(bonn81().vectors[::3], np.float64)
    cube = render_material_cube(tmp_path / "c.zarr", MicrofacetMaterial(8, 8, 0), dirs, dirs, noise_sigma=0.0,
                                seed=1, tile=8)
    res = fit_representation(cube, tmp_path / "fit", representation=rep, holdout=0.15, seed=0, workers=1,
                             ranks=(3, 1), report=False)
    s = res.attrs["summary"]
    train = holdout_split(cube.n_views, cube.n_lights, 0.15, 0).train_pairs()
    y = np.asarray(cube.data[...], np.float64)
    valid = np.asarray(cube.mask[...]) == 0
    pred = evaluate(tmp_path / "fit", mean_directions(cube.view_dirs), mean_directions(cube.light_dirs))

    def rel(sel):
        m = sel[:, :, None, None] & valid
        return math.sqrt(((pred - y)[m] ** 2).sum() / (y[m] ** 2).sum())

    # float32 storage of the coefficients and bases: relative agreement to ~1e-6
    assert rel(train) == pytest.approx(s["rel_rmse"], rel=1e-5)
    assert rel(~train) == pytest.approx(s["rel_rmse_holdout"], rel=1e-5)


def test_fit_does_not_replace_another_finished_fit_without_force(tmp_path, capsys):
    """A finished fit at --out made with other options (lobes: another mode;
    a representation: another budget) is refused without --force and left
    as it was; the same fit again is allowed (it resumes or recomputes)."""
    from btfkit.cli.main import main

    rng = np.random.default_rng(3)
    V = L = len(DIRS)
    h = np.abs(rng.normal(size=(2, V, L)))
    s = rng.uniform(0.2, 1.0, size=(R, C, 3, 2))
    _cube(tmp_path / "c.zarr", np.einsum("rcnk,kvl->vlrcn", s, h))
    cube, out, rep = str(tmp_path / "c.zarr"), str(tmp_path / "fit"), str(tmp_path / "rep")
    assert main(["--quiet", "fit", cube, "--out", out, "--mode", "fast", "--workers", "1"]) == 0
    before = (tmp_path / "fit" / "tiles" / "manifest.json").read_bytes()
    assert main(["--quiet", "fit", cube, "--out", out, "--mode", "fast", "--workers", "1"]) == 0  # the same: resumed
    assert main(["--quiet", "fit", cube, "--out", out, "--mode", "balanced", "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "holds a finished fit that is not this one (made with other options (mode 'fast' → 'balanced'" in err
    assert "--force" in err and (tmp_path / "fit" / "tiles" / "manifest.json").read_bytes() == before
    assert main(["--quiet", "fit", cube, "--out", out, "--mode", "balanced", "--workers", "1", "--force"]) == 0
    args = ["--quiet", "fit", cube, "--out", rep, "--representation", "factorized", "--workers", "1"]
    assert main([*args, "--budget", "30"]) == 0
    assert main([*args, "--budget", "30"]) == 0
    assert main([*args, "--budget", "20"]) == 2
    assert "budget 30.0 → 20.0" in capsys.readouterr().err
    assert read_fit(tmp_path / "rep").attrs["choice"]["budget"] == 30.0


def test_choose_keeps_no_candidate_worse_than_the_plain_factorization_on_measured_directions():
    """A guide with the best score but a fitted error above the plain
    truncated SVD's of the same budget is passed over for one that is not
    (C_p decides, so a bigger model fitting the noise does not pass); other
    factorizations (ranks per texel, luma-chroma) are candidates like any
    other, not the floor."""
    n = 3 * 81 * 81
    plain = Candidate("factorized", "rgb", (2,), floats_per_texel=8.6, rel_fit=0.0913, rel_all=0.80,
                      values_per_texel=n)
    iso = Candidate("guided", "luma-chroma", (1, 1), lobes=1, guide="isotropic", floats_per_texel=8.6,
                    rel_fit=0.1267, rel_all=0.30, values_per_texel=n)
    shared = Candidate("guided", "luma-chroma", (2, 1), lobes=1, guide="shared", floats_per_texel=9.9,
                       rel_fit=0.0900, rel_all=0.60, values_per_texel=n)
    assert factorization_floor([plain, iso, shared], 0.003 ** 2) == [plain, shared]
    assert choose([plain, iso, shared], budget=10) is shared
    per_texel = Candidate("factorized", "luma-chroma", (3, 1), floats_per_texel=9.1, rel_fit=0.065, rel_all=1.0,
                          values_per_texel=n, texel_lambda=1e-6)
    assert choose([plain, iso, shared, per_texel], budget=10) is shared
    assert choose([plain, iso], budget=10) is plain  # nothing else represents the measurements as well
    # without a plain factorization in the pool (a lobes-only fit) there is no floor
    assert choose([iso, shared], budget=10) is iso
    # the floor is C_p's, not the raw fitted error: a model that is 0.1 % lower by fitting noise does not pass
    big = Candidate("guided", "luma-chroma", (20, 5), lobes=1, guide="isotropic", floats_per_texel=59,
                    rel_fit=0.0030 * 0.9995, rel_all=0.1, values_per_texel=n)
    ref = Candidate("factorized", "rgb", (2,), floats_per_texel=10, rel_fit=0.0030, rel_all=0.5, values_per_texel=n)
    # its gain in squared error is below the σ²·2Δp/N that C_p charges for its 49 more floats
    assert ref.rel_fit ** 2 - big.rel_fit ** 2 < 2 * big.rel_fit ** 2 * (59 - 10) / n
    assert big.rel_fit < ref.rel_fit and choose([ref, big], budget=60) is ref


def test_report_names_what_the_floor_passed_over():
    """report.md says which better-scoring candidates the choice passed over
    for representing the measured directions worse than the plain SVD."""
    from btfkit.fitting.report import _passed_over

    n = 3 * 81 * 81
    plain = Candidate("factorized", "rgb", (2,), floats_per_texel=8.6, rel_fit=0.0913, rel_all=0.80, values_per_texel=n)
    iso = Candidate("guided", "luma-chroma", (1, 1), lobes=1, guide="isotropic", floats_per_texel=8.6,
                    rel_fit=0.1267, rel_all=0.30, values_per_texel=n)
    shared = Candidate("guided", "luma-chroma", (2, 1), lobes=1, guide="shared", floats_per_texel=9.9,
                       rel_fit=0.0900, rel_all=0.60, values_per_texel=n, chosen=True)
    cands = [c.to_dict() for c in (plain, iso, shared)]
    (line,) = [l for l in _passed_over(cands, {"budget": 10}, [shared.to_dict()]) if l]
    assert line.startswith("Passed over: 1 candidate ") and iso.label in line and "score 0.30000" in line
    # nothing better passed over: no line
    assert _passed_over(cands, {"budget": 10}, [iso.to_dict()]) == []
    assert _passed_over(cands, {"tolerance": 0.5}, [shared.to_dict()]) == []
