"""``aac emulate``: the HIL world alone (IMU node, six drive nodes, plant, vehicle scenario) in
real time on a CAN bus, so that the firmware (``aac firmware``) runs as a separate process.

The world is :class:`hil.harness.HilWorld`, the same one ``aac hil`` steps in one process; here
it runs on :class:`hal.clock.MonotonicClock` (HIL time 0 = start of the command), event-driven:

- every control period (absolute deadlines t_k = k / ``hil.control_rate_hz``) the world advances
  with the plant (drive mechanics, forward kinematics, contact forces; a recorded row while the
  scenario runs), at the time it actually wakes (rows carry that time, so jitter shows in ``t``
  instead of being hidden);
- in between it sleeps in ``bus.recv`` until the next frame it has to send (IMU ACC/ARI at their
  publish times, TPDO1s just after each SYNC, heartbeats) and handles the firmware's frames as they
  arrive (NMT, RPDO1, SYNC: the drives latch their targets at the SYNC's arrival).

Motion: the vehicle holds its initial state until all six drives have been enabled by the firmware
("operation enabled"), then the scenario starts ``hil.bringup_s`` later (time for the firmware's
estimator to settle). If the drives are not enabled within ``--wait-enable`` seconds the scenario
starts anyway (logged as a warning; summary.json has ``bringup_complete: false``, exit status 4).
``--duration`` is the scenario time recorded (default: the scenario's own duration). After the
scenario the world keeps running (vehicle at its final state, not recorded) until the firmware has
disabled the drives (its safe stop), at most ``--tail`` seconds, so the firmware's ramp to neutral
happens against live drives; the whole-run leg range and tilt, stop included, are in
``diagnostics``.

``--out DIR`` writes what ``aac hil`` writes (all or nothing): trajectory.csv (the actual pose),
summary.json (metrics; ``hil.firmware_counters`` from the FW_STATUS frames seen), plot.png
(against the ideal simulation of ``firmware.planner``), legs.png and bus.log: every frame the
emulator sent or received, candump format, stamped with HIL time at send / arrival.

A 3-D scenario (``turn``, ``turn:SEED``, ``sill-left:SEED``, ..., a 6-DOF file), or any scenario
when this configuration's firmware is the 6-DOF one (``firmware.motion = "3d"``, or ``fmpa3d``),
makes the 3-D world (docs/HIL3D.md): the firmware process needs ``[firmware] motion = "3d"`` (a
warning says so when this configuration's firmware is planar); the outputs are ``aac hil``'s 3-D
ones. Its IMU readings are computed a chunk ahead of real time (:meth:`Emulator._imu_ahead`).

Drives: node ids ``firmware.node_ids`` (the firmware's configuration), CANopen slaves with the
shipped EDS's dictionary (``hil.drive_node``); what they hold at power-on is ``hil.drives.profile``
(``configured``, ``factory``, ``refuses_csp``, ``tpdo_swapped``, ``wrong_units``; or
``node_profiles`` per node), with ``position_offset_m`` (unhomed), ``boot_delay_s`` and
``absent_nodes``. Their SDO servers answer the firmware's bring-up over the bus.

Exit status: 0 scenario complete; 1 stopped by SIGINT / SIGTERM before the scenario completed
(the rows recorded so far are written); 2 bad configuration or scenario; 3 the bus could not be
opened; 4 the drives were never enabled (outputs are still written).
"""
from __future__ import annotations

import argparse
import logging
import math
import signal
import time
from collections import Counter
from pathlib import Path

import can
import numpy as np

__all__ = ["add_emulate_arguments", "emulate_command", "Emulator"]

log = logging.getLogger("aac.emulate")

from .exit_codes import EXIT_OK as EXIT_DONE, EXIT_CHECK_FAILED as EXIT_INTERRUPTED, EXIT_BAD_INPUT as EXIT_BAD_CONFIG, EXIT_RUNTIME as EXIT_BUS, EXIT_DRIVES_DOWN as EXIT_NOT_ENABLED  # noqa: E501


