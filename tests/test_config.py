"""Tests of tools.config: one TOML file, every key defaulted, errors naming the file and the key."""
from __future__ import annotations

import math

import pytest

from firmware_py.cost import CostParams
from firmware_py.kinematics import GeometryParams
from firmware_py.model import ObjectParams
from firmware_py.platform import PlatformLimits
from tools.config import Config, ConfigError, config_from_dict, config_to_dict, load_config


def _toml(tmp_path, text, name="c.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_load():
    cfg = load_config(None)
    assert cfg == Config()
    assert cfg.model_params() == ObjectParams()  # h0 of the geometry is the model's h0
    assert cfg.cost == CostParams()
    assert cfg.platform.limits == PlatformLimits()
    assert cfg.platform.geometry == GeometryParams()
    assert cfg.simulation.dt_s == 0.005
    assert cfg.planner.washout.translational_hp_hz > 0
    cfg.geometry()  # builds


def test_empty_file_gives_defaults(tmp_path):
    assert load_config(_toml(tmp_path, "# nothing\n")) == Config()


def test_overrides_apply(tmp_path):
    path = _toml(tmp_path, """
[world]
g = 9.80665

[object]
dz = 0.08
b = 0.06
mu_s = 0.5

[platform]
leg_rate_max_m_s = 0.4

[platform.geometry]
h0_m = 0.42

[platform.limits]
theta2_max_rad = 0.3
stroke_max_m = 0.04

[cost]
c1 = 2
theta2_limit = 0.3

[planner.washout]
tilt_lp_hz = 2.5

[scenario.wave]
duration_s = 20
n_waves = 3

[scenario.horizontal]
a_peak_m_s2 = 3.0

[simulation]
dt_s = 0.01
""")
    cfg = load_config(path)
    m = cfg.model_params()
    assert m.g == 9.80665 and m.dz == 0.08 and m.b == 0.06 and m.mu_s == 0.5 and m.h0 == 0.42
    assert m.k2 == pytest.approx((0.06**2 + 0.16**2) / 12.0)  # cube formula from the new dz, b
    assert cfg.platform.leg_rate_max_m_s == 0.4
    assert cfg.platform.limits.theta2_max_rad == 0.3 and cfg.platform.limits.stroke_max_m == 0.04
    assert cfg.platform.limits.theta2_rate_max_rad_s == PlatformLimits().theta2_rate_max_rad_s  # untouched
    assert cfg.cost.c1 == 2.0 and isinstance(cfg.cost.c1, float) and cfg.cost.theta2_limit == 0.3
    assert cfg.cost.c2 == CostParams().c2
    assert cfg.planner.washout.tilt_lp_hz == 2.5
    assert cfg.scenario.wave.duration_s == 20.0 and cfg.scenario.wave.n_waves == 3
    assert cfg.scenario.horizontal.a_peak_m_s2 == 3.0
    assert cfg.simulation.dt_s == 0.01
    assert cfg.geometry().h0_m == 0.42
    # round trip through plain data
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_explicit_k2(tmp_path):
    cfg = load_config(_toml(tmp_path, "[object]\nk2 = 0.002\n"))
    assert cfg.model_params().k2 == 0.002


@pytest.mark.parametrize("text,key", [
    ("colour = 'red'\n", "colour"),
    ("[objekt]\ndz = 0.1\n", "objekt"),
    ("[object]\nheight = 0.1\n", "object.height"),
    ("[platform.geometry]\nradius = 0.1\n", "platform.geometry.radius"),
    ("[platform.limits]\ntheta_max = 0.1\n", "platform.limits.theta_max"),
    ("[planner.washout]\ncutoff = 1.0\n", "planner.washout.cutoff"),
    ("[planner.nosuch]\nx = 1\n", "planner.nosuch"),
    ("[scenario.wave]\nspeed = 1.0\n", "scenario.wave.speed"),
    ("[scenario.hills]\nx = 1\n", "scenario.hills"),
    ("[simulation]\nrate_hz = 100\n", "simulation.rate_hz"),
])
def test_unknown_key_is_named(tmp_path, text, key):
    path = _toml(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert f"unknown key '{key}'" in msg
    assert str(path) in msg


@pytest.mark.parametrize("text,key,expected", [
    ("[object]\ndz = '0.05'\n", "object.dz", "a number"),
    ("[object]\ndz = true\n", "object.dz", "a number"),
    ("[cost]\nc1 = false\n", "cost.c1", "a number"),
    ("[object]\nk2 = 'cube'\n", "object.k2", "a number"),
    ("[simulation]\ndt_s = [0.005]\n", "simulation.dt_s", "a number"),
    ("[scenario.wave]\nn_waves = 2.5\n", "scenario.wave.n_waves", "an integer"),
    ("[scenario.wave]\nn_waves = true\n", "scenario.wave.n_waves", "an integer"),
    ("object = 3\n", "object", "a table"),
    ("[planner]\nwashout = 1\n", "planner.washout", "a table"),
])
def test_wrong_type_names_the_key(tmp_path, text, key, expected):
    path = _toml(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert f"{key}:" in msg and expected in msg and str(path) in msg


def test_partial_nested_section_keeps_the_parents_own_defaults():
    """A nested section that gives one key keeps the other keys as the parent declares them, not
    as the nested class does: ``[planner.fmpa3.fmpa] tilt_jerk_max_rad_s3 = 200`` once reset the
    3DOF-FMPA's 30 / 60 ms look-ahead to FmpaParams' 1-DOF 0.13-0.21 s (HIL wave 0.031 -> 0.117)."""
    defaults = Config()
    cfg = config_from_dict({"planner": {"fmpa3": {"fmpa": {"tilt_jerk_max_rad_s3": 200.0}}}})
    assert cfg.planner.fmpa3.fmpa.tilt_jerk_max_rad_s3 == 200.0
    assert cfg.planner.fmpa3.fmpa.horizon_points_s == defaults.planner.fmpa3.fmpa.horizon_points_s == (0.03, 0.06)
    assert cfg.planner.fmpa3.low_hz == defaults.planner.fmpa3.low_hz
    cfg = config_from_dict({"scenario": {"brake-in-turn": {"turn": {"v_m_s": 1.5}}}})
    turn = cfg.scenario.brake_in_turn.turn
    assert turn.v_m_s == 1.5
    assert turn.turn_deg == defaults.scenario.brake_in_turn.turn.turn_deg == 180.0
    # a value the nested class refuses is still refused, named by its dotted key
    with pytest.raises(ConfigError, match="fmpa"):
        config_from_dict({"planner": {"fmpa3": {"fmpa": {"rate_filter_hz": -1.0}}}})


def test_integer_is_accepted_for_a_float():
    assert config_from_dict({"object": {"mu_s": 1}}).object.mu_s == 1.0


@pytest.mark.parametrize("text,names", [
    ("[object]\ndz = -0.01\n", ["object.dz"]),
    ("[object]\nb = 0\n", ["object.b"]),
    ("[object]\nmu_s = -1\n", ["object.mu_s"]),
    ("[world]\ng = 0\n", ["world.g"]),
    ("[cost]\nc3 = -1\n", ["cost.c3"]),
    ("[cost]\ntheta2_limit = 0\n", ["cost.theta2_limit"]),
    ("[platform.limits]\ntheta2_rate_max_rad_s = -1.5\n", ["platform.limits.theta2_rate_max_rad_s"]),
    ("[platform.geometry]\nleg_min_m = 0.6\n", ["platform.geometry", "leg_min_m"]),
    ("[platform.geometry]\nbase_half_angle_deg = 75\n", ["platform.geometry", "base_half_angle_deg"]),
    ("[platform]\nleg_rate_max_m_s = -1\n", ["platform.leg_rate_max_m_s"]),
    ("[planner.washout]\ntilt_lp_hz = 0\n", ["planner.washout.tilt_lp_hz"]),
    ("[scenario.horizontal]\na_peak_m_s2 = -4\n", ["scenario.horizontal.a_peak_m_s2"]),
    ("[scenario.wave]\nn_waves = 0\n", ["scenario.wave.n_waves"]),
    ("[simulation]\ndt_s = 1.0\n", ["simulation.dt_s"]),
    ("[simulation]\ndt_s = nan\n", ["simulation.dt_s"]),
    ("[firmware]\nimu_coast_s = 0.01\n", ["firmware.imu_coast_s", "imu_max_age_s"]),
    ("[firmware]\nimu_max_age_s = 0.2\n", ["firmware.imu_coast_s"]),
])
def test_bad_value_names_the_key(tmp_path, text, names):
    """Values the dataclasses' own validation refuses are ConfigErrors at load time (not later, in
    the middle of a run), naming the file and the key."""
    path = _toml(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg
    for name in names:
        assert name in msg


def test_unreadable_file_names_the_file(tmp_path):
    missing = tmp_path / "missing.toml"
    with pytest.raises(ConfigError, match="cannot read") as info:
        load_config(missing)
    assert str(missing) in str(info.value)
    with pytest.raises(ConfigError, match="cannot read") as info:
        load_config(tmp_path)  # a directory
    assert str(tmp_path) in str(info.value)


@pytest.mark.parametrize("text", ["[object\ndz = 1\n", "dz = \n", "[object]\ndz = 1\ndz = 2\n", b"a = '\xff'\n"])
def test_invalid_toml_names_the_file(tmp_path, text):
    path = tmp_path / "broken.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value)
    assert "TOML" in str(info.value)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)
    assert math.isfinite(Config().platform.leg_rate_max_m_s)


@pytest.mark.parametrize("value, ok", [(1, True), (0.5, True), (-2.0, True), (True, False), (False, False),
                                       (float("nan"), False), (float("inf"), False), (None, False),
                                       ("1.0", False), ([1.0], False)])
def test_is_finite_real_takes_finite_numbers_and_nothing_else(value, ok):
    """The one predicate the parameter classes' checks share (a TOML true is no number)."""
    from firmware_py.checks import is_finite_real
    assert is_finite_real(value) is ok
