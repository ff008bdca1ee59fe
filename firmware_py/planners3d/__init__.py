"""6-DOF planners (DESIGN.md section 10): the planar planners' 3-D generalisations, beside the
planar ones in :mod:`firmware_py.planners` (which keep their planar meaning)."""
from __future__ import annotations

from ..model3d import Object3DParams
from ..planners.washout import WashoutParams
from ..platform3d import Platform3DLimits
from .base import Planner3D, VehicleInput3D, tilt_towards, tilt_towards_rate
from .fmpa3d import Fmpa3DParams, Fmpa3DPlanner, SphericalPendulum
from .unactuated3d import Unactuated3DPlanner
from .washout3d import Washout3DPlanner

__all__ = ["Planner3D", "VehicleInput3D", "tilt_towards", "tilt_towards_rate", "Fmpa3DParams", "Fmpa3DPlanner", "SphericalPendulum",
           "Unactuated3DPlanner", "Washout3DPlanner", "PLANNER3D_NAMES", "make_planner3d"]

PLANNER3D_NAMES = ("unactuated", "washout", "fmpa3d")


def make_planner3d(name: str, model: Object3DParams = Object3DParams(), limits: Platform3DLimits = Platform3DLimits(),
                   washout: WashoutParams = WashoutParams(), fmpa3d: Fmpa3DParams = Fmpa3DParams()) -> Planner3D:
    """The named 6-DOF planner; ValueError naming the known ones for an unknown name."""
    if name == "unactuated":
        return Unactuated3DPlanner()
    if name == "washout":
        return Washout3DPlanner(washout)
    if name == "fmpa3d":
        return Fmpa3DPlanner(fmpa3d, model, limits)
    raise ValueError(f"unknown 3-D planner {name!r}: use one of {', '.join(PLANNER3D_NAMES)}")
