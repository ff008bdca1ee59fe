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

A 3-D scenario (``turn``, ``lane-change``, ..., a 6-DOF trajectory file: ``is_scenario3d``) runs
the 6-DOF firmware (``firmware.motion = "3d"``; a planar planner name maps to its 3-D twin,
fmpa3 -> fmpa3d) against the 3-D HIL world; trajectory.csv gains the 3-D columns, the ideal
reference is the 3-D ideal simulation (tools/simulate3d.py) and plot.png is its 3-D plot
(docs/HIL3D.md).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from hil.harness import HilResult, run_hil
from hil.vehicle import load_scenario

from .config import Config, config_to_dict
from .progress import Progress
from .report import plot_run, staged_output, unactuated_reference, write_csv, write_json
from .simulate import SimulationResult, SolveProgressBar, simulate

__all__ = ["hil_command", "run_hil_spec", "load_hil_scenario", "hil_summary", "gap_to_ideal", "plot_legs", "legs_figure",
           "write_hil_run", "hil3d_summary", "write_hil3d_run", "ideal_reference3d"]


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


LEG_STYLES = ({"color": "C0", "lw": 3.0, "alpha": 0.45}, {"color": "C1", "lw": 3.0, "alpha": 0.45},
              {"color": "C2", "lw": 3.0, "alpha": 0.45}, {"color": "C3", "lw": 1.1, "ls": "--"},
              {"color": "C4", "lw": 1.1, "ls": (0, (5, 1.5))}, {"color": "C5", "lw": 1.1, "ls": ":"})
"""Per leg in the difference panel: legs 1-3 thick and pale, legs 4-6 thin and dashed on top, six
colours. In planar motion the mirror legs (1, 6), (2, 5), (3, 4) move alike, and their lines
coincide: each pair then shows as a thin dashed line on a thick pale one, not as one line."""


def plot_legs(path: Path, cols: dict, title: str) -> None:
    """One PNG of :func:`legs_figure`."""
    import matplotlib.pyplot as plt

    fig = legs_figure(cols, title)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def legs_figure(cols: dict, title: str):
    """Commanded (latched at SYNC) vs actual leg lengths, one panel per leg (3 x 2), and below,
    across the width, the six differences actual - commanded, each leg its colour and style."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t"]
    n = sum(1 for k in cols if k.startswith("cmd_leg"))
    rows = (n + 1) // 2
    fig = plt.figure(figsize=(11, 2.1 * rows + 3.0), constrained_layout=True)
    grid = fig.add_gridspec(rows + 1, 2, height_ratios=[1.0] * rows + [1.4])
    first = None
    for i in range(n):
        ax = fig.add_subplot(grid[i // 2, i % 2], sharex=first)
        first = first or ax
        ax.plot(t, 1000 * cols[f"cmd_leg{i + 1}"], "k:", lw=1.0, label="commanded")
        ax.plot(t, 1000 * cols[f"leg{i + 1}"], "C0", lw=1.0, label="actual")
        ax.set_ylabel(f"leg {i + 1} [mm]")
        ax.tick_params(labelbottom=False)
        if i == 0:
            ax.legend(loc="best", fontsize=7)
    ax = fig.add_subplot(grid[rows, :], sharex=first)
    for i in range(n):
        ax.plot(t, 1000 * (cols[f"leg{i + 1}"] - cols[f"cmd_leg{i + 1}"]),
                label=f"leg {i + 1}", **LEG_STYLES[i % len(LEG_STYLES)])
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_ylabel("actual - commanded [mm]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    fig.suptitle(title)
    return fig


def write_hil_run(out_dir: Path, result: HilResult, ideal: SimulationResult | None, bus_log: Path,
                  staging: Path) -> None:
    """Write the run's files into ``staging`` (bus.log is already there)."""
    cols = result.columns()
    write_csv(staging / "trajectory.csv", cols)
    write_json(staging / "summary.json", hil_summary(result, ideal))
    title = f"{result.planner_name} on {result.scenario.name} (HIL)"
    plot_run(staging / "plot.png", cols, title, result.config.model_params().mu_s,
             reference=ideal.columns() if ideal is not None else None,
             reference_label="ideal simulation",
             unactuated=unactuated_reference(result.t_s, result.record.vehicle, result.config.model_params()))
    plot_legs(staging / "legs.png", cols, title + ": legs")


