"""Tests of hil/scenarios3d.py: the 3-D scenarios and 6-DOF trajectory files."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.model3d import Motion6, Object3DParams, contact_world3
from hil.scenarios3d import (
    SCENARIO3D_NAMES,
    BrakeInTurnParams,
    BrakeInTurnScenario,
    CsvTrajectory3D,
    LaneChangeParams,
    LaneChangeScenario,
    PlanarAs3D,
    Scenario3DParams,
    SideSillParams,
    SideSillScenario,
    SlalomParams,
    SlalomScenario,
    TurnParams,
    TurnScenario,
    load_scenario3d,
)
from hil.vehicle import CsvTrajectory, HorizontalScenario, ScenarioError

SCENARIOS = {name: load_scenario3d(name) for name in SCENARIO3D_NAMES}
RIGHT = {
    "turn": TurnScenario(TurnParams(direction="right")),
    "lane-change": LaneChangeScenario(LaneChangeParams(direction="right")),
    "side-sill": SideSillScenario(SideSillParams(side="right")),
    "side-sill-sin4": SideSillScenario(SideSillParams(side="right", profile="sin4")),
}


def _lateral_forward(m: Motion6):
    """Acceleration in the vehicle's heading frame: (lateral to the right, forward)."""
    psi = m.q[..., 5]
    ax, ay = m.qdd[..., 0], m.qdd[..., 1]
    return ax * np.cos(psi) + ay * np.sin(psi), -ax * np.sin(psi) + ay * np.cos(psi)


@pytest.mark.parametrize("name", list(SCENARIOS) + [f"{n} (right)" for n in RIGHT])
def test_derivatives_and_rates_are_consistent_with_finite_differences(name):
    sc = SCENARIOS.get(name) or RIGHT[name.split(" ")[0]]
    if name.startswith("side-sill-sin4"):  # curvature continuous: no step in the acceleration
        fine = np.linspace(0.9, 3.0, 20001)
        acc = sc.sample(fine).qdd
        assert np.max(np.abs(np.diff(acc, axis=0))) < 0.02  # sin2: a 2.3 rad/s^2 step
    rng = np.random.default_rng(5)
    h = 1e-5
    t = np.sort(rng.uniform(sc.t_start_s + 0.01, sc.t_end_s - 0.01, 400))
    m = sc.sample(t)
    before, after = sc.sample(t - h), sc.sample(t + h)
    np.testing.assert_allclose((after.q - before.q) / (2 * h), m.qd, atol=1e-5)
    np.testing.assert_allclose((after.qd - before.qd) / (2 * h), m.qdd, atol=1e-3)
    s, s_minus, s_plus = sc.state(t), sc.state(t - h), sc.state(t + h)
    d_rot = (s_plus.rotation - s_minus.rotation) / (2 * h)
    skew = np.einsum("nji,njk->nik", s.rotation, d_rot)
    np.testing.assert_allclose(np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], -1), s.omega_body, atol=1e-6)
    np.testing.assert_allclose((s_plus.omega_body - s_minus.omega_body) / (2 * h), s.alpha_body, atol=1e-3)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", s.rotation, s.omega_body), s.omega_world, atol=1e-12)
    np.testing.assert_allclose((s_plus.omega_world - s_minus.omega_world) / (2 * h), s.alpha_world, atol=1e-3)


