"""``aac timing``: the firmware's timing budget (issue 5, item 3).

One run of the firmware against the HIL (:func:`hil.harness.run_hil`) at ``--rate`` for
``--duration`` seconds of scenario time, in real time (a :class:`hal.clock.MonotonicClock` with
absolute deadlines) or, with ``--simulated-clock``, compute alone:

1. record: the HIL runs once on the simulated clock with the firmware's bus wrapped in a
   :class:`hal.replay_bus.RecordingBus`, which keeps, per firmware call (configure, activate,
   request_stop, cycle, each with its clock time), exactly the frames ``recv(timeout=0)``
   returned, timestamps included. The firmware's behaviour depends only on those frames and the
   clock, so this is its whole input (:func:`record_hil`);
2. replay: a fresh firmware, built the same way (same configuration and planner, a
   SimulatedClock set to each call's time), on a :class:`hal.replay_bus.ReplayBus` (``recv``
   returns the call's recorded frames, then None; ``send`` counts a frame without copying it)
   gets the same calls at the same times (:func:`replay`). Nothing runs between its cycles, so
   its ``stage_times()`` are the firmware's compute alone. Every replay checks each cycle's
   commanded setpoint (bit for bit) and the number of frames sent against the HIL run; a
   divergence is an error, not a figure;
3. the replay is run ``--replay-runs`` times (default 3); every reported figure (``cycle``,
   ``cycle_cpu``, ``stages``, ``deadline_misses``, the budget lines, the compute bound) is that
   of the ONE full run with the lowest cycle CPU-time p99 (best-of-N, never mixed across runs); each
   run's cycle statistics are listed under ``replay.runs``.

The rule: ``--simulated-clock`` gates on the replay, and there on each cycle's thread CPU time
(``time.thread_time_ns``: cycle p99, p99 / period, max; the stage lines stay wall-clock, the only
per-stage figure): on a busy machine the wall-clock p99 is the neighbours' scheduler slices
(4.3 ms measured where the CPU-time p99 was 0.39 ms). Both are reported. Real time gates on the
wall clock, which is what a deadline sees. Inside the HIL the emulated world (drive
models, FK, plant: numpy-heavy) runs in the firmware's thread between its cycles and evicts its
working set from the caches, and python-can's virtual bus deep-copies each sent frame for every
other bus on the channel; both are charged to the firmware's stages there. Those in-HIL figures
(of the recording run, whose proxy adds a list append per frame) are reported next to the
replay's (``in_hil``), and ``--simulated-clock --in-hil`` measures inside the HIL as before (no
recording, no replay; its figures then gate). Measured, over the cycles from the firmware's first
ACTIVE cycle on (the bring-up handshake is left out):

- compute time per stage (:data:`firmware_py.app.STAGES`, from ``Firmware.stage_times()``) and of
  the whole cycle: p50 / p99 / p99.9 / max [us]; also the cycle's thread CPU time
  (``time.thread_time_ns``), which a neighbour's preemption does not inflate;
- period jitter (real time): wake-up time minus deadline, p50 / p99 / max [us];
- deadline misses: real time, cycles whose start lateness + compute overran the period (and the
  harness's / firmware's overrun counter: HIL steps, world emulation included, that ended after
  the next deadline); simulated clock, cycles whose thread CPU time exceeded the period;
- CPU load: process CPU time / wall time, and per core (divided by the cores this process may
  run on); the firmware's own share (sum of cycle times / wall time);
- worst-case CAN bus load (:func:`bus.load.bus_load`): per control cycle six RPDO1 + SYNC + six
  TPDO1, IMU ACC + ARI at the IMU's rate, heartbeats and FW_STATUS at their periods; bitrate
  from ``--bitrate``, else ``[bus] bitrate``, else 1 Mbit/s (:data:`DEFAULT_BITRATE`);
- the end-to-end latency budget, IMU sample -> setpoint applied (:func:`latency_budget`).

Everything is compared with a budget file (``--budget``, default ``deploy/timing_budget.toml``;
:class:`TimingBudget`): exit 1 when a line is over (each named on stderr), 2 for a bad budget
file (the key named). ``--report DIR`` writes DIR/timing.md, DIR/timing.json, DIR/timing.png.

Highest rate (``max_rate_hz``), the rule:

- without ``--find-max-rate``: ``min(compute bound, bus bound)`` rounded down, where the compute
  bound is the rate at which this run's cycle CPU-time p99 is ``cycle.p99_period_fraction`` (0.5) of the
  period and the bus bound the rate at which the bus load reaches ``bus.max_load``;
- with ``--find-max-rate``: each of :data:`CANDIDATE_RATES_HZ` is run for ``--trial-duration``
  on the simulated clock (recorded and replayed as above, or in the HIL under ``--in-hil``; and,
  unless ``--simulated-clock``, also in real time); ``max_rate_hz`` is the highest candidate
  whose simulated-clock run meets ``cycle.p99_period_fraction`` (by the
  cycle's thread CPU time: on the shared machines the wall-clock p99 is the neighbours' 4 ms
  scheduler slices, not the firmware) and
  ``deadlines.max_misses`` and whose bus load meets ``bus.max_load``. The real-time trials are
  reported per rate (``max_rate_realtime_hz``: highest candidate that also meets the real-time
  miss fraction and the latency lines) but do not gate ``max_rate_hz``: in the HIL the emulated
  world runs in the firmware's thread (it costs more than the firmware per step) and on the
  shared build machines the neighbours' preemption dominates, so the real-time figure measures
  the machine's load, not what the firmware needs.
"""
from __future__ import annotations

import dataclasses
import math
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus.load import bus_load, frame_bits_worst_case
from bus.messages import MessageTable, build_table
from firmware_py.app import STAGES
from bus.messages import FirmwareState

from .config import Config, ConfigError, read_toml

__all__ = ["TimingBudget", "load_budget", "DEFAULT_BUDGET_PATH", "DEFAULT_BITRATE",
           "CANDIDATE_RATES_HZ", "cyclic_frame_rates", "bus_load_report", "latency_budget",
           "frame_bits_nominal", "measure", "timing_command", "add_timing_arguments",
           "run_timing", "stats_us", "record_hil", "replay", "Recording", "DEFAULT_REPLAY_RUNS"]

DEFAULT_BUDGET_PATH = Path(__file__).resolve().parents[1] / "deploy" / "timing_budget.toml"
DEFAULT_BITRATE = 1_000_000
"""bit/s when neither ``--bitrate`` nor ``[bus] bitrate`` says: classical CAN's top rate. At
500 kbit/s the 200 Hz frame set alone is 71 % of the bus in the worst case (see README)."""
CANDIDATE_RATES_HZ = (200.0, 250.0, 1000.0 / 3.0, 500.0, 1000.0)
"""Rates tried by ``--find-max-rate`` (periods 5, 4, 3, 2, 1 ms)."""
PERCENTILES = (("p50_us", 50.0), ("p99_us", 99.0), ("p999_us", 99.9))
DEFAULT_REPLAY_RUNS = 3
"""Replays per simulated-clock measurement (``--replay-runs``); the figures are the best run's."""


# ---------------------------------------------------------------------------------------------
# Budget
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TimingBudget:
    """``deploy/timing_budget.toml``: every key optional (see the shipped file for the why)."""

    cycle_p99_us: float = 500.0
    cycle_p99_period_fraction: float = 0.5
    cycle_max_us: float | None = None
    stage_p99_us: dict = field(default_factory=dict)
    max_misses: int = 0
    max_miss_fraction_realtime: float = 0.01
    max_bus_load: float = 0.5
    max_latency_worst_ms: float | None = 20.0
    max_latency_typical_ms: float | None = 15.0
    source: str = "built-in defaults"