def load_hil_scenario(scenario_spec: str, config: Config, planner_name: str = ""):
    """The scenario named by ``scenario_spec``: a 3-D one (``hil.scenarios3d.is_scenario3d``), or
    any scenario with the 6-DOF-only planner ``fmpa3d`` (a planar one lifted to 6-DOF, as ``aac
    simulate`` does), as a :class:`hil.scenarios3d.VehicleTrajectory3D`; anything else as a planar
    trajectory."""
    from hil.scenarios3d import is_scenario3d, load_scenario3d
    if is_scenario3d(scenario_spec) or planner_name == "fmpa3d":
        return load_scenario3d(scenario_spec, config.scenario.scenarios3d(), config.scenario)
    return load_scenario(scenario_spec, config.scenario)


def run_hil_spec(scenario_spec: str, planner_name: str, config: Config, seed: int | None = None,
                 realtime: bool = False, progress=None, bus_log: Path | None = None) -> HilResult:
    """The run behind ``aac hil`` (and each run of ``aac campaign``): the scenario named by
    ``scenario_spec`` with the configuration's parameters, the firmware running ``planner_name``
    (on a 3-D scenario: its 6-DOF twin, :func:`hil.harness.firmware_config3d`)."""
    scenario = load_hil_scenario(scenario_spec, config, planner_name)
    return run_hil(scenario, planner_name, config, seed=seed, realtime=realtime, progress=progress,
                   bus_log=bus_log)


def hil3d_summary(result: HilResult, reference, planner_requested: str | None = None) -> dict:
    """summary.json of a 3-D HIL run (:func:`hil_summary` plus ``"model": "3-D"``, the planner
    run and the one requested) and ``hil.gap_to_ideal`` against ``reference``, the 3-D ideal run
    (:func:`tools.simulate3d.run_simulation3d`; None: no gap)."""
    summary = hil_summary(result, None)
    summary["model"] = "3-D"
    summary["planner_requested"] = planner_requested or result.planner_name
    summary["planner"] = result.planner_name
    if reference is not None:
        m_i, m_h = reference.metrics, result.metrics
        summary["hil"]["gap_to_ideal"] = {
            "mu_peak_ideal": m_i.get("mu_peak"), "mu_peak_hil": m_h.get("mu_peak"),
            "mu_peak_gap": (None if m_i.get("mu_peak") is None or m_h.get("mu_peak") is None
                            else float(m_h["mu_peak"] - m_i["mu_peak"]))}
    return summary


def write_hil3d_run(result: HilResult, reference, staging: Path, planner_requested: str | None = None) -> None:
    """The files of a 3-D HIL run into ``staging`` (bus.log is already there): trajectory.csv,
    summary.json (:func:`hil3d_summary`), plot.png (the 3-D plot, the flat tray's mu on the same
    vehicle motion beside it), legs.png. Used by ``aac hil`` and ``aac emulate``."""
    from firmware_py.model3d import Motion6, contact_world3

    from .simulate3d import plot_run3d, settings_from_config

    settings = settings_from_config(result.config)
    cols = result.columns()
    write_csv(staging / "trajectory.csv", cols)
    write_json(staging / "summary.json", hil3d_summary(result, reference, planner_requested))
    still = contact_world3(result.record.vehicle6, Motion6.zeros(result.t_s.shape), settings.model)
    title = f"{result.planner_name} on {result.scenario.name} (HIL, 3-D)"
    plot_run3d(staging / "plot.png", cols, title, settings.model.mu_s,
               {"t": result.t_s, "mu": np.asarray(still.mu, dtype=float)}, settings.limits.tilt_max_rad)
    plot_legs(staging / "legs.png", cols, title + ": legs")


