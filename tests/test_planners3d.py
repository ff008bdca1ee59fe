"""Tests of the 6-DOF planners (firmware_py/planners3d) and the ideal 3-D runner (tools/simulate3d)."""
from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from firmware_py.kinematics import rotation_matrix
from firmware_py.model import PlanarMotion, specific_force_vehicle
from firmware_py.model3d import Motion6, euler_body_rates
from firmware_py.planners.base import VehicleInput
from firmware_py.planners.pendulum import PendulumParams, VirtualPendulum
from firmware_py.planners.washout import WashoutPlanner
from firmware_py.planners3d.fmpa3d import normal_terms
from firmware_py.planners3d import (Fmpa3DParams, Fmpa3DPlanner, Planner3D, SphericalPendulum, VehicleInput3D,
                                    Washout3DPlanner, make_planner3d, tilt_towards, tilt_towards_rate)
from hil.scenarios3d import load_scenario3d
from hil.vehicle import HorizontalScenario
from tools.simulate3d import Simulation3DSettings, run_simulation3d, simulate3d_command, summary3d

DT = 0.005
SETTINGS = Simulation3DSettings()


@pytest.mark.parametrize("f", [(0.0, 0.0, 9.81), (3.0, 0.0, 9.81), (0.0, -4.0, 9.81), (2.0, 3.0, 9.0), (-1.0, 2.5, 9.5)])
def test_tilt_towards_turns_the_tray_normal_along_the_specific_force(f):
    rx, ry = tilt_towards(*f, tilt_max_rad=math.radians(25.0))
    normal = rotation_matrix(rx, ry, 0.0)[:, 2]
    np.testing.assert_allclose(normal, np.array(f) / np.linalg.norm(f), atol=1e-12)
    if f[0] == 0.0:
        assert rx == pytest.approx(-math.atan2(f[1], f[2]))  # the planar g-tilt


def test_tilt_towards_caps_the_cone_not_a_box():
    rx, ry = tilt_towards(9.81, -9.81, 9.81, tilt_max_rad=math.radians(25.0))  # 55 deg along the diagonal
    assert math.hypot(rx, ry) == pytest.approx(math.radians(25.0))
    assert abs(rx) < math.radians(25.0) and abs(ry) < math.radians(25.0)


def _planar_inputs(n=1200):
    scenario = HorizontalScenario()
    t = np.arange(n) * DT
    vehicle = scenario.sample(t)
    f2 = specific_force_vehicle(vehicle, (0.0, 0.0), SETTINGS.model.planar())
    return t, vehicle, f2


def test_washout3d_reduces_to_the_planar_washout_for_planar_input():
    t, vehicle, f2 = _planar_inputs()
    w2, w3 = WashoutPlanner(), Washout3DPlanner()
    w2.reset(DT)
    w3.reset(DT)
    s2, s3 = PlanarMotion.zeros(), Motion6.zeros()
    for k in range(t.size):
        a2 = w2.step(VehicleInput(t[k], f2[k], vehicle.qd[k, 2], vehicle.qdd[k, 2]), s2)
        a3 = w3.step(VehicleInput3D(t[k], np.array([0.0, *f2[k]]), np.array([vehicle.qd[k, 2], 0, 0]),
                                    np.array([vehicle.qdd[k, 2], 0, 0])), s3)
        np.testing.assert_allclose(a3[1:4], a2, atol=1e-9, err_msg=f"step {k}")
        assert a3[0] == 0.0 and a3[4] == 0.0 and a3[5] == 0.0
        # the same (unlimited) platform state for both
        q2 = s2.q + s2.qd * DT + 0.5 * a2 * DT**2
        s2 = PlanarMotion(q2, s2.qd + a2 * DT, np.zeros(3))
        s3 = Motion6(*(Motion6.from_planar(s2.q, s2.qd, s2.qdd)))