def add_emulate_arguments(p: argparse.ArgumentParser) -> None:
    from hal.canbus import add_bus_arguments

    p.add_argument("--scenario", required=True, metavar="S",
                   help="horizontal, wave, a family FAMILY:SEED, a 3-D scenario (turn, turn:SEED, "
                        "sill-left:SEED, ...: the 3-D world, docs/HIL3D.md) or a trajectory CSV file")
    p.add_argument("--duration", type=float, default=None, metavar="SEC",
                   help="scenario time to run and record (default: the scenario's duration)")
    add_bus_arguments(p)
    p.add_argument("--config", type=Path, metavar="F.toml", help="configuration file")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed of the emulated sensor noise (default: hil.seed)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write trajectory.csv, summary.json, plot.png, legs.png, bus.log there")
    p.add_argument("--wait-enable", type=float, default=30.0, metavar="S",
                   help="start the scenario after S seconds even if the drives were never "
                        "enabled (default 30)")
    p.add_argument("--tail", type=float, default=20.0, metavar="S",
                   help="after the scenario, wait at most S seconds for the firmware to disable "
                        "the drives (default 20)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


class Emulator:
    """The real-time loop around a :class:`hil.harness.HilWorld` (see the module docstring)."""

    def __init__(self, world, bus: can.BusABC, clock, duration_s: float, wait_enable_s: float,
                 tail_s: float, log_writer=None) -> None:
        self.world = world
        self.bus = bus
        self.clock = clock
        self.period = world.period_s
        self.duration_s = float(duration_s)
        self.scenario_done = False
        self.wait_enable_s = wait_enable_s
        self.tail_s = tail_s
        self.writer = log_writer
        self.settle_s = world.n_bringup * world.period_s
        self.stop_signal: int | None = None
        self.t_enabled: float | None = None
        self.t_motion: float | None = None
        self.t_scenario_done: float | None = None
        self.t_disabled: float | None = None
        self.rows = 0
        self.cmd: list[np.ndarray] = []
        self.lateness: list[float] = []
        self.overruns = 0
        self.frames_in: Counter = Counter()
        self.frames_out = 0
        self.first_seen: dict[str, float] = {}
        self.leg_min = math.inf
        self.leg_max = -math.inf
        self.theta2_peak_whole = 0.0
        self.fw_states: Counter = Counter()
        self.fw_faults: Counter = Counter()
        self.imu_ahead_s = 0.0  # 3-D: the IMU readings are computed up to here (HIL time)
        # the vehicle waits: motion scheduled at the enable deadline until the drives are enabled
        world.schedule_motion(self._grid_at_or_after(wait_enable_s))

    def _grid_at_or_after(self, t: float) -> float:
        return math.ceil(t / self.period - 1e-9) * self.period

    def on_signal(self, signum, _frame) -> None:
        self.stop_signal = signum

    # ------------------------------------------------------------------ frames
    def _log(self, msg: can.Message, t: float, rx: bool) -> None:
        if self.writer is None:
            return
        out = can.Message(timestamp=t, arbitration_id=msg.arbitration_id,
                          is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                          dlc=msg.dlc, data=msg.data, is_rx=rx)
        self.writer.on_message_received(out)

    def _handle(self, msg: can.Message) -> None:
        from bus.codec import DEFAULT_CODEC

        t = self.clock.now()
        self._log(msg, t, rx=True)
        decoded = DEFAULT_CODEC.try_decode(msg)
        name = decoded.name if decoded.ok else "unknown"
        self.frames_in[name] += 1
        self.first_seen.setdefault(name, t)
        self.world.handle_frame(msg, t)
        if decoded.ok and name == "FW_STATUS":
            self.fw_states[int(decoded.values.get("lifecycle_state", -1))] += 1
            code = int(decoded.values.get("fault_code", 0))
            if code:
                self.fw_faults[code] += 1

    def _all_enabled(self) -> bool:
        from bus.messages import DriveState

        return all(st.state is DriveState.OPERATION_ENABLED for st in self.world.drives.states.values())

    def _any_enabled(self) -> bool:
        from bus.messages import DriveState

        return any(st.state is DriveState.OPERATION_ENABLED for st in self.world.drives.states.values())

    # ------------------------------------------------------------------ the loop
    def run(self) -> str:
        """Run until done; returns "complete", "signal" or "tail_timeout"."""
        world, clock, period = self.world, self.clock, self.period
        k = 0
        t_motion_deadline = self._grid_at_or_after(self.wait_enable_s)
        outcome = "complete"
        while True:
            if self.stop_signal is not None:
                outcome = "signal"
                break
            now = clock.now()
            t_tick = k * period
            if now >= t_tick:
                self.lateness.append(now - t_tick)
                self._tick(now)
                k += 1
                if clock.now() > k * period:  # skip deadlines that have passed
                    self.overruns += 1
                    k = int(math.floor(clock.now() / period)) + 1
                done = self._check_phases(now, t_motion_deadline)
                if done is not None:
                    outcome = done
                    break
            else:
                self.frames_out += world.pump(now)
            wake = min(k * period, world.next_event_s())
            timeout = wake - clock.now()
            msg = self.bus.recv(timeout=max(0.0, timeout))
            while msg is not None:
                self._handle(msg)
                msg = self.bus.recv(timeout=0.0)
        return outcome

    IMU_CHUNK_S = 0.1
    """3-D world: the IMU's readings are computed up to two chunks ahead, a chunk at a time
    (:meth:`hil.harness.HilWorld.precompute_imu3d`, one vectorised call of about 1 ms; one by
    one they cost about 0.6 ms each)."""

    def _imu_ahead(self, now: float) -> None:
        if self.world.is_3d and now + self.IMU_CHUNK_S > self.imu_ahead_s:
            start = max(self.imu_ahead_s, now)
            self.imu_ahead_s = start + 2 * self.IMU_CHUNK_S
            self.world.precompute_imu3d(start, self.imu_ahead_s)

    def _tick(self, now: float) -> None:
        world = self.world
        self._imu_ahead(now)
        k_row = None
        if self.t_motion is not None and now >= self.t_motion - 1e-9 and not self.scenario_done:
            t_end = self.t_motion + self.duration_s
            if now <= t_end + 0.5 * self.period:
                k_row = self.rows
            if now >= t_end - 0.5 * self.period:
                self.scenario_done = True
        before = world.frames_sent
        world.advance(now, record=k_row is not None, t_scenario=world.scenario_time(now))
        self.frames_out += world.frames_sent - before
        legs = world.drives.position
        self.leg_min = min(self.leg_min, float(legs.min()))
        self.leg_max = max(self.leg_max, float(legs.max()))
        self.theta2_peak_whole = max(self.theta2_peak_whole, abs(float(world.plant.pose6[3])))
        if k_row is not None:
            self.cmd.append(world.drives.latched_targets())
            self.rows += 1

    def _check_phases(self, now: float, t_motion_deadline: float) -> str | None:
        world = self.world
        if self.t_enabled is None and self._all_enabled():
            self.t_enabled = now
            if self.t_motion is None:
                self.t_motion = self._grid_at_or_after(now + self.settle_s)
                world.schedule_motion(self.t_motion)
                self.imu_ahead_s = 0.0  # the readings move with the motion's start
                log.info("all drives operation enabled at t=%.2f s; scenario %s starts at t=%.2f s",
                         now, world.scenario.name, self.t_motion)
        if self.t_motion is None and now >= t_motion_deadline - 1e-9:
            self.t_motion = t_motion_deadline
            log.warning("the drives were not enabled within %.1f s: the scenario starts anyway",
                        self.wait_enable_s)
        if self.t_scenario_done is None and self.scenario_done:
            self.t_scenario_done = now
            log.info("scenario complete at t=%.2f s (%d rows); waiting for the firmware to disable "
                     "the drives (at most %.1f s)", now, self.rows, self.tail_s)
        if self.t_scenario_done is not None:
            if self.t_enabled is None or not self._any_enabled():
                if self.t_disabled is None:
                    self.t_disabled = now
                    if self.t_enabled is not None:
                        log.info("drives disabled by the firmware at t=%.2f s", now)
                if now - self.t_disabled >= 0.25:  # let the last frames through
                    return "complete"
            elif now - self.t_scenario_done > self.tail_s:
                log.warning("the firmware did not disable the drives within %.1f s", self.tail_s)
                return "tail_timeout"
        return None


def emulate_command(args: argparse.Namespace) -> int:
    from .firmware_cmd import configure_logging

    configure_logging(args.log_level)
    return _run(args)


def _run(args: argparse.Namespace) -> int:
    from hal.canbus import BusOpenError, open_bus_from_args
    from hil.harness import HilResult, HilWorld, hil_metrics, percentiles_us
    from hil.scenarios3d import is_scenario3d, load_scenario3d
    from hil.vehicle import ScenarioError, load_scenario

    from .args import bad_seconds_option
    from .config import ConfigError, load_config

    bad = bad_seconds_option(args, ("duration", "wait_enable", "tail"))
    if bad is not None:
        log.error("%s", bad)
        return EXIT_BAD_CONFIG
    try:
        config = load_config(args.config)
        world3d = is_scenario3d(args.scenario) or config.firmware.is_3d
        if world3d:  # the 3-D world (docs/HIL3D.md); a planar scenario lifted to 6-DOF
            scenario = load_scenario3d(args.scenario, config.scenario.scenarios3d(), config.scenario)
        else:
            scenario = load_scenario(args.scenario, config.scenario)
        params = config.hil
        seed = params.seed if args.seed is None else int(args.seed)
        if seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {seed}")
    except (ConfigError, ScenarioError, ValueError) as exc:
        log.error("%s", exc)
        return EXIT_BAD_CONFIG
    period = 1.0 / params.control_rate_hz
    duration = args.duration if args.duration is not None else (
        params.duration_s if params.duration_s > 0 else scenario.duration_s)
    planner = config.firmware.planner
    if world3d and not config.firmware.is_3d:
        log.warning("%s is a 3-D scenario but this configuration's firmware is planar: run the "
                    "firmware with [firmware] motion = \"3d\" (a 6-DOF planner) to compensate it",
                    scenario.name)
    try:
        bus = open_bus_from_args(args, config=config.bus, **_bus_keeps_sender_stamps(args, config))
    except BusOpenError as exc:
        log.error("%s", exc)
        return EXIT_BUS
    log.info("aac emulate: scenario %s (%.2f s recorded), seed %d, IMU at %.0f Hz, drives %s, "
             "bus %s", scenario.name, duration, seed, params.imu.rate_hz,
             list(config.firmware.node_ids), getattr(bus, "channel_info", bus))

    staging_ctx = None
    staging = None
    if args.out is not None:
        from .report import staged_output

        staging_ctx = staged_output(args.out)
        staging = staging_ctx.__enter__()
    status = EXIT_DONE
    try:
        writer = None
        log_file = None
        if staging is not None:
            log_file = open(staging / "bus.log", "w", encoding="ascii", newline="\n")
            writer = can.io.CanutilsLogWriter(log_file, channel=params.log_channel)
        from hal.clock import ZeroedMonotonicClock

        clock = ZeroedMonotonicClock(params.realtime_spin_s)
        world = HilWorld(scenario, config, params, seed, _StampingBus(bus, clock, None))
        emu = Emulator(world, bus, clock, duration, args.wait_enable, args.tail, writer)
        world.bus.emulator = emu
        previous = {s: signal.signal(s, emu.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        wall0 = time.perf_counter()
        try:
            outcome = emu.run()
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
            wall_s = time.perf_counter() - wall0
            if writer is not None:
                writer.stop()
        if outcome == "signal":
            log.info("%s: stopping the emulation", signal.Signals(emu.stop_signal).name)
        if not emu.scenario_done:
            status = EXIT_INTERRUPTED
        if emu.t_enabled is None:
            status = EXIT_NOT_ENABLED if status == EXIT_DONE else status
            log.error("the drives were never enabled by a firmware")
        if emu.rows == 0:
            log.warning("no scenario rows recorded: nothing to score")
            if staging_ctx is not None:
                staging_ctx.__exit__(RuntimeError, RuntimeError("no rows"), None)
                staging_ctx = None
            return status
        record = world.plant.record()
        cmd = np.array(emu.cmd)
        metrics = hil_metrics(record, cmd, world.model_params, world.model3d,
                              config.limits3d() if world.is_3d else None)
        t_scn = emu.t_scenario_done if emu.t_scenario_done is not None else clock.now()
        active_s = max(1e-9, t_scn - (emu.t_motion if emu.t_motion is not None else 0.0))
        diagnostics = {
            "mode": "emulate (separate-process firmware, real time)",
            "control_period_s": period,
            "settle_s": emu.settle_s,
            "drives_enabled_at_s": emu.t_enabled,
            "motion_started_at_s": emu.t_motion,
            "scenario_done_at_s": emu.t_scenario_done,
            "drives_disabled_at_s": emu.t_disabled,
            "bringup_complete": emu.t_enabled is not None and emu.t_motion is not None
            and emu.t_enabled <= emu.t_motion,
            "rows": emu.rows,
            "outcome": outcome,
            "frames_hil_to_firmware": world.frames_sent,
            "frames_firmware_to_hil": world.frames_from_firmware,
            "frames_received_by_kind": dict(emu.frames_in),
            "unknown_frames": world.unknown_frames,
            "imu_samples": world.imu.model.sample_count,
            "imu_samples_dropped": world.imu.samples_dropped,
            "drive_counters": {str(n): c for n, c in world.drives.counters().items()},
            "fw_status_frames": len(world.fw_status),
            "whole_run_leg_min": emu.leg_min, "whole_run_leg_max": emu.leg_max,
            "whole_run_theta2_peak": emu.theta2_peak_whole,
            "scenario_active_wall_s": active_s,
        }
        fw_counters = {"fw_status_lifecycle_states": {str(k): v for k, v in emu.fw_states.items()},
                       "fw_status_fault_codes": {str(k): v for k, v in emu.fw_faults.items()}}
        if world.fw_status:
            last = world.fw_status[-1][1]
            fw_counters.update({"last_cycle_counter": last.get("cycle_counter"),
                                "last_overrun_count": last.get("overrun_count")})
        lateness = np.array(emu.lateness)
        timing = {"realtime": True, "hil_time_s": clock.now(), "wall_s": wall_s,
                  "speed_x_realtime": 1.0, "lateness_us": percentiles_us(lateness),
                  "overruns": emu.overruns}
        result = HilResult(scenario, planner, config, params, seed, record, cmd, metrics,
                           diagnostics, fw_counters, {}, timing)
        m = metrics
        mu = "inf (lift-off)" if m["mu_peak"] is None else f"{m['mu_peak']:.4f}"
        log.info("%s: mu_peak %s, theta2_peak %.1f deg, legs %.4f..%.4f m (whole run %.4f..%.4f), "
                 "tick lateness p99 %.1f ms", scenario.name, mu, math.degrees(m["theta2_peak"]),
                 m["leg_min"], m["leg_max"], emu.leg_min, emu.leg_max,
                 1e3 * float(np.percentile(lateness, 99)) if lateness.size else math.nan)
        if staging is not None:
            from .hil import ideal_reference3d, write_hil3d_run, write_hil_run
            from .simulate import simulate

            try:
                ideal = ideal_reference3d(planner, config, scenario) if world.is_3d else simulate(
                    scenario, planner, config)
            except Exception:  # noqa: BLE001 - the reference is a comparison only
                log.exception("ideal reference run failed; plots without it")
                ideal = None
            if world.is_3d:
                write_hil3d_run(result, ideal, staging)
            else:
                write_hil_run(args.out, result, ideal, staging / "bus.log", staging)
            staging_ctx.__exit__(None, None, None)
            staging_ctx = None
            log.info("wrote %s", args.out)
        return status
    except BaseException as exc:
        if staging_ctx is not None:
            staging_ctx.__exit__(type(exc), exc, exc.__traceback__)
            staging_ctx = None
        raise
    finally:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            log.exception("bus shutdown failed")


def _bus_keeps_sender_stamps(args: argparse.Namespace, config) -> dict:
    """``preserve_timestamps=True`` for the buses that would otherwise restamp what the emulator
    sends (python-can's ``virtual``, and ``remote``, whose server opens a ``virtual`` bus with
    the client's settings); nothing for a real interface, whose adapter stamps the frames."""
    from hal.canbus import BusOpenError, bus_options_from_args, resolve_bus_config

    try:
        interface = resolve_bus_config(config=config.bus, **bus_options_from_args(args)).get("interface")
    except BusOpenError:  # open_bus_from_args reports it
        return {}
    return {"preserve_timestamps": True} if interface in ("virtual", "remote") else {}


class _StampingBus:
    """What HilWorld sends goes to the real bus; the emulator logs it (HIL time of sending).

    Each frame leaves stamped with the instant the world put it on the wire (its due time, HIL
    time, carried onto the wall clock's epoch as ``time.time()`` reads), the way a CAN
    adapter's hardware stamp would be, and the bus keeps it (``preserve_timestamps``, see
    :func:`_bus_keeps_sender_stamps`). Otherwise a bus server in another process stamps the
    frame when it gets round to it: on a loaded machine tens of ms late, and an IMU's ACC and
    ARI of one sample further apart than the firmware's pairing window (13 % of the samples were
    dropped as unpaired), an artefact no real bus has. A frame without a stamp gets the time of
    sending."""

    def __init__(self, bus: can.BusABC, clock, emulator) -> None:
        self._bus = bus
        self._clock = clock
        self.emulator = emulator
        self._epoch_s = time.time() - clock.now()   # wall-clock epoch at HIL time 0

    def send(self, msg: can.Message, timeout=None) -> None:
        t_due = msg.timestamp
        msg.timestamp = self._epoch_s + t_due if t_due > 0.0 else time.time()
        self._bus.send(msg, timeout)
        if self.emulator is not None:
            self.emulator._log(msg, self._clock.now(), rx=False)

    def recv(self, timeout=None):
        return None  # the emulator receives; HilWorld.handle_firmware_frames is not used here
