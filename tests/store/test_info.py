"""``btfkit info`` and its library: what a session, cube, fit or calibration
file holds, and thumbnail sheets that show highlights unclipped."""

import json

import numpy as np
import pytest

from btfkit.cli.main import main
from btfkit.errors import FormatError
from btfkit.geometry import PinholeCamera, SampleGrid
from btfkit.reflectance import LafortuneParams
from btfkit.store.calibration import Calibration, CameraCalibration, LightCalibration, write_calibration
from btfkit.store.cube import MASK_SATURATED, MASK_SHADOWED, MASK_UNSEEN, mask_statistics, write_cube
from btfkit.store.dataset import create_dataset
from btfkit.store.fit import FitResult, write_fit
from btfkit.store.info import describe, detect, format_info, tone_map, write_sheet

V, L, R, C = 3, 5, 12, 9  # tiles of 4: 3 × 3 tiles, the last column of tiles 1 wide
BIN = 10 ** (1 / 40)  # the value histogram's bin ratio


def _cube(path):
    rng = np.random.default_rng(7)
    data = np.exp(rng.normal(-2.0, 1.0, (V, L, R, C, 3))).astype(np.float32)
    data[:, 2, :, :, :] *= 1000.0  # light 2 is a highlight 1000× brighter
    mask = np.zeros((V, L, R, C), np.uint8)
    mask[0, 0] = MASK_UNSEEN  # a whole (view, light) unseen
    mask[1, :, 0:3, 0:5] |= MASK_SATURATED  # 5 lights × 15 texels saturated
    mask[:, 4, 6:, :] |= MASK_SHADOWED  # 3 views × 6 × 9 shadowed …
    mask[1, 4, 0:3, 0:5] |= MASK_SHADOWED  # … 15 of them also saturated (already): both reasons
    data[mask != 0] = 1e9  # what is masked must not reach the ranges
    z = np.array([0.0, 0.0, 1.0], np.float32)
    cube = write_cube(path, data, mask, np.broadcast_to(z, (V, R, C, 3)).copy(), np.broadcast_to(z, (L, R, C, 3)).copy(),
                      {"working_space": "sRGB", "cos_included": True, "pitch_m": 2e-4,
                       "view_ids": ["top", "east", "west"]}, tile=4)
    return cube, data, mask


def test_mask_statistics_counts_each_reason_tile_by_tile(tmp_path):
    cube, _, mask = _cube(tmp_path / "c.zarr")
    calls = []
    s = mask_statistics(cube, progress=lambda d, n: calls.append((d, n)))
    n = V * L * R * C
    assert calls == [(i, 9) for i in range(1, 10)]
    assert s["samples"] == n
    unseen = R * C
    saturated = 5 * 15
    shadowed = V * 6 * C + 15  # view 1 light 4 rows 0-2 cols 0-4 added to the rows 6-11 band
    assert s["reasons"]["unseen"]["count"] == unseen
    assert s["reasons"]["saturated"]["count"] == saturated
    assert s["reasons"]["shadowed"]["count"] == shadowed
    assert s["reasons"]["invalid"]["count"] == s["reasons"]["dark"]["count"] == 0
    # union: no overlap between unseen (view 0 light 0) and the others except none; saturated ∩ shadowed = 15
    assert s["valid"] == n - (unseen + saturated + shadowed - 15) == int(np.count_nonzero(mask == 0))
    assert s["reasons"]["shadowed"]["fraction"] == pytest.approx(shadowed / n, rel=1e-12)


def test_cube_info_ranges_exclude_masked_samples(tmp_path):
    cube, data, mask = _cube(tmp_path / "c.zarr")
    d = describe(tmp_path / "c.zarr")
    assert d["kind"] == "cube" and d["shape"] == {"views": V, "lights": L, "rows": R, "cols": C, "channels": 3}
    assert d["chunk_records"] == {"data": True, "mask": True}
    valid = mask == 0
    for ch, name in enumerate("RGB"):
        v = data[..., ch][valid].astype(np.float64)
        c = d["values"]["channels"][name]
        assert c["valid_samples"] == v.size
        assert c["min"] == pytest.approx(v.min(), rel=1e-7) and c["max"] == pytest.approx(v.max(), rel=1e-7)
        assert c["mean"] == pytest.approx(v.mean(), rel=1e-9)
        for q in (1, 50, 99):  # within one histogram bin of the order statistic
            exact = np.sort(v)[int(np.ceil(q / 100 * v.size)) - 1]
            assert exact / BIN <= c[f"p{q}"] <= exact * BIN
    views = d["values"]["views"]
    assert [r["id"] for r in views] == ["top", "east", "west"]
    for i in range(V):
        assert views[i]["valid_fraction"] == pytest.approx(valid[i].mean(), rel=1e-12)
    assert d["values"]["lights"][2]["max"] == pytest.approx(float(data[:, 2][valid[:, 2]].max()), rel=1e-7)
    assert d["values"]["empty_pairs"] == 1  # view 0 light 0
    text = format_info(d)
    assert "saturated" in text and "3 views × 5 lights × 12×9 texels" in text