def test_spherical_pendulum_swings_like_the_planar_one_in_the_plane():
    t, vehicle, f2 = _planar_inputs(1600)
    p = PendulumParams()
    planar, spherical = VirtualPendulum(p, 9.81), SphericalPendulum(p, 9.81)
    zero = np.zeros(3)
    bobs2, bobs3 = [], []
    for k in range(t.size):
        planar.step(f2[k, 0], f2[k, 1], 0.0, DT)
        spherical.step(np.array([0.0, *f2[k]]), zero, zero, DT)
        bobs2.append(planar.bob()[0])
        bobs3.append(spherical.bob()[0])
    bobs2, bobs3 = np.array(bobs2), np.array(bobs3)
    assert np.abs(bobs2).max() > 0.01  # it swings
    np.testing.assert_allclose(bobs3[:, 1:], bobs2, atol=5e-4)
    assert np.all(bobs3[:, 0] == 0.0)


def test_normal_terms_equal_the_rotation_and_body_rate_forms():
    """fmpa3d's scalar tray normal and its derivatives: R_2 e_z (kinematics.rotation_matrix),
    R_2 (w2 x e_z) and R_2 (a2 x e_z + w2 x (w2 x e_z)) with model3d.euler_body_rates, and the
    first derivative against a central difference."""
    rng = np.random.default_rng(3)
    e_z = np.array([0.0, 0.0, 1.0])
    for _ in range(30):
        (rx, ry), rate, acc = 0.4 * rng.normal(size=2), rng.normal(size=2), 10.0 * rng.normal(size=2)
        angles = np.array([rx, ry, 0.0])
        rot = rotation_matrix(rx, ry, 0.0)
        w2, a2 = euler_body_rates(angles, np.array([*rate, 0.0]), np.array([*acc, 0.0]))
        n, n_d, n_dd = normal_terms(rx, ry, *rate, *acc)
        np.testing.assert_allclose(n, rot[:, 2], atol=1e-15)
        np.testing.assert_allclose(n_d, rot @ np.cross(w2, e_z), atol=1e-14)
        np.testing.assert_allclose(n_dd, rot @ (np.cross(a2, e_z) + np.cross(w2, np.cross(w2, e_z))), atol=1e-13)
        h = 1e-6
        fd = (rotation_matrix(rx + rate[0] * h, ry + rate[1] * h, 0.0)[:, 2]
              - rotation_matrix(rx - rate[0] * h, ry - rate[1] * h, 0.0)[:, 2]) / (2 * h)
        np.testing.assert_allclose(n_d, fd, atol=1e-8)


def test_spherical_pendulum_rests_along_the_specific_force_and_swings_at_its_frequency():
    """Under a constant tilted specific force the rod points along -f (no motion); displaced a
    little under gravity it swings at sqrt(g / l) (damping off), staying on the sphere."""
    p = PendulumParams(damping=1e-9)
    pend = SphericalPendulum(p, 9.81)
    f = np.array([1.0, -2.0, 9.5])
    pend.reset(f)
    for _ in range(200):
        pend.step(f, np.zeros(3), np.zeros(3), DT)
    np.testing.assert_allclose(pend.d, -f / np.linalg.norm(f), atol=1e-12)
    pend.reset(np.array([0.02, 0.0, 9.81]))
    xs = []
    for _ in range(4000):
        pend.step(np.array([0.0, 0.0, 9.81]), np.zeros(3), np.zeros(3), DT)
        xs.append(pend.d[0])
        assert abs(np.linalg.norm(pend.d) - 1.0) < 1e-12
    xs = np.array(xs)
    crossings = np.flatnonzero((xs[:-1] < 0) & (xs[1:] >= 0))
    period = np.mean(np.diff(crossings)) * DT
    assert period == pytest.approx(2 * math.pi * math.sqrt(p.length_m / 9.81), rel=0.01)


@pytest.fixture(scope="module")
def turn_runs():
    scenario = load_scenario3d("turn")
    return {name: run_simulation3d(scenario, make_planner3d(name, SETTINGS.model, SETTINGS.limits), SETTINGS)
            for name in ("unactuated", "washout", "fmpa3d")}


