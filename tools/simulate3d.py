"""The 3-D model alone, with ideal sensing and actuation (DESIGN.md section 10, docs/PHYSICS3D.md).

The platform follows the 6-DOF planner exactly, within the 6-DOF limiter (tilt cone, translation
box, legs through the full inverse kinematics). The planner sees ideal vehicle-axes measurements at
the base centre: the specific force and the angular velocity and acceleration. The run is scored
with the world form of the 3-D model.

Not wired into ``aac simulate`` yet: :func:`simulate3d_command` is the entry point the command
line will call (``python -m tools.simulate3d --help`` runs it on its own meanwhile).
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
from firmware_py.planners3d import PLANNER3D_NAMES, Planner3D, VehicleInput3D, make_planner3d
from firmware_py.platform3d import LegChecker3D, Platform3DLimiter, Platform3DLimits, motion_limits_report
from hil.scenarios3d import VehicleTrajectory3D, load_scenario3d
from hil.scoring import score
from hil.vehicle import ScenarioError

from .report import staged_output, write_csv, write_json

__all__ = ["Simulation3DSettings", "Simulation3DResult", "run_simulation3d", "columns3d", "summary3d",
           "plot_run3d", "simulate3d_command", "main"]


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


def run_simulation3d(scenario: VehicleTrajectory3D, planner: Planner3D,
                     settings: Simulation3DSettings = Simulation3DSettings(), progress=None) -> Simulation3DResult:
    """Run ``planner`` over ``scenario`` at ``settings.dt_s``; arrays and metrics."""
    s = settings
    n = int(np.floor(scenario.duration_s / s.dt_s + 1e-9)) + 1
    t = scenario.t_start_s + s.dt_s * np.arange(n)
    vehicle = scenario.sample(t)
    f_base = specific_force_vehicle3(vehicle, np.zeros(3), s.model)
    omega, alpha = vehicle_body_rates(vehicle)
    geometry = StewartGeometry.from_params(s.geometry)
    checker = LegChecker3D(geometry, s.leg_rate_max_m_s, s.limits.leg_margin_m)
    limiter = Platform3DLimiter(s.limits, checker)
    planner.reset(s.dt_s)
    q, qd, qdd = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6))
    step_s = np.empty(n)
    for k in range(n):
        u = VehicleInput3D(float(t[k]), f_base[k], omega[k], alpha[k])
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
            "params": {**s.model.as_dict(), "k2": s.model.k_xx, "b": s.model.b_y, "dt_s": s.dt_s},
            "limits": asdict(s.limits), "metrics": r.metrics, "diagnostics": r.diagnostics}


def plot_run3d(path: Path, cols: dict[str, np.ndarray], title: str, mu_s: float,
               reference_mu: np.ndarray | None = None, tilt_max_rad: float | None = None) -> None:
    """Three panels: the path from above (the vehicle's origin, heading ticks), mu(t) with its
    tangential components |f_tx| / f_n and |f_ty| / f_n, and the tray's tilt vector over time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t"]
    fig = plt.figure(figsize=(12, 7.5))
    grid = fig.add_gridspec(2, 2, width_ratios=(1, 1.6))
    ax_top = fig.add_subplot(grid[:, 0])
    ax_top.plot(cols["x1"], cols["y1"], color="k", lw=1.5)
    every = max(1, t.size // 25)
    psi = cols["rz1"][::every]
    ax_top.quiver(cols["x1"][::every], cols["y1"][::every], -np.sin(psi), np.cos(psi), angles="xy",
                  color="tab:blue", width=0.004, scale=20)
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set(xlabel="x1 [m] (right)", ylabel="y1 [m] (forward)", title="path, top view (arrows: heading)")
    ax_mu = fig.add_subplot(grid[0, 1])
    f_n = np.where(cols["f_n"] > 0, cols["f_n"], np.nan)
    mu = np.minimum(cols["mu"], 10.0)
    finite = np.isfinite(cols["mu"])
    peak = float(np.max(cols["mu"][finite])) if finite.any() else math.inf
    ax_mu.plot(t, mu, color="k", lw=1.6, label=f"mu (peak {peak:.3g})")
    ax_mu.plot(t, np.abs(cols["f_tx"]) / f_n, color="tab:red", lw=1, label="|f_tx| / f_n (sideways)")
    ax_mu.plot(t, np.abs(cols["f_ty"]) / f_n, color="tab:green", lw=1, label="|f_ty| / f_n (fore-aft)")
    if reference_mu is not None:
        ax_mu.plot(t, reference_mu, color="0.6", lw=1, ls=":", label=f"unactuated (peak {np.nanmax(reference_mu):.3g})")
    ax_mu.axhline(mu_s, color="tab:orange", ls="--", lw=1, label=f"mu_s = {mu_s:g}")
    ax_mu.set(ylabel="required friction [-]", title="friction cone")
    ax_mu.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax_tilt = fig.add_subplot(grid[1, 1], sharex=ax_mu)
    deg = 180.0 / math.pi
    ax_tilt.plot(t, cols["rx2"] * deg, color="tab:blue", label="rx2 (about x: pitch)")
    ax_tilt.plot(t, cols["ry2"] * deg, color="tab:purple", label="ry2 (about y: roll)")
    ax_tilt.plot(t, np.hypot(cols["rx2"], cols["ry2"]) * deg, color="k", lw=1.4, label="|tilt|")
    if tilt_max_rad is not None:
        ax_tilt.axhline(tilt_max_rad * deg, color="tab:orange", ls="--", lw=1, label="cone")
    ax_tilt.set(xlabel="t [s]", ylabel="tray tilt [deg]", title="tilt vector (relative to the vehicle)")
    ax_tilt.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def simulate3d_command(scenario_spec: str, planner_name: str, out_dir: Path,
                       settings: Simulation3DSettings = Simulation3DSettings(), quiet: bool = False) -> int:
    """Run and write DIR/trajectory.csv, DIR/summary.json and DIR/plot.png (all or nothing).
    Returns the exit status: 0 ok, 2 bad input (the message names the scenario / file / planner)."""
    try:
        scenario = load_scenario3d(scenario_spec)
        planner = make_planner3d(planner_name, settings.model, settings.limits)
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    result = run_simulation3d(scenario, planner, settings)
    reference = None
    if planner_name != "unactuated":
        reference = np.minimum(contact_world3(result.vehicle, Motion6.zeros(result.t_s.shape), settings.model).mu, 10.0)
    cols = columns3d(result)
    with staged_output(out_dir) as staging:
        write_csv(staging / "trajectory.csv", cols)
        write_json(staging / "summary.json", summary3d(result))
        plot_run3d(staging / "plot.png", cols, f"{planner_name} on {scenario.name} (ideal, 3-D)",
                   settings.model.mu_s, reference, settings.limits.tilt_max_rad)
    if not quiet:
        m = result.metrics
        mu = "inf (lift-off)" if m["mu_peak"] is None else f"{m['mu_peak']:.4f}"
        print(f"{scenario.name} / {planner_name}: mu_peak {mu}, tilt_peak {math.degrees(m['tilt_peak_rad']):.1f} deg, "
              f"stroke_peak {m['stroke_peak_m'] * 100:.1f} cm, limits exceeded: {m['limits_exceeded']}; wrote {out_dir}",
              file=sys.stderr)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.simulate3d",
        description="3-D ideal simulation (model, 6-DOF planner, 6-DOF limiter; default parameters). "
                    "Exit status: 0 ok, 2 bad input.")
    parser.add_argument("--scenario", required=True, help="turn, lane-change, slalom, side-sill, brake-in-turn, "
                        "a planar scenario (horizontal, wave, FAMILY:SEED) or a trajectory .csv (6-DOF or planar)")
    parser.add_argument("--planner", default="fmpa3d", help=f"one of {', '.join(PLANNER3D_NAMES)} (default fmpa3d)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (written only if the run succeeds)")
    parser.add_argument("--quiet", action="store_true", help="no summary line")
    args = parser.parse_args(argv)
    return simulate3d_command(args.scenario, args.planner, args.out, quiet=args.quiet)


if __name__ == "__main__":
    sys.exit(main())
