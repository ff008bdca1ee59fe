"""The firmware end to end on python-can's virtual bus, one process, simulated clock.

A scripted drive responder (FakeDrives: handshake, actual = target at SYNC, heartbeats) and
scripted IMU frames (ImuScript: ACC + ARI encoded with bus.codec) stand in for the world.
Setpoints are checked from the RPDO1 frames the drives actually received.
"""
from __future__ import annotations

import math

import can
import numpy as np
import pytest

from bus.codec import try_decode
from bus.messages import Controlword, DriveState, FirmwareState
from firmware_py.app import Firmware, FirmwareConfig, FirmwareParams, STAGES, FaultCode, run_fixed_rate
from firmware_py.supervisor import SupervisorParams
from firmware_py.kinematics import PlanarLegKinematics
from firmware_py.platform import PlanarLegChecker, ScalarPlatformLimiter
from firmware_py.kinematics import (StewartGeometry, inverse_kinematics, jacobian,
                                    leg_second_order_term, planar_to_pose6)
from firmware_py.lifecycle import Lifecycle, LifecycleError
from firmware_py.platform import LegChecker
from firmware_py.trajectory import LegLimits
from hal.clock import SimulatedClock

from test_hal import FakeDrives, ImuScript, bus_pair

DT = 0.005
LIMITS = LegLimits()


def accel_profile(t, t0=0.1, duration=1.0, peak=3.0):
    """A smooth start: y1'' = peak sin(pi (t - t0) / duration) on [t0, t0 + duration]."""
    return peak * math.sin(math.pi * (t - t0) / duration) if t0 <= t <= t0 + duration else 0.0


