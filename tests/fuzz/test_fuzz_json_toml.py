"""Fuzzing the readers of JSON and TOML written by people or other programs:
dataset manifests, calibration and intrinsics files, TOML configs."""

import json

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from btfkit.config import FittingConfig, ProcessingConfig, RigConfig, SessionPlan, default_rig, load_toml
from btfkit.config.loading import dump_toml
from btfkit.rig.sim.dome import SimDome
from btfkit.store.calibration import (CameraIntrinsics, read_calibration, read_intrinsics, write_calibration,
                                      write_intrinsics)
from btfkit.store.dataset import create_dataset, open_dataset

from .conftest import fuzz_settings, json_mutated, mutated, run_case

# ---------------------------------------------------------------- manifest


def _dataset_seed(folder):
    rig = default_rig()
    ds = create_dataset(folder / "seed", session_id="fuzz", sample_id="felt", rig=rig.model_dump(mode="json"),
                        plan={"sample_id": "felt", "cameras": ["cam0", "cam1"], "lights": "all"})
    for b, t in enumerate((0.01, 0.0025)):
        ds.add_frame(bytes([b]) * 100, camera="cam0", serial="SIM01000", light="L00", exposure_s=t, iso=100, bracket=b)
    ds.mark_pair_done("cam0", "L00", 2)
    ds.commit()
    ds.close()
    return folder / "seed", json.loads((folder / "seed" / "manifest.json").read_text())


_MANIFEST = None


def _manifest_case(text: bytes, seed, folder):
    import shutil

    case = folder / "manifest-case"
    shutil.rmtree(case, ignore_errors=True)
    shutil.copytree(seed, case)
    (case / "manifest.json").write_bytes(text)
    ds = open_dataset(case)
    return len(ds.frames), ds.verify(), ds.pairs_done, [ds.frame_path(f) for f in ds.frames]


@fuzz_settings(400)
@given(st.data())
def test_manifest_json(tmp_path_factory, fuzz_dir, data):
    global _MANIFEST
    if _MANIFEST is None:
        _MANIFEST = _dataset_seed(tmp_path_factory.mktemp("manifest"))
    folder, seed = _MANIFEST
    run_case("manifest JSON", _manifest_case, data.draw(json_mutated(seed)), folder, fuzz_dir)


# ---------------------------------------------------------------- calibration

_CALIBRATION = None


def _calibration_seed(folder):
    path = folder / "calibration.json"
    write_calibration(path, SimDome(default_rig(), seed=0).true_calibration())
    cal = json.loads(path.read_text())
    cal["cameras"] = cal["cameras"][:2]  # small: the mutations reach every part
    cal["lights"] = cal["lights"][:3]
    cal["cameras"][0]["covariance"] = {"params": ["fx", "fy"], "matrix": [[1.0, 0.0], [0.0, 1.0]]}
    cal["lights"][0]["covariance"] = np.eye(3).tolist()
    path = folder / "intrinsics.json"
    write_intrinsics(path, [CameraIntrinsics("c0", 640, 480, np.array([[4800.0, 0, 320], [0, 4800, 240], [0, 0, 1]]),
                                             np.zeros(5), "k1k2", ["fx", "fy"], np.eye(2), {"rms_px": 0.1})])
    return cal, json.loads(path.read_text())


def _calibration_case(text: bytes, folder, intrinsics: bool):
    path = folder / ("intrinsics.json" if intrinsics else "calibration.json")
    path.write_bytes(text)
    if intrinsics:
        return [c.K for c in read_intrinsics(path)]
    cal = read_calibration(path)
    return [c.camera.K for c in cal.cameras], [l.position for l in cal.lights], cal.grid


@fuzz_settings(400)
@given(st.data())
def test_calibration_json(tmp_path_factory, fuzz_dir, data):
    global _CALIBRATION
    if _CALIBRATION is None:
        _CALIBRATION = _calibration_seed(tmp_path_factory.mktemp("cal"))
    intrinsics = data.draw(st.integers(0, 3)) == 0
    text = data.draw(json_mutated(_CALIBRATION[1] if intrinsics else _CALIBRATION[0]))
    run_case("calibration JSON", _calibration_case, text, fuzz_dir, intrinsics)


