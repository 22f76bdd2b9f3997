"""The command set as users meet it: the README's command table against the parser's ``--help``, and
``capture start`` / ``capture resume`` and ``export exr|ubo2014|web`` as subcommands (the earlier ``capture PLAN``
and ``export CUBE|FIT [--format F]`` still accepted)."""

import argparse
import re
from pathlib import Path

import pytest

from btfkit.cli.importing import old_export_spelling
from btfkit.cli.main import build_parser, command_index, main, old_capture_spelling

README = Path(__file__).resolve().parents[2] / "README.md"


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def readme_commands(text: str) -> list[list[str]]:
    """The command words of each row of the README's command table: ``btfkit rig list [--rig RIG]`` gives
    ["rig", "list"]; ``a\\|b`` alternatives and further code spans of a cell (`` `list` / `remove ID` ``)
    name siblings of the last word."""
    section = text.split("## Commands", 1)[1].split("\n## ", 1)[0]
    out = []
    for line in section.splitlines():
        if not line.startswith("| `btfkit"):
            continue
        cell = line.split(" | ")[0]
        spans = re.findall(r"`([^`]+)`", cell)
        words = []
        for w in spans[0].split()[1:]:
            if not re.fullmatch(r"[a-z][a-z0-9-]*(\\\|[a-z][a-z0-9-]*)*", w):
                break
            words.append(w)
        if not words:
            continue
        *head, last = words
        siblings = last.split("\\|") + [s.split()[0] for s in spans[1:] if re.match(r"[a-z]", s)]
        out += [head + [s] for s in siblings]
    return out


def test_readme_reads_the_table_it_should():
    rows = readme_commands("## Commands\n\n| `btfkit rig list [--rig RIG]` | x |\n"
                           "| `btfkit calibrate board\\|dome …` | y |\n| `btfkit schedule add PLAN` / `list` | z |\n"
                           "| `btfkit fit CUBE --out FIT` | w |\n\n## Next\n| `btfkit nope` | |\n")
    assert rows == [["rig", "list"], ["calibrate", "board"], ["calibrate", "dome"], ["schedule", "add"],
                    ["schedule", "list"], ["fit"]]


def test_readme_command_table_matches_the_parser():
    parser = build_parser()
    rows = readme_commands(README.read_text())
    unknown = []
    for words in rows:
        p = parser
        for i, w in enumerate(words):
            subs = _subcommands(p)
            if not subs:  # the rest are positional arguments (e.g. a folder, or `export web`)
                break
            if w not in subs:
                unknown.append(" ".join(["btfkit", *words[:i + 1]]))
                break
            p = subs[w]
    assert not unknown, f"README lists commands that btfkit --help does not: {', '.join(unknown)}"
    listed = {words[0] for words in rows}
    missing = sorted(set(_subcommands(parser)) - listed)
    assert not missing, f"commands missing from the README's command table: {', '.join(missing)}"


def test_capture_start_and_resume_are_subcommands(capsys):
    p = build_parser()
    a = p.parse_args(["capture", "start", "plan.toml", "--out", "S", "--rig", "r.toml", "--json"])
    assert (a.capture_command, a.plan, a.out, a.rig, a.json) == ("start", "plan.toml", "S", "r.toml", True)
    a = p.parse_args(["capture", "resume", "S", "--sim-faults", "0.1"])
    assert (a.capture_command, a.session, a.sim_faults) == ("resume", "S", 0.1)
    with pytest.raises(SystemExit) as e:  # a resumed session keeps the rig and output it was started with
        p.parse_args(["capture", "resume", "S", "--rig", "r.toml"])
    assert e.value.code == 2
    assert "unrecognized arguments: --rig" in capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [
    (["capture", "p.toml"], ["capture", "start", "p.toml"]),
    (["-q", "--log-level", "info", "capture", "p.toml", "--out", "S"],
     ["-q", "--log-level", "info", "capture", "start", "p.toml", "--out", "S"]),
    (["-vv", "--log-level=debug", "capture", "--rig", "r", "p.toml"],
     ["-vv", "--log-level=debug", "capture", "start", "--rig", "r", "p.toml"]),
])
def test_the_earlier_capture_spelling_is_rewritten(argv, expected):
    assert old_capture_spelling(argv) == (expected, True)


@pytest.mark.parametrize("argv", [["capture", "start", "p"], ["capture", "resume", "S"], ["capture", "--help"],
                                  ["capture"], ["process", "capture"], ["fit", "x", "--out", "capture"]])
