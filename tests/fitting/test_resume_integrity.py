"""A fit folder has one writer and knows its inputs: resumed tiles come from
the same cube (its creation id, its chunks' bytes) and the same options, or
they are refitted with a line saying why; a second writer is refused."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from btfkit.fitting import FitOptions, fit_cube
from btfkit.fitting.driver import TILES_DIR, _load_tile, _tile_file
from btfkit.fitting.synthetic import render_cube
from btfkit.geometry import SampleGrid, bonn81
from btfkit.reflectance import LafortuneParams
from btfkit.rig.sim.material import default_material
from btfkit.store.atomic import LockedError, lock_path
from btfkit.errors import DataError, FormatError
from btfkit.store.cube import open_cube

OPTS = FitOptions(mode="fast", n_lobes=1, residual_rank=0)
DIRS = bonn81().vectors[::6]  # 14 views × 14 lights


def _params(scale=1.0):
    p, _ = default_material(SampleGrid(4, 4, 1e-4), seed=0)
    return LafortuneParams(p.rho_d * scale, p.rho_s, p.lobe_c, p.lobe_n)


def _cube(path, scale=1.0, seed=1):
    return render_cube(path, _params(scale), DIRS, DIRS, noise_rel=0.01, seed=seed, tile=2)


def _same(a, b):
    for x, y in [(a.params.rho_d, b.params.rho_d), (a.params.rho_s, b.params.rho_s),
                 (a.params.lobe_c, b.params.lobe_c), (a.params.lobe_n, b.params.lobe_n), (a.rmse, b.rmse)]:
        np.testing.assert_array_equal(x, y)


def _fit(cube, out, opts=OPTS, **kw):
    return fit_cube(cube, out, opts, workers=1, report=False, **kw)


def test_a_cube_rebuilt_at_the_same_path_is_refitted(tmp_path, capsys):
    path = tmp_path / "cube.zarr"
    first = _cube(path)
    _fit(first, tmp_path / "fit")
    # an interrupted fit: half of the tiles saved
    tiles = sorted((tmp_path / "fit" / TILES_DIR).glob("tile_*.npz"))
    for p in tiles[: len(tiles) // 2]:
        p.unlink()
    # the same path, the same shape, other values (ρ_d halved)
    rebuilt = _cube(path, scale=0.5)
    assert rebuilt.attrs["creation_id"] != first.attrs["creation_id"]
    capsys.readouterr()
    res = _fit(open_cube(path), tmp_path / "fit")
    assert res.attrs["summary"]["tiles_resumed"] == 0
    assert "rebuilt" in capsys.readouterr().err
    fresh = _fit(open_cube(path), tmp_path / "fresh")
    _same(res, fresh)


def test_a_chunk_rewritten_in_place_refits_that_tile(tmp_path, capsys):
    """Without a rebuild (same creation id): the tile's chunk hash tells."""
    a, b = _cube(tmp_path / "a.zarr"), _cube(tmp_path / "b.zarr", scale=0.5)
    _fit(a, tmp_path / "fit")
    key = a.data.metadata.encode_chunk_key((0, 0, 1, 1, 0))
    (tmp_path / "a.zarr" / "data" / key).write_bytes((tmp_path / "b.zarr" / "data" / key).read_bytes())
    capsys.readouterr()
    try:
        res = _fit(open_cube(tmp_path / "a.zarr"), tmp_path / "fit")
    except FormatError as e:  # a cube whose chunks are recorded when written refuses the changed one
        assert "chunk" in str(e) and "\n" not in str(e)
        assert "tile_r2_c2.npz" in capsys.readouterr().err  # and the stale tile was not taken
        return
    err = capsys.readouterr().err
    assert res.attrs["summary"]["tiles_resumed"] == res.attrs["summary"]["tiles"] - 1
    assert "tile_r2_c2.npz" in err and "changed since it was fitted" in err
    _same(res, _fit(open_cube(tmp_path / "a.zarr"), tmp_path / "fresh"))


def test_another_mode_into_the_same_folder_refits_and_is_labelled_by_what_ran(tmp_path, capsys):
    cube = _cube(tmp_path / "cube.zarr")
    _fit(cube, tmp_path / "fit")
    capsys.readouterr()
    other = OPTS.replace(mode="balanced")
    res = _fit(cube, tmp_path / "fit", other)
    assert "mode 'fast' → 'balanced'" in capsys.readouterr().err
    assert res.attrs["summary"]["tiles_resumed"] == 0 and res.attrs["mode"] == "balanced"
    _same(res, _fit(cube, tmp_path / "fresh", other))
    # and the same options again resume every tile
    assert _fit(cube, tmp_path / "fit", other).attrs["summary"]["tiles_resumed"] == res.attrs["summary"]["tiles"]


