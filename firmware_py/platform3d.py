"""The 6-DOF platform limiter: a planner's 6-DOF acceleration command -> a motion within every limit.

The tray's pose relative to its neutral pose is ``q2 = (x2, y2, z2, rx2, ry2, rz2)`` (m, rad;
tray origin at (x2, y2, h0 + z2) in {2}, R_2 = Rz Ry Rx), as in :mod:`firmware_py.model3d`.

- Translation: a box, |x2|, |y2|, |z2| <= stroke, each with its rate and acceleration limit;
  yaw rz2 likewise with its own limits. Per axis the planar limiter's braking-distance rule
  (:class:`firmware_py.platform.PlatformLimiter`: narrow the acceleration to what still stops
  inside the position limit) is applied unchanged.
- Tilt: a cone, not a box. The tilt vector (rx2, ry2) is limited in norm, |(rx2, ry2)| <=
  tilt_max, so the angle between the tray's and the base's normals, acos(cos rx2 cos ry2), never
  exceeds tilt_max (it is at most the norm; 0.3 deg less on the diagonal at 25 deg). The braking
  rule acts on the radial component (towards the cone's edge), the rate and acceleration limits
  on the vector's norm; the tangential component moves freely within them.
- Legs: the pose through the full 6-DOF inverse kinematics (:mod:`firmware_py.kinematics`):
  every leg within its length range less a margin and within its rate limit, at the next pose and
  where the platform would come to rest if it braked from there; a pose that fails is replaced by
  the hardest stop the limits allow, and counted.

:class:`ScalarLegChecker3D` and :class:`ScalarPlatform3DLimiter` are the same in plain floats (the
control loop's fast path, a few tens of microseconds a step instead of a few hundred; the tests
compare them with the array forms step by step).

Pure: no I/O, no clock. The planar limiter (:mod:`firmware_py.platform`) keeps its planar meaning.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kinematics as kin
from .checks import is_finite_real
from .model3d import Motion6
from .platform import PlatformLimiter, PlatformLimits, _max_rate_towards, axis_bounds_scalar

__all__ = ["Platform3DLimits", "LegChecker3D", "Platform3DLimiter", "ScalarLegChecker3D", "ScalarPlatform3DLimiter",
           "tilt_angle_rad", "motion_limits_report"]

#: the box axes (x, y, z, rz) and the tilt axes (rx, ry) of q2
_BOX = np.array([0, 1, 2, 5])
_TILT = slice(3, 5)


def tilt_angle_rad(q2) -> np.ndarray:
    """The angle between the tray's normal and the base's [rad]: acos(cos rx2 cos ry2) (yaw does
    not tilt), for q2 (..., 6)."""
    q2 = np.asarray(q2, dtype=float)
    return np.arccos(np.clip(np.cos(q2[..., 3]) * np.cos(q2[..., 4]), -1.0, 1.0))


@dataclass(frozen=True)
class Platform3DLimits:
    """Limits of the 6-DOF platform motion about its neutral pose.

    Defaults: the planar limits (DESIGN.md section 4: tilt 25 deg, tilt rate 1.5 rad/s, stroke
    5 cm) with the tilt as a cone; the tray's yaw, which no planner needs (DESIGN.md section 10),
    within 10 deg at 1 rad/s.

    Attributes:
        tilt_max_rad, tilt_rate_max_rad_s, tilt_acc_max_rad_s2: norm limits of the tilt vector
            (rx2, ry2), its rate and its acceleration.
        yaw_max_rad, yaw_rate_max_rad_s, yaw_acc_max_rad_s2: rz2.
        stroke_max_m, stroke_rate_max_m_s, stroke_acc_max_m_s2: each of x2, y2, z2 (a box).
        leg_margin_m: every leg stays this far inside its length range.
    """

    tilt_max_rad: float = math.radians(25.0)
    tilt_rate_max_rad_s: float = 1.5
    tilt_acc_max_rad_s2: float = 20.0
    yaw_max_rad: float = math.radians(10.0)
    yaw_rate_max_rad_s: float = 1.0
    yaw_acc_max_rad_s2: float = 10.0
    stroke_max_m: float = 0.05
    stroke_rate_max_m_s: float = 0.5
    stroke_acc_max_m_s2: float = 8.0
    leg_margin_m: float = 0.002

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (is_finite_real(value) and (value > 0.0 or (name == "leg_margin_m" and value == 0.0))):
                raise ValueError(f"platform.limits3d.{name} must be a positive number, got {value!r}")

    @classmethod
    def from_planar(cls, p: PlatformLimits, **overrides) -> "Platform3DLimits":
        """The 6-DOF limits whose tilt and stroke limits are the planar ones."""
        values = dict(tilt_max_rad=p.theta2_max_rad, tilt_rate_max_rad_s=p.theta2_rate_max_rad_s,
                      tilt_acc_max_rad_s2=p.theta2_acc_max_rad_s2, stroke_max_m=p.stroke_max_m,
                      stroke_rate_max_m_s=p.stroke_rate_max_m_s, stroke_acc_max_m_s2=p.stroke_acc_max_m_s2,
                      leg_margin_m=p.leg_margin_m)
        values.update(overrides)
        return cls(**values)

    def box_arrays(self):
        """(q_max, qd_max, qdd_max) of the box axes x, y, z, rz."""
        s, y = (self.stroke_max_m, self.stroke_rate_max_m_s, self.stroke_acc_max_m_s2), \
            (self.yaw_max_rad, self.yaw_rate_max_rad_s, self.yaw_acc_max_rad_s2)
        return tuple(np.array([s[k], s[k], s[k], y[k]]) for k in range(3))


class _AxisBounds(PlatformLimiter):
    """The planar limiter's braking-distance rule (:meth:`PlatformLimiter.bounds`) on other axes."""

    def __init__(self, q_max, qd_max, qdd_max):  # no planar state: only ``bounds`` is used
        self.q_max, self.qd_max, self.qdd_max = q_max, qd_max, qdd_max


