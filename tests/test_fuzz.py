"""Fuzzing the frame path and the setpoints (hypothesis, derandomized: the same examples every run).

1. ``bus.codec`` decode / try_decode on random frames: 11- and 29-bit ids (uniform, the table's
   own ids, the table's J1939 ids under every priority, out-of-range ids with the 11-bit flag),
   lengths 0-8 and invalid ones (9-64 bytes), a DLC field that disagrees with the data, random
   payloads, remote and error frames. try_decode never raises and classifies every frame as an
   independent oracle expects; decode raises DecodeError for a wrong DLC only.
2. A running Firmware (scripted CiA 402 drives and IMU on python-can's virtual bus) fed the same
   random frames through its dispatcher: no exception escapes (no cycle exception, no sink
   error), and the counters account for every frame (received = unknown + malformed + error +
   ignored + the frames each sink took; received + still queued = sent).
3. Property: random IMU streams (smooth, noisy and spiky specific force and pitch rate, steps,
   dropouts up to beyond imu_hold_s) fed to the firmware against scripted drives: the RPDO1
   targets never leave the stroke, velocity, acceleration and jerk limits (beyond the 1e-6 m
   quantisation allowance). One firmware runs through all examples, each example a stream
   segment of 4-12 cycles, so the examples add up to one long random stream.

Frames tried and exceptions are printed (``pytest -s``) and kept in ``COUNTS``.
"""
from __future__ import annotations

import math

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.codec import DEFAULT_CODEC, DecodeError, DecodeFailureReason
from bus.messages import DEFAULT_TABLE, FirmwareState
from firmware_py.app import Firmware, FirmwareConfig, FirmwareParams
from hal.clock import SimulatedClock
from tools.faults import limit_violations

from test_hal import FakeDrives, ImuScript, bus_pair

DT = 0.005
SETTINGS = dict(derandomize=True, database=None, deadline=None, print_blob=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])
COUNTS: dict[str, dict[str, int]] = {}

J1939_MASK = 0x03FFFFFF
KNOWN = [(m.frame_id, m.is_extended, m.dlc) for m in DEFAULT_TABLE]
EXACT = {(i, e): d for i, e, d in KNOWN}
J1939 = {i & J1939_MASK: d for i, e, d in KNOWN if e}


# ---------------------------------------------------------------------------------------------
# strategies
# ---------------------------------------------------------------------------------------------

ids = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.just(False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.just(True)),
    st.sampled_from([(i, e) for i, e, _ in KNOWN]),
    st.tuples(st.integers(0, 7), st.sampled_from(sorted(J1939))).map(
        lambda p: ((p[0] << 26) | p[1], True)),
    st.tuples(st.integers(0x800, 0x1FFFFFFF), st.just(False)),   # invalid: too big for 11 bits
)
KINDS = ("data",) * 8 + ("remote", "error")


@st.composite
def frames(draw):
    ident, ext = draw(ids)
    data = draw(st.binary(max_size=8) if draw(st.integers(0, 9)) else st.binary(min_size=9, max_size=64))
    kind = KINDS[draw(st.integers(0, 9))]
    dlc = draw(st.integers(-1, 15))
    return can.Message(arbitration_id=ident, is_extended_id=ext, data=data,
                       dlc=None if dlc < 0 else dlc, is_remote_frame=kind == "remote",
                       is_error_frame=kind == "error", is_fd=len(data) > 8, check=False)


def expected_reason(msg: can.Message):
    """The oracle: None for a frame that decodes, else the failure's reason."""
    if msg.is_error_frame:
        return DecodeFailureReason.ERROR_FRAME
    dlc = EXACT.get((msg.arbitration_id, msg.is_extended_id))
    if dlc is None and msg.is_extended_id:
        dlc = J1939.get(msg.arbitration_id & J1939_MASK)
    if dlc is None:
        return DecodeFailureReason.UNKNOWN_ID
    if msg.is_remote_frame:
        return DecodeFailureReason.REMOTE_FRAME
    if len(msg.data) != dlc:
        return DecodeFailureReason.WRONG_DLC
    return None


def _report(name: str, tried: int, exceptions: int, **extra) -> None:
    COUNTS[name] = {"frames_tried": tried, "exceptions": exceptions, **extra}
    more = "".join(f", {k} {v}" for k, v in extra.items())
    print(f"\n[fuzz] {name}: {tried} frames tried, {exceptions} exceptions{more}")


# ---------------------------------------------------------------------------------------------
# 1. the codec
# ---------------------------------------------------------------------------------------------