# (section, key) -> (TimingBudget field, type, lower bound)
_BUDGET_KEYS = {
    ("cycle", "p99_us"): ("cycle_p99_us", float, 0.0),
    ("cycle", "p99_period_fraction"): ("cycle_p99_period_fraction", float, 0.0),
    ("cycle", "max_us"): ("cycle_max_us", float, 0.0),
    ("deadlines", "max_misses"): ("max_misses", int, 0),
    ("deadlines", "max_miss_fraction_realtime"): ("max_miss_fraction_realtime", float, 0.0),
    ("bus", "max_load"): ("max_bus_load", float, 0.0),
    ("latency", "max_worst_ms"): ("max_latency_worst_ms", float, 0.0),
    ("latency", "max_typical_ms"): ("max_latency_typical_ms", float, 0.0),
}
_SECTIONS = ("cycle", "stages", "deadlines", "bus", "latency")


def _number(value, tp, key: str, where: str):
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key}: expected an integer, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: {key}: expected a finite number, got {value!r}")
    return float(value)


def budget_from_dict(table: dict, where: str = "budget") -> TimingBudget:
    """A :class:`TimingBudget` from a parsed TOML table; a bad key is a ConfigError naming it."""
    values: dict[str, Any] = {"source": where}
    for section, body in table.items():
        if section not in _SECTIONS:
            raise ConfigError(f"{where}: unknown key {section!r} (known: {', '.join(_SECTIONS)})")
        if not isinstance(body, dict):
            raise ConfigError(f"{where}: {section}: expected a table [{section}], got {body!r}")
        if section == "stages":
            stages = {}
            for name, value in body.items():
                if name not in STAGES:
                    raise ConfigError(f"{where}: unknown key 'stages.{name}' "
                                      f"(known here: {', '.join(STAGES)})")
                v = _number(value, float, f"stages.{name}", where)
                if v <= 0:
                    raise ConfigError(f"{where}: stages.{name}: must be > 0 us, got {value!r}")
                stages[name] = v
            values["stage_p99_us"] = stages
            continue
        known = sorted(k for s, k in _BUDGET_KEYS if s == section)
        for key, value in body.items():
            spec = _BUDGET_KEYS.get((section, key))
            if spec is None:
                raise ConfigError(f"{where}: unknown key '{section}.{key}' "
                                  f"(known here: {', '.join(known)})")
            name, tp, lower = spec
            v = _number(value, tp, f"{section}.{key}", where)
            if v < lower:
                raise ConfigError(f"{where}: {section}.{key}: must be >= {lower}, got {value!r}")
            values[name] = v
    return TimingBudget(**values)


def load_budget(path: str | Path | None) -> TimingBudget:
    """Read a budget TOML file (None: ``deploy/timing_budget.toml``, or the built-in defaults
    when that file is not there)."""
    if path is None:
        if not DEFAULT_BUDGET_PATH.is_file():
            return TimingBudget()
        path = DEFAULT_BUDGET_PATH
    path = Path(path)
    table = read_toml(path, "the budget")
    return budget_from_dict(table, str(path))


# ---------------------------------------------------------------------------------------------
# Bus load and latency (pure functions: the tests check them against hand calculations)
# ---------------------------------------------------------------------------------------------

def frame_bits_nominal(dlc: int, extended: bool) -> int:
    """Frame length without stuff bits (the first terms of docs/BUS.md's formulas)."""
    return 8 * dlc + (67 if extended else 47)


def cyclic_frame_rates(rate_hz: float, imu_rate_hz: float = 200.0,
                       heartbeat_period_s: float = 0.1, status_period_s: float = 0.1) -> dict:
    """{message kind or name: frames/s (each node's, for per-node kinds)} of the running system."""
    return {"RPDO1": rate_hz, "SYNC": rate_hz, "TPDO1": rate_hz,
            "ACC": imu_rate_hz, "ARI": imu_rate_hz,
            "HEARTBEAT": 1.0 / heartbeat_period_s, "FW_STATUS": 1.0 / status_period_s}


def _messages(table: MessageTable, name: str):
    per_node = table.per_node(name)
    return list(per_node.values()) if per_node else [table.get(name)]


def bus_load_report(rates: dict, bitrate: float, table: MessageTable) -> dict:
    """The load (0..1, worst-case stuffing) and a row per message kind."""
    rows = []
    total_bits = 0.0
    for name, rate in rates.items():
        msgs = _messages(table, name)
        m = msgs[0]
        bits = frame_bits_worst_case(m.dlc, m.is_extended)
        bps = rate * sum(frame_bits_worst_case(x.dlc, x.is_extended) for x in msgs)
        total_bits += bps
        rows.append({"message": name, "count": len(msgs), "dlc": m.dlc,
                     "extended": m.is_extended, "frames_per_s": rate * len(msgs),
                     "bits_worst": bits, "bits_per_s": bps, "load": bps / bitrate})
    load = bus_load(rates, bitrate, table)
    assert abs(load - total_bits / bitrate) < 1e-9
    return {"load": load, "bitrate": bitrate, "bits_per_s": total_bits, "frames": rows}


def bus_bound_hz(rates_at: dict, bitrate: float, table: MessageTable, max_load: float) -> float:
    """Control rate at which the bus load reaches ``max_load`` (the load is affine in the rate:
    RPDO1, SYNC and TPDO1 scale with it, the rest does not)."""
    per_cycle = sum(frame_bits_worst_case(m.dlc, m.is_extended)
                    for name in ("RPDO1", "SYNC", "TPDO1") for m in _messages(table, name))
    fixed = sum(rate * sum(frame_bits_worst_case(m.dlc, m.is_extended) for m in _messages(table, n))
                for n, rate in rates_at.items() if n not in ("RPDO1", "SYNC", "TPDO1"))
    return max(0.0, (max_load * bitrate - fixed) / per_cycle)


def _bus_time_ms(bits: float, bitrate: float) -> float:
    return 1e3 * bits / bitrate


def latency_budget(*, rate_hz: float, bitrate: float, table: MessageTable, imu_latency_s: float,
                   transport_delay_s: float, cycle_p50_us: float, cycle_p99_us: float,
                   jitter_p50_us: float = 0.0, jitter_p99_us: float = 0.0) -> dict:
    """IMU sample -> setpoint applied by the drive, term by term, worst and typical [ms].

    Worst: a frame already on the bus blocks each transmission (the longest frame of the table,
    CAN does not preempt), worst-case stuffing, a full period of waiting plus the p99 wake-up
    jitter, the p99 cycle. Typical: no blocking, no stuff bits, half a period plus the median
    jitter, the median cycle. The drive applies the targets at SYNC (the firmware sends the six
    RPDO1 first, SYNC last), then its transport delay.
    """
    period_ms = 1e3 / rate_hz
    longest = max(frame_bits_worst_case(m.dlc, m.is_extended) for m in table)
    imu = [table.get("ACC"), table.get("ARI")]
    cmd = _messages(table, "RPDO1") + [table.get("SYNC")]
    worst = lambda ms: sum(frame_bits_worst_case(m.dlc, m.is_extended) for m in ms)  # noqa: E731
    nominal = lambda ms: sum(frame_bits_nominal(m.dlc, m.is_extended) for m in ms)  # noqa: E731
    terms = [
        {"term": "IMU sample -> frame sent (IMU latency)",
         "worst_ms": 1e3 * imu_latency_s, "typical_ms": 1e3 * imu_latency_s,
         "note": "hil.imu.latency_s (stated in each frame; the firmware stamps the sample time)"},
        {"term": "ACC + ARI on the bus",
         "worst_ms": _bus_time_ms(longest + worst(imu), bitrate),
         "typical_ms": _bus_time_ms(nominal(imu), bitrate),
         "note": f"2 extended 8-byte frames; worst: + one {longest}-bit frame blocking, stuffed"},
        {"term": "wait for the next cycle",
         "worst_ms": period_ms + 1e-3 * jitter_p99_us,
         "typical_ms": 0.5 * period_ms + 1e-3 * jitter_p50_us,
         "note": "up to one period (mean half) + wake-up jitter p99 (p50)"},
        {"term": "cycle compute",
         "worst_ms": 1e-3 * cycle_p99_us, "typical_ms": 1e-3 * cycle_p50_us,
         "note": "p99 (p50) of the whole cycle"},
        {"term": "6 RPDO1 + SYNC on the bus",
         "worst_ms": _bus_time_ms(longest + worst(cmd), bitrate),
         "typical_ms": _bus_time_ms(nominal(cmd), bitrate),
         "note": "SYNC last; worst: + one frame blocking, stuffed"},
        {"term": "drive applies at SYNC (transport delay)",
         "worst_ms": 1e3 * transport_delay_s, "typical_ms": 1e3 * transport_delay_s,
         "note": "hil.drive.transport_delay_s (CSP interpolation, current loop)"},
    ]
    return {"terms": terms,
            "total_worst_ms": sum(t["worst_ms"] for t in terms),
            "total_typical_ms": sum(t["typical_ms"] for t in terms)}


