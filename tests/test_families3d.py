"""The 3-D scenario families (turn:SEED, sill-left:SEED, sill-right:SEED) and the four-wheel
floor model they share with the planar floor families (hil/families.py, hil/scenarios3d.py)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.families import (FAMILY3D_NAMES, FamilyParams, SillParams, family_table, four_wheel_motion,
                          is_family3d, make_family, parse_family_spec)
from hil.scenarios3d import (FloorDrive3D, Scenario3DParams, TurnFamily, TurnFamilyParams, is_scenario3d,
                             load_scenario3d)
from hil.vehicle import ScenarioError, ScenarioParams, load_scenario
from tools.cli import main
from tools.config import ConfigError, config_from_dict


def test_the_same_profile_under_both_sides_is_the_planar_motion_bit_for_bit():
    """four_wheel_motion with equal sides: roll 0 and the planar heave / pitch formulas exactly
    (the planar floor families keep their trajectories)."""
    rng = np.random.default_rng(2)
    front, rear = tuple(rng.normal(size=(3, 50))), tuple(rng.normal(size=(3, 50)))
    v, wb = 1.3, 0.8
    heave, pitch, roll = four_wheel_motion(v, wb, 0.6, front, front, rear, rear)
    (zf, zf1, zf2), (zr, zr1, zr2) = front, rear
    assert np.array_equal(heave[0], 0.5 * (zf + zr)) and np.array_equal(heave[1], 0.5 * v * (zf1 + zr1))
    assert np.array_equal(heave[2], 0.5 * v * v * (zf2 + zr2))
    u, ud, udd = (zf - zr) / wb, v * (zf1 - zr1) / wb, v * v * (zf2 - zr2) / wb
    s = 1.0 + u * u
    assert np.array_equal(pitch[0], np.arctan(u)) and np.array_equal(pitch[1], ud / s)
    assert np.array_equal(pitch[2], udd / s - 2.0 * u * ud * ud / (s * s))
    assert all(np.all(r == 0.0) for r in roll)


def test_one_sided_sill_is_the_sill_familys_bumps_under_one_side():
    """sill-left:N has sill:N's bumps; its heave is half the planar one (one side lifted), its
    roll is atan((z_left - z_right) / track) (one axle on top: h / (2 track)), sill-right mirrors it."""
    p = SillParams(height_m=0.01, length_m=0.3, top_m=0.1, spread=0.0, speed_m_s=0.5, duration_s=8.0, track_m=0.5)
    planar_params = ScenarioParams(sill=p)
    planar = load_scenario("sill:4", planar_params)
    left = load_scenario3d("sill-left:4", planar_params=planar_params)
    right = load_scenario3d("sill-right:4", planar_params=planar_params)
    assert isinstance(left, FloorDrive3D) and left.name == "sill-left:4"
    assert left.drive.bumps == planar.bumps and left.params()["side"] == "left"
    t = np.linspace(0.0, 8.0, 16001)
    m2, ml, mr = planar.sample(t), left.sample(t), right.sample(t)
    assert np.array_equal(ml.q[:, 2], 0.5 * m2.q[:, 1]) and np.array_equal(ml.qdd[:, 2], 0.5 * m2.qdd[:, 1])
    np.testing.assert_allclose(ml.q[:, 3], np.arctan(0.5 * np.tan(m2.q[:, 2])), atol=1e-15)
    # one axle's wheel on top (the bump is shorter than the wheelbase: never both)
    assert ml.q[:, 4].max() == pytest.approx(math.atan(0.005 / 0.5), abs=1e-9)
    for a, b in zip(ml, mr):
        assert np.array_equal(a[:, 4], -b[:, 4]) and np.array_equal(a[:, :4], b[:, :4])
    assert np.all(ml.q[:, [0, 5]] == 0.0) and np.all(ml.qd[:, 1] == 0.5)


@pytest.mark.parametrize("spec", ["turn:0", "turn:7", "sill-left:2", "sill-right:5"])
def test_3d_families_are_c2_and_deterministic(spec):
    """Same spec, same trajectory; derivatives agree with central differences; starts straight
    and level heading +y."""
    sc = load_scenario3d(spec)
    t = np.arange(sc.t_start_s + 1e-3, sc.t_end_s - 1e-3, 0.004)
    a, b = sc.sample(t), load_scenario3d(spec).sample(t)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    h = 1e-5
    before, after = sc.sample(t - h), sc.sample(t + h)
    scale_v = np.max(np.abs(a.qd), axis=0) + 1e-9
    scale_a = np.max(np.abs(a.qdd), axis=0) + 1e-9
    assert np.all(np.max(np.abs((after.q - before.q) / (2 * h) - a.qd), axis=0) <= 1e-3 * scale_v + 1e-9)
    assert np.all(np.max(np.abs((after.qd - before.qd) / (2 * h) - a.qdd), axis=0) <= 2e-3 * scale_a + 1e-9)
    start = sc.sample(np.array([sc.t_start_s]))
    assert np.allclose(start.q[0, 2:], 0.0) and np.allclose(start.qdd[0], 0.0)


def test_turn_family_draws_speed_radius_and_direction_within_the_table():
    p = TurnFamilyParams()
    draws = [TurnFamily(p, seed) for seed in range(40)]
    v = np.array([d.params()["v_m_s_drawn"] for d in draws])
    radius = np.array([d.params()["radius_m_drawn"] for d in draws])
    a_lat = v**2 / radius
    assert np.all((v >= p.v_min_m_s) & (v <= p.v_max_m_s)) and np.ptp(v) > 1.0
    assert np.all((radius >= p.radius_min_m) & (radius <= p.radius_max_m)) and np.ptp(radius) > 2.0
    assert np.all(a_lat <= p.a_lat_max_m_s2 + 1e-12) and a_lat.max() > 2.0
    assert {d.params()["direction_drawn"] for d in draws} == {"left", "right"}
    assert len({d.name for d in draws}) == 40
    # the drawn turn: lateral acceleration v^2 / R on the arc, heading change turn_deg
    d = draws[3]
    t = np.linspace(0.0, d.t_end_s, 4001)
    m = d.sample(t)
    assert abs(m.q[-1, 5]) == pytest.approx(math.radians(p.turn_deg), abs=1e-9)
    acc = np.hypot(m.qdd[:, 0], m.qdd[:, 1])
    assert acc.max() == pytest.approx(a_lat[3], rel=1e-6)


def test_turn_family_direction_and_clothoid_limits():
    left = TurnFamily(TurnFamilyParams(direction="left"), 3)
    right = TurnFamily(TurnFamilyParams(direction="right"), 3)
    assert left.params()["v_m_s_drawn"] == right.params()["v_m_s_drawn"]  # the same draws
    t = np.linspace(0.0, left.t_end_s, 500)
    assert np.allclose(left.sample(t).q[:, 5], -right.sample(t).q[:, 5])
    # a 20 deg turn at a small radius: the clothoids are shortened to fit
    short = TurnFamily(TurnFamilyParams(turn_deg=20.0, radius_min_m=1.0, radius_max_m=1.0, v_min_m_s=2.0,
                                        v_max_m_s=2.0, a_lat_max_m_s2=10.0), 0)
    assert short.params()["clothoid_s_used"] < 0.5


def test_specs_loaders_and_tables():
    assert parse_family_spec("sill-left:12") == ("sill-left", 12) and parse_family_spec("turn:3") == ("turn", 3)
    assert all(is_family3d(f"{n}:1") for n in FAMILY3D_NAMES) and not is_family3d("sill:1")
    assert is_scenario3d("turn:2") and is_scenario3d("sill-right:0") and not is_scenario3d("rough:2")
    assert [family_table(n) for n in ("turn", "sill-left", "sill-right", "rough")] == \
        ["turn_family", "sill", "sill", "rough"]
    with pytest.raises(ScenarioError, match="3-D family.*3-D path"):
        load_scenario("turn:3")
    with pytest.raises(ScenarioError, match="3-D family"):
        make_family("sill-left", 1, FamilyParams())
    with pytest.raises(ScenarioError, match="seed must be an integer"):
        load_scenario3d("turn:x")
    with pytest.raises(ScenarioError, match="unknown scenario family 'sill-up'"):
        load_scenario3d("sill-up:1")


def test_the_families_tables_come_from_the_configuration():
    cfg = config_from_dict({"scenario": {"turn-family": {"v_min_m_s": 1.0, "v_max_m_s": 1.0, "direction": "right"},
                                         "sill": {"track_m": 0.4, "spread": 0.0}}})
    turn = load_scenario3d("turn:2", cfg.scenario.scenarios3d(), cfg.scenario)
    assert turn.params()["v_m_s_drawn"] == 1.0 and turn.params()["direction_drawn"] == "right"
    sill = load_scenario3d("sill-left:2", cfg.scenario.scenarios3d(), cfg.scenario)
    assert sill.drive.track_m == 0.4
    for bad, key in (({"turn-family": {"direction": "up"}}, "scenario.turn-family.direction"),
                     ({"turn-family": {"v_max_m_s": 0.5}}, "scenario.turn-family.v_max_m_s"),
                     ({"turn-family": {"radius": 2.0}}, "turn_family.radius"),
                     ({"sill": {"track_m": 0.0}}, "scenario.sill.track_m")):
        with pytest.raises(ConfigError, match=key):
            config_from_dict({"scenario": bad})


def test_cli_simulates_a_3d_family_through_the_3d_path(tmp_path):
    out = tmp_path / "o"
    assert main(["simulate", "--scenario", "turn:3", "--planner", "fmpa3", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"] == "3-D" and summary["scenario"] == "turn:3" and summary["planner"] == "fmpa3d"
    assert summary["scenario_params"]["seed"] == 3 and summary["scenario_params"]["family"] == "turn"
    assert (out / "plot.png").stat().st_size > 10_000
