"""Imports refuse what a header declares beyond what its file can hold or a
limit allows (before allocating), refuse JPEGs libjpeg reports damage in,
and leave nothing at --out when they fail."""

import os
import resource
import struct
import subprocess
import sys
import textwrap
import zipfile

import cv2
import numpy as np
import pytest

from btfkit.cli.main import main
from btfkit.errors import DataError, FormatError
from btfkit.processing.formats import import_source
from btfkit.processing.formats.ubo2003 import import_ubo2003, min_jpeg_bytes, write_ubo2003
from btfkit.processing.formats.ubo2014 import import_ubo2014
from btfkit.processing.formats.ubo2014_write import _rotations, _sampling, encode_header

from .test_ubo2003 import expect_refused, leftovers, rewrite_zip


@pytest.fixture
def smooth_zip(tmp_path, small_set):
    """7 × 7 images of 64² smooth texture (enough scan data to damage)."""
    rng = np.random.default_rng(7)
    base = cv2.GaussianBlur((rng.random((7, 7, 64, 64, 3)) * 250).astype(np.uint8).reshape(-1, 64, 3), (9, 9), 3)
    return write_ubo2003(tmp_path / "smooth.zip", base.reshape(7, 7, 64, 64, 3), small_set, small_set, as_zip=True,
                         quality=90)


def _member(zip_path, suffix):
    with zipfile.ZipFile(zip_path) as z:
        name = [n for n in z.namelist() if n.endswith(suffix)][0]
        return name, bytearray(z.read(name))


def _claim(data: bytearray, h: int, w: int) -> bytes:
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", h, w)
    return bytes(data)


def test_small_jpeg_claiming_8000_squared_is_refused_from_its_length(smooth_zip, tmp_path):
    name, data = _member(smooth_zip, "tl000 pl000 tv000 pv000.jpg")
    assert len(data) < 4000 < min_jpeg_bytes(8000, 8000)
    bomb = rewrite_zip(smooth_zip, tmp_path / "bomb.zip", replace=(name, _claim(data, 8000, 8000)))
    expect_refused(bomb, tmp_path, "8000×8000")
    # within the pixel limit but not within what the file holds
    bomb2 = rewrite_zip(smooth_zip, tmp_path / "bomb2.zip", replace=(name, _claim(data, 2000, 2000)))
    expect_refused(bomb2, tmp_path, "2000×2000", "at least", f"the file has {len(data)}")


def test_the_pixel_limit_is_configurable(smooth_zip, tmp_path):
    out = tmp_path / "o.zarr"
    with pytest.raises(FormatError, match="limit is 1000"):
        import_ubo2003(smooth_zip, out, max_image_pixels=1000)
    assert not out.exists()


def test_corrupt_scan_data_is_refused_not_imported(smooth_zip, tmp_path, capfd):
    name, data = _member(smooth_zip, "tl015 pl060 tv015 pv120.jpg")  # not the first image: the writer has begun
    sos = data.index(b"\xff\xda")
    for k in range(sos + 80, sos + 96):
        data[k] = data[k] ^ 0x5A if data[k] ^ 0x5A != 0xFF else data[k]
    assert cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV alone accepts it
    capfd.readouterr()
    bad = rewrite_zip(smooth_zip, tmp_path / "bad.zip", replace=(name, bytes(data)))
    expect_refused(bad, tmp_path, "tl015 pl060 tv015 pv120.jpg", "corrupt JPEG data (libjpeg:")
    assert "Corrupt JPEG" not in capfd.readouterr().err  # captured and acted on, not just printed


def test_intact_import_prints_no_libjpeg_warnings_and_keeps_stderr(smooth_zip, tmp_path, capfd):
    cube = import_ubo2003(smooth_zip, tmp_path / "ok.zarr")
    assert cube.shape == (7, 7, 64, 64, 3)
    os.write(2, b"still connected\n")
    assert "still connected" in capfd.readouterr().err


def _hostile_bdi(path, nv, nl, W, H, mask=0):
    views = np.stack([np.linspace(0, 1.2, nv), np.zeros(nv)], -1)
    lights = np.stack([np.linspace(0, 1.2, nl), np.zeros(nl)], -1)
    parts = [b"!BDIF06R2!", encode_header(channel_names=("R", "G", "B")), _sampling(views, lights, W, H),
             struct.pack("<IB", 4, 2), np.full(W * H, mask, np.uint8).tobytes(), _rotations(None)]
    path.write_bytes(b"".join(parts))
    return path


def test_bdi_that_stores_no_texel_is_refused(tmp_path):
    src = _hostile_bdi(tmp_path / "empty.btf", 140, 140, 64, 64)
    assert src.stat().st_size < 170_000  # declares a 140² × 64² × 3 cube (3.8 GB of float32)
    out = tmp_path / "c.zarr"
    with pytest.raises(FormatError, match="texel mask .*stores no texel"):
        import_ubo2014(src, out)
    assert not out.exists() and leftovers(tmp_path, out) == []


def test_bdi_whose_tile_exceeds_the_memory_limit_is_refused_before_writing(tmp_path):
    src = _hostile_bdi(tmp_path / "big.btf", 60, 60, 32, 32, mask=0)
    data = bytearray(src.read_bytes())
    # store one texel: mask byte 0 set and one chunk of one ABRDF
    mask_at = len(data) - 4 - 32 * 32  # the mask ends right before the rotation count (u32)
    data[mask_at] = 1
    abrdf = np.ones(60 * 60 * 3, "<f2").tobytes()
    src.write_bytes(bytes(data) + struct.pack("<I", len(abrdf)) + abrdf)
    out = tmp_path / "c.zarr"
    with pytest.raises(FormatError, match=r"60 views × 60 lights × 3 channels: one 16×16-texel tile needs about 42 MiB"):
        import_ubo2014(src, out, memory_bytes=32 << 20)
    assert not out.exists() and leftovers(tmp_path, out) == []
    cube = import_ubo2014(src, out)  # within the default limit it imports: one texel seen, the rest unseen
    assert cube.shape == (60, 60, 32, 32, 3)


def test_cli_import_of_a_corrupt_source_is_one_line_and_leaves_nothing(tmp_path, capsys):
    src = _hostile_bdi(tmp_path / "empty.btf", 8, 8, 16, 16)
    out = tmp_path / "c.zarr"
    assert main(["--quiet", "import", str(src), "--out", str(out)]) != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("btfkit: error: ") and "\n" not in err
    assert not out.exists() and leftovers(tmp_path, out) == []


def test_a_full_disk_during_import_is_one_line_and_leaves_nothing(smooth_zip, tmp_path):
    """RLIMIT_FSIZE stands in for a full disk (EFBIG where ENOSPC would be: the same path)."""
    out = tmp_path / "c.zarr"
    script = textwrap.dedent(f"""
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))
        from btfkit.cli.main import main
        sys.exit(main(["--quiet", "import", {str(smooth_zip)!r}, "--out", {str(out)!r}]))
    """)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    err = p.stderr.strip()
    assert err.startswith("btfkit: error: ") and "cannot write the cube" in err and "\n" not in err, err
    assert not out.exists() and leftovers(tmp_path, out) == []