def test_fmpa3d_meets_the_issues_ideal_goal_on_turn(turn_runs):
    """Issue 11, item 8: on turn, mu_peak <= 0.02 in ideal simulation (unactuated about 0.31)."""
    m0, mw, m3 = (turn_runs[n].metrics for n in ("unactuated", "washout", "fmpa3d"))
    assert m0["mu_peak"] == pytest.approx(3.0 / 9.81, rel=1e-3)
    assert m3["mu_peak"] <= 0.02
    assert m3["mu_peak"] < mw["mu_peak"] < m0["mu_peak"]
    for m in (mw, m3):
        assert not m["limits_exceeded"] and not m["slid"] and not m["tipped"]


def test_fmpa3d_tilts_into_the_turn_smoothly_and_comes_back(turn_runs):
    r = turn_runs["fmpa3d"]
    q, qdd = r.platform.q, r.platform.qdd
    # turning left: the specific force points left (-x), so the tray rolls its normal to -x (ry2 < 0)
    assert q[:, 4].min() < -math.radians(10.0) and q[:, 4].max() < math.radians(2.0)
    assert abs(q[-1, 4]) < math.radians(1.0) and np.abs(q[-1, :3]).max() < 0.01  # back near neutral
    assert np.abs(q[:, 5]).max() < 1e-9                                          # no yaw
    assert np.abs(np.diff(qdd[:, 4])).max() < 5.0                                 # no chatter [rad/s^2 per step]


def test_simulate3d_writes_the_issues_columns_and_a_summary(tmp_path):
    out = tmp_path / "run"
    assert simulate3d_command("lane-change", "fmpa3d", out, quiet=True) == 0
    with open(out / "trajectory.csv") as fh:
        header = next(csv.reader(fh))
    for col in ("t, y1, z1, theta1, y2, z2, theta2, f_t, f_n, m_r, mu, n_min, L, leg1, leg6, "
                "x1, rx1, ry1, rz1, x2, rx2, ry2, rz2, f_tx, f_ty").split(", "):
        assert col in header, col
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "lane-change" and summary["planner"] == "fmpa3d"
    assert {"g", "h0", "dz", "k2", "b", "mu_s"} <= set(summary["params"])
    assert {"mu_peak", "mu_rms", "f_n_min", "n_min_min", "theta2_peak", "slid", "tipped", "lifted"} <= set(summary["metrics"])
    assert (out / "plot.png").stat().st_size > 10000


@pytest.mark.parametrize("scenario, planner", [("nowhere", "fmpa3d"), ("turn", "fmpa4")])
def test_simulate3d_bad_input_exits_2_and_writes_nothing(tmp_path, scenario, planner, capsys):
    out = tmp_path / "run"
    assert simulate3d_command(scenario, planner, out) == 2
    assert not out.exists()
    assert (scenario if scenario == "nowhere" else planner) in capsys.readouterr().err


def test_bad_fmpa3d_parameters_name_the_key():
    with pytest.raises(ValueError, match="planner.fmpa3d.horizon_points_s"):
        Fmpa3DParams(horizon_points_s=(0.03, -1.0))
    with pytest.raises(ValueError, match="planner.fmpa3d.target_lp_hz"):
        Fmpa3DParams(target_lp_hz=0.0)
    with pytest.raises(ValueError, match="planner.fmpa3d.residual_return_hz"):
        Fmpa3DParams(residual_return_hz=-0.5)
    with pytest.raises(ValueError, match="unknown 3-D planner 'x'"):
        make_planner3d("x")
    assert isinstance(make_planner3d("fmpa3d"), Fmpa3DPlanner)


def test_the_3d_parameters_load_through_the_configurations_generic_loader():
    """The lead wires these into tools/config.py; its loader already takes them as they are."""
    from firmware_py.model3d import Object3DParams
    from firmware_py.platform3d import Platform3DLimits
    from hil.scenarios3d import Scenario3DParams
    from tools.config import ConfigError, _build

    scen = _build(Scenario3DParams, {"turn": {"v_m_s": 1.5, "direction": "right"},
                                     "brake_in_turn": {"turn": {"turn_deg": 120}}}, "scenario")
    assert scen.turn.v_m_s == 1.5 and scen.brake_in_turn.turn.turn_deg == 120.0
    assert _build(Fmpa3DParams, {"horizon_points_s": [0.02, 0.05]}, "planner.fmpa3d").horizon_points_s == (0.02, 0.05)
    assert _build(Object3DParams, {"b_x": 0.2}, "object").k_yy == pytest.approx((0.04 + 0.01) / 12)
    assert _build(Platform3DLimits, {"tilt_max_rad": 0.3}, "platform.limits3d").tilt_max_rad == 0.3
    with pytest.raises(ConfigError, match="scenario.slalom.n_cycles"):
        _build(Scenario3DParams, {"slalom": {"n_cycles": 0}}, "scenario")
    with pytest.raises(ConfigError, match="unknown key 'scenario.turn.speed'"):
        _build(Scenario3DParams, {"turn": {"speed": 1.0}}, "scenario")


