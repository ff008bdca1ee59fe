"""``aac identify``: measure each leg drive's bandwidth, damping and transport delay at standstill.

With the vehicle standing still and the drives brought up by the firmware's normal bring-up
(:class:`firmware_py.app.Firmware`: NMT start, CiA 402 enable handshake), the legs are first
ramped to the neutral pose (jerk-limited, the firmware's setpoint generator); then each leg in
turn gets a short, small chirp around its neutral length while the other legs hold neutral:

    offset(t) = A w(t) sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T))),  w = sin^2(pi t / T)

(amplitude A, f0 -> f1 over T seconds; the sin^2 window starts and ends the chirp at rest). The
targets are checked against the stroke and the leg limits (speed, acceleration, jerk of the
target sequence) before anything moves. The targets sent with each SYNC and the positions the
drives report in their TPDO1 for that SYNC are recorded, and
:func:`firmware_py.identification.fit_drive` fits the model per leg. The result is written
atomically to ``--out``: the ``--config`` file's settings plus ``[firmware]``
``drive_bandwidth_hz``, ``drive_damping``, ``drive_delay_s`` (the legs' medians) and the per-leg
``drive_leg_*`` lists the firmware uses (docs/IDENTIFY.md).

``--hil`` runs the same procedure against the in-process emulated drives (lockstep, simulated
clock), whose parameters come from the configuration's ``[hil.drive]``.

Exit status: 0 identified and written; 1 a fit was refused (poor fit, nothing written);
2 bad input (options, configuration; an excitation that would violate a limit); 3 the bus could
not be opened, or the drives did not come up / failed during the excitation.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.identification import DriveFit, FitError, FitSettings, fit_drive

__all__ = ["ExcitationParams", "ExcitationError", "chirp_offsets", "check_excitation",
           "IdentifyRunner", "LegRecord", "identify_in_hil", "fits_to_firmware_keys",
           "write_identified_config", "add_identify_arguments", "identify_command"]

EXIT_OK, EXIT_FIT_REFUSED, EXIT_BAD_INPUT, EXIT_BUS = 0, 1, 2, 3


class ExcitationError(ValueError):
    """The excitation would violate a limit (the message names it)."""


@dataclass(frozen=True)
class ExcitationParams:
    """The chirp each leg gets (SI units).

    amplitude_m: peak offset from the neutral length (5 mm: a few percent of the stroke, well
        inside the legs' speed / acceleration / jerk limits up to 8 Hz).
    duration_s: chirp length per leg. f_start_hz / f_end_hz: swept band (8 Hz covers drives up to
        ~5 Hz bandwidth and resolves a few ms of delay). settle_s: hold before each chirp and at
        the end. bringup_timeout_s: the drives must be enabled within this.
    """

    amplitude_m: float = 0.005
    duration_s: float = 4.0
    f_start_hz: float = 0.3
    f_end_hz: float = 8.0
    settle_s: float = 0.5
    bringup_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("amplitude_m", "duration_s", "f_start_hz", "f_end_hz", "settle_s",
                     "bringup_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (math.isfinite(value) and value > 0):
                raise ExcitationError(f"{name} must be a finite number > 0, got {value!r}")
        if self.f_end_hz <= self.f_start_hz:
            raise ExcitationError(f"f_end_hz ({self.f_end_hz}) must exceed f_start_hz ({self.f_start_hz})")

    @property
    def leg_time_s(self) -> float:
        return self.settle_s + self.duration_s


def chirp_offsets(params: ExcitationParams, dt_s: float) -> np.ndarray:
    """The chirp's offsets [m] at the control steps k dt (k = 0 .. duration / dt)."""
    n = int(round(params.duration_s / dt_s)) + 1
    t = dt_s * np.arange(n)
    T = params.duration_s
    phase = 2.0 * math.pi * (params.f_start_hz * t + (params.f_end_hz - params.f_start_hz) * t * t / (2.0 * T))
    return params.amplitude_m * np.sin(math.pi * t / T) ** 2 * np.sin(phase)


def check_excitation(offsets: np.ndarray, neutral_m: np.ndarray, dt_s: float, limits) -> None:
    """Raise ExcitationError when neutral + offsets leaves a leg's stroke or the target sequence's
    speed / acceleration / jerk (finite differences) exceed the leg limits (``LegLimits``)."""
    lo, hi = float(np.min(neutral_m) + np.min(offsets)), float(np.max(neutral_m) + np.max(offsets))
    if lo < limits.length_min_m or hi > limits.length_max_m:
        raise ExcitationError(f"the excitation reaches leg lengths {lo:.4f}..{hi:.4f} m outside the "
                              f"stroke {limits.length_min_m}..{limits.length_max_m} m: lower --amplitude")
    padded = np.concatenate(([0.0] * 3, offsets, [0.0] * 3))
    for order, name, limit, unit in ((1, "speed", limits.v_max_m_s, "m/s"),
                                     (2, "acceleration", limits.a_max_m_s2, "m/s^2"),
                                     (3, "jerk", limits.j_max_m_s3, "m/s^3")):
        peak = float(np.max(np.abs(np.diff(padded, order)))) / dt_s ** order
        if peak > limit:
            raise ExcitationError(f"the excitation's {name} reaches {peak:.4g} {unit}, above the leg "
                                  f"limit {limit:g} {unit} (actuator section): lower --amplitude or "
                                  "the chirp's end frequency")


@dataclass
class LegRecord:
    """One leg's record: SYNC times [s], targets sent with them [m], positions reported [m]."""

    leg: int
    t_sync_s: list = field(default_factory=list)
    targets_m: list = field(default_factory=list)
    measured_m: list = field(default_factory=list)


class IdentifyRunner:
    """The excitation as a cycle-driven state machine around a :class:`Firmware` (no clock of
    its own: ``cycle()`` is called at the control rate, by ``run_fixed_rate`` onboard or by the
    HIL harness in lockstep).

    Phases: ``bringup`` (the firmware's cycle: configure, enable handshake, until ACTIVE) ->
    ``neutral`` (jerk-limited ramp of all legs to neutral, then at rest) -> per leg ``settle`` and
    ``excite`` -> ``done`` (legs at rest at neutral, drives disabled) or ``failed`` (a drive
    problem: quick stop, then disabled; ``error`` says what).
    """

    def __init__(self, firmware, legs: list[int], excitation: ExcitationParams) -> None:
        self.fw = firmware
        self.legs = list(legs)
        self.excitation = excitation
        self.dt_s = firmware.dt_s
        self.neutral_m = np.asarray(firmware.neutral_legs, dtype=float)
        self.offsets = chirp_offsets(excitation, self.dt_s)
        check_excitation(self.offsets, self.neutral_m[[i - 1 for i in self.legs]], self.dt_s,
                         firmware.config.actuator)
        self.n_settle = int(round(excitation.settle_s / self.dt_s))
        self.phase = "bringup"
        self.error = ""
        self.records = {leg: LegRecord(leg) for leg in self.legs}
        self._leg_index = 0
        self._k = 0
        self._t_start = math.nan
        self._last_sync_t: float | None = None
        self._last_targets: np.ndarray | None = None
        self._activated = False

    # -- the interface run_hil / run_fixed_rate use
    @property
    def state(self):
        return self.fw.state

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "failed")

    @property
    def counters(self) -> dict:
        return self.fw.counters

    def stage_times(self):
        return self.fw.stage_times()

    def configure(self) -> None:
        self.fw.configure()
        self._t_start = self.fw.clock.now()

    def activate(self) -> None:
        if not self._activated:
            self._activated = True
            self.fw.activate()

    def request_stop(self) -> None:
        """The harness's end of the run: nothing to do once finished; else abandon safely."""
        if not self.finished:
            self._fail("stopped before the identification finished")

    def total_time_s(self) -> float:
        """Time the excitation needs after the bring-up [s] (ramp to neutral bounded by 2 s)."""
        return 2.0 + len(self.legs) * self.excitation.leg_time_s + self.excitation.settle_s

    # -- the cycle
    def cycle(self):
        fw = self.fw
        now = fw.clock.now()
        if self.phase == "bringup":
            from bus.messages import FirmwareState
            if math.isnan(self._t_start):
                self._t_start = now
            if fw.state is FirmwareState.CONFIGURED and not self._activated \
                    and fw.actuators.has_feedback():
                self.activate()
            report = fw.cycle()
            if fw.state is FirmwareState.ACTIVE:
                self.phase = "neutral"
                self._last_targets = fw.actuators.positions_m.copy()
                fw.setpoints.reset(self._last_targets)
            elif fw.state is FirmwareState.FAULT:
                self._fail(f"the drives failed to come up: {fw.fault_reason}")
            elif now - self._t_start > self.excitation.bringup_timeout_s:
                self._fail(f"the drives were not enabled within {self.excitation.bringup_timeout_s:g} s "
                           f"(states {[s.value for s in fw.actuators.states]})")
            return report
        # the drives supervise the firmware's heartbeat (0x1016): keep producing it
        fw.actuators.produce_heartbeat(now)
        if self.finished:
            if fw.actuators.mode != "disable":
                fw.actuators.disable()
            else:
                fw.actuators.sync()
            return None
        fw.dispatcher.poll()
        act = fw.actuators
        code, node = act.health_code(now, True, True)
        if code != 0:
            from hal.actuators import HealthCode
            self._fail(f"{HealthCode.NAMES.get(code, code)} (node {node}) during the identification")
            return None
        # record the feedback of the last SYNC for the leg being excited
        if self.phase == "excite" and self._last_sync_t is not None:
            leg = self.legs[self._leg_index]
            rec = self.records[leg]
            rec.t_sync_s.append(self._last_sync_t)
            rec.targets_m.append(float(self._last_targets[leg - 1]))
            rec.measured_m.append(float(act.positions_m[leg - 1]))
        targets = self._next_targets()
        if targets is None:
            return None
        act.write(targets)
        self._last_sync_t = now
        self._last_targets = targets
        return None

    def _next_targets(self) -> np.ndarray | None:
        sp = self.fw.setpoints
        if self.phase == "neutral":
            out = sp.ramp_to(self.neutral_m)
            self._k += 1
            if np.all(np.abs(out.velocity) < 1e-9) and np.allclose(out.position, self.neutral_m,
                                                                  atol=1e-9, rtol=0.0):
                self.phase, self._k = "settle", 0
                return self.neutral_m.copy()
            if self._k * self.dt_s > 10.0:
                self._fail("the legs did not reach neutral within 10 s")
                return None
            return out.position
        if self.phase == "settle":
            self._k += 1
            if self._k >= self.n_settle:
                if self._leg_index >= len(self.legs):
                    self.phase = "done"
                    self.fw.actuators.disable()
                    return None
                self.phase, self._k = "excite", 0
            return self.neutral_m.copy()
        if self.phase == "excite":
            leg = self.legs[self._leg_index]
            targets = self.neutral_m.copy()
            targets[leg - 1] += self.offsets[self._k]
            self._k += 1
            if self._k >= self.offsets.size:
                # this target is the last one (offset 0): record its feedback while settling
                self._leg_index += 1
                self.phase, self._k = "settle_record", 0
                self._record_leg = leg
            return targets
        if self.phase == "settle_record":
            # the feedback of the chirp's last SYNC arrives in this cycle: already recorded by
            # cycle() only in "excite"; record it here, then settle
            rec = self.records[self._record_leg]
            rec.t_sync_s.append(self._last_sync_t)
            rec.targets_m.append(float(self._last_targets[self._record_leg - 1]))
            rec.measured_m.append(float(self.fw.actuators.positions_m[self._record_leg - 1]))
            self.phase, self._k = "settle", 1
            return self.neutral_m.copy()
        return None

    def _fail(self, reason: str) -> None:
        self.error = reason
        self.phase = "failed"
        try:
            self.fw.actuators.quick_stop()
        finally:
            self.fw.actuators.disable()

    def fit(self, settings: FitSettings | None = None) -> dict[int, DriveFit]:
        """Fit every recorded leg; raises FitError naming the leg whose fit is refused."""
        fits = {}
        for leg, rec in self.records.items():
            try:
                fits[leg] = fit_drive(rec.t_sync_s, rec.targets_m, rec.measured_m,
                                      x0_m=float(self.neutral_m[leg - 1]), settings=settings,
                                      nominal_cycle_s=self.dt_s)
            except FitError as exc:
                raise FitError(f"leg {leg}: {exc}") from exc
        return fits


