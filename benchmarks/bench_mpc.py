"""Per-step solve time of the mpc planner (median, p99, max; microseconds) over whole runs.

Run on demand: ``python benchmarks/bench_mpc.py [--scenario S ...] [--config F.toml]``. The
planner runs closed loop with the platform limiter (ideal platform), as in ``aac simulate``;
the time is the planner's ``step`` alone (prediction, linearisation, QP update and OSQP solve).
Wall-clock on a shared machine: the tail includes scheduling noise, so run it on a quiet one;
the thread CPU time (``time.thread_time``) excludes the time the thread was not running.
The budget (issue 9): p99 <= 1 ms at 200 Hz. For the firmware's whole cycle in the timing
check's compute-alone mode: ``aac timing --rate 200 --duration 20 --simulated-clock --config F``
(or ``--planner mpc``).

A 3-D scenario (``turn``, ``lane-change``, ``slalom``, ``side-sill``, ``brake-in-turn``,
``turn:SEED``, ...) times the 6-DOF MPC (``mpc3d``, what ``--planner mpc`` runs there) the same
way in the 3-D ideal loop (:func:`tools.simulate3d.run_simulation3d`, its limiter and IK); the
3-D firmware's whole cycle with it: ``benchmarks/bench_firmware3d.py --planner mpc``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_py.planners import make_planner
from hil.vehicle import load_scenario
from tools.config import load_config
from tools.simulate import run_simulation


def time_steps(planner) -> tuple[list[float], list[float]]:
    """Wrap ``planner.step`` so that each call's wall-clock and thread CPU time [s] are appended
    to the two lists returned (the planner's step alone, wherever the loop runs it)."""
    times, cpu = [], []
    inner = planner.step

    def timed(u, state):
        started_cpu = time.thread_time()
        started = time.perf_counter()   # the wall clock inside the CPU clock's reads
        command = inner(u, state)
        elapsed = time.perf_counter() - started
        cpu.append(time.thread_time() - started_cpu)
        times.append(elapsed)
        return command

    planner.step = timed
    return times, cpu


def _row(scenario_name: str, times: list[float], cpu: list[float], d: dict) -> dict:
    us, cpu_us = np.asarray(times) * 1e6, np.asarray(cpu) * 1e6
    return {"scenario": scenario_name, "steps": len(us), "median": float(np.median(us)),
            "p99": float(np.percentile(us, 99)), "max": float(np.max(us)),
            "cpu_median": float(np.median(cpu_us)), "cpu_p99": float(np.percentile(cpu_us, 99)),
            "iterations_mean": d["mpc_iterations_mean"], "iterations_max": d["mpc_iterations_max"],
            "refreshes": d["mpc_refreshes"], "fallbacks": d["mpc_fallbacks"], "inaccurate": d["mpc_inaccurate"]}


def bench(scenario_name: str, cfg) -> dict:
    """The planar mpc in the ideal loop (:func:`tools.simulate.run_simulation`, its limiter)."""
    scenario = load_scenario(scenario_name, cfg.scenario)
    planner = make_planner("mpc", cfg.planner, cfg.model_params(), cfg.cost, cfg.platform.limits,
                           cfg.geometry(), cfg.platform.leg_rate_max_m_s)
    times, cpu = time_steps(planner)
    run_simulation(scenario, planner, cfg)
    return _row(scenario_name, times, cpu, planner.diagnostics())


def bench3d(scenario_name: str, cfg) -> dict:
    """:func:`bench` for the 6-DOF MPC on a 3-D scenario (the ideal 3-D loop)."""
    from hil.scenarios3d import load_scenario3d
    from tools.simulate3d import planner3d_from_config, run_simulation3d, settings_from_config

    settings = settings_from_config(cfg)
    planner = planner3d_from_config("mpc3d", cfg, settings)
    times, cpu = time_steps(planner)
    scenario = load_scenario3d(scenario_name, cfg.scenario.scenarios3d(), cfg.scenario)
    result = run_simulation3d(scenario, planner, settings)
    return {**_row(scenario_name, times, cpu, planner.diagnostics()), "mu_peak": result.metrics["mu_peak"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", help="scenario (repeatable; default horizontal and wave)")
    ap.add_argument("--config", help="configuration TOML")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    print("| scenario | steps | median [us] | p99 [us] | max [us] | thread CPU median / p99 [us] "
          "| OSQP iterations mean / max | matrix refreshes | fallbacks | capped solves |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    from hil.scenarios3d import is_scenario3d
    for name in args.scenario or ("horizontal", "wave"):
        r = bench3d(name, cfg) if is_scenario3d(name) else bench(name, cfg)
        print(f"| {r['scenario']} | {r['steps']} | {r['median']:.0f} | {r['p99']:.0f} | {r['max']:.0f} "
              f"| {r['cpu_median']:.0f} / {r['cpu_p99']:.0f} "
              f"| {r['iterations_mean']:.1f} / {r['iterations_max']} | {r['refreshes']} | {r['fallbacks']} "
              f"| {r['inaccurate']} |")


if __name__ == "__main__":
    main()
