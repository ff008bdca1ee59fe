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
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..cost import CostParams
from ..model import ObjectParams
from ..platform import PlatformLimits
from .base import Planner, PlannerError, VehicleInput, VehicleInputSeries
from .washout import UnactuatedPlanner, WashoutParams, WashoutPlanner

__all__ = [
    "Planner", "PlannerError", "VehicleInput", "VehicleInputSeries", "PlannerParams",
    "PLANNER_NAMES", "make_planner",
]

PLANNER_NAMES = ("unactuated", "washout", "oca", "gma-sine", "gma-poly", "fmpa", "pendulum", "fmpa3")


@dataclass(frozen=True)
class PlannerParams:
    """The ``[planner]`` section: one sub-section per planner."""

    washout: WashoutParams = field(default_factory=WashoutParams)


def make_planner(
    name: str,
    params: PlannerParams = PlannerParams(),
    model: ObjectParams = ObjectParams(),
    cost: CostParams = CostParams(),
    limits: PlatformLimits = PlatformLimits(),
) -> Planner:
    """Build the planner called ``name`` (one of :data:`PLANNER_NAMES`)."""
    if name == "unactuated":
        return UnactuatedPlanner()
    if name == "washout":
        return WashoutPlanner(params.washout)
    if name in PLANNER_NAMES:
        raise PlannerError(f"planner {name!r} is not built yet")
    raise PlannerError(f"unknown planner {name!r}: choose one of {', '.join(PLANNER_NAMES)}")
