"""The IMU as it is (issue 9 item 5, issue 10 item 5): the emulator's clock, mount and J1939
address; the firmware's receive timestamps, mount mapping, bring-up calibration and ZUPT; the
HIL figures with accelerometer biases.

Seeds here are not the ones the defaults were tuned on (benchmarks/bench_imu_mismatch.py uses
100..110).
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.codec import Codec
from bus.messages import build_table, j1939_frame_id, PGN_ACC, PGN_ARI, DEFAULT_IMU_PRIORITY
from firmware_py.estimator import VehicleMotionEstimator
from firmware_py.imu_bias import (CalibrationStatus, ImuBiasEstimator, ImuBiasParams,
                                  gravity_in_vehicle)
from firmware_py.model import ObjectParams, PlanarMotion
from hal.clock import MonotonicClock, SimulatedClock
from hal.dispatch import FrameClock, FrameDispatcher
from hal.imu import ImuParams, ImuSource, axes_matrix, mount_rotation, rotation_from_vector
from hil.drive_node import Outbox
from hil.harness import HilParams, ImuVariationParams, run_hil
from hil.imu_model import ImuModel, ImuModelParams
from hil.imu_node import ImuNode, imu_codec
from hil.vehicle import load_scenario
from tools.config import ConfigError, config_from_dict, load_config

G = 9.81
DIRS = ("right", "left", "forward", "back", "up", "down")
ALL_AXES = [f"x_{a}_y_{b}_z_{c}" for a, b, c in itertools.product(DIRS, repeat=3)
            if len({a.replace("left", "right").replace("back", "forward").replace("down", "up"),
                    b.replace("left", "right").replace("back", "forward").replace("down", "up"),
                    c.replace("left", "right").replace("back", "forward").replace("down", "up")}) == 3]
QUIET = dict(accel_noise_density_m_s2_rt_hz=0.0, gyro_noise_density_rad_s_rt_hz=0.0,
             accel_bias_random_walk_m_s2_rt_s=0.0, gyro_bias_random_walk_rad_s_rt_s=0.0)


class Decoded:
    """What the dispatcher hands a sink: name, values, the frame's timestamp."""

    def __init__(self, d, timestamp):
        self.name, self.values, self.timestamp = d.name, d.values, timestamp


# ------------------------------------------------------------------------------------------
# the emulator's clock
# ------------------------------------------------------------------------------------------

def test_free_running_clock_rate_and_phase_set_the_sample_and_frame_times():
    params = ImuModelParams(rate_hz=200.0, clock_rate_offset=-0.015, clock_phase_s=0.0021, **QUIET)
    model = ImuModel(params)
    ts = model.sample_times(0.0, 1.0)
    assert ts[0] == pytest.approx(0.0021)
    assert np.diff(ts) == pytest.approx(1.0 / 197.0, rel=1e-12)
    assert len(ts) == math.floor((1.0 - 0.0021) * 197.0) + 1
    out = Outbox()
    node = ImuNode(out, lambda t: PlanarMotion.zeros(), ObjectParams(), imu_params=params)
    node.advance(1.0)
    frames = out.pop_due(1.0)
    stamps = sorted({round(m.timestamp, 12) for m in frames})
    assert stamps == pytest.approx(ts[ts + 0.003 <= 1.0] + 0.003, abs=1e-12)  # t_sample + latency
    assert len(frames) == 2 * len(stamps)
    assert node.next_publish_s == pytest.approx(ts[len(stamps)] + 0.003)