def test_info_cli_for_each_kind_and_clean_refusals(tmp_path, capsys):
    _cube(tmp_path / "c.zarr")
    rng = np.random.default_rng(1)
    rc, cc = 6, 4
    p = LafortuneParams(rng.random((rc, cc, 3)), rng.random((rc, cc, 3)), -rng.random((rc, cc, 2, 3)),
                        1 + 99 * rng.random((rc, cc, 2)))
    write_fit(tmp_path / "fit", FitResult(p, rng.random((rc, cc)), rng.random((rc, cc)),
                                          {"pitch_m": 1e-3, "cos_included": True, "mode": "fast"},
                                          {"n_lobes": np.full((rc, cc), 2, np.int8)}))
    ds = create_dataset(tmp_path / "s", session_id="s1", sample_id="wool", rig={"name": "dome"})
    for cam in ("c0", "c1"):
        for light in ("L0", "L1", "L2"):
            n = 3 if (cam, light) == ("c1", "L2") else 1
            for b in range(n):
                ds.add_frame(b"x" * (10 + b), camera=cam, serial="S" + cam, light=light, exposure_s=0.1 / 4 ** b,
                             iso=100, bracket=b)
            ds.mark_pair_done(cam, light, n)
    ds.commit()
    man = tmp_path / "s" / "manifest.json"
    m = json.loads(man.read_text())
    m["saturated_pairs"] = [{"camera": "c1", "light": "L2", "fraction": 0.004, "shortest_s": 0.1 / 16, "stop": "shortest"}]
    man.write_text(json.dumps(m))
    cam = PinholeCamera(np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]]), np.zeros(5), np.eye(3),
                        np.array([0.0, 0.0, 0.5]), 640, 480)
    cal = Calibration([CameraCalibration("c0", "S0", cam, np.ones(3), stats={"rms_px": 0.31, "centre_sigma_mm": 0.2},
                                         covariance_params=["fx", "fy"], covariance=np.diag([4.0, 9.0]))],
                      [LightCalibration("L0", np.array([0.0, 0.3, 0.4]), np.ones(3), covariance=np.diag([1e-6, 4e-6, 1e-6]))],
                      SampleGrid(8, 8, 1e-3), source="test")
    write_calibration(tmp_path / "cal.json", cal)

    out = {}
    for name, path in (("cube", "c.zarr"), ("fit", "fit"), ("session", "s"), ("calibration", "cal.json")):
        assert main(["--quiet", "info", str(tmp_path / path), "--json"]) == 0
        out[name] = json.loads(capsys.readouterr().out)
        assert out[name]["kind"] == name
        assert main(["--quiet", "info", str(tmp_path / path)]) == 0
        assert capsys.readouterr().out.startswith(f"{name} {tmp_path / path}")
    f = out["fit"]
    assert (f["n_lobes"], f["residual_rank"], f["mode"]) == (2, 0, "fast")
    assert f["floats_per_texel"] == 3 + 3 + 2 * 4
    assert f["parameters"]["lobe1"]["n"]["max"] == pytest.approx(float(p.lobe_n[..., 1].max()), rel=2**-23)
    assert f["maps"]["n_lobes"] == {"2": rc * cc}
    s = out["session"]
    assert s["frames"] == 8 and s["pairs"] == {"planned": s["pairs"]["planned"], "done": 6, "missing": s["pairs"]["missing"]}
    c1 = next(r for r in s["cameras"] if r["id"] == "c1")
    assert c1["frames"] == 5 and c1["brackets"] == [1, 3] and c1["saturated_pairs"] == 1
    assert c1["exposure_s"] == [pytest.approx(0.1 / 16), pytest.approx(0.1)]
    assert next(r for r in s["lights"] if r["id"] == "L2")["brackets"] == [1, 3]
    assert s["saturated"][0]["fraction"] == 0.004
    k = out["calibration"]
    assert k["rms_px"]["max"] == 0.31 and k["cameras"][0]["sigma"] == {"fx": 2.0, "fy": 3.0}
    assert k["cameras"][0]["distance_m"] == pytest.approx(0.5) and k["cameras"][0]["theta_phi_deg"][0] == pytest.approx(180.0)
    assert k["lights"][0]["position_sigma_mm"] == pytest.approx([1.0, 2.0, 1.0])
    assert k["lights"][0]["theta_phi_deg"] == pytest.approx([np.degrees(np.arctan2(0.3, 0.4)), 90.0])

    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "other.json").write_text('{"format": "something"}')
    (tmp_path / "empty").mkdir()
    for bad in ("notes.txt", "other.json", "empty", "absent"):
        assert main(["--quiet", "info", str(tmp_path / bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"btfkit: error: {tmp_path / bad}: ") and "expected" in err[0], err


def test_tone_map_keeps_highlights_unclipped():
    ramp = np.linspace(100.0, 1000.0, 50)
    x = np.concatenate([np.full(500, 0.05), ramp])[:, None].repeat(3, 1)
    y, tone = tone_map(x)
    # the sheets use the previews' transform itself: auto exposure, filmic curve, logarithmic shoulder
    from btfkit.viewer.tonemap import D_WHITE, auto_exposure, display_encode

    np.testing.assert_array_equal(y, display_encode(x * auto_exposure(x), "filmic"))
    assert tone["white"] == pytest.approx(1000.0, rel=1e-12) and y.max() == pytest.approx(D_WHITE) and y.min() >= 0
    hi = y[500:, 0]
    # every step of the highlight ramp stays distinguishable in 8 bits: no plateau at white
    assert np.all(np.diff(np.round(hi * 255)) >= 0) and len(np.unique(np.round(hi * 255))) >= 10
    # the brightest at code 254, nothing at 255
    assert np.round(y * 255).max() == 254


def test_sheets_of_cube_and_fit(tmp_path):
    import matplotlib.image as mpimg

    _cube(tmp_path / "c.zarr")
    info = write_sheet(tmp_path / "c.zarr", tmp_path / "sheet.png", max_views=3, max_lights=5)
    assert info["views"] == [0, 1, 2] and info["lights"] == [0, 1, 2, 3, 4]
    img = mpimg.imread(tmp_path / "sheet.png")
    assert img.shape[0] > 300 and img.shape[1] > 600
    magenta = (np.abs(img[..., 0] - 0.55) < 0.02) & (img[..., 1] < 0.02) & (np.abs(img[..., 2] - 0.55) < 0.02)
    assert magenta.sum() >= 9 * 12  # the unseen (view 0, light 0) thumbnail
    rng = np.random.default_rng(2)
    p = LafortuneParams(rng.random((8, 8, 3)), rng.random((8, 8, 3)), -rng.random((8, 8, 1, 3)), 1 + 300 * rng.random((8, 8, 1)))
    write_fit(tmp_path / "fit", FitResult(p, rng.random((8, 8)), rng.random((8, 8)), {"pitch_m": 1e-3, "cos_included": True}))
    info = write_sheet(tmp_path / "fit", tmp_path / "fit.png")
    assert info["panels"][:3] == ["ρ_d (diffuse)", "ρ_s (specular)", "lobe 0: exponent n"]
    assert mpimg.imread(tmp_path / "fit.png").ndim == 3
    create_dataset(tmp_path / "s", session_id="x", sample_id="y", rig={})
    with pytest.raises(FormatError, match="a session; --sheet draws a cube or a fit"):
        write_sheet(tmp_path / "s", tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_detect_accepts_the_inner_zarr_of_a_fit(tmp_path):
    rng = np.random.default_rng(4)
    p = LafortuneParams(rng.random((2, 2, 3)), rng.random((2, 2, 3)), -rng.random((2, 2, 1, 3)), 1 + rng.random((2, 2, 1)))
    write_fit(tmp_path / "fit", FitResult(p, rng.random((2, 2)), rng.random((2, 2)), {"pitch_m": 1e-3, "cos_included": True}))
    assert detect(tmp_path / "fit" / "params.zarr") == ("fit", tmp_path / "fit")
    assert detect(tmp_path / "fit") == ("fit", tmp_path / "fit")


def test_floats_per_texel_of_a_basis_fit_without_a_summary(tmp_path):
    rng = np.random.default_rng(5)
    Rr, Cc, k, Vv, Ll = 4, 4, 2, 4, 3
    zero = LafortuneParams(np.zeros((Rr, Cc, 3)), np.zeros((Rr, Cc, 3)), np.zeros((Rr, Cc, 0, 3)), np.zeros((Rr, Cc, 0)))
    d = rng.normal(size=(7, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    write_fit(tmp_path / "fit", FitResult(zero, np.zeros((Rr, Cc)), np.zeros((Rr, Cc)),
                                          {"model": "factorized", "pitch_m": 1e-3, "cos_included": True},
                                          residual_h=rng.normal(size=(k, Vv, Ll)), residual_s=rng.normal(size=(Rr, Cc, 3, k)),
                                          view_dirs=d[:Vv], light_dirs=d[Vv:]))
    f = describe(tmp_path / "fit")
    # 3 channels × 2 coefficients per texel, no lobes, the table H (2 × 4 × 3) spread over 16 texels
    assert f["floats_per_texel"] == pytest.approx(3 * k + k * Vv * Ll / (Rr * Cc))
    assert f["basis"]["rank"] == k and f["residual_rank"] == k
