"""Hardware in the loop: drive and IMU emulators, plant, harness, and `aac hil` end to end.

The unit tests drive the emulators directly; the harness tests run a trivial stand-in firmware
(:class:`StandInFirmware`, below) so they do not depend on the real one; the end-to-end tests
run the real firmware (``firmware_py.app``) through ``aac hil`` and check the capture: cantools
agrees with our decoding, and the setpoints on the bus respect the leg limits.
"""
from __future__ import annotations

import importlib.util
import json
import math
import time

import can
import cantools
import numpy as np
import pytest

from bus.codec import DEFAULT_CODEC, decode, encode
from bus.dbc import DEFAULT_DBC_PATH
from bus.messages import (DriveState, NmtState, StatuswordBit,
                          controlword_toward_operation_enabled, drive_state_from_statusword)
from firmware_py.kinematics import (StewartGeometry, inverse_kinematics, jacobian,
                                    leg_second_order_term, planar_to_pose6)
from firmware_py.model import ObjectParams, PlanarMotion, contact_world, specific_force_vehicle
from firmware_py.trajectory import LegLimits
from hil.drive_model import DriveModelParams
from hil.drive_node import DriveBank, Outbox
from hil.harness import HilParams, run_hil
from hil.imu_model import ImuModelParams
from hil.imu_node import ImuNode
from hil.plant import Plant
from hil.vehicle import HorizontalParams, HorizontalScenario, ScenarioParams, load_scenario
from tools.config import Config

PERIOD = 0.005
HAVE_FIRMWARE = importlib.util.find_spec("firmware_py.app") is not None
needs_firmware = pytest.mark.skipif(not HAVE_FIRMWARE, reason="firmware_py/app.py not there yet")


# ---------------------------------------------------------------------------------------------
# a trivial stand-in firmware (NMT start, CiA 402 enable, a rate-limited g-tilt, RPDO1 + SYNC)
# ---------------------------------------------------------------------------------------------

class StandInFirmware:
    """Just enough firmware to exercise the harness: same API as firmware_py.app.Firmware."""

    def __init__(self, config, planner_name, bus, clock, tilt=True):
        self.bus, self.clock = bus, clock
        self.geometry = config.geometry()
        self.nodes = (1, 2, 3, 4, 5, 6)
        self.state = "unconfigured"
        self.drive_state = {n: DriveState.UNKNOWN for n in self.nodes}
        self.controlword = {n: 0 for n in self.nodes}
        self.theta2 = 0.0
        self.tilt = tilt
        self.f = (0.0, 9.81)
        self.counters = {"cycles": 0, "frames_in": 0}
        self.active = self.stop = False
        self._times = []

    def _send(self, name, values, node=None):
        msg = encode(name, values, node=node)
        msg.timestamp = self.clock.now()
        self.bus.send(msg)

    def configure(self):
        self._send("NMT", {"command": 1, "target_node": 0})
        self.state = "configured"

    def activate(self):
        self.active = True

    def request_stop(self):
        self.stop = True

    def stage_times(self):
        return {"total": [1e6 * x for x in self._times]}  # us, like the firmware's

    def cycle(self):
        started = time.perf_counter()
        self.counters["cycles"] += 1
        while (msg := self.bus.recv(0)) is not None:
            self.counters["frames_in"] += 1
            d = DEFAULT_CODEC.try_decode(msg)
            if d.ok and d.name == "TPDO1":
                self.drive_state[d.node] = drive_state_from_statusword(d.values["statusword"])
            elif d.ok and d.name == "ACC":
                self.f = (d.values["longitudinal_acceleration"], d.values["vertical_acceleration"])
        if not self.active:
            return
        goal = -math.atan2(self.f[0], self.f[1]) if self.tilt and not self.stop else 0.0
        self.theta2 += max(-0.005, min(0.005, goal - self.theta2))  # 1 rad/s
        legs = inverse_kinematics(self.geometry, planar_to_pose6(0, 0, self.theta2, self.geometry.h0_m))
        enabled = True
        for i, n in enumerate(self.nodes):
            cw = controlword_toward_operation_enabled(self.drive_state[n], self.controlword[n])
            self.controlword[n] = cw
            enabled &= self.drive_state[n] is DriveState.OPERATION_ENABLED
            self._send("RPDO1", {"target_position": round(float(legs[i]), 6), "controlword": cw}, node=n)
        self._send("SYNC", {})
        self.state = "active" if enabled else "configured"
        self._times.append(time.perf_counter() - started)


