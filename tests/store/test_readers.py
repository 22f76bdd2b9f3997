"""Cube and fit readers check what they read before it is used: format,
version, arrays (presence, dtype, shape), the attributes readers use, and
every chunk (a deleted chunk is an error, never the fill value; damaged
bytes are a one-line error naming the chunk)."""

import json
import pickle
import shutil

import numpy as np
import pytest

from btfkit.cli.main import main
from btfkit.errors import FormatError
from btfkit.reflectance import LafortuneParams
from btfkit.store.chunks import RECORD_ATTR
from btfkit.store.cube import open_cube, write_cube
from btfkit.store.fit import FitResult, read_fit, write_fit

ATTRS = {"working_space": "sRGB", "cos_included": True, "pitch_m": 1e-3}


def _cube(path, V=3, L=4, R=8, C=8, tile=4, seed=0):
    rng = np.random.default_rng(seed)
    data = (0.1 + rng.random((V, L, R, C, 3))).astype(np.float32)  # no chunk is all fill value
    mask = np.zeros((V, L, R, C), np.uint8)
    mask[0, 0, :4, :4] = 1  # one mask chunk that is not all fill value; the others are absent on disk
    z = np.array([0, 0, 1], np.float32)
    vd = np.broadcast_to(z, (V, R, C, 3)).copy()
    ld = np.broadcast_to(z, (L, R, C, 3)).copy()
    return write_cube(path, data, mask, vd, ld, dict(ATTRS), tile=tile), data


def _fit(path, R=6, C=5, K=1, seed=3):
    rng = np.random.default_rng(seed)
    p = LafortuneParams(rng.random((R, C, 3)), rng.random((R, C, 3)), -rng.random((R, C, K, 3)), 1 + rng.random((R, C, K)))
    write_fit(path, FitResult(p, rng.random((R, C)), rng.random((R, C)), dict(ATTRS)))
    return p


