"""One configuration model per stage: the commands read it (file, then
command-line options), its defaults are the commands' and the fit's, bad
values are refused at load naming the key, and docs/configuration.md lists
every key."""

from pathlib import Path

import pytest

from btfkit.cli.fitting import fit_config
from btfkit.cli.main import build_parser, main
from btfkit.config import FittingConfig, LafortuneFitConfig, ProcessingConfig, RunConfig, load_toml
from btfkit.config.reference import SECTIONS, reference_markdown
from btfkit.errors import ConfigError, FitError
from btfkit.fitting import FitOptions
from btfkit.processing.options import ProcessingOptions

DOC = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def test_the_reference_is_up_to_date_and_lists_every_key():
    text = DOC.read_text(encoding="utf-8")
    assert text == reference_markdown(), "regenerate: python -m btfkit.config.reference > docs/configuration.md"
    sections = text.split("\n## ")
    for title, model, _ in SECTIONS:
        (body,) = [s for s in sections if s.startswith(title + "\n")]
        for name, info in model.model_fields.items():
            assert f"| `{name}` |" in body, (title, name)
            assert info.description, f"{model.__name__}.{name} has no help text"


def test_the_fit_command_defaults_are_the_models():
    a = build_parser().parse_args(["fit", "cube.zarr", "--out", "fit"])
    cfg = fit_config(a)
    assert cfg == FittingConfig() == RunConfig().fit
    # the stage's defaults give the fit's own defaults (mode, lobes, lobe type, rank, …)
    assert FitOptions.from_config(cfg) == FitOptions() == FitOptions.model_validate(LafortuneFitConfig().model_dump())
    assert FitOptions().mode == cfg.mode == "balanced"
    # the help states the defaults it applies
    help_text = " ".join(build_parser()._subparsers._group_actions[0].choices["fit"].format_help().split())
    assert "default balanced" in help_text and "wins over the file" in help_text


def test_the_process_command_defaults_are_the_models():
    a = build_parser().parse_args(["process", "session", "--out", "cube.zarr"])
    assert a.config is None
    assert ProcessingOptions.from_config(None) == ProcessingOptions()
    assert dict(ProcessingOptions()) == dict(ProcessingConfig()) == dict(RunConfig().processing)


def test_the_fit_stage_sets_the_options_the_commands_used_to():
    cfg = FittingConfig(lobes=2, lobe_type="auto", tolerance=0.05, residual_rank="auto", mode="fast", clusters=2,
                        seed=4)
    assert FitOptions.from_config(cfg, cos_included=True) == FitOptions(
        n_lobes=2, isotropic=None, select="tolerance", tolerance=0.05, residual_rank=None, mode="fast", clusters=2,
        seed=4)
    iso = FittingConfig(lobe_type="iso", select="bic", residual_rank=3)
    got = FitOptions.from_config(iso, max_evals=50)
    assert (got.isotropic, got.select, got.residual_rank, got.max_evals) == (True, "bic", 3, 50)


def test_cos_included_false_is_refused_at_load(tmp_path):
    for name, text, key in (("processing.toml", "cos_included = false\n", "cos_included"),
                            ("run.toml", "[processing]\ncos_included = false\n", "processing.cos_included")):
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(ConfigError) as e:
            load_toml(path, ProcessingConfig if name == "processing.toml" else RunConfig)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"{path}: {key}: false is not supported: ")
    with pytest.raises(ConfigError, match="ProcessingOptions: cos_included: "):
        ProcessingOptions(cos_included=False)


def test_process_refuses_a_bad_config_before_reading_the_session(tmp_path, capsys):
    bad = tmp_path / "p.toml"
    bad.write_text("tile = 2\n")
    rc = main(["process", str(tmp_path / "no-session"), "--out", str(tmp_path / "cube.zarr"), "--config", str(bad)])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and err.startswith(f"btfkit: error: {bad}: tile: ") and "\n" not in err
    assert not (tmp_path / "cube.zarr").exists()


