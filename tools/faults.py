"""``aac faults``: the fault campaign (issue 5, items 4 and 5).

The HIL (the firmware against the emulated IMU, drives and plant, :mod:`hil.harness`) runs the
horizontal scenario with the 3DOF-FMPA once without a fault (the baseline) and once per fault,
the fault injected mid-manoeuvre (``t_inject_s`` of scenario time, default 2.0 s: during the
vehicle's acceleration, 1 s after it started). Every run uses the same seed, so the runs differ by
the fault alone. Per fault the campaign reports

- the time from injection to the safe state: for IMU faults the coast on the estimator's
  extrapolation (up to ``firmware.imu_coast_s``), the reference braked to rest and holding
  ("hold"), then the ramp to neutral; for drive faults the lifecycle's FAULT (every leg
  brakes within its jerk limit), the legs at rest, and the end of the ramp to neutral (or the
  hold); for tolerated faults "n/a: loop continues" and the evidence (counters, the rate held);
- the largest limit violation of the commanded setpoints, from the RPDO1 targets the firmware
  handed to the bus (every attempt, including those whose send failed): per-leg velocity,
  acceleration and jerk from the first, second and third differences of the targets per control
  cycle, and the stroke (every target inside [length_min, length_max]); beyond the quantisation
  allowance of the 1e-6 m position LSB (rounding adds up to 1, 2 and 4 LSB / dt^n), in the
  limit's own unit: it must be 0;
- the object's metrics in the fault window [t_inject, t_inject + window_s]: mu_peak, n_min_min,
  slid / tipped / lifted (the world form of the model, the HIL's truth), with the baseline's in
  the same window for comparison.

The faults (:data:`FAULTS`): the IMU stale (frames stop for a while), a short gap in its frames
(the firmware coasts on the estimate), lost for good, implausible
(out-of-range values, stuck values, a spike); a drive's heartbeat lost, an EMCY with a fault
statusword, a drive stuck (following error); send failures and a full bus (the firmware's bus is
wrapped so that ``send`` raises ``can.CanOperationError`` for a window: shorter and longer than
the drives' feedback timeout); an overrun (cycles whose compute time is made longer than the
period by advancing the simulated clock inside the cycle); unknown and malformed frames (wrong
DLC, unknown 11- and 29-bit ids, remote and error frames, "not available" and out-of-range IMU
values, a drive that is not ours); a flood of unrelated frames at ten times the normal load (once
with the default drain budget of 256 frames per cycle, above the flood's rate, once with 32).

The overrun needs a scheduler that notices a late cycle: the harness's simulated loop steps on a
fixed grid, so that run drives the same world with the firmware's own :func:`run_fixed_rate`
(absolute deadlines; a late cycle skips to the next deadline ahead) on a simulated clock that
steps the world as it passes each grid point. Without an overrun this loop gives the same setpoints
as the harness (checked by the tests).

``run_campaign`` is the function the tests use (a shorter scenario there); ``faults_command`` is
``aac faults --out DIR [--config F.toml]``: DIR/faults.md (the table) and DIR/faults.json.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from bus.codec import DEFAULT_CODEC
from bus.messages import FirmwareState
from firmware_py.app import FaultCode, Firmware, FirmwareConfig, run_fixed_rate
from hal.clock import SimulatedClock
from hil.harness import HilParams, HilWorld, connect_sdo, run_hil
from hil.scoring import score
from hil.vehicle import HorizontalScenario, load_scenario

from .report import json_safe, staged_output, write_json

__all__ = ["FAULTS", "FaultSpec", "FaultRun", "run_campaign", "run_fault", "campaign_table",
           "faults_command", "CampaignBus", "RecordingFirmware", "run_fixed_rate_hil",
           "limit_violations", "POSITION_LSB_M"]

POSITION_LSB_M = 1e-6
"""RPDO1 target resolution [m]."""

PLANNER = "fmpa3"


# ---------------------------------------------------------------------------------------------
# Instruments: a bus wrapper that records (and can fail) the firmware's sends, a firmware that
# logs every cycle (and can overrun)
# ---------------------------------------------------------------------------------------------

class CampaignBus(can.BusABC):
    """Wraps the firmware's bus: records every RPDO1 / SYNC the firmware tries to send, and
    raises ``can.CanOperationError`` from ``send`` while ``failing(now, msg)`` is true (a full
    transmit queue, a bus-off controller)."""

    def __init__(self, inner: can.BusABC, clock, failing: Callable[[float, can.Message], bool] | None = None):
        super().__init__(channel="campaign")
        self.inner = inner
        self.clock = clock
        self.failing = failing
        self.rpdo: list[tuple[float, int, float, bool]] = []  # (t, node, target [m], sent)
        self.sync: list[tuple[float, bool]] = []
        self.failed = 0
        self.sent = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now = self.clock.now()
        fail = self.failing is not None and self.failing(now, msg)
        ident = msg.arbitration_id
        if not msg.is_extended_id and 0x201 <= ident <= 0x27F:
            d = DEFAULT_CODEC.try_decode(msg)
            if d.ok and d.name == "RPDO1":
                self.rpdo.append((now, d.node, d.values["target_position"], not fail))
        elif not msg.is_extended_id and ident == 0x080 and not msg.data:
            self.sync.append((now, not fail))
        if fail:
            self.failed += 1
            raise can.CanOperationError("Transmit buffer full (fault campaign)")
        self.inner.send(msg, timeout)
        self.sent += 1

    def _recv_internal(self, timeout):
        return self.inner._recv_internal(timeout)

    def shutdown(self) -> None:  # the harness shuts the inner bus down
        self._is_shutdown = True

    def rounds(self, nodes=(1, 2, 3, 4, 5, 6)) -> tuple[np.ndarray, np.ndarray]:
        """(times (K,), targets (K, 6)) of the cycles that commanded every node once."""
        by_t: dict[float, dict[int, float]] = {}
        for t, node, target, _ in self.rpdo:
            by_t.setdefault(t, {})[node] = target
        times = sorted(t for t, r in by_t.items() if all(n in r for n in nodes))
        return np.array(times), np.array([[by_t[t][n] for n in nodes] for t in times]).reshape(-1, len(nodes))


class RecordingFirmware(Firmware):
    """The real firmware, logging each cycle (time, state, mode, safe-stop phase, reference) and
    taking counter snapshots; ``overruns_at`` {cycle start time: extra compute [s]} makes those
    cycles late by advancing the (simulated) clock inside them."""

    def __init__(self, *args, snapshot_at: float = math.inf, overruns_at: dict | None = None, **kw):
        super().__init__(*args, **kw)
        self.log: list[tuple] = []
        self.snapshot_at = snapshot_at
        self.snapshot: dict | None = None
        self.overruns_at = dict(overruns_at or {})
        self.cycle_starts: list[float] = []

    def cycle(self):
        now = self.clock.now()
        if self.snapshot is None and now >= self.snapshot_at - 1e-9:
            self.snapshot = self.counters
        report = super().cycle()
        self.cycle_starts.append(now)
        self.log.append((now, report.state, report.mode, report.fault_code, report.imu_fresh,
                         self.safe_stop.phase if report.state is FirmwareState.FAULT else "",
                         report.reference_q2))
        for t_over, extra in list(self.overruns_at.items()):
            if abs(now - t_over) < 1e-9:
                self.clock.advance(extra)   # this cycle's compute took `extra` seconds
                del self.overruns_at[t_over]
        return report


def _firmware_config(config, planner_name: str, overrides: dict | None) -> FirmwareConfig:
    params: HilParams = getattr(config, "hil", None) or HilParams()
    fw_config = FirmwareConfig.from_config(config)
    fw = dataclasses.replace(fw_config.firmware, planner=planner_name, rate_hz=params.control_rate_hz,
                             **(overrides or {}))
    return dataclasses.replace(fw_config, firmware=fw)


# ---------------------------------------------------------------------------------------------
# The firmware's own scheduler in the loop (for the overrun)
# ---------------------------------------------------------------------------------------------

class _WorldClock:
    """A simulated clock that steps the HIL world at each grid point it passes (the harness's
    step 1 and the ``on_step`` hook), so :func:`run_fixed_rate` can schedule the firmware."""

    def __init__(self, world: HilWorld, period: float, n_rows: int, on_step, scenario) -> None:
        self.clock = SimulatedClock(0.0)
        self.world, self.period, self.n_rows = world, period, n_rows
        self.on_step, self.scenario = on_step, scenario
        self.firmware = None
        self.i_next = 0

    def now(self) -> float:
        return self.clock.now()

    def advance(self, dt: float) -> None:
        self.clock.advance(dt)

    def sleep_until(self, t: float) -> None:
        self.clock.sleep_until(t)
        self.step_world_to(t)

    def step_world_to(self, t: float) -> None:
        w, p = self.world, self.period
        while self.i_next * p <= t + 1e-12:
            i = self.i_next
            ti = i * p
            k = i - w.n_bringup
            w.advance(ti, record=0 <= k < self.n_rows, t_scenario=self.scenario.t_start_s + p * k)
            if self.on_step is not None:
                self.on_step(w, i, ti)
            if k == self.n_rows and self.firmware is not None:
                self.firmware.request_stop()
            self.i_next += 1


@dataclass
class FixedRateHilResult:
    record: Any
    metrics: dict
    firmware_counters: dict
    loop: Any
    diagnostics: dict


def run_fixed_rate_hil(scenario, planner_name: str, config, seed: int | None = None, *,
                       firmware_factory=None, on_step=None) -> FixedRateHilResult:
    """The harness's single-process HIL, scheduled by the firmware's :func:`run_fixed_rate`
    instead of the harness's fixed grid (a late cycle skips deadlines as on the vehicle)."""
    import uuid

    params: HilParams = getattr(config, "hil", None) or HilParams()
    seed = params.seed if seed is None else int(seed)
    period = 1.0 / params.control_rate_hz
    duration = params.duration_s if params.duration_s > 0 else scenario.duration_s
    n_rows = int(math.floor(duration / period + 1e-9)) + 1
    channel = f"aac-faults-{uuid.uuid4().hex}"
    fw_bus, hil_bus = (can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
                       for _ in range(2))
    try:
        world = HilWorld(scenario, config, params, seed, hil_bus)
        n_total = world.n_bringup + n_rows + int(round(params.shutdown_s / period))
        world.precompute((n_total + 1) * period)
        clock = _WorldClock(world, period, n_rows, on_step, scenario)
        firmware = firmware_factory(config, planner_name, fw_bus, clock)
        connect_sdo(firmware, world)
        clock.firmware = firmware
        firmware.configure()
        clock.step_world_to(0.0)
        activated = [False]

        def maybe_activate(i_next: int) -> None:   # as run_hil: once the IMU's bring-up is done
            if not activated[0] and (getattr(firmware, "bring_up_ready", True)
                                     or i_next >= world.n_bringup - 10):
                firmware.activate()
                activated[0] = True

        maybe_activate(0)

        def on_cycle(_report, k):
            world.handle_firmware_frames(firmware.cycle_starts[-1])
            maybe_activate(k + 1)

        loop = run_fixed_rate(firmware, clock, period, until=n_total * period, on_cycle=on_cycle)
    finally:
        fw_bus.shutdown()
        hil_bus.shutdown()
    record = world.plant.record()
    metrics = score(record.contact, record.platform.q[:, 2], world.model_params)
    return FixedRateHilResult(record, metrics, dict(firmware.counters), loop,
                              {"firmware_state_final": firmware.state.name.lower()})


