"""HIL speed and the firmware's per-cycle compute per stage.

A script, not a test: ``.venv/bin/python benchmarks/bench_hil.py [--planner P] [--duration S]``
runs the wave scenario (default 20 s) at 200 Hz through the HIL on the simulated clock and prints

- the HIL's speed in multiples of real time (simulated time / wall time, world + firmware), the
  same per CPU second (``time.process_time``: the figure to compare on a shared, loaded machine),
  and the firmware's share of the wall time;
- the firmware's compute per cycle per stage (median, p99, max in microseconds), from its own
  ``stage_times()`` (plus the harness's wall-clock measure of the whole ``cycle()`` call).

Figures depend on the machine and its load (docs/CONTRACTS.md): they are reported, never asserted.
One BLAS thread (as the campaign's workers run): the figures are for one core.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.harness import HilParams, run_hil  # noqa: E402
from hil.vehicle import WaveParams, load_scenario  # noqa: E402
from tools.config import Config  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", default="fmpa3", help="planner the firmware runs (default fmpa3)")
    parser.add_argument("--duration", type=float, default=20.0, help="wave run length [s] (default 20)")
    parser.add_argument("--rate", type=float, default=200.0, help="control rate [Hz] (default 200)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    base = Config()
    cfg = dataclasses.replace(
        base,
        scenario=dataclasses.replace(base.scenario, wave=dataclasses.replace(WaveParams(), duration_s=args.duration)),
        hil=HilParams(control_rate_hz=args.rate))
    scenario = load_scenario("wave", cfg.scenario)
    cpu0 = time.process_time()
    result = run_hil(scenario, args.planner, cfg, seed=args.seed)
    cpu_s = time.process_time() - cpu0
    timing = result.timing
    fw_total_s = timing["firmware_wall_s"]
    print(f"HIL wave {args.duration:g} s at {args.rate:g} Hz, planner {args.planner}: "
          f"{timing['hil_time_s']:.2f} s simulated in {timing['wall_s']:.2f} s wall = "
          f"{timing['speed_x_realtime']:.2f}x real time; {cpu_s:.2f} s CPU = "
          f"{timing['hil_time_s'] / cpu_s:.2f}x real time per CPU second "
          f"(firmware ~{100 * fw_total_s / timing['wall_s']:.0f} % of the wall time)")
    print(f"HIL mu_peak {result.metrics['mu_peak']:.4f}, firmware state at the end: "
          f"{result.diagnostics['firmware_state_final']}")
    print(f"{'stage':<14}{'median [us]':>12}{'p99 [us]':>10}{'max [us]':>10}")
    for name, s in result.stage_stats_us.items():
        print(f"{name:<14}{s['p50']:>12.1f}{s['p99']:>10.1f}{s['max']:>10.1f}")
    c = timing["firmware_cycle_us"]
    print(f"{'cycle() wall':<14}{c['p50']:>12.1f}{c['p99']:>10.1f}{c['max']:>10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
