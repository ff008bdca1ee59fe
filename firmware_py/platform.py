"""The platform limiter: turns a planner's acceleration command into a motion within every limit.

Each axis of the planar platform pose (y2, z2, theta2) has a position, rate and acceleration limit.
Per step the limiter narrows the commanded acceleration to the set from which the axis can still
stop inside its position limit with its acceleration limit (a braking-distance rule, solved exactly
for the constant-acceleration step), keeps the rate within its limit, integrates exactly, and then
checks the resulting pose through inverse kinematics: every leg inside its length range (less a
margin) and every leg's rate inside its limit. A pose that fails is replaced by the hardest stop the
limits allow, and the event is counted. All planners share this one mechanism.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import PlanarLegKinematics, StewartGeometry
from .model import PlanarMotion

__all__ = ["PlatformLimits", "PlatformLimiter", "LegChecker", "PlanarLegChecker", "ScalarPlatformLimiter",
           "axis_bounds_scalar"]


@dataclass(frozen=True)
class PlatformLimits:
    """Limits of the planar platform motion about its neutral pose (defaults: docs/PHYSICS.md).

    Attributes:
        theta2_max_rad, theta2_rate_max_rad_s, theta2_acc_max_rad_s2: tilt, tilt rate, tilt
            acceleration (alpha_max of the FMPA search).
        stroke_max_m, stroke_rate_max_m_s, stroke_acc_max_m_s2: translation in y2 and z2.
        leg_margin_m: the limiter keeps every leg this far inside its length range.
    """

    theta2_max_rad: float = math.radians(25.0)
    theta2_rate_max_rad_s: float = 1.5
    theta2_acc_max_rad_s2: float = 20.0
    stroke_max_m: float = 0.05
    stroke_rate_max_m_s: float = 0.5
    stroke_acc_max_m_s2: float = 8.0
    leg_margin_m: float = 0.002

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value > 0.0) and not (name == "leg_margin_m" and value == 0.0):
                raise ValueError(f"platform.limits.{name} must be a positive number, got {value!r}")

    @property
    def q_max(self) -> np.ndarray:
        return np.array([self.stroke_max_m, self.stroke_max_m, self.theta2_max_rad])

    @property
    def qd_max(self) -> np.ndarray:
        return np.array([self.stroke_rate_max_m_s, self.stroke_rate_max_m_s, self.theta2_rate_max_rad_s])

    @property
    def qdd_max(self) -> np.ndarray:
        return np.array([self.stroke_acc_max_m_s2, self.stroke_acc_max_m_s2, self.theta2_acc_max_rad_s2])


class LegChecker:
    """Checks planar platform states against the legs of a Stewart platform (inverse kinematics)."""

    def __init__(self, geometry, leg_rate_max_m_s: float, margin_m: float = 0.0):
        from . import kinematics

        self.k = kinematics
        self.geometry = geometry
        self.leg_rate_max_m_s = float(leg_rate_max_m_s)
        self.margin_m = float(margin_m)

    def legs(self, q2) -> np.ndarray:
        """Leg lengths [m] of planar poses q2 (..., 3)."""
        q2 = np.asarray(q2, dtype=float)
        pose = self.k.planar_to_pose6(q2[..., 0], q2[..., 1], q2[..., 2], self.geometry.h0_m)
        return self.k.inverse_kinematics(self.geometry, pose)

    def leg_rates(self, q2, qd2) -> np.ndarray:
        pose = self.k.planar_to_pose6(q2[0], q2[1], q2[2], self.geometry.h0_m)
        rates6 = np.array([0.0, qd2[0], qd2[1], qd2[2], 0.0, 0.0])
        return self.k.jacobian(self.geometry, pose) @ rates6

    def in_range(self, q2: np.ndarray) -> bool:
        """Every leg of pose q2 inside [leg_min + margin, leg_max - margin]."""
        lengths = self.legs(q2)
        g = self.geometry
        return not (np.any(lengths < g.leg_min_m + self.margin_m) or np.any(lengths > g.leg_max_m - self.margin_m))

    def ok(self, q2: np.ndarray, qd2: np.ndarray) -> bool:
        if not self.in_range(q2):
            return False
        return bool(np.all(np.abs(self.leg_rates(q2, qd2)) <= self.leg_rate_max_m_s))


def _max_rate_towards(distance: np.ndarray, v: np.ndarray, acc: np.ndarray, dt: float) -> np.ndarray:
    """Largest v_next (towards the limit) from which a stop at acc fits in ``distance``.

    Solves u^2 / (2 A) + (u - v) dt / 2 <= D for u; -inf where no such u exists (already past).
    """
    disc = (acc * dt) ** 2 + 4.0 * (acc * v * dt + 2.0 * acc * distance)
    with np.errstate(invalid="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
    return np.where(disc >= 0.0, 0.5 * (-acc * dt + root), -np.inf)


class PlatformLimiter:
    """Integrates acceleration commands into a limited platform motion (constant acceleration per step)."""

    #: the braking-distance rule uses this share of the acceleration limit, leaving room for the
    #: discrete steps of the stop itself.
    BRAKE_SHARE = 0.9

    def __init__(self, limits: PlatformLimits, leg_checker: LegChecker | None = None, translates: bool = True):
        self.limits = limits
        self.leg_checker = leg_checker
        self.active = np.array([translates, translates, True])
        self.q_max = limits.q_max
        self.qd_max = limits.qd_max
        self.qdd_max = limits.qdd_max
        self.reset()

    def reset(self, state: PlanarMotion | None = None) -> None:
        self.state = PlanarMotion.zeros() if state is None else PlanarMotion(*(np.array(a, float) for a in state))
        self.clamped_steps = 0
        self.leg_interventions = 0

    def bounds(self, q: np.ndarray, qd: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The admissible acceleration interval per axis for the next step."""
        a_max = self.qdd_max
        brake = self.BRAKE_SHARE * a_max
        coast = q + qd * dt
        u_hi = np.minimum(self.qd_max, _max_rate_towards(self.q_max - coast, qd, brake, dt))
        u_lo = np.maximum(-self.qd_max, -_max_rate_towards(self.q_max + coast, -qd, brake, dt))
        lo = np.maximum(-a_max, (u_lo - qd) / dt)
        hi = np.minimum(a_max, (u_hi - qd) / dt)
        stuck = lo > hi  # no admissible value: stop as hard as allowed
        if np.any(stuck):
            stop = np.clip(-qd / dt, -a_max, a_max)
            lo = np.where(stuck, stop, lo)
            hi = np.where(stuck, stop, hi)
        return lo, hi

    def step(self, qdd_cmd, dt: float) -> PlanarMotion:
        """Apply ``qdd_cmd`` (3,) from the current state for ``dt`` seconds; returns the state at the
        start of the step with the acceleration actually applied (the row to score), and advances."""
        qdd_cmd = np.asarray(qdd_cmd, dtype=float)
        if qdd_cmd.shape != (3,) or not np.all(np.isfinite(qdd_cmd)):
            raise ValueError(f"acceleration command must be 3 finite numbers, got {qdd_cmd!r}")
        q, qd = self.state.q, self.state.qd
        lo, hi = self.bounds(q, qd, dt)
        qdd = np.where(self.active, np.clip(qdd_cmd, lo, hi), 0.0)
        if np.any(qdd != np.where(self.active, qdd_cmd, 0.0)):
            self.clamped_steps += 1
        q_next = q + qd * dt + 0.5 * qdd * dt * dt
        qd_next = qd + qdd * dt
        # Check the next pose and the pose where the platform would come to rest if it braked from
        # there (braking-rule deceleration): checking the next pose alone lets a fast axis coast
        # through a leg limit, since the hard stop below cannot cancel its rate in one step.
        stop_next = q_next + qd_next * np.abs(qd_next) / (2.0 * self.BRAKE_SHARE * self.qdd_max)
        if self.leg_checker is not None and not (
            self.leg_checker.ok(q_next, qd_next) and self.leg_checker.in_range(stop_next)
        ):
            self.leg_interventions += 1
            # the hardest stop that the braking rule allows (it may ask for a slight reversal, the
            # discrete stop from a low rate would otherwise creep past the position limit)
            qdd = np.where(self.active, np.clip(-qd / dt, lo, hi), 0.0)
            q_next = q + qd * dt + 0.5 * qdd * dt * dt
            qd_next = qd + qdd * dt
        applied = PlanarMotion(q.copy(), qd.copy(), qdd)
        self.state = PlanarMotion(q_next, qd_next, np.zeros(3))
        return applied


