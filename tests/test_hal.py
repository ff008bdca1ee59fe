"""hal: IMU source (pairing, age, plausibility), actuator array (CiA 402 handshake, health,
send failures) and the frame dispatcher, on python-can's virtual bus with a simulated clock.

The scripted helpers here (FakeDrives, ImuScript, bus pairs) are reused by test_firmware.py.
"""
from __future__ import annotations

import math
import uuid

import can
import numpy as np
import pytest

from bus.codec import encode, try_decode
from bus.messages import Controlword, DriveState, NmtCommand, NmtState, statusword_for_state
from hal.actuators import ActuatorArray, ActuatorParams, HealthCode
from hal.clock import SimulatedClock
from hal.dispatch import FrameDispatcher
from hal.imu import ImuParams, ImuReading, ImuSource, Stamped, StaleValueError

NODES = (1, 2, 3, 4, 5, 6)


# ------------------------------------------------------------------------------------------
# Scripted peers
# ------------------------------------------------------------------------------------------

def bus_pair(n: int = 2):
    """n virtual buses on one fresh channel (frames sent on one arrive on the others)."""
    channel = f"test-{uuid.uuid4().hex}"
    return [can.Bus(interface="virtual", channel=channel) for _ in range(n)]


class FakeDrives:
    """Six scripted CiA 402 drives: answer the handshake, echo actual = target at each SYNC,
    send a heartbeat every 100 ms. Faults are injected by the test."""

    def __init__(self, bus, clock, initial_m=0.39, nodes=NODES):
        self.bus, self.clock, self.nodes = bus, clock, tuple(nodes)
        self.actual = {n: float(np.broadcast_to(initial_m, (len(nodes),))[i]) for i, n in enumerate(nodes)}
        self.target = dict(self.actual)
        self.state = {n: DriveState.SWITCH_ON_DISABLED for n in nodes}
        self.last_cw = {n: 0 for n in nodes}
        self.nmt = {n: NmtState.PRE_OPERATIONAL for n in nodes}
        self.heartbeat_enabled = {n: True for n in nodes}
        self.tpdo_enabled = True
        self.following_error = {n: False for n in nodes}
        self.t_next_heartbeat = -math.inf
        self.rpdos: list[tuple[float, int, float, int]] = []   # (t, node, target, controlword)
        self.frames: list[tuple[float, str, int | None]] = []  # every decoded frame seen
        self.syncs: list[float] = []

    def _apply_controlword(self, node, cw):
        s = self.state[node]
        prev = self.last_cw[node]
        self.last_cw[node] = cw
        if s is DriveState.FAULT:
            if cw & 0x80 and not prev & 0x80:
                self.state[node] = DriveState.SWITCH_ON_DISABLED
            return
        if cw & 0x02 == 0:  # disable voltage
            self.state[node] = DriveState.SWITCH_ON_DISABLED
        elif cw & 0x87 == 0x06:
            self.state[node] = DriveState.READY_TO_SWITCH_ON
        elif cw & 0x8F == 0x07 and s in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
            self.state[node] = DriveState.SWITCHED_ON
        elif cw & 0x8F == 0x0F and s is DriveState.SWITCHED_ON:
            self.state[node] = DriveState.OPERATION_ENABLED
        elif cw & 0x87 == 0x02 and s is DriveState.OPERATION_ENABLED:
            self.state[node] = DriveState.QUICK_STOP_ACTIVE

    def inject_fault(self, node):
        self.state[node] = DriveState.FAULT

    def send_emcy(self, node, code=0x2310):
        self.bus.send(encode("EMCY", {"error_code": code, "error_register": 1,
                                      "manufacturer_specific": 0}, node=node))

    def step(self):
        """Handle every frame received so far; answer SYNCs; heartbeats when due."""
        now = self.clock.now()
        while True:
            msg = self.bus.recv(0)
            if msg is None:
                break
            d = try_decode(msg)
            if not d.ok:
                continue
            self.frames.append((now, d.name, d.node))
            if d.name == "NMT" and d.values["command"] == NmtCommand.START:
                for n in self.nodes:
                    if d.values["target_node"] in (0, n):
                        self.nmt[n] = NmtState.OPERATIONAL
            elif d.name == "RPDO1" and d.node in self.state:
                self.rpdos.append((now, d.node, d.values["target_position"], d.values["controlword"]))
                self._apply_controlword(d.node, d.values["controlword"])
                self.target[d.node] = d.values["target_position"]
            elif d.name == "SYNC":
                self.syncs.append(now)
                for n in self.nodes:
                    if self.state[n] is DriveState.OPERATION_ENABLED:
                        self.actual[n] = self.target[n]
                    if self.tpdo_enabled and self.nmt[n] == NmtState.OPERATIONAL:
                        word = statusword_for_state(self.state[n], following_error=self.following_error[n])
                        self.bus.send(encode("TPDO1", {"actual_position": self.actual[n],
                                                       "statusword": word}, node=n))
        if now >= self.t_next_heartbeat:
            self.t_next_heartbeat = now + 0.1
            for n in self.nodes:
                if self.heartbeat_enabled[n]:
                    self.bus.send(encode("HEARTBEAT", {"state": int(self.nmt[n])}, node=n))

    def setpoints(self):
        """Captured RPDO targets as (times (k,), targets (k, 6), controlwords (k, 6)) per SYNC round."""
        rounds: dict[float, dict[int, tuple[float, int]]] = {}
        for t, node, target, cw in self.rpdos:
            rounds.setdefault(t, {})[node] = (target, cw)
        times = sorted(t for t, r in rounds.items() if len(r) == len(self.nodes))
        targets = np.array([[rounds[t][n][0] for n in self.nodes] for t in times])
        cws = np.array([[rounds[t][n][1] for n in self.nodes] for t in times])
        return np.array(times), targets, cws


