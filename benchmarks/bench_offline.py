"""Solve times and scores of the offline planners (OCA, GMA sine/poly) with default parameters.

A script, not a test: ``.venv/bin/python benchmarks/bench_offline.py [--repeat N]`` prints one row per
planner and scenario: wall-clock time of ``prepare`` (the offline solve; best and median of N runs),
solver iterations, and mu_peak / mu_rms of the simulated run (``aac simulate`` semantics).
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_py.planners import make_planner  # noqa: E402
from hil.vehicle import HorizontalScenario, WaveScenario  # noqa: E402
from tools.config import Config  # noqa: E402
from tools.simulate import run_simulation  # noqa: E402

PLANNERS = ("unactuated", "oca", "gma-sine", "gma-poly")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="solves per planner and scenario (default 3)")
    args = parser.parse_args(argv)
    cfg = Config()
    print(f"{'scenario':<11}{'planner':<11}{'solve best [s]':>15}{'median [s]':>12}{'iter':>6}"
          f"{'mu_peak':>10}{'mu_rms':>10}  limits ok")
    for scenario in (HorizontalScenario(cfg.scenario.horizontal), WaveScenario(cfg.scenario.wave)):
        for name in PLANNERS:
            times, result = [], None
            for _ in range(max(1, args.repeat) if name != "unactuated" else 1):
                planner = make_planner(name, cfg.planner, cfg.model_params(), cfg.cost, cfg.platform.limits)
                result = run_simulation(scenario, planner, cfg)
                times.append(result.diagnostics.get("offline_solve_s", 0.0))
            d, m = result.diagnostics, result.metrics
            iters = d.get("newton_iterations", d.get("iterations", 0))
            ok = not m["limits_exceeded"] and d["limiter_clamped_steps"] == 0 and d["limiter_leg_interventions"] == 0
            print(f"{scenario.name:<11}{name:<11}{min(times):>15.3f}{statistics.median(times):>12.3f}{iters:>6}"
                  f"{m['mu_peak']:>10.4f}{m['mu_rms']:>10.4f}  {ok}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