def test_variation_is_seeded_and_bounded():
    v = ImuVariationParams()
    base = ImuModelParams()
    a, tilt_a = v.draw(base, 7)
    b, tilt_b = v.draw(base, 7)
    c, _ = v.draw(base, 8)
    assert a == b and np.array_equal(tilt_a, tilt_b) and a != c
    draws = [v.draw(base, s) for s in range(200)]
    offsets = np.array([d.clock_rate_offset for d, _ in draws])
    phases = np.array([d.clock_phase_s * d.effective_rate_hz for d, _ in draws])
    biases = np.array([d.accel_bias_3d_m_s2 for d, _ in draws])
    tilts = np.array([t for _, t in draws])
    assert np.abs(offsets).max() <= 0.01 and np.abs(offsets).max() > 0.009
    assert phases.min() >= 0.0 and phases.max() < 1.0 and phases.max() > 0.95   # any phase
    assert np.abs(biases).max() <= 0.1 + 1e-12 and np.abs(tilts[:, :2]).max() <= math.radians(0.5)
    none, tilt0 = ImuVariationParams.none().draw(base, 7)
    assert none.clock_rate_offset == none.clock_phase_s == 0.0 and not tilt0.any()
    assert none.accel_bias_3d_m_s2 == base.accel_bias_3d_m_s2 and none.gyro_bias_3d_rad_s == base.gyro_bias_3d_rad_s


# ------------------------------------------------------------------------------------------
# mount mapping
# ------------------------------------------------------------------------------------------

def test_axes_names():
    assert len(ALL_AXES) == 48
    assert np.array_equal(axes_matrix("x_right_y_forward_z_up"), np.eye(3))
    # an ISO 8855 IMU mounted along the vehicle: its x forward, y left, z up
    a = np.array(axes_matrix("x_forward_y_left_z_up"))
    assert np.array_equal(a @ [1, 0, 0], [0, 1, 0]) and np.array_equal(a @ [0, 1, 0], [-1, 0, 0])
    assert np.linalg.det(a) == pytest.approx(1.0)
    for bad in ("x_right_y_right_z_up", "x_up_y_forward", "y_right_x_forward_z_up", "x_r_y_f_z_u", 3):
        with pytest.raises(ValueError, match="IMU axes"):
            axes_matrix(bad)
    with pytest.raises(ConfigError, match="firmware.imu"):
        config_from_dict({"firmware": {"imu": {"axes": "x_right_y_right_z_up"}}})


@settings(max_examples=40, deadline=None)
@given(axes=st.sampled_from(ALL_AXES),
       tilt=st.tuples(*[st.floats(-0.05, 0.05)] * 3),
       f=st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(2, 14)),
       w=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)))
def test_mount_round_trip_emulator_to_firmware_gives_the_vehicle_frame_truth(axes, tilt, f, w):
    """The emulator turns vehicle-frame truth into signal axes with a mount; the firmware's
    ImuSource configured with the same mount gets the truth back (to the J1939 resolution)."""
    r = mount_rotation(axes, tilt)
    assert r @ r.T == pytest.approx(np.eye(3), abs=1e-12)
    f_sig, w_sig = r.T @ np.array(f), r.T @ np.array(w)
    codec = imu_codec()
    acc = codec.encode("ACC", {"lateral_acceleration": f_sig[0], "longitudinal_acceleration": f_sig[1],
                               "vertical_acceleration": f_sig[2], "lateral_acceleration_fom": 0,
                               "longitudinal_acceleration_fom": 0, "vertical_acceleration_fom": 0,
                               "measurement_latency": 0.003})
    ari = codec.encode("ARI", {"pitch_rate": w_sig[0], "roll_rate": w_sig[1], "yaw_rate": w_sig[2],
                               "pitch_rate_fom": 0, "roll_rate_fom": 0, "yaw_rate_fom": 0,
                               "measurement_latency": 0.003})
    src = ImuSource(None, SimulatedClock(), ImuParams(axes=axes, mount_tilt_rad=tilt, stuck_samples=0))
    src.feed(codec.decode(acc), 1.0)
    src.feed(codec.decode(ari), 1.0)
    (reading,) = src.take_new()
    assert reading.f_imu_vehicle_3d == pytest.approx(f, abs=0.005 * math.sqrt(3) + 1e-9)
    assert reading.omega_vehicle_3d == pytest.approx(w, abs=math.radians(1 / 128) * math.sqrt(3))
    assert reading.f_imu_vehicle == pytest.approx(f[1:], abs=0.009)
    assert reading.omega1_rad_s == pytest.approx(w[0], abs=math.radians(1 / 128) * math.sqrt(3))