# ---------------------------------------------------------------------------------------------
# Scalar fast path of the leg checker and the limiter (the tests compare them step by step)
# ---------------------------------------------------------------------------------------------

def axis_bounds_scalar(q: float, v: float, q_max: float, v_max: float, a_max: float, share: float,
                       dt: float) -> tuple[float, float]:
    """:meth:`PlatformLimiter.bounds` for one axis in plain floats: the admissible acceleration
    interval (lo, hi) for the next step of an axis at position q, rate v, with limits q_max,
    v_max, a_max and the braking rule at ``share * a_max``."""
    brake = share * a_max
    coast = q + v * dt
    ad = brake * dt
    # _max_rate_towards(q_max - coast, v, brake, dt) and its mirror
    disc = ad * ad + 4.0 * (brake * v * dt + 2.0 * brake * (q_max - coast))
    r_hi = 0.5 * (-ad + math.sqrt(disc)) if disc >= 0.0 else -math.inf
    disc = ad * ad + 4.0 * (brake * -v * dt + 2.0 * brake * (q_max + coast))
    r_lo = 0.5 * (-ad + math.sqrt(disc)) if disc >= 0.0 else -math.inf
    u_hi = min(v_max, r_hi)
    u_lo = max(-v_max, -r_lo)
    lo = max(-a_max, (u_lo - v) / dt)
    hi = min(a_max, (u_hi - v) / dt)
    if lo > hi:
        lo = hi = min(max(-v / dt, -a_max), a_max)
    return lo, hi


