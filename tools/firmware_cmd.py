"""``aac firmware``: the compensation firmware alone, in real time, on a real (or served) CAN bus.

What it does, in order (every step is logged with :mod:`logging`; nothing is logged per cycle):

1. reads the configuration (``--config``; built-in defaults without it) and opens the bus the way
   python-can's own tools choose it: ``-i/-c/-b``, else the file's ``[bus]`` section, else
   ``can.conf`` / CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE (:func:`hal.canbus.open_bus`);
2. ``configure()``: NMT reset communication; each drive is brought up over SDO as its boot-up
   message arrives (``hal.drive_bringup``: identity, the DCF writes with read-back unless
   ``--no-configure`` / ``firmware.drives.configure = false``, the checks), then NMT start; a
   drive not heard from is asked again every ``firmware.drives.boot_retry_s`` (e.g. one that
   boots late). SYNC every cycle, so the drives report; it waits until all six drives have sent
   "operational" heartbeats and TPDO1s for 0.5 s, at most ``--bringup-timeout`` seconds;
3. ``activate()``: the measured positions are checked (inside the stroke, a pose near neutral:
   ``firmware_py.first_motion``), then the CiA 402 enable handshake
   (``firmware.enable_timeout_s``); the first targets are the measured positions;
4. runs :func:`firmware_py.app.run_fixed_rate` on :class:`hal.clock.MonotonicClock` at
   ``firmware.rate_hz`` (absolute deadlines) until SIGINT / SIGTERM, ``--duration`` or a fault;
5. stops safely: the legs ramp to neutral within their limits (``Firmware.request_stop``; after a
   fault the fault's own safe motion goes on to neutral), the drives are disabled and the
   firmware is finalized (``Firmware.safe_shutdown``); then a summary of the counters, the loop's
   lateness and the per-stage compute times is logged.

Exit status (:data:`EXIT_CODES`):

====  ======================================================================================
0     clean stop: SIGINT / SIGTERM or ``--duration`` (also during bring-up), drives disabled
70    an unexpected error in this command (logged with its traceback); drives disabled
2     bad configuration or command line (the message names the key)
3     the CAN bus could not be opened (the message names interface and channel)
4     the drives did not come up: no operational heartbeat / feedback within
      ``--bringup-timeout`` (a drive missing), or the enable handshake failed (timeout, a fault
      while enabling)
5     stopped on a fault while running (the log names it: drive fault, emergency, heartbeat
      lost, feedback lost, following error, internal error; and the node)
6     the safe stop did not reach neutral within ``firmware.stop_timeout_s`` (drives disabled
      anyway), or the measured legs are not at neutral after it
7     drives refused to enable: a drive failed its bring-up (wrong device / identity, no CSP,
      a mapping or transmission type the firmware cannot use, no heartbeat, wrong position
      units; the log names node, object index:sub and the SDO abort code's meaning), or a
      measured position lies outside its stroke, or the legs form no pose near neutral
====  ======================================================================================

A second SIGINT / SIGTERM during the safe stop is logged and ignored (the ramp is bounded by
``firmware.stop_timeout_s``; systemd's TimeoutStopSec must exceed it, see deploy/).
"""
from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["EXIT_CODES", "add_firmware_arguments", "firmware_command", "FirmwareRunner"]

log = logging.getLogger("aac.firmware")

from .exit_codes import (EXIT_OK as EXIT_CLEAN, EXIT_INTERNAL as EXIT_ERROR, EXIT_BAD_INPUT as EXIT_BAD_CONFIG,  # noqa: E501
                         EXIT_RUNTIME as EXIT_BUS, EXIT_DRIVES_DOWN as EXIT_ENABLE, EXIT_FAULT, EXIT_STOP_TIMEOUT,
                         EXIT_REFUSED_ENABLE as EXIT_REFUSED)
EXIT_CODES = {
    EXIT_CLEAN: "clean stop (signal or --duration)",
    EXIT_ERROR: "unexpected error",
    EXIT_BAD_CONFIG: "bad configuration",
    EXIT_BUS: "CAN bus could not be opened",
    EXIT_ENABLE: "drives failed to come up / enable",
    EXIT_FAULT: "stopped on a fault",
    EXIT_STOP_TIMEOUT: "safe stop did not finish in time",
    EXIT_REFUSED: "drives refused to enable",
}
NEUTRAL_TOLERANCE_M = 0.002
"""After the safe stop every measured leg must lie this close to neutral to say "at neutral"."""