class ImuScript:
    """Sends ACC + ARI frames of one sample (measured `latency_s` before they are sent)."""

    def __init__(self, bus, latency_s=0.003):
        self.bus, self.latency_s = bus, latency_s
        self.sent = 0

    def send(self, f_y=0.0, f_z=9.81, omega=0.0, latency_s=None, fom=0, acc=True, ari=True):
        lat = self.latency_s if latency_s is None else latency_s
        if acc:
            self.bus.send(encode("ACC", {
                "lateral_acceleration": 0.0, "longitudinal_acceleration": f_y,
                "vertical_acceleration": f_z, "lateral_acceleration_fom": 0,
                "longitudinal_acceleration_fom": fom, "vertical_acceleration_fom": fom,
                "measurement_latency": lat}))
        if ari:
            self.bus.send(encode("ARI", {
                "pitch_rate": omega, "roll_rate": 0.0, "yaw_rate": 0.0, "pitch_rate_fom": fom,
                "roll_rate_fom": 0, "yaw_rate_fom": 0, "measurement_latency": lat}))
        self.sent += 1


@pytest.fixture
def buses():
    pair = bus_pair(2)
    yield pair
    for b in pair:
        b.shutdown()


# ------------------------------------------------------------------------------------------
# Stamped and ImuSource
# ------------------------------------------------------------------------------------------

def test_stamped_value_knows_its_age():
    s = Stamped("x", t_sample_s=1.0, t_received_s=1.003)
    assert s.age_s(1.5) == pytest.approx(0.5)
    assert not s.is_stale(1.01, 0.02) and s.is_stale(1.03, 0.02)
    assert s.value_if_fresh(1.01, 0.02) == "x"
    with pytest.raises(StaleValueError):
        s.value_if_fresh(1.03, 0.02)
    assert s.value_ignoring_age() == "x"
    assert not hasattr(s, "value")


