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