class LegChecker3D:
    """6-DOF platform states against the legs of a Stewart platform (full inverse kinematics)."""

    def __init__(self, geometry: kin.StewartGeometry, leg_rate_max_m_s: float, margin_m: float = 0.0):
        self.geometry = geometry
        self.leg_rate_max_m_s = float(leg_rate_max_m_s)
        self.margin_m = float(margin_m)
        self._neutral = np.array([0.0, 0.0, geometry.h0_m, 0.0, 0.0, 0.0])

    def pose6(self, q2) -> np.ndarray:
        """The kinematics' pose (tray origin in {2}, z including h0) of q2 (..., 6)."""
        return np.asarray(q2, dtype=float) + self._neutral

    def legs(self, q2) -> np.ndarray:
        """Leg lengths [m] of poses q2 (..., 6)."""
        return kin.inverse_kinematics(self.geometry, self.pose6(q2))

    def leg_rates(self, q2, qd2) -> np.ndarray:
        """Leg rates [m/s] = J(pose) qd2 (qd2: time derivatives of the coordinates), (..., 6)."""
        jac = kin.jacobian(self.geometry, self.pose6(q2))
        return np.einsum("...ij,...j->...i", jac, np.asarray(qd2, dtype=float))

    def in_range(self, q2) -> bool:
        lengths = self.legs(q2)
        g = self.geometry
        return bool(np.all(lengths >= g.leg_min_m + self.margin_m) and np.all(lengths <= g.leg_max_m - self.margin_m))

    def ok(self, q2, qd2) -> bool:
        return self.in_range(q2) and bool(np.all(np.abs(self.leg_rates(q2, qd2)) <= self.leg_rate_max_m_s))