def identify_in_hil(config, legs: list[int], excitation: ExcitationParams, seed: int | None = None,
                    progress=None) -> IdentifyRunner:
    """Run the identification against the HIL's emulated drives (``config.hil``), in lockstep
    with the vehicle at rest; returns the finished runner (``phase`` done or failed)."""
    from hil.harness import HilParams, default_firmware_factory, run_hil
    from hil.vehicle import load_scenario

    holder: dict[str, Any] = {}

    def factory(cfg, planner, bus, clock):
        runner = IdentifyRunner(default_firmware_factory(cfg, planner, bus, clock), legs, excitation)
        holder["runner"] = runner
        return runner

    hil = getattr(config, "hil", None) or HilParams()
    probe_time = 2.0 + len(legs) * excitation.leg_time_s + excitation.settle_s
    total = excitation.bringup_timeout_s / 4 + 1.0 + probe_time
    cfg = dataclasses.replace(config, hil=dataclasses.replace(hil, bringup_s=total, duration_s=0.005,
                                                              shutdown_s=0.05))
    # the horizontal scenario holds the vehicle at rest through the whole bring-up
    run_hil(load_scenario("horizontal", cfg.scenario), cfg.firmware.planner, cfg, seed=seed,
            firmware_factory=factory, progress=progress)
    runner = holder["runner"]
    if not runner.finished:
        runner.error = runner.error or f"the identification did not finish (phase {runner.phase})"
        runner.phase = "failed"
    return runner


