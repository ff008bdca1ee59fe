"""How fast `aac simulate` and the model run (a script, not a test: it prints a table).

    .venv/bin/python benchmarks/bench_simulate.py [--repeat N]

- real-time factor: simulated seconds per wall-clock second of a 20 s wave run at 200 Hz
  (scenario.wave.duration_s = 20), for the unactuated and washout planners; the run is
  `tools.simulate.simulate` (scenario sampling, planner, limiter with the leg check, world-form
  forces, L, scoring), without writing files;
- the model's per-step cost: `contact_world` vectorised over the whole run divided by the number
  of steps, and one scalar-sized call of `contact_vehicle` (the array form on a single sample, as the
  firmware would call it per control step), plus `contact_vehicle_scalar` where it exists.

Best of N repeats (default 3); wall-clock figures on a shared machine, reported not asserted.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from firmware_py import model as model_mod  # noqa: E402
from firmware_py.model import contact_vehicle, contact_world, specific_force_vehicle  # noqa: E402
from hil.vehicle import load_scenario  # noqa: E402
from tools.config import config_from_dict  # noqa: E402
from tools.simulate import simulate  # noqa: E402

DURATION_S = 20.0


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return min(times)


def per_call_us(fn, budget_s: float = 0.5) -> float:
    """Median-of-batches microseconds per call."""
    n = 1
    while True:  # find a batch that takes ~10 ms
        started = time.perf_counter()
        for _ in range(n):
            fn()
        if time.perf_counter() - started > 0.01:
            break
        n *= 2
    batches = []
    deadline = time.perf_counter() + budget_s
    while time.perf_counter() < deadline or len(batches) < 5:
        started = time.perf_counter()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter() - started) / n)
    return float(np.median(batches)) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    config = config_from_dict({"scenario": {"wave": {"duration_s": DURATION_S}}})
    dt = config.simulation.dt_s
    scenario = load_scenario("wave", config.scenario)
    rows = []
    last = None
    for planner in ("unactuated", "washout"):
        holder = {}

        def run():
            holder["r"] = simulate(scenario, planner, config)

        wall = best_of(run, args.repeat)
        r = holder["r"]
        last = r
        n = r.t_s.size
        rows.append((f"simulate wave {DURATION_S:g} s, {planner}", f"{n} steps", f"{wall:.3f} s",
                     f"{DURATION_S / wall:.1f}x real time", f"{wall / n * 1e6:.1f} us/step"))

    vehicle, platform, model = last.vehicle, last.platform, config.model_params()
    n = vehicle.q.shape[0]
    wall = best_of(lambda: contact_world(vehicle, platform, model), max(args.repeat, 5))
    rows.append(("contact_world, vectorised over the run", f"{n} steps", f"{wall * 1e3:.2f} ms",
                 "", f"{wall / n * 1e6:.3f} us/step"))

    k = n // 2
    r_imu = np.array([0.12, -0.05])
    f_imu = specific_force_vehicle(vehicle.at(k), r_imu, model)
    omega, alpha = float(vehicle.qd[k, 2]), float(vehicle.qdd[k, 2])
    one = platform.at(k)
    us = per_call_us(lambda: contact_vehicle(f_imu, omega, alpha, r_imu, one, model))
    rows.append(("contact_vehicle, one sample (array form)", "1 step", "", "", f"{us:.1f} us/step"))
    if hasattr(model_mod, "contact_vehicle_scalar"):
        f_base = model_mod.base_specific_force(f_imu, omega, alpha, r_imu)
        fy, fz = float(f_base[0]), float(f_base[1])
        args6 = [float(v) for v in (*one.q, *one.qd, *one.qdd)]
        us = per_call_us(lambda: model_mod.contact_vehicle_scalar(fy, fz, omega, alpha, *args6, model))
        rows.append(("contact_vehicle_scalar, one sample", "1 step", "", "", f"{us:.2f} us/step"))
    step_budget_us = dt * 1e6
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} cpus, "
          f"control step {dt * 1e3:g} ms = {step_budget_us:.0f} us budget, best of {args.repeat}")
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())


if __name__ == "__main__":
    main()
