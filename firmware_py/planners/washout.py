"""Baselines: the unactuated tray and the classical washout filter turned round to cancel.

Washout (Reid and Nahon's classical algorithm, as Graf and Dillmann used it for this device), here
fed the vehicle-frame specific force f and pitch rate, and producing platform accelerations:

- translational channel: y2'' = -HP2(f_y), z2'' = -HP2(f_z) (the second-order high-passed specific
  force, cancelled), plus a return-to-centre spring-damper on y2, z2 (the classical third-order
  washout's extra high-pass, written as its equivalent state feedback);
- tilt coordination: the tray turns towards the low-passed specific force, theta_tc = -atan2(LP2(f_y),
  LP2(f_z)), limited in angle and rate;
- rotational channel: the high-passed pitch rate is cancelled: theta_rot' = -HP1(omega1).

The tilt reference theta_tc + theta_rot is tracked by a critically damped second-order law.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..filters import highpass1, highpass2, lowpass2
from ..model import PlanarMotion
from .base import Planner, VehicleInput

__all__ = ["UnactuatedPlanner", "WashoutParams", "WashoutPlanner"]


class UnactuatedPlanner(Planner):
    """The flat, still tray: O(t) = 0 (the baseline)."""

    name = "unactuated"

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        return np.zeros(3)


@dataclass(frozen=True)
class WashoutParams:
    """Washout filter parameters (frequencies in Hz, angles in rad).

    Defaults are chosen for a platform with +-5 cm of stroke: the translational high-pass at 1 Hz
    keeps a 4 m/s^2 onset within the stroke with the 0.4 Hz return to centre; the tilt coordination
    low-pass at 1 Hz with a 0.5 rad/s rate limit is the usual "below the perception threshold" style
    of a motion simulator, which here means the tilt lags the acceleration.
    """

    translational_hp_hz: float = 1.0
    translational_hp_zeta: float = 1.0
    return_to_centre_hz: float = 0.4
    return_to_centre_zeta: float = 1.0
    tilt_lp_hz: float = 1.0
    tilt_lp_zeta: float = 1.0
    tilt_rate_limit_rad_s: float = 0.5
    tilt_limit_rad: float = math.radians(25.0)
    rotational_hp_hz: float = 0.3
    tilt_tracking_hz: float = 4.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.washout.{name} must be a positive number, got {value!r}")


class WashoutPlanner(Planner):
    """Classical washout for cancellation (see the module docstring)."""

    name = "washout"
    translates = True

    def __init__(self, params: WashoutParams = WashoutParams()):
        self.p = params

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        p, fs = self.p, 1.0 / dt_s
        self.hp_y = highpass2(p.translational_hp_hz, fs, p.translational_hp_zeta)
        self.hp_z = highpass2(p.translational_hp_hz, fs, p.translational_hp_zeta)
        self.lp_y = lowpass2(p.tilt_lp_hz, fs, p.tilt_lp_zeta)
        self.lp_z = lowpass2(p.tilt_lp_hz, fs, p.tilt_lp_zeta)
        self.hp_rate = highpass1(p.rotational_hp_hz, fs)
        self.theta_tc = 0.0
        self.theta_tc_rate = 0.0
        self.theta_rot = 0.0
        self.theta_rot_rate = 0.0
        self._first = True

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        p, dt = self.p, self.dt_s
        f_y, f_z = float(u.f_vehicle[0]), float(u.f_vehicle[1])
        if self._first:  # start the filters at steady state for the first reading
            for filt, x0 in ((self.lp_y, f_y), (self.lp_z, f_z), (self.hp_y, f_y), (self.hp_z, f_z)):
                filt.reset(x0)
            self.hp_rate.reset(u.omega1_rad_s)
            self._first = False
        # Translational channel: cancel the high-passed specific force, wash out to centre.
        w_c = 2.0 * math.pi * p.return_to_centre_hz
        centre = -(w_c**2) * state.q[:2] - 2.0 * p.return_to_centre_zeta * w_c * state.qd[:2]
        a_trans = -np.array([self.hp_y(f_y), self.hp_z(f_z)]) + centre
        # Tilt coordination: rate-limited tilt towards the low-passed specific force.
        target = -math.atan2(self.lp_y(f_y), self.lp_z(f_z))
        target = min(max(target, -p.tilt_limit_rad), p.tilt_limit_rad)
        rate = min(max((target - self.theta_tc) / dt, -p.tilt_rate_limit_rad_s), p.tilt_rate_limit_rad_s)
        self.theta_tc += rate * dt
        self.theta_tc_rate = rate
        # Rotational channel: cancel the high-passed pitch rate.
        self.theta_rot_rate = -self.hp_rate(u.omega1_rad_s)
        self.theta_rot += self.theta_rot_rate * dt
        ref = self.theta_tc + self.theta_rot
        ref_rate = self.theta_tc_rate + self.theta_rot_rate
        w_t = 2.0 * math.pi * p.tilt_tracking_hz
        a_tilt = w_t**2 * (ref - state.q[2]) + 2.0 * w_t * (ref_rate - state.qd[2])
        return np.array([a_trans[0], a_trans[1], a_tilt])