def test_fmpa3d_meets_the_03x_goal_on_the_side_sill_in_ideal_simulation():
    """The counter-rotation channel (docs/PHYSICS3D.md): in ideal simulation fmpa3d stays below
    0.3x the flat tray on the side sill (without it: 0.143 against 0.165), within every limit.
    The quiet gate is off here (it gives the sill up for the drives' sake, the next test)."""
    scenario = load_scenario3d("side-sill")
    m0 = run_simulation3d(scenario, make_planner3d("unactuated"), SETTINGS).metrics
    m3 = run_simulation3d(scenario, make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits,
                                                   fmpa3d=Fmpa3DParams(quiet_gate_hz=0.0)), SETTINGS).metrics
    off = run_simulation3d(scenario, make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits,
                                                    fmpa3d=Fmpa3DParams(rotation_cancel_hz=None, quiet_gate_hz=0.0)),
                           SETTINGS).metrics
    assert m3["mu_peak"] <= 0.3 * m0["mu_peak"] and off["mu_peak"] > 0.5 * m0["mu_peak"]
    assert not m3["limits_exceeded"] and m3["stroke_peak_m"] < 0.8 * SETTINGS.limits.stroke_max_m


def test_the_quiet_gate_holds_the_tray_on_a_sill_and_stays_open_on_a_turn():
    """Do no harm: the sill's roll and pitch accelerations close the gate within a few steps and
    the tray stays nearly flat (mu within 2 % of the flat tray's); the turn never closes it."""
    scenario = load_scenario3d("side-sill")
    m0 = run_simulation3d(scenario, make_planner3d("unactuated"), SETTINGS).metrics
    sill = make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits)
    m3 = run_simulation3d(scenario, sill, SETTINGS).metrics
    assert sill.diagnostics()["quiet_gate_open_min"] < 0.05
    assert m3["mu_peak"] <= 1.02 * m0["mu_peak"] and m3["tilt_peak_rad"] < math.radians(1.0)
    turn = make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits)
    run_simulation3d(load_scenario3d("turn"), turn, SETTINGS)
    assert turn.diagnostics()["quiet_gate_open_min"] == 1.0
    with pytest.raises(ValueError, match="planner.fmpa3d.quiet_gate_m_s2"):
        Fmpa3DParams(quiet_gate_m_s2=(0.3, 0.1))
    with pytest.raises(ValueError, match="planner.fmpa3d.quiet_band_hz"):
        Fmpa3DParams(quiet_band_hz=0.0)


@pytest.mark.parametrize("f, fd", [((0.5, -1.0, 9.8), (2.0, 3.0, -1.0)), ((-3.0, 2.0, 9.0), (-1.0, 0.5, 2.0)),
                                   ((9.81, -9.81, 9.81), (1.0, 2.0, 0.5))])   # the last one on the cone
def test_tilt_towards_rate_is_the_derivative_of_tilt_towards(f, fd):
    cap = math.radians(25.0)
    rx, ry, rxd, ryd = tilt_towards_rate(*f, *fd, tilt_max_rad=cap)
    assert (rx, ry) == pytest.approx(tilt_towards(*f, tilt_max_rad=cap), abs=1e-15)
    h = 1e-6
    plus = tilt_towards(*(a + h * b for a, b in zip(f, fd)), tilt_max_rad=cap)
    minus = tilt_towards(*(a - h * b for a, b in zip(f, fd)), tilt_max_rad=cap)
    assert (rxd, ryd) == pytest.approx(((plus[0] - minus[0]) / (2 * h), (plus[1] - minus[1]) / (2 * h)), abs=1e-7)


