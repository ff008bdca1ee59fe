"""The ``aac`` command line: one console script, a subcommand per job (each with --help).

Exit statuses: one table for every command, :mod:`tools.exit_codes` (0 success, 1 a check failed,
2 bad input, 3 runtime failure, 4..7 the firmware's drive outcomes, 70 internal error, 130
interrupted); each command's --help lists its own. Output folders (``--out``, ``--report``) are
checked before any work starts (:func:`tools.report.check_output_dir`).
"""
from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    # before numpy is imported: one BLAS thread (unless set). The loops multiply 4x4..6x6
    # matrices; a threaded BLAS on a loaded 2-core machine took 16 ms per 4x4 expm (the drive
    # model's, 38 us on one thread) and starved aac emulate's real-time loop.
    os.environ.setdefault(_var, "1")

from .exit_codes import (EXIT_BAD_INPUT, EXIT_CHECK_FAILED, EXIT_DRIVES_DOWN, EXIT_FAULT,
                         EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, EXIT_REFUSED_ENABLE,
                         EXIT_RUNTIME, EXIT_STOP_TIMEOUT, epilog)

__all__ = ["main", "build_parser", "nonnegative_int"]

_RUN_CODES = (EXIT_OK, EXIT_BAD_INPUT, EXIT_RUNTIME, EXIT_INTERNAL, EXIT_INTERRUPTED)