# ---------------------------------------------------------------- TOML configs

_TOML_SEEDS = {
    "rig": (RigConfig, dump_toml(default_rig())),
    "plan": (SessionPlan, 'sample_id = "wool"\nnotes = "x"\n[exposure]\nmode = "fixed"\nbrackets_s = [0.01, 0.0025]\n'
                          "iso = 100\n[faults]\ncapture_timeout_s = 100.0\nreconnect_backoff_s = 0.5\n"),
    "processing": (ProcessingConfig, 'working_space = "sRGB"\ntile = 32\nreference_iso = 100.0\n'
                                     "colour_matrix = [[0.4, 0.35, 0.18], [0.21, 0.72, 0.07], [0.02, 0.12, 0.95]]\n"
                                     '[dark_frames]\ncam0 = ["dark/a.dng"]\n'),
    "fitting": (FittingConfig, 'lobes = 2\nmode = "accurate"\ntolerance = 1e-6\nseed = 2\n'),
}
_TOML_VALUES = ["nan", "inf", "-inf", "+inf", "1e30", "-1e30", "1e400", "-1", "0", "0.0", "-0.0", "99999999999999999999",
                '"x"', "''", "true", "[]", "[1, 2]", "[nan, 1, 2]", "{a = 1}", "1979-05-27T07:32:00Z", '"\\u0000"']


@st.composite
def toml_mutated(draw, text: str):
    if draw(st.integers(0, 3)) == 0:
        return draw(mutated(text.encode(), max_ops=4))
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        candidates = [i for i, line in enumerate(lines) if " = " in line]
        i = draw(st.sampled_from(candidates))
        key, _, value = lines[i].partition(" = ")
        if value.startswith("[") and "," in value and draw(st.booleans()):  # one element of an array
            items = value.strip("[]").split(", ")
            items[draw(st.integers(0, len(items) - 1))] = draw(st.sampled_from(_TOML_VALUES))
            value = "[" + ", ".join(items) + "]"
        else:
            value = draw(st.sampled_from(_TOML_VALUES))
        lines[i] = f"{key} = {value}"
    return ("\n".join(lines) + "\n").encode()


def _toml_case(text: bytes, kind: str, folder):
    path = folder / f"{kind}.toml"
    path.write_bytes(text)
    cfg = load_toml(path, _TOML_SEEDS[kind][0])
    return dump_toml(cfg)  # what was accepted can be written back


@fuzz_settings(400)
@given(st.sampled_from(sorted(_TOML_SEEDS)).flatmap(lambda k: st.tuples(st.just(k), toml_mutated(_TOML_SEEDS[k][1]))))
def test_toml_configs(fuzz_dir, case):
    kind, text = case
    run_case("TOML configs", _toml_case, text, kind, fuzz_dir)


# ---------------------------------------------------------------- journal (replayed by capture resume)


@st.composite
def journal_mutated(draw, lines: list[bytes]):
    lines = list(lines)
    k = draw(st.integers(0, len(lines) - 1))
    if draw(st.booleans()):
        lines[k] = draw(json_mutated(json.loads(lines[k])))
    else:
        lines[k] = draw(mutated(lines[k], max_ops=3)).replace(b"\n", b" ")
    return b"\n".join(lines) + (b"\n" if draw(st.integers(0, 4)) else b"")


def _journal_case(journal: bytes, seed, folder):
    import shutil

    case = folder / "journal-case"
    shutil.rmtree(case, ignore_errors=True)
    shutil.copytree(seed, case)
    (case / "journal.jsonl").write_bytes(journal)
    ds = open_dataset(case)
    try:
        return ds.recover(), len(ds.frames), ds.pairs_done
    finally:
        ds.close()


@fuzz_settings(250)
@given(st.data())
def test_journal_lines(tmp_path_factory, fuzz_dir, data):
    global _MANIFEST
    if _MANIFEST is None:
        _MANIFEST = _dataset_seed(tmp_path_factory.mktemp("manifest"))
    folder, _ = _MANIFEST
    lines = (folder / "journal.jsonl").read_bytes().splitlines()
    run_case("journal lines", _journal_case, data.draw(journal_mutated(lines)), folder, fuzz_dir)
