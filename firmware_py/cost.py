"""Performance function L (paper eq. 5, docs/PHYSICS.md).

    L = c1 (f_t/f_n)^2 - c2 f_n
        - c3 atan(c4 (f_n - f_n_limit))
        - c5 atan(c6 (n_min - n_min_limit))
        + c7 atan(c8 (|f_t/f_n| - mu_s))
        + c9 atan(c10 (|theta2| - theta2_limit))
        + c11 atan(c12 (|theta2'| - theta2_rate_limit))
        + c13 atan(c14 (stroke - stroke_limit))          (3-DOF only: stroke = max(|y2|, |z2|))

Each atan term is a smooth barrier: nearly flat (about -c pi/2) well inside its limit, a step of
height c pi across it. Lower is better. Why the defaults are what they are:

- ``c1 = 1``: the main objective is the required friction mu^2 (dimensionless).
- ``c2 = 1e-3``: a faint reward for normal force; large enough to break ties towards pressing the
  object onto the tray, small enough that it never trades friction for pressure (f_n ~ 10 m/s^2
  gives 0.01, a tilt change of 1 deg changes it by 2e-4).
- the barriers' weights (``c3, c5, c7, c9, c11, c13``) are 0.02..0.05, so crossing a limit costs
  0.06..0.16, worth more than mu = 0.25..0.4 of friction, while their slopes (``c4, c6, ...``) are
  steep enough that, at the distance from their limits where the default scenarios operate
  (e.g. the 22 deg g-tilt of a 4 m/s^2 acceleration vs the 25 deg limit), they pull on the
  solution by less than 0.005 of mu. The platform limiter enforces the hard limits regardless.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import numpy as np

from .model import ContactForces

__all__ = ["CostParams", "performance", "performance3d", "performance_scalar", "performance_scalar_fn"]

_F_N_FLOOR = 1e-3  # m/s^2: keeps f_t / f_n finite at lift-off (where L is huge anyway)


@dataclass(frozen=True)
class CostParams:
    """Weights and limits of L. Units: f_n_limit, n_min_limit in m/s^2, angles in rad, stroke in m."""

    c1: float = 1.0
    c2: float = 1e-3
    c3: float = 0.05
    c4: float = 10.0
    c5: float = 0.05
    c6: float = 10.0
    c7: float = 0.05
    c8: float = 50.0
    c9: float = 0.02
    c10: float = 2000.0
    c11: float = 0.02
    c12: float = 200.0
    c13: float = 0.02
    c14: float = 2000.0
    f_n_limit: float = 2.0
    n_min_limit: float = 0.5
    theta2_limit: float = math.radians(25.0)
    theta2_rate_limit: float = 1.5
    stroke_limit: float = 0.05

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ValueError(f"cost.{f.name} must be finite, got {value!r}")
            if f.name.startswith("c") and value < 0.0:
                raise ValueError(f"cost.{f.name} must be >= 0, got {value!r}")
        for name in ("theta2_limit", "theta2_rate_limit", "stroke_limit"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"cost.{name} must be > 0, got {getattr(self, name)!r}")


def performance(
    contact: ContactForces, theta2, theta2_d, mu_s: float, cp: CostParams, stroke=0.0
) -> np.ndarray:
    """L for arrays of contact forces and platform states (vectorised; see the module docstring).

    ``stroke`` is max(|y2|, |z2|) [m] for 3-DOF motion (0 for tilting alone).
    """
    f_n_safe = np.maximum(contact.f_n, _F_N_FLOOR)
    ratio = contact.f_t / f_n_safe
    return (
        cp.c1 * ratio**2
        - cp.c2 * contact.f_n
        - cp.c3 * np.arctan(cp.c4 * (contact.f_n - cp.f_n_limit))
        - cp.c5 * np.arctan(cp.c6 * (contact.n_min - cp.n_min_limit))
        + cp.c7 * np.arctan(cp.c8 * (np.abs(ratio) - mu_s))
        + cp.c9 * np.arctan(cp.c10 * (np.abs(theta2) - cp.theta2_limit))
        + cp.c11 * np.arctan(cp.c12 * (np.abs(theta2_d) - cp.theta2_rate_limit))
        + cp.c13 * np.arctan(cp.c14 * (np.asarray(stroke) - cp.stroke_limit))
    )


def performance3d(f_tx, f_ty, f_n, m_x, mu, n_min, q2, qd2, mu_s: float, cp: CostParams) -> np.ndarray:
    """L of a 6-DOF run (arrays over time): the friction terms on the tangential magnitude
    |(f_tx, f_ty)| (the 3-D mu), the tilt terms on the tilt vector's norm |(rx2, ry2)| and rate,
    the stroke term on the largest translation |x2|, |y2|, |z2|. ``q2``, ``qd2``: (N, 6)
    platform coordinates and their derivatives. For planar motion it is :func:`performance`."""
    q2, qd2 = np.asarray(q2, dtype=float), np.asarray(qd2, dtype=float)
    tangential = ContactForces(np.hypot(f_tx, f_ty), f_n, m_x, mu, n_min)
    return performance(tangential, np.hypot(q2[:, 3], q2[:, 4]), np.hypot(qd2[:, 3], qd2[:, 4]), mu_s, cp,
                       np.max(np.abs(q2[:, :3]), axis=1))


@functools.lru_cache(maxsize=16)
def performance_scalar_fn(cp: CostParams, mu_s: float):
    """:func:`performance_scalar` with the constants bound: ``fn(f_t, f_n, n_min, theta2, theta2_d,
    stroke) -> L``; closure locals instead of attribute look-ups for the planners' inner loop."""
    c1, c2, c3, c4, c5, c6, c7 = cp.c1, cp.c2, cp.c3, cp.c4, cp.c5, cp.c6, cp.c7
    c8, c9, c10, c11, c12, c13, c14 = cp.c8, cp.c9, cp.c10, cp.c11, cp.c12, cp.c13, cp.c14
    f_n_limit, n_min_limit = cp.f_n_limit, cp.n_min_limit
    theta2_limit, rate_limit, stroke_limit = cp.theta2_limit, cp.theta2_rate_limit, cp.stroke_limit
    atan, floor = math.atan, _F_N_FLOOR

    def fn(f_t, f_n, n_min, theta2, theta2_d, stroke=0.0):
        ratio = f_t / (f_n if f_n > floor else floor)
        return (
            c1 * ratio * ratio
            - c2 * f_n
            - c3 * atan(c4 * (f_n - f_n_limit))
            - c5 * atan(c6 * (n_min - n_min_limit))
            + c7 * atan(c8 * ((ratio if ratio >= 0.0 else -ratio) - mu_s))
            + c9 * atan(c10 * ((theta2 if theta2 >= 0.0 else -theta2) - theta2_limit))
            + c11 * atan(c12 * ((theta2_d if theta2_d >= 0.0 else -theta2_d) - rate_limit))
            + c13 * atan(c14 * (stroke - stroke_limit))
        )

    return fn


def performance_scalar(
    f_t: float, f_n: float, n_min: float, theta2: float, theta2_d: float, mu_s: float, cp: CostParams,
    stroke: float = 0.0,
) -> float:
    """Scalar twin of :func:`performance` for the online planners' inner loop (tested against it);
    hot loops should hold ``performance_scalar_fn(cp, mu_s)`` instead."""
    return performance_scalar_fn(cp, mu_s)(f_t, f_n, n_min, theta2, theta2_d, stroke)