class _Formatter(argparse.HelpFormatter):
    """Wraps descriptions as usual; keeps the line breaks of texts that have them (epilogs)."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    return value


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("aac-stewart")
    except PackageNotFoundError:  # pragma: no cover - running from a tree that is not installed
        return "unknown (not installed)"


def _scenario_help() -> str:
    return ("horizontal, wave, a generated family FAMILY:SEED (rough, sill, vibration, accel, ramp; "
            "e.g. rough:7; parameters in [scenario.FAMILY]), or a trajectory CSV file "
            "(columns t,y1,z1,theta1[,vy1,vz1,omega1,ay1,az1,alpha1])")


_SCENARIO3D_HELP = ("; 3-D (6-DOF model, docs/PHYSICS3D.md): turn, lane-change, slalom, side-sill, "
                    "brake-in-turn (parameters in [scenario.NAME]) or a CSV file with the columns "
                    "t,x1,y1,z1,rx1,ry1,rz1[,vx1..vrz1,ax1..arz1]")
_PLANNER3D_HELP = ("; on a 3-D scenario: unactuated, washout (its 3-D form), fmpa3 or fmpa3d (the 6-DOF "
                   "FMPA, [planner.fmpa3d]), mpc (the 6-DOF MPC mpc3d, [planner.mpc3d]); the other "
                   "planners have no 3-D form (exit 2); fmpa3d "
                   "on a planar scenario runs it in 3-D")


def _add_common_run_args(p: argparse.ArgumentParser, default_planner: str, three_d: bool = False) -> None:
    from firmware_py.planners import PLANNER_NAMES

    p.add_argument("--scenario", required=True, metavar="S",
                   help=_scenario_help() + (_SCENARIO3D_HELP if three_d else ""))
    p.add_argument("--planner", default=default_planner,
                   choices=PLANNER_NAMES + (("fmpa3d",) if three_d else ()),
                   help=f"motion planner (default: {default_planner})" + (_PLANNER3D_HELP if three_d else ""))
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created)")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="configuration file (default: built-in defaults)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _check_outputs(args) -> None:
    """Fail fast (exit 2) on an output path that cannot be written, before any work."""
    from .report import check_output_dir, check_output_file

    if args.command == "dbc":
        if not args.check:
            check_output_file(args.out, "--out")
        return
    for dest, option in (("out", "--out"), ("report", "--report")):
        value = getattr(args, dest, None)
        if value is not None:
            check_output_dir(value, option)


def cmd_simulate(args) -> int:
    from .config import load_config
    from .runs import simulate_command

    config = load_config(args.config)
    return simulate_command(args.scenario, args.planner, args.out, config, quiet=args.quiet)


def cmd_reproduce(args) -> int:
    from .config import load_config
    from .reproduce import reproduce

    reproduce(args.out, load_config(args.config), quiet=args.quiet)
    if not args.quiet:
        print(f"wrote {args.out}/figure9.png, figure10.png, results.md", file=sys.stderr)
    return EXIT_OK


def cmd_hil(args) -> int:
    from .config import load_config
    from .hil import hil_command

    config = load_config(args.config)
    return hil_command(args.scenario, args.planner, args.out, config, seed=args.seed,
                       realtime=args.realtime, quiet=args.quiet)


def cmd_timing(args) -> int:
    from .timing import timing_command

    return timing_command(args)


def cmd_firmware(args) -> int:
    from .firmware_cmd import firmware_command

    return firmware_command(args)


def cmd_emulate(args) -> int:
    from .emulate_cmd import emulate_command

    return emulate_command(args)


def cmd_faults(args) -> int:
    from .config import load_config
    from .faults import faults_command

    return faults_command(args.out, load_config(args.config), seed=args.seed, quiet=args.quiet)


def cmd_campaign(args) -> int:
    from .campaign import campaign_command

    return campaign_command(args)


def cmd_identify(args) -> int:
    from .identify import identify_command

    return identify_command(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aac", formatter_class=_Formatter,
        description="Active acceleration compensation: a Stewart platform that keeps loose loads still on a moving AGV.",
        epilog=epilog(EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_RUNTIME, EXIT_DRIVES_DOWN,
                      EXIT_FAULT, EXIT_STOP_TIMEOUT, EXIT_REFUSED_ENABLE, EXIT_INTERNAL,
                      EXIT_INTERRUPTED) + "\n(each command's --help lists the statuses it returns)",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    run_epilog = epilog(*_RUN_CODES)

    p = sub.add_parser("simulate", help="run the model alone (ideal sensing and actuation)",
                       description="Run a planner against a scenario with ideal sensing and actuation; writes "
                                   "DIR/trajectory.csv, DIR/summary.json and DIR/plot.png.",
                       epilog=run_epilog, formatter_class=_Formatter)
    _add_common_run_args(p, "washout", three_d=True)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("hil", help="run the firmware against emulated sensors and drives over CAN",
                       description="Hardware in the loop: the firmware against the emulated IMU and "
                                   "six CiA 402 drives on a python-can virtual bus; writes "
                                   "DIR/trajectory.csv, DIR/summary.json, DIR/bus.log (candump), "
                                   "DIR/plot.png and DIR/legs.png.",
                       epilog=run_epilog, formatter_class=_Formatter)
    _add_common_run_args(p, "fmpa3", three_d=True)   # 3-D: the 6-DOF firmware (docs/HIL3D.md)
    p.add_argument("--seed", type=nonnegative_int, default=None, metavar="N",
                   help="seed of the emulated sensor noise (default: hil.seed of the configuration)")
    p.add_argument("--realtime", action="store_true",
                   help="run on the monotonic clock with absolute deadlines (jitter is reported)")
    p.set_defaults(func=cmd_hil)

    p = sub.add_parser("faults", help="fault campaign: the HIL once per injected fault",
                       description="Run the HIL (horizontal, fmpa3) once without and once per fault "
                                   "(IMU stale/lost/implausible, drive faults, send failures, full bus, "
                                   "overrun, unknown/malformed frames, a flood), injected at t = 2 s; "
                                   "writes DIR/faults.md (the table) and DIR/faults.json.",
                       epilog=run_epilog, formatter_class=_Formatter)
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created)")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="configuration file")
    p.add_argument("--seed", type=nonnegative_int, default=None, metavar="N",
                   help="seed of the emulated sensor noise (default: hil.seed of the configuration)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_faults)

    from .campaign import add_campaign_arguments

    p = sub.add_parser("campaign", help="many HIL runs over floors, seeds and hardware (local cores or Dask)",
                       description="aac campaign SPEC.toml --out DIR [--workers N] [--scheduler tcp://HOST:PORT] "
                                   "[--resume] [--quiet]: every run of the spec (factors x scenarios x "
                                   "seeds x planners, each paired with its baseline) through the HIL of "
                                   "aac hil; writes DIR/runs.parquet, DIR/runs.csv, DIR/configs/, "
                                   "DIR/report.md and figures. aac campaign report DIR rebuilds the "
                                   "report. Format: docs/CAMPAIGNS.md. Exit status: 0 done, 2 bad spec "
                                   "or folder, 3 scheduler unreachable, 130 interrupted (finished runs kept).",
                       epilog=epilog(EXIT_OK, EXIT_BAD_INPUT, EXIT_RUNTIME, EXIT_INTERNAL, EXIT_INTERRUPTED, notes={
                           EXIT_RUNTIME: "the Dask scheduler is unreachable",
                           EXIT_INTERRUPTED: "interrupted by SIGINT; finished runs are kept (--resume)"}),
                       formatter_class=_Formatter)
    add_campaign_arguments(p)
    p.set_defaults(func=cmd_campaign)

    from bus.dbc import add_dbc_arguments, run_dbc

    p = sub.add_parser("dbc", help="write the DBC file generated from the message table",
                       description="Generate the DBC from bus/messages.py (the single source of truth); "
                                   "--check exits 1 when the file on disk is out of date.",
                       epilog=epilog(EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL,
                                     notes={EXIT_CHECK_FAILED: "--check: the file is missing or "
                                                               "out of date"}),
                       formatter_class=_Formatter)
    add_dbc_arguments(p)
    p.set_defaults(func=run_dbc)

    p = sub.add_parser("reproduce", help="reproduce the paper's Figs. 9 and 10 and a results table",
                       description="Run every planner on the horizontal and wave scenarios (ideal sensing and "
                                   "actuation); writes DIR/figure9.png, DIR/figure10.png, DIR/results.md.",
                       epilog=run_epilog, formatter_class=_Formatter)
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created)")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="configuration file")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_reproduce)

    from .emulate_cmd import add_emulate_arguments
    from .firmware_cmd import add_firmware_arguments

    p = sub.add_parser("firmware", help="run the firmware alone in real time on a CAN bus (onboard)",
                       description="The compensation firmware on a CAN bus chosen as python-can's "
                                   "tools choose it (-i/-c/-b, the config's [bus], can.conf, "
                                   "CAN_INTERFACE / CAN_CHANNEL): brings the drives up, runs at "
                                   "firmware.rate_hz, and on SIGINT / SIGTERM, --duration or a "
                                   "fault ramps the legs to neutral and disables the drives.",
                       epilog=epilog(EXIT_OK, EXIT_BAD_INPUT, EXIT_RUNTIME, EXIT_DRIVES_DOWN,
                                     EXIT_FAULT, EXIT_STOP_TIMEOUT, EXIT_REFUSED_ENABLE,
                                     EXIT_INTERNAL, notes={
                                         EXIT_OK: "clean stop: SIGINT / SIGTERM or --duration; "
                                                  "legs at neutral, drives disabled",
                                         EXIT_RUNTIME: "the CAN bus could not be opened (the "
                                                       "message names interface and channel)",
                                         EXIT_INTERNAL: "internal error (traceback logged); "
                                                        "drives disabled"}),
                       formatter_class=_Formatter)
    add_firmware_arguments(p)
    p.set_defaults(func=cmd_firmware)

    p = sub.add_parser("emulate", help="run the HIL emulators alone in real time on a CAN bus",
                       description="The emulated IMU, six CiA 402 drives, plant and vehicle "
                                   "scenario in real time on a CAN bus, for a firmware in another "
                                   "process (aac firmware). The motion starts hil.bringup_s after "
                                   "the firmware enabled the drives (or after --wait-enable). "
                                   "--out DIR writes what aac hil writes.",
                       epilog=epilog(EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_RUNTIME,
                                     EXIT_DRIVES_DOWN, EXIT_INTERNAL, notes={
                                         EXIT_OK: "scenario complete",
                                         EXIT_CHECK_FAILED: "stopped by SIGINT / SIGTERM before "
                                                            "the scenario completed (the rows so "
                                                            "far are written)",
                                         EXIT_RUNTIME: "the CAN bus could not be opened",
                                         EXIT_DRIVES_DOWN: "the drives were never enabled "
                                                           "(outputs still written)"}),
                       formatter_class=_Formatter)
    add_emulate_arguments(p)
    p.set_defaults(func=cmd_emulate)

    from .identify import add_identify_arguments

    p = sub.add_parser("identify", help="measure the leg drives' bandwidth, damping and delay",
                       description="At standstill, drive each leg with a small chirp around "
                                   "neutral (the others held), fit a second-order lag with "
                                   "transport delay to its TPDO1 feedback and write the "
                                   "[firmware] drive_* keys into --out (docs/IDENTIFY.md).",
                       epilog=epilog(EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_RUNTIME,
                                     EXIT_INTERNAL, notes={
                                         EXIT_OK: "every leg fitted; --out written",
                                         EXIT_CHECK_FAILED: "a fit was refused (poor residual, a "
                                                            "value on its bound): nothing written",
                                         EXIT_RUNTIME: "the bus could not be opened, or a drive "
                                                       "failed during the identification"}),
                       formatter_class=_Formatter)
    add_identify_arguments(p)
    p.set_defaults(func=cmd_identify)

    from .timing import add_timing_arguments

    p = sub.add_parser("timing", help="check the firmware's timing budget (compute, jitter, bus, latency)",
                       description="Run the firmware against the HIL at --rate (real time, or "
                                   "--simulated-clock: compute only) and compare per-stage compute "
                                   "time, jitter, deadline misses, CPU load, CAN bus load and the "
                                   "end-to-end latency with a budget file. --report DIR writes "
                                   "DIR/timing.md, DIR/timing.json and DIR/timing.png.",
                       epilog=epilog(EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_RUNTIME,
                                     EXIT_INTERNAL, EXIT_INTERRUPTED, notes={
                                         EXIT_CHECK_FAILED: "over budget (each line over is "
                                                            "named on stderr)",
                                         EXIT_BAD_INPUT: "bad option, configuration or budget "
                                                         "file (the key named), --report not "
                                                         "writable"}),
                       formatter_class=_Formatter)
    add_timing_arguments(p)
    p.set_defaults(func=cmd_timing)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit status (:mod:`tools.exit_codes`). Anything not foreseen
    is an internal error: one short line, then the traceback, on stderr, status 70."""
    from firmware_py.planners import PlannerError
    from hal.canbus import BusOpenError
    from hil.vehicle import ScenarioError

    from .config import ConfigError
    from .report import OutputPathError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _check_outputs(args)
        return int(args.func(args) or 0)
    except (ConfigError, ScenarioError, OutputPathError) as exc:
        print(f"aac {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PlannerError as exc:
        print(f"aac {args.command}: planner failed: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except BusOpenError as exc:
        print(f"aac {args.command}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        print(f"aac {args.command}: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - a bug: say so plainly, with the traceback
        print(f"aac {args.command}: internal error: {type(exc).__name__}: {exc} (a bug; the "
              "traceback follows)", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