def _standstill_readings(axes_emulator, axes_firmware, seconds=0.6, seed=1, tilt=(0, 0, 0),
                         bias=(0.0, 0.0, 0.0), gyro=(0.0, 0.0, 0.0), floor=(0.0, 0.0)):
    """Readings of an emulated IMU at rest on a floor of slope (pitch, roll), as the firmware's
    ImuSource (mount axes_firmware) decodes them."""
    out = Outbox()
    g_vehicle = gravity_in_vehicle(G, *floor)
    params = ImuModelParams(accel_bias_m_s2=bias, gyro_bias_rad_s=gyro)
    node = ImuNode(out, lambda t: PlanarMotion.zeros(), ObjectParams(), imu_params=params,
                   rng=np.random.default_rng(seed), axes=axes_emulator, mount_tilt_rad=tilt)
    r_sig = node.r_mount.T
    node.ideal_signal_reading = lambda t: (r_sig @ g_vehicle, np.zeros(3))
    node.advance(seconds)
    src = ImuSource(None, SimulatedClock(), ImuParams(axes=axes_firmware, stuck_samples=0))
    readings = []
    codec = imu_codec()
    for msg in out.pop_due(seconds):
        src.feed(codec.decode(msg), msg.timestamp)
        readings += src.take_new()
    return readings


def _calibrate(readings, params=ImuBiasParams()):
    est = ImuBiasEstimator(params, G)
    for r in readings:
        est.update(r.t_sample_s, r.f_imu_vehicle_3d, r.omega_vehicle_3d)
    est.end_bring_up()
    return est


def test_a_wrong_vertical_mapping_is_caught_at_bring_up_a_horizontal_swap_is_not():
    ok = _calibrate(_standstill_readings("x_forward_y_left_z_up", "x_forward_y_left_z_up"))
    assert ok.status == CalibrationStatus.CALIBRATED and ok.gravity_error_m_s2 < 0.05
    for wrong in ("x_forward_y_left_z_down", "x_forward_y_up_z_left", "x_up_y_left_z_forward"):
        est = _calibrate(_standstill_readings("x_forward_y_left_z_up", wrong))
        assert est.status == CalibrationStatus.GRAVITY_MISMATCH and not est.usable
        assert est.gravity_error_m_s2 > 9.0
    # gravity has no horizontal component: swapping forward and left cannot be seen at rest
    est = _calibrate(_standstill_readings("x_forward_y_left_z_up", "x_left_y_forward_z_up"))
    assert est.status == CalibrationStatus.CALIBRATED


# ------------------------------------------------------------------------------------------
# J1939 source address and priority
# ------------------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(sa=st.integers(0, 0xFD), other=st.integers(0, 0xFD), priority=st.integers(0, 7))
def test_the_configured_source_address_is_accepted_at_any_priority_others_are_not(sa, other, priority):
    firmware_codec = Codec(build_table(imu_source_address=sa))
    emulator = imu_codec(sa, priority)
    node = ImuNode(Outbox(), lambda t: PlanarMotion.zeros(), ObjectParams(), codec=emulator)
    assert node.codec.table.get("ACC").frame_id == j1939_frame_id(priority, PGN_ACC, sa)
    out = Outbox()
    node.outbox = out
    node.advance(0.01)
    msgs = out.pop_due(0.01)
    assert msgs and all(m.arbitration_id >> 26 == priority and m.arbitration_id & 0xFF == sa for m in msgs)
    src = ImuSource(None, SimulatedClock(), ImuParams(source_address=sa, stuck_samples=0))
    for m in msgs:
        d = firmware_codec.try_decode(m)
        assert d.ok and d.name in ("ACC", "ARI")
        src.feed(d, m.timestamp)
    assert src.accepted == len(msgs) // 2
    if other != sa:
        foreign = msgs[0].__class__(arbitration_id=j1939_frame_id(priority, PGN_ARI, other),
                                    is_extended_id=True, data=msgs[1].data)
        assert not firmware_codec.try_decode(foreign).ok