# ---------------------------------------------------------------------------------------------
# Faults
# ---------------------------------------------------------------------------------------------

@dataclass
class Injection:
    """What a fault does to one run (built by a FaultSpec for the run's injection time)."""

    on_step: Callable | None = None                # (world, i, t_hil) -> None
    failing: Callable | None = None                # CampaignBus.failing
    firmware: dict = field(default_factory=dict)   # FirmwareParams overrides
    overruns_at: dict = field(default_factory=dict)
    fixed_rate_loop: bool = False
    note: str = ""


@dataclass(frozen=True)
class FaultSpec:
    name: str
    title: str
    expected: str          # "hold" (IMU: hold, ramp), "safe" (FAULT), "tolerated"
    build: Callable[[float, float], Injection]   # (t_inject_hil, period) -> Injection
    detail: str = ""


def _once_at(t_inj: float, action: Callable) -> Callable:
    state = {"done": False}

    def on_step(world, i, t):
        if not state["done"] and t >= t_inj - 1e-9:
            state["done"] = True
            action(world, t)
    return on_step


def _during(t0: float, t1: float, action: Callable) -> Callable:
    def on_step(world, i, t):
        if t0 - 1e-9 <= t < t1 - 1e-9:
            action(world, t)
    return on_step


def _imu_samples(world, t0: float, t1: float) -> np.ndarray:
    rate = world.imu.params.rate_hz
    k0, k1 = math.ceil(t0 * rate - 1e-9), math.ceil(t1 * rate - 1e-9)
    return np.arange(k0, k1) / rate