class PlanarLegChecker:
    """Drop-in for :class:`firmware_py.platform.LegChecker` on the scalar fast path."""

    def __init__(self, geometry: StewartGeometry, leg_rate_max_m_s: float, margin_m: float = 0.0):
        self.kin = PlanarLegKinematics(geometry)
        self.geometry = geometry
        self.leg_rate_max_m_s = float(leg_rate_max_m_s)
        self.margin_m = float(margin_m)
        self._lo = geometry.leg_min_m + self.margin_m
        self._hi = geometry.leg_max_m - self.margin_m

    def legs(self, q2) -> np.ndarray:
        return np.array(self.kin.lengths(float(q2[0]), float(q2[1]), float(q2[2])))

    def in_range(self, q2) -> bool:
        lo, hi = self._lo, self._hi
        for length in self.kin.lengths(float(q2[0]), float(q2[1]), float(q2[2])):
            if length < lo or length > hi:
                return False
        return True

    def ok(self, q2, qd2) -> bool:
        """in_range(q2) and every leg rate (``kin.rates``) within leg_rate_max_m_s."""
        if not self.in_range(q2):
            return False
        vmax = self.leg_rate_max_m_s
        for rate in self.kin.rates(float(q2[0]), float(q2[1]), float(q2[2]),
                                   float(qd2[0]), float(qd2[1]), float(qd2[2])):
            if abs(rate) > vmax:
                return False
        return True


class ScalarPlatformLimiter(PlatformLimiter):
    """:class:`firmware_py.platform.PlatformLimiter` with ``step`` on plain floats.

    The same braking-distance bounds, clamping, integration and leg check (the tests compare
    it with the numpy original step by step); three axes in a float loop cost a fraction of
    the numpy calls' fixed overhead.
    """

    def __init__(self, limits: PlatformLimits, leg_checker=None, translates: bool = True):
        super().__init__(limits, leg_checker, translates)
        self._active_l = [bool(a) for a in self.active]
        self._q_max_l = [float(v) for v in self.q_max]
        self._qd_max_l = [float(v) for v in self.qd_max]
        self._a_max_l = [float(v) for v in self.qdd_max]
        self._zeros3 = np.zeros(3)
        self._zero_list3 = [0.0, 0.0, 0.0]

    def step(self, qdd_cmd, dt: float) -> PlanarMotion:
        if len(qdd_cmd) != 3:
            raise ValueError(f"acceleration command must be 3 finite numbers, got {qdd_cmd!r}")
        c0, c1, c2 = float(qdd_cmd[0]), float(qdd_cmd[1]), float(qdd_cmd[2])
        if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)):
            raise ValueError(f"acceleration command must be 3 finite numbers, got {qdd_cmd!r}")
        cmd = (c0, c1, c2)
        q, qd = self.state.q.tolist(), self.state.qd.tolist()
        share = self.BRAKE_SHARE
        qdd = [0.0, 0.0, 0.0]
        clamped = False
        for i in range(3):
            if not self._active_l[i]:
                continue
            lo, hi = axis_bounds_scalar(q[i], qd[i], self._q_max_l[i], self._qd_max_l[i], self._a_max_l[i],
                                        share, dt)
            value = min(max(cmd[i], lo), hi)
            if value != cmd[i]:
                clamped = True
            qdd[i] = value
        if clamped:
            self.clamped_steps += 1
        half = 0.5 * dt * dt
        q_next = [q[i] + qd[i] * dt + half * qdd[i] for i in range(3)]
        qd_next = [qd[i] + qdd[i] * dt for i in range(3)]
        checker = self.leg_checker
        if checker is not None:
            stop_next = [q_next[i] + qd_next[i] * abs(qd_next[i]) / (2.0 * share * self._a_max_l[i])
                         for i in range(3)]
            if not (checker.ok(q_next, qd_next) and checker.in_range(stop_next)):
                self.leg_interventions += 1
                for i in range(3):
                    a_max = self._a_max_l[i]
                    qdd[i] = min(max(-qd[i] / dt, -a_max), a_max) if self._active_l[i] else 0.0
                q_next = [q[i] + qd[i] * dt + half * qdd[i] for i in range(3)]
                qd_next = [qd[i] + qdd[i] * dt for i in range(3)]
        # one (3, 3) array per PlanarMotion, its rows the fields (distinct memory each)
        a = np.array((q, qd, qdd))
        applied = PlanarMotion(a[0], a[1], a[2])
        b = np.array((q_next, qd_next, self._zero_list3))
        self.state = PlanarMotion(b[0], b[1], b[2])
        return applied