def _noisy_rest_inputs(rates: bool, n=400, seed=3):
    """Standstill with estimator-like noise on f (0.013 m/s^2) and alpha1 (0.03 rad/s^2); the
    rates (when given) are those of a smooth estimate: small, as the Kalman filter's are."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        f = np.array([0.0, 0.0, 9.81]) + 0.013 * rng.standard_normal(3)
        a = 0.03 * rng.standard_normal(3)
        out.append(VehicleInput3D(k * DT, f, np.zeros(3), a, 0.05 * rng.standard_normal(3) if rates else None,
                                  0.3 * rng.standard_normal(3) if rates else None))
    return out


def test_fmpa3d_with_the_force_rate_does_not_differentiate_the_noise():
    """With the estimator's force rate the target's rate is computed, not differenced: the tilt
    acceleration the planner asks for at standstill under estimate-like noise is several times
    smaller (differencing turned 1 mrad of target noise into ~0.2 rad/s of rate, ~7 rad/s^2)."""
    jitter = {}
    for rates in (False, True):
        planner = make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits,
                                 fmpa3d=Fmpa3DParams(rotation_cancel_hz=None))
        planner.reset(DT)
        state = Motion6.zeros()
        cmds = np.array([planner.step(u, state) for u in _noisy_rest_inputs(rates)])
        jitter[rates] = float(np.std(cmds[50:, 3:5]))
    assert jitter[True] < 0.5 * jitter[False]   # 1.4 against 4.1 rad/s^2 (the rest: the target's own noise)


def test_fmpa3d_follows_a_smooth_input_the_same_with_or_without_its_rate():
    """On a smooth roll-and-turn input with its exact rates the computed target rate agrees with
    the differenced one (the 20 Hz rate filter's half-step lag aside): the commands differ little."""
    t = np.arange(600) * DT
    f = np.stack([2.0 * np.sin(2 * np.pi * 0.5 * t), 1.0 * np.sin(2 * np.pi * 0.3 * t), 9.81 + 0.3 * np.cos(t)], 1)
    fd = np.gradient(f, DT, axis=0)
    w = np.stack([0.05 * np.sin(2 * np.pi * 0.4 * t), 0.04 * np.cos(2 * np.pi * 0.6 * t), 0.3 * np.sin(0.5 * t)], 1)
    a = np.gradient(w, DT, axis=0)
    ad = np.gradient(a, DT, axis=0)
    cmds = {}
    for rates in (False, True):
        planner = make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits)
        planner.reset(DT)
        q, qd, out = np.zeros(6), np.zeros(6), []
        for k in range(t.size):   # the platform follows the command (a double integrator)
            qdd = planner.step(VehicleInput3D(t[k], f[k], w[k], a[k], fd[k] if rates else None,
                                              ad[k] if rates else None), Motion6(q.copy(), qd.copy(), np.zeros(6)))
            q, qd = q + qd * DT + 0.5 * qdd * DT * DT, qd + qdd * DT
            out.append(np.concatenate((q, qdd)))
        cmds[rates] = np.array(out)
    tilt, tilt_acc = cmds[False][100:, 3:5], cmds[False][100:, 9:11]
    assert np.abs(tilt).max() > 0.1
    assert np.abs(cmds[True][100:, 3:5] - tilt).max() < 0.01 * np.abs(tilt).max()
    assert np.abs(cmds[True][100:, 9:11] - tilt_acc).max() < 0.05 * np.abs(tilt_acc).max()


def test_the_counter_rotation_leaves_level_driving_bit_for_bit():
    """On level ground (no pitch or roll of the vehicle) the counter-rotation stays 0: the turn's
    commands are the same bits with the channel on and off."""
    scenario = load_scenario3d("turn")
    runs = [run_simulation3d(scenario, make_planner3d("fmpa3d", SETTINGS.model, SETTINGS.limits,
                                                      fmpa3d=Fmpa3DParams(rotation_cancel_hz=hz)), SETTINGS)
            for hz in (None, 2.5)]
    assert np.array_equal(runs[0].platform.qdd, runs[1].platform.qdd)
    with pytest.raises(ValueError, match="planner.fmpa3d.rotation_cancel_hz"):
        Fmpa3DParams(rotation_cancel_hz=0.0)

