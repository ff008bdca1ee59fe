"""The flat, still tray in 6-DOF: O(t) = 0 (the baseline)."""
from __future__ import annotations

import numpy as np

from ..model3d import Motion6
from .base import Planner3D, VehicleInput3D

__all__ = ["Unactuated3DPlanner"]


class Unactuated3DPlanner(Planner3D):
    name = "unactuated"

    def step(self, u: VehicleInput3D, state: Motion6) -> np.ndarray:
        return np.zeros(6)