def standin_factory(config, planner_name, bus, clock):
    return StandInFirmware(config, planner_name, bus, clock)


# ---------------------------------------------------------------------------------------------
# drive emulator
# ---------------------------------------------------------------------------------------------

MID = 0.39


def bank(**kw):
    out = Outbox()
    return out, DriveBank(out, np.full(6, MID), **kw)


def frames(outbox, t):
    return [decode(m) for m in outbox.pop_due(t)]


def rpdo(bank_, t, node, target, cw):
    assert bank_.handle(encode("RPDO1", {"target_position": target, "controlword": cw}, node=node), t)


def tpdos(outbox, t):
    return {d.node: d.values for d in frames(outbox, t) if d.name == "TPDO1"}


def test_drive_boots_pre_operational_and_starts_on_nmt():
    out, b = bank()
    boot = frames(out, 0.0)
    assert [(d.name, d.node, d.values["state"]) for d in boot] == \
        [("HEARTBEAT", n, NmtState.BOOT_UP) for n in range(1, 7)]
    b.advance(0.1)
    assert {d.values["state"] for d in frames(out, 0.1)} == {NmtState.PRE_OPERATIONAL}
    # PDOs are ignored before NMT start
    rpdo(b, 0.1, 1, MID, 0x06)
    assert b.states[1].state is DriveState.SWITCH_ON_DISABLED
    assert b.states[1].counters["ignored_pdo"] == 1
    b.handle(encode("NMT", {"command": 1, "target_node": 3}), 0.1)
    assert b.states[3].nmt is NmtState.OPERATIONAL and b.states[1].nmt is NmtState.PRE_OPERATIONAL
    b.handle(encode("NMT", {"command": 1, "target_node": 0}), 0.1)
    b.advance(0.2)
    hb = [d for d in frames(out, 0.2) if d.name == "HEARTBEAT"]
    assert len(hb) == 6 and {d.values["state"] for d in hb} == {NmtState.OPERATIONAL}


def test_drive_handshake_and_sync_latching():
    out, b = bank()
    b.handle(encode("NMT", {"command": 1, "target_node": 0}), 0.0)
    frames(out, 0.0)
    t = 0.0
    seen = []
    for cw in (0x00, 0x06, 0x07, 0x0F):
        for n in range(1, 7):
            rpdo(b, t, n, MID + (0.0 if cw == 0x0F else 0.01), cw)
        b.handle(encode("SYNC", {}), t)
        t += PERIOD
        b.advance(t)
        words = tpdos(out, t)
        assert set(words) == set(range(1, 7))  # TPDO1 from every node after each SYNC
        seen.append(drive_state_from_statusword(words[1]["statusword"]))
    assert seen == [DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON,
                    DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED]
    # the targets sent before "operation enabled" were not taken: the legs held still
    assert np.allclose(b.position, MID, atol=1e-9) and b.states[1].latched_target_m == pytest.approx(MID)
    # CSP: a target is latched at SYNC, not on reception
    rpdo(b, t, 1, MID + 0.02, 0x0F)
    b.advance(t + 0.05)
    assert abs(b.position[0] - MID) < 1e-9 and b.states[1].latched_target_m == pytest.approx(MID)
    t += 0.05
    b.handle(encode("SYNC", {}), t)
    assert b.states[1].latched_target_m == pytest.approx(MID + 0.02)
    t_sync = t
    for _ in range(300):  # keep commanding the same target
        for n in range(1, 7):
            rpdo(b, t, n, MID + 0.02, 0x0F)
        b.handle(encode("SYNC", {}), t)
        t += PERIOD
        b.advance(t)
    words = tpdos(out, t)
    assert words[1]["actual_position"] == pytest.approx(MID + 0.02, abs=2e-6)
    assert b.sync_times[0] <= t_sync
    assert words[1]["statusword"] & StatuswordBit.TARGET_REACHED
    assert not words[1]["statusword"] & StatuswordBit.FOLLOWING_ERROR
    # saturation at the stroke: clamped and flagged
    rpdo(b, t, 2, 0.60, 0x0F)
    b.handle(encode("SYNC", {}), t)
    assert b.states[2].latched_target_m == DriveModelParams().length_max_m
    assert b.states[2].counters["saturated_targets"] == 1
    b.advance(t + PERIOD)
    assert tpdos(out, t + PERIOD)[2]["statusword"] & StatuswordBit.INTERNAL_LIMIT_ACTIVE
    # quick stop, then back to enabled; disable voltage
    rpdo(b, t, 3, MID, 0x02)
    assert b.states[3].state is DriveState.QUICK_STOP_ACTIVE
    rpdo(b, t, 3, MID, 0x0F)
    assert b.states[3].state is DriveState.OPERATION_ENABLED
    rpdo(b, t, 3, MID, 0x00)
    assert b.states[3].state is DriveState.SWITCH_ON_DISABLED