def fits_to_firmware_keys(fits: dict[int, DriveFit], n_legs: int = 6, base=None) -> dict:
    """The ``[firmware]`` keys for the fitted legs: per-leg lists (legs not identified keep
    ``base``'s values, a FirmwareParams), the legs' medians as the common values, and
    ``lead_cautious_scale = [1, 1]`` (a measured model needs no caution)."""
    from firmware_py.app import FirmwareParams

    base = base or FirmwareParams()
    models = base.drive_models()
    bw = [m[0] for m in models]
    zeta = [m[1] for m in models]
    delay = [m[2] for m in models]
    for leg, fit in fits.items():
        bw[leg - 1], zeta[leg - 1], delay[leg - 1] = fit.bandwidth_hz, fit.damping, fit.delay_s
    r = lambda v, n: float(round(v, n))  # noqa: E731
    return {"drive_bandwidth_hz": r(float(np.median(bw)), 4), "drive_damping": r(float(np.median(zeta)), 4),
            "drive_delay_s": r(float(np.median(delay)), 5),
            "drive_leg_bandwidth_hz": [r(v, 4) for v in bw],
            "drive_leg_damping": [r(v, 4) for v in zeta],
            "drive_leg_delay_s": [r(v, 5) for v in delay],
            # the model is measured: no cautious gains before the tracking correction has learnt
            "lead_cautious_scale": [1.0, 1.0]}