SPIN_S = 0.0003
"""Busy-wait before each deadline (removes the OS timer slack, costs ~6 % CPU at 200 Hz)."""
NMT_RETRY_S = 1.0
"""Re-send NMT start this often while a drive is not operational in the bring-up."""
READY_HOLD_S = 0.5
"""The drives must look ready (operational heartbeat, feedback) this long before enabling."""


def configure_logging(level: str) -> None:
    """One line per event on stderr (journald adds its own time stamps; ours are monotonic-free
    wall-clock times for a terminal)."""
    root = logging.getLogger()
    if not any(getattr(h, "_aac", False) for h in root.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        handler._aac = True  # type: ignore[attr-defined]
        root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper()))


def add_firmware_arguments(p: argparse.ArgumentParser) -> None:
    from hal.canbus import add_bus_arguments

    p.add_argument("--config", type=Path, metavar="F.toml",
                   help="configuration file (e.g. /etc/aac/aac.toml; default: built-in defaults)")
    add_bus_arguments(p)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop safely after S seconds in total, bring-up included (default: run "
                        "until SIGINT / SIGTERM)")
    p.add_argument("--bringup-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for all six drives to report operational heartbeats and "
                        "feedback before the enable handshake (default 10; exit 4 when exceeded)")
    p.add_argument("--no-configure", action="store_true",
                   help="write nothing into the drives (configured by other means, e.g. the "
                        "vendor's tool); identity and every read-back check still run "
                        "(= firmware.drives.configure = false)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                   help="logging level (default: info)")


class _Stop(Exception):
    pass


class FirmwareRunner:
    """The phases of ``aac firmware`` around one :class:`firmware_py.app.Firmware`.

    ``__call__(fw)`` is the ``until`` callable of ``run_fixed_rate``: it runs after each cycle,
    moves the bring-up on (configure -> wait for the drives -> activate -> active), logs the
    lifecycle's transitions and mode changes, and ends the loop on a signal, the duration or a
    fault (``outcome`` says which).
    """

    def __init__(self, firmware, clock, bringup_timeout_s: float, duration_s: float | None,
                 t_start: float) -> None:
        self.fw = firmware
        self.clock = clock
        self.phase = "bringup"
        self.t_start = t_start
        self.t_end = math.inf if duration_s is None else t_start + duration_s
        self.t_bringup_deadline = math.inf  # set by configure
        self.bringup_timeout_s = bringup_timeout_s
        self.t_next_nmt = math.inf
        self.t_ready_since: float | None = None
        self.signal: int | None = None
        self.outcome: str | None = None   # "signal", "duration", "fault", "bringup_timeout"
        self.detail = ""
        self.t_active: float | None = None
        self._mode = None
        self.reports: list = []

    # ------------------------------------------------------------------ signals
    def on_signal(self, signum, _frame) -> None:
        if self.signal is None:
            self.signal = signum
        else:
            self._second_signal = signum

    # ------------------------------------------------------------------ logging
    def log_changes(self) -> None:
        """Log a change of the firmware's mode (track / hold / ramp ...); the lifecycle's
        transitions are logged as they happen (:func:`_log_lifecycle_transitions`)."""
        mode = self.fw.mode
        if mode != self._mode:
            if self._mode is not None and mode not in ("stopping", "safe", "finalized"):
                # a late IMU frame makes a cycle of coasting: counted (imu_coast), not logged
                quiet = {self._mode, mode} == {"track", "coast"}
                log.log(logging.DEBUG if quiet else logging.INFO, "mode %s -> %s", self._mode, mode)
            self._mode = mode

    # ------------------------------------------------------------------ phases
    def configure(self) -> None:
        now = self.clock.now()
        self.fw.configure()
        self.t_bringup_deadline = now + self.bringup_timeout_s
        self.t_next_nmt = now + NMT_RETRY_S
        self.log_changes()
        log.info("NMT start sent to nodes %s; waiting up to %.1f s for their operational "
                 "heartbeats and feedback", list(self.fw.params.node_ids), self.bringup_timeout_s)

    def _drives_ready(self, now: float) -> tuple[bool, list[int]]:
        from bus.messages import NmtState

        fb = self.fw.actuators.feedback(now)
        seq = self.fw.sequencer
        pending = seq.pending if seq is not None else []
        missing = [node for node, nmt, pos, lost in zip(self.fw.params.node_ids, fb.nmt_states,
                                                        fb.positions_m, fb.heartbeat_lost)
                   if node in pending or nmt != int(NmtState.OPERATIONAL) or not math.isfinite(pos)
                   or lost]
        return not missing, missing

    def __call__(self, fw) -> bool:
        from bus.messages import FirmwareState

        now = self.clock.now()
        self.log_changes()
        if self.signal is not None:
            self.outcome = "signal"
            self.detail = signal.Signals(self.signal).name
            return True
        if now >= self.t_end:
            self.outcome, self.detail = "duration", f"{now - self.t_start:.1f} s"
            return True
        state = fw.state
        if state is FirmwareState.FAULT:
            self.outcome = "fault"
            self.detail = self.fault_text()
            return True
        if self.phase == "bringup":
            ready, missing = self._drives_ready(now)
            if not ready:
                self.t_ready_since = None
            elif self.t_ready_since is None:
                self.t_ready_since = now
            # the IMU's standstill calibration first (the vehicle must stand still until the
            # drives are enabled); at most 2 s more, then uncorrected
            calibrated = getattr(fw, "bring_up_ready", True) or (
                self.t_ready_since is not None and now - self.t_ready_since >= 2.0)
            if ready and now - self.t_ready_since >= READY_HOLD_S and calibrated:
                log.info("all drives operational with feedback after %.2f s; starting the enable "
                         "handshake (timeout %.1f s)", now - self.t_start, fw.params.enable_timeout_s)
                fw.activate()
                self.phase = "enabling"
            elif now >= self.t_bringup_deadline and not ready:
                self.outcome = "bringup_timeout"
                fb = fw.actuators.feedback(now)
                from hal.actuators import nmt_state_name
                states = {node: nmt_state_name(nmt) for node, nmt in
                          zip(fw.params.node_ids, fb.nmt_states) if node in missing}
                self.detail = (f"drives {missing} not operational with feedback after "
                               f"{self.bringup_timeout_s:.1f} s (NMT states {states})")
                return True
            elif not ready and now >= self.t_next_nmt:
                self.t_next_nmt = now + NMT_RETRY_S
                if fw.bringup_complete:
                    log.info("drives %s not ready yet; re-sending NMT start", missing)
                    fw.actuators.start()
                else:  # the firmware's bring-up asks them again (NMT reset communication)
                    log.info("drives %s not brought up yet (not heard from: %s); NMT reset "
                             "communication every %.1f s", fw.sequencer.pending,
                             fw.sequencer.not_heard(), fw.params.drives.boot_retry_s)
            self.log_bringup()
        elif self.phase == "enabling":
            if state is FirmwareState.ACTIVE:
                self.phase = "running"
                self.t_active = now
                log.info("ACTIVE: all drives operation enabled after %.2f s", now - self.t_start)
        return False

    def log_bringup(self) -> None:
        """Log each drive's bring-up report once (what was written, warnings)."""
        done = getattr(self, "_logged_reports", set())
        self._logged_reports = done
        for node, report in self.fw.bringup.reports.items():
            if node in done:
                continue
            done.add(node)
            log.info("drive node %d (leg %d) brought up: %d objects written and read back, %d "
                     "SDO requests, TPDO1 layout %s, heartbeat %d ms (time-out %.0f ms)", node,
                     report.leg, len(report.written), report.sdo_requests,
                     "standard" if tuple(report.tpdo_layout) == (0, 32, 6) else
                     f"adapted {tuple(report.tpdo_layout)}", report.heartbeat_producer_ms,
                     report.heartbeat_producer_ms * self.fw.params.drives.heartbeat_timeout_factor)
            for warning in report.warnings:
                log.warning("%s", warning)

    def fault_text(self) -> str:
        from firmware_py.app import FaultCode

        fw = self.fw
        name = FaultCode.NAMES.get(int(fw.fault_code), str(fw.fault_code))
        node = "" if fw.fault_node is None else f" node {fw.fault_node}"
        reason = f": {fw.fault_reason}" if fw.fault_reason and fw.fault_reason != name else ""
        return f"{name} (code {int(fw.fault_code)}){node}{reason}"


def _p(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def _log_summary(fw, reports: list, t_start: float, clock) -> None:
    lateness = np.concatenate([r.lateness_s for r in reports]) if reports else np.zeros(0)
    log.info("loop: %d cycles in %.1f s at %.0f Hz (safe stop included), %d overruns, %d "
             "deadlines skipped; wake-up lateness before the stop p50 %.2f / p99 %.2f / max "
             "%.2f ms", fw.cycles, clock.now() - t_start, fw.params.rate_hz, fw.overruns,
             fw.skipped_deadlines, 1e3 * _p(lateness, 50), 1e3 * _p(lateness, 99),
             1e3 * (float(lateness.max()) if lateness.size else math.nan))
    times = fw.stage_times()
    total = times.get("total", np.zeros(0))
    if total.size:
        log.info("cycle compute [us]: " + ", ".join(
            f"{name} p50 {_p(v, 50):.0f} p99 {_p(v, 99):.0f}" for name, v in times.items()))
    counters = fw.counters
    log.info("counters: " + " ".join(f"{k}={v}" for k, v in counters.items()))


def _log_lifecycle_transitions(fw, t_start: float) -> None:
    """Log every lifecycle transition as it happens (wraps ``fw.lifecycle.transition``)."""
    lc = fw.lifecycle
    original = lc.transition

    def transition(target, t_s=math.nan, reason=""):
        old = lc.state
        original(target, t_s, reason)
        new = lc.state
        level = logging.ERROR if new.name == "FAULT" else logging.INFO
        log.log(level, "state %s -> %s (%s) at t=%.3f s", old.name, new.name, reason,
                t_s - t_start)

    lc.transition = transition


def firmware_command(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    runner_signal: dict[str, Any] = {"runner": None, "early": None}

    def early_handler(signum, _frame):
        runner = runner_signal["runner"]
        if runner is not None:
            runner.on_signal(signum, _frame)
        elif runner_signal["early"] is None:
            runner_signal["early"] = signum

    previous = {s: signal.signal(s, early_handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _run(args, runner_signal)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _run(args: argparse.Namespace, holder: dict) -> int:
    from firmware_py.app import Firmware, FirmwareConfig, run_fixed_rate
    from hal.canbus import BusOpenError, open_bus_from_args
    from hal.clock import MonotonicClock

    from .args import bad_seconds_option
    from .config import ConfigError, load_config

    bad = bad_seconds_option(args, ("duration", "bringup_timeout"))
    if bad is not None:
        log.error("%s", bad)
        return EXIT_BAD_CONFIG
    try:
        config = load_config(args.config)
        fw_config = FirmwareConfig.from_config(config)
        if getattr(args, "no_configure", False):
            import dataclasses

            fw_config = dataclasses.replace(fw_config, firmware=dataclasses.replace(
                fw_config.firmware, drives=dataclasses.replace(fw_config.firmware.drives,
                                                               configure=False)))
    except (ConfigError, ValueError) as exc:
        log.error("bad configuration: %s", exc)
        return EXIT_BAD_CONFIG
    p = fw_config.firmware
    log.info("aac firmware: planner %s at %.0f Hz, drives %s, config %s", p.planner, p.rate_hz,
             list(p.node_ids), args.config or "(built-in defaults)")
    try:
        bus = open_bus_from_args(args, config=config.bus)
    except BusOpenError as exc:
        log.error("%s", exc)
        return EXIT_BUS
    if holder["early"] is not None:
        log.info("%s before the bus was up: nothing was sent", signal.Signals(holder["early"]).name)
        bus.shutdown()
        return EXIT_CLEAN
    log.info("bus open: %s", getattr(bus, "channel_info", bus))
    clock = MonotonicClock(SPIN_S)
    status = EXIT_ERROR
    fw = None
    runner = None
    try:
        from hal.drive_bringup import notifier_session

        fw = Firmware(fw_config, bus, clock, sdo_session=lambda: notifier_session(bus))
        log.info("drive bring-up: %s, EDS %s", "configure and check" if p.drives.configure else
                 "check only (--no-configure)", p.drives.eds_path)
        t_start = clock.now()
        _log_lifecycle_transitions(fw, t_start)
        runner = FirmwareRunner(fw, clock, args.bringup_timeout, args.duration, t_start)
        holder["runner"] = runner
        if holder["early"] is not None:
            runner.signal = holder["early"]
        runner.configure()
        if runner.signal is None:
            runner.reports.append(run_fixed_rate(fw, clock, fw.dt_s, until=runner))
        status = _outcome_status(runner)
    except Exception:  # noqa: BLE001 - any error ends in the safe stop below
        log.exception("unexpected error; stopping safely")
        status = EXIT_ERROR
    finally:
        if fw is not None:
            status = _safe_stop(fw, runner, clock, status)
            try:
                _log_summary(fw, runner.reports if runner else [],
                             runner.t_start if runner else clock.now(), clock)
            except Exception:  # noqa: BLE001 - the summary must not change the exit status
                log.exception("could not log the summary")
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            log.exception("bus shutdown failed")
    log.info("exit %d: %s", status, EXIT_CODES.get(status, "?"))
    return status


def _outcome_status(runner: FirmwareRunner) -> int:
    outcome, detail = runner.outcome, runner.detail
    if outcome == "signal":
        where = "during bring-up" if runner.phase != "running" else "while running"
        log.info("%s received %s: stopping safely", detail, where)
        return EXIT_CLEAN
    if outcome == "duration":
        log.info("duration reached (%s): stopping safely", detail)
        return EXIT_CLEAN
    if outcome == "bringup_timeout":
        log.error("drives failed to come up: %s", detail)
        return EXIT_ENABLE
    if outcome == "fault":
        from firmware_py.app import FaultCode

        if runner.phase != "running" and int(runner.fw.fault_code) == FaultCode.DRIVES_REFUSED:
            log.error("drives refused to enable: %s", detail)
            return EXIT_REFUSED
        if runner.phase != "running":
            log.error("drives failed to enable: %s", detail)
            return EXIT_ENABLE
        log.error("FAULT while running: %s; the legs brake and ramp to neutral", detail)
        return EXIT_FAULT
    return EXIT_CLEAN  # the firmware finalized itself


def _safe_stop(fw, runner: FirmwareRunner | None, clock, status: int) -> int:
    """Ramp to neutral (after a fault: the fault's safe motion to neutral), disable, finalize."""
    from bus.messages import FirmwareState

    moving = fw.state in (FirmwareState.ACTIVE, FirmwareState.FAULT) and fw.setpoints.is_initialised
    t0 = clock.now()
    faults_before = fw.faults
    if moving:
        log.info("safe stop: ramping the legs to neutral (at most %.1f s)", fw.params.stop_timeout_s)

    def on_cycle(_result, _k):
        if runner is not None:
            runner.log_changes()
            if getattr(runner, "_second_signal", None) is not None:
                log.warning("%s during the safe stop: ignored, the ramp goes on (bounded by "
                            "firmware.stop_timeout_s)", signal.Signals(runner._second_signal).name)
                runner._second_signal = None

    try:
        fw.safe_shutdown(on_cycle=on_cycle)
    except Exception:  # noqa: BLE001
        log.exception("error during the safe stop; drives disabled")
        return EXIT_ERROR if status == EXIT_CLEAN else status
    if runner is not None:
        runner.log_changes()
    if fw.faults > faults_before and status == EXIT_CLEAN:
        log.error("FAULT during the safe stop: %s", runner.fault_text() if runner else fw.fault_reason)
        status = EXIT_FAULT
    if moving:
        if fw.stopping:
            log.error("safe stop did not reach neutral within %.1f s; drives disabled where they are",
                      fw.params.stop_timeout_s)
            if status == EXIT_CLEAN:
                status = EXIT_STOP_TIMEOUT
        else:
            legs = fw.actuators.positions_m
            off = np.abs(legs - fw.neutral_legs)
            if np.all(np.isfinite(legs)) and float(off.max()) <= NEUTRAL_TOLERANCE_M:
                log.info("safe stop complete: legs at neutral after %.2f s (measured within "
                         "%.1f mm), drives disabled", clock.now() - t0, float(off.max()) * 1e3)
            else:
                log.error("safe stop ended but the legs are NOT at neutral: measured %s m, "
                          "neutral %s m; drives disabled", np.round(legs, 4).tolist(),
                          np.round(fw.neutral_legs, 4).tolist())
                if status == EXIT_CLEAN:
                    status = EXIT_STOP_TIMEOUT
    else:
        log.info("safe stop: drives disabled (they were not moving)")
    return status