def _imu_stale(duration):
    def build(t, period):
        return Injection(on_step=_once_at(t, lambda w, t0: w.imu.model.drop_between(t0, t0 + duration)))
    return build


def _imu_lost(t, period):
    return Injection(on_step=_once_at(t, lambda w, t0: w.imu.model.drop_between(t0, t0 + 1e6)))


def _imu_out_of_range(duration):
    def action(w, t0):
        for ts in _imu_samples(w, t0, t0 + duration):
            w.imu.model.spike_at(float(ts), (60.0, 0.0), 0.0)   # saturates at 4 g: > 39 m/s^2
    return lambda t, period: Injection(on_step=_once_at(t, action))


def _imu_stuck(duration):
    def build(t, period):
        return Injection(on_step=_once_at(t, lambda w, t0: w.imu.model.stuck_between(t0, t0 + duration)))
    return build


def _imu_spike(t, period):
    return Injection(on_step=_once_at(t, lambda w, t0: w.imu.model.spike_at(t0, (20.0, 0.0), 2.0)))


def _drive(node: int, kind: str):
    def build(t, period):
        return Injection(on_step=_once_at(
            t, lambda w, t0: w.drives.inject_fault(node, kind, persistent=(kind == "fault"))))
    return build


def _send_failures(duration):
    def build(t, period):
        return Injection(failing=lambda now, msg: t - 1e-9 <= now < t + duration - 1e-9)
    return build


def _overrun(t, period):
    return Injection(overruns_at={round(t, 9): 1.5 * period, round(t + 0.5, 9): 3.2 * period},
                     fixed_rate_loop=True)