# ---------------------------------------------------------------------------------------------
# Measurement
# ---------------------------------------------------------------------------------------------

def stats_us(samples_us) -> dict:
    """{n, p50_us, p99_us, p999_us, max_us} of samples given in us (None values when empty)."""
    a = np.asarray(samples_us, dtype=float)
    if a.size == 0:
        return {"n": 0, **{k: None for k, _ in PERCENTILES}, "max_us": None}
    out = {"n": int(a.size)}
    out.update({k: float(np.percentile(a, q)) for k, q in PERCENTILES})
    out["max_us"] = float(a.max())
    return out


class _TimedFirmware:
    """Wraps the firmware for the harness: resets its stage-time ring at the first ACTIVE cycle
    (the bring-up handshake is not what the budget is about) and takes each cycle's thread CPU
    time. Everything else is the firmware's own (attribute access is delegated)."""

    def __init__(self, firmware) -> None:
        self._fw = firmware
        self.cycles = 0
        self.first_active = None
        self.cpu_ns: list[int] = []

    def __getattr__(self, name):
        return getattr(self._fw, name)

    def cycle(self):
        fw = self._fw
        if self.first_active is None and fw.state is FirmwareState.ACTIVE:
            fw.reset_stage_times()
            self.first_active = self.cycles
            self.cpu_ns.clear()
        c0 = time.thread_time_ns()
        result = fw.cycle()
        self.cpu_ns.append(time.thread_time_ns() - c0)
        self.cycles += 1
        return result


class _Recorder:
    """Wraps the (timed) firmware in the recording HIL run: every call the harness makes on it
    (configure, activate, request_stop, cycle) is an event ``(name, clock time, step)``, the
    step being the :class:`hal.replay_bus.RecordingBus` step that holds the frames ``recv``
    returned during that call; and each cycle's commanded setpoint (float64 bytes, None when
    no RPDO1 was sent). Nothing is recorded inside the firmware's timed section except the
    proxy's list appends in recv/send."""

    _CALLS = ("configure", "activate", "request_stop")

    def __init__(self, firmware, bus, clock) -> None:
        self._fw = firmware
        self.bus = bus
        self._clock = clock
        self.events: list[tuple[str, float, int]] = []
        self.setpoints: list[bytes | None] = []

    def __getattr__(self, name):
        if name in _Recorder._CALLS:
            method = getattr(self._fw, name)

            def call(*args, **kwargs):
                if args or kwargs:
                    raise TypeError(f"the recorder replays {name}() without arguments")
                self.events.append((name, self._clock.now(), self.bus.begin()))
                return method()
            return call
        return getattr(self._fw, name)

    def cycle(self):
        self.events.append(("cycle", self._clock.now(), self.bus.begin()))
        result = self._fw.cycle()
        sp = result.setpoint_m
        self.setpoints.append(None if sp is None else np.asarray(sp, dtype=np.float64).tobytes())
        return result


def _run_config(config: Config, rate_hz: float, duration_s: float) -> Config:
    try:
        hil = dataclasses.replace(config.hil, control_rate_hz=float(rate_hz),
                                  duration_s=float(duration_s))
    except ValueError as exc:
        raise ConfigError(f"--rate {rate_hz:g} / --duration {duration_s:g}: {exc}") from exc
    period = 1.0 / rate_hz
    n_steps = int(math.ceil((duration_s + hil.bringup_s + hil.shutdown_s) / period)) + 16
    firmware = dataclasses.replace(config.firmware,
                                   timing_capacity=max(config.firmware.timing_capacity, n_steps))
    return dataclasses.replace(config, hil=hil, firmware=firmware)


def _compute_figures(fw: _TimedFirmware, period_us: float) -> dict:
    """Stage / cycle / CPU-time statistics of a timed firmware's cycles since its first ACTIVE."""
    times = fw._fw.stage_times()
    n = len(times["total"])
    total = np.asarray(times["total"], dtype=float)
    cpu_us = np.asarray(fw.cpu_ns[-n:], dtype=float) / 1e3 if n else np.zeros(0)
    return {"n": n, "times": times, "total": total, "cpu_us": cpu_us,
            "cycle": stats_us(total), "cycle_cpu": stats_us(cpu_us),
            "stages": {name: stats_us(times[name]) for name in STAGES},
            "misses_cpu": int(np.count_nonzero(cpu_us > period_us)),
            "wall_over_period": int(np.count_nonzero(total > period_us))}


@dataclass
class Recording:
    """One HIL run's complete input to the firmware (see :func:`record_hil`)."""

    config: Config
    planner: str
    events: list          # (name, clock time, step) per firmware call, in order
    steps: list           # RecordingBus.steps: (received messages, sent (id, bytes)) per step
    setpoints: list       # per cycle: commanded setpoint float64 bytes or None
    timed: Any            # the HIL run's _TimedFirmware (its in-HIL stage times)
    result: Any           # the HilResult

    @property
    def frames_sent(self) -> int:
        return sum(len(sent) for _, sent in self.steps)

    @property
    def frames_received(self) -> int:
        return sum(len(received) for received, _ in self.steps)


def record_hil(scenario, planner: str, cfg: Config, *, seed: int | None = None,
               progress=None) -> Recording:
    """Run the HIL once on the simulated clock with the firmware's bus wrapped in a
    :class:`hal.replay_bus.RecordingBus`: the firmware's whole input (frames received per call,
    and the clock times of the calls) is captured, with its in-HIL stage times."""
    from hal.replay_bus import RecordingBus
    from hil.harness import default_firmware_factory, run_hil

    holder: dict = {}

    def factory(c, planner_name, bus, clock):
        rec_bus = RecordingBus(bus)
        timed = _TimedFirmware(default_firmware_factory(c, planner_name, rec_bus, clock))
        holder.update(rec=_Recorder(timed, rec_bus, clock), config=c, planner=planner_name)
        return holder["rec"]

    result = run_hil(scenario, planner, cfg, seed=seed, realtime=False, progress=progress,
                     firmware_factory=factory)
    rec: _Recorder = holder["rec"]
    rec.bus.shutdown()
    # the firmware's own configuration and planner, as the harness built it: on a 3-D scenario
    # the 6-DOF firmware (firmware.motion = "3d", fmpa3 as fmpa3d: hil.harness.firmware_config3d)
    return Recording(holder["config"], holder["planner"], rec.events, rec.bus.steps, rec.setpoints,
                     rec._fw, result)