def test_codec_try_decode_never_raises_and_classifies_every_frame():
    tally = {"tried": 0, "exceptions": 0, "ok": 0}
    by_reason = {r: 0 for r in DecodeFailureReason}

    @settings(max_examples=2500, **SETTINGS)
    @given(st.lists(frames(), min_size=1, max_size=20))
    def check(batch):
        for msg in batch:
            tally["tried"] += 1
            try:
                result = DEFAULT_CODEC.try_decode(msg)
                try:
                    plain = DEFAULT_CODEC.decode(msg)
                except DecodeError:
                    plain = "DecodeError"
            except Exception:
                tally["exceptions"] += 1
                raise
            want = expected_reason(msg)
            if want is None:
                assert result.ok, (msg, result)
                tally["ok"] += 1
                assert set(result.values) == {s.name for s in result.message.signals}
                assert all(v is None or (isinstance(v, (int, float)) and math.isfinite(v))
                           for v in result.values.values())
                assert plain is not None and plain != "DecodeError" and plain.values == result.values
            else:
                assert not result.ok and result.reason is want, (msg, result, want)
                by_reason[want] += 1
                assert plain == ("DecodeError" if want is DecodeFailureReason.WRONG_DLC else None)

    check()
    assert tally["exceptions"] == 0 and tally["tried"] >= 10_000
    assert tally["ok"] > 100 and all(n > 100 for n in by_reason.values()), by_reason
    _report("codec", tally["tried"], tally["exceptions"], decoded=tally["ok"],
            **{r.name.lower(): n for r, n in by_reason.items()})


# ---------------------------------------------------------------------------------------------
# 2. the firmware's frame handling
# ---------------------------------------------------------------------------------------------

class CountingBus(can.BusABC):
    """The peer side: counts every frame sent towards the firmware."""

    def __init__(self, inner):
        super().__init__(channel="counting")
        self.inner, self.sent = inner, 0

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)
        self.sent += 1

    def _recv_internal(self, timeout):
        return self.inner._recv_internal(timeout)

    def shutdown(self):
        self._is_shutdown = True


class FuzzRig:
    """A firmware with scripted drives and IMU, stepped one cycle at a time."""

    def __init__(self, params: FirmwareParams | None = None):
        self.clock = SimulatedClock(0.0)
        self.fw_bus, peer = bus_pair(2)
        self.peer_raw = peer
        self.peer = CountingBus(peer)
        self.fw = Firmware(FirmwareConfig(firmware=params or FirmwareParams()), self.fw_bus, self.clock)
        self.drives = FakeDrives(self.peer, self.clock, initial_m=self.fw.neutral_legs)
        self.imu = ImuScript(self.peer)
        self.recoveries = 0

    def step(self, imu=(0.0, 9.81, 0.0)):
        self.fw.cycle()
        self.drives.step()
        self.clock.advance(DT)
        if imu is not None:
            self.imu.send(f_y=imu[0], f_z=imu[1], omega=imu[2])

    def activate(self, max_cycles=40):
        fw = self.fw
        if fw.state is FirmwareState.UNCONFIGURED:
            fw.configure()
            self.step()
        if fw.state is FirmwareState.FAULT:
            fw.recover()
            self.recoveries += 1
        fw.activate()
        for _ in range(max_cycles):
            self.step()
            if fw.state is FirmwareState.ACTIVE:
                return True
        return False

    def close(self):
        self.fw_bus.shutdown()
        self.peer.shutdown()
        self.peer_raw.shutdown()


def test_firmware_frame_handling_never_raises_and_counts_every_frame():
    rig = FuzzRig()
    fw, disp = rig.fw, rig.fw.dispatcher
    tally = {"tried": 0, "exceptions": 0}
    try:
        assert rig.activate()

        @settings(max_examples=1500, **SETTINGS)
        @given(st.lists(frames(), min_size=0, max_size=28))
        def check(batch):
            if fw.state is not FirmwareState.ACTIVE:   # a random statusword / EMCY faulted it
                rig.activate()
            for msg in batch:
                rig.peer.send(msg)
            tally["tried"] += len(batch)
            try:
                rig.step()
                while disp.last_frames_drained >= disp.max_frames:   # drain the backlog
                    rig.step(imu=None)
            except Exception:
                tally["exceptions"] += 1
                raise
            c = fw.counters
            assert c["cycle_exceptions"] == 0, fw.last_exception
            assert c["sink_errors"] == 0 and c["recv_errors"] == 0
            assert fw.state is not FirmwareState.FINALIZED
            queued = rig.fw_bus.queue.qsize()
            assert disp.frames + queued == rig.peer.sent          # every frame sent was taken
            routed = (c["imu_frames"] + c["tpdo_received"] + c["heartbeats_received"]
                      + c["emcy_received"])
            assert disp.frames == (c["unknown_frames"] + c["malformed_frames"] + c["error_frames"]
                                   + c["ignored_frames"] + routed)

        check()
    finally:
        rig.close()
    c = fw.counters
    assert tally["exceptions"] == 0 and tally["tried"] >= 10_000
    _report("firmware frames", tally["tried"], tally["exceptions"],
            received_incl_scripted=c["frames_received"], unknown=c["unknown_frames"],
            malformed=c["malformed_frames"], error=c["error_frames"], ignored=c["ignored_frames"],
            faults_recovered=rig.recoveries)