def _junk_frames(t: float) -> list[can.Message]:
    """One cycle's worth of unknown, malformed and bad-valued frames."""
    def m(ident, data, ext=False, **kw):
        msg = can.Message(arbitration_id=ident, data=data, is_extended_id=ext, **kw)
        msg.timestamp = t
        return msg
    acc_id = DEFAULT_CODEC.frame_id("ACC")
    ari_id = DEFAULT_CODEC.frame_id("ARI")
    na = b"\xff\xff" * 3 + b"\xc0\x06"        # J1939 "not available" values, FOM ok, 3 ms latency
    big = DEFAULT_CODEC.encode("ACC", {"lateral_acceleration": 0.0, "longitudinal_acceleration": 300.0,
                                       "vertical_acceleration": 9.81, "lateral_acceleration_fom": 0,
                                       "longitudinal_acceleration_fom": 0, "vertical_acceleration_fom": 0,
                                       "measurement_latency": 0.003}).data
    ok_ari = DEFAULT_CODEC.encode("ARI", {"pitch_rate": 0.0, "roll_rate": 0.0, "yaw_rate": 0.0,
                                          "pitch_rate_fom": 0, "roll_rate_fom": 0, "yaw_rate_fom": 0,
                                          "measurement_latency": 0.003}).data
    return [
        m(0x3F0, bytes(8)),                                   # unknown 11-bit id
        m(0x18FEF100, bytes(8), ext=True),                    # unknown 29-bit id (J1939 CCVS)
        m(0x181, b"\x01\x02"),                                # TPDO1_1, wrong DLC
        m(acc_id, b"\x00\x01\x02", ext=True),                 # ACC, wrong DLC
        m(0x702, b""),                                        # HEARTBEAT_2, DLC 0
        can.Message(arbitration_id=0x182, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(is_error_frame=True, arbitration_id=0, dlc=0),
        m(0x187, bytes(6)),                                   # TPDO1 of node 7 (not ours)
        m(ari_id, ok_ari, ext=True), m(acc_id, big, ext=True),  # a pair, f_y = 300 m/s^2
        m(ari_id, na, ext=True), m(acc_id, na, ext=True),       # a pair, "not available"
    ]


JUNK_PER_CYCLE = {"unknown_frames": 3, "malformed_frames": 4, "error_frames": 1,
                  "imu_rejected_out_of_range": 1, "imu_rejected_not_available": 1}
"""What one cycle's :func:`_junk_frames` adds to the firmware's counters (the ids not in the
table count as unknown: 0x3F0, 0x18FEF100, 0x187; wrong DLC and the remote frame of a known id
as malformed)."""


def _junk(duration):
    def build(t, period):
        def action(w, now):
            for msg in _junk_frames(now):
                w.bus.send(msg)
        return Injection(on_step=_during(t, t + duration, action))
    return build


NORMAL_LOAD_FRAMES_PER_CYCLE = 15.4
"""Frames per control cycle on the bus in a normal run (both directions: 2 IMU + 6 TPDO1 +
0.3 heartbeats in, 6 RPDO1 + SYNC + 0.05 FW_STATUS out; the baseline measures it)."""


def _flood(duration, budget=None, factor=10.0):
    def build(t, period):
        n = int(round(factor * NORMAL_LOAD_FRAMES_PER_CYCLE))
        ids = [(0x3F0 + k, False) for k in range(8)] + [(0x18FEF100 + k, True) for k in range(8)]

        def action(w, now):
            for k in range(n):
                ident, ext = ids[k % len(ids)]
                msg = can.Message(arbitration_id=ident, data=bytes([k & 0xFF]) * 8, is_extended_id=ext)
                msg.timestamp = now
                w.bus.send(msg)
        return Injection(on_step=_during(t, t + duration, action),
                         firmware={} if budget is None else {"max_frames_per_cycle": budget},
                         note=f"{n} frames/cycle")
    return build


FAULTS: tuple[FaultSpec, ...] = (
    FaultSpec("imu_stale", "IMU stale: frames stop for 0.8 s", "hold", _imu_stale(0.8),
              "no ACC/ARI for 0.8 s (> imu_hold_s 0.5 s), then they return"),
    FaultSpec("imu_gap", "IMU frames lost for 60 ms", "tolerated", _imu_stale(0.06),
              "no ACC/ARI for 60 ms (< imu_coast_s 0.1 s): the planner coasts on the estimate"),
    FaultSpec("imu_lost", "IMU lost for good", "hold", _imu_lost, "no ACC/ARI from t on"),
    FaultSpec("imu_out_of_range", "IMU implausible: out of range for 0.1 s", "hold",
              _imu_out_of_range(0.1), "f_y +60 m/s^2, saturating at 4 g (> 39 m/s^2)"),
    FaultSpec("imu_stuck", "IMU implausible: stuck for 0.5 s", "hold", _imu_stuck(0.5),
              "every sample repeats the last one exactly"),
    FaultSpec("imu_spike", "IMU implausible: one spike", "tolerated", _imu_spike,
              "one sample +20 m/s^2 in f_y and +2 rad/s in pitch rate"),
    FaultSpec("drive_heartbeat_lost", "drive 3 heartbeat lost", "safe", _drive(3, "heartbeat_loss")),
    FaultSpec("drive_emcy_fault", "drive 2 EMCY + fault statusword", "safe", _drive(2, "fault")),
    FaultSpec("drive_stuck", "drive 4 stuck (following error)", "safe", _drive(4, "stuck")),
    FaultSpec("send_failures", "send raises for 20 ms", "tolerated", _send_failures(0.02),
              "every send raises can.CanOperationError for 4 cycles"),
    FaultSpec("bus_full", "bus full: send raises for 40 ms", "tolerated", _send_failures(0.04),
              "queue full for 8 cycles (< feedback_timeout_s 50 ms)"),
    FaultSpec("bus_full_long", "bus full: send raises for 200 ms", "safe", _send_failures(0.2),
              "queue full for 40 cycles (> feedback_timeout_s): no SYNC, no feedback"),
    FaultSpec("overrun", "overrun: cycles of 1.5 and 3.2 periods", "tolerated", _overrun,
              "the cycle at t takes 7.5 ms, the one at t + 0.5 s 16 ms (run_fixed_rate loop)"),
    FaultSpec("junk_frames", "unknown and malformed frames for 0.5 s", "tolerated", _junk(0.5),
              "12 frames/cycle: unknown 11/29-bit ids, wrong DLC, remote, error, bad values"),
    FaultSpec("flood_10x", "flood 10x normal load for 1 s (drain 256/cycle, the default)", "tolerated",
              _flood(1.0), "unrelated 11/29-bit frames; default max_frames_per_cycle 256"),
    FaultSpec("flood_10x_small_budget", "flood 10x normal load for 1 s (drain 32/cycle)", "safe",
              _flood(1.0, budget=32), "the same flood; max_frames_per_cycle 32: the backlog delays the feedback"),
)
FAULT_NAMES = tuple(f.name for f in FAULTS)
_BY_NAME = {f.name: f for f in FAULTS}


# ---------------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------------

@dataclass
class FaultRun:
    """One run of the campaign (the baseline has name "baseline")."""

    name: str
    title: str
    expected: str
    detail: str
    t_inject_s: float
    period_s: float
    leg_limits: Any
    # per cycle (scenario time)
    t_s: np.ndarray
    states: list
    modes: list
    phases: list
    fresh: np.ndarray
    fault_codes: np.ndarray
    reference: np.ndarray
    cycle_starts_s: np.ndarray
    # commanded setpoints
    round_t_s: np.ndarray
    round_targets_m: np.ndarray
    sync_t_s: np.ndarray
    counters: dict
    counters_at_injection: dict
    metrics: dict
    window_metrics: dict
    neutral_legs_m: np.ndarray
    wall_s: float
    loop: dict = field(default_factory=dict)
    safe: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)
    outcome: str = ""
    evidence: dict = field(default_factory=dict)

    def first_after(self, predicate, t0: float | None = None) -> float | None:
        """Scenario time of the first cycle at or after t0 (default: injection) that satisfies
        ``predicate(i)``; None if none does."""
        t0 = self.t_inject_s if t0 is None else t0
        for i in np.nonzero(self.t_s >= t0 - 1e-9)[0]:
            if predicate(int(i)):
                return float(self.t_s[i])
        return None

    def counters_delta(self) -> dict:
        before = self.counters_at_injection or {}
        return {k: v - before.get(k, 0) for k, v in self.counters.items()
                if isinstance(v, (int, float)) and v - before.get(k, 0) != 0}

    def to_json(self) -> dict:
        return json_safe({
            "name": self.name, "title": self.title, "expected": self.expected, "detail": self.detail,
            "t_inject_s": self.t_inject_s, "outcome": self.outcome, "safe_state": self.safe,
            "limit_violation": self.limits, "window_metrics": self.window_metrics,
            "run_metrics": self.metrics, "evidence": self.evidence, "loop": self.loop,
            "counters_delta": self.counters_delta(), "counters": self.counters,
            "wall_s": self.wall_s})


