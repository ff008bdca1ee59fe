"""3DOF-FMPA generalised to 6-DOF: tilt about both axes towards the specific force, turning about
the object's centre of mass, and translation from a spherical pendulum (DESIGN.md section 10).

- Tilt. The target tilt (rx2*, ry2*) turns the tray normal along the specific force at the
  object's centre of mass Q (:func:`.base.tilt_towards`, capped to the cone): with the tray turning
  about Q that is where mu = 0. The target is the *input itself* (as in the planar 3DOF-FMPA,
  whose module docstring gives the measurements against a low band), carried to Q with the
  vehicle's rates and the pendulum's translation. The FMPA step chooses the tilt acceleration a
  (2-vector, held over the look-ahead) that minimises the predicted tilt error at the look-ahead
  points h_k, sum_k |tau + tau' h_k + a h_k^2 / 2 - (tau* + tau*' h_k)|^2, the target extrapolated
  linearly as the FMPA extrapolates its input. Small-angle mu is proportional to that error, so
  this is the FMPA's look-ahead search on mu^2, solved in closed form rather than by Brent's
  method (with look-ahead points 30 and 60 ms it acts as a PD law of about 4 Hz, damping 0.7),
  capped at the tilt acceleration limit so that the turn about Q below is computed for the
  acceleration actually applied. It is not the planar FMPA's search over L (whose other terms,
  normal force, tipping, limits, are left to the limiter here).
- Turning about Q: the tray origin adds r (e_z - n) with n = R_2 e_z the tray normal (planar:
  y2 = r sin theta2, z2 = r (1 - cos theta2)), r = dz by default, so the tilt does not push the
  object sideways.
- Translation: a spherical pendulum of length l hangs from a pivot l above Q, driven by the
  pivot's specific force (20 Hz low-pass) and the vehicle's rotation (Euler, Coriolis and
  centripetal terms); its bob's displacement from rest, l (d - d_rest), is the tray's (x2, y2,
  z2), tracked by a PD law with the bob's acceleration fed forward (planar: the Pendulum
  Algorithm).
- Residual translation: the tangential specific force at Q that the current tilt leaves
  (f_Q - (f_Q . n) n) is cancelled by translation, with a return to centre at
  ``residual_return_hz`` (0.5 Hz): the tilt takes the sustained part, the translation what the
  tilt cannot follow fast enough. Measured (ideal, mu_peak, without -> with): turn 0.0119 ->
  0.0084, lane-change 0.0199 -> 0.0124, side-sill 0.236 -> 0.143 (unactuated 0.165),
  brake-in-turn 0.028 -> 0.037, horizontal 0.0106 -> 0.0069; a 0.2 Hz return runs the sill into
  the stroke (0.77).
- The tray's yaw is held at 0.

The cone, the box and the legs are the limiter's (:mod:`firmware_py.platform3d`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..filters import lowpass2
from ..model3d import Motion6, Object3DParams, euler_body_rates
from ..planners.pendulum import PendulumParams
from ..platform3d import Platform3DLimits
from ..kinematics import rotation_matrix
from .base import Planner3D, VehicleInput3D, tilt_towards

__all__ = ["Fmpa3DParams", "SphericalPendulum", "Fmpa3DPlanner"]


@dataclass(frozen=True)
class Fmpa3DParams:
    """Attributes: horizon_points_s (the FMPA's look-ahead points [s]), target_rate_hz (low-pass of
    the target tilt's rate estimate [Hz]), rotate_about_m (the tray's turning point above its
    surface [m]; None: the object's centre of mass, dz), yaw_hold_hz (PD that holds rz2 = 0),
    residual_return_hz (the residual translation's return to centre [Hz]; None: no residual
    channel), target_lp_hz (a low-pass on the target's input [Hz]; None: the input itself),
    pendulum (length, damping, drive low-pass, tracking: ``[planner.fmpa3d.pendulum]``)."""

    horizon_points_s: tuple[float, ...] = (0.03, 0.06)
    target_lp_hz: float | None = None
    target_rate_hz: float = 20.0
    rotate_about_m: float | None = None
    yaw_hold_hz: float = 2.0
    residual_return_hz: float | None = 0.5
    pendulum: PendulumParams = field(default_factory=PendulumParams)

    def __post_init__(self) -> None:
        if not self.horizon_points_s or not all(math.isfinite(h) and h > 0 for h in self.horizon_points_s):
            raise ValueError(f"planner.fmpa3d.horizon_points_s must be positive numbers, got {self.horizon_points_s!r}")
        for name in ("target_rate_hz", "yaw_hold_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.fmpa3d.{name} must be a positive number, got {value!r}")
        if self.residual_return_hz is not None and not (math.isfinite(self.residual_return_hz) and self.residual_return_hz > 0):
            raise ValueError(f"planner.fmpa3d.residual_return_hz must be a positive number, got {self.residual_return_hz!r}")
        if self.target_lp_hz is not None and not (math.isfinite(self.target_lp_hz) and self.target_lp_hz > 0):
            raise ValueError(f"planner.fmpa3d.target_lp_hz must be a positive number, got {self.target_lp_hz!r}")
        if self.rotate_about_m is not None and not (math.isfinite(self.rotate_about_m) and self.rotate_about_m >= 0):
            raise ValueError(f"planner.fmpa3d.rotate_about_m must be >= 0, got {self.rotate_about_m!r}")


class SphericalPendulum:
    """A rod of length l from a pivot fixed in the vehicle, its direction d (unit, vehicle axes;
    at rest d = -f / |f|). Per unit mass, in the vehicle's rotating axes:

        l d'' = F - (F . d) d - l |d'|^2 d - 2 zeta w_p l d',  w_p = sqrt(g / l),
        F = -f_pivot - alpha x b - 2 omega x b' - omega x (omega x b),  b = l d.
    """

    def __init__(self, params: PendulumParams, g: float):
        self.p = params
        self.omega_p = math.sqrt(g / params.length_m)
        self.reset()

    def reset(self, f_pivot=None) -> None:
        if f_pivot is None:
            self.d = np.array([0.0, 0.0, -1.0])
        else:
            f = np.asarray(f_pivot, dtype=float)
            self.d = -f / np.linalg.norm(f)
        self.d_d = np.zeros(3)
        self.d_dd = np.zeros(3)

    def step(self, f_pivot, omega, alpha, dt: float) -> None:
        l = self.p.length_m
        b, b_d = l * self.d, l * self.d_d
        force = -np.asarray(f_pivot) - np.cross(alpha, b) - 2.0 * np.cross(omega, b_d) - np.cross(omega, np.cross(omega, b))
        tangential = force - (force @ self.d) * self.d
        self.d_dd = (tangential / l - (self.d_d @ self.d_d) * self.d
                     - 2.0 * self.p.damping * self.omega_p * self.d_d)
        # semi-implicit Euler, then back onto the sphere
        d_d = self.d_d + self.d_dd * dt
        d = self.d + d_d * dt
        d /= np.linalg.norm(d)
        self.d = d
        self.d_d = d_d - (d_d @ d) * d

    def bob(self):
        """The bob's displacement from rest l (d - (0, 0, -1)), its velocity and acceleration [m,
        m/s, m/s^2], vehicle axes."""
        l = self.p.length_m
        return l * (self.d + np.array([0.0, 0.0, 1.0])), l * self.d_d, l * self.d_dd


class Fmpa3DPlanner(Planner3D):
    """See the module docstring."""

    name = "fmpa3d"

    def __init__(self, params: Fmpa3DParams = Fmpa3DParams(), model: Object3DParams = Object3DParams(),
                 limits: Platform3DLimits = Platform3DLimits()):
        self.params = params
        self.model = model
        self.limits = limits
        self.r = model.dz if params.rotate_about_m is None else params.rotate_about_m
        h = np.asarray(params.horizon_points_s, dtype=float)
        self._w0 = float(np.sum(h**2 / 2.0))
        self._w1 = float(np.sum(h**3 / 2.0))
        self._den = float(np.sum(h**4 / 4.0))
        self._pivot = np.array([0.0, 0.0, model.h0 + model.dz + params.pendulum.length_m])
        self._q_rest = np.array([0.0, 0.0, model.h0 + model.dz])

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        fs = 1.0 / dt_s
        p = self.params
        self.drive = [lowpass2(min(p.pendulum.drive_hz, 0.45 * fs), fs) for _ in range(3)]
        self.rate_filter = [lowpass2(min(p.target_rate_hz, 0.45 * fs), fs) for _ in range(2)]
        self.target_filter = (None if p.target_lp_hz is None
                              else [lowpass2(min(p.target_lp_hz, 0.45 * fs), fs) for _ in range(3)])
        self.pendulum = SphericalPendulum(p.pendulum, self.model.g)
        self.target_prev = None
        self.residual = np.zeros((2, 3))  # the residual channel's reference position and rate
        self._first = True

    def _normal_terms(self, tau, tau_d, tau_dd):
        """n = R_2 e_z (yaw 0) and its first two time derivatives."""
        angles = np.array([tau[0], tau[1], 0.0])
        rot = rotation_matrix(*angles)
        w2, a2 = euler_body_rates(angles, np.array([tau_d[0], tau_d[1], 0.0]), np.array([tau_dd[0], tau_dd[1], 0.0]))
        e_z = np.array([0.0, 0.0, 1.0])
        return rot[:, 2], rot @ np.cross(w2, e_z), rot @ (np.cross(a2, e_z) + np.cross(w2, np.cross(w2, e_z)))

    def step(self, u: VehicleInput3D, state: Motion6) -> np.ndarray:
        dt, p = self.dt_s, self.params
        f = np.asarray(u.f_vehicle, dtype=float)
        w = np.asarray(u.omega1_rad_s, dtype=float)
        al = np.asarray(u.alpha1_rad_s2, dtype=float)
        # the pendulum: driven by the pivot's specific force (low-passed), the vehicle's rotation
        f_pivot = f + np.cross(al, self._pivot) + np.cross(w, np.cross(w, self._pivot))
        if self._first:
            for filt, x0 in zip(self.drive, f_pivot):
                filt.reset(float(x0))
            self.pendulum.reset(f_pivot)
        f_pivot = np.array([filt(float(v)) for filt, v in zip(self.drive, f_pivot)])
        self.pendulum.step(f_pivot, w, al, dt)
        bob, bob_d, bob_dd = self.pendulum.bob()
        # the target: the tray normal along the specific force at Q (Q moves with the bob)
        s = self._q_rest + bob
        f_q = f + np.cross(al, s) + np.cross(w, np.cross(w, s)) + 2.0 * np.cross(w, bob_d) + bob_dd
        if self.target_filter is not None:
            if self._first:
                for filt, x0 in zip(self.target_filter, f_q):
                    filt.reset(float(x0))
            f_q = np.array([filt(float(v)) for filt, v in zip(self.target_filter, f_q)])
        target = np.array(tilt_towards(f_q[0], f_q[1], f_q[2], self.limits.tilt_max_rad))
        if self._first:
            self.target_prev = target
            for filt in self.rate_filter:
                filt.reset(0.0)
            self._first = False
        target_d = np.array([filt(float(v)) for filt, v in zip(self.rate_filter, (target - self.target_prev) / dt)])
        self.target_prev = target
        # the FMPA's look-ahead choice, in closed form (module docstring)
        tau, tau_d = state.q[3:5], state.qd[3:5]
        a_tilt = (self._w0 * (target - tau) + self._w1 * (target_d - tau_d)) / self._den
        # within the tilt's acceleration limit, so that the turn about Q below is the one applied
        norm = math.hypot(a_tilt[0], a_tilt[1])
        if norm > self.limits.tilt_acc_max_rad_s2:
            a_tilt = a_tilt * (self.limits.tilt_acc_max_rad_s2 / norm)
        # turning about Q: the origin follows r (e_z - n) and its derivatives
        n, n_d, n_dd = self._normal_terms(tau, tau_d, a_tilt)
        r = self.r
        o = r * (np.array([0.0, 0.0, 1.0]) - n)
        ref, ref_d, ref_dd = bob + o, bob_d - r * n_d, bob_dd - r * n_dd
        if p.residual_return_hz is not None:
            # translation takes what the tilt does not: the tangential specific force at Q left by
            # the current tilt, cancelled, with a return to centre
            res = f_q - (f_q @ n) * n
            w_c = 2.0 * math.pi * p.residual_return_hz
            a_res = -res - w_c * w_c * self.residual[0] - 2.0 * w_c * self.residual[1]
            ref, ref_d, ref_dd = ref + self.residual[0], ref_d + self.residual[1], ref_dd + a_res
            self.residual[0] += self.residual[1] * dt + 0.5 * a_res * dt * dt
            self.residual[1] += a_res * dt
        w_t = 2.0 * math.pi * p.pendulum.tracking_hz
        a_trans = ref_dd + w_t * w_t * (ref - state.q[:3]) + 2.0 * w_t * (ref_d - state.qd[:3])
        w_y = 2.0 * math.pi * p.yaw_hold_hz
        a_yaw = -w_y * w_y * state.q[5] - 2.0 * w_y * state.qd[5]
        return np.array([a_trans[0], a_trans[1], a_trans[2], a_tilt[0], a_tilt[1], a_yaw])
