"""read_calibration / read_intrinsics: wrong types and values no camera can
have are one-line DataErrors naming the file and the field."""

import copy
import json

import numpy as np
import pytest

from btfkit.config import default_rig
from btfkit.errors import DataError
from btfkit.rig.sim.dome import SimDome
from btfkit.store.calibration import (CameraIntrinsics, read_calibration, read_intrinsics, write_calibration,
                                      write_intrinsics)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    write_calibration(path, SimDome(default_rig(), seed=0).true_calibration())
    return json.loads(path.read_text())


def _set(d, where, value):
    """``d`` with the value at a dotted/indexed path replaced (or deleted for ...)."""
    keys = [int(k) if k.isdigit() else k for k in where.replace("[", ".").replace("]", "").split(".")]
    obj = d
    for k in keys[:-1]:
        obj = obj[k]
    if value is ...:
        del obj[keys[-1]]
    else:
        obj[keys[-1]] = value
    return d


ZERO_K = [[0, 0, 320], [0, 0, 240], [0, 0, 1]]
CASES = [
    # wrong types
    ("sample.rows", "48", "sample.rows"),
    ("sample.rows", 48.5, "sample.rows"),
    ("sample.rows", None, "sample.rows"),
    ("sample.rows", True, "sample.rows"),
    ("sample.pitch_m", "0.5mm", "sample.pitch_m"),
    ("sample", [48, 48], "sample"),
    ("cameras", {"cam0": {}}, "cameras"),
    ("cameras[0]", "cam0", "cameras[0]"),
    ("cameras[0].K", "eye(3)", "cameras[0].K"),
    ("cameras[0].K", [[1, 0, 0], [0, 1, 0]], "cameras[0].K"),
    ("cameras[0].K", [[1, 0, 0], [0, 1], [0, 0, 1]], "cameras[0].K"),
    ("cameras[0].K", [[[1], [0], [0]], [0, 1, 0], [0, 0, 1]], "cameras[0].K"),
    ("cameras[0].t", [0, None, 1], "cameras[0].t"),
    ("cameras[0].t", [0, "1", 1], "cameras[0].t"),
    ("cameras[0].width", "640", "cameras[0].width"),
    ("cameras[0].width", 1e300, "cameras[0].width"),
    ("cameras[0].id", 7, "cameras[0].id"),
    ("cameras[0].radiometric", [1, 2], "cameras[0].radiometric"),
    ("cameras[0].stats", [1], "cameras[0].stats"),
    ("cameras[0].dist", [0.1, 0.2, 0.3], "cameras[0].dist"),
    ("lights[0].position", {"x": 1}, "lights[0].position"),
    ("lights[0].intensity", None, "lights[0].intensity"),
    ("lights[0].id", ..., "missing key 'id'"),
    ("lights", None, "lights"),
    # values no camera has
    ("cameras[0].K", ZERO_K, "cameras[0].K: focal lengths"),
    ("cameras[0].K", [[-4800, 0, 320], [0, 4800, 240], [0, 0, 1]], "cameras[0].K: focal lengths"),
    ("cameras[0].K", [[4800, 0, 320], [0, 4800, 240], [0, 0, 0]], "cameras[0].K: not a camera matrix"),
    ("cameras[0].R", [[1, 0, 0], [0, 1, 0], [0, 0, 0]], "cameras[0].R: not a rotation"),
    ("cameras[0].radiometric", [0, 1, 1], "cameras[0].radiometric: every entry must be > 0"),
    ("cameras[0].radiometric", [-1e8, 1, 1], "cameras[0].radiometric: every entry must be > 0"),
    ("lights[0].intensity", [1, 0, 1], "lights[0].intensity: every entry must be > 0"),
    ("sample.rows", 100000, "sample.rows: 100000 is outside"),
    ("sample.pitch_m", -0.001, "sample.pitch_m: must be > 0"),
]


@pytest.mark.parametrize("where, value, expected", CASES, ids=[f"{w}={v!r}"[:60] for w, v, _ in CASES])
def test_bad_calibration_is_a_one_line_error(tmp_path, good, where, value, expected):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(_set(copy.deepcopy(good), where, value)))
    with pytest.raises(DataError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and expected in msg and "\n" not in msg


def test_non_finite_json_numbers_are_refused(tmp_path, good):
    text = json.dumps(good).replace(json.dumps(good["cameras"][0]["radiometric"][0]), "NaN", 1)
    path = tmp_path / "calibration.json"
    path.write_text(text)
    with pytest.raises(DataError, match=r"cameras\[0\]\.radiometric: contains NaN or inf"):
        read_calibration(path)


def test_good_calibration_still_reads(tmp_path, good):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(good))
    cal = read_calibration(path)
    assert np.allclose(cal.cameras[0].camera.K, good["cameras"][0]["K"])


def test_bad_intrinsics_are_one_line_errors(tmp_path):
    path = tmp_path / "intrinsics.json"
    K = np.array([[4800.0, 0, 320], [0, 4800, 240], [0, 0, 1]])
    write_intrinsics(path, [CameraIntrinsics("c0", 640, 480, K, np.zeros(5), "k1k2", ["fx"], np.eye(1))])
    good = json.loads(path.read_text())
    assert read_intrinsics(path)[0].width == 640
    for where, value, expected in [("cameras[0].width", "640", "cameras[0].width"),
                                   ("cameras[0].K", ZERO_K, "focal lengths"),
                                   ("cameras[0].params", "fx", "cameras[0].params"),
                                   ("cameras[0]", None, "cameras[0]")]:
        path.write_text(json.dumps(_set(copy.deepcopy(good), where, value)))
        with pytest.raises(DataError) as e:
            read_intrinsics(path)
        assert expected in str(e.value) and "\n" not in str(e.value)