def test_turn_is_a_clothoid_arc_clothoid_at_the_set_lateral_acceleration():
    p = TurnParams()
    sc = SCENARIOS["turn"]
    t = np.arange(0.0, sc.t_end_s, 0.001)
    m = sc.sample(t)
    lateral, forward = _lateral_forward(m)
    speed = np.hypot(m.qd[:, 0], m.qd[:, 1])
    np.testing.assert_allclose(speed, p.v_m_s, atol=1e-9)
    np.testing.assert_allclose(forward, 0.0, atol=1e-9)
    # turning left: the acceleration points left (-x of the vehicle), peaks at a_lat on the arc
    assert lateral.min() == pytest.approx(-p.a_lat_m_s2, rel=1e-9) and lateral.max() <= 1e-9
    arc = np.abs(lateral + p.a_lat_m_s2) < 1e-9
    np.testing.assert_allclose(m.qd[arc, 5], p.a_lat_m_s2 / p.v_m_s, rtol=1e-9)  # yaw rate v kappa
    # clothoids: the lateral acceleration ramps linearly over clothoid_s (finite jerk)
    jerk = np.diff(lateral) / 0.001
    assert np.max(np.abs(jerk)) == pytest.approx(p.a_lat_m_s2 / p.clothoid_s, rel=1e-3)
    assert m.q[-1, 5] == pytest.approx(math.radians(p.turn_deg), rel=1e-9)
    # the flat tray needs a_lat / g, as the issue says (about 0.31)
    c = contact_world3(m, Motion6.zeros(t.shape), Object3DParams())
    assert float(c.mu.max()) == pytest.approx(p.a_lat_m_s2 / 9.81, rel=1e-6)


