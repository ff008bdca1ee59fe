"""The 3-D model alone, with ideal sensing and actuation (DESIGN.md section 10, docs/PHYSICS3D.md).

The platform follows the 6-DOF planner exactly, within the 6-DOF limiter (tilt cone, translation
box, legs through the full inverse kinematics). The planner sees ideal vehicle-axes measurements at
the base centre: the specific force and the angular velocity and acceleration. The run is scored
with the world form of the 3-D model.

``aac simulate`` runs it for the 3-D scenarios and 6-DOF trajectory files (:func:`simulate3d_run`,
from :func:`tools.runs.simulate_command`); ``python -m tools.simulate3d`` is the same run with the
default configuration.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from firmware_py.cost import CostParams, performance
from firmware_py.kinematics import GeometryParams, StewartGeometry
from firmware_py.model import ContactForces
from firmware_py.model3d import (Contact3D, Motion6, Object3DParams, contact_world3, specific_force_vehicle3,
                                 vehicle_body_rates)
from firmware_py.planners3d import PLANNER3D_NAMES, PLANNER3D_OF, Planner3D, VehicleInput3D, make_planner3d
from firmware_py.platform3d import (LegChecker3D, Platform3DLimits, ScalarLegChecker3D, ScalarPlatform3DLimiter,
                                   motion_limits_report)
from hil.scenarios3d import VehicleTrajectory3D, load_scenario3d
from hil.scoring import score
from hil.vehicle import ScenarioError

from .report import _legend_outside, _mu_axis, _peak, fmt_mu, staged_output, write_csv, write_json

__all__ = ["Simulation3DSettings", "Simulation3DResult", "run_simulation3d", "columns3d", "summary3d",
           "plot_run3d", "PLANNER3D_OF", "planner3d_name", "settings_from_config", "simulate3d_run",
           "simulate3d_command", "main"]



@dataclass(frozen=True)
class Simulation3DSettings:
    """Everything a 3-D ideal run uses besides the scenario and the planner (defaults: the
    project's, DESIGN.md sections 4 and 10)."""

    dt_s: float = 0.005
    model: Object3DParams = field(default_factory=Object3DParams)
    limits: Platform3DLimits = field(default_factory=Platform3DLimits)
    geometry: GeometryParams = field(default_factory=GeometryParams)
    leg_rate_max_m_s: float = 0.5
    cost: CostParams = field(default_factory=CostParams)
    input_delay_s: float = 0.0
    """How late the planner sees the vehicle [s]: a whole number of steps ``dt_s`` (within 1e-9
    of one), >= 0. At step k the planner gets step k - input_delay_s / dt_s's sample, time stamp
    included (before the run's start: the first sample), as a loop with that sensing latency
    would; 0 is ideal sensing (a summary's ``params`` carry it when it is not 0). ValueError for a
    negative, non-finite or fractional delay."""

    def __post_init__(self) -> None:
        d = self.input_delay_s
        if not (isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d) and d >= 0.0):
            raise ValueError(f"Simulation3DSettings.input_delay_s must be a finite number >= 0 [s], got {d!r}")
        if d == 0.0:
            return   # ideal sensing: nothing to check against dt_s
        steps = d / self.dt_s
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"Simulation3DSettings.input_delay_s must be a whole number of steps of "
                             f"dt_s = {self.dt_s!r} s, got {d!r} s ({steps:.6g} steps)")

    @property
    def input_delay_steps(self) -> int:
        """``input_delay_s`` in steps of ``dt_s``."""
        return int(round(self.input_delay_s / self.dt_s)) if self.input_delay_s else 0


@dataclass
class Simulation3DResult:
    scenario: VehicleTrajectory3D
    planner: Planner3D
    settings: Simulation3DSettings
    t_s: np.ndarray
    vehicle: Motion6
    platform: Motion6
    legs_m: np.ndarray
    contact: Contact3D
    cost: np.ndarray
    metrics: dict
    diagnostics: dict


