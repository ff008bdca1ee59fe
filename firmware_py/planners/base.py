"""The one planner interface, for online and offline planners alike.

Every control step ``t_k`` the caller hands the planner what it knows of the vehicle at ``t_k``
(:class:`VehicleInput`, vehicle frame) and the platform's state at ``t_k`` (fed back: in simulation the
ideal platform, in the firmware the reference it is tracking), and the planner returns the platform's
acceleration ``qdd2 = (y2'', z2'', theta2'')`` to hold over ``[t_k, t_k + dt)``. The platform limiter
(:mod:`firmware_py.platform`) then keeps it within the platform's limits.

Offline planners (``online = False``) also receive the whole input in :meth:`Planner.prepare` before
the run; online planners must not be given it, and a test proves they never look ahead.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..model import PlanarMotion

__all__ = ["VehicleInput", "VehicleInputSeries", "Planner", "PlannerError"]


class PlannerError(RuntimeError):
    """A planner could not produce a plan (e.g. an offline solve that failed)."""


@dataclass(frozen=True)
class VehicleInput:
    """What a planner knows of the vehicle at one instant, in the vehicle frame {2}.

    Attributes:
        t_s: time of the step [s].
        f_vehicle: specific force at the base centre, (f_y, f_z) in the vehicle frame [m/s^2];
            (0, g) at rest on level ground.
        omega1_rad_s: pitch rate theta1' [rad/s].
        alpha1_rad_s2: pitch acceleration theta1'' [rad/s^2].
        f_vehicle_rate: d/dt f_vehicle [m/s^3] if the source estimates it (the firmware's Kalman
            filter does), else None and the planner differentiates its own history.
        alpha1_rate_rad_s3: d/dt alpha1 if known, else None.
    """

    t_s: float
    f_vehicle: np.ndarray
    omega1_rad_s: float
    alpha1_rad_s2: float
    f_vehicle_rate: np.ndarray | None = None
    alpha1_rate_rad_s3: float | None = None


@dataclass(frozen=True)
class VehicleInputSeries:
    """The whole input of a run, for offline planners: arrays over the N control steps."""

    t_s: np.ndarray
    f_vehicle: np.ndarray
    omega1_rad_s: np.ndarray
    alpha1_rad_s2: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.size)

    def at(self, k: int) -> VehicleInput:
        return VehicleInput(float(self.t_s[k]), self.f_vehicle[k], float(self.omega1_rad_s[k]),
                            float(self.alpha1_rad_s2[k]))


class Planner(ABC):
    """Base of every motion planner.

    Class attributes: ``name`` (the ``--planner`` name), ``online`` (False: needs :meth:`prepare`),
    ``translates`` (True when it moves y2, z2 and not only theta2).
    """

    name: ClassVar[str]
    online: ClassVar[bool] = True
    translates: ClassVar[bool] = False

    def reset(self, dt_s: float) -> None:
        """Forget all history; the next step is the first of a run at the fixed step ``dt_s``."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)

    def prepare(self, series: VehicleInputSeries) -> None:
        """Give an offline planner the whole input; online planners refuse it."""
        raise PlannerError(f"planner {self.name!r} is online and must not see the future input")

    @abstractmethod
    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        """Platform acceleration (y2'', z2'', theta2'') [m/s^2, m/s^2, rad/s^2] for [t, t + dt)."""

    def diagnostics(self) -> dict:
        """Per-run figures worth reporting (iterations, solve time, ...)."""
        return {}
