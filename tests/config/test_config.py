import pytest

from btfkit.config import RigConfig, SessionPlan, default_rig, load_toml, parse_toml
from btfkit.errors import ConfigError


def test_default_rig_is_valid_and_consistent():
    rig = default_rig()
    assert len(rig.cameras) >= 3 and len(rig.lights) >= 6
    assert len({c.serial for c in rig.cameras}) == len(rig.cameras)
    # every camera and light sits above the sample plane, looking at it
    for c in rig.cameras:
        assert c.pose.position[2] > 0
    for l in rig.lights:
        assert l.position[2] > 0


def _rig_text(**over):
    camera = over.get("camera", 'id = "c0"\nserial = "S1"\npose = { position = [0, 0, 0.5] }\nintrinsics = { width = 64, height = 48, focal_px = 100 }')
    return f"""
[sample]
rows = 4
cols = 4
pitch_m = 0.001

[[cameras]]
{camera}

[[lights]]
id = "L0"
channel = 0
position = [0, 0.1, 0.5]
"""


def test_minimal_rig_parses():
    rig = parse_toml(_rig_text(), RigConfig, "rig.toml")
    assert rig.cameras[0].intrinsics.dist == (0, 0, 0, 0, 0)


@pytest.mark.parametrize(
    "camera, expected",
    [
        ('id = "c0"\npose = { position = [0, 0, 0.5] }\nintrinsics = { width = 64, height = 48, focal_px = 100 }', "cameras[0].serial: required key is missing"),
        ('id = "c0"\nserial = "S"\npose = { position = [0, 0, 0.5] }\nintrinsics = { width = 64, height = 48, focal_px = -1 }', "cameras[0].intrinsics.focal_px"),
        ('id = "c0"\nserial = "S"\nserail = "x"\npose = { position = [0, 0, 0.5] }\nintrinsics = { width = 64, height = 48, focal_px = 1 }', "cameras[0].serail: unknown key"),
        ('id = "c0"\nserial = "S"\npose = { position = [0, 0] }\nintrinsics = { width = 64, height = 48, focal_px = 1 }', "cameras[0].pose.position"),
        ('id = "c0"\nserial = "S"\npose = { position = [0, 0, 0.5] }\nintrinsics = { width = 64, height = 48, focal_px = 1, dist = [1, 2, 3] }', "cameras[0].intrinsics.dist"),
    ],
)
def test_bad_rig_names_file_and_key(tmp_path, camera, expected):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text(camera=camera))
    with pytest.raises(ConfigError) as e:
        load_toml(p, RigConfig)
    msg = str(e.value)
    assert msg.startswith(str(p) + ": ")
    assert expected in msg
    assert "\n" not in msg


def test_duplicate_ids_and_channels_rejected():
    text = _rig_text() + '\n[[lights]]\nid = "L1"\nchannel = 0\nposition = [0, 0.1, 0.5]\n'
    with pytest.raises(ConfigError, match="duplicate light channel 0"):
        parse_toml(text, RigConfig, "rig.toml")


def test_toml_syntax_error_and_missing_file(tmp_path):
    p = tmp_path / "plan.toml"
    p.write_text('sample_id = "x"\nexposure = {mode = }\nnotes = ""\n')
    with pytest.raises(ConfigError, match=r"plan\.toml: not valid TOML: .*line 2"):
        load_toml(p, SessionPlan)
    with pytest.raises(ConfigError, match="no such file"):
        load_toml(tmp_path / "absent.toml", SessionPlan)


def test_plan_validation():
    plan = parse_toml('sample_id = "wool"\n[exposure]\nmode = "fixed"\nbrackets_s = [0.1, 0.01]\n', SessionPlan)
    assert plan.exposure.brackets_s == [0.1, 0.01]
    with pytest.raises(ConfigError, match=r"exposure\.brackets_s\[1\]"):
        parse_toml('sample_id = "wool"\n[exposure]\nbrackets_s = [0.1, 0]\n', SessionPlan, "plan.toml")
    with pytest.raises(ConfigError, match=r"exposure\.mode"):
        parse_toml('sample_id = "wool"\n[exposure]\nmode = "bracketed"\n', SessionPlan, "plan.toml")


def test_dump_toml_round_trips_every_model():
    from btfkit.config import FaultPolicy, SessionPlan, default_rig
    from btfkit.config.loading import dump_toml, parse_toml
    from btfkit.config.models import RigConfig

    rig = default_rig()
    assert parse_toml(dump_toml(rig), RigConfig) == rig
    plan = SessionPlan(sample_id='odd "name" \\ ü', lights=["L00"], faults=FaultPolicy(pair_retries=4))
    assert parse_toml(dump_toml(plan), SessionPlan) == plan