def limit_violations(targets_m: np.ndarray, dt: float, limits, segments=None) -> dict:
    """Largest excess of the RPDO targets (K, 6) over the leg limits beyond the quantisation
    allowance (v: 1 LSB/dt, a: 2 LSB/dt^2, j: 4 LSB/dt^3, stroke: 1 LSB), in the limits' units,
    and the peaks as fractions of the limits. ``segments``: index ranges of consecutive cycles."""
    q = POSITION_LSB_M
    out = {"v_excess": 0.0, "a_excess": 0.0, "j_excess": 0.0, "stroke_excess_m": 0.0,
           "v_peak_ratio": 0.0, "a_peak_ratio": 0.0, "j_peak_ratio": 0.0, "rounds": 0}
    if targets_m.size == 0:
        return out
    segments = segments or [(0, len(targets_m))]
    for a, b in segments:
        x = targets_m[a:b]
        out["rounds"] += len(x)
        lo = limits.length_min_m - float(x.min())
        hi = float(x.max()) - limits.length_max_m
        out["stroke_excess_m"] = max(out["stroke_excess_m"], lo - q, hi - q, 0.0)
        for n, (key, lim, allow) in enumerate((("v", limits.v_max_m_s, q / dt),
                                              ("a", limits.a_max_m_s2, 2 * q / dt ** 2),
                                              ("j", limits.j_max_m_s3, 4 * q / dt ** 3)), start=1):
            if len(x) <= n:
                continue
            peak = float(np.abs(np.diff(x, n, axis=0)).max()) / dt ** n
            out[f"{key}_excess"] = max(out[f"{key}_excess"], peak - lim - allow, 0.0)
            out[f"{key}_peak_ratio"] = max(out[f"{key}_peak_ratio"], peak / lim)
    out["largest"] = max(out["v_excess"] / limits.v_max_m_s, out["a_excess"] / limits.a_max_m_s2,
                         out["j_excess"] / limits.j_max_m_s3, out["stroke_excess_m"])
    return out


