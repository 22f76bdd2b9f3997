"""`btfkit import` / `btfkit export` end to end, and their error exits."""

import subprocess
import sys

import numpy as np

from btfkit.geometry import dome_rings
from btfkit.processing.formats.ubo2003 import write_ubo2003
from btfkit.processing.formats.ubo2014_write import write_dfmf
from btfkit.store.cube import open_cube


def one_line_error(code, err, *needles):
    assert code != 0 and "Traceback" not in err
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("btfkit: error: "), err
    for n in needles:
        assert n in lines[0], lines[0]


def test_import_and_export_a_dfmf_file(tmp_path, cli):
    rng = np.random.default_rng(8)
    views = np.deg2rad([[0.0, 0.0], [30.0, 90.0]])
    lights = np.deg2rad([[0.0, 0.0], [45.0, 180.0], [60.0, 270.0]])
    U = [rng.normal(size=(6, 2)) for _ in range(3)]
    S = [rng.normal(size=(12, 2)) for _ in range(3)]
    f = write_dfmf(tmp_path / "m.btf", U, S, views, lights, 4, 3, cosine_flag=1)
    code, out, err = cli("import", str(f), "--out", str(tmp_path / "c.zarr"))
    assert code == 0, err
    assert "2 views × 3 lights × 3×4 texels" in out
    assert open_cube(tmp_path / "c.zarr").cos_included
    code, out, err = cli("export", "exr", str(tmp_path / "c.zarr"), "--out", str(tmp_path / "exr"), "--views", "1",
                         "--lights", "0-1", "--precision", "float")
    assert code == 0, err
    names = sorted(x.name for x in (tmp_path / "exr").iterdir())
    assert names == ["00001_tl000_pl000_tv030_pv090.exr", "00003_tl045_pl180_tv030_pv090.exr"]


def test_import_a_ubo2003_folder_with_a_pitch(tmp_path, cli):
    ring = dome_rings("s", ((0.0, 1), (15.0, 6)))
    d = np.rad2deg(np.stack([ring.theta, ring.phi], -1))
    write_ubo2003(tmp_path / "ds", np.full((7, 7, 8, 8, 3), 100, np.uint8), d, d)
    code, out, err = cli("import", str(tmp_path / "ds"), "--out", str(tmp_path / "c.zarr"), "--pitch-mm", "0.2",
                         "--tile", "4")
    assert code == 0, err
    cube = open_cube(tmp_path / "c.zarr")
    assert cube.attrs["pitch_m"] == 0.2e-3 and cube.tile == 4 and cube.shape == (7, 7, 8, 8, 3)
    one_line_error(*cli("import", str(tmp_path / "ds"), "--out", str(tmp_path / "d.zarr"), "--pitch-mm", "-1")[::2],
                   "--pitch-mm")


def test_corrupt_inputs_exit_with_one_line(tmp_path, cli):
    f = write_dfmf(tmp_path / "m.btf", [np.ones((1, 1))] * 3, [np.ones((4, 1))] * 3, [[0.0, 0.0]], [[0.0, 0.0]], 2, 2)
    (tmp_path / "cut.btf").write_bytes(f.read_bytes()[:400])
    # the real process: exit status, stderr, no traceback
    p = subprocess.run([sys.executable, "-m", "btfkit", "import", str(tmp_path / "cut.btf"), "--out",
                        str(tmp_path / "c.zarr")], capture_output=True, text=True, timeout=120)
    one_line_error(p.returncode, p.stderr, "cut.btf", "byte")
    assert not (tmp_path / "c.zarr").exists()
    (tmp_path / "x.dat").write_bytes(b"nothing")
    one_line_error(*cli("import", str(tmp_path / "x.dat"), "--out", str(tmp_path / "c.zarr"))[::2], "x.dat")
    one_line_error(*cli("export", "exr", str(tmp_path / "nocube.zarr"), "--out", str(tmp_path / "e"))[::2],
                   "nocube.zarr")