def _imu(buses, params=None):
    fw_bus, peer = buses
    clock = SimulatedClock(10.0)
    disp = FrameDispatcher(fw_bus, clock)
    imu = ImuSource(disp, clock, params or ImuParams(stuck_samples=0))
    return clock, disp, imu, ImuScript(peer)


def test_imu_pairs_acc_and_ari_and_stamps_sample_time(buses):
    clock, disp, imu, script = _imu(buses)
    script.send(f_y=1.25, f_z=9.81, omega=0.1, latency_s=0.004)
    disp.poll()
    readings = imu.take_new()
    assert len(readings) == 1
    r = readings[0]
    assert isinstance(r, ImuReading)
    assert r.t_sample_s == pytest.approx(10.0 - 0.004)
    assert r.t_received_s == 10.0
    assert r.f_imu_vehicle == pytest.approx((1.25, 9.81), abs=0.006)
    assert r.omega1_rad_s == pytest.approx(0.1, abs=math.radians(1 / 128))
    assert imu.latest.age_s(10.0) == pytest.approx(0.004)
    assert imu.take_new() == []
    # ARI first, then ACC: still one reading
    script.send(acc=False)
    script.send(ari=False)
    disp.poll()
    assert len(imu.take_new()) == 1 and imu.unpaired == 0


def test_imu_unpaired_frame_is_dropped(buses):
    clock, disp, imu, script = _imu(buses)
    script.send(ari=False)            # ACC whose ARI is lost
    disp.poll()
    clock.advance(0.005)
    script.send()
    disp.poll()
    assert len(imu.take_new()) == 1
    assert imu.unpaired == 1


@pytest.mark.parametrize("kwargs, reason", [
    ({"f_y": None}, "not_available"),
    ({"omega": None}, "not_available"),
    ({"fom": 2}, "not_available"),
    ({"f_y": 45.0}, "out_of_range"),
    ({"omega": math.radians(200)}, "out_of_range"),
])
def test_imu_implausible_readings_are_counted_and_lost(buses, kwargs, reason):
    clock, disp, imu, script = _imu(buses)
    script.send(**kwargs)
    disp.poll()
    assert imu.take_new() == [] and imu.latest is None
    assert imu.rejected == 1 and imu.rejected_by_reason[reason] == 1


def test_imu_nan_is_rejected_without_exception():
    imu = ImuSource(None, SimulatedClock(), ImuParams(stuck_samples=0))

    class D:
        def __init__(self, name, values):
            self.name, self.values = name, values
    imu.feed(D("ACC", {"longitudinal_acceleration": math.nan, "vertical_acceleration": 9.8,
                       "measurement_latency": 0.003}), 1.0)
    imu.feed(D("ARI", {"pitch_rate": 0.0, "measurement_latency": 0.003}), 1.0)
    assert imu.rejected_by_reason["not_finite"] == 1 and imu.latest is None


def test_imu_stuck_and_jump(buses):
    clock, disp, imu, script = _imu(buses, ImuParams(stuck_samples=5, jump_accept_after=3))
    for _ in range(7):
        script.send(f_y=0.5)
        disp.poll()
        clock.advance(0.005)
    assert imu.rejected_by_reason["stuck"] == 3   # the 5th, 6th and 7th identical readings
    imu.take_new()
    # a spike of 20 m/s^2 is rejected; back to normal is accepted
    for f in (0.1, 20.1, 0.2):
        script.send(f_y=f)
        disp.poll()
        clock.advance(0.005)
    assert [r.f_imu_vehicle[0] for r in imu.take_new()] == pytest.approx([0.1, 0.2], abs=0.006)
    assert imu.rejected_by_reason["jump"] == 1
    # a real step: rejected twice, then accepted as the new level
    for f in (20.0, 20.1, 20.2, 20.3):
        script.send(f_y=f)
        disp.poll()
        clock.advance(0.005)
    assert [r.f_imu_vehicle[0] for r in imu.take_new()] == pytest.approx([20.2, 20.3], abs=0.006)
    assert imu.rejected_by_reason["jump"] == 3