def _window_metrics(record, t0: float, t1: float, mu_s: float) -> dict:
    t = record.t_s
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    c = record.contact
    mu, n_min, f_n = c.mu[sel], c.n_min[sel], c.f_n[sel]
    if not sel.any():
        return {}
    finite = np.isfinite(mu)
    return {"t0_s": t0, "t1_s": t1,
            "mu_peak": float(np.max(mu)) if finite.all() else math.inf,
            "n_min_min": float(np.min(n_min)), "f_n_min": float(np.min(f_n)),
            "slid": bool(np.any(mu > mu_s)), "tipped": bool(np.any(n_min < 0.0)),
            "lifted": bool(np.any(f_n <= 0.0))}


def run_fault(name: str, config, *, seed: int = 0, t_inject_s: float = 2.0, window_s: float = 2.0,
              scenario=None) -> FaultRun:
    """Run the HIL once with fault ``name`` (or "baseline") injected at ``t_inject_s``."""
    scenario = scenario or load_scenario("horizontal", config.scenario)
    params: HilParams = getattr(config, "hil", None) or HilParams()
    period = 1.0 / params.control_rate_hz
    n_bringup = int(round(params.bringup_s * params.control_rate_hz))
    t_offset = scenario.t_start_s - n_bringup * period     # scenario time - HIL time
    t_inj_hil = round((t_inject_s - t_offset) / period) * period
    if name == "baseline":
        spec = FaultSpec("baseline", "no fault", "tolerated", lambda t, p: Injection())
    else:
        try:
            spec = _BY_NAME[name]
        except KeyError:
            raise ValueError(f"unknown fault {name!r}: one of {', '.join(FAULT_NAMES)}") from None
    inj = spec.build(t_inj_hil, period)
    holder: dict = {}
    fw_config = _firmware_config(config, PLANNER, inj.firmware)

    def factory(cfg, planner_name, bus, clock):
        wrapped = CampaignBus(bus, clock, inj.failing)
        fw = RecordingFirmware(fw_config, wrapped, clock, snapshot_at=t_inj_hil,
                               overruns_at=inj.overruns_at)
        holder["fw"], holder["bus"] = fw, wrapped
        return fw

    started = time.perf_counter()
    if inj.fixed_rate_loop:
        result = run_fixed_rate_hil(scenario, PLANNER, config, seed, firmware_factory=factory,
                                    on_step=inj.on_step)
        loop = {"scheduler": "run_fixed_rate", "cycles": result.loop.cycles,
                "overruns": result.loop.overruns, "skipped_deadlines": result.loop.skipped_deadlines}
    else:
        result = run_hil(scenario, PLANNER, config, seed=seed, firmware_factory=factory,
                         on_step=inj.on_step)
        loop = {"scheduler": "harness"}
    wall = time.perf_counter() - started
    fw: RecordingFirmware = holder["fw"]
    bus: CampaignBus = holder["bus"]
    bus.shutdown()
    log = fw.log
    t_hil = np.array([r[0] for r in log])
    round_t, targets = bus.rounds(fw.params.node_ids)
    run = FaultRun(
        name=spec.name, title=spec.title, expected=spec.expected, detail=spec.detail,
        t_inject_s=float(t_inj_hil + t_offset), period_s=period, leg_limits=fw.config.actuator,
        t_s=t_hil + t_offset, states=[r[1] for r in log], modes=[r[2] for r in log],
        phases=[r[5] for r in log], fresh=np.array([r[4] for r in log]),
        fault_codes=np.array([r[3] for r in log]),
        reference=np.array([r[6] if r[6] is not None else (math.nan,) * 3 for r in log]),
        cycle_starts_s=np.array(fw.cycle_starts) + t_offset,
        round_t_s=round_t + t_offset if round_t.size else round_t, round_targets_m=targets,
        sync_t_s=np.array([t for t, _ in bus.sync]) + t_offset,
        counters=dict(result.firmware_counters), counters_at_injection=fw.snapshot or {},
        metrics=result.metrics, neutral_legs_m=np.array(fw.neutral_legs),
        window_metrics=_window_metrics(result.record, t_inj_hil + t_offset,
                                       t_inj_hil + t_offset + window_s, fw.model.mu_s),
        wall_s=wall, loop=loop)
    if inj.note:
        run.evidence["injected"] = inj.note
    _analyse(run)
    return run


def _segments(run: FaultRun) -> list[tuple[int, int]]:
    """Runs of consecutive cycles with a full RPDO round from the first ACTIVE cycle on."""
    t_active = run.first_after(lambda i: run.states[i] is FirmwareState.ACTIVE, t0=-math.inf)
    if t_active is None or run.round_t_s.size == 0:
        return []
    starts = run.cycle_starts_s
    index = {round(float(t), 9): k for k, t in enumerate(starts)}
    ks = np.array([index.get(round(float(t), 9), -10) for t in run.round_t_s])
    keep = run.round_t_s >= t_active - 1e-9
    segs, a = [], None
    idx = np.nonzero(keep)[0]
    for n, j in enumerate(idx):
        if a is None:
            a = j
        nxt = idx[n + 1] if n + 1 < len(idx) else None
        if nxt is None or ks[nxt] != ks[j] + 1:
            segs.append((int(a), int(j) + 1))
            a = None
    return segs