# ---------------------------------------------------------------------------------------------
# 3. property: random IMU streams never push the setpoints past the leg limits
# ---------------------------------------------------------------------------------------------

segments = st.fixed_dictionaries({
    "n": st.integers(4, 12),
    "f_y": st.floats(-9.0, 9.0), "f_z": st.floats(4.0, 16.0), "omega": st.floats(-1.5, 1.5),
    "shape": st.sampled_from(["hold", "ramp", "step", "sine"]),
    "freq_hz": st.floats(0.2, 10.0),
    "noise": st.sampled_from([0.0, 0.01, 0.05, 0.3, 1.5]),
    "spike": st.one_of(st.none(), st.tuples(st.integers(0, 11), st.floats(-40.0, 40.0),
                                            st.floats(-3.0, 3.0))),
    "dropout": st.one_of(st.none(), st.none(), st.tuples(st.integers(0, 11), st.integers(1, 160))),
    "seed": st.integers(0, 2**32 - 1),
})


def test_random_imu_streams_keep_the_setpoints_within_the_leg_limits():
    rig = FuzzRig(FirmwareParams(imu_hold_s=0.3))
    fw = rig.fw
    limits = fw.config.actuator
    state = {"level": np.array([0.0, 9.81, 0.0]), "drop_left": 0, "t_sine": 0.0, "rpdo_seen": 0,
             "rounds": [], "cycles": 0, "samples": 0, "modes": set()}
    try:
        assert rig.activate()
        state["rpdo_seen"] = len(rig.drives.rpdos)

        @settings(max_examples=1500, **SETTINGS)
        @given(segments)
        def check(seg):
            rng = np.random.default_rng(seg["seed"])
            start = state["level"].copy()
            goal = np.array([seg["f_y"], seg["f_z"], seg["omega"]])
            if seg["dropout"] is not None:
                drop_at, drop_len = seg["dropout"]
            else:
                drop_at, drop_len = -1, 0
            for j in range(seg["n"]):
                s = (j + 1) / seg["n"]
                if seg["shape"] == "hold":
                    value = start
                elif seg["shape"] == "ramp":
                    value = start + s * (goal - start)
                elif seg["shape"] == "step":
                    value = goal
                else:
                    state["t_sine"] += DT
                    value = start + (goal - start) * math.sin(2 * math.pi * seg["freq_hz"] * state["t_sine"])
                sample = value + rng.normal(0.0, seg["noise"], 3) * np.array([1.0, 1.0, 0.05])
                if seg["spike"] is not None and seg["spike"][0] == j:
                    sample = sample + np.array([seg["spike"][1], 0.0, seg["spike"][2]])
                if j == drop_at:
                    state["drop_left"] = drop_len
                send = state["drop_left"] == 0
                state["drop_left"] = max(0, state["drop_left"] - 1)
                imu = tuple(np.clip(sample, [-300.0, -300.0, -4.3], [300.0, 300.0, 4.3])) if send else None
                rig.step(imu=imu)
                state["cycles"] += 1
                state["samples"] += send
                state["modes"].add(fw.mode)
            state["level"] = value
            assert fw.state is FirmwareState.ACTIVE and fw.counters["cycle_exceptions"] == 0
            # the new RPDO1 rounds, checked together with the three before them
            new = rig.drives.rpdos[state["rpdo_seen"]:]
            state["rpdo_seen"] = len(rig.drives.rpdos)
            by_t: dict[float, dict[int, float]] = {}
            for t, node, target, _ in new:
                by_t.setdefault(t, {})[node] = target
            for t in sorted(by_t):
                assert len(by_t[t]) == 6
                state["rounds"].append([by_t[t][n] for n in rig.drives.nodes])
            tail = np.array(state["rounds"][-(len(by_t) + 3):])
            v = limit_violations(tail, DT, limits)
            assert v["largest"] == 0.0, v

        check()
    finally:
        rig.close()
    everything = limit_violations(np.array(state["rounds"]), DT, limits)
    assert everything["largest"] == 0.0, everything
    assert {"track", "hold", "ramp"} <= state["modes"]
    c = fw.counters
    _report("imu streams", state["samples"] * 2, c["cycle_exceptions"], cycles=state["cycles"],
            rounds=len(state["rounds"]), imu_rejected=c["imu_rejected"],
            v_peak_ratio=round(everything["v_peak_ratio"], 3),
            a_peak_ratio=round(everything["a_peak_ratio"], 3),
            j_peak_ratio=round(everything["j_peak_ratio"], 3))
