"""6-DOF planners (DESIGN.md section 10): the planar planners' 3-D generalisations, beside the
planar ones in :mod:`firmware_py.planners` (which keep their planar meaning)."""
from __future__ import annotations

from ..model3d import Object3DParams
from ..planners.washout import WashoutParams
from ..platform3d import Platform3DLimits
from .base import Planner3D, VehicleInput3D, tilt_towards, tilt_towards_rate
from .fmpa3d import Fmpa3DParams, Fmpa3DPlanner, SphericalPendulum
from .mpc3d import Mpc3DParams, Mpc3DPlanner
from .unactuated3d import Unactuated3DPlanner
from .washout3d import Washout3DPlanner

__all__ = ["Planner3D", "VehicleInput3D", "tilt_towards", "tilt_towards_rate", "Fmpa3DParams", "Fmpa3DPlanner", "SphericalPendulum",
           "Mpc3DParams", "Mpc3DPlanner", "Unactuated3DPlanner", "Washout3DPlanner", "PLANNER3D_NAMES",
           "PLANNER3D_OF", "make_planner3d"]

PLANNER3D_NAMES = ("unactuated", "washout", "fmpa3d", "mpc3d")

#: The command line's planner names -> the 6-DOF planner run on a 3-D scenario: the planar
#: planners that have a 3-D form (fmpa3's generalisation is fmpa3d, mpc's mpc3d); the others
#: have none.
PLANNER3D_OF = {"unactuated": "unactuated", "washout": "washout", "fmpa3": "fmpa3d", "fmpa3d": "fmpa3d",
                "mpc": "mpc3d", "mpc3d": "mpc3d"}


def make_planner3d(name: str, model: Object3DParams = Object3DParams(), limits: Platform3DLimits = Platform3DLimits(),
                   washout: WashoutParams = WashoutParams(), fmpa3d: Fmpa3DParams = Fmpa3DParams(),
                   mpc3d: Mpc3DParams = Mpc3DParams(), geometry=None, leg_rate_max_m_s: float = 0.5) -> Planner3D:
    """The named 6-DOF planner; ValueError naming the known ones for an unknown name. ``geometry``
    (a kinematics.StewartGeometry; None: the default) and ``leg_rate_max_m_s`` are the legs'
    limits, for the planner that constrains the legs (mpc3d)."""
    if name == "unactuated":
        return Unactuated3DPlanner()
    if name == "washout":
        return Washout3DPlanner(washout)
    if name == "fmpa3d":
        return Fmpa3DPlanner(fmpa3d, model, limits)
    if name == "mpc3d":
        return Mpc3DPlanner(mpc3d, model, limits, geometry, leg_rate_max_m_s)
    raise ValueError(f"unknown 3-D planner {name!r}: use one of {', '.join(PLANNER3D_NAMES)}")