def _analyse(run: FaultRun) -> None:
    dt = run.period_s
    run.limits = limit_violations(run.round_targets_m, dt, run.leg_limits, _segments(run))
    t0 = run.t_inject_s
    after = lambda t: None if t is None else round(t - t0, 6)  # noqa: E731
    safe: dict = {}
    t_fault = run.first_after(lambda i: run.states[i] is FirmwareState.FAULT)
    t_hold = run.first_after(lambda i: run.states[i] is FirmwareState.ACTIVE and run.modes[i] in ("hold", "ramp"))
    if t_fault is not None:
        i_f = int(np.searchsorted(run.t_s, t_fault - 1e-9))
        safe["fault_code"] = FaultCode.NAMES.get(int(run.fault_codes[i_f]), "?")
        safe["fault_after_s"] = after(t_fault)
        safe["at_rest_after_s"] = after(run.first_after(lambda i: run.phases[i] in ("holding", "ramping", "done"), t_fault))
        safe["neutral_after_s"] = after(run.first_after(lambda i: run.phases[i] == "done", t_fault))
        safe["holding_after_s"] = after(run.first_after(lambda i: run.phases[i] == "holding", t_fault))
    if t_hold is not None and (t_fault is None or t_hold < t_fault):
        safe["hold_after_s"] = after(t_hold)
        t_ramp = run.first_after(lambda i: run.modes[i] == "ramp", t_hold)
        safe["ramp_after_s"] = after(t_ramp)
        if t_ramp is not None:
            safe["neutral_after_s"] = after(run.first_after(
                lambda i: run.modes[i] == "ramp" and float(np.nanmax(np.abs(run.reference[i]))) < 1e-3, t_ramp))
        t_track = run.first_after(lambda i: run.modes[i] == "track", t_hold)
        safe["track_again_after_s"] = after(t_track)
    run.safe = safe
    if run.loop.get("scheduler") == "run_fixed_rate":
        _check_grid(run)
    # evidence of the loop going on: cycles and SYNCs per simulated second in the fault window
    w0, w1 = t0, t0 + (run.window_metrics.get("t1_s", t0 + 1.0) - t0)
    span = w1 - w0
    cycles = int(np.sum((run.cycle_starts_s >= w0 - 1e-9) & (run.cycle_starts_s < w1 - 1e-9)))
    syncs = int(np.sum((run.sync_t_s >= w0 - 1e-9) & (run.sync_t_s < w1 - 1e-9)))
    run.evidence.update({"cycles_per_s": cycles / span, "sync_attempts_per_s": syncs / span,
                         "final_state": run.states[-1].name.lower() if run.states else "",
                         "cycle_exceptions": run.counters.get("cycle_exceptions", 0)})
    if "fault_after_s" in safe:
        run.outcome = f"FAULT ({safe['fault_code']})"
    elif "hold_after_s" in safe:
        run.outcome = "hold" + (", ramp to neutral" if safe.get("ramp_after_s") is not None else "") + \
            (", tracking again" if safe.get("track_again_after_s") is not None else "")
    else:
        run.outcome = "n/a: loop continues"


# ---------------------------------------------------------------------------------------------
# The campaign
# ---------------------------------------------------------------------------------------------

def run_campaign(config=None, *, faults=None, seed: int | None = None, t_inject_s: float = 2.0,
                 window_s: float = 2.0, progress: Callable[[str], None] | None = None) -> list[FaultRun]:
    """The baseline, then one run per fault (default: every one of :data:`FAULTS`)."""
    from .config import Config

    config = config or Config()
    seed = (getattr(config, "hil", None) or HilParams()).seed if seed is None else int(seed)
    scenario = load_scenario("horizontal", config.scenario)
    if not isinstance(scenario, HorizontalScenario):  # pragma: no cover - load_scenario contract
        raise TypeError("the campaign runs the horizontal scenario")
    if not (scenario.t_start_s < t_inject_s < scenario.t_end_s):
        raise ValueError(f"t_inject_s {t_inject_s} outside the scenario (0, {scenario.t_end_s})")
    names = ["baseline"] + list(FAULT_NAMES if faults is None else faults)
    runs = []
    for name in names:
        run = run_fault(name, config, seed=seed, t_inject_s=t_inject_s, window_s=window_s,
                        scenario=scenario)
        runs.append(run)
        if progress is not None:
            progress(f"{name}: {run.outcome} ({run.wall_s:.1f} s)")
    return runs


def _fmt_s(x) -> str:
    return "-" if x is None else f"{1000 * x:.0f} ms" if x < 1.0 else f"{x:.2f} s"


def _time_to_safe(run: FaultRun) -> str:
    s = run.safe
    if "fault_after_s" in s:
        parts = [f"FAULT {_fmt_s(s['fault_after_s'])}", f"legs at rest {_fmt_s(s['at_rest_after_s'])}"]
        if s.get("neutral_after_s") is not None:
            parts.append(f"neutral {_fmt_s(s['neutral_after_s'])}")
        elif s.get("holding_after_s") is not None:
            parts.append(f"holding {_fmt_s(s['holding_after_s'])}")
        return "; ".join(parts)
    if "hold_after_s" in s:
        parts = [f"hold {_fmt_s(s['hold_after_s'])}"]
        if s.get("ramp_after_s") is not None:
            parts.append(f"ramp {_fmt_s(s['ramp_after_s'])}")
        if s.get("neutral_after_s") is not None:
            parts.append(f"neutral {_fmt_s(s['neutral_after_s'])}")
        if s.get("track_again_after_s") is not None:
            parts.append(f"tracking again {_fmt_s(s['track_again_after_s'])}")
        return "; ".join(parts)
    return "n/a: loop continues"


