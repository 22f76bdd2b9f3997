"""Every command that writes refuses to replace different output without
``--force``: the refusal is one line naming the path and ``--force``, exits
non-zero and leaves every byte on disk as it was; the same inputs again are
no refusal (the output is the same); ``--force`` replaces."""

import json
from pathlib import Path

import numpy as np
import pytest

from btfkit.geometry import bonn81
from btfkit.processing.formats.ubo2014_write import write_dfmf
from btfkit.reflectance import LafortuneParams
from btfkit.reflectance.basis import LUMA_CHROMA, BasisTerm
from btfkit.store.fit import FitResult, write_fit


def snapshot(*paths) -> dict:
    """Every file under ``paths``: its bytes and modification time."""
    files = {}
    for p in map(Path, paths):
        for f in ([p] if p.is_file() else sorted(p.rglob("*")) if p.exists() else []):
            if f.is_file():
                files[str(f)] = (f.read_bytes(), f.stat().st_mtime_ns)
    return files


def check_force(cli, same: list, other: list, outputs: list, named: str):
    """``same`` writes ``outputs``; ``other`` (different output) is refused
    naming ``named``, nothing changed; ``same`` again changes nothing;
    ``other --force`` replaces."""
    code, _, err = cli(*same)
    assert code == 0, err
    before = snapshot(*outputs)
    assert before
    code, _, err = cli(*other)
    lines = [l for l in err.splitlines() if l.strip()]
    assert code != 0 and len(lines) == 1 and lines[0].startswith("btfkit: error: "), err
    assert named in lines[0] and "--force" in lines[0], lines[0]
    assert snapshot(*outputs) == before  # nothing on disk changed
    assert not list(Path(outputs[0]).parent.glob(".*partial*"))  # no temporary left
    code, _, err = cli(*same)
    assert code == 0, err
    assert snapshot(*outputs) == before  # the same output: kept as it was
    code, _, err = cli(*other, "--force")
    assert code == 0, err
    after = snapshot(*outputs)
    assert {k: v[0] for k, v in after.items()} != {k: v[0] for k, v in before.items()}


def dfmf(path, seed):
    rng = np.random.default_rng(seed)
    views = np.deg2rad([[0.0, 0.0], [30.0, 90.0]])
    lights = np.deg2rad([[0.0, 0.0], [45.0, 180.0], [60.0, 270.0]])
    return write_dfmf(path, [rng.normal(size=(6, 2)) for _ in range(3)], [rng.normal(size=(12, 2)) for _ in range(3)],
                      views, lights, 4, 3, cosine_flag=1)


def lafortune_fit(path, seed, R=4, C=4):
    rng = np.random.default_rng(seed)
    p = LafortuneParams(0.2 + 0.5 * rng.random((R, C, 3)), 0.5 * rng.random((R, C, 3)), -rng.random((R, C, 1, 3)),
                        1 + 30 * rng.random((R, C, 1)))
    write_fit(path, FitResult(p, rng.random((R, C)), rng.random((R, C)),
                              {"pitch_m": 1e-3, "cos_included": True, "working_space": "sRGB"}))
    return path


def factorized_fit(path, seed, R=3, C=4):
    rng = np.random.default_rng(seed)
    d = bonn81().vectors[::7]
    views, lights = d, d[1:]
    h = tuple(rng.normal(size=(1, k, len(views), len(lights))) for k in (2, 1))
    s = tuple(rng.normal(size=(R, C, n, k)) for n, k in zip((1, 2), (2, 1)))
    basis = BasisTerm(LUMA_CHROMA, ((0,), (1, 2)), h, s, np.zeros((R, C), np.int32), views, lights)
    p = LafortuneParams(np.zeros((R, C, 3)), np.zeros((R, C, 3)), -np.ones((R, C, 0, 3)), np.full((R, C, 0), 10.0))
    write_fit(path, FitResult(p, np.zeros((R, C)), np.zeros((R, C)),
                              {"model": "factorized", "pitch_m": 2.5e-4, "cos_included": True, "working_space": "sRGB"},
                              basis=basis))
    return path