def test_right_hand_versions_mirror_the_left():
    t = np.linspace(0.0, 3.0, 301)
    for name, right in RIGHT.items():
        base = SideSillScenario(SideSillParams(profile="sin4")) if name == "side-sill-sin4" else SCENARIOS[name]
        left, mirrored = base.sample(t), right.sample(t)
        mirror = np.array([-1, 1, 1, 1, -1, -1])  # x, ry, rz change sign
        np.testing.assert_allclose(mirrored.q, left.q * mirror, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(mirrored.qdd, left.qdd * mirror, atol=1e-9, err_msg=name)


def test_lane_change_and_slalom_return_to_the_heading_they_started_with():
    p = LaneChangeParams()
    end = SCENARIOS["lane-change"].sample(np.array([SCENARIOS["lane-change"].t_end_s]))
    assert end.q[0, 5] == pytest.approx(0.0, abs=1e-12)
    assert -end.q[0, 0] == pytest.approx(p.offset_m, rel=0.05)  # to the left, small-angle formula
    slalom = SCENARIOS["slalom"]
    t = np.arange(0.0, slalom.t_end_s, 0.002)
    m = slalom.sample(t)
    assert m.q[-1, 5] == pytest.approx(0.0, abs=1e-12) and m.q[-1, 0] == pytest.approx(0.0, abs=1e-6)
    assert m.q[:, 5].max() == pytest.approx(-m.q[:, 5].min(), rel=1e-3)  # heading swings symmetrically
    lateral, _ = _lateral_forward(m)
    assert np.abs(lateral).max() == pytest.approx(SlalomParams().a_lat_peak_m_s2, rel=1e-4)


def test_side_sill_rolls_and_pitches_by_the_wheel_heights():
    p = SideSillParams()
    sc, right = SCENARIOS["side-sill"], RIGHT["side-sill"]
    t_top = p.lead_in_s + 0.5 * p.length_m / p.v_m_s  # the front left wheel on the sill's top
    q = sc.sample(np.array([t_top])).q[0]
    assert q[4] == pytest.approx(math.atan((p.height_m / 2) / p.track_m), rel=1e-9)   # roll: left up
    assert q[3] == pytest.approx(math.atan((p.height_m / 2) / p.wheelbase_m), rel=1e-9)  # nose up
    assert q[2] == pytest.approx(p.height_m / 4, rel=1e-9)
    assert right.sample(np.array([t_top])).q[0, 4] == pytest.approx(-q[4])
    t_rear = t_top + p.wheelbase_m / p.v_m_s  # now the rear left wheel: nose down, still rolled
    q = sc.sample(np.array([t_rear])).q[0]
    assert q[3] == pytest.approx(-math.atan((p.height_m / 2) / p.wheelbase_m), rel=1e-9)
    assert q[4] == pytest.approx(math.atan((p.height_m / 2) / p.track_m), rel=1e-9)
    assert np.all(sc.sample(np.array([0.0, sc.t_end_s])).q[:, 2:5] == 0.0)


def test_brake_in_turn_brakes_on_the_arc_and_the_cone_adds_both():
    p = BrakeInTurnParams()
    sc = SCENARIOS["brake-in-turn"]
    t = np.arange(0.0, sc.t_end_s, 0.001)
    m = sc.sample(t)
    speed = np.hypot(m.qd[:, 0], m.qd[:, 1])
    assert speed[-1] == pytest.approx(p.turn.v_m_s - p.brake_peak_m_s2 * p.brake_s / 2, rel=1e-9)
    lateral, forward = _lateral_forward(m)
    assert forward.min() == pytest.approx(-p.brake_peak_m_s2, rel=1e-4)
    braking = forward < -0.1
    assert np.all(np.abs(lateral[braking]) > 0.3)  # braking happens in the turn
    c = contact_world3(m, Motion6.zeros(t.shape), Object3DParams())
    assert float(c.mu.max()) > p.turn.a_lat_m_s2 / 9.81 * 1.05
    assert m.q[-1, 5] == pytest.approx(math.pi, rel=1e-9)


@pytest.mark.parametrize("build, key", [
    (lambda: TurnScenario(TurnParams(v_m_s=0.0)), "scenario.turn.v_m_s"),
    (lambda: TurnScenario(TurnParams(direction="up")), "scenario.turn.direction"),
    (lambda: TurnScenario(TurnParams(turn_deg=10.0)), "scenario.turn.turn_deg"),
    (lambda: TurnScenario(TurnParams(duration_s=-1.0)), "scenario.turn.duration_s"),
    (lambda: LaneChangeScenario(LaneChangeParams(offset_m=math.nan)), "scenario.lane-change.offset_m"),
    (lambda: SlalomScenario(SlalomParams(n_cycles=0)), "scenario.slalom.n_cycles"),
    (lambda: SlalomScenario(SlalomParams(n_cycles=1.5)), "scenario.slalom.n_cycles"),
    (lambda: SideSillScenario(SideSillParams(side="middle")), "scenario.side-sill.side"),
    (lambda: SideSillScenario(SideSillParams(lead_in_s=-1.0)), "scenario.side-sill.lead_in_s"),
    (lambda: BrakeInTurnScenario(BrakeInTurnParams(brake_peak_m_s2=6.0)), "scenario.brake-in-turn.brake_peak_m_s2"),
    (lambda: BrakeInTurnScenario(BrakeInTurnParams(turn=TurnParams(a_lat_m_s2=-1.0))),
     "scenario.brake-in-turn.turn.a_lat_m_s2"),
])
def test_bad_parameters_are_errors_naming_the_key(build, key):
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        build()


def test_loader_names_lifts_planar_scenarios_and_refuses_unknown_ones():
    params = Scenario3DParams(turn=TurnParams(a_lat_m_s2=2.0))
    assert load_scenario3d("turn", params).params()["a_lat_m_s2"] == 2.0
    lifted = load_scenario3d("horizontal")
    assert isinstance(lifted, PlanarAs3D)
    t = np.linspace(0.0, 9.0, 91)
    planar = HorizontalScenario().sample(t)
    m = lifted.sample(t)
    np.testing.assert_array_equal(m.q[:, 1:4], planar.q)
    assert np.all(m.q[:, [0, 4, 5]] == 0.0)
    with pytest.raises(ScenarioError, match="unknown scenario 'spin'.*turn.*horizontal"):
        load_scenario3d("spin")


# -------------------------------------------------------------------------------------------
# Trajectory files
# -------------------------------------------------------------------------------------------

def _write(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(f"{v:.12g}" for v in r) for r in rows) + "\n")
    return path


