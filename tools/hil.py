"""``aac hil``: the firmware against the emulated IMU and drives over a CAN bus (hil/harness.py).

Writes, all-or-nothing (:func:`tools.report.staged_output`):

- DIR/trajectory.csv: the simulate columns, the platform columns being the ACTUAL pose that the
  emulated legs reached (forward kinematics of the drive models), plus leg1..leg6 (actual) and
  cmd_leg1..cmd_leg6 (the targets the drives latched at SYNC);
- DIR/summary.json: scenario, planner, params, metrics (as simulate) and ``hil``: firmware
  counters, per-stage compute p50/p99/max [us], speed vs real time, the gap to the ideal run;
- DIR/bus.log: the whole bus in candump format (``cantools decode bus/aac.dbc < bus.log``);
- DIR/plot.png: mu(t) of the HIL run against the ideal simulation of the same planner, theta2, ...;
- DIR/legs.png: commanded vs actual leg lengths.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from hil.harness import HilResult, run_hil
from hil.vehicle import load_scenario

from .config import Config, config_to_dict
from .progress import Progress
from .report import plot_run, staged_output, write_csv, write_json
from .simulate import SimulationResult, simulate

__all__ = ["hil_command", "run_hil_spec", "hil_summary", "gap_to_ideal", "plot_legs", "write_hil_run"]


def gap_to_ideal(hil: HilResult, ideal: SimulationResult | None) -> dict | None:
    """How far the HIL run is from the ideal simulation of the same planner."""
    if ideal is None:
        return None
    m_h, m_i = hil.metrics, ideal.metrics
    t_h, t_i = hil.t_s, ideal.t_s
    theta_i = np.interp(t_h, t_i, ideal.platform.q[:, 2])
    mu_i = np.interp(t_h, t_i, ideal.contact.mu)
    mu_h = hil.record.contact.mu
    finite = np.isfinite(mu_h) & np.isfinite(mu_i)

    def diff(key):
        a, b = m_h.get(key), m_i.get(key)
        return None if a is None or b is None else float(a - b)

    return {
        "mu_peak_ideal": m_i.get("mu_peak"), "mu_peak_hil": m_h.get("mu_peak"),
        "mu_peak_gap": diff("mu_peak"), "mu_rms_gap": diff("mu_rms"),
        "theta2_peak_gap": diff("theta2_peak"),
        "theta2_rms_difference": float(np.sqrt(np.mean((hil.record.platform.q[:, 2] - theta_i) ** 2))),
        "mu_max_difference": float(np.max(np.abs(mu_h[finite] - mu_i[finite]))) if finite.any() else None,
    }


def hil_summary(result: HilResult, ideal: SimulationResult | None) -> dict:
    """summary.json of a HIL run: the simulate keys plus ``hil``."""
    cfg = result.config
    return {
        "mode": "hil",
        "scenario": result.scenario.name,
        "scenario_params": result.scenario.params(),
        "planner": result.planner_name,
        "params": {**cfg.model_params().as_dict(), "dt_s": 1.0 / result.params.control_rate_hz},
        "metrics": result.metrics,
        "hil": {
            "seed": result.seed,
            "firmware_counters": result.firmware_counters,
            "stage_compute_us": result.stage_stats_us,
            "timing": result.timing,
            "speed_x_realtime": result.timing.get("speed_x_realtime"),
            "gap_to_ideal": gap_to_ideal(result, ideal),
        },
        "diagnostics": result.diagnostics,
        "config": config_to_dict(cfg),
    }


def plot_legs(path: Path, cols: dict, title: str) -> None:
    """Commanded (latched at SYNC) vs actual leg lengths, one panel per leg, and the error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t"]
    n = sum(1 for k in cols if k.startswith("cmd_leg"))
    fig, axes = plt.subplots(n // 2 + 1, 2, figsize=(10, 2.2 * (n // 2 + 1)), sharex=True,
                             constrained_layout=True)
    axes = axes.ravel()
    for i in range(n):
        ax = axes[i]
        ax.plot(t, 1000 * cols[f"cmd_leg{i + 1}"], "k:", lw=1.0, label="commanded")
        ax.plot(t, 1000 * cols[f"leg{i + 1}"], "C0", lw=1.0, label="actual")
        ax.set_ylabel(f"leg {i + 1} [mm]")
        ax.legend(loc="upper right", fontsize=7)
    ax = axes[n]
    for i in range(n):
        ax.plot(t, 1000 * (cols[f"leg{i + 1}"] - cols[f"cmd_leg{i + 1}"]), lw=0.8, label=f"leg {i + 1}")
    ax.set_ylabel("actual - cmd [mm]")
    ax.legend(loc="upper right", fontsize=6, ncol=3)
    for ax in axes[n + 1:]:
        ax.set_visible(False)
    for ax in axes[-2:]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_hil_run(out_dir: Path, result: HilResult, ideal: SimulationResult | None, bus_log: Path,
                  staging: Path) -> None:
    """Write the run's files into ``staging`` (bus.log is already there)."""
    cols = result.columns()
    write_csv(staging / "trajectory.csv", cols)
    write_json(staging / "summary.json", hil_summary(result, ideal))
    title = f"{result.planner_name} on {result.scenario.name} (HIL)"
    plot_run(staging / "plot.png", cols, title, result.config.model_params().mu_s,
             reference=ideal.columns() if ideal is not None else None,
             reference_label="ideal simulation")
    plot_legs(staging / "legs.png", cols, title + ": legs")


def run_hil_spec(scenario_spec: str, planner_name: str, config: Config, seed: int | None = None,
                 realtime: bool = False, progress=None, bus_log: Path | None = None) -> HilResult:
    """The run behind ``aac hil`` (and each run of ``aac campaign``): the scenario named by
    ``scenario_spec`` with the configuration's parameters, the firmware running ``planner_name``."""
    scenario = load_scenario(scenario_spec, config.scenario)
    return run_hil(scenario, planner_name, config, seed=seed, realtime=realtime, progress=progress,
                   bus_log=bus_log)


def hil_command(scenario_spec: str, planner_name: str, out_dir: Path, config: Config,
                seed: int | None = None, realtime: bool = False, quiet: bool = False,
                ideal: bool = True) -> int:
    scenario = load_scenario(scenario_spec, config.scenario)  # bad input fails before any work
    reference = simulate(scenario, planner_name, config) if ideal else None
    with staged_output(out_dir) as staging:
        bus_log = staging / "bus.log"
        result = run_hil_spec(scenario_spec, planner_name, config, seed=seed, realtime=realtime,
                              progress=Progress("hil", enabled=not quiet), bus_log=bus_log)
        scenario = result.scenario
        write_hil_run(out_dir, result, reference, bus_log, staging)
    if not quiet:
        m = result.metrics
        mu = "inf (lift-off)" if m["mu_peak"] is None else f"{m['mu_peak']:.4f}"
        ideal_mu = reference.metrics["mu_peak"] if reference is not None else None
        ideal_txt = "" if ideal_mu is None else f" (ideal {ideal_mu:.4f})"
        speed = result.timing.get("speed_x_realtime")
        print(f"{scenario.name} / {planner_name} HIL: mu_peak {mu}{ideal_txt}, theta2_peak "
              f"{m['theta2_peak']:.4f} rad, {speed:.2f}x real time; wrote {out_dir}", file=sys.stderr)
    return 0