def replay(recording: Recording, *, keep_sent: bool = False) -> dict:
    """A fresh firmware (same configuration and planner as the recording, a SimulatedClock set to
    each call's recorded time) on a :class:`hal.replay_bus.ReplayBus` fed the recorded frames;
    the same calls at the same times. Returns its timed firmware, the per-cycle setpoint check
    against the recording, the frames sent (``keep_sent``: their (id, bytes) too) and its CPU."""
    import gc

    from hal.clock import SimulatedClock
    from hal.replay_bus import ReplayBus
    from hil.harness import default_firmware_factory

    clock = SimulatedClock(0.0)
    bus = ReplayBus(keep_sent=keep_sent)
    fw = _TimedFirmware(default_firmware_factory(recording.config, recording.planner, bus, clock))
    steps, expected = recording.steps, recording.setpoints
    mismatches, first_mismatch, j = 0, None, 0
    sent_per_step = [] if keep_sent else None
    gc.collect()
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        for name, t, k in recording.events:
            if t != clock.now():
                clock.sleep_until(t)
            bus.load(steps[k][0])
            n_sent = len(bus.sent) if keep_sent else 0
            if name == "cycle":
                sp = fw.cycle().setpoint_m
                got = None if sp is None else np.asarray(sp, dtype=np.float64).tobytes()
                if got != expected[j]:
                    mismatches += 1
                    if first_mismatch is None:
                        first_mismatch = j
                j += 1
            else:
                getattr(fw, name)()
            if keep_sent:
                sent_per_step.append(bus.sent[n_sent:])
    finally:
        cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
        usage1 = resource.getrusage(resource.RUSAGE_SELF)
        bus.shutdown()
    return {"timed": fw, "cycles_compared": j, "setpoint_mismatches": mismatches,
            "first_mismatch_cycle": first_mismatch, "frames_sent": bus.frames_sent,
            "frames_received": bus.frames_received, "sent_per_step": sent_per_step,
            "cpu": {"process_cpu_s": cpu_s, "wall_s": wall_s,
                    "voluntary_context_switches": usage1.ru_nvcsw - usage0.ru_nvcsw,
                    "involuntary_context_switches": usage1.ru_nivcsw - usage0.ru_nivcsw}}


def measure(scenario, planner: str, config: Config, rate_hz: float, duration_s: float, *,
            realtime: bool, seed: int | None = None, progress=None, in_hil: bool = False,
            replay_runs: int = DEFAULT_REPLAY_RUNS) -> dict:
    """One HIL run at ``rate_hz``; the raw timing figures (see the module docstring). On the
    simulated clock without ``in_hil`` the figures are those of the best of ``replay_runs``
    replays of the run (compute alone), the HIL run's own under ``in_hil``."""
    from hil.harness import default_firmware_factory, run_hil

    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration must be > 0 s, got {duration_s!r}")
    if isinstance(replay_runs, bool) or not isinstance(replay_runs, int) or replay_runs < 1:
        raise ConfigError(f"--replay-runs must be an integer >= 1, got {replay_runs!r}")
    cfg = _run_config(config, rate_hz, duration_s)
    use_replay = not realtime and not in_hil
    holder: dict = {}

    def factory(c, planner_name, bus, clock):
        holder["fw"] = _TimedFirmware(default_firmware_factory(c, planner_name, bus, clock))
        return holder["fw"]

    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    if use_replay:
        recording = record_hil(scenario, planner, cfg, seed=seed, progress=progress)
        result, hil_fw = recording.result, recording.timed
    else:
        result = run_hil(scenario, planner, cfg, seed=seed, realtime=realtime, progress=progress,
                         firmware_factory=factory)
        hil_fw = holder["fw"]
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    i0 = hil_fw.first_active if hil_fw.first_active is not None else 0
    period_us = 1e6 / rate_hz
    hil_fig = _compute_figures(hil_fw, period_us)
    counters = result.firmware_counters
    replay_section = None
    if use_replay:
        runs = [replay(recording) for _ in range(replay_runs)]
        figs = [_compute_figures(r["timed"], period_us) for r in runs]
        best = min(range(len(runs)), key=lambda i: (figs[i]["cycle_cpu"]["p99_us"] or 0.0))
        fig, fw = figs[best], runs[best]["timed"]
        fw_counters = fw._fw.counters
        bad = [i for i, r in enumerate(runs) if r["setpoint_mismatches"]
               or r["frames_sent"] != recording.frames_sent]
        if bad:
            r = runs[bad[0]]
            raise RuntimeError(
                f"aac timing: the replay diverged from the HIL run (run {bad[0] + 1}: "
                f"{r['setpoint_mismatches']} of {r['cycles_compared']} setpoints differ, first at "
                f"cycle {r['first_mismatch_cycle']}; frames sent {r['frames_sent']} vs "
                f"{recording.frames_sent}): its figures would not be the HIL run's computation")
        replay_section = {
            "rule": f"best of {replay_runs} full replays by cycle CPU-time p99, every figure from that "
                    "one run",
            "runs_count": replay_runs, "best_run": best + 1,
            "verified": True,
            "cycles_compared": runs[best]["cycles_compared"],
            "setpoint_mismatches": 0,
            "frames_received": recording.frames_received,
            "frames_sent": recording.frames_sent,
            "runs": [{"run": i + 1, "cycle": {k: f["cycle"][k] for k in ("p50_us", "p99_us", "p999_us", "max_us")},
                      "cycle_cpu_p99_us": f["cycle_cpu"]["p99_us"],
                      "deadline_misses": f["misses_cpu"], **r["cpu"]}
                     for i, (f, r) in enumerate(zip(figs, runs))],
        }
    else:
        fig, fw, fw_counters = hil_fig, hil_fw, counters
    n, total, times = fig["n"], fig["total"], fig["times"]
    samples = getattr(result, "step_samples", {}) or {}
    lateness = np.asarray(samples.get("lateness_s", []), dtype=float)[i0:][-n:] * 1e6
    detail: dict[str, Any] = {"cycles": n}
    if realtime and lateness.size == n and n:
        missed = lateness + total > period_us
        misses = int(np.count_nonzero(missed))
        jitter = {k: v for k, v in stats_us(lateness).items() if k in ("n", "p50_us", "p99_us", "max_us")}
        detail.update({"rule": "start lateness + cycle compute > period",
                       "harness_overruns": result.timing.get("overruns"),
                       "firmware_overrun_counter": counters.get("overruns")})
    else:
        misses = fig["misses_cpu"]
        jitter = None
        where = "replay, compute alone" if use_replay else "simulated clock, in the HIL"
        detail.update({"rule": f"cycle thread CPU time > period ({where})",
                       "wall_compute_over_period": fig["wall_over_period"],
                       "firmware_overrun_counter": fw_counters.get("overruns")})
    detail["fraction"] = misses / n if n else 0.0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    fw_wall_s = float(np.sum(result.step_samples.get("cycle_s", []))) if samples else float("nan")
    cpu = {"process_cpu_s": cpu_s, "wall_s": wall_s, "load": cpu_s / wall_s if wall_s > 0 else None,
           "cores": cores, "per_core_share": cpu_s / wall_s / cores if wall_s > 0 else None,
           "firmware_share": fw_wall_s / wall_s if wall_s > 0 else None,
           "voluntary_context_switches": usage1.ru_nvcsw - usage0.ru_nvcsw,
           "involuntary_context_switches": usage1.ru_nivcsw - usage0.ru_nivcsw}
    out = {"mode": "realtime" if realtime else "simulated", "rate_hz": float(rate_hz),
           "period_us": period_us, "duration_s": float(duration_s), "cycles": n,
           "first_active_cycle": fw.first_active,
           "cycle": fig["cycle"], "cycle_cpu": fig["cycle_cpu"], "stages": fig["stages"],
           "jitter": jitter, "deadline_misses": misses, "deadline_detail": detail, "cpu": cpu,
           "firmware_state_final": result.diagnostics.get("firmware_state_final"),
           "speed_x_realtime": result.timing.get("speed_x_realtime"),
           "_samples": {"stages": {k: np.asarray(v) for k, v in times.items()}}}
    if not realtime:
        out["simulated_clock_mode"] = "replay" if use_replay else "in_hil"
    if use_replay:
        out["replay"] = replay_section
        out["in_hil"] = {"note": "the recording HIL run (its firmware bus wrapped by the "
                                 "recording proxy): the emulated world and python-can's virtual "
                                 "bus run in the firmware's thread between its cycles",
                         "cycles": hil_fig["n"], "cycle": hil_fig["cycle"],
                         "cycle_cpu": hil_fig["cycle_cpu"], "stages": hil_fig["stages"],
                         "deadline_misses": hil_fig["misses_cpu"]}
    return out


