"""The 3-D HIL (docs/HIL3D.md): the 3-axis estimator, the lever arm, the 6-DOF leg kinematics, the
6-axis IMU emulator, the plant's 3-D scoring, the firmware's 3-D mode and an end-to-end run."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bus.codec import DEFAULT_CODEC
from hal.imu import ACC_SIGNALS, ARI_SIGNALS
from firmware_py.app import FirmwareParams
from firmware_py.estimator import EstimatorParams, VehicleMotionEstimator, VehicleMotionEstimator3D
from firmware_py.kinematics import (LegKinematics6, StewartGeometry, inverse_kinematics, jacobian,
                                    leg_second_order_term, neutral_pose)
from firmware_py.model3d import (Motion6, Object3DParams, base_specific_force3, base_specific_force3_rate_scalar,
                                 base_specific_force3_scalar, contact_world3, specific_force_vehicle3, vehicle_body_rates)
from hil.drive_node import Outbox
from hil.harness import HilParams, HilWorld, firmware_config3d, run_hil
from hil.imu_model import ImuModelParams
from hil.imu_node import ImuNode
from hil.plant import Plant
from hil.scenarios3d import load_scenario3d
from tools.config import Config, config_from_dict

GEOMETRY = StewartGeometry.default()


# ---------------------------------------------------------------------------------------------
# estimator
# ---------------------------------------------------------------------------------------------

def test_estimator3d_planar_channels_follow_the_planar_filter():
    """On (f_y, f_z, omega_x) the 3-D filter is the planar one (same blocks, gate, re-init)."""
    rng = np.random.default_rng(3)
    same = EstimatorParams(gyro_process_noise_psd_3d=None)    # the planar filter's process noise
    planar, full = VehicleMotionEstimator(same), VehicleMotionEstimator3D(same)
    t = 0.0
    for k in range(300):
        t += 0.005 * (1.0 + 0.02 * rng.standard_normal())
        fy = math.sin(2.0 * t) + 0.02 * rng.standard_normal()
        fz = 9.81 + 0.3 * math.cos(t) + 0.02 * rng.standard_normal()
        w = 0.2 * math.sin(3.0 * t) + 1e-3 * rng.standard_normal()
        if k in (120, 200, 201, 202, 203):   # a spike, then a step the gate must take as real
            fy += 3.0
        planar.update(t, (fy, fz), w)
        full.update(t, (0.4, fy, fz), (w, -0.1, 0.05))
    a, b = planar.estimate_at(t + 0.01), full.estimate_at(t + 0.01)
    np.testing.assert_allclose(b.f_imu_vehicle[1:], a.f_imu_vehicle, atol=1e-9)
    np.testing.assert_allclose(b.f_imu_rate_vehicle[1:], a.f_imu_rate_vehicle, atol=1e-8)
    assert b.omega1_rad_s[0] == pytest.approx(a.omega1_rad_s, abs=1e-10)
    assert b.alpha1_rad_s2[0] == pytest.approx(a.alpha1_rad_s2, abs=1e-8)
    assert b.alpha1_rate_rad_s3[0] == pytest.approx(a.alpha1_rate_rad_s3, abs=1e-6)
    np.testing.assert_allclose(b.f_imu_std_vehicle[1:], a.f_imu_std_vehicle, rtol=1e-9)
    assert b.omega1_std_rad_s[0] == pytest.approx(a.omega1_std_rad_s, rel=1e-9)
    assert full.rejected_count == planar.rejected_count > 0
    assert full.reinitialised_count == planar.reinitialised_count >= 1


def test_estimator3d_tracks_known_motion_on_every_axis():
    """A force ramp on each axis (constant rate) and a gyro ramp on each axis (constant angular
    acceleration): the value, its rate and alpha are recovered."""
    e = VehicleMotionEstimator3D()
    rate = np.array([0.5, -1.0, 0.2])      # m/s^3
    alpha = np.array([0.3, -0.6, 1.2])     # rad/s^2
    f0, w0 = np.array([0.1, 0.2, 9.81]), np.array([0.01, -0.02, 0.03])
    t = 0.0
    for _ in range(600):
        t += 0.005
        e.update(t, f0 + rate * t, w0 + alpha * t)
    est = e.estimate_at(t + 0.02)
    np.testing.assert_allclose(est.f_imu_vehicle, f0 + rate * (t + 0.02), atol=1e-6)
    np.testing.assert_allclose(est.f_imu_rate_vehicle, rate, atol=1e-4)
    np.testing.assert_allclose(est.omega1_rad_s, w0 + alpha * (t + 0.02), atol=1e-6)
    np.testing.assert_allclose(est.alpha1_rad_s2, alpha, atol=1e-4)
    assert est.age_s == pytest.approx(0.02)


def test_estimator3d_shift_and_bad_input():
    e = VehicleMotionEstimator3D()
    e.update(0.0, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))
    e.shift((0.1, -0.2, 0.3), (0.01, 0.02, -0.03))
    est = e.estimate_at(0.0)
    np.testing.assert_allclose(est.f_imu_vehicle, (0.1, -0.2, 10.1))
    np.testing.assert_allclose(est.omega1_rad_s, (0.01, 0.02, -0.03))
    with pytest.raises(ValueError, match="shape"):
        e.update(0.01, (0.0, 9.8), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        e.update(0.01, (0.0, math.nan, 9.8), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="before the filter time"):
        e.update(-0.01, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))


# ---------------------------------------------------------------------------------------------
# lever arm, kinematics
# ---------------------------------------------------------------------------------------------

def _random_vehicle(rng, n=1):
    return Motion6(rng.uniform(-0.3, 0.3, (n, 6)), rng.uniform(-1.0, 1.0, (n, 6)), rng.uniform(-3.0, 3.0, (n, 6)))


def test_lever_arm_two_ways():
    """An accelerometer at r read through the world path (R^T (a_P + g)) carried to the base
    centre with the rigid-body terms (scalar and array forms) is the base centre's reading."""
    rng = np.random.default_rng(7)
    p = Object3DParams()
    for _ in range(20):
        v = _random_vehicle(rng)
        r = rng.uniform(-0.4, 0.4, 3)
        f_r = specific_force_vehicle3(v, r, p)[0]
        f_0 = specific_force_vehicle3(v, np.zeros(3), p)[0]
        w, a = (x[0] for x in vehicle_body_rates(v))
        np.testing.assert_allclose(base_specific_force3(f_r, w, a, r), f_0, atol=1e-12)
        np.testing.assert_allclose(base_specific_force3_scalar(f_r.tolist(), w.tolist(), a.tolist(), r.tolist()),
                                   f_0, atol=1e-12)