def _enabled_bank():
    out, b = bank()
    b.handle(encode("NMT", {"command": 1, "target_node": 0}), 0.0)
    for cw in (0x06, 0x07, 0x0F):
        for n in range(1, 7):
            rpdo(b, 0.0, n, MID, cw)
    out.pop_due(1.0)
    return out, b


def test_drive_faults_fault_reset_heartbeat_loss_and_stuck():
    out, b = _enabled_bank()
    b.inject_fault(4, "fault")
    assert b.states[4].state is DriveState.FAULT
    emcy = [d for d in frames(out, 0.0) if d.name == "EMCY"]
    assert [(d.node, d.values["error_code"] != 0) for d in emcy] == [(4, True)]
    b.handle(encode("SYNC", {}), 0.0)
    word = tpdos(out, 0.001)[4]["statusword"]
    assert drive_state_from_statusword(word) is DriveState.FAULT
    rpdo(b, 0.0, 4, MID, 0x80)  # rising edge of bit 7: fault reset
    assert b.states[4].state is DriveState.SWITCH_ON_DISABLED
    assert [d.values["error_code"] for d in frames(out, 0.0) if d.name == "EMCY"] == [0]
    # a persistent fault survives the reset until its cause is cleared
    b.inject_fault(5, "fault", persistent=True)
    rpdo(b, 0.0, 5, MID, 0x00)
    rpdo(b, 0.0, 5, MID, 0x80)
    assert b.states[5].state is DriveState.FAULT
    b.clear_fault(5, "fault")
    rpdo(b, 0.0, 5, MID, 0x00)
    rpdo(b, 0.0, 5, MID, 0x80)
    assert b.states[5].state is DriveState.SWITCH_ON_DISABLED
    # heartbeat loss: node 2 goes quiet on the heartbeat, its PDOs still flow
    out.pop_due(1.0)
    b.inject_fault(2, "heartbeat_loss")
    b.advance(0.5)
    assert 2 not in {d.node for d in frames(out, 0.5) if d.name == "HEARTBEAT"}
    # stuck: node 1 seizes, its demand moves on, the following-error bit rises
    b.inject_fault(1, "stuck")
    seized = b.position[0]
    t = 0.5
    for k in range(200):
        for n in range(1, 7):
            rpdo(b, t, n, MID + 0.0005 * (k + 1), 0x0F)
        b.handle(encode("SYNC", {}), t)
        t += PERIOD
        b.advance(t)
    words = tpdos(out, t)
    assert b.position[0] == seized and b.position[1] > MID + 0.05
    assert words[1]["statusword"] & StatuswordBit.FOLLOWING_ERROR
    assert not words[2]["statusword"] & StatuswordBit.FOLLOWING_ERROR


def test_outbox_sends_in_time_then_arbitration_order():
    out = Outbox()
    out.put(0.002, encode("HEARTBEAT", {"state": 5}, node=2))
    out.put(0.001, encode("HEARTBEAT", {"state": 5}, node=3))
    out.put(0.002, encode("TPDO1", {"actual_position": 0.3, "statusword": 0}, node=1))
    assert [m.arbitration_id for m in out.pop_due(0.0015)] == [0x703]
    assert [(m.arbitration_id, m.timestamp) for m in out.pop_due(0.01)] == [(0x181, 0.002), (0x702, 0.002)]


# ---------------------------------------------------------------------------------------------
# IMU emulator
# ---------------------------------------------------------------------------------------------

def _quiet_imu(**kw):
    return ImuModelParams(accel_noise_density_m_s2_rt_hz=0.0, gyro_noise_density_rad_s_rt_hz=0.0,
                          accel_bias_random_walk_m_s2_rt_s=0.0, gyro_bias_random_walk_rad_s_rt_s=0.0,
                          **kw)


