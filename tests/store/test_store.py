import json
import os

import numpy as np
import pytest

from btfkit.errors import DataError, FormatError
from btfkit.reflectance import LafortuneParams
from btfkit.store.atomic import atomic_path, atomic_write_bytes
from btfkit.store.cube import open_cube, write_cube
from btfkit.store.dataset import create_dataset, open_dataset
from btfkit.store.exr import read_exr_parts, write_exr_parts
from btfkit.store.fit import FitResult, read_fit, write_fit


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write_bytes(p, b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"half-writ")
            raise RuntimeError("crash")
    assert p.read_bytes() == b"old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.bin"]


def test_dataset_round_trip_and_verify(tmp_path):
    ds = create_dataset(tmp_path / "s", session_id="s1", sample_id="wool", rig={"name": "r"})
    f = ds.add_frame(b"x" * 100, camera="c0", serial="S0", light="L0", exposure_s=0.1, iso=100, bracket=0)
    ds.add_frame(b"y" * 50, camera="c0", serial="S0", light="L0", exposure_s=0.01, iso=100, bracket=1)
    ds.commit()
    ds2 = open_dataset(tmp_path / "s")
    assert [fr.bracket for fr in ds2.frames_for("c0", "L0")] == [0, 1]
    assert ds2.verify() == []
    # corrupt one, delete the other
    (tmp_path / "s" / f.file).write_bytes(b"z" * 100)
    os.unlink(tmp_path / "s" / ds2.frames[1].file)
    problems = ds2.verify()
    assert any("corrupt" in p for p in problems) and any("missing" in p for p in problems)
    lines = (tmp_path / "s" / "journal.jsonl").read_text().splitlines()
    assert [json.loads(l)["event"] for l in lines] == ["created", "frame", "frame"]
    with pytest.raises(DataError, match="already exists"):
        create_dataset(tmp_path / "s", session_id="s1", sample_id="wool", rig={})


def test_dataset_bad_manifest(tmp_path):
    (tmp_path / "manifest.json").write_text('{"format": "btfkit-dataset", "version": 1,\n "frames": [}')
    with pytest.raises(DataError, match=r"manifest.json: invalid JSON at line 2"):
        open_dataset(tmp_path)
    with pytest.raises(DataError, match="no such dataset"):
        open_dataset(tmp_path / "nope")


def test_cube_round_trip_chunks_hold_all_directions(tmp_path):
    rng = np.random.default_rng(0)
    V, L, R, C = 3, 5, 20, 12
    data = rng.random((V, L, R, C, 3), dtype=np.float32)
    mask = (rng.random((V, L, R, C)) < 0.1).astype(np.uint8)
    vd = rng.random((V, R, C, 3), dtype=np.float32)
    ld = rng.random((L, R, C, 3), dtype=np.float32)
    cube = write_cube(tmp_path / "c.zarr", data, mask, vd, ld, {"working_space": "sRGB", "cos_included": True}, tile=8)
    assert cube.data.chunks == (V, L, 8, 8, 3)
    c2 = open_cube(tmp_path / "c.zarr")
    assert c2.cos_included and c2.attrs["working_space"] == "sRGB"
    covered = np.zeros((R, C), int)
    for r0, r1, c0, c1 in c2.tiles():
        v, m, wi, wr = c2.read_tile(r0, r1, c0, c1)
        np.testing.assert_array_equal(v, data[:, :, r0:r1, c0:c1])
        np.testing.assert_array_equal(m, mask[:, :, r0:r1, c0:c1])
        np.testing.assert_array_equal(wi, ld[:, r0:r1, c0:c1])
        covered[r0:r1, c0:c1] += 1
    assert np.all(covered == 1)


def test_cube_refuses_foreign_group(tmp_path):
    import zarr

    g = zarr.open_group(store=str(tmp_path / "x.zarr"), mode="w")
    g.attrs["format"] = "something-else"
    with pytest.raises(FormatError, match="expected 'btfkit-cube'"):
        open_cube(tmp_path / "x.zarr")
    with pytest.raises(FormatError, match="no such cube"):
        open_cube(tmp_path / "absent.zarr")


def test_exr_multipart_round_trip_and_noncontiguous(tmp_path):
    rng = np.random.default_rng(2)
    a = rng.random((9, 7, 3)).astype(np.float32)
    parts = {"diffuse": {"R": a[..., 0], "G": a[..., 1], "B": a[..., 2]}, "lobe0": {"n": (a[..., 0] * 1e4)}}
    write_exr_parts(tmp_path / "p.exr", parts)
    back = read_exr_parts(tmp_path / "p.exr")
    assert set(back) == {"diffuse", "lobe0"}
    for ch in "RGB":
        np.testing.assert_array_equal(back["diffuse"][ch], parts["diffuse"][ch])
    np.testing.assert_array_equal(back["lobe0"]["n"], parts["lobe0"]["n"])
    (tmp_path / "bad.exr").write_bytes(b"v/1\x01garbage")
    with pytest.raises(FormatError, match="bad.exr"):
        read_exr_parts(tmp_path / "bad.exr")


def test_fit_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    R, C, K = 5, 4, 1
    p = LafortuneParams(rng.random((R, C, 3)), rng.random((R, C, 3)), -rng.random((R, C, K, 3)), 1 + 100 * rng.random((R, C, K)))
    write_fit(tmp_path / "fit", FitResult(p, rng.random((R, C)), rng.random((R, C)), {"pitch_m": 1e-3, "cos_included": True}))
    f = read_fit(tmp_path / "fit")
    # float32 storage: relative rounding ≤ 2^-24
    np.testing.assert_allclose(f.params.lobe_n, p.lobe_n, rtol=2**-23)
    np.testing.assert_allclose(f.params.rho_d, p.rho_d, rtol=2**-23)
    assert f.pitch_m == 1e-3 and f.cos_included
    exr = read_exr_parts(tmp_path / "fit" / "params.exr")
    assert {"diffuse", "specular", "lobe0", "error"} <= set(exr)