# ---------------------------------------------------------------------------------------------
# Budget check, max rate
# ---------------------------------------------------------------------------------------------

def _line(line: str, value, limit, unit: str, what: str) -> dict:
    ok = value is not None and value <= limit
    return {"line": line, "what": what, "value": value, "limit": limit, "unit": unit, "ok": ok}


def check_budget(m: dict, budget: TimingBudget, *, compute_only: bool = False) -> list[dict]:
    """Budget lines of one measurement (``compute_only``: the lines a rate trial is judged on
    without the absolute p99 and the latency)."""
    lines = []
    # Simulated clock (compute alone) and rate trials gate on the cycle's thread CPU time: a
    # neighbour's preemption inflates the wall-clock figures (both are reported). Real time
    # gates on the wall clock, since that is what the deadline sees.
    cpu_gate = compute_only or m["mode"] != "realtime"
    cyc, kind = (m["cycle_cpu"], "cycle CPU time") if cpu_gate else (m["cycle"], "cycle compute")
    if not compute_only:
        lines.append(_line("cycle.p99_us", cyc["p99_us"], budget.cycle_p99_us, "us", f"{kind} p99"))
    lines.append(_line("cycle.p99_period_fraction",
                       None if cyc["p99_us"] is None else cyc["p99_us"] / m["period_us"],
                       budget.cycle_p99_period_fraction, "of the period", f"{kind} p99 / period"))
    if budget.cycle_max_us is not None and not compute_only:
        lines.append(_line("cycle.max_us", cyc["max_us"], budget.cycle_max_us, "us",
                           f"{kind} max"))
    if not compute_only:
        for name, limit in budget.stage_p99_us.items():
            lines.append(_line(f"stages.{name}", m["stages"][name]["p99_us"], limit, "us",
                               f"{name} p99"))
    if m["mode"] == "realtime":
        lines.append(_line("deadlines.max_miss_fraction_realtime",
                           m["deadline_detail"]["fraction"], budget.max_miss_fraction_realtime,
                           "of the cycles", "deadline misses (real time)"))
    else:
        lines.append(_line("deadlines.max_misses", m["deadline_misses"], budget.max_misses,
                           "cycles", "deadline misses (simulated clock)"))
    if "bus" in m:
        lines.append(_line("bus.max_load", m["bus"]["load"], budget.max_bus_load, "", "bus load"))
    if "latency" in m and not compute_only:
        if budget.max_latency_worst_ms is not None:
            lines.append(_line("latency.max_worst_ms", m["latency"]["total_worst_ms"],
                               budget.max_latency_worst_ms, "ms", "end-to-end latency, worst"))
        if budget.max_latency_typical_ms is not None:
            lines.append(_line("latency.max_typical_ms", m["latency"]["total_typical_ms"],
                               budget.max_latency_typical_ms, "ms", "end-to-end latency, typical"))
    return lines


class _Context:
    """What the bus and latency figures need from the configuration."""

    def __init__(self, config: Config, bitrate: int | None) -> None:
        if bitrate is not None:
            self.bitrate, self.bitrate_source = int(bitrate), "--bitrate"
        elif config.bus.bitrate is not None:
            self.bitrate, self.bitrate_source = int(config.bus.bitrate), "[bus] bitrate"
        else:
            self.bitrate, self.bitrate_source = DEFAULT_BITRATE, "default (1 Mbit/s)"
        self.table = build_table(drive_nodes=config.firmware.node_ids)
        self.imu_rate_hz = config.hil.imu.rate_hz
        self.imu_latency_s = config.hil.imu.latency_s
        self.transport_delay_s = config.hil.drive.transport_delay_s
        self.heartbeat_period_s = config.hil.drives.heartbeat_period_s
        self.status_period_s = config.firmware.status_period_s

    def rates(self, rate_hz: float) -> dict:
        return cyclic_frame_rates(rate_hz, self.imu_rate_hz, self.heartbeat_period_s,
                                  self.status_period_s)

    def complete(self, m: dict) -> dict:
        """Adds ``bus``, ``bus_load`` and ``latency`` to a measurement."""
        m["bus"] = bus_load_report(self.rates(m["rate_hz"]), self.bitrate, self.table)
        m["bus"]["bitrate_source"] = self.bitrate_source
        m["bus_load"] = m["bus"]["load"]
        jitter = m.get("jitter") or {}
        # the cycle's share of the latency: the figure the mode gates on (check_budget)
        cyc = m["cycle"] if m["mode"] == "realtime" else m["cycle_cpu"]
        m["latency"] = latency_budget(
            rate_hz=m["rate_hz"], bitrate=self.bitrate, table=self.table,
            imu_latency_s=self.imu_latency_s, transport_delay_s=self.transport_delay_s,
            cycle_p50_us=cyc["p50_us"] or 0.0, cycle_p99_us=cyc["p99_us"] or 0.0,
            jitter_p50_us=max(0.0, jitter.get("p50_us") or 0.0),
            jitter_p99_us=max(0.0, jitter.get("p99_us") or 0.0))
        return m


def _rate_label(rate_hz: float) -> str:
    return f"{rate_hz:.0f}" if abs(rate_hz - round(rate_hz)) < 0.01 else f"{math.floor(rate_hz)}"