# ---------------------------------------------------------------------------- TOML out
def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value) if not isinstance(value, float) or math.isfinite(value) else "nan"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_lines(table: dict, prefix: str) -> list[str]:
    scalars = [(k, v) for k, v in table.items() if not isinstance(v, dict)]
    tables = [(k, v) for k, v in table.items() if isinstance(v, dict)]
    lines = []
    if prefix and (scalars or not tables):
        lines.append(f"[{prefix}]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in scalars]
    if scalars:
        lines.append("")
    for k, v in tables:
        lines += _toml_lines(v, f"{prefix}.{k}" if prefix else k)
    return lines


def write_identified_config(path: Path, table: dict, header: str) -> None:
    """Write ``table`` as TOML to ``path`` atomically (temporary file + rename)."""
    text = "".join(f"# {line}\n" for line in header.splitlines()) + "\n" + \
        "\n".join(_toml_lines(table, "")) + "\n"
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.resolve().parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------- command
def _parse_legs(text: str) -> list[int]:
    try:
        if ".." in text:
            a, b = text.split("..", 1)
            legs = list(range(int(a), int(b) + 1))
        else:
            legs = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ExcitationError(f"--legs {text!r}: give a range like 1..6 or a list like 1,3,5") from None
    if not legs or len(set(legs)) != len(legs) or not all(1 <= v <= 6 for v in legs):
        raise ExcitationError(f"--legs {text!r}: legs are 1..6, each at most once")
    return legs


def add_identify_arguments(p: argparse.ArgumentParser) -> None:
    from hal.canbus import add_bus_arguments

    p.add_argument("--config", type=Path, metavar="F.toml",
                   help="configuration file (its settings are copied into --out)")
    add_bus_arguments(p)
    p.add_argument("--out", required=True, type=Path, metavar="FILE.toml",
                   help="configuration to write: --config's settings plus the identified [firmware] "
                        "drive_* keys (written atomically)")
    p.add_argument("--legs", default="1..6", metavar="1..6",
                   help="legs to identify: a range (1..6) or a list (1,3,5); default all")
    p.add_argument("--amplitude", type=float, default=ExcitationParams.amplitude_m, metavar="M",
                   help=f"chirp amplitude around neutral [m] (default {ExcitationParams.amplitude_m})")
    p.add_argument("--duration", type=float, default=ExcitationParams.duration_s, metavar="S",
                   help=f"chirp length per leg [s] (default {ExcitationParams.duration_s})")
    p.add_argument("--f-end", type=float, default=ExcitationParams.f_end_hz, metavar="HZ",
                   help=f"chirp end frequency [Hz] (default {ExcitationParams.f_end_hz})")
    p.add_argument("--hil", action="store_true",
                   help="identify the HIL's emulated drives ([hil.drive]) in-process instead of a bus")
    p.add_argument("--seed", type=int, default=None, help="with --hil: seed of the emulated IMU")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _print_fits(fits: dict[int, DriveFit], out=sys.stderr) -> None:
    print(f"{'leg':>3} {'bandwidth [Hz]':>15} {'damping':>8} {'delay [ms]':>11} {'residual':>9}", file=out)
    for leg, f in fits.items():
        print(f"{leg:>3} {f.bandwidth_hz:>9.3f}+-{f.bandwidth_std_hz:<5.3f} {f.damping:>8.3f} "
              f"{1e3 * f.delay_s:>11.2f} {100 * f.relative_residual:>8.2f}%", file=out)


def identify_command(args: argparse.Namespace) -> int:
    from firmware_py.app import Firmware, FirmwareConfig, run_fixed_rate

    from .config import ConfigError, config_from_dict, load_config, read_toml

    try:
        legs = _parse_legs(args.legs)
        excitation = ExcitationParams(amplitude_m=args.amplitude, duration_s=args.duration,
                                      f_end_hz=args.f_end)
        config = load_config(args.config)
        base_table = read_toml(args.config, "configuration") if args.config else {}
        out_dir = Path(args.out).resolve().parent
        if not out_dir.is_dir():
            raise ExcitationError(f"--out {args.out}: folder {out_dir} does not exist")
    except (ExcitationError, ConfigError) as exc:
        print(f"aac identify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    quiet = args.quiet
    try:
        if args.hil:
            if not quiet:
                print(f"aac identify: emulated drives (in-process HIL), legs {legs}", file=sys.stderr)
            runner = identify_in_hil(config, legs, excitation, seed=args.seed)
        else:
            from hal.canbus import BusOpenError, open_bus_from_args
            from hal.clock import MonotonicClock

            try:
                bus = open_bus_from_args(args, config=config.bus)
            except BusOpenError as exc:
                print(f"aac identify: {exc}", file=sys.stderr)
                return EXIT_BUS
            fw = None
            try:
                clock = MonotonicClock(0.0003)
                fw = Firmware(FirmwareConfig.from_config(config), bus, clock)
                runner = IdentifyRunner(fw, legs, excitation)
                runner.configure()
                if not quiet:
                    print(f"aac identify: bringing the drives up, then {runner.total_time_s():.0f} s "
                          f"of excitation (legs {legs})", file=sys.stderr)
                t_end = clock.now() + excitation.bringup_timeout_s + runner.total_time_s() + 5.0
                try:
                    run_fixed_rate(runner, clock, fw.dt_s,
                                   until=lambda _fw: runner.finished or clock.now() > t_end)
                except KeyboardInterrupt:
                    runner._fail("interrupted")
                    print("aac identify: interrupted; drives stopped, nothing written", file=sys.stderr)
                    return 130
                if not runner.finished:
                    runner._fail("the identification did not finish in time")
            finally:
                try:
                    if fw is not None:  # whatever happened: the drives end disabled
                        fw.actuators.disable()
                finally:
                    bus.shutdown()
    except ExcitationError as exc:
        print(f"aac identify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if runner.phase != "done":
        print(f"aac identify: failed: {runner.error}; nothing written", file=sys.stderr)
        return EXIT_BUS
    try:
        fits = runner.fit()
    except FitError as exc:
        print(f"aac identify: fit refused: {exc}; nothing written", file=sys.stderr)
        return EXIT_FIT_REFUSED
    if not quiet:
        _print_fits(fits)
    keys = fits_to_firmware_keys(fits, base=config.firmware)
    table = dict(base_table)
    table["firmware"] = {**dict(table.get("firmware", {})), **keys}
    header = (f"aac identify: legs {legs}, chirp {excitation.amplitude_m * 1e3:g} mm "
              f"{ExcitationParams.f_start_hz:g}-{excitation.f_end_hz:g} Hz over {excitation.duration_s:g} s\n" +
              "\n".join(f"leg {leg}: bandwidth {f.bandwidth_hz:.3f} Hz, damping {f.damping:.3f}, "
                        f"delay {1e3 * f.delay_s:.2f} ms, residual {100 * f.relative_residual:.2f} %"
                        for leg, f in fits.items()))
    try:
        config_from_dict(table)  # the file we write must load
    except ConfigError as exc:  # pragma: no cover - a bug in the keys
        print(f"aac identify: error: the result does not validate: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    write_identified_config(args.out, table, header)
    if not quiet:
        print(f"aac identify: wrote {args.out}", file=sys.stderr)
    return EXIT_OK