def test_six_dof_file_without_derivatives_reproduces_the_turn(tmp_path):
    sc = SCENARIOS["turn"]
    t = np.arange(0.0, sc.t_end_s, 0.01)
    m = sc.sample(t)
    path = _write(tmp_path / "turn.csv", ["t", "x1", "y1", "z1", "rx1", "ry1", "rz1"], np.column_stack([t, m.q]))
    csv = load_scenario3d(str(path))
    assert isinstance(csv, CsvTrajectory3D)
    tt = np.linspace(0.5, sc.t_end_s - 0.5, 200)
    got, want = csv.sample(tt), sc.sample(tt)
    np.testing.assert_allclose(got.q, want.q, atol=3e-4)
    np.testing.assert_allclose(got.qd, want.qd, atol=2e-2)
    # smoothing rounds the clothoids' kinks in the lateral acceleration; the yaw acceleration
    # steps there (v^2 dkappa/ds), which no smooth spline reproduces, so it is checked through qd
    np.testing.assert_allclose(got.qdd[:, :3], want.qdd[:, :3], atol=0.35)
    assert csv.params()["columns"] == sorted(["t", "x1", "y1", "z1", "rx1", "ry1", "rz1"])


def test_six_dof_file_with_derivatives_is_interpolated(tmp_path):
    sc = SCENARIOS["side-sill"]
    t = np.arange(0.0, sc.t_end_s, 0.002)
    m = sc.sample(t)
    header = ["t", "x1", "y1", "z1", "rx1", "ry1", "rz1", "vx1", "vy1", "vz1", "vrx1", "vry1", "vrz1",
              "ax1", "ay1", "az1", "arx1", "ary1", "arz1"]
    path = _write(tmp_path / "sill.csv", header, np.column_stack([t, m.q, m.qd, m.qdd]))
    got = CsvTrajectory3D(path).sample(t[5:-5])
    want = m.at(slice(5, -5))
    np.testing.assert_allclose(got.qdd, want.qdd, atol=1e-9)
    np.testing.assert_allclose(CsvTrajectory3D(path).state(t[5:-5]).omega_body[:, 1], want.qd[:, 4] * np.cos(want.q[:, 3]), atol=1e-9)


def test_a_planar_file_stays_valid(tmp_path):
    t = np.linspace(0.0, 2.0, 41)
    rows = np.column_stack([t, 0.5 * t**2, 0.01 * np.sin(t), 0.02 * np.sin(2 * t)])
    path = _write(tmp_path / "planar.csv", ["t", "y1", "z1", "theta1"], rows)
    six, planar = CsvTrajectory3D(path).sample(t), CsvTrajectory(path).sample(t)
    for k in range(3):
        np.testing.assert_allclose(six[k][:, 1:4], planar[k], atol=1e-12)
        assert np.all(six[k][:, [0, 4, 5]] == 0.0)


@pytest.mark.parametrize("header, rows, message", [
    (["t", "x1", "y1", "z1", "rx1", "ry1"], None, "missing required column 'rz1'"),
    (["t", "y1", "z1"], None, "missing required column 'x1'.*a planar file t, y1, z1, theta1"),
    (["t", "y1", "z1", "theta1", "ry1"], None, "'theta1'.*cannot be combined with 'ry1'"),
    (["t", "x1", "y1", "z1", "rx1", "ry1", "rz1", "yaw"], None, "unknown column 'yaw'"),
    (["t", "x1", "y1", "z1", "rx1", "ry1", "rz1"], [[0, 0, 0, 0, 0, 0, 0]] * 3 + [[1, 0, 0, "x", 0, 0, 0]] * 3,
     "line 5, column 'z1': not a number"),
    (["t", "x1", "y1", "z1", "rx1", "ry1", "rz1"], [[k % 3, 0, 0, 0, 0, 0, 0] for k in range(6)],
     "line 5, column 't': time must be strictly increasing"),
])
def test_bad_files_are_errors_naming_the_file_and_the_problem(tmp_path, header, rows, message):
    path = tmp_path / "bad.csv"
    rows = rows if rows is not None else [[float(k)] + [0.0] * (len(header) - 1) for k in range(6)]
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    with pytest.raises(ScenarioError, match=f"bad.csv: .*{message}"):
        load_scenario3d(str(path))