def find_max_rate(scenario, planner: str, config: Config, ctx: _Context, budget: TimingBudget,
                  trial_duration_s: float, realtime_trials: bool, seed, quiet: bool,
                  in_hil: bool = False, replay_runs: int = DEFAULT_REPLAY_RUNS) -> dict:
    """Runs the candidate rates (see the module docstring for the rule)."""
    trials = []
    for rate in CANDIDATE_RATES_HZ:
        row: dict[str, Any] = {"rate_hz": rate}
        sim = ctx.complete(measure(scenario, planner, config, rate, trial_duration_s,
                                   realtime=False, seed=seed, in_hil=in_hil,
                                   replay_runs=replay_runs))
        sim_lines = check_budget(sim, budget, compute_only=True)
        row["simulated"] = {"cycle_p99_us": sim["cycle"]["p99_us"],
                            "cycle_cpu_p99_us": sim["cycle_cpu"]["p99_us"],
                            "deadline_misses": sim["deadline_misses"],
                            "over": [x["line"] for x in sim_lines if not x["ok"]]}
        if "in_hil" in sim:
            row["simulated"]["in_hil_cycle_p99_us"] = sim["in_hil"]["cycle"]["p99_us"]
            row["simulated"]["in_hil_cycle_cpu_p99_us"] = sim["in_hil"]["cycle_cpu"]["p99_us"]
        row["bus_load"] = sim["bus_load"]
        row["fits"] = all(x["ok"] for x in sim_lines)
        if realtime_trials:
            rt = ctx.complete(measure(scenario, planner, config, rate, trial_duration_s,
                                      realtime=True, seed=seed))
            rt_lines = check_budget(rt, budget, compute_only=True)
            rt_lines += [x for x in check_budget(rt, budget) if x["line"].startswith("latency.")]
            row["realtime"] = {"cycle_p99_us": rt["cycle"]["p99_us"],
                               "jitter_p99_us": (rt["jitter"] or {}).get("p99_us"),
                               "deadline_misses": rt["deadline_misses"],
                               "miss_fraction": rt["deadline_detail"]["fraction"],
                               "over": [x["line"] for x in rt_lines if not x["ok"]]}
            row["fits_realtime"] = all(x["ok"] for x in rt_lines)
        if not quiet:
            verdict = "fits" if row["fits"] else "over: " + ", ".join(row["simulated"]["over"])
            rt_txt = ""
            if realtime_trials:
                rt_txt = "; real time " + ("fits" if row["fits_realtime"] else
                                           "over: " + ", ".join(row["realtime"]["over"]))
            print(f"aac timing: {_rate_label(rate)} Hz: {verdict}{rt_txt}", file=sys.stderr)
        trials.append(row)
    fitting = [r["rate_hz"] for r in trials if r["fits"]]
    fitting_rt = [r["rate_hz"] for r in trials if r.get("fits_realtime")]
    return {"trials": trials, "max_rate_hz": max(fitting) if fitting else None,
            "max_rate_realtime_hz": (max(fitting_rt) if fitting_rt else None) if realtime_trials else None,
            "trial_duration_s": trial_duration_s}


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------

def _f(value, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f}"


def render_markdown(r: dict) -> str:
    out = []
    if r["mode"] == "realtime":
        mode = "real time (monotonic clock, absolute deadlines)"
    elif r.get("simulated_clock_mode") == "replay":
        mode = ("simulated clock, compute alone: the firmware replayed on the bus input recorded "
                "from one HIL run, no emulated world and no virtual bus between its cycles "
                f"({r['replay']['rule']}; run {r['replay']['best_run']} shown)")
    else:
        mode = ("simulated clock inside the HIL run (no sleeping; the emulated world and "
                "python-can's virtual bus run in the firmware's thread between its cycles)")
    out.append(f"# Timing budget: {r['planner']} on {r['scenario']} at {_rate_label(r['rate_hz'])} Hz\n")
    out.append(f"Mode: {mode}; {r['duration_s']:g} s of scenario, {r['cycles']} cycles measured "
               f"from the firmware's first ACTIVE cycle; period {r['period_us']:.0f} us. "
               f"Budget: `{r['budget']['source']}`.\n")
    out.append("## Compute time per stage [us]\n")
    out.append("| stage | p50 | p99 | p99.9 | max |\n|---|---|---|---|---|")
    rows = [(name, r["stages"][name]) for name in STAGES] + [("**cycle**", r["cycle"]),
                                                             ("cycle (thread CPU time)", r["cycle_cpu"])]
    for name, s in rows:
        out.append(f"| {name} | {_f(s['p50_us'])} | {_f(s['p99_us'])} | {_f(s['p999_us'])} | "
                   f"{_f(s['max_us'])} |")
    out.append("")
    if r.get("replay") and r.get("in_hil"):
        rp, ih = r["replay"], r["in_hil"]
        out.append("### Compute alone (replay) vs inside the HIL run [us]\n")
        out.append(f"The replay re-executed the HIL run's computation: {rp['cycles_compared']} "
                   f"cycles (bring-up included), every commanded setpoint bit-identical to the HIL run's "
                   f"({rp['setpoint_mismatches']} mismatches), {rp['frames_sent']} frames sent as "
                   f"in the HIL run, {rp['frames_received']} frames received.\n")
        out.append("| stage | replay p50 | replay p99 | in HIL p50 | in HIL p99 |\n|---|---|---|---|---|")
        rows = [(name, r["stages"][name], ih["stages"][name]) for name in STAGES]
        rows += [("**cycle**", r["cycle"], ih["cycle"]),
                 ("cycle (thread CPU time)", r["cycle_cpu"], ih["cycle_cpu"])]
        for name, a, b in rows:
            out.append(f"| {name} | {_f(a['p50_us'])} | {_f(a['p99_us'])} | {_f(b['p50_us'])} | "
                       f"{_f(b['p99_us'])} |")
        out.append("")
        out.append("| replay run | cycle p50 | p99 | p99.9 | max | CPU-time p99 | misses | "
                   "involuntary ctx switches |\n|---|---|---|---|---|---|---|---|")
        for run in rp["runs"]:
            c = run["cycle"]
            mark = " (shown)" if run["run"] == rp["best_run"] else ""
            out.append(f"| {run['run']}{mark} | {_f(c['p50_us'])} | {_f(c['p99_us'])} | "
                       f"{_f(c['p999_us'])} | {_f(c['max_us'])} | {_f(run['cycle_cpu_p99_us'])} | "
                       f"{run['deadline_misses']} | {run['involuntary_context_switches']} |")
        out.append("")
        out.append("Rule: `--simulated-clock` measures compute alone (the replay) and its budget "
                   "lines use the replay's figures; the in-HIL figures (also with "
                   "`--simulated-clock --in-hil`) include what the emulated world and the virtual "
                   "bus cost the firmware (evicted caches, per-frame deep copies) and are reported, "
                   "not gating.\n")
    j = r.get("jitter")
    if j:
        out.append(f"Period jitter (wake-up minus deadline): p50 {_f(j['p50_us'])} us, p99 "
                   f"{_f(j['p99_us'])} us, max {_f(j['max_us'])} us.\n")
    else:
        out.append("Period jitter: not applicable on the simulated clock.\n")
    d = r["deadline_detail"]
    extra = ", ".join(f"{k} {v}" for k, v in d.items() if k not in ("rule", "fraction", "cycles"))
    out.append(f"Deadline misses: {r['deadline_misses']} of {r['cycles']} cycles "
               f"({100 * d['fraction']:.2f} %; {d['rule']}; {extra}).\n")
    c = r["cpu"]
    out.append(("CPU (the recording HIL run): " if r.get("replay") else "CPU: ") +
               f"process {_f(c['process_cpu_s'], 2)} s CPU in {_f(c['wall_s'], 2)} s wall = "
               f"load {_f(c['load'], 2)} ({_f(100 * c['per_core_share'] if c['per_core_share'] is not None else None)} % "
               f"of {c['cores']} cores); the firmware's cycles {_f(100 * c['firmware_share'] if c['firmware_share'] is not None else None)} % "
               f"of one core (the rest is the emulated world and the bus); context switches "
               f"{c['voluntary_context_switches']} voluntary, {c['involuntary_context_switches']} involuntary.\n")
    b = r["bus"]
    out.append(f"## CAN bus load: {100 * b['load']:.1f} % at {b['bitrate'] / 1000:.0f} kbit/s "
               f"({b['bitrate_source']}), worst-case bit stuffing\n")
    out.append("| message | frames | bits each (worst) | frames/s | bit/s | load |\n|---|---|---|---|---|---|")
    for row in b["frames"]:
        out.append(f"| {row['message']} | {row['count']} x {row['dlc']} B{' ext' if row['extended'] else ''} "
                   f"| {row['bits_worst']} | {row['frames_per_s']:.0f} | {row['bits_per_s']:.0f} | "
                   f"{100 * row['load']:.2f} % |")
    out.append(f"| **total** | | | | {b['bits_per_s']:.0f} | {100 * b['load']:.2f} % |\n")
    lat = r["latency"]
    out.append("## End-to-end latency, IMU sample -> setpoint applied [ms]\n")
    out.append("| term | worst | typical | note |\n|---|---|---|---|")
    for t in lat["terms"]:
        out.append(f"| {t['term']} | {t['worst_ms']:.3f} | {t['typical_ms']:.3f} | {t['note']} |")
    out.append(f"| **total** | **{lat['total_worst_ms']:.3f}** | **{lat['total_typical_ms']:.3f}** | |\n")
    mr = r["max_rate"]
    out.append("## Highest rate that fits\n")
    out.append(f"`max_rate_hz` = {_f(r['max_rate_hz'], 0)} Hz. Rule: {mr['rule']}\n")
    out.append(f"Compute bound (cycle wall-clock p99 = {budget_fraction(r)} of the period): "
               f"{_f(mr['compute_bound_hz'], 0)} Hz; by thread CPU time p99: "
               f"{_f(mr['compute_bound_cpu_hz'], 0)} Hz; bus bound ({b['bitrate'] / 1000:.0f} kbit/s, "
               f"load {r['budget']['max_bus_load']}): {_f(mr['bus_bound_hz'], 0)} Hz.\n")
    if mr.get("trials"):
        rt = any("realtime" in t for t in mr["trials"])
        ih = any("in_hil_cycle_p99_us" in t["simulated"] for t in mr["trials"])
        head = "| rate [Hz] | sim. cycle p99 (wall) [us] | sim. CPU p99 [us] | sim. misses | bus load | fits |"
        sep = "|---|---|---|---|---|---|"
        if ih:
            head += " in-HIL cycle p99 [us] | in-HIL CPU p99 [us] |"
            sep += "---|---|"
        if rt:
            head += " real-time p99 [us] | jitter p99 [us] | RT miss % | fits in real time |"
            sep += "---|---|---|---|"
        out.append(head)
        out.append(sep)
        for t in mr["trials"]:
            s = t["simulated"]
            line = (f"| {_rate_label(t['rate_hz'])} | {_f(s['cycle_p99_us'])} | {_f(s['cycle_cpu_p99_us'])} | "
                    f"{s['deadline_misses']} | {100 * t['bus_load']:.1f} % | "
                    f"{'yes' if t['fits'] else 'no: ' + ', '.join(s['over'])} |")
            if ih:
                line += f" {_f(s.get('in_hil_cycle_p99_us'))} | {_f(s.get('in_hil_cycle_cpu_p99_us'))} |"
            if rt:
                q = t["realtime"]
                line += (f" {_f(q['cycle_p99_us'])} | {_f(q['jitter_p99_us'])} | "
                         f"{100 * q['miss_fraction']:.1f} | "
                         f"{'yes' if t['fits_realtime'] else 'no: ' + ', '.join(q['over'])} |")
            out.append(line)
        out.append(f"\n(trials of {mr['trial_duration_s']:g} s each; highest rate fitting in real "
                   f"time: {_f(mr.get('max_rate_realtime_hz'), 0)} Hz)\n")
    out.append("## Budget\n")
    out.append("| line | what | value | limit | |\n|---|---|---|---|---|")
    for x in r["budget"]["lines"]:
        v = x["value"]
        vs = "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        out.append(f"| `{x['line']}` | {x['what']} | {vs} | {x['limit']:g} {x['unit']} | "
                   f"{'ok' if x['ok'] else '**OVER**'} |")
    out.append("")
    out.append("Within budget." if r["budget"]["ok"] else
               "Over budget: " + ", ".join(f"`{x['line']}`" for x in r["budget"]["lines"] if not x["ok"]) + ".")
    return "\n".join(out) + "\n"


