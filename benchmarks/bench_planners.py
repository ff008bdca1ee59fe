"""Per-step cost of the online planners over whole runs (median, p99, worst, in microseconds).

Run on demand: ``python benchmarks/bench_planners.py``. Wall-clock on a shared machine: the worst
case includes scheduling noise; the FMPA's work per step is bounded by its evaluation cap.
"""
from __future__ import annotations

import time

import numpy as np

from firmware_py.planners import make_planner
from firmware_py.platform import LegChecker, PlatformLimiter
from hil.vehicle import load_scenario
from tools.config import load_config
from tools.simulate import vehicle_inputs


def main() -> None:
    cfg = load_config()
    print("| scenario | planner | steps | median [us] | p99 [us] | max [us] | evaluations of L (max) |")
    print("|---|---|---|---|---|---|---|")
    for scenario_name in ("horizontal", "wave"):
        scenario = load_scenario(scenario_name, cfg.scenario)
        dt = cfg.simulation.dt_s
        t = np.arange(0.0, scenario.duration_s + 1e-9, dt)
        series = vehicle_inputs(scenario.sample(t), t, cfg)
        for name in ("fmpa", "pendulum", "fmpa3", "washout"):
            planner = make_planner(name, cfg.planner, cfg.model_params(), cfg.cost, cfg.platform.limits)
            limiter = PlatformLimiter(cfg.platform.limits, LegChecker(cfg.geometry(), 0.5), planner.translates)
            planner.reset(dt)
            costs = np.empty(len(t))
            for k in range(len(t)):
                u = series.at(k)
                started = time.perf_counter()
                command = planner.step(u, limiter.state)
                costs[k] = (time.perf_counter() - started) * 1e6
                limiter.step(command, dt)
            evals = planner.diagnostics().get("fmpa_evaluations_max", "-")
            print(f"| {scenario_name} | {name} | {len(t)} | {np.median(costs):.0f} | {np.percentile(costs, 99):.0f} | "
                  f"{costs.max():.0f} | {evals} |")


if __name__ == "__main__":
    main()
