"""The whole 3-D firmware cycle's compute (issue 11, item 8: p99 <= 1 ms per cycle at 200 Hz).

A script, not a test: ``.venv/bin/python benchmarks/bench_firmware3d.py [--scenario S ...]
[--planner P ...] [--seed N]`` runs the 3-D HIL on the simulated clock (``aac hil``'s run, the
default configuration) and times every ``Firmware.cycle()`` call in thread CPU time
(``time.thread_time``: what the firmware itself spends; a shared machine's other processes do
not count) and wall time: the bus decode, the 6-axis estimator (``VehicleMotionEstimator3D``),
the 6-DOF planner and limiter, the legs' kinematics, the output stage and the encode. The table
gives p50 / p99 / max over the cycles while tracking (mode ``track``) and p99 over all cycles
(bring-up, hold, stop included). ``benchmarks/bench_loop3d.py`` times planner + limiter + IK alone.

Figures depend on the machine and its load: they are reported, never asserted. One BLAS thread.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.harness import default_firmware_factory, run_hil  # noqa: E402
from tools.config import Config  # noqa: E402
from tools.hil import load_hil_scenario  # noqa: E402


def cycle_times(scenario_spec: str, planner_name: str, seed: int = 0):
    """(thread CPU [us], wall [us], tracking mask) per firmware cycle of one 3-D HIL run."""
    cpu, wall, tracking = [], [], []

    def factory(config, name, bus, clock):
        firmware = default_firmware_factory(config, name, bus, clock)
        inner = firmware.cycle

        def timed_cycle():
            c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
            report = inner()
            c1, w1 = time.thread_time_ns(), time.perf_counter_ns()
            cpu.append((c1 - c0) * 1e-3)
            wall.append((w1 - w0) * 1e-3)
            tracking.append(report.mode == "track")
            return report

        firmware.cycle = timed_cycle
        return firmware

    config = Config()
    scenario = load_hil_scenario(scenario_spec, config, planner_name)
    result = run_hil(scenario, planner_name, config, seed=seed, firmware_factory=factory)
    return np.array(cpu), np.array(wall), np.array(tracking, dtype=bool), result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", nargs="*", default=["turn", "side-sill"])
    parser.add_argument("--planner", nargs="*", default=["fmpa3d", "washout"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print("3-D firmware, whole cycle() while tracking (thread CPU and wall time, microseconds)")
    print("| scenario | planner | cycles | CPU p50 | CPU p99 | CPU max | wall p50 | wall p99 | all cycles CPU p99 | mu_peak |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scenario in args.scenario:
        for planner in args.planner:
            cpu, wall, tracking, result = cycle_times(scenario, planner, args.seed)
            c, w = cpu[tracking], wall[tracking]
            print(f"| {scenario} | {planner} | {c.size} | {np.percentile(c, 50):.0f} | {np.percentile(c, 99):.0f} | "
                  f"{c.max():.0f} | {np.percentile(w, 50):.0f} | {np.percentile(w, 99):.0f} | "
                  f"{np.percentile(cpu, 99):.0f} | {result.metrics['mu_peak']:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
