"""What latency and the drives' band cost the 3-D planners on sills: ``python benchmarks/bench_latency3d.py``.

1. The ideal loop (tools/simulate3d, ``input_delay_s``) with fmpa3d's input delayed by whole 5 ms steps, the
   counter-rotation on and off: on the default side-sill (h sin^2, whose curvature steps at each
   wheel's entry and exit), on its ``profile = "sin4"`` variant and on a family sill.
2. The ideal run's platform motion through emulated drives per pose coordinate (second order,
   3 Hz, zeta 0.7, 4 ms transport delay), with and without the lag inverse u = x + 2 zeta / w x'
   + x'' / w^2 (firmware_py.trajectory.LagCompensator's), scored by contact_world3.

A rough estimate of what the HIL can reach (docs/PHYSICS3D.md), not the HIL itself.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from firmware_py.model3d import Motion6, contact_world3
from firmware_py.planners3d import Fmpa3DParams, Fmpa3DPlanner
from hil.scenarios3d import SideSillParams, SideSillScenario, load_scenario3d
from tools.simulate3d import Simulation3DSettings, run_simulation3d

S = Simulation3DSettings()


def run_delayed(scenario, params: Fmpa3DParams, delay_steps: int):
    """(mu_peak, unactuated mu_peak, platform motion, vehicle motion) with the input delayed by
    ``delay_steps`` steps of 5 ms (the ideal run of tools/simulate3d)."""
    r = run_simulation3d(scenario, Fmpa3DPlanner(params, S.model, S.limits),
                         dataclasses.replace(S, input_delay_s=delay_steps * S.dt_s))
    still = contact_world3(r.vehicle, Motion6.zeros(r.t_s.shape), S.model)
    return float(r.contact.mu.max()), float(still.mu.max()), r.platform, r.vehicle


def drive(ref: Motion6, dt: float, hz=3.0, zeta=0.7, delay_s=0.004, inverse=True) -> Motion6:
    """ref through x'' = w^2 (u - x) - 2 zeta w x' per coordinate, u held per step, delayed."""
    w = 2.0 * math.pi * hz
    u = ref.q + (2.0 * zeta / w) * ref.qd + ref.qdd / w**2 if inverse else ref.q
    x, v = ref.q[0].copy(), ref.qd[0].copy()
    out = [np.empty_like(ref.q) for _ in range(3)]
    lag, sub = int(round(delay_s / dt)), 10
    h = dt / sub
    for k in range(ref.q.shape[0]):
        uk = u[max(k - lag, 0)]
        out[0][k], out[1][k], out[2][k] = x, v, w * w * (uk - x) - 2.0 * zeta * w * v
        for _ in range(sub):
            v = v + (w * w * (uk - x) - 2.0 * zeta * w * v) * h
            x = x + v * h
    return Motion6(*out)


def main() -> None:
    scenarios = {"side-sill": load_scenario3d("side-sill"),
                 "side-sill sin4": SideSillScenario(SideSillParams(profile="sin4")),
                 "sill-left:1": load_scenario3d("sill-left:1")}
    print("| scenario | counter-rotation | unactuated | 0 ms | 5 ms | 10 ms | 20 ms |")
    print("|---|---|---|---|---|---|---|")
    for name, sc in scenarios.items():
        for hz in (None, Fmpa3DParams().rotation_cancel_hz):
            runs = [run_delayed(sc, Fmpa3DParams(rotation_cancel_hz=hz), d) for d in (0, 1, 2, 4)]
            print(f"| {name} | {'off' if hz is None else f'{hz} Hz'} | {runs[0][1]:.4f} | "
                  + " | ".join(f"{r[0]:.4f}" for r in runs) + " |", flush=True)
    print("\n| scenario | counter-rotation | ideal | drives, no inverse | drives with the lag inverse |")
    print("|---|---|---|---|---|")
    for name in ("side-sill", "side-sill sin4", "sill-left:1", "turn", "wave"):
        for hz in (None, Fmpa3DParams().rotation_cancel_hz):
            mu, _, platform, vehicle = run_delayed(scenarios.get(name) or load_scenario3d(name),
                                                   Fmpa3DParams(rotation_cancel_hz=hz), 0)
            raw = contact_world3(vehicle, drive(platform, S.dt_s, inverse=False), S.model).mu.max()
            inv = contact_world3(vehicle, drive(platform, S.dt_s), S.model).mu.max()
            print(f"| {name} | {'off' if hz is None else f'{hz} Hz'} | {mu:.4f} | {raw:.4f} | {inv:.4f} |", flush=True)


if __name__ == "__main__":
    main()