def test_imu_node_sends_acc_and_ari_at_publish_time_with_the_ideal_reading():
    sc = HorizontalScenario()
    mp = ObjectParams()
    arm = (0.1, 0.05)

    def motion_at(t):
        m = sc.sample(np.array([t]))
        return PlanarMotion(m.q[0], m.qd[0], m.qdd[0])

    out = Outbox()
    node = ImuNode(out, motion_at, mp, imu_params=_quiet_imu(), lever_arm_m=arm)
    node.advance(1.5)
    sent = out.pop_due(1.5)
    assert len(sent) == 2 * 300  # samples at k / 200 Hz with k / 200 + 3 ms <= 1.5 s
    by_time = {}
    for msg in sent:
        d = decode(msg)
        assert d.values["measurement_latency"] == pytest.approx(0.003)
        by_time.setdefault(round(msg.timestamp, 9), {})[d.name] = d.values
    for t_pub, vals in list(by_time.items())[::37]:
        t_sample = t_pub - 0.003
        f = specific_force_vehicle(motion_at(t_sample), np.array(arm), mp)
        assert vals["ACC"]["longitudinal_acceleration"] == pytest.approx(f[0], abs=0.0051)
        assert vals["ACC"]["vertical_acceleration"] == pytest.approx(f[1], abs=0.0051)
        assert vals["ACC"]["lateral_acceleration"] == pytest.approx(0.0, abs=1e-9)
        assert vals["ARI"]["roll_rate"] == pytest.approx(0.0, abs=1e-9)


def test_imu_node_dropouts_skip_frames_deterministically():
    def run(seed):
        out = Outbox()
        node = ImuNode(out, lambda t: PlanarMotion.zeros(), ObjectParams(),
                       imu_params=ImuModelParams(dropout_probability=0.2),
                       rng=np.random.default_rng(seed))
        node.advance(2.0)
        return [(m.timestamp, bytes(m.data)) for m in out.pop_due(2.0)], node

    a, node = run(5)
    assert node.samples_dropped > 0 and len(a) == 2 * (node.model.sample_count - node.samples_dropped)
    assert a == run(5)[0] and a != run(6)[0]


# ---------------------------------------------------------------------------------------------
# plant
# ---------------------------------------------------------------------------------------------

def test_plant_fk_and_contact_match_contact_world_for_a_known_pose_trajectory():
    geom = StewartGeometry.default()
    mp = ObjectParams()
    t = np.arange(0.0, 2.0, PERIOD)
    w = 2 * math.pi * 0.8
    q = np.stack([0.02 * np.sin(w * t), 0.01 * np.cos(1.3 * w * t), 0.3 * np.sin(w * t + 0.4)], -1)
    qd = np.stack([0.02 * w * np.cos(w * t), -0.013 * w * np.sin(1.3 * w * t), 0.3 * w * np.cos(w * t + 0.4)], -1)
    qdd = np.stack([-0.02 * w * w * np.sin(w * t), -0.01 * (1.3 * w) ** 2 * np.cos(1.3 * w * t),
                    -0.3 * w * w * np.sin(w * t + 0.4)], -1)
    platform = PlanarMotion(q, qd, qdd)
    vehicle = load_scenario("wave").sample(t + 2.0)
    pose = planar_to_pose6(q[:, 0], q[:, 1], q[:, 2], geom.h0_m)
    zero = np.zeros_like(t)
    rates6 = np.stack([zero, qd[:, 0], qd[:, 1], qd[:, 2], zero, zero], -1)
    accs6 = np.stack([zero, qdd[:, 0], qdd[:, 1], qdd[:, 2], zero, zero], -1)
    legs = inverse_kinematics(geom, pose)
    jac = jacobian(geom, pose)
    leg_rates = np.einsum("nij,nj->ni", jac, rates6)
    leg_accs = np.einsum("nij,nj->ni", jac, accs6) + leg_second_order_term(geom, pose, rates6)
    plant = Plant(geom, mp)
    for k in range(t.size):
        plant.step(t[k], vehicle.at(k), legs[k], leg_rates[k], leg_accs[k])
    rec = plant.record()
    truth = contact_world(vehicle, platform, mp)
    np.testing.assert_allclose(rec.platform.q, q, atol=1e-9)
    np.testing.assert_allclose(rec.platform.qd, qd, atol=1e-9)
    np.testing.assert_allclose(rec.platform.qdd, qdd, atol=1e-7)
    assert np.max(np.abs(rec.pose6[:, [0, 4, 5]])) < 1e-9
    for name in ("f_t", "f_n", "m_r", "mu", "n_min"):
        np.testing.assert_allclose(getattr(rec.contact, name), getattr(truth, name), atol=1e-7, err_msg=name)


# ---------------------------------------------------------------------------------------------
# harness (stand-in firmware)
# ---------------------------------------------------------------------------------------------

