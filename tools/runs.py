"""The jobs behind the ``aac`` subcommands that run a scenario and write a run folder."""
from __future__ import annotations

import sys
from pathlib import Path

from hil.vehicle import load_scenario

from .config import Config, config_to_dict
from .progress import Progress
from .report import plot_run, staged_output, unactuated_reference, write_csv, write_json
from .simulate import SimulationResult, SolveProgressBar, simulate

__all__ = ["simulate_command", "summary_of", "write_run"]


def summary_of(result: SimulationResult, mode: str) -> dict:
    """summary.json: scenario, planner, params (every model parameter used), metrics."""
    cfg = result.config
    return {
        "mode": mode,
        "scenario": result.scenario.name,
        "scenario_params": result.scenario.params(),
        "planner": result.planner.name,
        "params": {**cfg.model_params().as_dict(), "dt_s": cfg.simulation.dt_s},
        "metrics": result.metrics,
        "diagnostics": result.diagnostics,
        "config": config_to_dict(cfg),
    }


def write_run(out_dir: Path, result: SimulationResult, summary: dict, title: str) -> None:
    cols = result.columns()
    with staged_output(out_dir) as staging:
        write_csv(staging / "trajectory.csv", cols)
        write_json(staging / "summary.json", summary)
        plot_run(staging / "plot.png", cols, title, result.config.model_params().mu_s,
                 unactuated=unactuated_reference(result.t_s, result.vehicle, result.config.model_params()))


def simulate_command(scenario_spec: str, planner_name: str, out_dir: Path, config: Config, quiet: bool = False) -> int:
    """``aac simulate``: a 3-D scenario, a 6-DOF file or ``--planner fmpa3d`` runs the 3-D runner
    (:func:`tools.simulate3d.simulate3d_run`); anything else the planar one, as before."""
    from hil.scenarios3d import is_scenario3d

    if is_scenario3d(scenario_spec) or planner_name == "fmpa3d":
        from .simulate3d import simulate3d_run

        return simulate3d_run(scenario_spec, planner_name, out_dir, config, quiet=quiet)
    scenario = load_scenario(scenario_spec, config.scenario)
    result = simulate(scenario, planner_name, config, progress=Progress("simulate", enabled=not quiet),
                      solve_progress=SolveProgressBar(f"{planner_name} solve", enabled=not quiet))
    write_run(out_dir, result, summary_of(result, "simulate"), f"{planner_name} on {scenario.name} (ideal)")
    m = result.metrics
    if not quiet:
        mu = "inf (lift-off)" if m["mu_peak"] is None else f"{m['mu_peak']:.4f}"
        print(f"{scenario.name} / {planner_name}: mu_peak {mu}, mu_rms {m['mu_rms'] or float('inf'):.4f}, "
              f"theta2_peak {m['theta2_peak']:.4f} rad, limits exceeded: {m['limits_exceeded']}; wrote {out_dir}",
              file=sys.stderr)
    return 0