def _edit_json(path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


def _one_line(capsys, *needles):
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("btfkit: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


def test_chunk_records_written_and_empty_chunks_stay_absent(tmp_path):
    cube, data = _cube(tmp_path / "c.zarr")
    rec = json.loads((tmp_path / "c.zarr" / "data" / "zarr.json").read_text())["attributes"][RECORD_ATTR]
    assert sorted(rec) == [f"c/0/0/{i}/{j}/0" for i in range(2) for j in range(2)]
    for key, (n, _crc) in rec.items():
        assert (tmp_path / "c.zarr" / "data" / key).stat().st_size == n
    mrec = json.loads((tmp_path / "c.zarr" / "mask" / "zarr.json").read_text())["attributes"][RECORD_ATTR]
    # only the chunk that holds a masked sample is stored; the all-valid ones are the fill value
    assert list(mrec) == ["c/0/0/0/0"]
    np.testing.assert_array_equal(np.asarray(cube.mask[...]).sum(), 16)
    np.testing.assert_array_equal(cube.read_tile(4, 8, 4, 8)[0], data[:, :, 4:8, 4:8])


def test_deleted_cube_chunk_stops_the_fit(tmp_path, capsys):
    _cube(tmp_path / "c.zarr")
    (tmp_path / "c.zarr" / "data" / "c" / "0" / "0" / "1" / "0" / "0").unlink()
    with pytest.raises(FormatError, match=r"data/c/0/0/1/0/0: chunk missing"):
        open_cube(tmp_path / "c.zarr")
    assert main(["--quiet", "fit", str(tmp_path / "c.zarr"), "--out", str(tmp_path / "fit"), "--workers", "1"]) != 0
    _one_line(capsys, "data/c/0/0/1/0/0", "chunk missing")
    assert not (tmp_path / "fit" / "params.zarr").exists()


def test_chunk_deleted_after_open_is_not_read_as_zeros(tmp_path):
    cube, _ = _cube(tmp_path / "c.zarr")
    sent = pickle.loads(pickle.dumps(cube))  # as a worker process receives it
    (tmp_path / "c.zarr" / "data" / "c" / "0" / "0" / "0" / "1" / "0").unlink()
    np.asarray(cube.read_tile(0, 4, 0, 4)[0])  # another tile reads as before
    for c in (cube, sent):
        with pytest.raises(FormatError, match=r"data/c/0/0/0/1/0: chunk missing"):
            c.read_tile(0, 4, 4, 8)
    (tmp_path / "c.zarr" / "mask" / "c" / "0" / "0" / "0" / "0").unlink()
    with pytest.raises(FormatError, match=r"mask/c/0/0/0/0: chunk missing"):
        cube.read_tile(0, 4, 0, 4)


def test_corrupt_cube_chunk_is_one_line_error_naming_it(tmp_path):
    cube, _ = _cube(tmp_path / "c.zarr")
    chunk = tmp_path / "c.zarr" / "data" / "c" / "0" / "0" / "1" / "1" / "0"
    b = bytearray(chunk.read_bytes())
    b[len(b) // 2] ^= 0xFF
    chunk.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=r"data/c/0/0/1/1/0: chunk corrupt") as e:
        cube.read_tile(4, 8, 4, 8)
    assert "\n" not in str(e.value)
    # without a record (a cube written before records), the decoder's own error, named
    _edit_json(tmp_path / "c.zarr" / "data" / "zarr.json", lambda m: m["attributes"].pop(RECORD_ATTR))
    chunk.write_bytes(b"\x28\xb5\x2f\xfd" + bytes(40))  # a Zstd magic number, then garbage
    with pytest.raises(FormatError, match=r"data/c/0/0/1/1/0: unreadable") as e:
        open_cube(tmp_path / "c.zarr").read_tile(4, 8, 4, 8)
    assert "\n" not in str(e.value)


def test_cube_version_attributes_dtypes_shapes_checked(tmp_path):
    _cube(tmp_path / "c.zarr")
    base = tmp_path / "c.zarr"
    cases = [
        ("zarr.json", lambda m: m["attributes"].update(version=99), "version 99 is not supported"),
        ("zarr.json", lambda m: m["attributes"].pop("cos_included"), "attrs.cos_included is missing"),
        ("zarr.json", lambda m: m["attributes"].update(cos_included="yes"), "attrs.cos_included is 'yes'"),
        ("zarr.json", lambda m: m["attributes"].update(pitch_m=-1), "attrs.pitch_m is -1"),
        ("mask/zarr.json", lambda m: m.update(data_type="float32", fill_value=0.0), "mask: dtype float32"),
        ("view_dirs/zarr.json", lambda m: m.update(shape=[3, 8, 7, 3]), "view_dirs: shape (3, 8, 7, 3)"),
    ]
    for i, (name, edit, message) in enumerate(cases):
        c = tmp_path / f"case{i}.zarr"
        shutil.copytree(base, c)
        _edit_json(c / name, edit)
        with pytest.raises(FormatError, match=message.replace("(", r"\(").replace(")", r"\)")):
            open_cube(c)
    shutil.rmtree(base / "light_dirs")
    with pytest.raises(FormatError, match="missing array 'light_dirs'"):
        open_cube(base)


def test_deleted_fit_chunk_or_version_99_does_not_render(tmp_path, capsys):
    _fit(tmp_path / "fit")
    assert read_fit(tmp_path / "fit").params.rho_d.shape == (6, 5, 3)
    bad = tmp_path / "deleted"
    shutil.copytree(tmp_path / "fit", bad)
    (bad / "params.zarr" / "rho_s" / "c" / "0" / "0" / "0").unlink()
    with pytest.raises(FormatError, match=r"rho_s/c/0/0/0: chunk missing"):
        read_fit(bad)
    assert main(["--quiet", "render", str(bad), "-o", str(tmp_path / "a.png"), "--size", "8x8"]) != 0
    _one_line(capsys, "rho_s/c/0/0/0", "chunk missing")
    assert not (tmp_path / "a.png").exists()
    v99 = tmp_path / "v99"
    shutil.copytree(tmp_path / "fit", v99)
    _edit_json(v99 / "params.zarr" / "zarr.json", lambda m: m["attributes"].update(version=99))
    assert main(["--quiet", "render", str(v99), "-o", str(tmp_path / "b.png"), "--size", "8x8"]) != 0
    _one_line(capsys, "fit version 99 is not supported")
    assert not (tmp_path / "b.png").exists()


def test_fit_chunk_deleted_stops_evaluate(tmp_path):
    from btfkit.fitting.evaluate import evaluate_at_table  # noqa: F401  (the evaluation reads through read_fit)
    from btfkit.fitting.evaluate import load_fit

    _fit(tmp_path / "fit")
    (tmp_path / "fit" / "params.zarr" / "lobe_n" / "c" / "0" / "0" / "0").unlink()
    with pytest.raises(FormatError, match=r"lobe_n/c/0/0/0: chunk missing"):
        load_fit(tmp_path / "fit")


def test_fit_attributes_dtypes_shapes_and_corruption_checked(tmp_path):
    _fit(tmp_path / "fit")
    z = tmp_path / "fit" / "params.zarr"
    cases = [
        ("zarr.json", lambda m: m["attributes"].pop("pitch_m"), "attrs.pitch_m is 'missing'"),
        ("zarr.json", lambda m: m["attributes"].pop("cos_included"), "attrs.cos_included is 'missing'"),
        ("zarr.json", lambda m: m["attributes"].update(residual_rank="two"), "attrs.residual_rank is 'two'"),
        ("rmse/zarr.json", lambda m: m.update(data_type="float64"), "rmse: float64 (6, 5), expected float32"),
        ("rho_s/zarr.json", lambda m: m.update(shape=[6, 4, 3]), "rho_s: shape (6, 4, 3), expected (6, 5, 3)"),
    ]
    for i, (name, edit, message) in enumerate(cases):
        f = tmp_path / f"case{i}"
        shutil.copytree(tmp_path / "fit", f)
        _edit_json(f / "params.zarr" / name, edit)
        with pytest.raises(FormatError, match=message.replace("(", r"\(").replace(")", r"\)")):
            read_fit(f)
    chunk = z / "rho_d" / "c" / "0" / "0" / "0"
    b = bytearray(chunk.read_bytes())
    b[-3] ^= 0x55
    chunk.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=r"rho_d/c/0/0/0: chunk corrupt"):
        read_fit(tmp_path / "fit")


def test_corrupt_chunk_stops_fit_and_export_at_their_tile_reads(tmp_path, capsys):
    _cube(tmp_path / "c.zarr")
    chunk = tmp_path / "c.zarr" / "data" / "c" / "0" / "0" / "1" / "0" / "0"
    b = bytearray(chunk.read_bytes())
    b[7] ^= 0x01  # one bit: the file is there (the listing passes), its bytes are not what was written
    chunk.write_bytes(bytes(b))
    assert main(["--quiet", "fit", str(tmp_path / "c.zarr"), "--out", str(tmp_path / "fit"), "--workers", "1"]) != 0
    _one_line(capsys, "data/c/0/0/1/0/0", "chunk corrupt")
    assert not (tmp_path / "fit" / "params.zarr").exists()
    assert main(["--quiet", "export", "exr", str(tmp_path / "c.zarr"), "--out", str(tmp_path / "exr")]) != 0
    _one_line(capsys, "data/c/0/0/1/0/0", "chunk corrupt")