def short_config(duration=3.0, **hil):
    scen = ScenarioParams(horizontal=HorizontalParams(t0_s=0.5, duration_s=duration))
    return Config(scenario=scen, hil=HilParams(**hil))


def test_harness_runs_the_standin_firmware_deterministically(tmp_path):
    cfg = short_config()
    sc = load_scenario("horizontal", cfg.scenario)
    runs = []
    for name in ("a", "b"):
        log = tmp_path / f"{name}.log"
        runs.append((run_hil(sc, "standin", cfg, seed=3, bus_log=log, firmware_factory=standin_factory),
                     log.read_bytes()))
    (r, log_a), (r2, log_b) = runs
    assert log_a == log_b
    assert np.array_equal(r.record.legs_m, r2.record.legs_m)
    n = int(round(3.0 / PERIOD)) + 1
    assert r.t_s.shape == (n,) and r.t_s[0] == 0.0 and r.t_s[-1] == pytest.approx(3.0)
    assert r.diagnostics["bringup_complete"]
    cols = r.columns()
    assert {"t", "theta2", "mu", "leg1", "cmd_leg6", "L"} <= set(cols)
    assert np.isfinite(cols["cmd_leg1"]).all()
    # the stand-in's g-tilt works in the loop, and the actual legs lag the commanded ones
    assert r.metrics["mu_peak"] < 0.2 and r.metrics["theta2_peak"] > 0.3
    assert 0 < r.metrics["tracking_error_peak_m"] < 0.02
    other = run_hil(sc, "standin", cfg, seed=4, firmware_factory=standin_factory)
    assert not np.array_equal(other.record.contact.mu, r.record.contact.mu)
    # the capture is in candump format with monotonic simulated-time stamps
    msgs = list(can.LogReader(str(tmp_path / "a.log")))
    stamps = [m.timestamp for m in msgs]
    assert stamps == sorted(stamps) and stamps[0] == 0.0
    assert len(msgs) == r.diagnostics["frames_captured"]
    assert {m.channel for m in msgs} == {"vcan0"}


def test_harness_drive_fault_reaches_the_firmware_via_emcy_and_statusword():
    cfg = short_config(duration=1.0)
    sc = load_scenario("horizontal", cfg.scenario)
    seen = []

    def on_step(world, i, t):
        if i == 250:
            world.drives.inject_fault(2, "fault", persistent=True)
        seen.append(world.drives.states[2].state)

    r = run_hil(sc, "standin", cfg, firmware_factory=standin_factory, on_step=on_step)
    assert DriveState.FAULT in seen
    assert r.diagnostics["drive_counters"]["2"]["emcy"] == 1


def test_harness_realtime_runs_and_reports_jitter_without_asserting_it():
    cfg = short_config(duration=0.3, bringup_s=0.2)
    r = run_hil(load_scenario("horizontal", cfg.scenario), "standin", cfg, realtime=True,
                firmware_factory=standin_factory)
    late = r.timing["lateness_us"]
    assert late["n"] == r.timing["firmware_cycle_us"]["n"] and late["max"] >= late["p50"] >= 0.0
    assert r.timing["overruns"] is not None and r.t_s.size == 61
    print(f"realtime lateness p50 {late['p50']:.0f} us, p99 {late['p99']:.0f} us, max {late['max']:.0f} us")


# ---------------------------------------------------------------------------------------------
# end to end: `aac hil` with the real firmware
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def hil_runs(tmp_path_factory):
    from tools.cli import main

    base = tmp_path_factory.mktemp("hil")
    outs = []
    for name in ("a", "b"):
        out = base / name
        started = time.perf_counter()
        rc = main(["hil", "--scenario", "horizontal", "--planner", "fmpa3", "--out", str(out),
                   "--seed", "7", "--quiet"])
        assert rc == 0
        print(f"aac hil run {name}: {time.perf_counter() - started:.1f} s")
        outs.append(out)
    return outs