@pytest.fixture
def cubes(tmp_path, cli):
    """Two different imported cubes."""
    for i in (1, 2):
        assert cli("import", str(dfmf(tmp_path / f"m{i}.btf", i)), "--out", str(tmp_path / f"c{i}.zarr"))[0] == 0
    return tmp_path / "c1.zarr", tmp_path / "c2.zarr"


def test_import(tmp_path, cli):
    a, b = dfmf(tmp_path / "a.btf", 1), dfmf(tmp_path / "b.btf", 2)
    out = tmp_path / "c.zarr"
    check_force(cli, ["import", str(a), "--out", str(out)], ["import", str(b), "--out", str(out)], [out], str(out))


def test_import_onto_a_file_is_refused(tmp_path, cli):
    (tmp_path / "c.zarr").write_text("notes")
    code, _, err = cli("import", str(dfmf(tmp_path / "a.btf", 1)), "--out", str(tmp_path / "c.zarr"))
    assert code != 0 and "--force" in err and (tmp_path / "c.zarr").read_text() == "notes"


def test_export_exr(tmp_path, cli, cubes):
    out = tmp_path / "exr"
    (out).mkdir()
    (out / "notes.txt").write_text("kept")  # a file the export does not write is left alone
    check_force(cli, ["export", "exr", str(cubes[0]), "--out", str(out)],
                ["export", "exr", str(cubes[1]), "--out", str(out)], [out], str(out))
    assert (out / "notes.txt").read_text() == "kept"


def test_export_ubo2014(tmp_path, cli):
    a, b = factorized_fit(tmp_path / "fa", 1), factorized_fit(tmp_path / "fb", 2)
    out = tmp_path / "m.btf"
    check_force(cli, ["export", "ubo2014", str(a), "--out", str(out)],
                ["export", "ubo2014", str(b), "--out", str(out)], [out], str(out))


def test_export_web(tmp_path, cli):
    a, b = lafortune_fit(tmp_path / "fa", 1), lafortune_fit(tmp_path / "fb", 2)
    out = tmp_path / "page"
    check_force(cli, ["export", "web", str(a), "--out", str(out)], ["export", "web", str(b), "--out", str(out)],
                [out], str(out))


def test_reconstruct(tmp_path, cli, cubes):
    a, b = lafortune_fit(tmp_path / "fa", 1, 3, 4), lafortune_fit(tmp_path / "fb", 2, 3, 4)
    out = tmp_path / "rec.zarr"
    args = ["--directions", str(cubes[0]), "--tile", "4", "--out", str(out)]  # the cube's 2 views × 3 lights
    check_force(cli, ["reconstruct", str(a), *args], ["reconstruct", str(b), *args], [out], str(out))


def test_info_sheet(tmp_path, cli, cubes):
    out = tmp_path / "sheet.png"
    check_force(cli, ["info", str(cubes[0]), "--sheet", str(out)], ["info", str(cubes[1]), "--sheet", str(out)],
                [out], str(out))


def test_calibrate_board(tmp_path, cli):
    out = tmp_path / "board"
    check_force(cli, ["calibrate", "board", "--out", str(out), "--dpi", "100"],
                ["calibrate", "board", "--out", str(out), "--dpi", "120"],
                [tmp_path / "board.png", tmp_path / "board.pdf"], "board.png")


def test_render(tmp_path, cli):
    pytest.importorskip("moderngl")
    a, b = lafortune_fit(tmp_path / "fa", 1), lafortune_fit(tmp_path / "fb", 2)
    out = tmp_path / "r.png"
    args = ["-o", str(out), "--size", "32x32"]
    check_force(cli, ["render", str(a), *args], ["render", str(b), *args], [out], str(out))


def test_bench_plot_of_an_earlier_benchmark_is_refused_before_it_runs(tmp_path, cli):
    plot = tmp_path / "p.png"
    plot.write_bytes(b"an earlier plot")
    code, out, err = cli("bench", "fit", "--suite", "modes", "--smoke", "--plot", str(plot))
    assert code != 0 and str(plot) in err and "--force" in err and out == ""
    assert plot.read_bytes() == b"an earlier plot"