def test_leg_kinematics6_against_the_general_kinematics():
    rng = np.random.default_rng(11)
    kin = LegKinematics6(GEOMETRY)
    out_l, out_v, out_a = [0.0] * 6, [0.0] * 6, [0.0] * 6
    for _ in range(10):
        q = rng.uniform(-1, 1, 6) * np.array([0.02, 0.02, 0.02, 0.2, 0.2, 0.1])
        qd, qdd = rng.uniform(-0.5, 0.5, 6), rng.uniform(-5, 5, 6)
        kin.full(q.tolist(), qd.tolist(), qdd.tolist(), out_l, out_v, out_a)
        pose = q + neutral_pose(GEOMETRY)
        np.testing.assert_allclose(out_l, inverse_kinematics(GEOMETRY, pose), atol=1e-14)
        np.testing.assert_allclose(out_v, jacobian(GEOMETRY, pose) @ qd, atol=1e-14)
        np.testing.assert_allclose(out_a, jacobian(GEOMETRY, pose) @ qdd
                                   + leg_second_order_term(GEOMETRY, pose, qd), atol=1e-12)
        # and against finite differences of the leg lengths along the motion
        h = 1e-4
        legs = [inverse_kinematics(GEOMETRY, pose + qd * s + 0.5 * qdd * s * s) for s in (-h, 0.0, h)]
        np.testing.assert_allclose(out_v, (legs[2] - legs[0]) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(out_a, (legs[2] - 2 * legs[1] + legs[0]) / h**2, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# IMU emulator (6 axes)
# ---------------------------------------------------------------------------------------------

def test_imu_node_sends_all_six_axes_through_the_mount():
    """The 3-D reading's six axes reach the ACC / ARI frames (through a mount mapping that swaps
    axes), with the configured latency and within the frames' resolution."""
    f_true, w_true = np.array([-1.23, 0.45, 9.7]), np.array([0.05, -0.12, 0.33])
    outbox = Outbox()
    ideal = dataclasses.replace(ImuModelParams(), accel_noise_density_m_s2_rt_hz=0.0,
                                gyro_noise_density_rad_s_rt_hz=0.0, accel_bias_random_walk_m_s2_rt_s=0.0,
                                gyro_bias_random_walk_rad_s_rt_s=0.0)
    node = ImuNode(outbox, lambda t: None, Object3DParams().planar(), imu_params=ideal,
                   axes="x_forward_y_left_z_up", reading_at=lambda t: (f_true, w_true))
    node.advance(0.02)
    frames = outbox.pop_due(0.02)
    assert len(frames) == 2 * node.model.sample_count >= 6
    decoded = {d.name: d.values for d in (DEFAULT_CODEC.decode(m) for m in frames[:2])}
    acc, ari = decoded["ACC"], decoded["ARI"]
    # the signal axes are the sensor's: vehicle = R_mount signal
    r = node.r_mount
    f_sig = np.array([acc[name] for name in ACC_SIGNALS])
    w_sig = np.array([ari[name] for name in ARI_SIGNALS])
    np.testing.assert_allclose(r @ f_sig, f_true, atol=0.006)
    np.testing.assert_allclose(r @ w_sig, w_true, atol=math.radians(1 / 128))
    assert not np.allclose(f_sig, f_true, atol=0.1)   # the mount really maps the axes
    assert acc["measurement_latency"] == pytest.approx(ideal.latency_s)


def test_hil_world_imu_reading_is_the_3d_model_at_the_lever_arm():
    cfg = Config()
    cfg = dataclasses.replace(cfg, hil=dataclasses.replace(cfg.hil, imu_lever_arm_m=(0.05, 0.2, -0.1)))
    scenario = load_scenario3d("turn")
    params = cfg.hil
    world = HilWorld(scenario, cfg, params, 0, bus=None)
    world.precompute(3.0)
    for t_hil in (0.5, 1.9, 2.37, 2.9):   # before the start, entering and in the turn
        m = world.vehicle_at(t_hil)
        v = Motion6(m.q[None], m.qd[None], m.qdd[None])
        f, w = world.imu_reading3d(t_hil)
        np.testing.assert_allclose(f, specific_force_vehicle3(v, np.array([0.05, 0.2, -0.1]), cfg.model3d_params())[0])
        np.testing.assert_allclose(w, vehicle_body_rates(v)[0][0])
    t_sample = float(world.imu.model.sample_times(1.0, 3.0)[7])
    f_grid, _ = world.imu_reading3d(t_sample)            # precomputed on the IMU's own grid
    world._imu_grid.clear()
    np.testing.assert_allclose(world.imu_reading3d(t_sample)[0], f_grid, atol=1e-12)
    assert abs(world.imu_reading3d(2.5)[0][0]) > 1.0     # the turn's lateral force reaches the IMU
    world.schedule_motion(5.0)                          # the motion now starts later: no stale grid
    assert abs(world.imu_reading3d(2.5)[0][0]) < 1e-9
    # aac emulate's chunks ahead of real time: every IMU instant of the chunk is precomputed
    # and is what the one-at-a-time path reads; earlier chunks are kept
    world.precompute_imu3d(6.0, 6.5)
    world.precompute_imu3d(6.5, 7.0)
    chunk = [float(t) for t in world.imu.model.sample_times(6.0, 7.0)]
    assert len(chunk) > 150 and all(t in world._imu_grid for t in chunk)
    ahead = {t: world.imu_reading3d(t) for t in chunk[::25]}
    world._imu_grid.clear()
    for t, (f, w) in ahead.items():
        np.testing.assert_allclose(world.imu_reading3d(t)[0], f, atol=1e-12)
        np.testing.assert_allclose(world.imu_reading3d(t)[1], w, atol=1e-12)
    assert max(abs(f[0]) for f, _ in ahead.values()) > 0.1  # in the turn (starting at 5 s)


# ---------------------------------------------------------------------------------------------
# plant
# ---------------------------------------------------------------------------------------------

def test_plant_scores_the_6dof_pose_with_the_world_form():
    """Legs of a known 6-DOF motion -> the plant's FK -> contact_world3 of that motion."""
    p = Object3DParams.from_planar(Config().model_params())
    plant = Plant(GEOMETRY, p.planar(), model3d=p)
    rng = np.random.default_rng(5)
    q2 = np.array([0.01, -0.015, 0.008, 0.12, -0.18, 0.05])
    qd2, qdd2 = rng.uniform(-0.3, 0.3, 6), rng.uniform(-3, 3, 6)
    vehicle = _random_vehicle(rng)
    pose = q2 + neutral_pose(GEOMETRY)
    jac = jacobian(GEOMETRY, pose)
    legs, rates = inverse_kinematics(GEOMETRY, pose), jac @ qd2
    accs = jac @ qdd2 + leg_second_order_term(GEOMETRY, pose, qd2)
    plant.pose6 = pose + 1e-3   # FK from a nearby pose
    plant.step(0.0, Motion6(vehicle.q[0], vehicle.qd[0], vehicle.qdd[0]), legs, rates, accs)
    rec = plant.record()
    want = contact_world3(vehicle, Motion6(q2[None], qd2[None], qdd2[None]), p)
    got = rec.contact3d
    for name in want._fields:
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-7, atol=1e-8, err_msg=name)
    np.testing.assert_allclose(rec.platform6.q[0], q2, atol=1e-10)
    # the planar columns: theta = rx, f_t = f_ty, m_r = m_x
    assert rec.platform.q[0, 2] == pytest.approx(q2[3], abs=1e-10)
    assert rec.contact.f_t[0] == pytest.approx(float(want.f_ty[0]), rel=1e-7)
    assert rec.contact.m_r[0] == pytest.approx(float(want.m_x[0]), rel=1e-6, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------

def test_firmware_motion_key():
    assert not FirmwareParams().is_3d
    assert FirmwareParams(planner="fmpa3d").is_3d                   # auto: a 6-DOF-only planner
    assert FirmwareParams(planner="washout", motion="3d").is_3d
    assert not FirmwareParams(planner="washout").is_3d
    with pytest.raises(ValueError, match="firmware.motion"):
        FirmwareParams(motion="6dof")
    with pytest.raises(ValueError, match="set firmware.motion = '3d'"):
        FirmwareParams(planner="fmpa3d", motion="planar")
    with pytest.raises(ValueError, match="no 6-DOF form"):
        FirmwareParams(planner="fmpa3", motion="3d")
    with pytest.raises(ValueError, match="r_imu_vehicle_m"):
        FirmwareParams(r_imu_vehicle_m=(0.1,))
    assert FirmwareParams(r_imu_vehicle_m=(0.2, -0.1)).r_imu_vehicle_3d_m == (0.0, 0.2, -0.1)
    with pytest.raises(ValueError, match="output_gate_speed_3d_m_s"):
        FirmwareParams(output_gate_speed_3d_m_s=(0.05, 0.01))
    with pytest.raises(ValueError, match="gyro_process_noise_psd_3d"):
        EstimatorParams(gyro_process_noise_psd_3d=-1.0).validate()
    with pytest.raises(ValueError, match="hil.imu_lever_arm_m"):
        HilParams(imu_lever_arm_m=(0.1, 0.2, 0.3, 0.4))
    name, cfg = firmware_config3d("fmpa3", Config())
    assert name == "fmpa3d" and cfg.firmware.motion == "3d" and cfg.firmware.planner == "fmpa3d"
    with pytest.raises(ValueError, match="no 3-D form"):
        firmware_config3d("oca", Config())


def test_output_lead_terms_of_each_form():
    """The 6-DOF firmware's output stage takes the *_3d values where set; the planar one never."""
    corners = dict(output_lead_3d_s=0.03, lead_acceleration_3d_hz=5.0, lead_jerk_3d_hz=8.0)
    planar = FirmwareParams(**corners)
    assert planar.output_lead_terms() == (planar.output_lead_s, planar.lead_acceleration_hz, planar.lead_jerk_hz)
    assert FirmwareParams(planner="fmpa3d", **corners).output_lead_terms() == (0.03, 5.0, 8.0)
    default3d = FirmwareParams(planner="fmpa3d", lead_jerk_hz=6.0)   # None (the jerk's): the planar value
    assert default3d.output_lead_terms() == (0.01, 5.0, 6.0)
    inherit = FirmwareParams(planner="fmpa3d", lead_acceleration_3d_hz=None)
    assert inherit.output_lead_terms()[1] == inherit.lead_acceleration_hz
    unset = FirmwareParams(planner="fmpa3d", output_lead_3d_s=None, output_lead_s=0.03)
    assert unset.output_lead_terms()[0] == 0.03
    for key, value in (("output_lead_3d_s", -0.01), ("output_lead_3d_s", 0.6), ("lead_jerk_hz", -1.0),
                       ("lead_jerk_3d_hz", math.nan), ("lead_acceleration_3d_hz", -2.0)):
        with pytest.raises(ValueError, match=f"firmware.{key}"):
            FirmwareParams(**{key: value})


def test_the_6dof_planner_plans_within_the_tilt_rate_share():
    """firmware.tilt_rate_share_3d scales the tilt-rate limit fmpa3d is built with in the 6-DOF
    firmware (mpc3d keeps the whole limit); the limiter keeps the whole limit, the other limits are
    the limiter's; out of (0, 1]: the key's error."""
    import can
    from firmware_py.app import Firmware, FirmwareConfig
    from hal.clock import SimulatedClock

    limits = Config().limits3d()
    bus = can.Bus(interface="virtual", channel="test-tilt-rate-share")
    try:
        fw = Firmware(FirmwareConfig(firmware=FirmwareParams(planner="fmpa3d", tilt_rate_share_3d=0.6)), bus,
                      SimulatedClock(0.0))
        planned = fw.planner.limits
        assert planned.tilt_rate_max_rad_s == pytest.approx(0.6 * limits.tilt_rate_max_rad_s)
        assert dataclasses.replace(planned, tilt_rate_max_rad_s=limits.tilt_rate_max_rad_s) == limits
        assert fw.limiter.limits.tilt_rate_max_rad_s == limits.tilt_rate_max_rad_s
        mpc = Firmware(FirmwareConfig(firmware=FirmwareParams(planner="mpc3d", tilt_rate_share_3d=0.6)), bus,
                       SimulatedClock(0.0))
        assert mpc.planner.limits == limits   # fmpa3d's only
    finally:
        bus.shutdown()
    for value in (0.0, -0.5, 1.2, math.nan):
        with pytest.raises(ValueError, match="firmware.tilt_rate_share_3d"):
            FirmwareParams(tilt_rate_share_3d=value)


def test_the_base_force_rate_is_the_derivative_of_the_carried_force():
    """f_O' (what the 3-D firmware hands fmpa3d as f_vehicle_rate) against central differences of
    f_O along a smooth motion; with alpha1' zeroed the alpha' x r term is the only difference."""
    r = (0.05, 0.2, -0.1)

    def path(t):
        f = (0.3 * math.sin(1.3 * t), -2.0 * math.cos(0.7 * t), 9.81 + 0.4 * math.sin(2.1 * t))
        fd = (0.39 * math.cos(1.3 * t), 1.4 * math.sin(0.7 * t), 0.84 * math.cos(2.1 * t))
        w = (0.2 * math.sin(3.0 * t), 0.1 * math.cos(2.0 * t), 0.5 * math.sin(0.9 * t))
        a = (0.6 * math.cos(3.0 * t), -0.2 * math.sin(2.0 * t), 0.45 * math.cos(0.9 * t))
        j = (-1.8 * math.sin(3.0 * t), -0.4 * math.cos(2.0 * t), -0.405 * math.sin(0.9 * t))
        return f, fd, w, a, j

    h = 1e-5
    for t in (0.1, 0.8, 1.7, 2.9):
        f, fd, w, a, j = path(t)
        plus = base_specific_force3_scalar(*path(t + h)[0:1], path(t + h)[2], path(t + h)[3], r)
        minus = base_specific_force3_scalar(*path(t - h)[0:1], path(t - h)[2], path(t - h)[3], r)
        numeric = [(p_ - m_) / (2 * h) for p_, m_ in zip(plus, minus)]
        np.testing.assert_allclose(base_specific_force3_rate_scalar(fd, w, a, j, r), numeric, atol=1e-6)
        without = base_specific_force3_rate_scalar(fd, w, a, (0.0, 0.0, 0.0), r)
        np.testing.assert_allclose(np.subtract(without, numeric), np.cross(j, r), atol=1e-6)


# ---------------------------------------------------------------------------------------------
# end to end
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def turn_runs():
    """The turn's entry (1.6 s: lead-in, clothoid, the start of the arc) in the HIL, seed 0."""
    cfg = Config()
    cfg = dataclasses.replace(cfg, hil=dataclasses.replace(cfg.hil, duration_s=1.6))
    scenario = load_scenario3d("turn", cfg.scenario.scenarios3d(), cfg.scenario)
    return {p: run_hil(scenario, p, cfg, seed=0) for p in ("unactuated", "fmpa3")}


def test_hil_turn_end_to_end(turn_runs):
    still, active = turn_runs["unactuated"], turn_runs["fmpa3"]
    mu0, mu1 = still.metrics["mu_peak"], active.metrics["mu_peak"]
    print(f"HIL turn entry, seed 0: unactuated {mu0:.4f}, fmpa3d {mu1:.4f}")
    assert mu0 > 0.25                       # the entry is in the window
    assert mu1 < 0.3 * mu0                  # the 6-DOF firmware compensates in the loop (0.14x with the force rate)
    assert active.diagnostics["bringup_complete"]
    assert active.firmware_counters["faults"] == 0 and active.firmware_counters["planner_errors"] == 0
    m = active.metrics
    assert math.radians(8.0) < m["tilt_peak_rad"] < math.radians(25.5)   # rolled into the turn
    # the actual motion (the drives' legs, not the limiter's reference) within the limits, with
    # the drives' small overshoot
    limits = Config().limits3d()
    assert m["tilt_rate_peak_rad_s"] < 1.05 * limits.tilt_rate_max_rad_s
    assert m["stroke_peak_m"] < limits.stroke_max_m
    assert GEOMETRY.leg_min_m < m["leg_min"] and m["leg_max"] < GEOMETRY.leg_max_m
    assert still.metrics["tilt_peak_rad"] < math.radians(0.5)


def test_hil_turn_with_a_1khz_imu_is_as_good_as_with_a_200hz_one():
    """The whole turn with an IMU five times faster than configured: the estimator measures the
    rate, sets its noise from it and, above 3.5x, handles a gated step by reopening the
    channel's covariance instead of the hard re-initialisation after 4 samples (4 ms there).
    Seed 9: 0.027 (0.062 with the re-initialisation, the lever-arm transfer off at the
    clothoids' kinks; 200 Hz seeds 5-7: 0.025-0.030)."""
    cfg = Config()
    cfg = dataclasses.replace(cfg, hil=dataclasses.replace(
        cfg.hil, imu=dataclasses.replace(cfg.hil.imu, rate_hz=1000.0)))
    scenario = load_scenario3d("turn", cfg.scenario.scenarios3d(), cfg.scenario)
    r = run_hil(scenario, "fmpa3", cfg, seed=9)
    c = r.firmware_counters
    print(f"HIL turn, 1 kHz IMU, seed 9: fmpa3d {r.metrics['mu_peak']:.4f}, counters rate "
          f"{c['imu_sample_rate_hz']} / {c['estimator_noise_rate_hz']} Hz")
    assert abs(c["imu_sample_rate_hz"] - 1000) <= 20
    assert r.metrics["mu_peak"] <= 0.04


def test_hil3d_trajectory_columns(turn_runs):
    cols = turn_runs["fmpa3"].columns()
    for name in ("t", "y1", "z1", "theta1", "y2", "z2", "theta2", "f_t", "f_n", "m_r", "mu", "n_min", "L",
                 "x1", "rx1", "ry1", "rz1", "x2", "rx2", "ry2", "rz2", "f_tx", "f_ty",
                 "leg1", "leg6", "cmd_leg1", "cmd_leg6"):
        assert name in cols, name
    np.testing.assert_array_equal(cols["theta1"], cols["rx1"])
    np.testing.assert_array_equal(cols["theta2"], cols["rx2"])
    np.testing.assert_array_equal(cols["f_t"], cols["f_ty"])
    np.testing.assert_allclose(cols["mu"], np.hypot(cols["f_tx"], cols["f_ty"]) / cols["f_n"], rtol=1e-12)
    assert np.max(np.abs(cols["ry2"])) > math.radians(8.0)     # the tray rolled: a 6-DOF pose
    assert np.max(np.abs(cols["rz1"])) > 0.2                   # and the vehicle turned


@pytest.fixture(scope="module")
def brake_runs():
    """brake-in-turn, seed 3 (not tuned on), HIL: the defaults, and the output stage of before
    (the setpoints' jerk limit 1000 m/s^3, a 46 ms output lead, fmpa3d planning to 0.87 of the
    tilt-rate limit)."""
    cfg = Config()
    scenario = load_scenario3d("brake-in-turn", cfg.scenario.scenarios3d(), cfg.scenario)
    before = config_from_dict({"actuator": {"j_max_m_s3": 1000.0},
                               "firmware": {"output_lead_3d_s": 0.046, "tilt_rate_share_3d": 0.87}})
    runs = {name: run_hil(scenario, "fmpa3", c, seed=3) for name, c in (("default", cfg), ("before", before))}
    flat = contact_world3(runs["default"].record.vehicle6, Motion6.zeros(runs["default"].t_s.shape),
                          cfg.model3d_params())
    runs["mu_flat"] = float(np.max(flat.mu))
    return runs


def test_hil_brake_in_turn_the_setpoints_follow_the_tilt_rate_plateau(brake_runs):
    """With the setpoints' jerk limit at 20000 m/s^3 Ruckig no longer reshapes the lag-inverted
    command, and fmpa3d plans to the whole tilt-rate limit: the object slides at half the figure
    of the output stage of before (measured 0.043 against 0.086) and at 0.12x the flat tray; the
    tray's tilt rate overshoots the 1.5 rad/s limit less."""
    mu_flat = brake_runs["mu_flat"]
    m, m0 = brake_runs["default"].metrics, brake_runs["before"].metrics
    print(f"HIL brake-in-turn seed 3: flat {mu_flat:.4f}, stage of before {m0['mu_peak']:.4f} "
          f"({m0['tilt_rate_peak_rad_s']:.2f} rad/s), default {m['mu_peak']:.4f} "
          f"({m['tilt_rate_peak_rad_s']:.2f} rad/s)")
    assert brake_runs["default"].firmware_counters["faults"] == 0
    assert m["mu_peak"] < 0.7 * m0["mu_peak"]
    assert m["mu_peak"] < 0.2 * mu_flat
    assert m["tilt_rate_peak_rad_s"] < m0["tilt_rate_peak_rad_s"]
