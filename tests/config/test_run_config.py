"""The ``btfkit run`` configuration, stage records and report helpers (no pipeline run)."""

import json
import os

import numpy as np
import pytest

from btfkit.config import RunConfig, load_toml
from btfkit.errors import BtfkitError
from btfkit.run import StageRecords, load_run_config, output_identity
from btfkit.run_report import choose_pairs, tone_exposure, tone_map


def _toml(tmp_path, text):
    p = tmp_path / "run.toml"
    p.write_text(text)
    return p


def test_defaults_and_tables(tmp_path):
    cfg = load_toml(_toml(tmp_path, "workers = 2\n[processing]\ntile = 16\n[fit]\nbudget = 30\n[render]\npairs = 0\n"),
                    RunConfig)
    assert cfg.workers == 2 and cfg.processing.tile == 16 and cfg.render.pairs == 0
    assert cfg.fit.chosen_representation == "auto"  # a budget alone asks for the choice, as btfkit fit does
    assert RunConfig().fit.chosen_representation == "lafortune"


@pytest.mark.parametrize("text, key", [
    ("[fit]\nlobez = 1\n", "lobez"),
    ("[fit]\nholdout = nan\n", "holdout"),
    ("[fit]\nlobe_type = \"auto\"\n", "lobe_type"),
    ("[fit]\nrepresentation = \"factorized\"\nselect = \"bic\"\n", "select"),
    ("[render]\nsize = 8\n", "size"),
    ("[processing]\ntile = 2\n", "tile"),
])
def test_bad_keys_are_one_line_errors(tmp_path, text, key):
    with pytest.raises(BtfkitError) as e:
        load_run_config(_toml(tmp_path, text))
    assert key in str(e.value) and "\n" not in str(e.value)


def test_a_dict_config_is_validated_too():
    assert load_run_config({"fit": {"mode": "fast"}}).fit.mode == "fast"
    with pytest.raises(BtfkitError, match="fit.mode"):
        load_run_config({"fit": {"mode": "quick"}})


def test_output_identity_follows_names_sizes_and_times(tmp_path):
    d = tmp_path / "out"
    (d / "sub").mkdir(parents=True)
    (d / "sub" / "a.bin").write_bytes(b"123")
    first = output_identity(d)
    assert output_identity(d) == first
    st = os.stat(d / "sub" / "a.bin")
    os.utime(d / "sub" / "a.bin", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert output_identity(d) != first
    assert output_identity(tmp_path / "missing") != output_identity(tmp_path / "other-missing")


def test_stage_records_survive_a_reopen_and_refuse_foreign_files(tmp_path):
    r = StageRecords(tmp_path, tmp_path / "session")
    r.start("fit", "k1", {"a": 1})
    r.done("fit", "id1", 1.5, {"x": float("nan"), "n": np.int64(3)})  # JSON has no NaN: stored as null
    again = StageRecords(tmp_path, tmp_path / "session")
    assert again.get("fit")["status"] == "done" and again.get("fit")["result"] == {"x": None, "n": 3}
    (tmp_path / "stages.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(BtfkitError, match="stages.json"):
        StageRecords(tmp_path, tmp_path / "session")


def test_tone_map_keeps_a_highlight_3000_times_brighter_in_shape(tmp_path):
    import cv2

    from btfkit.viewer.render import save_png

    rng = np.random.default_rng(0)
    img = np.repeat(rng.uniform(0.08, 0.12, (32, 32, 1)), 3, axis=-1)  # grey: luminance = each channel
    img[10, 10:20] = 300.0 * np.linspace(0.5, 1.0, 10)[:, None]  # a highlight with a 2:1 gradient inside it
    exposure, white = tone_exposure([img])
    lum = tone_map(img, exposure, white).astype(int)[..., 0]
    row = lum[10, 10:20]
    assert lum.max() == row[-1] == 254  # the brightest pixel just below white, nothing clipped
    # the gradient stays visible: its stop gets the shoulder's 255·s·ln 2 codes
    from btfkit.viewer.tonemap import shoulder

    slope = shoulder(white)[1]
    assert np.all(np.diff(row) >= 0) and abs((row[-1] - row[0]) - 255 * slope * np.log(2)) <= 1 and row[-1] > row[0]
    assert np.median(lum) > 100  # the surround is not sunk into black by the highlight
    # one tone curve: the report's images are btfkit render's PNGs (auto exposure, filmic)
    save_png(tmp_path / "p.png", img, exposure="auto", tonemap="filmic")
    assert np.array_equal(cv2.imread(str(tmp_path / "p.png"))[..., 0], lum)


def test_pairs_run_from_mirror_to_off_specular_and_include_a_held_out_one():
    views = np.array([[0, 0, 1.0], [0.5, 0, 0.866], [-0.5, 0, 0.866]])
    lights = np.array([[0, 0, 1.0], [-0.5, 0, 0.866], [0, 0.7, 0.714]])
    pairs = choose_pairs(views, lights, 3)
    assert pairs[0] in ((0, 0), (1, 1))  # a mirror configuration first
    held = np.zeros((3, 3), bool)
    held[2, :] = True
    picked = choose_pairs(views, lights, 3, held)
    assert any(held[v, l] for v, l in picked) and len(picked) == 3