class Platform3DLimiter:
    """Integrates 6-DOF acceleration commands into a limited platform motion (constant
    acceleration per step). ``state`` is the :class:`Motion6` at the start of the next step."""

    BRAKE_SHARE = PlatformLimiter.BRAKE_SHARE

    def __init__(self, limits: Platform3DLimits = Platform3DLimits(), leg_checker: LegChecker3D | None = None):
        self.limits = limits
        self.leg_checker = leg_checker
        self._box = _AxisBounds(*limits.box_arrays())
        self._acc_max = np.array([limits.stroke_acc_max_m_s2] * 3 + [limits.tilt_acc_max_rad_s2] * 2
                                 + [limits.yaw_acc_max_rad_s2])
        self.reset()

    def reset(self, state: Motion6 | None = None) -> None:
        self.state = Motion6.zeros() if state is None else Motion6(*(np.array(a, float) for a in state))
        self.clamped_steps = 0
        self.leg_interventions = 0

    def _tilt_acceleration(self, tau, tau_d, a_cmd, dt: float) -> np.ndarray:
        """The tilt vector's acceleration: the command within the acceleration norm, the radial
        braking rule towards the cone's edge and the rate norm."""
        lim = self.limits
        a = np.array(a_cmd, dtype=float)
        a_max, w_max, t_max = lim.tilt_acc_max_rad_s2, lim.tilt_rate_max_rad_s, lim.tilt_max_rad
        norm = math.hypot(a[0], a[1])
        if norm > a_max:
            a *= a_max / norm
        radius = math.hypot(tau[0], tau[1])
        if radius > 1e-12:
            u = tau / radius
        else:
            speed = math.hypot(tau_d[0], tau_d[1])
            u = tau_d / speed if speed > 1e-12 else None
        if u is not None:
            v_r = float(tau_d @ u)
            # moving along the edge also carries the tilt outwards: r'' = a_r + v_t^2 / r, with r
            # at least half the cone (near the centre the split into v_r and v_t is singular:
            # v_t^2 / r grew without bound and braked a tilt passing the centre far from the edge)
            v_t_sq = max(float(tau_d @ tau_d) - v_r * v_r, 0.0)
            centripetal = v_t_sq / max(radius, 0.5 * t_max)
            coast = radius + v_r * dt
            u_hi = min(w_max, float(_max_rate_towards(np.array(t_max - coast), np.array(v_r),
                                                      np.array(self.BRAKE_SHARE * a_max), dt)))
            hi_r = max((u_hi - v_r) / dt, -a_max) if math.isfinite(u_hi) else -a_max
            a_r = float(a @ u) + centripetal
            if a_r > hi_r:
                a += (hi_r - a_r) * u
        return self._tilt_guard(tau, tau_d, a, dt)

    def _tilt_guard(self, tau, tau_d, a, dt: float) -> np.ndarray:
        """The rate norm at the step's end, and its end point on the cone at most (the rules act
        on the rate and are exact to first order in dt only): the end point is pulled back along
        its radius. Twice, so the rate's residual excess is of second order."""
        w_max, t_max = self.limits.tilt_rate_max_rad_s, self.limits.tilt_max_rad
        for _ in range(2):
            v_next = tau_d + a * dt
            speed = math.hypot(v_next[0], v_next[1])
            if speed > w_max:
                a = (v_next * (w_max / speed) - tau_d) / dt
            end = tau + tau_d * dt + 0.5 * a * dt * dt
            r_end = math.hypot(end[0], end[1])
            if r_end > t_max:
                a = a - (1.0 - t_max / r_end) * end / (0.5 * dt * dt)
        return a

    def _stop(self, q, qd, lo, hi, dt: float) -> np.ndarray:
        """The hardest stop the limits allow."""
        a = np.zeros(6)
        a[_BOX] = np.clip(-qd[_BOX] / dt, lo, hi)
        # the tilt's stop within the acceleration norm, and still under the cone's braking rule
        a[_TILT] = self._tilt_acceleration(q[_TILT], qd[_TILT], -qd[_TILT] / dt, dt)
        return a

    def step(self, qdd_cmd, dt: float) -> Motion6:
        """Apply ``qdd_cmd`` (6,) [m/s^2, rad/s^2] from the current state for ``dt`` seconds;
        returns the state at the start of the step with the acceleration actually applied (the
        row to score) and advances. Raises ValueError on a command that is not 6 finite numbers."""
        cmd = np.asarray(qdd_cmd, dtype=float)
        if cmd.shape != (6,) or not np.all(np.isfinite(cmd)):
            raise ValueError(f"acceleration command must be 6 finite numbers, got {qdd_cmd!r}")
        if not (dt > 0.0):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        q, qd = self.state.q, self.state.qd
        lo, hi = self._box.bounds(q[_BOX], qd[_BOX], dt)
        qdd = np.empty(6)
        qdd[_BOX] = np.clip(cmd[_BOX], lo, hi)
        qdd[_TILT] = self._tilt_acceleration(q[_TILT], qd[_TILT], cmd[_TILT], dt)
        if np.any(np.abs(qdd - cmd) > 1e-12 * (1.0 + np.abs(cmd))):
            self.clamped_steps += 1
        q_next = q + qd * dt + 0.5 * qdd * dt * dt
        qd_next = qd + qdd * dt
        if self.leg_checker is not None:
            stop_next = q_next + qd_next * np.abs(qd_next) / (2.0 * self.BRAKE_SHARE * self._acc_max)
            if not (self.leg_checker.ok(q_next, qd_next) and self.leg_checker.in_range(stop_next)):
                self.leg_interventions += 1
                qdd = self._stop(q, qd, lo, hi, dt)
                q_next = q + qd * dt + 0.5 * qdd * dt * dt
                qd_next = qd + qdd * dt
        applied = Motion6(q.copy(), qd.copy(), qdd)
        self.state = Motion6(q_next, qd_next, np.zeros(6))
        return applied


# ---------------------------------------------------------------------------------------------
# Scalar fast path of the leg checker and the limiter (the tests compare them step by step)
# ---------------------------------------------------------------------------------------------

