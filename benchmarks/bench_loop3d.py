"""The 3-D control loop's compute budget (issue 11, item 8: p99 <= 1 ms per cycle at 200 Hz).

Run on demand: ``python benchmarks/bench_loop3d.py [--array] [--scenario NAME ...]``.

One cycle is what the firmware computes between an IMU sample and the drives' set-points on the
3-D path: the 6-DOF planner's step, the 6-DOF limiter's step (box bounds, tilt cone, the leg
check through the full inverse kinematics at the next pose and at the braking pose) and the
6-DOF inverse kinematics of the limited reference (leg lengths, rates and accelerations for the
drives). Sensing is ideal (:mod:`tools.simulate3d`'s inputs). Per planner and scenario the table
gives p50 / p99 / max of the cycle in thread CPU time (what the loop itself spends: a shared
machine's other processes do not count) and p50 / p99 in wall-clock time (``time.perf_counter``,
which does include them). ``--array`` times the array forms (Platform3DLimiter with LegChecker3D,
kinematics.inverse_kinematics / jacobian / leg_second_order_term) instead of the scalar fast
paths, for comparison.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_py import kinematics as kin
from firmware_py.model3d import specific_force_vehicle3, vehicle_body_rates
from firmware_py.planners3d import VehicleInput3D, make_planner3d
from firmware_py.platform3d import LegChecker3D, Platform3DLimiter, ScalarLegChecker3D, ScalarPlatform3DLimiter
from hil.scenarios3d import load_scenario3d
from tools.simulate3d import Simulation3DSettings


def cycle_times(scenario_name: str, planner_name: str, array: bool = False, repeats: int = 1):
    """(thread CPU [us], wall [us]) per cycle over ``repeats`` runs of the scenario."""
    s = Simulation3DSettings()
    scenario = load_scenario3d(scenario_name)
    t = scenario.t_start_s + s.dt_s * np.arange(int(scenario.duration_s / s.dt_s) + 1)
    vehicle = scenario.sample(t)
    f = specific_force_vehicle3(vehicle, np.zeros(3), s.model)
    w, a = vehicle_body_rates(vehicle)
    inputs = [VehicleInput3D(float(t[k]), f[k], w[k], a[k]) for k in range(t.size)]
    geometry = kin.StewartGeometry.from_params(s.geometry)
    neutral = np.array([0.0, 0.0, geometry.h0_m, 0.0, 0.0, 0.0])
    fast_kin = kin.LegKinematics6(geometry)
    cpu, wall = [], []
    for _ in range(repeats):
        planner = make_planner3d(planner_name, s.model, s.limits)
        planner.reset(s.dt_s)
        if array:
            limiter = Platform3DLimiter(s.limits, LegChecker3D(geometry, s.leg_rate_max_m_s, s.limits.leg_margin_m))
        else:
            limiter = ScalarPlatform3DLimiter(s.limits, ScalarLegChecker3D(geometry, s.leg_rate_max_m_s,
                                                                           s.limits.leg_margin_m))
        for u in inputs:
            c0, w0 = time.thread_time(), time.perf_counter()
            ref = limiter.step(planner.step(u, limiter.state), s.dt_s)
            if array:
                pose = ref.q + neutral
                jac = kin.jacobian(geometry, pose)
                legs = (kin.inverse_kinematics(geometry, pose), jac @ ref.qd,
                        jac @ ref.qdd + kin.leg_second_order_term(geometry, pose, ref.qd))
            else:
                legs = fast_kin.motion(ref.q.tolist(), ref.qd.tolist(), ref.qdd.tolist())
            c1, w1 = time.thread_time(), time.perf_counter()
            cpu.append((c1 - c0) * 1e6)
            wall.append((w1 - w0) * 1e6)
        assert len(legs[2]) == 6
    return np.array(cpu), np.array(wall)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--array", action="store_true", help="time the array forms instead of the scalar paths")
    parser.add_argument("--scenario", nargs="*", default=["turn", "side-sill"])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    form = "array forms" if args.array else "scalar fast paths"
    print(f"3-D loop per cycle ({form}): planner + limiter (legs through the 6-DOF IK) + the reference's IK")
    print("| scenario | planner | cycles | CPU p50 [us] | CPU p99 [us] | CPU max [us] | wall p50 [us] | wall p99 [us] |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in args.scenario:
        for planner in ("washout", "fmpa3d"):
            cpu, wall = cycle_times(scenario, planner, args.array, args.repeats)
            print(f"| {scenario} | {planner} | {cpu.size} | {np.median(cpu):.0f} | {np.percentile(cpu, 99):.0f} | "
                  f"{cpu.max():.0f} | {np.median(wall):.0f} | {np.percentile(wall, 99):.0f} |", flush=True)


if __name__ == "__main__":
    main()
