"""Classical washout in 6-DOF, turned round to cancel (the 3-D twin of :mod:`..planners.washout`,
with its parameters, :class:`~firmware_py.planners.washout.WashoutParams`):

- translation: x2'', y2'', z2'' = -HP2(f_x, f_y, f_z) plus the return-to-centre spring-damper;
- tilt coordination: the tray normal turns towards the low-passed specific force (both horizontal
  axes at once, :func:`.base.tilt_towards`); the tilt vector's norm is limited (a cone) and so is
  the norm of its rate;
- rotation: the high-passed pitch and roll rates are cancelled (rx2' = -HP1(omega_x), ry2' =
  -HP1(omega_y)); the tray's yaw is held at 0.

The tilt reference is tracked by a critically damped second-order law per axis. For planar input
(f_x = 0, no roll or yaw) it reduces to the planar washout.
"""
from __future__ import annotations

import math

import numpy as np

from ..filters import highpass1, highpass2, lowpass2
from ..model3d import Motion6
from ..planners.washout import WashoutParams
from .base import Planner3D, VehicleInput3D, tilt_towards

__all__ = ["Washout3DPlanner"]


class Washout3DPlanner(Planner3D):
    name = "washout"

    def __init__(self, params: WashoutParams = WashoutParams()):
        self.p = params

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        p, fs = self.p, 1.0 / dt_s
        self.hp = [highpass2(p.translational_hp_hz, fs, p.translational_hp_zeta) for _ in range(3)]
        self.lp = [lowpass2(p.tilt_lp_hz, fs, p.tilt_lp_zeta) for _ in range(3)]
        self.hp_rate = [highpass1(p.rotational_hp_hz, fs) for _ in range(2)]
        self.tc = np.zeros(2)
        self.tc_rate = np.zeros(2)
        self.rot = np.zeros(2)
        self._first = True

    def step(self, u: VehicleInput3D, state: Motion6) -> np.ndarray:
        p, dt = self.p, self.dt_s
        f = [float(v) for v in u.f_vehicle]
        w = [float(u.omega1_rad_s[0]), float(u.omega1_rad_s[1])]
        if self._first:
            for filt, x0 in zip(self.lp + self.hp, f + f):
                filt.reset(x0)
            for filt, x0 in zip(self.hp_rate, w):
                filt.reset(x0)
            self._first = False
        w_c = 2.0 * math.pi * p.return_to_centre_hz
        centre = -(w_c**2) * state.q[:3] - 2.0 * p.return_to_centre_zeta * w_c * state.qd[:3]
        a_trans = -np.array([filt(v) for filt, v in zip(self.hp, f)]) + centre
        target = np.array(tilt_towards(*(filt(v) for filt, v in zip(self.lp, f)), p.tilt_limit_rad))
        step = target - self.tc
        norm = math.hypot(step[0], step[1])
        rate = step / dt if norm <= p.tilt_rate_limit_rad_s * dt else step / norm * p.tilt_rate_limit_rad_s
        self.tc = self.tc + rate * dt
        self.tc_rate = rate
        rot_rate = -np.array([filt(v) for filt, v in zip(self.hp_rate, w)])
        self.rot = self.rot + rot_rate * dt
        ref, ref_rate = self.tc + self.rot, self.tc_rate + rot_rate
        w_t = 2.0 * math.pi * p.tilt_tracking_hz
        a_tilt = w_t**2 * (ref - state.q[3:5]) + 2.0 * w_t * (ref_rate - state.qd[3:5])
        a_yaw = -(w_t**2) * state.q[5] - 2.0 * w_t * state.qd[5]
        return np.array([a_trans[0], a_trans[1], a_trans[2], a_tilt[0], a_tilt[1], a_yaw])