# ------------------------------------------------------------------------------------------
# Dispatcher
# ------------------------------------------------------------------------------------------

def test_dispatcher_counts_unknown_malformed_and_bounds_the_drain(buses):
    fw_bus, peer = buses
    clock = SimulatedClock()
    disp = FrameDispatcher(fw_bus, clock, max_frames=10)
    imu = ImuSource(disp, clock, ImuParams(stuck_samples=0))
    peer.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    good = encode("TPDO1", {"actual_position": 0.3, "statusword": 0x27}, node=1)
    peer.send(can.Message(arbitration_id=good.arbitration_id, data=b"\x00\x01", is_extended_id=False))
    peer.send(can.Message(is_error_frame=True))
    peer.send(encode("SYNC", {}))     # a valid frame nobody here takes
    assert disp.poll() == 4
    assert (disp.unknown_frames, disp.malformed_frames, disp.error_frames, disp.ignored_frames) == (1, 1, 1, 1)
    for i in range(25):               # a flood
        peer.send(can.Message(arbitration_id=0x7E0 + (i % 8), data=b"", is_extended_id=False))
    ImuScript(peer).send()
    assert disp.poll() == 10 and disp.drain_limit_hits == 1
    assert disp.poll() == 10 and disp.poll() == 7
    assert imu.samples == 1 and disp.unknown_frames == 26


def test_dispatcher_survives_a_failing_sink_and_recv(buses):
    fw_bus, peer = buses
    clock = SimulatedClock()
    disp = FrameDispatcher(fw_bus, clock)

    class Bad:
        handled_kinds = ("SYNC",)

        def feed(self, decoded, t):
            raise RuntimeError("bug")
    disp.attach(Bad())
    peer.send(encode("SYNC", {}))
    assert disp.poll() == 1 and disp.sink_errors == 1

    class BrokenBus:
        def recv(self, timeout=None):
            raise can.CanOperationError("gone")
    disp2 = FrameDispatcher(BrokenBus(), clock)
    assert disp2.poll() == 0 and disp2.recv_errors == 1


# ------------------------------------------------------------------------------------------
# Actuator array
# ------------------------------------------------------------------------------------------

def _actuators(buses, params=None):
    fw_bus, peer = buses
    clock = SimulatedClock()
    disp = FrameDispatcher(fw_bus, clock)
    act = ActuatorArray(fw_bus, NODES, clock, params or ActuatorParams())
    disp.attach(act)
    drives = FakeDrives(peer, clock)
    return clock, disp, act, drives


def test_handshake_reaches_operation_enabled_by_statusword(buses):
    clock, disp, act, drives = _actuators(buses)
    act.start()
    act.enable()
    seen_cws = []
    for _ in range(10):
        disp.poll()
        act.write(act.hold_targets(0.39))
        drives.step()
        clock.advance(0.005)
        seen_cws.append(tuple(drives.last_cw.values()))
        if act.all_operation_enabled():
            break
    disp.poll()
    assert act.all_operation_enabled(), act.states
    sequence = [cws[0] for cws in seen_cws]
    # 0x00 (no statusword yet) -> shutdown -> switch on -> enable operation
    assert [c for c in sequence if c] [:3] == [Controlword.SHUTDOWN, Controlword.SWITCH_ON,
                                               Controlword.ENABLE_OPERATION]
    assert all(drives.nmt[n] == NmtState.OPERATIONAL for n in NODES)
    fb = act.feedback()
    assert fb.operation_enabled.all() and not fb.heartbeat_lost.any() and not fb.fault.any()
    assert fb.positions_m == pytest.approx([0.39] * 6)
    assert act.health_code(clock.now()) == (HealthCode.OK, None)
    act.disable()
    drives.step()
    assert all(drives.last_cw[n] == Controlword.SHUTDOWN for n in NODES)
    assert all(s is DriveState.READY_TO_SWITCH_ON for s in drives.state.values())