class ScalarLegChecker3D:
    """Drop-in for :class:`LegChecker3D` in plain floats (:class:`firmware_py.kinematics.LegKinematics6`)."""

    def __init__(self, geometry: kin.StewartGeometry, leg_rate_max_m_s: float, margin_m: float = 0.0):
        self.geometry = geometry
        self.kin = kin.LegKinematics6(geometry)
        self.leg_rate_max_m_s = float(leg_rate_max_m_s)
        self.margin_m = float(margin_m)
        self._lo = geometry.leg_min_m + self.margin_m
        self._hi = geometry.leg_max_m - self.margin_m

    def legs(self, q2) -> np.ndarray:
        """Leg lengths [m] of one pose q2 (6,)."""
        return np.array(self.kin.lengths([float(v) for v in q2]))

    def leg_rates(self, q2, qd2) -> np.ndarray:
        return np.array(self.kin.motion([float(v) for v in q2], [float(v) for v in qd2])[1])

    def in_range(self, q2) -> bool:
        lo, hi = self._lo, self._hi
        for length in self.kin.lengths(q2):
            if length < lo or length > hi:
                return False
        return True

    def ok(self, q2, qd2) -> bool:
        lengths, rates, _ = self.kin.motion(q2, qd2)
        lo, hi, vmax = self._lo, self._hi, self.leg_rate_max_m_s
        for length in lengths:
            if length < lo or length > hi:
                return False
        for rate in rates:
            if rate > vmax or rate < -vmax:
                return False
        return True


class ScalarPlatform3DLimiter(Platform3DLimiter):
    """:class:`Platform3DLimiter` with ``step`` on plain floats: the same box bounds
    (:func:`firmware_py.platform.axis_bounds_scalar`), tilt cone rules, integration and leg check."""

    def __init__(self, limits: Platform3DLimits = Platform3DLimits(), leg_checker=None):
        super().__init__(limits, leg_checker)
        q_max, qd_max, qdd_max = (a.tolist() for a in limits.box_arrays())
        self._box_l = tuple(zip((0, 1, 2, 5), q_max, qd_max, qdd_max))
        self._acc_max_l = self._acc_max.tolist()
        self._zeros6 = [0.0] * 6

    def _tilt_acceleration_scalar(self, t0: float, t1: float, v0: float, v1: float, a0: float, a1: float,
                                  dt: float) -> tuple[float, float]:
        """:meth:`Platform3DLimiter._tilt_acceleration` and its guard on floats."""
        lim = self.limits
        a_max, w_max, t_max = lim.tilt_acc_max_rad_s2, lim.tilt_rate_max_rad_s, lim.tilt_max_rad
        hypot = math.hypot
        norm = hypot(a0, a1)
        if norm > a_max:
            a0, a1 = a0 * (a_max / norm), a1 * (a_max / norm)
        radius = hypot(t0, t1)
        u0 = None
        if radius > 1e-12:
            u0, u1 = t0 / radius, t1 / radius
        else:
            speed = hypot(v0, v1)
            if speed > 1e-12:
                u0, u1 = v0 / speed, v1 / speed
        if u0 is not None:
            v_r = v0 * u0 + v1 * u1
            v_t_sq = max(v0 * v0 + v1 * v1 - v_r * v_r, 0.0)
            centripetal = v_t_sq / max(radius, 0.5 * t_max)
            coast = radius + v_r * dt
            brake = self.BRAKE_SHARE * a_max
            ad = brake * dt
            disc = ad * ad + 4.0 * (brake * v_r * dt + 2.0 * brake * (t_max - coast))
            u_hi = min(w_max, 0.5 * (-ad + math.sqrt(disc))) if disc >= 0.0 else -math.inf
            hi_r = max((u_hi - v_r) / dt, -a_max) if u_hi != -math.inf else -a_max
            a_r = a0 * u0 + a1 * u1 + centripetal
            if a_r > hi_r:
                a0, a1 = a0 + (hi_r - a_r) * u0, a1 + (hi_r - a_r) * u1
        half = 0.5 * dt * dt
        for _ in range(2):
            n0, n1 = v0 + a0 * dt, v1 + a1 * dt
            speed = hypot(n0, n1)
            if speed > w_max:
                a0, a1 = (n0 * (w_max / speed) - v0) / dt, (n1 * (w_max / speed) - v1) / dt
            e0, e1 = t0 + v0 * dt + half * a0, t1 + v1 * dt + half * a1
            r_end = hypot(e0, e1)
            if r_end > t_max:
                k = 1.0 - t_max / r_end
                a0, a1 = a0 - k * e0 / half, a1 - k * e1 / half
        return a0, a1

    def step(self, qdd_cmd, dt: float) -> Motion6:
        if len(qdd_cmd) != 6:
            raise ValueError(f"acceleration command must be 6 finite numbers, got {qdd_cmd!r}")
        cmd = [float(v) for v in qdd_cmd]
        for v in cmd:
            if v - v != 0.0:
                raise ValueError(f"acceleration command must be 6 finite numbers, got {qdd_cmd!r}")
        if not (dt > 0.0):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        q, qd = self.state.q.tolist(), self.state.qd.tolist()
        share = self.BRAKE_SHARE
        qdd = [0.0] * 6
        bounds = []
        for i, q_max, v_max, a_max in self._box_l:
            lo, hi = axis_bounds_scalar(q[i], qd[i], q_max, v_max, a_max, share, dt)
            bounds.append((i, lo, hi))
            qdd[i] = min(max(cmd[i], lo), hi)
        qdd[3], qdd[4] = self._tilt_acceleration_scalar(q[3], q[4], qd[3], qd[4], cmd[3], cmd[4], dt)
        for i in range(6):
            if abs(qdd[i] - cmd[i]) > 1e-12 * (1.0 + abs(cmd[i])):
                self.clamped_steps += 1
                break
        half = 0.5 * dt * dt
        q_next = [q[i] + qd[i] * dt + half * qdd[i] for i in range(6)]
        qd_next = [qd[i] + qdd[i] * dt for i in range(6)]
        checker = self.leg_checker
        if checker is not None:
            acc = self._acc_max_l
            stop_next = [q_next[i] + qd_next[i] * abs(qd_next[i]) / (2.0 * share * acc[i]) for i in range(6)]
            if not (checker.ok(q_next, qd_next) and checker.in_range(stop_next)):
                self.leg_interventions += 1
                for i, lo, hi in bounds:
                    qdd[i] = min(max(-qd[i] / dt, lo), hi)
                qdd[3], qdd[4] = self._tilt_acceleration_scalar(q[3], q[4], qd[3], qd[4], -qd[3] / dt,
                                                                -qd[4] / dt, dt)
                q_next = [q[i] + qd[i] * dt + half * qdd[i] for i in range(6)]
                qd_next = [qd[i] + qdd[i] * dt for i in range(6)]
        a = np.array((q, qd, qdd))
        applied = Motion6(a[0], a[1], a[2])
        b = np.array((q_next, qd_next, self._zeros6))
        self.state = Motion6(b[0], b[1], b[2])
        return applied


