"""Frames are checked when processed: against the manifest's sha256 and the
DNG's own raw digest; absurd levels and colour matrices are refused."""

import json
import shutil
import struct

import numpy as np
import pytest
import tifffile

from btfkit.errors import DataError
from btfkit.processing.raw import decode_raw
from btfkit.rig.frame_check import NEW_RAW_IMAGE_DIGEST
from btfkit.rig.sim.dng import dng_bytes
from btfkit.rig.sim.sensor import SensorModel
from btfkit.store.dataset import open_dataset, sha256_file

from .conftest import build_dot


def _frame(seed=0, sensor=None, **kw):
    s = sensor or SensorModel(width=64, height=48)
    mosaic = np.random.default_rng(seed).integers(s.black_level + 100, s.white_level - 100, (s.height, s.width),
                                                  dtype=np.uint16)
    return s, dng_bytes(mosaic, s, exposure_s=0.01, iso=100, **kw)


def _strip_offset(data: bytes) -> int:
    import io

    with tifffile.TiffFile(io.BytesIO(data)) as tf:
        for page in tf.pages:
            if NEW_RAW_IMAGE_DIGEST in page.tags:
                return page.dataoffsets[0]
    raise AssertionError("no raw IFD")


def _patch_inline_tag(data: bytes, tag: int, value: int) -> bytes:
    import io

    with tifffile.TiffFile(io.BytesIO(data)) as tf:
        for page in tf.pages:
            if tag in page.tags:
                t = page.tags[tag]
                out = bytearray(data)
                out[t.valueoffset:t.valueoffset + 4] = struct.pack("<I", value)
                return bytes(out)
    raise AssertionError(f"no tag {tag}")


def test_pixels_that_fail_the_dng_digest_are_refused(tmp_path):
    _, data = _frame()
    good = tmp_path / "good.dng"
    good.write_bytes(data)
    assert decode_raw(good).rgb.shape == (24, 32, 3)
    bad = bytearray(data)
    bad[_strip_offset(data) + 1001] ^= 0x10  # one bit of one pixel: LibRaw decodes it without complaint
    path = tmp_path / "bad.dng"
    path.write_bytes(bytes(bad))
    with pytest.raises(DataError, match=r"bad\.dng: raw pixels do not match the file's NewRawImageDigest"):
        decode_raw(path)


def test_black_level_above_white_level_is_refused(tmp_path):
    s, data = _frame()
    path = tmp_path / "levels.dng"
    path.write_bytes(_patch_inline_tag(data, 50714, s.white_level + 10))  # BlackLevel
    with pytest.raises(DataError, match=r"levels\.dng: BlackLevel \d+ is not below WhiteLevel"):
        decode_raw(path)


def test_an_all_zero_colour_matrix_is_refused(tmp_path):
    _, data = _frame(colour_matrix=np.zeros((3, 3)))
    path = tmp_path / "cm.dng"
    path.write_bytes(data)
    with pytest.raises(DataError, match=r"cm\.dng: the file's colour matrix .* singular"):
        decode_raw(path)


@pytest.fixture
def session_copy(dot_session, tmp_path):
    dome, session = dot_session
    dest = tmp_path / "s"
    shutil.copytree(session, dest)
    return dome, dest


def _damage_first_frame(session):
    manifest = json.loads((session / "manifest.json").read_text())
    frame = manifest["frames"][0]
    path = session / frame["file"]
    data = bytearray(path.read_bytes())
    data[_strip_offset(bytes(data)) + 5001] ^= 0x01
    path.write_bytes(bytes(data))
    return manifest, frame, path


def test_build_refuses_a_frame_that_differs_from_the_manifest(session_copy, tmp_path):
    dome, session = session_copy
    _, frame, _ = _damage_first_frame(session)
    out = tmp_path / "c.zarr"
    with pytest.raises(DataError, match=rf"{frame['file']}: sha256 differs from the manifest"):
        build_dot(dome, session, out, workers=1)
    assert not out.exists()


def test_build_refuses_a_frame_that_fails_its_digest_even_if_the_manifest_agrees(session_copy, tmp_path):
    dome, session = session_copy
    manifest, frame, path = _damage_first_frame(session)
    frame["sha256"] = sha256_file(path)  # a manifest rewritten after the damage
    (session / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="NewRawImageDigest"):
        build_dot(dome, session, tmp_path / "c.zarr", workers=1)


# ---------------------------------------------------------------- manifest types

MANIFEST_CASES = [
    ("bracket", "zero", "frames[0].bracket"),
    ("bracket", True, "frames[0].bracket"),
    ("bracket", -1, "frames[0].bracket"),
    ("exposure_s", float("nan"), "frames[0].exposure_s"),
    ("exposure_s", "0.01", "frames[0].exposure_s"),
    ("exposure_s", 0, "frames[0].exposure_s"),
    ("iso", None, "frames[0].iso"),
    ("size", "12", "frames[0].size"),
    ("sha256", 17, "frames[0].sha256"),
    ("camera", ["cam0"], "frames[0].camera"),
    ("file", "/etc/passwd", "frames[0].file: an absolute path"),
    ("file", "../../outside.dng", "frames[0].file: a '..' path"),
    ("file", "raw/../../x.dng", "frames[0].file: a '..' path"),
    ("file", "C:/x.dng", "frames[0].file: an absolute path"),
]


@pytest.mark.parametrize("key, value, expected", MANIFEST_CASES)
def test_manifest_with_wrong_types_or_paths_is_one_line(dot_session, tmp_path, key, value, expected):
    _, session = dot_session
    manifest = json.loads((session / "manifest.json").read_text())
    manifest["frames"][0][key] = value
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError) as e:
        open_dataset(tmp_path)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "manifest.json")) and expected in msg and "\n" not in msg


@pytest.mark.parametrize("key, value", [("frames", {"a": 1}), ("frames", [17]), ("pairs_done", [[1, 2, 3]]),
                                        ("session_id", 5), ("rig", []), ("rig", {"cameras": [{"serial": "x"}]}),
                                        ("plan", {"cameras": [0, 1]}), ("plan", "all"),
                                        ("saturated_pairs", [{"camera": ["cam0"], "light": "L00"}])])
def test_manifest_top_level_types(dot_session, tmp_path, key, value):
    _, session = dot_session
    manifest = json.loads((session / "manifest.json").read_text())
    manifest[key] = value
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=key):
        open_dataset(tmp_path)