def budget_fraction(r: dict) -> str:
    return f"{r['budget']['cycle_p99_period_fraction']:g}"


def plot_histograms(path: Path, r: dict, samples: dict, budget: TimingBudget) -> None:
    """Per-stage and whole-cycle compute-time histograms, log x axis, budget lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(STAGES) + ["total"]
    fig, axes = plt.subplots(4, 2, figsize=(10, 11), constrained_layout=True)
    axes = axes.ravel()
    positive = np.concatenate([np.asarray(samples[n], float) for n in names])
    positive = positive[positive > 0]
    lo = max(0.5, float(positive.min())) if positive.size else 1.0
    hi = max(lo * 10, float(positive.max()) * 1.1) if positive.size else 1e4
    hi = max(hi, budget.cycle_p99_us * 1.5, r["period_us"] * 1.2)
    bins = np.geomspace(lo, hi, 80)
    for ax, name in zip(axes, names):
        a = np.asarray(samples[name], float)
        a = a[a > 0]
        ax.hist(a, bins=bins, color="C0" if name != "total" else "C3", alpha=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        label = "whole cycle" if name == "total" else name
        st = r["cycle"] if name == "total" else r["stages"][name]
        ax.set_title(f"{label}: p50 {_f(st['p50_us'])}, p99 {_f(st['p99_us'])}, max {_f(st['max_us'])} us",
                     fontsize=9)
        if st["p99_us"]:
            ax.axvline(st["p99_us"], color="k", ls=":", lw=1, label="p99")
        if name == "total":
            ax.axvline(budget.cycle_p99_us, color="r", ls="--", lw=1.2,
                       label=f"budget p99 {budget.cycle_p99_us:g} us")
            ax.axvline(budget.cycle_p99_period_fraction * r["period_us"], color="orange", ls="--",
                       lw=1.2, label=f"{budget.cycle_p99_period_fraction:g} x period")
            ax.axvline(r["period_us"], color="m", ls="-", lw=1, label="period")
        elif name in budget.stage_p99_us:
            ax.axvline(budget.stage_p99_us[name], color="r", ls="--", lw=1.2, label="budget p99")
        ax.legend(fontsize=7, loc="upper right")
        ax.set_xlabel("compute time [us]")
        ax.set_ylabel("cycles")
    axes[-1].set_visible(False)
    mode = "real time" if r["mode"] == "realtime" else "simulated clock"
    fig.suptitle(f"aac timing: {r['planner']} on {r['scenario']}, {_rate_label(r['rate_hz'])} Hz, {mode}")
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------

def add_timing_arguments(p) -> None:
    from firmware_py.planners import PLANNER_NAMES

    p.add_argument("--rate", type=float, default=200.0, metavar="HZ",
                   help="control loop rate (default 200 Hz)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S",
                   help="scenario time to run [s] (default 10; plus 1 s bring-up)")
    p.add_argument("--budget", type=Path, metavar="F.toml",
                   help="timing budget (default: deploy/timing_budget.toml)")
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="write DIR/timing.md, DIR/timing.json, DIR/timing.png")
    p.add_argument("--simulated-clock", action="store_true",
                   help="compute alone: record one HIL run on the simulated clock, then replay "
                        "the firmware on its recorded bus input (no emulated world, no virtual "
                        "bus) and measure that")
    p.add_argument("--in-hil", action="store_true",
                   help="with --simulated-clock: measure inside the HIL run instead (the emulated "
                        "world and the virtual bus run between the cycles; the old figures)")
    p.add_argument("--replay-runs", type=int, default=DEFAULT_REPLAY_RUNS, metavar="N",
                   help=f"replays per simulated-clock measurement, the best by cycle p99 is "
                        f"reported (default {DEFAULT_REPLAY_RUNS})")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="configuration file")
    p.add_argument("--scenario", default="horizontal", metavar="S",
                   help="horizontal (default), wave, or a trajectory CSV file")
    p.add_argument("--planner", default="fmpa3", choices=PLANNER_NAMES,
                   help="motion planner (default: fmpa3)")
    p.add_argument("--bitrate", type=int, default=None, metavar="BIT/S",
                   help="CAN bitrate for the bus load (default: [bus] bitrate, else 1000000)")
    p.add_argument("--find-max-rate", action="store_true",
                   help="also try 200, 250, 333, 500, 1000 Hz and state the highest that fits")
    p.add_argument("--trial-duration", type=float, default=2.0, metavar="S",
                   help="scenario time per --find-max-rate trial [s] (default 2)")
    from .cli import nonnegative_int

    p.add_argument("--seed", type=nonnegative_int, default=None, metavar="N", help="HIL noise seed")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _firmware_planner(scenario, planner: str, config: Config) -> tuple[str, str]:
    """(the planner the firmware runs, "3d" or "planar") for ``planner`` on ``scenario``; a
    planner with no 3-D twin on a 3-D scenario is a ConfigError naming the 3-D planners."""
    from hil.harness import firmware_config3d
    from hil.scenarios3d import VehicleTrajectory3D

    if not isinstance(scenario, VehicleTrajectory3D):
        return planner, "planar"
    try:
        name3d, _ = firmware_config3d(planner, config)
    except ValueError as exc:
        raise ConfigError(f"--planner {planner!r} on the 3-D scenario {scenario.name!r}: {exc}") from exc
    return name3d, "3d"


def run_timing(*, rate_hz: float, duration_s: float, config: Config, budget: TimingBudget,
               scenario_spec: str = "horizontal", planner: str = "fmpa3", realtime: bool = True,
               bitrate: int | None = None, find_rate: bool = False, trial_duration_s: float = 2.0,
               seed: int | None = None, quiet: bool = True, in_hil: bool = False,
               replay_runs: int = DEFAULT_REPLAY_RUNS) -> tuple[dict, dict]:
    """The whole check; returns (report dict for timing.json, stage samples for the plot). A 3-D
    scenario (``hil.scenarios3d.is_scenario3d``: ``turn``, ``turn:SEED``, ...) times the 6-DOF
    firmware as ``aac hil`` runs it (``planner`` mapped to its 3-D twin, fmpa3 -> fmpa3d); the
    report's ``planner`` is the one that ran, ``planner_requested`` the one asked for."""
    from .hil import load_hil_scenario
    from .progress import Progress

    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ConfigError(f"--rate must be > 0 Hz, got {rate_hz!r}")
    if bitrate is not None and bitrate <= 0:
        raise ConfigError(f"--bitrate must be > 0 bit/s, got {bitrate!r}")
    if in_hil and realtime:
        raise ConfigError("--in-hil goes with --simulated-clock (real time is always in the HIL)")
    scenario = load_hil_scenario(scenario_spec, config, planner)
    planner_run, motion = _firmware_planner(scenario, planner, config)
    ctx = _Context(config, bitrate)
    m = measure(scenario, planner, config, rate_hz, duration_s, realtime=realtime, seed=seed,
                progress=Progress("timing", enabled=not quiet), in_hil=in_hil,
                replay_runs=replay_runs)
    samples = m.pop("_samples")["stages"]
    ctx.complete(m)
    frac = budget.cycle_p99_period_fraction
    p99, cpu99 = m["cycle"]["p99_us"], m["cycle_cpu"]["p99_us"]
    compute_bound = frac * 1e6 / p99 if p99 else None
    bus_bound = bus_bound_hz(ctx.rates(rate_hz), ctx.bitrate, ctx.table, budget.max_bus_load)
    max_rate: dict[str, Any] = {
        "compute_bound_hz": compute_bound,
        "compute_bound_cpu_hz": frac * 1e6 / cpu99 if cpu99 else None,
        "bus_bound_hz": bus_bound,
    }
    if find_rate:
        if not (math.isfinite(trial_duration_s) and trial_duration_s > 0):
            raise ConfigError(f"--trial-duration must be > 0 s, got {trial_duration_s!r}")
        found = find_max_rate(scenario, planner, config, ctx, budget, trial_duration_s,
                              realtime_trials=realtime, seed=seed, quiet=quiet, in_hil=in_hil,
                              replay_runs=replay_runs)
        max_rate.update(found)
        trial_kind = ("inside the HIL run (--in-hil)" if in_hil else
                      f"compute alone: the best of {replay_runs} replays of the trial's HIL run")
        max_rate["rule"] = ("the highest of 200, 250, 333, 500, 1000 Hz whose simulated-clock trial "
                            f"({trial_kind}) "
                            f"has cycle thread-CPU-time p99 <= {frac:g} x period and at most "
                            f"{budget.max_misses} cycles with CPU time > period, and whose bus "
                            f"load is <= {budget.max_bus_load:g}; real-time trials are reported, "
                            "not gating (the emulated world shares the firmware's thread, and "
                            "the shared machine's preemption dominates them).")
        m["max_rate_hz"] = found["max_rate_hz"]
    else:
        cpu_bound = max_rate["compute_bound_cpu_hz"]
        bound = min(cpu_bound, bus_bound) if cpu_bound is not None else bus_bound
        max_rate["rule"] = (f"min(compute bound: this run's cycle thread-CPU-time p99 = {frac:g} x period; bus "
                            f"bound: load = {budget.max_bus_load:g}), rounded down to 1 Hz "
                            "(--find-max-rate tries the candidate rates instead).")
        m["max_rate_hz"] = float(math.floor(bound))
    m["max_rate"] = max_rate
    m.update({"scenario": scenario.name, "planner": planner_run, "planner_requested": planner,
              "motion": motion})
    lines = check_budget(m, budget)
    m["budget"] = {"source": budget.source, "ok": all(x["ok"] for x in lines), "lines": lines,
                   **{k: v for k, v in dataclasses.asdict(budget).items() if k != "source"}}
    order = ["mode", "scenario", "planner", "rate_hz", "period_us", "duration_s", "cycles",
             "cycle", "cycle_cpu", "stages", "jitter", "deadline_misses", "deadline_detail",
             "cpu", "bus_load", "bus", "latency", "max_rate_hz", "max_rate", "budget"]
    report = {k: m[k] for k in order}
    report.update({k: v for k, v in m.items() if k not in report})
    return report, samples


