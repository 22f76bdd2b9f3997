"""fitting.evaluate and ``btfkit reconstruct``: the BTF a fit represents,
at its table directions (the tables as they are), between them (as the
viewer interpolates), and written back as a cube."""

import json
import subprocess
import sys

import numpy as np
import pytest

from btfkit.cli.main import main
from btfkit.errors import DataError
from btfkit.fitting import FitOptions, fit_cube
from btfkit.fitting.evaluate import (
    Evaluator, directions_named, evaluate, evaluate_at_table, reconstruct, table_directions,
)
from btfkit.fitting.synthetic import render_cube
from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.reflectance import LafortuneParams, btf_value
from btfkit.reflectance.basis import LUMA_CHROMA, BasisTerm, basis_term, interpolated_values, table_values
from btfkit.store.cube import open_cube
from btfkit.store.fit import FitResult, read_fit, write_fit

R, C = 5, 7
VIEWS = bonn81().vectors[::4]  # 21
LIGHTS = bonn81().vectors[::3]  # 27
ATTRS = {"cos_included": True, "pitch_m": 1e-4, "working_space": "sRGB", "source": "synthetic"}


def zero_params(k=0):
    return LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, k, 3)), np.zeros((R, C, k)))


def lobe_params(rng):
    c = np.concatenate([rng.uniform(-1, -0.6, (R, C, 1, 2)), rng.uniform(0.6, 1.0, (R, C, 1, 1))], axis=-1)
    return LafortuneParams(rng.uniform(0.05, 0.3, (R, C, 3)), rng.uniform(0.1, 0.5, (R, C, 3)), c,
                           rng.uniform(5, 40, (R, C, 1)))


def factorized_basis(rng, clusters=1, ranks=(2, 1)):
    groups = ((0,), (1, 2))
    h = [rng.normal(size=(clusters, k, len(VIEWS), len(LIGHTS))) for k in ranks]
    s = [rng.normal(size=(R, C, len(g), k)) for g, k in zip(groups, ranks)]
    cluster = rng.integers(0, clusters, (R, C))
    return BasisTerm(LUMA_CHROMA, groups, h, s, cluster, VIEWS, LIGHTS)


def stored(path, params, basis, model, **attrs):
    """Write the fit and read it back (the tables as stored: float32)."""
    res = FitResult(params, np.zeros((R, C)), np.zeros((R, C)), {**ATTRS, "model": model, **attrs}, basis=basis)
    write_fit(path, res)
    return read_fit(path)


@pytest.fixture(params=[1, 2], ids=["1-cluster", "2-clusters"])
def factorized(request, tmp_path):
    rng = np.random.default_rng(request.param)
    model = "factorized" if request.param == 1 else "local"
    return stored(tmp_path / "fit", zero_params(), factorized_basis(rng, request.param), model), tmp_path / "fit"


@pytest.fixture
def hybrid(tmp_path):
    rng = np.random.default_rng(7)
    b = basis_term(rng.normal(scale=0.05, size=(R, C, 3, 2)), rng.normal(size=(2, len(VIEWS), len(LIGHTS))), VIEWS, LIGHTS)
    return stored(tmp_path / "hyb", lobe_params(rng), b, "hybrid"), tmp_path / "hyb"


def off_table(n, seed):
    """Directions between the table's (none equal to one of them)."""
    rng = np.random.default_rng(seed)
    return spherical_to_vector(rng.uniform(0.05, 1.2, n), rng.uniform(0, 2 * np.pi, n))


def lobes(fit, views, lights):
    p = fit.params[:, :, None, None]
    return np.moveaxis(btf_value(p, lights[None], views[:, None], cos_included=fit.cos_included), (0, 1), (2, 3))


def test_at_the_table_the_tables_are_used_as_they_are(factorized):
    fit, path = factorized
    for source in (fit, path):  # a FitResult or a fit folder
        np.testing.assert_array_equal(evaluate_at_table(source), table_values(fit.basis))
    views, lights = table_directions(fit)
    np.testing.assert_array_equal(views, fit.basis.view_dirs)
    # the same directions given in float64 (not float32-rounded) are the table's too
    np.testing.assert_array_equal(evaluate(fit, VIEWS, LIGHTS), table_values(fit.basis))
    # a subset, in another order
    vi, li = [5, 0, 20], [26, 3]
    np.testing.assert_array_equal(evaluate(fit, VIEWS[vi], LIGHTS[li]), table_values(fit.basis, views=vi, lights=li))