def test_demo_of_other_inputs_is_refused_before_it_runs(tmp_path, cli):
    from btfkit.pipeline import _clear_demo_output, demo_inputs

    out = tmp_path / "demo"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"inputs": demo_inputs(None, 1)}))
    (out / "preview.png").write_bytes(b"earlier")
    code, _, err = cli("demo", "--out", str(out), "--seed", "2")
    assert code != 0 and "seed differ" in err and "--force" in err
    assert (out / "preview.png").read_bytes() == b"earlier"
    _clear_demo_output(out, demo_inputs(None, 1))  # the same inputs: the earlier outputs make way
    assert not (out / "preview.png").exists()


def test_run_stage_of_other_inputs_is_refused(tmp_path):
    """A finished stage whose own inputs changed is refused without force
    (before its work runs); a rerun upstream alone is not a refusal."""
    from btfkit.errors import ConfigError
    from btfkit.run import StageRecords, _Stages

    out = tmp_path / "run"
    out.mkdir()
    target = out / "renders"

    def work(text):
        def w(resume):
            target.write_text(text)
            return {"text": text}
        return w

    stages = _Stages(StageRecords(out, tmp_path / "s"))
    stages.run("render", {"cube": "c1", "render": {"size": 1}}, [target], work("one"))
    before = snapshot(out)
    again = _Stages(StageRecords(out, tmp_path / "s"))
    with pytest.raises(ConfigError, match=r"run: its render stage was made from other inputs \(render differs\)"):
        again.run("render", {"cube": "c1", "render": {"size": 2}}, [target], work("two"))
    assert snapshot(out) == before
    assert again.run("render", {"cube": "c1", "render": {"size": 1}}, [target], work("x")) == {"text": "one"}
    assert again.run("render", {"cube": "c2", "render": {"size": 1}}, [target], work("up"))["text"] == "up"
    forced = _Stages(StageRecords(out, tmp_path / "s"), force=True)
    assert forced.run("render", {"cube": "c2", "render": {"size": 3}}, [target], work("three"))["text"] == "three"


def test_selftest_frames_of_an_earlier_test_are_refused_before_it_runs(tmp_path, cli):
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "c0_dark.dng").write_bytes(b"earlier")
    code, out, err = cli("rig", "selftest", "--out", str(tmp_path / "frames"))
    assert code != 0 and str(tmp_path / "frames") in err and "--force" in err and out == ""
    assert (tmp_path / "frames" / "c0_dark.dng").read_bytes() == b"earlier"


def test_campaign_runs_of_an_earlier_campaign_are_refused_or_removed_with_force(tmp_path, cli):
    from btfkit.cli.rig import _clear_campaign

    (tmp_path / "c" / "run0").mkdir(parents=True)
    (tmp_path / "c" / "run0" / "manifest.json").write_text("{}")
    (tmp_path / "c" / "notes.txt").write_text("kept")
    code, out, err = cli("rig", "campaign", "--out", str(tmp_path / "c"), "--runs", "1")
    assert code != 0 and "earlier campaign" in err and "--force" in err
    assert (tmp_path / "c" / "run0" / "manifest.json").exists()
    _clear_campaign(tmp_path / "c", force=True)
    assert not (tmp_path / "c" / "run0").exists() and (tmp_path / "c" / "notes.txt").read_text() == "kept"


def test_check_report_of_an_earlier_check_is_refused_before_it_runs(tmp_path, cli):
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "index.html").write_text("earlier")
    code, out, err = cli("calibrate", "check", "--reference", str(tmp_path / "cal.json"), "--sim",
                         "--report", str(tmp_path / "rep"))
    assert code != 0 and str(tmp_path / "rep") in err and "--force" in err and out == ""
    assert (tmp_path / "rep" / "index.html").read_text() == "earlier"


def test_view_screenshot_of_an_earlier_view_is_refused_before_the_window_opens(tmp_path, cli):
    shot = tmp_path / "shot.png"
    shot.write_bytes(b"earlier")
    code, _, err = cli("view", str(lafortune_fit(tmp_path / "f", 1)), "--screenshot", str(shot), "--frames", "1")
    assert code != 0 and str(shot) in err and "--force" in err and shot.read_bytes() == b"earlier"
