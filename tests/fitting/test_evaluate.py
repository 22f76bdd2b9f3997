"""fitting.evaluate and ``btfkit reconstruct``: the BTF a fit represents,
at its table directions (the tables as they are), between them (as the
viewer interpolates), and written back as a cube."""

import json
import subprocess
import sys

import numpy as np
import pytest
import zarr

from btfkit.cli.main import main
from btfkit.errors import DataError
from btfkit.fitting import FitOptions, fit_cube
from btfkit.fitting.evaluate import Evaluator, evaluate, evaluate_at_table, reconstruct, table_directions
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


@pytest.fixture(autouse=True)
def zero_size_arrays(monkeypatch):
    """store.fit.write_fit passes chunks=None for the empty lobe_c, lobe_n of
    a fit without lobes, which zarr 3.1 rejects; give them a chunk shape
    until write_fit does (a no-op then).  As in tests/store/test_export_fit.py."""
    create = zarr.Group.create_array

    def create_array(self, name, *, shape, chunks=None, **kw):
        if chunks is None and 0 in tuple(shape):
            chunks = tuple(max(1, int(n)) for n in shape)
        return create(self, name, shape=shape, chunks=chunks, **kw) if chunks is not None else \
            create(self, name, shape=shape, **kw)

    monkeypatch.setattr(zarr.Group, "create_array", create_array)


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