def _cost(c: Contact3D, platform: Motion6, s: Simulation3DSettings) -> np.ndarray:
    """L with its friction terms on the 3-D mu (|f_t| = the tangential magnitude), the tilt terms
    on the cone angle's norm and rate, the stroke term on the largest translation."""
    tangential = ContactForces(np.hypot(c.f_tx, c.f_ty), c.f_n, c.m_x, c.mu, c.n_min)
    tilt = np.hypot(platform.q[:, 3], platform.q[:, 4])
    tilt_rate = np.hypot(platform.qd[:, 3], platform.qd[:, 4])
    stroke = np.max(np.abs(platform.q[:, :3]), axis=1)
    return performance(tangential, tilt, tilt_rate, s.model.mu_s, s.cost, stroke)


def planner3d_name(name: str) -> str:
    """The 6-DOF planner run for ``name`` (:data:`PLANNER3D_OF`); ValueError naming the 3-D
    planners when it has no 3-D form."""
    if name not in PLANNER3D_OF:
        raise ValueError(f"planner {name!r} has no 3-D form: for a 3-D scenario use one of "
                         f"{', '.join(PLANNER3D_NAMES)} (fmpa3 runs as fmpa3d, mpc as mpc3d)")
    return PLANNER3D_OF[name]


def planner3d_from_config(name3d: str, config, settings: Simulation3DSettings | None = None) -> Planner3D:
    """The 6-DOF planner ``name3d`` with its ``[planner.*]`` table of ``config`` (a
    :class:`tools.config.Config`) and the run's object, limits and legs."""
    s = settings if settings is not None else settings_from_config(config)
    return make_planner3d(name3d, s.model, s.limits, config.planner.washout, config.planner.fmpa3d,
                          config.planner.mpc3d, StewartGeometry.from_params(s.geometry), s.leg_rate_max_m_s)


def settings_from_config(config) -> Simulation3DSettings:
    """The run's settings from a :class:`tools.config.Config`: dt, the 3-D object, the 6-DOF
    limits (tilt cone and box from ``[platform.limits]``), geometry, leg rate and cost."""
    return Simulation3DSettings(dt_s=config.simulation.dt_s, model=config.model3d_params(),
                                limits=config.limits3d(), geometry=config.platform.geometry,
                                leg_rate_max_m_s=config.platform.leg_rate_max_m_s, cost=config.cost)


def run_simulation3d(scenario: VehicleTrajectory3D, planner: Planner3D,
                     settings: Simulation3DSettings = Simulation3DSettings(), progress=None) -> Simulation3DResult:
    """Run ``planner`` over ``scenario`` at ``settings.dt_s`` (its input ``settings.input_delay_s``
    late); arrays and metrics."""
    s = settings
    n = int(np.floor(scenario.duration_s / s.dt_s + 1e-9)) + 1
    t = scenario.t_start_s + s.dt_s * np.arange(n)
    vehicle = scenario.sample(t)
    f_base = specific_force_vehicle3(vehicle, np.zeros(3), s.model)
    omega, alpha = vehicle_body_rates(vehicle)
    geometry = StewartGeometry.from_params(s.geometry)
    checker = LegChecker3D(geometry, s.leg_rate_max_m_s, s.limits.leg_margin_m)
    # the control loop's scalar fast path (the same steps as Platform3DLimiter with LegChecker3D)
    limiter = ScalarPlatform3DLimiter(s.limits, ScalarLegChecker3D(geometry, s.leg_rate_max_m_s,
                                                                   s.limits.leg_margin_m))
    planner.reset(s.dt_s)
    q, qd, qdd = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6))
    step_s = np.empty(n)
    delay = s.input_delay_steps
    for k in range(n):
        j = max(k - delay, 0)   # the sample the planner sees at step k
        u = VehicleInput3D(float(t[j]), f_base[j], omega[j], alpha[j])
        started = time.perf_counter()
        command = planner.step(u, limiter.state)
        step_s[k] = time.perf_counter() - started
        q[k], qd[k], qdd[k] = limiter.step(command, s.dt_s)
        if progress is not None:
            progress(k + 1, n)
    platform = Motion6(q, qd, qdd)
    contact = contact_world3(vehicle, platform, s.model)
    legs = checker.legs(q)
    metrics = score(ContactForces(contact.f_ty, contact.f_n, contact.m_x, contact.mu, contact.n_min),
                    q[:, 3], s.model.planar())
    metrics.update(motion_limits_report(platform, s.limits, checker))
    metrics.update({"spin_margin_min": float(np.min(contact.spin_margin)),
                    "spun": bool(np.any(contact.spin_margin < 0.0)),
                    "mu_tx_peak": float(np.max(np.abs(contact.f_tx / np.where(contact.f_n > 0, contact.f_n, np.nan)))),
                    "mu_ty_peak": float(np.max(np.abs(contact.f_ty / np.where(contact.f_n > 0, contact.f_n, np.nan))))})
    diagnostics = {"limiter_clamped_steps": limiter.clamped_steps,
                   "limiter_leg_interventions": limiter.leg_interventions,
                   "planner_step_us_median": float(np.median(step_s) * 1e6),
                   "planner_step_us_max": float(np.max(step_s) * 1e6), **planner.diagnostics()}
    return Simulation3DResult(scenario, planner, s, t, vehicle, platform, legs, contact, _cost(contact, platform, s),
                              metrics, diagnostics)


