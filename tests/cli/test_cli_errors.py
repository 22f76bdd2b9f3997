"""Bad input at the command line: one line on stderr, non-zero exit, no traceback."""

import subprocess
import sys

import pytest


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "btfkit", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def _one_line_error(p, *needles):
    assert p.returncode != 0
    assert "Traceback" not in p.stderr
    lines = [l for l in p.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("btfkit: error: ")
    for n in needles:
        assert n in lines[0]


def test_bad_rig_config(tmp_path):
    rig = tmp_path / "rig.toml"
    from btfkit.config.loading import default_rig  # noqa: F401  (the embedded rig is the template)
    from importlib import resources

    text = resources.files("btfkit.config").joinpath("default_rig.toml").read_text()
    rig.write_text(text.replace("cols = 48", 'cols = "four"'))
    p = run("config", "check", str(rig))
    _one_line_error(p, str(rig), "sample.cols")
    plan = tmp_path / "plan.toml"
    plan.write_text('sample_id = "x"\n')
    p = run("--quiet", "capture", "start", str(plan), "--rig", str(rig), "--out", str(tmp_path / "s"))
    _one_line_error(p, str(rig))
    assert not (tmp_path / "s").exists()


def test_missing_files(tmp_path):
    _one_line_error(run("config", "check", str(tmp_path / "nope.toml")), "nope.toml", "no such file")
    _one_line_error(run("process", str(tmp_path / "nosession"), "--out", str(tmp_path / "c.zarr")), "nosession")
    _one_line_error(run("fit", str(tmp_path / "nocube.zarr"), "--out", str(tmp_path / "fit")), "nocube.zarr")
    _one_line_error(run("render", str(tmp_path / "nofit"), "-o", str(tmp_path / "x.png")), "nofit")


def test_verify_reports_missing_frame(tmp_path):
    from btfkit.store.dataset import create_dataset

    ds = create_dataset(tmp_path / "s", session_id="s", sample_id="x", rig={})
    f = ds.add_frame(b"abc", camera="c", serial="S", light="L", exposure_s=0.1, iso=100, bracket=0)
    ds.commit()
    assert run("dataset", "verify", str(tmp_path / "s")).returncode == 0
    (tmp_path / "s" / f.file).unlink()
    p = run("dataset", "verify", str(tmp_path / "s"))
    assert p.returncode == 1 and "missing" in p.stdout


def test_corrupt_dng_in_dataset(tmp_path):
    """A truncated DNG in a session: `process` names the file, exits non-zero
    and leaves no cube behind."""
    from btfkit.config import ExposureConfig, SessionPlan, default_rig
    from btfkit.rig.session import run_session
    from btfkit.rig.sim.dome import SimCamera, SimDome, SimLights
    from btfkit.store.calibration import write_calibration

    rig = default_rig()
    dome = SimDome(rig)
    plan = SessionPlan(sample_id="x", cameras=["cam0"], lights=["L00"], exposure=ExposureConfig(mode="fixed", brackets_s=[0.01]))
    run_session(rig, plan, tmp_path / "s", {"cam0": SimCamera(dome, "cam0")}, SimLights(dome))
    write_calibration(tmp_path / "s" / "calibration.json", dome.true_calibration())
    frame = tmp_path / "s" / "raw" / "cam0" / "L00_b0.dng"
    blob = frame.read_bytes()
    frame.write_bytes(blob[: len(blob) // 2])
    p = run("--quiet", "process", str(tmp_path / "s"), "--out", str(tmp_path / "c.zarr"), "--workers", "1")
    _one_line_error(p, "L00_b0.dng")
    assert not (tmp_path / "c.zarr").exists()
    p = run("dataset", "verify", str(tmp_path / "s"))
    assert p.returncode == 1 and "L00_b0.dng" in p.stdout


def test_version_and_output_options_anywhere(tmp_path):
    """--version prints the package's version; --quiet, -v and --log-level
    are accepted before and after the command (and after a group's action),
    and a bad level is a usage error."""
    import btfkit
    from btfkit.cli.main import build_parser

    p = run("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"btfkit {btfkit.__version__}"
    parser = build_parser()
    a = parser.parse_args(["config", "check", "x.toml", "--quiet"])
    assert a.quiet is True and a.verbose == 0 and a.log_level is None
    a = parser.parse_args(["--quiet", "config", "check", "x.toml"])
    assert a.quiet is True  # the top-level value is not reset by the subcommand's copy
    a = parser.parse_args(["dataset", "verify", "S", "-v", "--log-level", "debug"])
    assert a.verbose == 1 and a.log_level == "debug"
    bad = run("dataset", "verify", str(tmp_path), "--log-level", "loud")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
    rig = tmp_path / "r.toml"
    from importlib import resources

    rig.write_text(resources.files("btfkit.config").joinpath("default_rig.toml").read_text())
    q = run("config", "check", str(rig), "--quiet")
    assert q.returncode == 0 and q.stderr == ""


def test_config_check_infers_the_kind_lists_every_problem_and_checks_plan_ids(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('sample_id = "x"\nlights = ["L00"]\n')
    ok = run("config", "check", str(plan))
    assert ok.returncode == 0 and "valid plan config" in ok.stdout  # not judged as a rig file
    plan.write_text('sample_id = "x"\nlights = ["L00", "L99"]\n')
    _one_line_error(run("config", "check", str(plan)), "'L99' is not a light of the rig")
    plan.write_text('sample_id = "x"\n[exposure]\nmode = "fixed"\nbrackets_s = [-1.0]\nfoo = 1\n')
    p = run("config", "check", str(plan))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "exposure.brackets_s[0]" in p.stdout and "exposure.foo: unknown key" in p.stdout
    assert p.stderr.strip() == f"btfkit: error: {plan}: 2 problems in this plan config (listed above)"
    import json

    j = run("config", "check", str(plan), "--json")
    got = json.loads(j.stdout)
    assert j.returncode == 2 and got["kind"] == "plan" and len(got["problems"]) == 2 and got["valid"] is False


def test_every_option_has_help():
    import argparse

    from btfkit.cli.main import build_parser

    missing = []

    def walk(parser, path):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    walk(sp, path + [name])
            elif not a.help and a.dest != "help":
                missing.append(f"{' '.join(path)} {'/'.join(a.option_strings) or a.dest}")

    walk(build_parser(), ["btfkit"])
    assert not missing, missing
