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
        ("vehicle.mass_kg=-1", ["vehicle.mass_kg", "-1", "greater than or equal to 0.1"]),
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


def _numeric_fields(model: type, prefix: str = "") -> list[tuple[str, bool]]:
    """Every number a user can set: (dotted name, is a list of numbers)."""
    from pydantic import BaseModel

    out: list[tuple[str, bool]] = []
    for name, info in model.model_fields.items():
        ann = info.annotation
        dotted = f"{prefix}{name}"
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.extend(_numeric_fields(ann, dotted + "."))
        elif ann in (float, int) or ("float" in str(ann) and "list" not in str(ann)):
            out.append((dotted, False))
        elif "list[" in str(ann) and ("float" in str(ann) or "int" in str(ann)):
            out.append((dotted, True))
    return out


NUMERIC_FIELDS = _numeric_fields(__import__("flowdrone_app.config.models", fromlist=["x"]).FlowdroneConfig)


def test_the_walk_finds_the_numbers():
    names = {n for n, _ in NUMERIC_FIELDS}
    assert {"link.stall_margin_s", "envelope.GF_MAX_HOR_DIST", "mission.setpoint_enu_m", "sim.seed"} <= names
    assert len(names) > 90


@pytest.mark.parametrize(("field", "is_list"), NUMERIC_FIELDS, ids=[n for n, _ in NUMERIC_FIELDS])
def test_every_number_is_finite_and_bounded(field, is_list):
    """No setting takes NaN, an infinity or an absurd magnitude: each is refused naming the field."""
    cfg = load_config()
    section, _, key = field.rpartition(".")
    current = cfg
    for part in section.split(".") if section else []:
        current = getattr(current, part)
    default = getattr(current, key)
    for bad in ("nan", "inf", "-inf", "1e30", "-1e30"):
        value = f"[{', '.join([bad] * len(default))}]" if is_list else bad
        with pytest.raises(ConfigError) as info:
            load_config(overrides=[f"{field}={value}"])
        assert field in str(info.value), (field, bad, str(info.value))


@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("link.stall_margin_s=inf", "finite"),  # the watchdog cannot be switched off
        ("link.stall_margin_s=5", "less than or equal to 1"),
        ("link.link_lost_s=60", "less than or equal to 5"),
        ("envelope.GF_MAX_HOR_DIST=0", "greater than or equal to 0.5"),  # PX4's 0 = off is refused
        ("envelope.FDE_POS_ERR=3.5", "at least 2 m below GF_MAX_HOR_DIST"),
        ("envelope.FDE_POS_ERR=9", "less than or equal to 5"),
        ("envelope.FDE_TILT=70", "less than or equal to 55"),
        ("envelope.FD_FAIL_R=50", "below FD_FAIL_R"),  # FDE_TILT 50 is not below it
        ("mission.setpoint_enu_m=[0, 0, 0.1]", "must be between"),  # below the floor
        ("mission.setpoint_enu_m=[0, 0, 40]", "must be between"),  # above the vertical fence
        ("sim.control_rate_hz=0.001", "greater than or equal to 10"),
        ("mission.gust_time_s=1e9", "less than or equal to 600"),
        ("controller.MPC_TILTMAX_AIR=70", "FD_FAIL_R"),
    ],
)
def test_safety_settings_cannot_switch_a_protection_off(override, expect):
    with pytest.raises(ConfigError, match=expect):
        load_config(overrides=[override])


def test_a_mission_lasts_at_least_a_second():
    with pytest.raises(ConfigError, match="at least 1 s"):
        load_config(overrides=["mission.calm_time_s=0", "mission.gust_time_s=0.5"])


def test_the_controller_profile_is_px4_or_paper():
    assert load_config().controller.profile == "px4"
    assert load_config(overrides=["controller.profile=paper"]).controller.profile == "paper"
    with pytest.raises(ConfigError, match=r"controller\.profile = 'bogus'"):
        load_config(overrides=["controller.profile=bogus"])