def motion_limits_report(motion: Motion6, limits: Platform3DLimits, checker: LegChecker3D | None = None,
                         tol: float = 1e-9) -> dict:
    """Peaks of a platform motion over a run (arrays (N, 6)) and whether any limit was exceeded.

    Keys: tilt_peak_rad (the normals' angle), tilt_norm_peak_rad, tilt_rate_peak_rad_s,
    yaw_peak_rad, stroke_peak_m, and with a checker leg_min_m, leg_max_m, leg_rate_peak_m_s;
    limits_exceeded (bool)."""
    q, qd = np.asarray(motion.q), np.asarray(motion.qd)
    out = {
        "tilt_peak_rad": float(np.max(tilt_angle_rad(q))),
        "tilt_norm_peak_rad": float(np.max(np.hypot(q[:, 3], q[:, 4]))),
        "tilt_rate_peak_rad_s": float(np.max(np.hypot(qd[:, 3], qd[:, 4]))),
        "yaw_peak_rad": float(np.max(np.abs(q[:, 5]))),
        "stroke_peak_m": float(np.max(np.abs(q[:, :3]))),
    }
    exceeded = (out["tilt_peak_rad"] > limits.tilt_max_rad + tol
                or out["tilt_rate_peak_rad_s"] > limits.tilt_rate_max_rad_s + tol
                or out["yaw_peak_rad"] > limits.yaw_max_rad + tol
                or out["stroke_peak_m"] > limits.stroke_max_m + tol)
    if checker is not None:
        legs = checker.legs(q)
        rates = checker.leg_rates(q, qd)
        g = checker.geometry
        out.update(leg_min_m=float(legs.min()), leg_max_m=float(legs.max()),
                   leg_rate_peak_m_s=float(np.max(np.abs(rates))))
        exceeded = exceeded or legs.min() < g.leg_min_m or legs.max() > g.leg_max_m \
            or out["leg_rate_peak_m_s"] > checker.leg_rate_max_m_s + tol
    out["limits_exceeded"] = bool(exceeded)
    return out