def test_firmware_source_address_is_configuration():
    from firmware_py.app import Firmware
    cfg = config_from_dict({"firmware": {"imu": {"source_address": 0xE2}}})
    fw = Firmware(cfg, _NullBus(), SimulatedClock())
    assert fw.codec.table.get("ACC").frame_id & 0xFF == 0xE2
    with pytest.raises(ConfigError, match="source_address"):
        config_from_dict({"firmware": {"imu": {"source_address": 0xFE}}})


def test_a_drive_tpdo1_layout_read_at_bring_up_keeps_the_configured_imu_address():
    """The message table rebuilt for a drive whose TPDO1 is mapped [statusword, position] still
    decodes the IMU at its configured source address (and no longer at the default one)."""
    from firmware_py.app import Firmware
    cfg = config_from_dict({"firmware": {"imu": {"source_address": 0xE2}}})
    fw = Firmware(cfg, _NullBus(), SimulatedClock())
    codec = fw._configured_codec({1: (16, 0, 6)})
    assert codec.table.get("ACC").frame_id & 0xFF == 0xE2
    assert codec.table.get("ARI").frame_id & 0xFF == 0xE2


class _NullBus:
    def recv(self, timeout=None):
        return None

    def send(self, msg, timeout=None):
        pass


# ------------------------------------------------------------------------------------------
# receive timestamps
# ------------------------------------------------------------------------------------------

def test_frame_clock_same_time_base_is_used_directly():
    fc = FrameClock(allow_offset=False)
    fc.observe(1.0012, 1.005)
    assert fc.local_time(1.0012, 1.005) == 1.0012      # the frame's own receive time
    assert fc.local_time(0.0, 1.005) == 1.005           # no timestamp: the drain time
    assert fc.local_time(1.2, 1.005) == 1.005           # never later than the drain
    assert fc.local_time(1.7e9, 1.005) == 1.005         # another time base, no offset allowed


def test_frame_clock_estimates_the_offset_of_another_time_base_and_distrusts_a_wrong_rate():
    rng = np.random.default_rng(3)
    fc = FrameClock()
    offset = 1.7e9
    errors = []
    for k in range(400):                        # 2 s: frames arrive at random, drained each 5 ms
        t_arrive = k * 0.005 + rng.uniform(0.0, 0.005)
        t_drain = (k + 1) * 0.005 + rng.exponential(0.001)
        fc.observe(t_arrive + offset, t_drain)
        if k > 150:
            errors.append(fc.local_time(t_arrive + offset, t_drain) - t_arrive)
    assert fc.trusted
    assert max(abs(e) for e in errors) < 0.5e-3     # vs up to 5 ms with the drain time
    slow = FrameClock()
    for k in range(400):                            # a bus clock running at half our rate
        slow.observe(1.7e9 + 0.5 * k * 0.005, k * 0.005)
    assert not slow.trusted and slow.local_time(1.7e9 + 1.0, 2.0) == 2.0


def test_imu_sample_time_is_frame_timestamp_less_latency_not_the_drain_time():
    import can
    import uuid
    channel = f"t-{uuid.uuid4().hex}"
    fw_bus, peer = (can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) for _ in range(2))
    try:
        clock = SimulatedClock(10.0)
        disp = FrameDispatcher(fw_bus, clock)
        src = ImuSource(disp, clock, ImuParams(stuck_samples=0))
        codec = imu_codec()
        for name, vals in (("ACC", {"lateral_acceleration": 0.0, "longitudinal_acceleration": 0.5,
                                    "vertical_acceleration": G, "lateral_acceleration_fom": 0,
                                    "longitudinal_acceleration_fom": 0, "vertical_acceleration_fom": 0,
                                    "measurement_latency": 0.0025}),
                           ("ARI", {"pitch_rate": 0.0, "roll_rate": 0.0, "yaw_rate": 0.0,
                                    "pitch_rate_fom": 0, "roll_rate_fom": 0, "yaw_rate_fom": 0,
                                    "measurement_latency": 0.0025})):
            msg = codec.encode(name, vals)
            msg.timestamp = 9.9987                   # received 1.3 ms before the drain at 10.0
            peer.send(msg)
        disp.poll()
        (r,) = src.take_new()
        assert r.t_received_s == pytest.approx(9.9987)
        assert r.t_sample_s == pytest.approx(9.9987 - 0.0025)
        drain = ImuSource(None, clock, ImuParams(stuck_samples=0, receive_timestamp="drain"))
        assert drain._frame_clock is None
    finally:
        fw_bus.shutdown()
        peer.shutdown()