_EVIDENCE_KEYS = ("imu_rejected_out_of_range", "imu_rejected_stuck", "imu_rejected_jump",
                  "imu_rejected_not_available", "unknown_frames", "malformed_frames", "error_frames",
                  "send_failures", "overruns", "skipped_deadlines", "drain_limit_hits",
                  "ignored_frames", "imu_coast", "stale")


def _evidence(run: FaultRun) -> str:
    d = run.counters_delta()
    parts = [f"{k} +{d[k]}" for k in _EVIDENCE_KEYS if d.get(k)]
    e = run.evidence
    parts.append(f"{e['cycles_per_s']:.0f} cycles/s")
    if run.loop.get("scheduler") == "run_fixed_rate":
        parts.append(f"starts on the grid: {e.get('on_grid')}")
    parts.append(f"exceptions {e['cycle_exceptions']}")
    parts.append(f"final {e['final_state']}")
    return ", ".join(parts)


def _mu(x) -> str:
    return "inf" if x is None or not math.isfinite(x) else f"{x:.3f}"


def campaign_table(runs: list[FaultRun]) -> str:
    """The markdown table of faults.md (and the README's "Faults" section)."""
    base = next((r for r in runs if r.name == "baseline"), None)
    head = ("| fault | outcome | time from injection to safe state | largest limit violation "
            "(v / a / j / stroke) | peak use of v / a / j | mu_peak (baseline) | n_min_min [m/s^2] | "
            "slid / tipped / lifted | evidence |\n|---|---|---|---|---|---|---|---|---|---|")
    rows = [head]
    for r in runs:
        lim, w = r.limits, r.window_metrics
        viol = (f"{lim['v_excess']:.0f} / {lim['a_excess']:.0f} / {lim['j_excess']:.0f} / "
                f"{lim['stroke_excess_m']:.0f}")
        use = f"{lim['v_peak_ratio']:.2f} / {lim['a_peak_ratio']:.2f} / {lim['j_peak_ratio']:.2f}"
        mu = _mu(w.get("mu_peak"))
        if base is not None and r is not base:
            mu += f" ({_mu(base.window_metrics.get('mu_peak'))})"
        flags = " / ".join("yes" if w.get(k) else "no" for k in ("slid", "tipped", "lifted"))
        rows.append(f"| {r.title} | {r.outcome} | {_time_to_safe(r)} | {viol} | {use} | {mu} | "
                    f"{w.get('n_min_min', math.nan):.2f} | {flags} | {_evidence(r)} |")
    return "\n".join(rows) + "\n"


def _check_grid(run: FaultRun) -> None:
    starts = run.cycle_starts_s - run.cycle_starts_s[0]
    k = np.round(starts / run.period_s)
    run.evidence["on_grid"] = bool(np.allclose(starts, k * run.period_s, atol=1e-9))


def campaign_markdown(runs: list[FaultRun], t_inject_s: float, window_s: float, seed: int) -> str:
    return (f"# Fault campaign: horizontal scenario, {PLANNER}, seed {seed}\n\n"
            f"Each fault is injected at t = {t_inject_s:.1f} s (scenario time, during the "
            f"acceleration); metrics over [{t_inject_s:.1f}, {t_inject_s + window_s:.1f}] s. "
            "Limit violations are the excess of the RPDO1 targets over the leg limits beyond the "
            "1e-6 m quantisation allowance (m/s, m/s^2, m/s^3, m); 'peak use' is the largest "
            "|v|, |a|, |j| of the targets as a fraction of the limit.\n\n" + campaign_table(runs))


def faults_command(out_dir: Path, config, *, t_inject_s: float = 2.0, window_s: float = 2.0,
                   seed: int | None = None, quiet: bool = False) -> int:
    """``aac faults --out DIR``: DIR/faults.md and DIR/faults.json (all or nothing)."""
    seed = config.hil.seed if seed is None else seed
    say = None if quiet else (lambda s: print(f"aac faults: {s}", file=sys.stderr))
    runs = run_campaign(config, seed=seed, t_inject_s=t_inject_s, window_s=window_s, progress=say)
    md = campaign_markdown(runs, t_inject_s, window_s, seed)
    with staged_output(out_dir) as staging:
        (staging / "faults.md").write_text(md, encoding="utf-8")
        write_json(staging / "faults.json", {
            "scenario": "horizontal", "planner": PLANNER, "seed": seed, "t_inject_s": t_inject_s,
            "window_s": window_s, "runs": [r.to_json() for r in runs]})
    if not quiet:
        print(md)
        bad = [r.name for r in runs if r.limits.get("largest", 0.0) > 0.0]
        print(f"aac faults: wrote {out_dir}/faults.md, faults.json; limit violations: "
              f"{', '.join(bad) if bad else 'none'}", file=sys.stderr)
    return 0
