"""Per-step cost of the online planners over whole runs (median, p99, worst, in microseconds).

Run on demand: ``python benchmarks/bench_planners.py``. Wall-clock on a shared machine: the worst
case includes scheduling noise; the FMPA's work per step is bounded by its evaluation cap.
"""
from __future__ import annotations

import numpy as np

from bench_mpc import time_steps   # this folder's (scripts run from here)
from firmware_py.planners import make_planner
from hil.vehicle import load_scenario
from tools.config import load_config
from tools.simulate import run_simulation


def main() -> None:
    cfg = load_config()
    print("| scenario | planner | steps | median [us] | p99 [us] | max [us] | evaluations of L (max) |")
    print("|---|---|---|---|---|---|---|")
    for scenario_name in ("horizontal", "wave"):
        scenario = load_scenario(scenario_name, cfg.scenario)
        for name in ("fmpa", "pendulum", "fmpa3", "washout"):
            planner = make_planner(name, cfg.planner, cfg.model_params(), cfg.cost, cfg.platform.limits)
            times, _ = time_steps(planner)
            run_simulation(scenario, planner, cfg)   # the ideal loop, as aac simulate runs it
            costs = np.asarray(times) * 1e6
            evals = planner.diagnostics().get("fmpa_evaluations_max", "-")
            print(f"| {scenario_name} | {name} | {costs.size} | {np.median(costs):.0f} | {np.percentile(costs, 99):.0f} | "
                  f"{costs.max():.0f} | {evals} |")


if __name__ == "__main__":
    main()