def test_write_sends_six_rpdos_then_one_sync(buses):
    clock, disp, act, drives = _actuators(buses)
    act.write(np.linspace(0.30, 0.35, 6))
    drives.step()
    kinds = [(name, node) for _, name, node in drives.frames]
    assert kinds == [("RPDO1", n) for n in NODES] + [("SYNC", None)]
    assert [r[2] for r in drives.rpdos] == pytest.approx(np.linspace(0.30, 0.35, 6), abs=1e-6)


def test_health_detects_fault_emcy_heartbeat_feedback_and_following_error(buses):
    clock, disp, act, drives = _actuators(buses, ActuatorParams(heartbeat_timeout_s=0.3))
    act.start()
    act.enable()
    for _ in range(6):
        disp.poll(); act.write(act.hold_targets(0.39)); drives.step(); clock.advance(0.005)
    disp.poll()
    assert act.health_code(clock.now()) == (HealthCode.OK, None)
    drives.following_error[3] = True
    act.write(act.positions_m); drives.step(); disp.poll()
    assert act.health_code(clock.now()) == (HealthCode.FOLLOWING_ERROR, 3)
    assert act.feedback().following_error[2]
    drives.following_error[3] = False
    drives.inject_fault(2)
    act.write(act.positions_m); drives.step(); disp.poll()
    assert act.health_code(clock.now()) == (HealthCode.FAULT_STATUSWORD, 2)
    drives.state[2] = DriveState.OPERATION_ENABLED
    act.write(act.positions_m); drives.step(); disp.poll()
    drives.send_emcy(5)
    disp.poll()
    assert act.health_code(clock.now()) == (HealthCode.EMCY, 5)
    act.clear_faults()
    assert act.health_code(clock.now()) == (HealthCode.OK, None)
    drives.heartbeat_enabled[6] = False
    for _ in range(80):
        act.write(act.positions_m); drives.step(); disp.poll(); clock.advance(0.005)
    assert act.health_code(clock.now()) == (HealthCode.HEARTBEAT_LOST, 6)
    assert act.feedback().heartbeat_lost.tolist() == [False] * 5 + [True]
    drives.heartbeat_enabled[6] = True
    drives.t_next_heartbeat = -math.inf
    drives.tpdo_enabled = False
    for _ in range(12):
        act.write(act.positions_m); drives.step(); disp.poll(); clock.advance(0.005)
    assert act.health_code(clock.now())[0] == HealthCode.FEEDBACK_LOST


class FailingBus(can.BusABC):
    """A bus whose send raises (a full transmit queue); recv returns nothing."""

    def __init__(self):
        super().__init__(channel="failing")
        self.attempts = 0

    def send(self, msg, timeout=None):
        self.attempts += 1
        raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout):
        return None, False


def test_send_failures_are_counted_never_raised():
    bus = FailingBus()
    act = ActuatorArray(bus, NODES, SimulatedClock())
    act.start()
    act.write([0.39] * 6)
    act.disable()
    assert act.send_failures == bus.attempts == 6 + 7 + 7
    assert "Transmit buffer full" in act.last_send_error
    bus.shutdown()


def test_the_array_stamps_each_sync_it_sends(buses):
    """t_sync_s is the clock time of the last SYNC (with a write or alone): the instant the next
    TPDO1 positions describe, which the tone canceller's phasors need to the millisecond."""
    clock, disp, act, drives = _actuators(buses)
    assert math.isnan(act.t_sync_s)
    clock.advance(0.123)
    act.write([0.39] * 6)
    assert act.t_sync_s == pytest.approx(0.123)
    clock.advance(0.005)
    act.sync()
    assert act.t_sync_s == pytest.approx(0.128)
