"""FMPA: the paper's online Feedback Motion Planning Algorithm (section 4.1.2), 1 DOF (tilt).

At each step t_i the planner picks the tray's angular acceleration theta2'' in a bounded interval
that minimises the performance function L, by Brent's bounded search (golden section with parabolic
interpolation) with a hard cap on evaluations, so its cost per step is bounded. The platform's state
(theta2, theta2') is fed back, and the input is predicted ahead from its measured rate.

Why not the literal one-step version (docs/PHYSICS.md, "The one-step trap"): over one 5 ms step the direct
term -dz theta2'' of f_t dominates L, and a greedy one-step choice spins the tray up to cancel the
sideways force now, which runs away. Physically, the transfer from theta2'' to f_t is
g / s^2 - dz, with a right-half-plane zero at sqrt(g / dz) (14 rad/s for the 10 cm cube): any
tilt-only controller must act slower than that. So L is evaluated at look-ahead points tau_j with
theta2'' held and the input extrapolated, and the chosen theta2'' is applied for one step. Points
beyond sqrt(2 dz / g) (0.1 s) make the choice stabilising: linearised, the search is a PD law with
positive gains; with the default points it is damped at about zeta = 0.7 (tests show the closed
loop settles, never runs away). Smoothness: the search interval is centred on the previous choice
and limited by a tilt jerk bound, and a small penalty on the change keeps theta2'' from chattering.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..cost import CostParams, performance_scalar_fn
from ..filters import lowpass1
from ..model import ObjectParams, PlanarMotion, contact_vehicle_scalar_fn
from ..optimize import brent_bounded
from ..platform import PlatformLimits
from .base import Planner, VehicleInput

__all__ = ["FmpaParams", "FmpaCore", "FmpaPlanner", "InputPredictor"]


@dataclass(frozen=True)
class FmpaParams:
    """FMPA parameters.

    Attributes:
        horizon_points_s: look-ahead times [s] at which L is evaluated with theta2'' held (all
            should exceed sqrt(2 dz / g), about 0.1 s for the default object; see module docstring).
        max_evaluations: cap on Brent's evaluations of L per step (bounds the per-step cost).
        xtol_rad_s2: Brent's tolerance on theta2'' [rad/s^2].
        tilt_jerk_max_rad_s3: largest change of theta2'' per second; the search interval is the
            previous choice +- this times dt (smoothness, no bang-bang).
        smoothing_weight: weight of (theta2'' - previous)^2 added to the look-ahead cost.
        rate_filter_hz: corner of the low-pass on the differentiated input (prediction).
        predict: extrapolate the specific force linearly over the look-ahead (False: hold it).
        predict_alpha1: also extrapolate the pitch acceleration. Off by default: the pitch
            acceleration of a vehicle steps where the road's curvature does (the wave scenario's
            entry and exit), and a differentiated step extrapolated over 0.2 s makes the search
            over-react (measured on the wave: mu_peak 0.074 with it, 0.057 without).
    """

    horizon_points_s: tuple[float, ...] = (0.13, 0.17, 0.21)
    max_evaluations: int = 8
    xtol_rad_s2: float = 1e-2
    tilt_jerk_max_rad_s3: float = 600.0
    smoothing_weight: float = 1e-5
    rate_filter_hz: float = 40.0
    predict: bool = True
    predict_alpha1: bool = False

    def __post_init__(self) -> None:
        if not self.horizon_points_s or any(not (math.isfinite(t) and t > 0) for t in self.horizon_points_s):
            raise ValueError(f"planner.fmpa.horizon_points_s must be positive times, got {self.horizon_points_s!r}")
        if self.max_evaluations < 3:
            raise ValueError(f"planner.fmpa.max_evaluations must be >= 3, got {self.max_evaluations!r}")
        for name in ("xtol_rad_s2", "tilt_jerk_max_rad_s3", "rate_filter_hz"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"planner.fmpa.{name} must be a positive number, got {getattr(self, name)!r}")
        if not (math.isfinite(self.smoothing_weight) and self.smoothing_weight >= 0):
            raise ValueError(f"planner.fmpa.smoothing_weight must be >= 0, got {self.smoothing_weight!r}")


class InputPredictor:
    """Rates of the vehicle input for linear extrapolation: given ones, else filtered differences."""

    def __init__(self, dt_s: float, rate_filter_hz: float):
        self.dt_s = dt_s
        fs = 1.0 / dt_s
        corner = min(rate_filter_hz, 0.45 * fs)
        self.filters = [lowpass1(corner, fs) for _ in range(3)]
        self.previous: tuple[float, float, float] | None = None

    def rates(self, u: VehicleInput) -> tuple[float, float, float]:
        """(f_y', f_z', alpha1') [m/s^3, m/s^3, rad/s^3]."""
        now = (float(u.f_vehicle[0]), float(u.f_vehicle[1]), float(u.alpha1_rad_s2))
        prev, self.previous = self.previous, now
        if u.f_vehicle_rate is not None and u.alpha1_rate_rad_s3 is not None:
            return float(u.f_vehicle_rate[0]), float(u.f_vehicle_rate[1]), float(u.alpha1_rate_rad_s3)
        if prev is None:
            return 0.0, 0.0, 0.0
        return tuple(filt((x - x0) / self.dt_s) for filt, x, x0 in zip(self.filters, now, prev))  # type: ignore[return-value]


class FmpaCore:
    """The per-step tilt search, shared by the 1-DOF FMPA and the 3DOF-FMPA."""

    def __init__(self, params: FmpaParams, model: ObjectParams, cost: CostParams, limits: PlatformLimits):
        self.p, self.model, self.cost, self.limits = params, model, cost, limits
        self._contact = contact_vehicle_scalar_fn(model)
        self._cost = performance_scalar_fn(cost, model.mu_s)
        self.alpha_prev = 0.0
        self.evaluations_max = 0
        self.evaluations_total = 0
        self.steps = 0
        self.unconverged = 0

    def reset(self) -> None:
        self.alpha_prev = 0.0
        self.evaluations_max = self.evaluations_total = self.steps = self.unconverged = 0

    def choose(self, dt_s: float, f_y: float, f_z: float, f_y_rate: float, f_z_rate: float,
               omega1: float, alpha1: float, alpha1_rate: float,
               theta2: float, theta2_d: float, translation=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
               theta2_dd_offset: float = 0.0, rotate_about_m: float = 0.0) -> float:
        """The searched part of theta2'' [rad/s^2] for the next step.

        ``translation`` = (y2, z2, y2', z2', y2'', z2''): the platform's translation, its
        acceleration held over the look-ahead (what the pendulum commands in the 3DOF-FMPA).
        ``theta2_dd_offset``: a feedforward added to the searched value (the applied theta2'' is
        their sum); the search evaluates L with the sum.
        ``rotate_about_m``: the tray turns about a point this far above its surface; the platform adds
        the translation r (sin theta2, 1 - cos theta2) that this takes (0: about the tray's centre).
        """
        p = self.p
        contact, point_cost = self._contact, self._cost
        cos, sin = math.cos, math.sin
        y2, z2, y2_d, z2_d, y2_dd, z2_dd = translation
        points = []
        for tau in p.horizon_points_s:
            k = tau if p.predict else 0.0
            ka = tau if p.predict_alpha1 else 0.0
            points.append((
                tau, f_y + f_y_rate * k, f_z + f_z_rate * k,
                omega1 + alpha1 * tau + 0.5 * alpha1_rate * ka * tau, alpha1 + alpha1_rate * ka,
                y2 + y2_d * tau + 0.5 * y2_dd * tau * tau, z2 + z2_d * tau + 0.5 * z2_dd * tau * tau,
                y2_d + y2_dd * tau, z2_d + z2_dd * tau,
            ))
        alpha_prev = self.alpha_prev
        weight = p.smoothing_weight
        r = rotate_about_m

        def look_ahead_cost(searched: float) -> float:
            total = weight * (searched - alpha_prev) ** 2
            alpha = searched + theta2_dd_offset
            for tau, fy, fz, w1, a1, y, z, yd, zd in points:
                th = theta2 + theta2_d * tau + 0.5 * alpha * tau * tau
                th_d = theta2_d + alpha * tau
                ydd, zdd = y2_dd, z2_dd
                if r:
                    c, s_ = cos(th), sin(th)
                    y, z = y + r * s_, z + r * (1.0 - c)
                    yd, zd = yd + r * c * th_d, zd + r * s_ * th_d
                    ydd, zdd = ydd + r * (c * alpha - s_ * th_d * th_d), zdd + r * (s_ * alpha + c * th_d * th_d)
                f_t, f_n, _m_r, _mu, n_min = contact(fy, fz, w1, a1, y, z, th, yd, zd, th_d, ydd, zdd, alpha)
                ay, az = (y if y >= 0.0 else -y), (z if z >= 0.0 else -z)
                total += point_cost(f_t, f_n, n_min, th, th_d, ay if ay > az else az)
            return total

        a_max = self.limits.theta2_acc_max_rad_s2
        step = p.tilt_jerk_max_rad_s3 * dt_s
        lo = max(-a_max, alpha_prev - step)
        hi = min(a_max, alpha_prev + step)
        if lo > hi:  # previous choice outside the current bounds (limits changed): re-enter them
            lo, hi = (-a_max, min(a_max, -a_max + 2 * step)) if alpha_prev < 0 else (max(-a_max, a_max - 2 * step), a_max)
        result = brent_bounded(look_ahead_cost, lo, hi, p.xtol_rad_s2, p.max_evaluations)
        self.alpha_prev = result.x
        self.steps += 1
        self.evaluations_total += result.evaluations
        self.evaluations_max = max(self.evaluations_max, result.evaluations)
        self.unconverged += not result.converged
        return result.x

    def diagnostics(self) -> dict:
        return {
            "fmpa_evaluations_max": self.evaluations_max,
            "fmpa_evaluations_mean": self.evaluations_total / self.steps if self.steps else 0.0,
            "fmpa_unconverged_steps": self.unconverged,
        }


class FmpaPlanner(Planner):
    """1-DOF FMPA: tilt only (y2 = z2 = 0)."""

    name = "fmpa"

    def __init__(self, params: FmpaParams = FmpaParams(), model: ObjectParams = ObjectParams(),
                 cost: CostParams = CostParams(), limits: PlatformLimits = PlatformLimits()):
        self.params = params
        self.core = FmpaCore(params, model, cost, limits)

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        self.core.reset()
        self.predictor = InputPredictor(dt_s, self.params.rate_filter_hz)

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        fy_rate, fz_rate, a1_rate = self.predictor.rates(u)
        alpha = self.core.choose(self.dt_s, float(u.f_vehicle[0]), float(u.f_vehicle[1]), fy_rate, fz_rate,
                                 float(u.omega1_rad_s), float(u.alpha1_rad_s2), a1_rate,
                                 float(state.q[2]), float(state.qd[2]))
        return np.array([0.0, 0.0, alpha])

    def diagnostics(self) -> dict:
        return self.core.diagnostics()
