"""The ``aac`` command line: one console script, a subcommand per job (each with --help).

Exit status: 0 success, 1 the job ran but failed a check it was asked to make, 2 bad input
(command line, configuration, scenario file), 3 a runtime failure (bus, solver, ...).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_RUNTIME = 0, 1, 2, 3

__all__ = ["main", "build_parser"]


def _scenario_help() -> str:
    return "horizontal, wave, or a trajectory CSV file (columns t,y1,z1,theta1[,vy1,vz1,omega1,ay1,az1,alpha1])"


def _add_common_run_args(p: argparse.ArgumentParser, default_planner: str) -> None:
    from firmware_py.planners import PLANNER_NAMES

    p.add_argument("--scenario", required=True, metavar="S", help=_scenario_help())
    p.add_argument("--planner", default=default_planner, choices=PLANNER_NAMES,
                   help=f"motion planner (default: {default_planner})")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created)")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="configuration file (default: built-in defaults)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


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


def cmd_identify(args) -> int:
    from .identify import identify_command

    return identify_command(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aac",
        description="Active acceleration compensation: a Stewart platform that keeps loose loads still on a moving AGV.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("simulate", help="run the model alone (ideal sensing and actuation)",
                       description="Run a planner against a scenario with ideal sensing and actuation; writes "
                                   "DIR/trajectory.csv, DIR/summary.json and DIR/plot.png.")
    _add_common_run_args(p, "washout")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("hil", help="run the firmware against emulated sensors and drives over CAN",
                       description="Hardware in the loop: the firmware against the emulated IMU and "
                                   "six CiA 402 drives on a python-can virtual bus; writes "
                                   "DIR/trajectory.csv, DIR/summary.json, DIR/bus.log (candump), "
                                   "DIR/plot.png and DIR/legs.png.")
    _add_common_run_args(p, "fmpa3")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed of the emulated sensor noise (default: hil.seed of the configuration)")
    p.add_argument("--realtime", action="store_true",
                   help="run on the monotonic clock with absolute deadlines (jitter is reported)")
    p.set_defaults(func=cmd_hil)

    p = sub.add_parser("faults", help="fault campaign: the HIL once per injected fault",
                       description="Run the HIL (horizontal, fmpa3) once without and once per fault "
                                   "(IMU stale/lost/implausible, drive faults, send failures, full bus, "
                                   "overrun, unknown/malformed frames, a flood), injected at t = 2 s; "
                                   "writes DIR/faults.md (the table) and DIR/faults.json.")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created)")
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="configuration file")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed of the emulated sensor noise (default: hil.seed of the configuration)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_faults)

    from bus.dbc import add_dbc_arguments, run_dbc

    p = sub.add_parser("dbc", help="write the DBC file generated from the message table",
                       description="Generate the DBC from bus/messages.py (the single source of truth); "
                                   "--check exits 1 when the file on disk is out of date.")
    add_dbc_arguments(p)
    p.set_defaults(func=run_dbc)

    p = sub.add_parser("reproduce", help="reproduce the paper's Figs. 9 and 10 and a results table",
                       description="Run every planner on the horizontal and wave scenarios (ideal sensing and "
                                   "actuation); writes DIR/figure9.png, DIR/figure10.png, DIR/results.md.")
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
                                   "fault ramps the legs to neutral and disables the drives. Exit "
                                   "status: 0 clean stop, 1 unexpected error, 2 bad configuration, "
                                   "3 bus could not be opened, 4 drives failed to come up / enable, "
                                   "5 stopped on a fault, 6 safe stop did not finish in time.")
    add_firmware_arguments(p)
    p.set_defaults(func=cmd_firmware)

    p = sub.add_parser("emulate", help="run the HIL emulators alone in real time on a CAN bus",
                       description="The emulated IMU, six CiA 402 drives, plant and vehicle "
                                   "scenario in real time on a CAN bus, for a firmware in another "
                                   "process (aac firmware). The motion starts hil.bringup_s after "
                                   "the firmware enabled the drives (or after --wait-enable). "
                                   "--out DIR writes what aac hil writes. Exit status: 0 scenario "
                                   "complete, 1 interrupted, 2 bad input, 3 bus could not be "
                                   "opened, 4 drives never enabled.")
    add_emulate_arguments(p)
    p.set_defaults(func=cmd_emulate)

    from .identify import add_identify_arguments

    p = sub.add_parser("identify", help="measure the leg drives' bandwidth, damping and delay",
                       description="At standstill, drive each leg with a small chirp around "
                                   "neutral (the others held), fit a second-order lag with "
                                   "transport delay to its TPDO1 feedback and write the "
                                   "[firmware] drive_* keys into --out (docs/IDENTIFY.md). Exit "
                                   "status: 0 written, 1 a fit refused, 2 bad input, 3 bus or "
                                   "drive failure.")
    add_identify_arguments(p)
    p.set_defaults(func=cmd_identify)

    from .timing import add_timing_arguments

    p = sub.add_parser("timing", help="check the firmware's timing budget (compute, jitter, bus, latency)",
                       description="Run the firmware against the HIL at --rate (real time, or "
                                   "--simulated-clock: compute only) and compare per-stage compute "
                                   "time, jitter, deadline misses, CPU load, CAN bus load and the "
                                   "end-to-end latency with a budget file; exit 1 when a line is "
                                   "over (named), 2 for a bad budget file. --report DIR writes "
                                   "DIR/timing.md, DIR/timing.json and DIR/timing.png.")
    add_timing_arguments(p)
    p.set_defaults(func=cmd_timing)
    return parser


def main(argv: list[str] | None = None) -> int:
    from firmware_py.planners import PlannerError
    from hil.vehicle import ScenarioError

    from .config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ScenarioError) as exc:
        print(f"aac {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PlannerError as exc:
        print(f"aac {args.command}: planner failed: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        print(f"aac {args.command}: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