class Rig:
    """Firmware + fake drives + scripted IMU, stepped one control period at a time."""

    def __init__(self, params: FirmwareParams | None = None, bus_wrapper=None, seed=0):
        self.clock = SimulatedClock(0.0)
        self.fw_bus, self.peer, self.sniffer = bus_pair(3)
        bus = bus_wrapper(self.fw_bus) if bus_wrapper else self.fw_bus
        self.fw = Firmware(FirmwareConfig(firmware=params or FirmwareParams()), bus, self.clock)
        self.drives = FakeDrives(self.peer, self.clock, initial_m=self.fw.neutral_legs)
        self.imu = ImuScript(self.peer)
        self.rng = np.random.default_rng(seed)
        self.imu_on = True
        self.accel = lambda t: 0.0
        self.reports = []

    def send_imu(self):
        t = self.clock.now()
        n = self.rng.normal(0.0, 1.0, 3)
        self.imu.send(f_y=self.accel(t) + 0.015 * n[0], f_z=9.81 + 0.015 * n[1], omega=0.002 * n[2])

    def world(self, report=None, k=None):
        """What happens between two cycles: drives answer; time moves; the IMU samples."""
        self.drives.step()
        self.clock.advance(DT)
        if self.imu_on:
            self.send_imu()

    def respond(self, report=None, k=None):
        """on_cycle of run_fixed_rate (the loop moves the clock): drives answer, IMU samples."""
        self.drives.step()
        if self.imu_on:
            self.send_imu()

    def step(self, n=1):
        for _ in range(n):
            self.reports.append(self.fw.cycle())
            self.world()
        return self.reports[-1]

    def activate(self):
        self.fw.configure()
        self.step(3)
        self.fw.activate()
        for _ in range(20):
            self.step()
            if self.fw.state is FirmwareState.ACTIVE:
                return
        raise AssertionError(f"not ACTIVE: {self.fw.state}, drives {self.drives.state}")

    def close(self):
        for b in (self.fw_bus, self.peer, self.sniffer):
            b.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def assert_within_leg_limits(times, targets, limits=LIMITS, rel=1e-3):
    """Finite differences of the captured setpoints: |v| <= v_max, |a| <= a_max, |j| <= j_max."""
    assert np.allclose(np.diff(times), DT), "one RPDO round per cycle"
    q = 1e-6  # position LSB: the 3rd difference of rounding adds up to 8 * q / 2 / dt^3
    v = np.diff(targets, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    assert np.abs(v).max() <= limits.v_max_m_s * (1 + rel) + q / DT
    assert np.abs(a).max() <= limits.a_max_m_s2 * (1 + rel) + 2 * q / DT ** 2
    assert np.abs(j).max() <= limits.j_max_m_s3 * (1 + rel) + 4 * q / DT ** 3
    return v, a, j


# ------------------------------------------------------------------------------------------
# Pure parts
# ------------------------------------------------------------------------------------------

def test_lifecycle_validates_transitions():
    lc = Lifecycle()
    assert lc.state is FirmwareState.UNCONFIGURED
    with pytest.raises(LifecycleError):
        lc.transition(FirmwareState.ACTIVE)
    lc.transition(FirmwareState.CONFIGURED)
    lc.transition(FirmwareState.ACTIVE)
    lc.transition(FirmwareState.FAULT)
    with pytest.raises(LifecycleError):
        lc.transition(FirmwareState.ACTIVE)       # a fault must be recovered first
    lc.transition(FirmwareState.CONFIGURED)
    lc.transition(FirmwareState.FINALIZED)
    with pytest.raises(LifecycleError):
        lc.transition(FirmwareState.CONFIGURED)   # terminal
    assert [h[2] for h in lc.history][-1] is FirmwareState.FINALIZED


def test_planar_fast_kinematics_equal_the_general_code():
    geom = StewartGeometry.default()
    kin = PlanarLegKinematics(geom)
    checker, fast = LegChecker(geom, 0.5, 0.002), PlanarLegChecker(geom, 0.5, 0.002)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform([-0.05, -0.05, -0.45], [0.05, 0.05, 0.45])
        qd, qdd = rng.normal(0, 0.3, 3), rng.normal(0, 3.0, 3)
        pose = planar_to_pose6(*q, geom.h0_m)
        rates6 = np.array([0, qd[0], qd[1], qd[2], 0, 0])
        accs6 = np.array([0, qdd[0], qdd[1], qdd[2], 0, 0])
        jac = jacobian(geom, pose)
        l, v, a = [0.0] * 6, [0.0] * 6, [0.0] * 6
        kin.full(q, qd, qdd, l, v, a)
        assert l == pytest.approx(inverse_kinematics(geom, pose), abs=1e-12)
        assert v == pytest.approx(jac @ rates6, abs=1e-12)
        assert a == pytest.approx(jac @ accs6 + leg_second_order_term(geom, pose, rates6), abs=1e-10)
        assert fast.ok(q, qd) == checker.ok(q, qd) and fast.in_range(q) == checker.in_range(q)


def test_planar_leg_check_rejects_exactly_a_leg_out_of_range_or_too_fast():
    """PlanarLegChecker.ok is in_range and |kin.rates| <= leg_rate_max, leg by leg, on poses and
    rates on both sides of both limits; the array LegChecker decides the same away from the
    rounding band at the limit."""
    geom = StewartGeometry.default()
    checker, fast = LegChecker(geom, 0.5, 0.002), PlanarLegChecker(geom, 0.5, 0.002)
    rng = np.random.default_rng(11)
    outcomes = {"ok": 0, "range": 0, "rate": 0}
    for _ in range(400):
        q = rng.uniform([-0.12, -0.12, -0.8], [0.12, 0.12, 0.8])
        qd = rng.normal(0.0, [0.3, 0.3, 1.0])
        rates = fast.kin.rates(*q, *qd)
        in_range = fast.in_range(q)
        expected = in_range and max(abs(r) for r in rates) <= 0.5
        assert fast.ok(q, qd) == expected
        outcomes["ok" if expected else "range" if not in_range else "rate"] += 1
        if abs(max(abs(r) for r in rates) - 0.5) > 1e-9:
            assert checker.ok(q, qd) == expected
    assert min(outcomes.values()) >= 20, outcomes


@pytest.mark.parametrize("translates", [True, False])
def test_scalar_limiter_equals_the_numpy_limiter(translates):
    from firmware_py.platform import PlatformLimiter, PlatformLimits
    geom = StewartGeometry.default()
    limits = PlatformLimits()
    ref = PlatformLimiter(limits, LegChecker(geom, 0.5, 0.002), translates)
    fast = ScalarPlatformLimiter(limits, PlanarLegChecker(geom, 0.5, 0.002), translates)
    rng = np.random.default_rng(7)
    for k in range(600):   # large random commands: hits the stroke, rate and leg limits
        cmd = rng.normal(0.0, [6.0, 6.0, 15.0]) * (3.0 if k % 50 < 10 else 1.0)
        a, b = ref.step(cmd, DT), fast.step(cmd, DT)
        for x, y in zip(a, b):
            assert np.allclose(x, y, rtol=0, atol=1e-12)
        assert np.allclose(ref.state.q, fast.state.q, rtol=0, atol=1e-12)
    assert (ref.clamped_steps, ref.leg_interventions) == (fast.clamped_steps, fast.leg_interventions)
    assert ref.clamped_steps > 50


# ------------------------------------------------------------------------------------------
# Lifecycle on the bus
# ------------------------------------------------------------------------------------------

def test_no_commands_before_activation_and_configured_reads_sensors(rig):
    fw, drives = rig.fw, rig.drives
    rig.send_imu()
    rig.step(5)
    assert fw.state is FirmwareState.UNCONFIGURED
    assert drives.frames == []                      # UNCONFIGURED sends nothing at all
    fw.configure()
    rig.step(10)
    assert fw.state is FirmwareState.CONFIGURED
    names = {name for _, name, _ in drives.frames}
    assert "RPDO1" not in names                     # no command in CONFIGURED
    assert {"NMT", "SYNC", "FW_STATUS"} <= names
    assert fw.estimator.is_initialised and fw.imu.latest is not None
    assert fw.actuators.has_feedback()
    assert fw.actuators.positions_m == pytest.approx(fw.neutral_legs, abs=1e-6)
    assert all(s is DriveState.SWITCH_ON_DISABLED for s in fw.actuators.states)
    with pytest.raises(LifecycleError):
        Firmware(None, rig.fw_bus, rig.clock).activate()   # activate needs CONFIGURED


def test_handshake_then_setpoints_every_cycle_with_sync_after_six_rpdos(rig):
    rig.activate()
    fw, drives = rig.fw, rig.drives
    assert all(s is DriveState.OPERATION_ENABLED for s in drives.state.values())
    # the controlwords each drive saw: shutdown -> switch on -> enable operation
    cws = [cw for _, node, _, cw in drives.rpdos if node == 1]
    assert cws[:3] == [Controlword.SHUTDOWN, Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION]
    start = len(drives.frames)
    stale0 = fw.counters["stale"]
    rig.accel = accel_profile
    rig.step(100)
    frames = [(name, node) for _, name, node in drives.frames[start:] if name in ("RPDO1", "SYNC")]
    rounds = [frames[i:i + 7] for i in range(0, len(frames), 7)]
    assert len(rounds) == 100
    for r in rounds:
        assert r == [("RPDO1", n) for n in range(1, 7)] + [("SYNC", None)]
    assert {r.mode for r in rig.reports[-90:]} == {"track"}
    assert abs(rig.reports[-1].reference_q2[2]) > 0.01   # the tray tilts against the acceleration
    c = fw.counters
    assert c["cycle_exceptions"] == 0 and c["ruckig_errors"] == 0 and c["stale"] == stale0
    times = fw.stage_times()
    assert set(times) == set(STAGES) | {"total"}
    assert all(len(v) == len(rig.reports) for v in times.values())


def test_fw_status_every_status_period(rig):
    rig.activate()
    rig.step(100)
    status = []
    while (m := rig.sniffer.recv(0)) is not None:
        d = try_decode(m)
        if d.ok and d.name == "FW_STATUS":
            status.append(d)
    assert 5 <= len(status) <= 7                      # ~0.6 s of running at 100 ms
    assert status[-1].values["lifecycle_state"] == FirmwareState.ACTIVE
    assert status[-1].values["fault_code"] == 0
    assert status[-1].values["mu_estimate"] is not None
    counters = [s.values["cycle_counter"] for s in status]
    assert np.all(np.diff(counters) == 20)


# ------------------------------------------------------------------------------------------
# Stale IMU, faults, stop
# ------------------------------------------------------------------------------------------

def test_stale_imu_holds_then_ramps_to_neutral_then_resumes():
    rig = Rig(FirmwareParams(imu_hold_s=0.2))
    try:
        rig.activate()
        rig.accel = lambda t: 2.0
        rig.step(150)
        assert abs(rig.fw.limiter.state.q[2]) > 0.05
        rig.imu_on = False
        n0 = len(rig.reports)
        rig.step(700)
        modes = [r.mode for r in rig.reports[n0:]]
        stale_at = modes.index("hold")
        # it coasts on the extrapolated estimate until the last reading is imu_coast_s old
        coast_at = modes.index("coast")
        assert coast_at <= 5                                  # 20 ms max age + one cycle
        assert stale_at == pytest.approx(coast_at + (FirmwareParams().imu_coast_s - FirmwareParams().imu_max_age_s) / DT, abs=1)
        assert set(modes[coast_at:stale_at]) == {"coast"}
        ramp_at = modes.index("ramp")
        assert ramp_at - coast_at == pytest.approx(0.2 / DT, abs=1)   # imu_hold_s, coast included
        assert set(modes[stale_at:ramp_at]) == {"hold"} and set(modes[ramp_at:]) == {"ramp"}
        hold = np.array([r.reference_q2 for r in rig.reports[n0 + stale_at + 20:n0 + ramp_at]])
        assert np.ptp(hold, axis=0).max() < 1e-3            # braked to rest, holding
        assert np.abs(rig.reports[-1].reference_q2).max() < 1e-3
        assert rig.reports[-1].setpoint_m == pytest.approx(rig.fw.neutral_legs, abs=2e-4)
        assert rig.fw.state is FirmwareState.ACTIVE and rig.fw.counters["stale"] >= 675
        t, targets, _ = rig.drives.setpoints()
        assert_within_leg_limits(t, targets)
        rig.imu_on = True
        rig.step(10)
        assert rig.reports[-1].mode == "track"
    finally:
        rig.close()


def test_a_slow_imu_is_not_late_for_its_own_latency():
    """An IMU whose frames report 20 ms of measurement latency (the assumed unit: 3 ms): its
    readings arrive every cycle, each 20 ms old, past ``imu_max_age_s`` (20 ms). The firmware
    tracks ("track", no coasting) instead of coasting for ever; when the frames stop it still
    coasts, then holds, at the thresholds moved on by the 17 ms."""
    rig = Rig(FirmwareParams(imu_hold_s=0.2))
    rig.imu.latency_s = 0.02
    try:
        rig.activate()
        rig.step(100)
        assert {r.mode for r in rig.reports[-80:]} == {"track"}
        assert rig.fw.counters["imu_coast"] == 0
        rig.imu_on = False
        n0 = len(rig.reports)
        rig.step(100)
        modes = [r.mode for r in rig.reports[n0:]]
        coast_at, hold_at = modes.index("coast"), modes.index("hold")
        assert coast_at <= 5    # 20 ms past the 20 ms-old reading and a cycle: as a 3 ms unit's
        assert hold_at - coast_at == pytest.approx(
            (FirmwareParams().imu_coast_s - FirmwareParams().imu_max_age_s) / DT, abs=1)
    finally:
        rig.close()


def _resume_after_hold(params: FirmwareParams) -> tuple[float, float]:
    """Track a held 2 m/s^2, lose the IMU into the ramp, bring it back while the vehicle now
    brakes at -2 m/s^2 (the planner's tilt goes from -0.2 to +0.2 rad): the largest tilt
    acceleration of the reference [rad/s^2] over the first 0.1 s and the first 0.3 s after
    the restart."""
    rig = Rig(params)
    try:
        rig.activate()
        rig.accel = lambda t: 2.0
        rig.step(150)
        rig.imu_on = False
        rig.step(60)                       # coast 0.08 s, hold, 0.2 s ramp (imu_hold_s 0.2)
        assert rig.reports[-1].mode == "ramp"
        rig.accel = lambda t: -2.0
        rig.imu_on = True
        n0 = len(rig.reports)
        rig.step(60)
        modes = [r.mode for r in rig.reports[n0:]]
        i = modes.index("track")
        th = np.array([r.reference_q2[2] for r in rig.reports[n0 + i - 2:n0 + i + 60]])
        acc = np.abs(np.diff(th, 2)) / DT ** 2
        return float(acc[:22].max()), float(acc.max())
    finally:
        rig.close()


@pytest.mark.parametrize("supervised", [True, False])
def test_tracking_after_a_hold_is_eased_in(supervised):
    """imu_resume_s: the tray is eased onto the planner's reference after an IMU hold, with or
    without the do-no-harm supervisor (whose shadow reference the planner otherwise runs on)."""
    sup = {} if supervised else {"supervisor": SupervisorParams(planners=())}
    eased = _resume_after_hold(FirmwareParams(imu_hold_s=0.2, **sup))
    abrupt = _resume_after_hold(FirmwareParams(imu_hold_s=0.2, imu_resume_s=0.0, **sup))
    print(f"supervised={supervised}: peak tilt acceleration after the restart, first 0.1 s / "
          f"0.3 s: eased {eased[0]:.1f} / {eased[1]:.1f}, abrupt {abrupt[0]:.1f} / {abrupt[1]:.1f} rad/s^2")
    # eased: the ramp's rate brought to rest, then the 0.4 rad over the quintic's 0.6 s
    # (measured 2.6 / 9.8); abrupt: the reset planner's catch-up (13.4 / 13.4). Before fmpa3 stopped
    # chasing small motion (small_signal_m_s2) 2.4 / 9.3 against 16.3 / 16.3: the catch-up is
    # gentler now, so the 0.3 s bound is 0.8 (no easing at all gives 1.0)
    assert eased[0] < 0.25 * abrupt[0] and eased[1] < 0.8 * abrupt[1]


@pytest.mark.parametrize("fault", ["statusword", "emcy", "heartbeat"])
def test_drive_fault_brakes_legs_within_jerk_limit(fault):
    rig = Rig(FirmwareParams(heartbeat_timeout_s=0.15))
    try:
        rig.activate()
        rig.accel = accel_profile
        rig.step(60)
        _, targets, _ = rig.drives.setpoints()
        assert np.abs(np.diff(targets[-3:], axis=0)).max() / DT > 0.005   # legs are moving
        if fault == "statusword":
            rig.drives.inject_fault(4)
        elif fault == "emcy":
            rig.drives.send_emcy(2)
        else:
            for n in rig.drives.nodes:
                rig.drives.heartbeat_enabled[n] = False
        n0 = len(rig.reports)
        rig.step(500)
        fw = rig.fw
        assert fw.state is FirmwareState.FAULT
        expected = {"statusword": FaultCode.DRIVE_FAULT, "emcy": FaultCode.EMCY,
                    "heartbeat": FaultCode.HEARTBEAT_LOST}[fault]
        assert fw.fault_code == expected
        modes = [r.mode for r in rig.reports[n0:]]
        assert "safe" in modes
        t, targets, cws = rig.drives.setpoints()
        assert_within_leg_limits(t, targets)
        assert fw.safe_stop.phase == "done"                   # braked, then ramped to neutral
        assert targets[-1] == pytest.approx(fw.neutral_legs, abs=1e-6)
        assert not np.any(cws[-50:] & Controlword.FAULT_RESET)  # FAULT never resets a drive fault
        assert fw.counters["cycle_exceptions"] == 0
    finally:
        rig.close()


def test_request_stop_ramps_to_neutral_within_limits_then_disables(rig):
    rig.activate()
    rig.accel = lambda t: 2.5
    rig.step(150)
    assert abs(rig.fw.limiter.state.q[2]) > 0.05
    rig.fw.request_stop()
    for _ in range(1000):
        rig.step()
        if rig.fw.state is FirmwareState.CONFIGURED:
            break
    assert rig.fw.state is FirmwareState.CONFIGURED and not rig.fw.stopping
    t, targets, cws = rig.drives.setpoints()
    assert_within_leg_limits(t, targets)
    assert targets[-1] == pytest.approx(rig.fw.neutral_legs, abs=1e-6)
    assert np.all(cws[-1] == Controlword.SHUTDOWN)
    rig.step(3)
    assert all(s is DriveState.READY_TO_SWITCH_ON for s in rig.drives.state.values())
    n_rpdo = len(rig.drives.rpdos)
    rig.step(5)
    assert len(rig.drives.rpdos) == n_rpdo                  # CONFIGURED again: no commands


def test_context_manager_stops_and_disables_on_exception(rig):
    rig.activate()
    rig.accel = lambda t: 2.0
    with pytest.raises(KeyboardInterrupt):
        with rig.fw.running(on_cycle=rig.respond):
            rig.step(100)
            raise KeyboardInterrupt
    fw = rig.fw
    assert fw.state is FirmwareState.FINALIZED
    rig.drives.step()
    t, targets, cws = rig.drives.setpoints()
    assert targets[-1] == pytest.approx(fw.neutral_legs, abs=1e-6)
    assert np.all(cws[-1] == Controlword.SHUTDOWN)
    assert_within_leg_limits(t, targets)


# ------------------------------------------------------------------------------------------
# Robustness of the loop
# ------------------------------------------------------------------------------------------

def test_unknown_and_malformed_frames_are_counted_not_raised(rig):
    rig.activate()
    for i in range(20):
        rig.peer.send(can.Message(arbitration_id=0x3F0 + i, data=b"\x00", is_extended_id=False))
        rig.peer.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        rig.step()
    c = rig.fw.counters
    assert c["unknown_frames"] == 20 and c["malformed_frames"] == 20
    assert rig.fw.state is FirmwareState.ACTIVE and c["cycle_exceptions"] == 0


def test_a_flood_does_not_stall_the_loop(rig):
    rig.activate()
    for _ in range(2000):  # ~8 cycles' worth of the default drain bound (256)
        rig.peer.send(can.Message(arbitration_id=0x7E5, data=b"", is_extended_id=False))
    rig.step(20)
    c = rig.fw.counters
    assert c["drain_limit_hits"] >= 5 and c["unknown_frames"] == 2000
    assert rig.fw.state is FirmwareState.ACTIVE


class FlakyBus(can.BusABC):
    """Wraps a bus; while ``failing`` every send raises can.CanOperationError."""

    def __init__(self, inner):
        super().__init__(channel="flaky")
        self.inner, self.failing = inner, False

    def send(self, msg, timeout=None):
        if self.failing:
            raise can.CanOperationError("Transmit buffer full")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner._recv_internal(timeout)


def test_send_failures_are_counted_and_the_loop_continues():
    holder = {}

    def wrap(bus):
        holder["bus"] = FlakyBus(bus)
        return holder["bus"]
    rig = Rig(bus_wrapper=wrap)
    try:
        rig.activate()
        rig.accel = accel_profile
        rig.step(20)
        holder["bus"].failing = True
        rig.step(5)
        holder["bus"].failing = False
        rig.step(20)
        c = rig.fw.counters
        assert c["send_failures"] >= 5 * 7
        assert rig.fw.state is FirmwareState.ACTIVE and c["cycle_exceptions"] == 0
        assert rig.reports[-1].mode == "track"
    finally:
        rig.close()


class JumpingClock(SimulatedClock):
    """A simulated clock that a test can make jump forward (a slow cycle, a preemption)."""


class _CountingFirmware:
    def __init__(self, clock, slow_cycles, period):
        self.clock, self.slow, self.period = clock, slow_cycles, period
        self.starts, self.overruns, self.skipped = [], 0, 0
        self.state = FirmwareState.ACTIVE

    def cycle(self):
        self.starts.append(self.clock.now())
        k = len(self.starts) - 1
        if k in self.slow:
            self.clock.advance(self.slow[k] * self.period)
        else:
            self.clock.advance(0.1 * self.period)   # some compute time

    def record_overrun(self, skipped):
        self.overruns += 1
        self.skipped += skipped


def test_run_fixed_rate_counts_overruns_and_keeps_absolute_deadlines():
    period = 0.005
    clock = JumpingClock(100.0)
    fw = _CountingFirmware(clock, {3: 1.5, 10: 3.2}, period)
    report = run_fixed_rate(fw, clock, period, n_cycles=20)
    assert report.cycles == 20
    assert report.overruns == fw.overruns == 2
    # cycle 3 ran 1.5 periods: deadline 4 is missed and skipped; cycle 10 ran 3.2: 11..13 skipped
    assert report.skipped_deadlines == fw.skipped == 1 + 3
    k = np.round((np.array(fw.starts) - 100.0) / period)
    assert np.allclose(np.array(fw.starts), 100.0 + k * period, atol=1e-12)   # on the grid
    assert list(k[:6]) == [0, 1, 2, 3, 5, 6]
    assert k[-1] == 19 + 4
    assert report.lateness_s.max() < 1e-9
    # with until= a time: no cycle starts at or after it
    clock2 = SimulatedClock(0.0)
    fw2 = _CountingFirmware(clock2, {}, period)
    run_fixed_rate(fw2, clock2, period, until=0.05)
    assert len(fw2.starts) == 10


def test_run_fixed_rate_drives_the_real_firmware(rig):
    rig.fw.configure()
    report = run_fixed_rate(rig.fw, rig.clock, DT, n_cycles=40, on_cycle=rig.respond)
    assert report.cycles == 40 and report.overruns == 0
    assert rig.fw.counters["cycles"] == 40 and rig.fw.counters["overruns"] == 0
    assert rig.clock.now() == pytest.approx(39 * DT)   # the start of the last cycle
    assert rig.fw.estimator.is_initialised


def test_stage_times_are_recorded_and_reported(rig, capsys):
    """Per-stage compute times over 2000 tracking cycles (reported, never asserted: the
    machines here are shared and preempted; docs/CONTRACTS.md)."""
    rig.activate()
    rig.accel = lambda t: 3.0 * math.sin(2.0 * t)
    rig.fw.reset_stage_times()
    rig.step(2000)
    times = rig.fw.stage_times()
    assert all(len(v) == 2000 and np.all(v >= 0) for v in times.values())
    parts = sum(times[s] for s in STAGES)
    assert np.allclose(parts, times["total"], atol=1.0)
    with capsys.disabled():
        print()
        for name, v in times.items():
            print(f"[firmware cycle] {name:12s} median {np.median(v):7.1f} us  "
                  f"p99 {np.percentile(v, 99):7.1f} us  max {v.max():8.1f} us")