def test_spherical_pendulum_jerk_is_the_derivative_of_its_acceleration():
    """d''' from the pivot force's rate (and alpha') against finite differences of d'' along a
    smooth 3-D drive with slow rotation (the left-out terms are second order in the rates)."""
    pend = SphericalPendulum(PendulumParams(), 9.81)
    dt = 1e-4
    t = np.arange(20000) * dt
    f = np.stack([1.5 * np.sin(2 * np.pi * 0.7 * t), -1.0 * np.sin(2 * np.pi * 1.1 * t + 0.3), 9.81 + 0.5 * np.cos(3 * t)], 1)
    fd = np.stack([1.5 * 2 * np.pi * 0.7 * np.cos(2 * np.pi * 0.7 * t), -1.0 * 2 * np.pi * 1.1 * np.cos(2 * np.pi * 1.1 * t + 0.3),
                   -1.5 * np.sin(3 * t)], 1)
    alpha = np.stack([0.2 * np.sin(2 * t), 0.1 * np.cos(3 * t), np.zeros_like(t)], 1)
    alpha_d = np.stack([0.4 * np.cos(2 * t), -0.3 * np.sin(3 * t), np.zeros_like(t)], 1)
    pend.reset(f[0])
    dd, ddd = [], []
    for k in range(t.size):
        pend.step(f[k], np.zeros(3), alpha[k], dt, fd[k], alpha_d[k])
        dd.append(pend.d_dd)
        ddd.append(pend.d_ddd)
    dd, ddd = np.array(dd), np.array(ddd)
    numeric = np.gradient(dd, dt, axis=0)
    sl = slice(2000, -2)
    assert np.abs(ddd[sl]).max() > 5.0
    np.testing.assert_allclose(ddd[sl], numeric[sl], atol=0.02 * np.abs(ddd[sl]).max())


class _RecordingPlanner(Planner3D):
    """Holds the platform still and keeps every input it is given."""

    name = "recording"

    def __init__(self):
        self.inputs = []

    def step(self, u, state):
        self.inputs.append((u.t_s, *u.f_vehicle, *u.omega1_rad_s, *u.alpha1_rad_s2))
        return np.zeros(6)


@pytest.mark.parametrize("delay_steps", [1, 3])
def test_input_delay_feeds_the_planner_the_sample_steps_earlier(delay_steps):
    """With input_delay_s = d dt the planner's input at step k is the undelayed run's at k - d,
    time stamp included, and the first sample until the run has d samples."""
    scenario = load_scenario3d("turn")
    ideal, late = _RecordingPlanner(), _RecordingPlanner()
    run_simulation3d(scenario, ideal, SETTINGS)
    r = run_simulation3d(scenario, late, dataclasses.replace(SETTINGS, input_delay_s=delay_steps * SETTINGS.dt_s))
    assert SETTINGS.input_delay_steps == 0
    a, b = np.array(ideal.inputs), np.array(late.inputs)
    assert a.shape == b.shape == (r.t_s.size, 10)
    assert np.array_equal(b[delay_steps:], a[:-delay_steps])
    assert np.array_equal(b[:delay_steps], np.repeat(a[:1], delay_steps, axis=0))
    assert not np.array_equal(a[delay_steps:], a[:-delay_steps])     # the input does change
    assert summary3d(r)["params"]["input_delay_s"] == delay_steps * SETTINGS.dt_s


@pytest.mark.parametrize("delay_s", [-0.005, math.nan, math.inf, 0.0025, 0.0126, True, "0.01"])
def test_input_delay_must_be_whole_steps(delay_s):
    with pytest.raises(ValueError, match="input_delay_s"):
        Simulation3DSettings(input_delay_s=delay_s)


def test_input_delay_in_whole_steps_is_accepted():
    assert Simulation3DSettings(input_delay_s=0.02).input_delay_steps == 4
    assert Simulation3DSettings(dt_s=0.01, input_delay_s=3 * 0.01).input_delay_steps == 3