# ------------------------------------------------------------------------------------------
# bias estimation and ZUPT
# ------------------------------------------------------------------------------------------

def _feed_model(est, model, t0, t1, f_vehicle, w_vehicle=(0.0, 0.0, 0.0)):
    for t in model.sample_times(t0, t1):
        s = model.sample_3d(t, f_vehicle(t) if callable(f_vehicle) else f_vehicle, w_vehicle)
        est.update(t, s.f_measured_3d, s.omega_measured_3d)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_bring_up_calibration_converges_to_the_combined_offset(seed):
    """0.5 s at rest: gyro bias within 3e-4 rad/s, the combined force offset (bias + g * tilt)
    within 0.006 m/s^2 (4 sigma of the 100-sample mean of 0.0175 m/s^2 noise)."""
    rng = np.random.default_rng(seed)
    bias = rng.uniform(-0.3, 0.3, 3)
    gyro = rng.uniform(-0.01, 0.01, 3)
    tilt = np.array([*rng.uniform(-0.01, 0.01, 2), 0.0])
    model = ImuModel(ImuModelParams(accel_bias_m_s2=tuple(bias), gyro_bias_rad_s=tuple(gyro),
                                    clock_rate_offset=0.007), rng)
    r = rotation_from_vector(tilt)
    f_at_rest = r.T @ gravity_in_vehicle(G)
    est = ImuBiasEstimator(ImuBiasParams(), G)
    _feed_model(est, model, 0.0, 0.6, f_at_rest)
    assert est.status == CalibrationStatus.CALIBRATED and est.t_calibrated_s < 0.52
    expected = f_at_rest + bias - gravity_in_vehicle(G)
    assert est.accel_offset_m_s2 == pytest.approx(expected, abs=0.006)
    assert est.gyro_bias_rad_s == pytest.approx(gyro, abs=3e-4)
    fc, wc = est.correct(f_at_rest + bias, gyro)
    assert fc == pytest.approx(gravity_in_vehicle(G), abs=0.006)
    # what it cannot do: tell the tilt from the bias. Read as a tilt, the same offset:
    assert est.equivalent_tilt_rad[0] == pytest.approx(math.atan2(f_at_rest[1] + bias[1], f_at_rest[2] + bias[2]), abs=1e-3)


def test_an_unconfigured_floor_slope_is_taken_for_an_offset_a_configured_one_is_not():
    slope = math.radians(2.0)
    model = ImuModel(ImuModelParams(**QUIET, accel_quantisation_m_s2=0.0), np.random.default_rng(0))
    f = gravity_in_vehicle(G, slope, 0.0)
    blind = ImuBiasEstimator(ImuBiasParams(), G)
    _feed_model(blind, model, 0.0, 0.6, f)
    assert blind.accel_offset_m_s2[1] == pytest.approx(G * math.sin(slope), abs=1e-6)   # 0.34 m/s^2
    told = ImuBiasEstimator(ImuBiasParams(floor_pitch_rad=slope), G)
    model2 = ImuModel(ImuModelParams(**QUIET, accel_quantisation_m_s2=0.0), np.random.default_rng(0))
    _feed_model(told, model2, 0.0, 0.6, f)
    assert told.accel_offset_m_s2 == pytest.approx(np.zeros(3), abs=1e-6)


def test_motion_during_bring_up_delays_the_calibration_and_activation_ends_it():
    model = ImuModel(ImuModelParams(), np.random.default_rng(2))
    est = ImuBiasEstimator(ImuBiasParams(), G)
    _feed_model(est, model, 0.0, 1.0, lambda t: np.array([0.0, 2.0 * math.sin(6 * t), G]))
    assert est.status == CalibrationStatus.CALIBRATING and est.moving_blocks >= 3
    _feed_model(est, model, 1.0, 1.3, np.array([0.0, 0.0, G]))
    assert est.end_bring_up() == CalibrationStatus.INCOMPLETE       # 0.3 s still: not enough
    assert est.correct((0.1, 0.2, G), (0.01, 0.0, 0.0)) == ((0.1, 0.2, G), (0.01, 0.0, 0.0))


