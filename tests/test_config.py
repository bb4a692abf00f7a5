import pytest

from flowdrone_app.config import ConfigError, load_config
from flowdrone_app.config.loader import parse_override


def test_defaults_are_the_papers(cfg):
    assert cfg.sim.physics_rate_hz == 240 and cfg.sim.control_rate_hz == 40
    assert cfg.mission.setpoint_enu_m == [0.0, 0.0, 1.0]
    assert cfg.mission.calm_time_s == 12 and cfg.mission.gust_time_s == 18 and cfg.mission.peak_speed_m_s == 5
    assert cfg.controller.MC_ROLL_P == 6.5 and cfg.controller.MPC_XY_VEL_D_ACC == 0.01  # authors' X500
    assert 0.3 < cfg.vehicle.hover_thrust < 0.7


def test_px4_defaults_profile():
    cfg = load_config(["px4-defaults"])
    assert cfg.controller.MPC_XY_VEL_D_ACC == 0.2 and cfg.controller.MPC_TILTMAX_AIR == 45


def test_override_and_file(tmp_path):
    f = tmp_path / "heavy.toml"
    f.write_text("[vehicle]\nmass_kg = 2.0\n")
    cfg = load_config([f], ["mission.direction_deg=90", "sim.seed=7"])
    assert cfg.vehicle.mass_kg == 2.0 and cfg.mission.direction_deg == 90 and cfg.sim.seed == 7


@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("vehicle.mass_kg=-1", ["vehicle.mass_kg", "-1", "greater than 0"]),
        ("vehicle.mass_kg=heavy", ["vehicle.mass_kg", "heavy"]),
        ("controller.MC_YAW_WEIGHT=2", ["controller.MC_YAW_WEIGHT", "2"]),
        ("sim.bogus=1", ["sim.bogus", "unknown field"]),
        ("sim.physics_rate_hz=250", ["physics_rate_hz", "whole multiple"]),
        ("vehicle.mass_kg=10", ["cannot lift"]),
    ],
)
def test_invalid_values_name_field_value_and_why(override, expect):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    msg = str(info.value)
    assert f"--set {override}" in msg or "invalid configuration" in msg
    for part in expect:
        assert part in msg


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config([tmp_path / "missing.toml"])
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nmass_kg = 1")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_config([bad])
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[vehicle]\nmass_kg = 0\n")
    with pytest.raises(ConfigError, match=r"wrong.toml: vehicle.mass_kg = 0"):
        load_config([wrong])


def test_parse_override():
    assert parse_override("a.b.c=1.5") == {"a": {"b": {"c": 1.5}}}
    assert parse_override("a=[1, 2]") == {"a": [1, 2]}
    assert parse_override("a=word") == {"a": "word"}
    with pytest.raises(ConfigError):
        parse_override("novalue")
