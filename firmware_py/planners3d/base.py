"""The 6-DOF planner interface (the 3-D twin of :mod:`firmware_py.planners.base`).

Every control step the caller hands the planner what it knows of the vehicle (:class:`VehicleInput3D`,
vehicle axes) and the platform's state (:class:`~firmware_py.model3d.Motion6`, fed back), and the
planner returns the platform's acceleration ``(x2'', y2'', z2'', rx2'', ry2'', rz2'')`` to hold over
the step; :class:`firmware_py.platform3d.Platform3DLimiter` keeps it within the limits.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..model3d import Motion6

__all__ = ["VehicleInput3D", "Planner3D", "tilt_towards", "tilt_towards_rate"]


@dataclass(frozen=True)
class VehicleInput3D:
    """What a planner knows of the vehicle at one instant, vehicle axes {2}.

    Attributes:
        t_s: time of the step [s].
        f_vehicle: specific force at the base centre (f_x, f_y, f_z) [m/s^2]; (0, 0, g) at rest.
        omega1_rad_s: the vehicle's angular velocity (body axes: x pitch, y roll, z yaw) [rad/s].
        alpha1_rad_s2: its angular acceleration (body axes) [rad/s^2].
        f_vehicle_rate: d/dt f_vehicle (vehicle axes) [m/s^3] if the source estimates it (the
            firmware's Kalman filter does), else None and a planner that needs it differentiates
            its own history.
        alpha1_rate_rad_s3: d/dt alpha1 (body axes) [rad/s^3] if known, else None.
    """

    t_s: float
    f_vehicle: np.ndarray
    omega1_rad_s: np.ndarray
    alpha1_rad_s2: np.ndarray
    f_vehicle_rate: np.ndarray | None = None
    alpha1_rate_rad_s3: np.ndarray | None = None


class Planner3D(ABC):
    """Base of every 6-DOF planner (``name``: its name; ``online``: causal)."""

    name: ClassVar[str]
    online: ClassVar[bool] = True

    def reset(self, dt_s: float) -> None:
        """Forget all history; the next step is the first of a run at the fixed step ``dt_s``."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)

    @abstractmethod
    def step(self, u: VehicleInput3D, state: Motion6) -> np.ndarray:
        """Platform acceleration (6,) for [t, t + dt)."""

    def diagnostics(self) -> dict:
        return {}


def tilt_towards(f_x: float, f_y: float, f_z: float, tilt_max_rad: float) -> tuple[float, float]:
    """The tilt (rx2, ry2) whose tray normal R_2 e_z = (sin ry cos rx, -sin rx, cos ry cos rx)
    points along the specific force f (vehicle axes), its norm capped at ``tilt_max_rad`` (the
    cone). Planar (f_x = 0): rx2 = -atan2(f_y, f_z), the planar g-tilt."""
    rx = -math.atan2(f_y, math.hypot(f_x, f_z))
    ry = math.atan2(f_x, f_z)
    norm = math.hypot(rx, ry)
    if norm > tilt_max_rad:
        rx, ry = rx * tilt_max_rad / norm, ry * tilt_max_rad / norm
    return rx, ry


def tilt_towards_rate(f_x: float, f_y: float, f_z: float, fd_x: float, fd_y: float, fd_z: float,
                      tilt_max_rad: float) -> tuple[float, float, float, float]:
    """:func:`tilt_towards` of f and its time derivative for the force rate f' [m/s^3] (vehicle
    axes): (rx2, ry2, rx2', ry2') [rad, rad/s]. On the cone (capped) the rate is the unclipped
    rate's tangential part, scaled as the tilt is. f must not be 0 (|f| ~ g in practice)."""
    h_sq = f_x * f_x + f_z * f_z
    h = math.sqrt(h_sq)
    rx = -math.atan2(f_y, h)
    ry = math.atan2(f_x, f_z)
    h_d = (f_x * fd_x + f_z * fd_z) / h
    rxd = -(h * fd_y - f_y * h_d) / (f_y * f_y + h_sq)
    ryd = (f_z * fd_x - f_x * fd_z) / h_sq
    norm = math.hypot(rx, ry)
    if norm > tilt_max_rad:
        scale = tilt_max_rad / norm
        radial = (rx * rxd + ry * ryd) / (norm * norm)
        rx, ry, rxd, ryd = rx * scale, ry * scale, (rxd - rx * radial) * scale, (ryd - ry * radial) * scale
    return rx, ry, rxd, ryd