def test_zupt_tracks_a_slow_gyro_and_vertical_drift_and_ignores_motion():
    """Drifting biases (100x the datasheet's random walk), standstills of 3 s between drives of
    2 s: the gyro bias and the vertical offset follow; drives (and a steady acceleration that
    looks still) are not taken for standstill."""
    p = ImuModelParams(accel_bias_random_walk_m_s2_rt_s=5e-3, gyro_bias_random_walk_rad_s_rt_s=1e-3)
    model = ImuModel(p, np.random.default_rng(5))
    est = ImuBiasEstimator(ImuBiasParams(zupt_accel_random_walk_m_s2_rt_s=5e-3,
                                         zupt_gyro_random_walk_rad_s_rt_s=1e-3), G)
    _feed_model(est, model, 0.0, 0.6, np.array([0.0, 0.0, G]))
    est.end_bring_up()
    assert est.calibrated
    t = 0.6
    errors_g, errors_z, frozen_g, frozen_z = [], [], [], []
    g0, z0 = est.gyro_bias_rad_s[0], est.accel_offset_m_s2[2]
    for _ in range(12):
        _feed_model(est, model, t, t + 2.0, lambda tt: np.array([0.0, 2.0 * math.sin(3 * tt), G]),
                    (0.3 * math.cos(3 * t), 0.0, 0.0))
        t += 2.0
        _feed_model(est, model, t, t + 3.0, np.array([0.0, 0.0, G]))
        t += 3.0
        errors_g.append(est.gyro_bias_rad_s[0] - model.gyro_bias_3d_rad_s[0])
        errors_z.append(est.accel_offset_m_s2[2] - model.accel_bias_3d_m_s2[2])
        frozen_g.append(g0 - model.gyro_bias_3d_rad_s[0])
        frozen_z.append(z0 - model.accel_bias_3d_m_s2[2])
    rms = lambda e: float(np.sqrt(np.mean(np.square(e[2:]))))  # noqa: E731
    print(f"ZUPT rms error gyro {rms(errors_g):.2e} (frozen {rms(frozen_g):.2e}) rad/s, "
          f"vertical {rms(errors_z):.2e} (frozen {rms(frozen_z):.2e}) m/s^2")
    assert est.zupt_updates >= 10
    assert rms(frozen_g) > 4e-3 and rms(errors_g) < 0.25 * rms(frozen_g)
    assert rms(frozen_z) > 0.01 and rms(errors_z) < 0.5 * rms(frozen_z)
    # a steady 1 m/s^2 acceleration for 3 s: still-looking blocks, rejected by the gate
    before = est.accel_offset_m_s2.copy()
    rejected = est.zupt_rejected
    _feed_model(est, model, t, t + 3.0, np.array([0.0, 1.0, G]))
    _feed_model(est, model, t + 3.0, t + 3.5, lambda tt: np.array([0.0, 3.0 * math.sin(9 * tt), G]))
    assert est.zupt_rejected == rejected + 1
    assert est.accel_offset_m_s2[1] == pytest.approx(before[1], abs=0.01)


def test_tilt_mode_and_bias_mode_make_the_same_small_error_when_their_assumption_is_wrong():
    """A true mount tilt of 1.75 deg (0.3 m/s^2 of gravity): 'tilt' undoes it exactly while the
    vehicle accelerates at 4 m/s^2; 'bias' leaves f_y right and f_z off by about f_y * 0.3 / g."""
    tilt = np.array([0.0306, 0.0, 0.0])
    r = rotation_from_vector(tilt)
    errs = {}
    for mode in ("tilt", "bias"):
        model = ImuModel(ImuModelParams(**QUIET, accel_quantisation_m_s2=0.0), np.random.default_rng(0))
        est = ImuBiasEstimator(ImuBiasParams(horizontal_offset_as=mode), G)
        _feed_model(est, model, 0.0, 0.6, r.T @ gravity_in_vehicle(G))
        f_true = np.array([0.0, 4.0, G])
        fc, _ = est.correct(r.T @ f_true, (0.0, 0.0, 0.0))
        errs[mode] = np.array(fc) - f_true
    assert np.abs(errs["tilt"]).max() < 1e-9
    assert abs(errs["bias"][1]) < 0.01 and errs["bias"][2] == pytest.approx(-4.0 * 0.0306, rel=0.05)


