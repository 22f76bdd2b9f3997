"""A factorized fit exported as a UBO2014 DFMF file imports back to the fit's
values (same texel, same directions, same cos θ_i convention); fits DFMF
cannot hold are refused with one line and nothing written."""

import json
import math

import numpy as np
import pytest

from btfkit.errors import DataError, FormatError
from btfkit.geometry import bonn81, spherical_to_vector
from btfkit.processing.formats.ubo2014 import import_ubo2014, read_ubo2014_layout
from btfkit.processing.formats.ubo2014_write import export_fit_ubo2014
from btfkit.reflectance import LafortuneParams
from btfkit.reflectance.basis import LUMA_CHROMA, BasisTerm, table_values
from btfkit.store.export_fit import dfmf_factors
from btfkit.store.fit import FitResult, read_fit, write_fit

HALF_U = 2.0**-11  # half: relative rounding of a normal number
HALF_ABS = 2.0**-25  # half: half the subnormal step
F32_U = 2.0**-24
R, C = 6, 5  # non-square: a transpose would not fit


def make_fit(*, model="factorized", clusters=1, ranks=(3, 2), scale=1.0, lobes=0, seed=4, cos_included=True):
    rng = np.random.default_rng(seed)
    d = bonn81().vectors[::7]  # 12 directions
    V, L = len(d), len(d) - 1
    views, lights = d, d[1:]
    h = tuple(rng.normal(size=(clusters, k, V, L)) for k in ranks)
    s = tuple(scale * rng.normal(size=(R, C, n, k)) for n, k in zip((1, 2), ranks))
    cluster = rng.integers(0, clusters, size=(R, C)).astype(np.int32)
    basis = BasisTerm(LUMA_CHROMA, ((0,), (1, 2)), h, s, cluster, views, lights)
    p = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), -np.ones((R, C, lobes, 3)),
                        np.full((R, C, lobes), 10.0))
    attrs = {"model": model, "pitch_m": 2.5e-4, "cos_included": cos_included, "working_space": "sRGB"}
    return FitResult(p, np.zeros((R, C)), np.zeros((R, C)), attrs, basis=basis)


@pytest.fixture
def fit_dir(tmp_path):
    write_fit(tmp_path / "fit", make_fit())
    return tmp_path / "fit"


def cube_layout_values(basis):
    """table_values (V, L, r, c, 3) is already data[view, light, row, col, channel]."""
    return table_values(basis)


def product_bound(fit, rel, absolute):
    """|Σ_k û·ŝ − Σ_k u·s| ≤ Σ_k (|u|+e_u)(|s|+e_s) − |u||s| with e_x = rel·|x| + absolute,
    per (view, light, row, col, channel), plus float32 storage of the cube value."""
    s_rgb, h = fit.basis.rgb_form()
    au, as_ = np.abs(h[0]), np.abs(s_rgb)
    eu, es = rel * au + absolute, rel * as_ + absolute
    full = np.einsum("rxck,kvl->vlrxc", as_ + es, au + eu)
    exact = np.einsum("rxck,kvl->vlrxc", as_, au)
    return full - exact


@pytest.mark.parametrize("scalar", ["half", "float"])
def test_round_trip_gives_the_fit_values(fit_dir, tmp_path, scalar):
    fit = read_fit(fit_dir)
    out = export_fit_ubo2014(fit_dir, tmp_path / "m.btf", scalar=scalar)
    cube = import_ubo2014(out, tmp_path / "c.zarr")
    want = cube_layout_values(fit.basis)
    got = np.asarray(cube.data[...], dtype=np.float64)
    assert got.shape == want.shape == (12, 11, R, C, 3)
    assert not np.asarray(cube.mask[...]).any()
    if scalar == "half":
        bound = product_bound(fit, HALF_U, HALF_ABS) + F32_U * np.abs(want)
    else:  # the fit's own float32 bases and float64 RGB mixing, rounded to float32 once per factor
        bound = product_bound(fit, F32_U, 0.0) + F32_U * np.abs(want)
    err = np.abs(got - want)
    assert np.all(err <= bound), float((err / bound).max())
    if scalar == "half":  # the bound is not vacuous: half really loses bits here
        assert err.max() > 10 * F32_U * np.abs(want).max()
    # directions: the cube's are the fit's (float32 angles)
    np.testing.assert_allclose(cube.view_dirs[:, 0, 0], fit.basis.view_dirs, atol=1e-6)
    np.testing.assert_allclose(cube.light_dirs[:, 2, 3], fit.basis.light_dirs, atol=1e-6)
    assert cube.cos_included is True
    assert cube.attrs["pitch_m"] == pytest.approx(2.5e-4, rel=1e-6)