def columns3d(r: Simulation3DResult) -> dict[str, np.ndarray]:
    """trajectory.csv: the planar columns (theta1 = rx1, theta2 = rx2; f_t = f_ty, m_r = m_x; mu
    and n_min in their 3-D meaning), the legs, then the 3-D columns."""
    v, p, c = r.vehicle, r.platform, r.contact
    cols = {"t": r.t_s, "y1": v.q[:, 1], "z1": v.q[:, 2], "theta1": v.q[:, 3],
            "y2": p.q[:, 1], "z2": p.q[:, 2], "theta2": p.q[:, 3],
            "f_t": c.f_ty, "f_n": c.f_n, "m_r": c.m_x, "mu": c.mu, "n_min": c.n_min, "L": r.cost}
    cols.update({f"leg{i + 1}": r.legs_m[:, i] for i in range(r.legs_m.shape[1])})
    cols.update({"x1": v.q[:, 0], "rx1": v.q[:, 3], "ry1": v.q[:, 4], "rz1": v.q[:, 5],
                 "x2": p.q[:, 0], "rx2": p.q[:, 3], "ry2": p.q[:, 4], "rz2": p.q[:, 5],
                 "f_tx": c.f_tx, "f_ty": c.f_ty, "m_y": c.m_y, "m_z": c.m_z, "spin_margin": c.spin_margin,
                 "ax1": v.qdd[:, 0], "ay1": v.qdd[:, 1], "az1": v.qdd[:, 2]})
    return cols


def summary3d(r: Simulation3DResult) -> dict:
    s = r.settings
    return {"mode": "simulate3d", "scenario": r.scenario.name, "scenario_params": r.scenario.params(),
            "planner": r.planner.name,
            "params": {**s.model.as_dict(), "k2": s.model.k_xx, "b": s.model.b_y, "dt_s": s.dt_s,
                       **({"input_delay_s": s.input_delay_s} if s.input_delay_s else {})},
            "limits": asdict(s.limits), "metrics": r.metrics, "diagnostics": r.diagnostics}