def ideal_reference3d(planner_name: str, config: Config, scenario):
    """The 3-D ideal run (:func:`tools.simulate3d.run_simulation3d`) of ``planner_name``'s 6-DOF
    twin on ``scenario``: the reference of a 3-D HIL run. ValueError for a planner with no twin."""
    from hil.harness import firmware_config3d

    from .simulate3d import planner3d_from_config, run_simulation3d, settings_from_config

    name3d, _ = firmware_config3d(planner_name, config)
    settings = settings_from_config(config)
    planner = planner3d_from_config(name3d, config, settings)
    return run_simulation3d(scenario, planner, settings)


def _hil3d_command(scenario, scenario_spec: str, planner_name: str, out_dir: Path, config: Config,
                   seed: int | None, realtime: bool, quiet: bool, ideal: bool) -> int:
    """``aac hil`` on a 3-D scenario: the 6-DOF firmware, the 3-D ideal run as the reference."""
    from hil.harness import firmware_config3d

    from .exit_codes import EXIT_BAD_INPUT

    try:
        name3d, _ = firmware_config3d(planner_name, config)
    except ValueError as exc:
        print(f"aac hil: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    reference = ideal_reference3d(planner_name, config, scenario) if ideal else None
    with staged_output(out_dir) as staging:
        bus_log = staging / "bus.log"
        result = run_hil(scenario, planner_name, config, seed=seed, realtime=realtime,
                         progress=Progress("hil", enabled=not quiet), bus_log=bus_log)
        write_hil3d_run(result, reference, staging, planner_requested=planner_name)
    if not quiet:
        _print_summary(result, reference, f"{scenario.name} / {name3d} HIL (3-D)",
                       f"tilt_peak {np.degrees(result.metrics['tilt_peak_rad']):.1f} deg", out_dir)
    return 0


def _print_summary(result, reference, what: str, tilt_text: str, out_dir: Path) -> None:
    """The one line ``aac hil`` ends with (stderr): mu_peak, the ideal reference's, the tilt, speed."""
    m = result.metrics
    mu = "inf (lift-off)" if m["mu_peak"] is None else f"{m['mu_peak']:.4f}"
    ideal_mu = reference.metrics["mu_peak"] if reference is not None else None
    ideal_txt = "" if ideal_mu is None else f" (ideal {ideal_mu:.4f})"
    speed = result.timing.get("speed_x_realtime")
    print(f"{what}: mu_peak {mu}{ideal_txt}, {tilt_text}, {speed:.2f}x real time; wrote {out_dir}",
          file=sys.stderr)


def hil_command(scenario_spec: str, planner_name: str, out_dir: Path, config: Config,
                seed: int | None = None, realtime: bool = False, quiet: bool = False,
                ideal: bool = True) -> int:
    scenario = load_hil_scenario(scenario_spec, config, planner_name)  # bad input fails before any work
    from hil.scenarios3d import VehicleTrajectory3D
    if isinstance(scenario, VehicleTrajectory3D):
        return _hil3d_command(scenario, scenario_spec, planner_name, out_dir, config, seed, realtime, quiet, ideal)
    reference = simulate(scenario, planner_name, config, solve_progress=SolveProgressBar(
        f"{planner_name} solve (ideal reference)", enabled=not quiet)) if ideal else None
    with staged_output(out_dir) as staging:
        bus_log = staging / "bus.log"
        result = run_hil_spec(scenario_spec, planner_name, config, seed=seed, realtime=realtime,
                              progress=Progress("hil", enabled=not quiet), bus_log=bus_log)
        scenario = result.scenario
        write_hil_run(out_dir, result, reference, bus_log, staging)
    if not quiet:
        _print_summary(result, reference, f"{scenario.name} / {planner_name} HIL",
                       f"theta2_peak {result.metrics['theta2_peak']:.4f} rad", out_dir)
    return 0