def test_round_trip_without_cosine(tmp_path):
    """cos_included false → flag 0 → cube without cosine; texel (r, c) stays (r, c)."""
    fit = make_fit(cos_included=False, seed=9)
    out = export_fit_ubo2014(fit, tmp_path / "m.btf", scalar="float")
    cube = import_ubo2014(out, tmp_path / "c.zarr")
    assert cube.cos_included is False
    want = table_values(fit.basis)
    got = np.asarray(cube.data[...], dtype=np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # one texel, one direction pair by hand
    s_rgb, h = fit.basis.rgb_form()
    v, l, r, c = 4, 7, 5, 1
    np.testing.assert_allclose(got[v, l, r, c], s_rgb[r, c] @ h[0, :, v, l], rtol=1e-5)


def test_header_fields(fit_dir, tmp_path):
    fit = read_fit(fit_dir)
    out = export_fit_ubo2014(fit_dir, tmp_path / "m.btf")
    lay = read_ubo2014_layout(out)
    hdr = lay.header
    assert lay.signature == "!DFMF08FCR" and lay.colour_model == 0
    assert (lay.width, lay.height) == (C, R)
    assert hdr.cosine_flag is True and hdr.channel_names == ["R", "G", "B"]
    assert hdr.pixels_per_mm == pytest.approx(4.0, rel=1e-7)
    assert "factorized" in hdr.xml
    K = fit.basis.rank
    for ch in lay.channels:
        assert ch.scalar == np.dtype("<f2") and 1 <= ch.components <= K
    # size: every byte accounted for (the reader checks the end of file too)
    nV, nL = len(lay.views), len(lay.lights)
    data_bytes = sum((ch.components * (1 + nV * nL + R * C)) * 2 + 13 for ch in lay.channels)
    assert lay.file_size == lay.offsets["channel 0 scalar size"] + data_bytes
    # angles within float32
    vt, vp = lay.views[:, 0], lay.views[:, 1]
    np.testing.assert_allclose(spherical_to_vector(vt, vp), fit.basis.view_dirs, atol=1e-6)
    lt, lp = lay.lights[:, 0], lay.lights[:, 1]
    np.testing.assert_allclose(spherical_to_vector(lt, lp), fit.basis.light_dirs, atol=1e-6)
    assert np.all((lay.views[:, 1] >= 0) & (lay.views[:, 1] < 2 * math.pi))
    float_out = export_fit_ubo2014(fit_dir, tmp_path / "f.btf", scalar="float")
    assert all(ch.scalar == np.dtype("<f4") for ch in read_ubo2014_layout(float_out).channels)
    assert float_out.stat().st_size - lay.offsets["channel 0 scalar size"] == 2 * (data_bytes - 13 * 3) + 13 * 3


def test_zero_columns_are_left_out(tmp_path):
    """Per-channel groups: channel R uses only its own components."""
    rng = np.random.default_rng(2)
    d = bonn81().vectors[::7]
    h = tuple(rng.normal(size=(1, 2, 12, 12)) for _ in range(3))
    s = tuple(rng.normal(size=(R, C, 1, 2)) for _ in range(3))
    basis = BasisTerm(np.eye(3), ((0,), (1,), (2,)), h, s, np.zeros((R, C), np.int32), d, d)
    p = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), np.zeros((R, C, 0, 3)), np.zeros((R, C, 0)))
    fit = FitResult(p, np.zeros((R, C)), np.zeros((R, C)), {"model": "factorized", "pitch_m": 1e-4,
                                                            "cos_included": False}, basis=basis)
    f = dfmf_factors(fit)
    assert [u.shape[1] for u in f.U] == [2, 2, 2]
    out = export_fit_ubo2014(fit, tmp_path / "m.btf", scalar="float")
    cube = import_ubo2014(out, tmp_path / "c.zarr")
    want = table_values(basis)
    np.testing.assert_allclose(np.asarray(cube.data[...]), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


# ------------------------------------------------------------------ refusals


def refused(fit, out, match, **kw):
    with pytest.raises(DataError, match=match) as e:
        export_fit_ubo2014(fit, out, **kw)
    assert "\n" not in str(e.value)
    return e


def test_refusals_leave_the_existing_file(tmp_path):
    out = tmp_path / "m.btf"
    out.write_bytes(b"keep me")
    refused(make_fit(model="hybrid", lobes=1), out, "only factorized fits")
    refused(make_fit(model="lafortune", lobes=2), out, "2 Lafortune lobe")
    refused(make_fit(model="local", clusters=3), out, "3 texel clusters")
    refused(make_fit(scale=1e5), out, r"coefficient SxV \(channel .\) at texel row \d, col \d, component \d.*--scalar float")
    big_h = make_fit()
    big_h.basis.h[1][0, 1, 3, 4] = 7e4
    refused(big_h, out, r"basis U at row view·nL\+light 37, component 4 is 70000.*--scalar float")
    diffuse = make_fit()
    diffuse.params.rho_d[2, 3, 1] = 0.5
    refused(diffuse, out, "rho_d is non-zero .texel row 2, col 3")
    with pytest.raises(FormatError, match="no such fit folder"):
        export_fit_ubo2014(tmp_path / "missing", out)
    assert out.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.btf"]  # no temporary left behind
    # float holds what half cannot
    export_fit_ubo2014(make_fit(scale=1e5), out, scalar="float")
    assert read_ubo2014_layout(out).channels[0].scalar == np.dtype("<f4")


# ------------------------------------------------------------------ command line


def one_line_error(code, err, *needles):
    assert code != 0 and "Traceback" not in err
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("btfkit: error: "), err
    for n in needles:
        assert n in lines[0], lines[0]


def test_cli_exports_a_fit(fit_dir, tmp_path, cli):
    out = tmp_path / "m.btf"
    code, text, err = cli("export", "ubo2014", str(fit_dir), "--out", str(out))
    assert code == 0, err
    assert "UBO2014 DFMF" in text and "half" in text
    assert read_ubo2014_layout(out).channels[0].scalar == np.dtype("<f2")
    out = tmp_path / "m32.btf"
    code, text, err = cli("export", "ubo2014", str(fit_dir), "--scalar", "float", "--out", str(out), "--json")
    assert code == 0, err
    assert json.loads(text) == {"out": str(out), "format": "ubo2014", "scalar": "float", "bytes": out.stat().st_size}
    assert read_ubo2014_layout(out).channels[0].scalar == np.dtype("<f4")
    # the cube path, with its own options
    cube = import_ubo2014(out, tmp_path / "c.zarr")
    code, text, err = cli("export", "exr", str(cube.path), "--out", str(tmp_path / "exr"), "--views", "0",
                          "--lights", "0-1", "--json")
    assert code == 0, err
    report = json.loads(text)
    assert len(list((tmp_path / "exr").iterdir())) == report["images"] == 2
    assert sorted(report["files"]) == sorted(str(p) for p in (tmp_path / "exr").iterdir())


def test_cli_earlier_spelling_still_exports(fit_dir, tmp_path, cli):
    out = tmp_path / "m.btf"
    code, text, err = cli("export", str(fit_dir), "--out", str(out))  # a fit: detected by params.zarr
    assert code == 0, err
    assert read_ubo2014_layout(out).channels[0].scalar == np.dtype("<f2")
    out = tmp_path / "m32.btf"
    code, text, err = cli("export", str(fit_dir), "--format", "ubo2014", "--scalar", "float", "--out", str(out))
    assert code == 0, err
    assert read_ubo2014_layout(out).channels[0].scalar == np.dtype("<f4")
    cube = import_ubo2014(out, tmp_path / "c.zarr")
    code, text, err = cli("export", str(cube.path), "--out", str(tmp_path / "exr"), "--views", "0", "--lights", "0-1")
    assert code == 0, err
    assert len(list((tmp_path / "exr").iterdir())) == 2


def test_cli_refusals(tmp_path, cli, capsys):
    out = tmp_path / "m.btf"
    out.write_bytes(b"keep me")
    write_fit(tmp_path / "hybrid", make_fit(model="hybrid", lobes=1))
    one_line_error(*cli("export", "ubo2014", str(tmp_path / "hybrid"), "--out", str(out))[::2], "hybrid",
                   "only factorized")
    write_fit(tmp_path / "big", make_fit(scale=1e5))
    one_line_error(*cli("export", "ubo2014", str(tmp_path / "big"), "--out", str(out))[::2], "big", "--scalar float")
    write_fit(tmp_path / "local", make_fit(model="local", clusters=2))
    one_line_error(*cli("export", "ubo2014", str(tmp_path / "local"), "--out", str(out))[::2], "local",
                   "2 texel clusters")
    one_line_error(*cli("export", "ubo2014", str(tmp_path / "nope"), "--out", str(out))[::2],
                   "nope", "no such fit folder")
    one_line_error(*cli("export", str(tmp_path / "nope"), "--format", "ubo2014", "--out", str(out))[::2],
                   "nope", "no such fit folder")  # the earlier spelling
    # a DFMF file holds every direction: --views is an option of export exr only (a usage error, exit 2)
    for argv in (["ubo2014", str(tmp_path / "big")], [str(tmp_path / "big")]):
        with pytest.raises(SystemExit) as e:
            cli("export", *argv, "--views", "0", "--out", str(out))
        assert e.value.code == 2
        assert "unrecognized arguments: --views 0" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me"
