"""``aac simulate``: the model alone, with ideal sensing and actuation (paper section 6).

The platform follows the planner exactly, but within its limits (the shared platform limiter with
the inverse-kinematics leg check). The planner sees ideal vehicle-frame measurements at the base
centre: the specific force, the pitch rate and its derivative.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from firmware_py.cost import performance
from firmware_py.model import PlanarMotion, contact_world, specific_force_vehicle
from firmware_py.planners import Planner, VehicleInputSeries, make_planner
from firmware_py.platform import LegChecker, PlatformLimiter
from hil.scoring import score, trajectory_columns
from hil.vehicle import VehicleTrajectory

from .config import Config

__all__ = ["SimulationResult", "vehicle_inputs", "run_simulation", "simulate", "SolveProgressBar"]


@dataclass
class SimulationResult:
    """Everything a run produced, as arrays over the N control steps."""

    scenario: VehicleTrajectory
    planner: Planner
    config: Config
    t_s: np.ndarray
    vehicle: PlanarMotion
    platform: PlanarMotion
    legs_m: np.ndarray
    contact: object
    cost: np.ndarray
    metrics: dict
    diagnostics: dict = field(default_factory=dict)

    def columns(self) -> dict[str, np.ndarray]:
        """The trajectory.csv columns (docs/CONTRACTS.md), SI units and radians."""
        return trajectory_columns(self.t_s, self.vehicle, self.platform, self.contact, self.cost, self.legs_m)


def vehicle_inputs(vehicle: PlanarMotion, t_s: np.ndarray, config: Config) -> VehicleInputSeries:
    """Ideal sensing: the vehicle-frame specific force at the base centre, the pitch rate and its rate."""
    f_base = specific_force_vehicle(vehicle, (0.0, 0.0), config.model_params())
    return VehicleInputSeries(t_s, f_base, vehicle.qd[:, 2].copy(), vehicle.qdd[:, 2].copy())


class SolveProgressBar:
    """An offline planner's solve on stderr (tqdm): phase, iterations of its cap, evaluations of
    L. Pass it as ``solve_progress``; the planner calls it (:data:`firmware_py.planners.oca.
    SolveProgress`). Silent when disabled or when the stream is not a terminal (logs, CI)."""

    def __init__(self, label: str, enabled: bool = True, stream=None) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None
        self._phase: str | None = None

    def __call__(self, phase: str, iteration: int, max_iterations: int, evaluations: int) -> None:
        if not self.enabled:
            return
        if phase != self._phase:
            from tqdm import tqdm

            self.close()
            self._phase = phase
            self._bar = tqdm(total=max(1, max_iterations), desc=f"{self.label}: {phase}",
                             unit="it", file=self.stream, leave=False, dynamic_ncols=True)
        self._bar.n = min(iteration, self._bar.total)
        self._bar.set_postfix_str(f"{evaluations} evaluations of L", refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def run_simulation(scenario: VehicleTrajectory, planner: Planner, config: Config, progress=None,
                   solve_progress=None) -> SimulationResult:
    """Run ``planner`` over ``scenario`` at the configured step; returns arrays and metrics.

    ``progress(done, total)`` hears of the steps; ``solve_progress`` (e.g. a
    :class:`SolveProgressBar`) of an offline planner's solve."""
    dt = config.simulation.dt_s
    n = int(np.floor(scenario.duration_s / dt + 1e-9)) + 1
    t = scenario.t_start_s + dt * np.arange(n)
    vehicle = scenario.sample(t)
    series = vehicle_inputs(vehicle, t, config)
    model = config.model_params()
    geometry = config.geometry()
    checker = LegChecker(geometry, config.platform.leg_rate_max_m_s, config.platform.limits.leg_margin_m)
    limiter = PlatformLimiter(config.platform.limits, checker, translates=planner.translates)
    planner.reset(dt)
    diagnostics: dict = {}
    if not planner.online:
        started = time.perf_counter()
        if solve_progress is None:
            planner.prepare(series)
        else:
            try:
                planner.prepare(series, progress=solve_progress)
            finally:
                getattr(solve_progress, "close", lambda: None)()
        diagnostics["offline_solve_s"] = time.perf_counter() - started
    q = np.empty((n, 3)); qd = np.empty((n, 3)); qdd = np.empty((n, 3))
    step_s = np.empty(n)
    for k in range(n):
        u = series.at(k)
        started = time.perf_counter()
        command = planner.step(u, limiter.state)
        step_s[k] = time.perf_counter() - started
        applied = limiter.step(command, dt)
        q[k], qd[k], qdd[k] = applied
        if progress is not None:
            progress(k + 1, n)
    platform = PlanarMotion(q, qd, qdd)
    contact = contact_world(vehicle, platform, model)
    stroke = np.max(np.abs(q[:, :2]), axis=1)
    cost = performance(contact, q[:, 2], qd[:, 2], model.mu_s, config.cost, stroke)
    legs = checker.legs(q)
    metrics = score(contact, q[:, 2], model)
    g = geometry
    metrics.update({
        "leg_min": float(legs.min()), "leg_max": float(legs.max()),
        "theta2_rate_peak": float(np.max(np.abs(qd[:, 2]))),
        "stroke_peak": float(np.max(stroke)),
        "limits_exceeded": bool(
            legs.min() < g.leg_min_m or legs.max() > g.leg_max_m
            or np.max(np.abs(q[:, 2])) > config.platform.limits.theta2_max_rad + 1e-9
            or np.max(np.abs(qd[:, 2])) > config.platform.limits.theta2_rate_max_rad_s + 1e-9
            or np.max(stroke) > config.platform.limits.stroke_max_m + 1e-9
        ),
    })
    diagnostics.update({
        "limiter_clamped_steps": limiter.clamped_steps,
        "limiter_leg_interventions": limiter.leg_interventions,
        "planner_step_us_median": float(np.median(step_s) * 1e6),
        "planner_step_us_max": float(np.max(step_s) * 1e6),
        **planner.diagnostics(),
    })
    return SimulationResult(scenario, planner, config, t, vehicle, platform, legs, contact, cost, metrics, diagnostics)


def simulate(scenario: VehicleTrajectory, planner_name: str, config: Config, progress=None,
             solve_progress=None) -> SimulationResult:
    """Build the named planner from the configuration and run it."""
    planner = make_planner(planner_name, config.planner, config.model_params(), config.cost, config.platform.limits,
                           config.geometry(), config.platform.leg_rate_max_m_s)
    return run_simulation(scenario, planner, config, progress, solve_progress)
