"""Non-finite and out-of-range values are refused when a config is loaded,
with one line naming the file and the key (not later, as a crash or a hang)."""

import pytest

from btfkit.cli.main import main
from btfkit.config import ProcessingConfig, RigConfig, SessionPlan, default_rig, load_toml, parse_toml
from btfkit.config.loading import dump_toml
from btfkit.errors import ConfigError


def _rig_with(section_edit) -> str:
    """The embedded rig as TOML with one value replaced (``section_edit(text) -> text``)."""
    return section_edit(dump_toml(default_rig()))


def _replace_first(old, new):
    def edit(text):
        assert old in text, old
        return text.replace(old, new, 1)
    return edit


RIG_CASES = [
    # (what to replace, with what, the key the message must name)
    ("position = [0.0, 0.0, 0.6]", "position = [0.0, nan, 0.6]", "cameras[0].pose.position[1]"),
    ("position = [0.0, 0.0, 0.6]", "position = [0.0, 0.0, inf]", "cameras[0].pose.position[2]"),
    ("focal_px = 4800.0", "focal_px = inf", "cameras[0].intrinsics.focal_px"),
    ("cx = 316.5", "cx = nan", "cameras[0].intrinsics.cx"),
    ("dist = [-0.04,", "dist = [-inf,", "cameras[0].intrinsics.dist[0]"),
    ("sensitivity = [4000000.0,", "sensitivity = [-4000000.0,", "sim.sensor.sensitivity"),
    ("sensitivity = [4000000.0,", "sensitivity = [inf,", "sim.sensor.sensitivity[0]"),
    ("timeout_s = 1.0", "timeout_s = inf", "light_controller.timeout_s"),
    ("timeout_s = 1.0", "timeout_s = 1e30", "light_controller.timeout_s"),
    ("pitch_m = 0.0005", "pitch_m = nan", "sample.pitch_m"),
]


@pytest.mark.parametrize("old, new, key", RIG_CASES)
def test_rig_non_finite_or_absurd_values_name_the_key(tmp_path, old, new, key):
    path = tmp_path / "rig.toml"
    path.write_text(_rig_with(_replace_first(old, new)))
    with pytest.raises(ConfigError) as e:
        load_toml(path, RigConfig)
    msg = str(e.value)
    assert msg.startswith(f"{path}: {key}")
    assert "\n" not in msg


PLAN_CASES = [
    ('[exposure]\nmode = "fixed"\nbrackets_s = [1e30]\n', "exposure.brackets_s[0]"),
    ('[exposure]\nmode = "fixed"\nbrackets_s = [nan]\n', "exposure.brackets_s[0]"),
    ('[exposure]\nbrackets_s = [0.01]\nstep_stops = inf\n', "exposure.step_stops"),
    ('[exposure]\niso = 1000000\n', "exposure.iso"),
    ("[faults]\ncapture_timeout_s = inf\n", "faults.capture_timeout_s"),
    ("[faults]\noperation_timeout_s = nan\n", "faults.operation_timeout_s"),
    ("[faults]\nreconnect_backoff_s = 1e300\n", "faults.reconnect_backoff_s"),
]


@pytest.mark.parametrize("body, key", PLAN_CASES)
def test_plan_absurd_values_refused(body, key):
    with pytest.raises(ConfigError) as e:
        parse_toml('sample_id = "x"\n' + body, SessionPlan, "plan.toml")
    assert str(e.value).startswith(f"plan.toml: {key}")


@pytest.mark.parametrize("body, key", [
    ("reference_iso = inf\n", "reference_iso"),
    ("colour_matrix = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]\n", "colour_matrix"),
    ("colour_matrix = [[1, 0, 0], [1, 0, 0], [0, 0, 1]]\n", "colour_matrix"),
    ("colour_matrix = [[1, 0, 0], [0, nan, 0], [0, 0, 1]]\n", "colour_matrix"),
    ("exposure_ratio_tolerance = nan\n", "exposure_ratio_tolerance"),
])
def test_processing_absurd_values_refused(body, key):
    with pytest.raises(ConfigError) as e:
        parse_toml(body, ProcessingConfig, "processing.toml")
    assert str(e.value).startswith(f"processing.toml: {key}")


def test_an_invertible_colour_matrix_is_kept():
    cfg = parse_toml("colour_matrix = [[0.4, 0.35, 0.18], [0.21, 0.72, 0.07], [0.02, 0.12, 0.95]]\n",
                     ProcessingConfig)
    assert cfg.colour_matrix[1][1] == 0.72


def test_config_check_cli_refuses_nan_with_one_line(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text(_rig_with(_replace_first("focal_px = 4800.0", "focal_px = nan")))
    assert main(["config", "check", str(path)]) != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("btfkit: error: ") and "cameras[0].intrinsics.focal_px" in err
    assert "\n" not in err and "Traceback" not in err


def test_config_check_cli_refuses_huge_exposure(tmp_path, capsys):
    path = tmp_path / "plan.toml"
    path.write_text('sample_id = "x"\n[exposure]\nmode = "fixed"\nbrackets_s = [1e30]\n')
    assert main(["config", "check", "--kind", "plan", str(path)]) != 0
    assert "exposure.brackets_s[0]" in capsys.readouterr().err


def test_a_huge_wrong_value_is_shown_shortened():
    with pytest.raises(ConfigError) as e:
        parse_toml('sample_id = "x"\n[exposure]\nmode = "' + "z" * 100_000 + '"\n', SessionPlan, "plan.toml")
    assert str(e.value).startswith("plan.toml: exposure.mode") and len(str(e.value)) < 400