def timing_command(args) -> int:
    from .config import load_config
    from .report import staged_output, write_json

    config = load_config(args.config)
    budget = load_budget(args.budget)
    report, samples = run_timing(
        rate_hz=args.rate, duration_s=args.duration, config=config, budget=budget,
        scenario_spec=args.scenario, planner=args.planner, realtime=not args.simulated_clock,
        bitrate=args.bitrate, find_rate=args.find_max_rate,
        trial_duration_s=args.trial_duration, seed=args.seed, quiet=args.quiet,
        in_hil=args.in_hil, replay_runs=args.replay_runs)
    md = render_markdown(report)
    if args.report is not None:
        with staged_output(args.report) as staging:
            (staging / "timing.md").write_text(md, encoding="utf-8")
            write_json(staging / "timing.json", report)
            plot_histograms(staging / "timing.png", report, samples, budget)
    if not args.quiet:
        print(md)
        if args.report is not None:
            print(f"aac timing: wrote {args.report}/timing.md, timing.json, timing.png",
                  file=sys.stderr)
    over = [x for x in report["budget"]["lines"] if not x["ok"]]
    for x in over:
        v = x["value"]
        vs = "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        print(f"aac timing: over budget: {x['line']} ({x['what']}): {vs} > {x['limit']:g} "
              f"{x['unit']}", file=sys.stderr)
    return 1 if over else 0
