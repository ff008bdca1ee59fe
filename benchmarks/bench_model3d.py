"""3-D compensation, on demand: ``python benchmarks/bench_model3d.py [--quick]``.

1. The cost of one call of the 3-D object model: the scalar vehicle form (the hot path) against
   the array form on one instant and per instant of a batched run (median of repeated timings,
   microseconds of process CPU time).
2. The per-step cost of the 6-DOF planners and of the 6-DOF limiter over the turn (median, p99;
   thread CPU time); the whole loop's budget is benchmarks/bench_loop3d.py.
3. The ideal figures of every built-in 3-D scenario (and the planar ones lifted to 6-DOF):
   mu_peak unactuated / washout / fmpa3d, with the tilt and stroke peaks (docs/PHYSICS3D.md).
"""
from __future__ import annotations

import math
import sys
import time
import timeit

import numpy as np

from firmware_py.model3d import (Motion6, Object3DParams, contact_vehicle3, contact_vehicle3_scalar_fn,
                                 specific_force_vehicle3, vehicle_body_rates)
from firmware_py.planners3d import VehicleInput3D, make_planner3d
from firmware_py.platform3d import ScalarLegChecker3D, ScalarPlatform3DLimiter
from firmware_py.kinematics import StewartGeometry
from hil.scenarios3d import SCENARIO3D_NAMES, load_scenario3d
from tools.simulate3d import Simulation3DSettings, run_simulation3d


def _median_us(fn, number: int, repeat: int = 7) -> float:
    """Median over ``repeat`` timings of ``number`` calls, in process CPU time (the neighbours'
    time slices on a shared machine do not count) [us per call]."""
    return float(np.median(timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)) / number * 1e6)


def model_cost() -> None:
    p = Object3DParams()
    rng = np.random.default_rng(0)
    vehicle = Motion6(rng.normal(size=(1000, 6)), rng.normal(size=(1000, 6)), rng.normal(size=(1000, 6)))
    platform = Motion6(0.05 * rng.normal(size=(1000, 6)), rng.normal(size=(1000, 6)), rng.normal(size=(1000, 6)))
    f = specific_force_vehicle3(vehicle, np.zeros(3), p)
    w, a = vehicle_body_rates(vehicle)
    fn = contact_vehicle3_scalar_fn(p)
    args = (tuple(f[0]), tuple(w[0]), tuple(a[0]), tuple(platform.q[0]), tuple(platform.qd[0]), tuple(platform.qdd[0]))
    one = platform.at(0)
    r0 = np.zeros(3)
    print("| form | per call [us] |")
    print("|---|---|")
    print(f"| scalar vehicle form, one instant (contact_vehicle3_scalar_fn) | {_median_us(lambda: fn(*args), 20000):.1f} |")
    print(f"| array vehicle form, one instant | {_median_us(lambda: contact_vehicle3(f[0], w[0], a[0], r0, one, p), 500):.1f} |")
    print(f"| array vehicle form, per instant of 1000 | "
          f"{_median_us(lambda: contact_vehicle3(f, w, a, r0, platform, p), 20) / 1000:.2f} |")


def step_cost() -> None:
    s = Simulation3DSettings()
    scenario = load_scenario3d("turn")
    t = np.arange(0.0, scenario.duration_s, s.dt_s)
    vehicle = scenario.sample(t)
    f = specific_force_vehicle3(vehicle, np.zeros(3), s.model)
    w, a = vehicle_body_rates(vehicle)
    print("\n| stage (turn, 200 Hz) | median [us] | p99 [us] |")
    print("|---|---|---|")
    for name in ("washout", "fmpa3d"):
        planner = make_planner3d(name, s.model, s.limits)
        planner.reset(s.dt_s)
        limiter = ScalarPlatform3DLimiter(s.limits, ScalarLegChecker3D(StewartGeometry.from_params(s.geometry),
                                                                       s.leg_rate_max_m_s, s.limits.leg_margin_m))
        plan_us, limit_us = [], []
        for k in range(t.size):
            u = VehicleInput3D(float(t[k]), f[k], w[k], a[k])
            t0 = time.thread_time()
            cmd = planner.step(u, limiter.state)
            t1 = time.thread_time()
            limiter.step(cmd, s.dt_s)
            t2 = time.thread_time()
            plan_us.append((t1 - t0) * 1e6)
            limit_us.append((t2 - t1) * 1e6)
        print(f"| planner {name} | {np.median(plan_us):.0f} | {np.percentile(plan_us, 99):.0f} |")
    print(f"| 6-DOF limiter, scalar (legs through the 6-DOF IK) | {np.median(limit_us):.0f} | {np.percentile(limit_us, 99):.0f} |")


def scenario_table(names) -> None:
    s = Simulation3DSettings()
    print("\n| scenario | unactuated | washout | fmpa3d | fmpa3d tilt peak [deg] | fmpa3d stroke peak [cm] |")
    print("|---|---|---|---|---|---|")
    for name in names:
        scenario = load_scenario3d(name)
        m = {p: run_simulation3d(scenario, make_planner3d(p, s.model, s.limits), s).metrics
             for p in ("unactuated", "washout", "fmpa3d")}
        print(f"| {name} | {m['unactuated']['mu_peak']:.4f} | {m['washout']['mu_peak']:.4f} | "
              f"{m['fmpa3d']['mu_peak']:.4f} | {math.degrees(m['fmpa3d']['tilt_peak_rad']):.1f} | "
              f"{m['fmpa3d']['stroke_peak_m'] * 100:.1f} |", flush=True)


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    model_cost()
    step_cost()
    scenario_table(("turn",) if quick else SCENARIO3D_NAMES + ("horizontal", "wave"))