def test_between_the_table_the_basis_is_interpolated_as_the_viewer_does(factorized):
    fit, _ = factorized
    views, lights = off_table(6, 1), off_table(9, 2)
    want = interpolated_values(fit.basis, views, lights)
    np.testing.assert_allclose(evaluate(fit, views, lights), want, rtol=1e-12, atol=1e-13)
    # mixed: table pairs from the table, every other pair interpolated
    mv, ml = np.concatenate([VIEWS[:3], views[:2]]), np.concatenate([lights[:2], LIGHTS[4:6]])
    got = evaluate(fit, mv, ml)
    np.testing.assert_array_equal(got[:3, 2:], table_values(fit.basis, views=[0, 1, 2], lights=[4, 5]))
    np.testing.assert_allclose(got[3:], interpolated_values(fit.basis, mv[3:], ml), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(got[:, :2], interpolated_values(fit.basis, mv, ml[:2]), rtol=1e-12, atol=1e-13)


def test_rows_and_blocks_equal_the_whole(factorized):
    fit, _ = factorized
    views, lights = np.concatenate([VIEWS[:4], off_table(3, 3)]), LIGHTS[::2]
    whole = evaluate(fit, views, lights)
    assert whole.shape == (7, 14, R, C, 3) and whole.dtype == np.float64
    np.testing.assert_array_equal(evaluate(fit, views, lights, slice(1, 4)), whole[:, :, 1:4])
    np.testing.assert_array_equal(evaluate(fit, views, lights, slice(None, None, 2)), whole[:, :, ::2])
    ev = Evaluator(fit, views, lights, block_bytes=1)  # one row per block
    assert ev.block_rows(C) == 1
    np.testing.assert_array_equal(ev(), whole)
    np.testing.assert_array_equal(ev(slice(2, 5), slice(3, 6)), whole[:, :, 2:5, 3:6])


def test_hybrid_is_lobes_plus_basis(hybrid):
    fit, _ = hybrid
    assert fit.params.n_lobes == 1
    views, lights = fit.basis.view_dirs, fit.basis.light_dirs  # as stored (float32)
    np.testing.assert_array_equal(evaluate_at_table(fit), lobes(fit, views, lights) + table_values(fit.basis))
    views, lights = off_table(4, 4), off_table(5, 5)
    np.testing.assert_allclose(evaluate(fit, views, lights),
                               lobes(fit, views, lights) + interpolated_values(fit.basis, views, lights),
                               rtol=1e-12, atol=1e-13)


def test_the_basis_is_drawn_above_the_horizon_only_when_cos_is_included(hybrid, tmp_path):
    fit, _ = hybrid
    below = np.array([[0.6, 0.0, -0.8]])
    assert not evaluate(fit, VIEWS[:3], below).any()  # cos θ_i ≤ 0: nothing, as in the shader
    no_cos = stored(tmp_path / "nocos", fit.params, fit.basis, "hybrid", cos_included=False)
    got = evaluate(no_cos, VIEWS[:3], below)
    want = lobes(no_cos, VIEWS[:3], below) + interpolated_values(no_cos.basis, VIEWS[:3], below)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    assert np.abs(got).max() > 0


def test_lafortune_fit_from_fit_cube(tmp_path):
    rng = np.random.default_rng(3)
    truth = lobe_params(rng)[:4, :4]
    dirs = bonn81().vectors[::4]
    cube = render_cube(tmp_path / "cube.zarr", truth, dirs, dirs, tile=4)
    fit_cube(cube, tmp_path / "fit", FitOptions(mode="fast", n_lobes=1, residual_rank=0), workers=1, report=False)
    fit = read_fit(tmp_path / "fit")
    assert fit.basis is None and fit.model == "lafortune"
    views, lights = table_directions(fit)  # no basis: the source cube's directions
    np.testing.assert_allclose(views, dirs, atol=1e-7)
    np.testing.assert_array_equal(evaluate_at_table(fit), lobes(fit, views, lights))
    np.testing.assert_allclose(evaluate_at_table(fit), np.asarray(cube.data[...]), rtol=0.05, atol=1e-3)
    out = reconstruct(tmp_path / "fit", tmp_path / "rec.zarr", tile=2)
    np.testing.assert_array_equal(np.asarray(out.data[...]), evaluate_at_table(fit).astype(np.float32))
    # the source cube gone: Bonn 81
    (tmp_path / "cube.zarr").rename(tmp_path / "moved.zarr")
    assert len(table_directions(fit)[0]) == 81


def _cli(*args):
    return main(["--quiet", *[str(a) for a in args]])


def test_reconstruct_writes_the_represented_btf(hybrid, tmp_path, capsys):
    fit, path = hybrid
    out = tmp_path / "rec.zarr"
    assert _cli("reconstruct", path, "--out", out, "--tile", 2, "--json") == 0
    info = json.loads(capsys.readouterr().out)
    assert info == {"out": str(out), "shape": [21, 27, R, C, 3], "model": "hybrid"}
    cube = open_cube(out)
    assert cube.tile == 2 and cube.data.chunks == (21, 27, 2, 2, 3)
    np.testing.assert_array_equal(np.asarray(cube.data[...]), evaluate_at_table(fit).astype(np.float32))
    assert not np.asarray(cube.mask[...]).any()
    np.testing.assert_array_equal(cube.view_dirs, np.broadcast_to(fit.basis.view_dirs[:, None, None], (21, R, C, 3)).astype(np.float32))
    a = cube.attrs
    assert (a["working_space"], a["cos_included"], a["pitch_m"]) == ("sRGB", True, 1e-4)
    assert a["source"] == f"reconstruct:{path}" and a["representation"] == "hybrid"
    # at Bonn 81 (in between the fit's 21 × 27, and at its own where they coincide)
    b81 = bonn81().vectors
    assert _cli("reconstruct", path, "--out", tmp_path / "b81.zarr", "--directions", "bonn81", "--tile", 3) == 0
    cube = open_cube(tmp_path / "b81.zarr")
    assert cube.shape == (81, 81, R, C, 3)
    np.testing.assert_allclose(np.asarray(cube.data[...]), evaluate(fit, b81, b81), rtol=2e-7, atol=1e-7)
    np.testing.assert_allclose(np.asarray(cube.data[::4, ::3]), evaluate_at_table(fit), rtol=2e-7, atol=1e-7)
    # the directions of another cube
    assert _cli("reconstruct", path, "--out", tmp_path / "again.zarr", "--directions", tmp_path / "b81.zarr") == 0
    # (its directions are float32: the lobes move by their rounding, the basis reads the same table entries)
    again = open_cube(tmp_path / "again.zarr")
    np.testing.assert_allclose(np.asarray(again.data[...]), np.asarray(cube.data[...]), rtol=1e-5, atol=1e-6)
    assert again.attrs["directions"] == str(tmp_path / "b81.zarr")


def test_factorized_round_trip_is_its_table_of_rank_k(tmp_path):
    rng = np.random.default_rng(11)
    fit = stored(tmp_path / "fit", zero_params(), factorized_basis(rng, 1, ranks=(2, 1)), "factorized")
    cube = reconstruct(tmp_path / "fit", tmp_path / "rec.zarr", tile=4)
    data = np.asarray(cube.data[...])
    np.testing.assert_array_equal(data, table_values(fit.basis).astype(np.float32))
    # one basis for the whole BTF: the (directions × texel channels) matrix has rank k = 3
    sv = np.linalg.svd(data.reshape(21 * 27, -1).astype(np.float64), compute_uv=False)
    assert sv[3] < 1e-6 * sv[0] and sv[2] > 1e-3 * sv[0]
    assert cube.attrs["representation"] == "factorized" and cube.attrs["basis_rank"] == 3


def test_directions_must_be_unit_vectors(hybrid):
    fit, _ = hybrid
    with pytest.raises(DataError, match="view_dirs"):
        evaluate(fit, 2 * VIEWS, LIGHTS)
    with pytest.raises(DataError, match="light_dirs"):
        evaluate(fit, VIEWS, np.zeros((0, 3)))


def _one_line_error(p, *needles):
    assert p.returncode != 0
    assert "Traceback" not in p.stderr
    lines = [l for l in p.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("btfkit: error: "), p.stderr
    for n in needles:
        assert n in lines[0]


def _run(*args):
    return subprocess.run([sys.executable, "-m", "btfkit", "--quiet", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_errors_are_one_line_and_write_nothing(hybrid, tmp_path):
    _, path = hybrid
    _one_line_error(_run("reconstruct", tmp_path / "nofit", "--out", tmp_path / "a.zarr"), "nofit")
    _one_line_error(_run("reconstruct", path, "--out", tmp_path / "b.zarr", "--directions", "sideways"), "sideways")
    (path / "params.zarr" / "zarr.json").write_text("{ not json")
    _one_line_error(_run("reconstruct", path, "--out", tmp_path / "c.zarr"), "params.zarr")
    assert not any((tmp_path / n).exists() for n in ("a.zarr", "b.zarr", "c.zarr"))


def test_a_residual_stored_without_tables_takes_the_source_cubes(tmp_path):
    rng = np.random.default_rng(5)
    params = lobe_params(rng)
    cube = render_cube(tmp_path / "cube.zarr", params, VIEWS, LIGHTS, tile=4)
    h, s = rng.normal(size=(1, len(VIEWS), len(LIGHTS))), rng.normal(scale=0.01, size=(R, C, 3, 1))
    attrs = {**ATTRS, "model": "lafortune", "source": str(cube.path)}
    write_fit(tmp_path / "fit", FitResult(params, np.zeros((R, C)), np.zeros((R, C)), attrs, residual_h=h, residual_s=s))
    fit = read_fit(tmp_path / "fit")
    assert fit.basis is None and fit.residual_rank == 1
    views, lights = table_directions(fit)
    np.testing.assert_allclose(views, VIEWS, atol=1e-7)
    want = lobes(fit, views, lights) + table_values(basis_term(fit.residual_s, fit.residual_h, views, lights))
    np.testing.assert_array_equal(evaluate_at_table(fit), want)
    (tmp_path / "cube.zarr").rename(tmp_path / "gone.zarr")
    with pytest.raises(DataError, match="no direction tables"):
        evaluate_at_table(fit)


# --- guided: the lobes guide the interpolation of a factorization of the data ---------------


def guide_params(rng, rho_s=None):
    """One lobe C = (−1, −1, 1), n = 50 (a mirror peak narrower than the
    table's spacing), ρ_d = 0 as the guided fits store it."""
    c = np.broadcast_to(np.array([-1.0, -1.0, 1.0]), (R, C, 1, 3)).copy()
    rho_s = rng.uniform(0.2, 1.0, (R, C, 3)) if rho_s is None else rho_s
    return LafortuneParams(np.zeros((R, C, 3)), rho_s, c, np.full((R, C, 1), 50.0))


@pytest.fixture
def guided(tmp_path):
    rng = np.random.default_rng(13)
    return stored(tmp_path / "guided", guide_params(rng), factorized_basis(rng, 1, ranks=(3, 2)), "guided")


def guided_by_loop(fit, views, lights):
    """The guided value from its formula, one texel and one direction pair
    at a time: g(ω) + Σ_a Σ_b w_a(ω_i) w_b(ω_r) [(s·H)[v_b, l_a] − g(L_a, V_b)],
    0 for a light below the horizon when the cube includes cos θ_i."""
    from btfkit.geometry.interpolation import build_lookup, interpolation_weights

    b = fit.basis
    table = table_values(b)  # (V, L, R, C, 3): (s·H) at the table pairs
    light_lookup, view_lookup = build_lookup(b.light_dirs), build_lookup(b.view_dirs)
    out = np.zeros((len(views), len(lights), R, C, 3))
    for j, wi in enumerate(lights):
        li, lw = interpolation_weights(light_lookup, wi)
        for i, wr in enumerate(views):
            vi, vw = interpolation_weights(view_lookup, wr)
            for r in range(R):
                for c in range(C):
                    p = fit.params[r, c]
                    value = btf_value(p, wi, wr, cos_included=fit.cos_included)
                    for a in range(3):
                        for q in range(3):
                            la, vb = b.light_dirs[li[a]], b.view_dirs[vi[q]]
                            g_table = btf_value(p, la, vb, cos_included=fit.cos_included)
                            value = value + lw[a] * vw[q] * (table[vi[q], li[a], r, c] - g_table)
                    out[i, j, r, c] = value if (wi[2] > 0 or not fit.cos_included) else 0.0
    return out


def test_guided_at_the_table_is_the_table(guided, tmp_path):
    fit = guided
    assert fit.model == "guided" and fit.params.n_lobes == 1 and not fit.params.rho_d.any()
    np.testing.assert_array_equal(evaluate_at_table(fit), table_values(fit.basis))
    np.testing.assert_array_equal(evaluate(fit, VIEWS, LIGHTS), table_values(fit.basis))  # float64 directions
    # the lobes are really there (they cancel only at the table)
    assert np.abs(lobes(fit, fit.basis.view_dirs, fit.basis.light_dirs)).max() > 0.1
    vi, li = [5, 0, 20], [26, 3]
    np.testing.assert_array_equal(evaluate(fit, VIEWS[vi], LIGHTS[li]), table_values(fit.basis, views=vi, lights=li))


def test_guided_between_the_table_is_its_formula(guided):
    fit = guided
    views, lights = off_table(4, 21), off_table(5, 22)
    # mirror pairs, where the lobe peaks, and table directions on one axis
    mirror = lights[:2] * np.array([-1.0, -1.0, 1.0])
    # (as stored, float32: the loop's g(ω) and g(table) then see the same directions)
    views = np.concatenate([views, mirror, fit.basis.view_dirs[[0, 7]]])
    lights = np.concatenate([lights, fit.basis.light_dirs[[2]], [[0.6, 0.0, -0.8]]])  # and one below the horizon
    got = evaluate(fit, views, lights)
    want = guided_by_loop(fit, views, lights)
    # table pairs inside the mixed request are the table (the formula's weights there are (1, 0, 0) up to the
    # rounding of the stored directions, as evaluate matches them: MATCH_TOLERANCE)
    np.testing.assert_array_equal(got[-2:, -2], table_values(fit.basis, views=[0, 7], lights=[2])[:, 0])
    np.testing.assert_allclose(got[-2:, -2], want[-2:, -2], rtol=1e-6, atol=1e-6)
    between = np.ones(got.shape[:2], bool)
    between[-2:, -2] = False
    np.testing.assert_allclose(got[between], want[between], rtol=1e-12, atol=1e-13)
    assert not got[:, -1].any()  # below the horizon: nothing, as for the basis term
    # not the hybrid's sum: the correction is really applied
    plain = lobes(fit, views, lights) + interpolated_values(fit.basis, views, lights)
    assert np.abs(got - plain)[:, :-1].max() > 0.1
    # blocks of rows and a subset of texels give the same
    ev = Evaluator(fit, views, lights, block_bytes=1)
    assert ev.block_rows(C) == 1
    np.testing.assert_array_equal(ev(slice(1, 4), slice(2, 5)), got[:, :, 1:4, 2:5])


def test_guided_without_cos_included_is_its_formula_below_the_horizon(guided, tmp_path):
    fit = stored(tmp_path / "nocos", guided.params, guided.basis, "guided", cos_included=False)
    views, lights = off_table(3, 23), np.array([[0.6, 0.0, -0.8], [0.0, 0.28, 0.96]])
    got = evaluate(fit, views, lights)
    np.testing.assert_allclose(got, guided_by_loop(fit, views, lights), rtol=1e-12, atol=1e-13)
    assert np.abs(got[:, 0]).max() > 0


def test_guided_reproduces_the_peak_that_plain_interpolation_misses(tmp_path):
    """A BTF that is a narrow lobe plus a diffuse term, tabulated at the
    fit's directions as an exact rank-2 basis (the lobe's shape and cos θ_i,
    per-channel coefficients ρ_s and ρ_d).  Between table directions a
    factorized fit of it interpolates the table and misses the mirror peak;
    guided by the lobe, only the smooth diffuse term is interpolated."""
    from btfkit.reflectance.basis import IDENTITY

    rng = np.random.default_rng(17)
    rho_s = rng.uniform(0.5, 1.0, (R, C, 3))
    rho_d = rng.uniform(0.05, 0.2, (R, C, 3))
    g = guide_params(rng, rho_s)
    unit = LafortuneParams(np.zeros(3), np.ones(3), g.lobe_c[0, 0], g.lobe_n[0, 0])
    shape = btf_value(unit, LIGHTS[None], VIEWS[:, None])[..., 0]  # (V, L): the lobe with ρ_s = 1, cos θ_i
    cos_i = np.broadcast_to(LIGHTS[None, :, 2], shape.shape)
    h = [np.stack([shape, cos_i])[None]]  # (1 cluster, 2, V, L)
    s = [np.stack([rho_s, rho_d], axis=-1)]  # (R, C, 3, 2)
    basis = BasisTerm(IDENTITY, ((0, 1, 2),), h, s, np.zeros((R, C), np.int32), VIEWS, LIGHTS)
    guided = stored(tmp_path / "guided", g, basis, "guided")
    plain = stored(tmp_path / "factorized", zero_params(), basis, "factorized")

    def truth(views, lights):  # (V', L', R, C, 3): the lobe and the diffuse term, cos θ_i included
        diffuse = FitResult(LafortuneParams(rho_d, np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)), np.zeros((R, C, 0))),
                            None, None, ATTRS)
        return lobes(guided, views, lights) + lobes(diffuse, views, lights)

    # the table is the truth at the table
    np.testing.assert_allclose(evaluate_at_table(guided), truth(guided.basis.view_dirs, guided.basis.light_dirs),
                               rtol=2e-5, atol=1e-7)  # (H and the directions stored as float32, n = 50)
    lights = spherical_to_vector(np.deg2rad([22.0, 37.0, 52.0]), np.deg2rad([10.0, 200.0, 100.0]))
    views = lights * np.array([-1.0, -1.0, 1.0])  # the mirror directions: the lobe's peak
    peak = truth(views, lights)
    diag = (np.arange(3), np.arange(3))
    want, got_g, got_p = peak[diag], evaluate(guided, views, lights)[diag], evaluate(plain, views, lights)[diag]
    top = want.max()
    assert np.all(np.abs(got_g - want) < 0.05 * want)  # the peak, up to the diffuse term's interpolation
    assert np.abs(got_p - want).max() > 0.3 * top  # the table's interpolation misses it
    assert np.median(np.abs(got_p - want) / np.maximum(np.abs(got_g - want), 1e-12)) > 10


def test_a_guided_fit_evaluates_to_the_errors_the_fitting_reported(tmp_path):
    """fit_representation's guided candidate with held-out directions: the
    fit it writes, evaluated here at every cube direction, has the error
    the engine reported at the fitted pairs (the table) and at the
    held-out ones (the guided interpolation of the fitted table)."""
    from btfkit.fitting.represent import fit_representation

    rows = cols = 6
    rng = np.random.default_rng(4)
    # two lobes, the second retro-reflective: one lobe cannot fit it, the guided factorization can
    c = np.broadcast_to(np.array([[-1.0, -1.0, 1.0], [0.8, 0.8, 0.8]]), (rows, cols, 2, 3)).copy()
    p = LafortuneParams(rng.uniform(0.05, 0.2, (rows, cols, 3)), rng.uniform(0.5, 2.0, (rows, cols, 3)), c,
                        np.stack([rng.uniform(20, 60, (rows, cols)), np.full((rows, cols), 3.0)], -1))
    dirs = bonn81().vectors[::3]
    cube = render_cube(tmp_path / "c.zarr", p, dirs, dirs, tile=3)
    res = fit_representation(cube, tmp_path / "fit", representation="guided", ranks=(4, 2), holdout=0.2,
                             workers=1, report=False, budget=1e4, cap=1e4)
    assert res.model == "guided"
    chosen = next(c for c in res.attrs["summary"]["candidates"] if c["chosen"])
    fit = read_fit(tmp_path / "fit")
    assert fit.model == "guided" and len(fit.basis.view_dirs) < len(dirs)  # the table: the fitted directions
    views, lights = directions_named(fit, str(cube.path))  # every direction of the cube, as the engine sees them
    value = evaluate(fit, views, lights)
    y = np.asarray(cube.data[...], np.float64)
    hold = np.zeros((len(views), len(lights)), bool)
    hold[res.attrs["summary"]["holdout_views"], :] = True
    hold[:, res.attrs["summary"]["holdout_lights"]] = True

    def rel(sel):
        return np.sqrt(np.sum((value[sel] - y[sel]) ** 2) / np.sum(y[sel] ** 2))

    assert chosen["rel_hold"] > 5 * chosen["rel_fit"] > 0  # the two differ: each is really checked
    np.testing.assert_allclose(rel(~hold), chosen["rel_fit"], rtol=1e-4)
    np.testing.assert_allclose(rel(hold), chosen["rel_hold"], rtol=1e-4)