def plot_run3d(path: Path, cols: dict[str, np.ndarray], title: str, mu_s: float,
               unactuated: dict[str, np.ndarray] | None = None, tilt_max_rad: float | None = None) -> None:
    """The figure of a 3-D run (ideal or HIL), three panels:

    - the path from above: the vehicle's origin (x1, y1) coloured by mu on the log axis, heading
      arrows, the start and where mu peaks;
    - mu(t) on the project's log axis (:func:`tools.report._mu_axis`: mu_s marked, peaks in the
      legend) with its two tangential components |f_tx| / f_n (sideways) and |f_ty| / f_n
      (fore-aft), and the unactuated run's mu (``unactuated``: {"t", "mu"});
    - the tray's tilt vector (rx2, ry2) and its norm against the cone (``tilt_max_rad``), with the
      vehicle's pitch and roll (rx1, ry1) for reference (the tray counter-rotates them on sills).

    ``cols``: the trajectory.csv columns of :func:`columns3d` (t, x1, y1, rz1, rx1, ry1, mu, f_tx,
    f_ty, f_n, rx2, ry2); a HIL run passes its own columns of the same names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    t = cols["t"]
    fig = plt.figure(figsize=(13, 7.5), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=(1, 1.7))
    ax_top = fig.add_subplot(grid[:, 0])
    mu = np.asarray(cols["mu"], dtype=float)
    finite = np.isfinite(mu)
    shown = np.clip(np.where(finite, mu, np.nan), 1e-4, None)
    ax_top.plot(cols["x1"], cols["y1"], color="0.8", lw=4.0, zorder=1)
    points = ax_top.scatter(cols["x1"], cols["y1"], c=shown, s=6, cmap="viridis", zorder=2,
                            norm=LogNorm(vmin=1e-4, vmax=max(1e-3, float(np.nanmax(shown)) if finite.any() else 1.0)))
    fig.colorbar(points, ax=ax_top, label="mu (log)", shrink=0.6)
    every = max(1, t.size // 25)
    psi = cols["rz1"][::every]
    ax_top.quiver(cols["x1"][::every], cols["y1"][::every], -np.sin(psi), np.cos(psi), angles="xy",
                  color="tab:blue", width=0.005, scale=14)
    ax_top.plot(cols["x1"][:1], cols["y1"][:1], "o", color="tab:green", label="start")
    if finite.any():
        k = int(np.nanargmax(np.where(finite, mu, np.nan)))
        ax_top.plot(cols["x1"][k], cols["y1"][k], "x", color="tab:red", ms=10, mew=2,
                    label=f"mu peak {fmt_mu(mu[k])} at {t[k]:.2f} s")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set(xlabel="x1 [m] (right)", ylabel="y1 [m] (forward)", title="path, top view (arrows: heading)")
    ax_top.legend(loc="best", fontsize=8)
    ax_mu = fig.add_subplot(grid[0, 1])
    f_n = np.where(cols["f_n"] > 0, cols["f_n"], np.nan)
    mu_tx, mu_ty = np.abs(cols["f_tx"]) / f_n, np.abs(cols["f_ty"]) / f_n
    curves = [(t, cols["mu"], f"mu, peak {fmt_mu(_peak(cols['mu']))}", {"color": "C0", "lw": 1.4}),
              (t, mu_tx, f"|f_tx| / f_n (sideways), peak {fmt_mu(np.nanmax(mu_tx))}",
               {"color": "C1", "lw": 0.9, "ls": "--"}),
              (t, mu_ty, f"|f_ty| / f_n (fore-aft), peak {fmt_mu(np.nanmax(mu_ty))}",
               {"color": "C2", "lw": 0.9, "ls": "-."})]
    if unactuated is not None:
        curves.append((unactuated["t"], unactuated["mu"],
                       f"unactuated (flat tray), peak {fmt_mu(_peak(unactuated['mu']))}",
                       {"color": "0.55", "lw": 1.0}))
    _mu_axis(ax_mu, curves, mu_s)
    ax_mu.set_title(title)
    _legend_outside(ax_mu)
    ax_tilt = fig.add_subplot(grid[1, 1], sharex=ax_mu)
    deg = 180.0 / math.pi
    ax_tilt.plot(t, cols["rx2"] * deg, color="tab:blue", label="rx2 (about x: pitch)")
    ax_tilt.plot(t, cols["ry2"] * deg, color="tab:purple", label="ry2 (about y: roll)")
    ax_tilt.plot(t, np.hypot(cols["rx2"], cols["ry2"]) * deg, color="k", lw=1.4, label="|tilt|")
    if "rx1" in cols and "ry1" in cols and (np.any(cols["rx1"] != 0) or np.any(cols["ry1"] != 0)):
        ax_tilt.plot(t, cols["rx1"] * deg, color="tab:blue", lw=0.8, ls=":", label="vehicle pitch rx1")
        ax_tilt.plot(t, cols["ry1"] * deg, color="tab:purple", lw=0.8, ls=":", label="vehicle roll ry1")
    if tilt_max_rad is not None:
        ax_tilt.axhline(tilt_max_rad * deg, color="tab:orange", ls="--", lw=1, label="tilt cone")
    ax_tilt.set(xlabel="t [s]", ylabel="tray tilt [deg]", title="tilt vector (relative to the vehicle)")
    _legend_outside(ax_tilt)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_run3d(out_dir: Path, result: Simulation3DResult, summary: dict, title: str) -> None:
    """DIR/trajectory.csv, DIR/summary.json, DIR/plot.png, staged: all or nothing."""
    s = result.settings
    unactuated = None
    if result.planner.name != "unactuated":
        still = contact_world3(result.vehicle, Motion6.zeros(result.t_s.shape), s.model)
        unactuated = {"t": result.t_s, "mu": np.asarray(still.mu, dtype=float)}
    cols = columns3d(result)
    with staged_output(out_dir) as staging:
        write_csv(staging / "trajectory.csv", cols)
        write_json(staging / "summary.json", summary)
        plot_run3d(staging / "plot.png", cols, title, s.model.mu_s, unactuated, s.limits.tilt_max_rad)


def _report(result: Simulation3DResult, out_dir: Path) -> None:
    m = result.metrics
    mu = "inf (lift-off)" if m["mu_peak"] is None else f"{m['mu_peak']:.4f}"
    print(f"{result.scenario.name} / {result.planner.name}: mu_peak {mu}, tilt_peak "
          f"{math.degrees(m['tilt_peak_rad']):.1f} deg, stroke_peak {m['stroke_peak_m'] * 100:.1f} cm, "
          f"limits exceeded: {m['limits_exceeded']}; wrote {out_dir}", file=sys.stderr)


def simulate3d_run(scenario_spec: str, planner_name: str, out_dir: Path, config, quiet: bool = False) -> int:
    """``aac simulate`` on a 3-D scenario (or a 6-DOF file, or ``--planner fmpa3d``): the scenario
    and planner parameters from ``config`` (a :class:`tools.config.Config`); writes DIR/trajectory.csv,
    DIR/summary.json, DIR/plot.png. Returns 0, or 2 (message on stderr) for a planner without a
    3-D form; ScenarioError (bad scenario or file) propagates to the command line (exit 2)."""
    from .config import config_to_dict
    from .exit_codes import EXIT_BAD_INPUT, EXIT_OK
    from .progress import Progress

    try:
        name3d = planner3d_name(planner_name)
    except ValueError as exc:
        print(f"aac simulate: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    scenario = load_scenario3d(scenario_spec, config.scenario.scenarios3d(), config.scenario)
    settings = settings_from_config(config)
    planner = planner3d_from_config(name3d, config, settings)
    result = run_simulation3d(scenario, planner, settings, progress=Progress("simulate", enabled=not quiet))
    summary = {**summary3d(result), "mode": "simulate", "model": "3-D",
               "planner_requested": planner_name, "config": config_to_dict(config)}
    _write_run3d(out_dir, result, summary, f"{name3d} on {scenario.name} (ideal, 3-D)")
    if not quiet:
        _report(result, out_dir)
    return EXIT_OK


def simulate3d_command(scenario_spec: str, planner_name: str, out_dir: Path,
                       settings: Simulation3DSettings = Simulation3DSettings(), quiet: bool = False) -> int:
    """Run and write DIR/trajectory.csv, DIR/summary.json and DIR/plot.png (all or nothing) with
    ``settings`` and the default scenario and planner parameters. Returns the exit status: 0 ok,
    2 bad input (the message names the scenario / file / planner)."""
    try:
        scenario = load_scenario3d(scenario_spec)
        planner = make_planner3d(planner_name, settings.model, settings.limits)
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    result = run_simulation3d(scenario, planner, settings)
    _write_run3d(out_dir, result, summary3d(result), f"{planner_name} on {scenario.name} (ideal, 3-D)")
    if not quiet:
        _report(result, out_dir)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.simulate3d",
        description="3-D ideal simulation (model, 6-DOF planner, 6-DOF limiter; default parameters; "
                    "aac simulate runs the same with a --config). Exit status: 0 ok, 2 bad input.")
    parser.add_argument("--scenario", required=True, help="turn, lane-change, slalom, side-sill, brake-in-turn, "
                        "a planar scenario (horizontal, wave, FAMILY:SEED) or a trajectory .csv (6-DOF or planar)")
    parser.add_argument("--planner", default="fmpa3d", help=f"one of {', '.join(PLANNER3D_NAMES)} (default fmpa3d)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (written only if the run succeeds)")
    parser.add_argument("--quiet", action="store_true", help="no summary line")
    args = parser.parse_args(argv)
    return simulate3d_command(args.scenario, args.planner, args.out, quiet=args.quiet)


if __name__ == "__main__":
    sys.exit(main())