@needs_firmware
def test_aac_hil_horizontal_fmpa3_writes_every_file(hil_runs):
    out = hil_runs[0]
    for name in ("trajectory.csv", "summary.json", "bus.log", "plot.png", "legs.png"):
        assert (out / name).stat().st_size > 0, name
    assert not list(out.parent.glob(".*staging*"))
    summary = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "planner", "params", "metrics", "hil"):
        assert key in summary
    for key in ("g", "h0", "dz", "k2", "b", "mu_s"):
        assert key in summary["params"]
    m = summary["metrics"]
    for key in ("mu_peak", "mu_rms", "f_n_min", "n_min_min", "theta2_peak", "slid", "tipped", "lifted"):
        assert key in m
    header = (out / "trajectory.csv").read_text().split("\n", 1)[0].split(",")
    for col in ["t", "y1", "z1", "theta1", "y2", "z2", "theta2", "f_t", "f_n", "m_r", "mu", "n_min", "L"] \
            + [f"leg{i}" for i in range(1, 7)] + [f"cmd_leg{i}" for i in range(1, 7)]:
        assert col in header
    h = summary["hil"]
    print(f"HIL horizontal fmpa3: mu_peak {m['mu_peak']:.4f} (ideal {h['gap_to_ideal']['mu_peak_ideal']:.4f}), "
          f"{h['speed_x_realtime']:.2f}x real time")
    assert summary["diagnostics"]["bringup_complete"]
    assert m["mu_peak"] is not None and m["mu_peak"] <= 0.05  # issue 4: 3 Hz drives, datasheet noise


@needs_firmware
def test_aac_hil_same_seed_gives_identical_files(hil_runs):
    a, b = hil_runs
    assert (a / "trajectory.csv").read_bytes() == (b / "trajectory.csv").read_bytes()
    assert (a / "bus.log").read_bytes() == (b / "bus.log").read_bytes()


def _log_frames(path):
    return list(can.LogReader(str(path)))


@needs_firmware
def test_cantools_decoding_of_bus_log_agrees_with_ours(hil_runs):
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    kinds = set()
    n = 0
    for msg in _log_frames(hil_runs[0] / "bus.log"):
        ours = DEFAULT_CODEC.try_decode(msg)
        assert ours.ok, ours
        theirs = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert set(theirs) == set(ours.values), ours.message.name
        for sig in ours.message.signals:
            mine, other = ours.values[sig.name], theirs[sig.name]
            if mine is None:  # J1939 not available / error: cantools gives the raw scaled value
                raw = round((other - sig.offset) / sig.scale)
                assert sig.invalid_raw[0] <= raw <= sig.invalid_raw[1]
            else:
                assert other == pytest.approx(mine, rel=1e-12, abs=1e-12), (ours.message.name, sig.name)
        kinds.add(ours.name)
        n += 1
    assert {"ACC", "ARI", "NMT", "SYNC", "RPDO1", "TPDO1", "HEARTBEAT"} <= kinds
    assert n > 10000


def _leg_limits() -> LegLimits:
    """The limits the firmware's setpoint generator runs with (its FirmwareConfig.actuator)."""
    from firmware_py.app import FirmwareConfig

    return FirmwareConfig.from_config(Config()).actuator


@needs_firmware
def test_setpoints_on_the_bus_respect_the_leg_limits(hil_runs):
    lim = _leg_limits()
    diag = json.loads((hil_runs[0] / "summary.json").read_text())["diagnostics"]
    t_active = diag["bringup_s"] + diag["firmware_active_at_s"]  # HIL time of ACTIVE
    per_node: dict[int, list[tuple[float, float]]] = {}
    for msg in _log_frames(hil_runs[0] / "bus.log"):
        d = DEFAULT_CODEC.try_decode(msg)
        if d.ok and d.name == "RPDO1" and msg.timestamp >= t_active:
            per_node.setdefault(d.node, []).append((msg.timestamp, d.values["target_position"]))
    assert sorted(per_node) == [1, 2, 3, 4, 5, 6]
    q = 1e-6  # position LSB: a difference of rounded values is off by up to one LSB per term
    for node, rows in per_node.items():
        t = np.array([r[0] for r in rows])
        x = np.array([r[1] for r in rows])
        dt = np.diff(t)
        assert np.allclose(dt, PERIOD, atol=1e-6), f"node {node}: one RPDO1 per control period"
        v = np.diff(x) / PERIOD
        a = np.diff(x, 2) / PERIOD**2
        j = np.diff(x, 3) / PERIOD**3
        assert np.max(np.abs(v)) <= lim.v_max_m_s + 2 * 0.5 * q / PERIOD + 1e-9, node
        assert np.max(np.abs(a)) <= lim.a_max_m_s2 + 4 * 0.5 * q / PERIOD**2 + 1e-6, node
        assert np.max(np.abs(j)) <= lim.j_max_m_s3 + 8 * 0.5 * q / PERIOD**3 + 1e-3, node
        assert x.min() >= lim.length_min_m and x.max() <= lim.length_max_m