def test_other_command_lines_are_left_alone(argv):
    assert old_capture_spelling(argv) == (argv, False)


def test_the_earlier_spelling_runs_and_says_it_is_deprecated(tmp_path, capsys):
    code = main(["capture", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "S")])
    err = capsys.readouterr().err.splitlines()
    assert code != 0 and not (tmp_path / "S").exists()
    assert err[0] == "btfkit: note: 'btfkit capture PLAN' is deprecated; it is 'btfkit capture start PLAN' now"
    assert err[1].startswith("btfkit: error: ") and "missing.toml" in err[1]


def test_export_targets_are_subcommands(capsys):
    p = build_parser()
    a = p.parse_args(["export", "exr", "C", "--out", "D", "--views", "0,2-3", "--json"])
    assert (a.export_target, a.cube, a.out, a.views, a.lights, a.precision, a.json) == \
        ("exr", "C", "D", [0, 2, 3], None, "half", True)
    a = p.parse_args(["export", "ubo2014", "F", "--out", "m.btf", "--scalar", "float"])
    assert (a.export_target, a.fit, a.out, a.scalar) == ("ubo2014", "F", "m.btf", "float")
    a = p.parse_args(["export", "web", "F", "--out", "D", "--single-file", "--cube", "C"])
    assert (a.export_target, a.fit, a.out, a.single_file, a.cube) == ("web", "F", "D", True, "C")
    for argv, option in ((["export", "web", "F", "--out", "D", "--views", "1"], "--views"),
                         (["export", "ubo2014", "F", "--out", "m.btf", "--precision", "float"], "--precision"),
                         (["export", "exr", "C", "--out", "D", "--scalar", "half"], "--scalar")):
        with pytest.raises(SystemExit) as e:  # each target takes only its own options
            p.parse_args(argv)
        assert e.value.code == 2
        assert f"unrecognized arguments: {option}" in capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [
    (["export", "CUBE", "--out", "D"], ["export", "exr", "CUBE", "--out", "D"]),
    (["-q", "export", "--out", "D", "--format", "ubo2014", "FIT", "--scalar", "float"],
     ["-q", "export", "ubo2014", "--out", "D", "FIT", "--scalar", "float"]),
    (["--log-level", "info", "export", "--views", "1", "C", "--format=exr", "--out", "D"],
     ["--log-level", "info", "export", "exr", "--views", "1", "C", "--out", "D"]),
])
def test_the_earlier_export_spelling_is_rewritten(argv, expected):
    rewritten, note = old_export_spelling(argv, command_index(argv))
    assert rewritten == expected and note.startswith("btfkit: note: 'btfkit export ")


def test_the_earlier_export_spelling_finds_a_fit_by_its_params(tmp_path):
    (tmp_path / "fit" / "params.zarr").mkdir(parents=True)
    argv, note = old_export_spelling(["export", str(tmp_path / "fit"), "--out", "m.btf"], 0)
    assert argv == ["export", "ubo2014", str(tmp_path / "fit"), "--out", "m.btf"]
    assert note == "btfkit: note: 'btfkit export FIT' is deprecated; it is 'btfkit export ubo2014 FIT' now"


@pytest.mark.parametrize("argv", [["export", "exr", "C"], ["export", "web", "F", "--out", "D"], ["export", "--help"],
                                  ["export"], ["export", "--out", "D"], ["fit", "export", "--out", "x"]])
def test_other_export_lines_are_left_alone(argv):
    assert old_export_spelling(argv, command_index(argv)) == (argv, None)


def test_the_earlier_export_spelling_runs_and_says_so_unless_quiet(tmp_path, capsys):
    code = main(["export", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "E")])
    err = capsys.readouterr().err.splitlines()
    assert code != 0 and not (tmp_path / "E").exists()
    assert err[0] == "btfkit: note: 'btfkit export CUBE' is deprecated; it is 'btfkit export exr CUBE' now"
    assert err[1].startswith("btfkit: error: ") and "missing.zarr" in err[1] and len(err) == 2
    try:
        code = main(["export", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "E"), "--quiet"])
        err = capsys.readouterr().err.splitlines()
        assert code != 0 and len(err) == 1 and err[0].startswith("btfkit: error: ")
    finally:
        from btfkit import progress

        progress.set_quiet(False)