def test_estimator_shift_moves_only_the_measured_channels():
    est = VehicleMotionEstimator()
    est.shift(1.0, 1.0, 1.0)                     # before the first sample: nothing to move
    for k in range(50):
        est.update(k * 0.005, (0.3, G + 0.1), 0.01)
    before = est.estimate_at(0.25)
    est.shift(-0.3, -0.1, -0.01)
    after = est.estimate_at(0.25)
    assert after.f_imu_vehicle == pytest.approx(before.f_imu_vehicle - np.array([0.3, 0.1]), abs=1e-12)
    assert after.omega1_rad_s == pytest.approx(before.omega1_rad_s - 0.01, abs=1e-12)
    assert after.alpha1_rad_s2 == before.alpha1_rad_s2
    assert est.update(0.25, (0.0, G), 0.0)       # the corrected reading passes the gate
    with pytest.raises(ValueError, match="d_f_y"):
        est.shift(math.nan, 0.0, 0.0)


def test_bias_params_are_checked():
    for key, value in (("calibration_s", 0.0), ("block_s", -1.0), ("horizontal_offset_as", "both"),
                       ("floor_pitch_rad", 1.0), ("zupt_gyro_random_walk_rad_s_rt_s", -1.0)):
        with pytest.raises(ConfigError, match=f"firmware.imu_bias.{key}"):
            config_from_dict({"firmware": {"imu_bias": {key: value}}})
    with pytest.raises(ConfigError, match="calibration_s must be >= block_s"):
        config_from_dict({"firmware": {"imu_bias": {"calibration_s": 0.1, "block_s": 0.25}}})
    with pytest.raises(ConfigError, match="hil.imu_variation"):
        config_from_dict({"hil": {"imu_variation": {"clock_rate_offset_max": 0.5}}})
    with pytest.raises(ConfigError, match="hil.imu_axes"):
        config_from_dict({"hil": {"imu_axes": "x_up"}})


# ------------------------------------------------------------------------------------------
# the HIL, end to end
# ------------------------------------------------------------------------------------------

def _hil_config(**hil_kw):
    base = load_config()
    imu = dataclasses.replace(base.hil.imu, **hil_kw.pop("imu", {}))
    return dataclasses.replace(base, hil=dataclasses.replace(base.hil, imu=imu, **hil_kw))


@pytest.mark.parametrize("scenario, bias, seed", [("horizontal", (0.0, 0.297, -0.293), 3),
                                                  ("wave", (0.0, -0.296, 0.294), 4)])
def test_hil_with_accelerometer_bias_of_0_3_stays_within_0_05(scenario, bias, seed):
    """Biases near 0.3 m/s^2 (not multiples of the 0.01 output step, so quantisation does not
    hide them) on top of the realistic unit: the bring-up finds the combined offset (bias +
    unknown mount tilt) within 0.01 m/s^2, and the compensation stays within 0.05."""
    cfg = _hil_config(imu={"accel_bias_m_s2": bias})
    held = {}

    def factory(config, planner_name, bus, clock):
        from hil.harness import default_firmware_factory
        held["fw"] = default_firmware_factory(config, planner_name, bus, clock)
        return held["fw"]

    def on_step(world, i, t):
        held["world"] = world
    r = run_hil(load_scenario(scenario, cfg.scenario), "fmpa3", cfg, seed=seed,
                firmware_factory=factory, on_step=on_step)
    c = r.firmware_counters
    print(f"HIL {scenario} bias {bias} seed {seed}: mu_peak {r.metrics['mu_peak']:.4f}")
    assert c["imu_calibrated"] == 1 and c["frame_clock_clamped"] == 0
    world = held["world"]
    r_true = rotation_from_vector(world.imu_mount_tilt_rad)
    g_v = gravity_in_vehicle(G)
    expected = r_true.T @ g_v + np.array(world.imu_unit_params.accel_bias_3d_m_s2) - g_v
    assert held["fw"].imu_bias.accel_offset_m_s2 == pytest.approx(expected, abs=0.01)
    assert r.diagnostics["bringup_complete"]
    assert r.metrics["mu_peak"] <= 0.05
    assert not (r.metrics["slid"] or r.metrics["tipped"] or r.metrics["lifted"])