def test_built_options_name_the_bad_field():
    with pytest.raises(FitError, match=r"^FitOptions: mode: .*\(got 'slow'\)$"):
        FitOptions(mode="slow")
    with pytest.raises(FitError, match="^FitOptions: n_lobes: "):
        FitOptions().replace(n_lobes=9)  # a changed copy is validated too
    with pytest.raises(FitError, match="^FitOptions: starts: "):
        FitOptions(starts=(((0.0, 0.0, 0.0), 10.0),))
    with pytest.raises(ConfigError, match="^ProcessingOptions: tile: "):
        ProcessingOptions(tile=2)
    with pytest.raises(ConfigError, match="^ProcessingOptions: tile: "):
        ProcessingOptions.from_config(ProcessingConfig(), tile=2)


@pytest.fixture(scope="module")
def small_cube(tmp_path_factory):
    from btfkit.fitting.synthetic import render_cube
    from btfkit.geometry import SampleGrid, bonn81
    from btfkit.rig.sim.material import default_material

    params, _ = default_material(SampleGrid(3, 3, 1e-4), seed=0)
    dirs = bonn81().vectors[::8]
    return render_cube(tmp_path_factory.mktemp("cube") / "cube.zarr", params, dirs, dirs, noise_rel=0.01, seed=1,
                       tile=3)


def test_fit_reads_its_config_and_the_command_line_wins(small_cube, tmp_path, capsys):
    import json

    from btfkit.store.fit import read_fit

    toml = tmp_path / "fit.toml"
    toml.write_text('mode = "fast"\nlobes = 0\nseed = 3\nresidual_rank = 1\n')
    out = tmp_path / "fit"
    assert main(["fit", str(small_cube.path), "--out", str(out), "--config", str(toml), "--seed", "5",
                 "--workers", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["out"] == str(out)
    opts = read_fit(out).attrs["options"]
    assert (opts["mode"], opts["n_lobes"], opts["seed"], opts["residual_rank"]) == ("fast", 0, 5, 1)

    toml.write_text("lobe = 2\n")
    assert main(["fit", str(small_cube.path), "--out", str(tmp_path / "f2"), "--config", str(toml)]) != 0
    err = capsys.readouterr().err.strip()
    assert err == f"btfkit: error: {toml}: lobe: unknown key (got 2)"
    toml.write_text('mode = "fast"\n')
    assert main(["fit", str(small_cube.path), "--out", str(tmp_path / "f3"), "--config", str(toml),
                 "--holdout", "1.5"]) != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("btfkit: error: --holdout: Input should be less than 1 (got 1.5)") and "\n" not in err
    assert not (tmp_path / "f2").exists() and not (tmp_path / "f3").exists()


def test_an_inconsistent_fit_config_names_the_file_or_the_option(tmp_path):
    toml = tmp_path / "fit.toml"
    toml.write_text('lobe_type = "auto"\n')
    parse = build_parser().parse_args
    # the file must be valid on its own (as `config check` judges it)
    with pytest.raises(ConfigError, match=f"^{toml}: \\(top level\\): lobe_type 'auto' needs select"):
        fit_config(parse(["fit", "c", "--out", "f", "--config", str(toml), "--select", "bic"]))
    toml.write_text('lobe_type = "auto"\nselect = "bic"\n')
    assert fit_config(parse(["fit", "c", "--out", "f", "--config", str(toml)])).lobe_type == "auto"
    with pytest.raises(ConfigError, match="^--lobe-type auto: needs --select"):
        fit_config(parse(["fit", "c", "--out", "f", "--lobe-type", "auto"]))
    toml.write_text('representation = "factorized"\n')
    with pytest.raises(ConfigError, match="^--select bic: per-texel lobe selection applies to --representation"):
        fit_config(parse(["fit", "c", "--out", "f", "--config", str(toml), "--select", "bic"]))
    toml.write_text('select = "bic"\n')
    with pytest.raises(ConfigError, match=f"^{toml}: select 'bic': per-texel lobe selection applies to "):
        fit_config(parse(["fit", "c", "--out", "f", "--config", str(toml), "--representation", "local"]))