def test_a_damaged_tile_file_is_reported_and_refitted(tmp_path, capsys):
    cube = _cube(tmp_path / "cube.zarr")
    ref = _fit(cube, tmp_path / "fit")
    folder = tmp_path / "fit" / TILES_DIR
    p = _tile_file(folder, (0, 2, 2, 4))
    p.write_bytes(p.read_bytes()[:100])  # truncated
    q = _tile_file(folder, (2, 4, 0, 2))
    with np.load(q) as z:
        kept = {k: z[k] for k in z.files if k != "rho_s"}
    with open(q, "wb") as f:
        np.savez(f, **kept)
    capsys.readouterr()
    res = _fit(cube, tmp_path / "fit")
    err = capsys.readouterr().err.splitlines()
    assert res.attrs["summary"]["tiles_resumed"] == res.attrs["summary"]["tiles"] - 2
    assert any(p.name in line and "damaged" in line for line in err), err
    assert any(q.name in line and "incomplete (no rho_s)" in line for line in err), err
    _same(res, ref)


def test_load_tile_absent_is_silent_and_other_errors_are_raised(tmp_path):
    said = []
    assert _load_tile(tmp_path, (0, 2, 0, 2), say=said.append) is None and said == []
    # a folder where the tile file should be is not a damaged tile: reading it fails otherwise
    _tile_file(tmp_path, (0, 2, 0, 2)).mkdir()
    with pytest.raises(DataError, match="tile_r0_c0.npz: cannot read the saved tile"):
        _load_tile(tmp_path, (0, 2, 0, 2), say=said.append)


_HOLDER = textwrap.dedent("""
    import sys
    from btfkit.store.atomic import exclusive_lock
    with exclusive_lock(sys.argv[1], "fit"):
        print("held", flush=True)
        sys.stdin.read()
""")


def test_a_second_writer_is_refused_with_the_holder_named(tmp_path):
    cube = _cube(tmp_path / "cube.zarr")
    out = tmp_path / "fit"
    _fit(cube, out)
    before = {p.name: p.read_bytes() for p in (out / TILES_DIR).iterdir()}
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline() == b"held\n"
        with pytest.raises(LockedError, match=rf"{out}: is being written by pid {holder.pid} on .*\(fit, "):
            _fit(cube, out, OPTS.replace(mode="balanced"))
        # --force: past the refusal of a finished fit with other options, to the writer's lock
        cli = subprocess.run([sys.executable, "-m", "btfkit", "fit", str(cube.path), "--out", str(out), "--force"],
                             capture_output=True, text=True)
        assert cli.returncode != 0
        lines = cli.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("btfkit: error: ") and f"pid {holder.pid}" in lines[0], lines
        # nothing of the first fit was touched
        assert {p.name: p.read_bytes() for p in (out / TILES_DIR).iterdir()} == before
    finally:
        holder.stdin.close()
        holder.wait(10)
    # the lock died with its holder: the folder is free again
    assert not lock_path(out).exists()
    assert _fit(cube, out).attrs["summary"]["tiles_resumed"] == len(before) - 1


def test_a_killed_holder_leaves_no_lock_and_its_temporaries_are_removed(tmp_path, capsys):
    cube = _cube(tmp_path / "cube.zarr")
    out = tmp_path / "fit"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert holder.stdout.readline() == b"held\n"
    out.mkdir(exist_ok=True)
    (out / ".params.zarr.abc123.tmp").mkdir()  # what a killed write_fit leaves
    (tmp_path / ".fit.xyz.tmp").write_bytes(b"partial")
    holder.kill()
    holder.wait(10)
    assert lock_path(out).exists()  # a stale file, but no lock: flock died with the process
    capsys.readouterr()
    _fit(cube, out)
    err = capsys.readouterr().err
    assert "interrupted run" in err
    assert not (out / ".params.zarr.abc123.tmp").exists() and not (tmp_path / ".fit.xyz.tmp").exists()


def test_a_thread_of_the_same_process_is_refused_too(tmp_path):
    import threading

    from btfkit.store.atomic import exclusive_lock

    got = []
    with exclusive_lock(tmp_path / "out", "fit"):
        with exclusive_lock(tmp_path / "out", "fit"):  # the same thread may nest
            pass

        def other():
            try:
                with exclusive_lock(tmp_path / "out", "fit"):
                    got.append("held")
            except LockedError as e:
                got.append(str(e))

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert "another thread of this process" in got[0]
    assert os.getpid() and not lock_path(tmp_path / "out").exists()


def test_a_representation_fit_into_a_folder_being_written_is_refused(tmp_path):
    from btfkit.fitting.represent import fit_representation

    cube = _cube(tmp_path / "cube.zarr")
    out = tmp_path / "fit"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline() == b"held\n"
        with pytest.raises(LockedError, match=rf"is being written by pid {holder.pid}"):
            fit_representation(cube, out, representation="factorized", ranks=(2,), workers=1, report=False)
    finally:
        holder.stdin.close()
        holder.wait(10)
    assert not (out / "params.zarr").exists()