def test_hil_a_1khz_imu_is_no_worse_than_a_200hz_one():
    """An IMU five times faster than the configured 200 Hz, same noise densities: its samples
    are five times noisier each. The estimator finds the rate and sets its measurement noise
    from it (``[estimator] track_sample_rate``), and the wave stays where it is at 200 Hz
    (0.030-0.035 on the acceptance seeds): 0.0345 on this seed. With the 200 Hz figure kept
    (``track_sample_rate = false``) the filter trusted each sample five times too much and the
    noise reached the tray: 0.0716 on this seed."""
    cfg = _hil_config(imu={"rate_hz": 1000.0})
    r = run_hil(load_scenario("wave", cfg.scenario), "fmpa3", cfg, seed=23)
    print(f"HIL wave, 1 kHz IMU: mu_peak {r.metrics['mu_peak']:.4f}")
    assert r.diagnostics["bringup_complete"]
    c = r.firmware_counters
    assert abs(c["imu_sample_rate_hz"] - 1000) <= 20 and c["estimator_noise_rate_hz"] == c["imu_sample_rate_hz"]
    assert r.metrics["mu_peak"] <= 0.045


def test_hil_firmware_stamps_samples_with_the_imus_own_sample_times():
    """Free-running IMU clock in the lockstep HIL: every reading's sample time is the emulated
    sample's instant (frame timestamp - latency), not the drain time (up to 5 ms later)."""
    cfg = _hil_config(duration_s=0.3)
    captured, stamps = {}, []

    def factory(config, planner_name, bus, clock):
        from hil.harness import default_firmware_factory
        fw = captured["fw"] = default_firmware_factory(config, planner_name, bus, clock)
        take = fw.imu.take_new

        def spy():
            batch = take()
            stamps.extend(rd.t_sample_s for rd in batch)
            return batch
        fw.imu.take_new = spy
        return fw

    def on_step(world, i, t):
        captured["world"] = world
    r = run_hil(load_scenario("horizontal", cfg.scenario), "fmpa3", cfg, seed=5, on_step=on_step,
                firmware_factory=factory)
    world = captured["world"]
    assert abs(world.imu.params.clock_rate_offset) > 1e-4 and world.imu.params.clock_phase_s > 0
    truth = np.array([s.t_sample for s in world.imu.samples if s.available])
    got = np.array(stamps)
    assert len(got) > 200
    assert np.abs(got - truth[:len(got)]).max() < 1e-9
    assert r.diagnostics["bringup_complete"] and captured["fw"].counters["imu_calibrated"] == 1


def test_hil_mismatched_mount_is_refused_at_bring_up():
    cfg = _hil_config(duration_s=0.2, imu_axes="x_right_y_up_z_back")
    from firmware_py.app import FaultCode
    holder = {}

    def factory(config, planner_name, bus, clock):
        from hil.harness import default_firmware_factory
        holder["fw"] = default_firmware_factory(config, planner_name, bus, clock)
        return holder["fw"]
    r = run_hil(load_scenario("horizontal", cfg.scenario), "fmpa3", cfg, seed=6, firmware_factory=factory)
    fw = holder["fw"]
    assert fw.fault_code == FaultCode.IMU_MOUNT and "firmware.imu.axes" in fw.fault_reason
    assert r.diagnostics["firmware_state_final"] == "fault" and not r.diagnostics["bringup_complete"]
    assert np.abs(r.record.platform.q).max() < 1e-3            # nothing moved
