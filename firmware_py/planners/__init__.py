"""Motion planners behind one interface (:mod:`.base`), chosen by name.

| name        | kind    | moves           | module        |
|-------------|---------|-----------------|---------------|
| unactuated  | online  | nothing         | washout.py    |
| washout     | online  | y2, z2, theta2  | washout.py    |
| oca         | offline | theta2          | oca.py        |
| gma-sine    | offline | theta2          | gma.py        |
| gma-poly    | offline | theta2          | gma.py        |
| fmpa        | online  | theta2          | fmpa.py       |
| pendulum    | online  | y2, z2          | pendulum.py   |
| fmpa3       | online  | y2, z2, theta2  | fmpa3.py      |
| mpc         | online  | y2, z2, theta2  | mpc.py        |
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..cost import CostParams
from ..model import ObjectParams
from ..platform import PlatformLimits
from .base import Planner, PlannerError, VehicleInput, VehicleInputSeries
from .fmpa import FmpaParams, FmpaPlanner
from .fmpa3 import Fmpa3Params, Fmpa3Planner
from .pendulum import PendulumParams, PendulumPlanner
from .mpc import MpcParams, MpcPlanner
from .gma import GmaParams, GmaPlanner
from .oca import OcaParams, OcaPlanner
from .washout import UnactuatedPlanner, WashoutParams, WashoutPlanner

__all__ = [
    "Planner", "PlannerError", "VehicleInput", "VehicleInputSeries", "PlannerParams",
    "PLANNER_NAMES", "make_planner",
]

PLANNER_NAMES = ("unactuated", "washout", "oca", "gma-sine", "gma-poly", "fmpa", "pendulum", "fmpa3", "mpc")


@dataclass(frozen=True)
class PlannerParams:
    """The ``[planner]`` section: one sub-section per planner."""

    washout: WashoutParams = field(default_factory=WashoutParams)
    oca: OcaParams = field(default_factory=OcaParams)
    gma: GmaParams = field(default_factory=GmaParams)
    fmpa: FmpaParams = field(default_factory=FmpaParams)
    pendulum: PendulumParams = field(default_factory=PendulumParams)
    fmpa3: Fmpa3Params = field(default_factory=Fmpa3Params)
    mpc: MpcParams = field(default_factory=MpcParams)


def make_planner(
    name: str,
    params: PlannerParams = PlannerParams(),
    model: ObjectParams = ObjectParams(),
    cost: CostParams = CostParams(),
    limits: PlatformLimits = PlatformLimits(),
    geometry=None,
    leg_rate_max_m_s: float = 0.5,
) -> Planner:
    """Build the planner called ``name`` (one of :data:`PLANNER_NAMES`).

    ``geometry`` (a :class:`firmware_py.kinematics.StewartGeometry`, None: the default) and
    ``leg_rate_max_m_s`` are the legs' limits, for the planners that constrain the legs (mpc).
    """
    if name == "unactuated":
        return UnactuatedPlanner()
    if name == "washout":
        return WashoutPlanner(params.washout)
    if name == "oca":
        return OcaPlanner(params.oca, model, cost, limits)
    if name in ("gma-sine", "gma-poly"):
        return GmaPlanner(params.gma, model, cost, limits, basis=name.split("-", 1)[1])
    if name == "fmpa":
        return FmpaPlanner(params.fmpa, model, cost, limits)
    if name == "pendulum":
        return PendulumPlanner(params.pendulum, model)
    if name == "fmpa3":
        return Fmpa3Planner(params.fmpa3, model, cost, limits)
    if name == "mpc":
        return MpcPlanner(params.mpc, model, cost, limits, geometry, leg_rate_max_m_s)
    if name in PLANNER_NAMES:
        raise PlannerError(f"planner {name!r} is not built yet")
    raise PlannerError(f"unknown planner {name!r}: choose one of {', '.join(PLANNER_NAMES)}")
