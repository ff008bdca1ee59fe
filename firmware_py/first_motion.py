"""Safe first motion: may the legs be enabled where the drives say they are? (pure, no I/O)

Before the first enable the firmware reads every drive's position and refuses when

- a leg reports no position, or one outside its stroke [leg_min_m, leg_max_m] (an unhomed
  drive reports its power-on count, a drive with other units a scaled length);
- the six lengths form no pose (forward kinematics fails: lengths that no rigid top plate can
  have, e.g. one leg homed to another's reference);
- the pose lies farther than ``max_distance_m`` (position) or ``max_tilt_rad`` (any rotation)
  from neutral: the platform is not where a ramp to neutral may start from.

The problems are sentences naming the leg, its node, the value and the limit.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .kinematics import ForwardKinematicsError, StewartGeometry, forward_kinematics, neutral_pose

__all__ = ["first_motion_problems"]


def first_motion_problems(geometry: StewartGeometry, legs_m: Sequence[float],
                          node_ids: Sequence[int], max_distance_m: float,
                          max_tilt_rad: float) -> list[str]:
    """Why the legs at ``legs_m`` [m] (leg order, drive ``node_ids``) must not be enabled;
    empty when they may."""
    lo, hi = geometry.leg_min_m, geometry.leg_max_m
    problems = []
    for leg, (node, x) in enumerate(zip(node_ids, legs_m), start=1):
        x = float(x)
        if not math.isfinite(x):
            problems.append(f"leg {leg} (node {node}) has reported no position")
        elif not lo <= x <= hi:
            problems.append(f"leg {leg} (node {node}) reports {x:.6f} m, outside its stroke "
                            f"[{lo:.3f}, {hi:.3f}] m (unhomed drive, wrong units or offset?)")
    if problems:
        return problems
    legs = np.asarray(legs_m, dtype=float)
    text = ", ".join(f"{x:.4f}" for x in legs)
    try:
        pose = forward_kinematics(geometry, legs)
    except ForwardKinematicsError as exc:
        return [f"the six leg lengths [{text}] m form no pose of the platform ({exc})"]
    offset = pose - neutral_pose(geometry)
    distance = float(np.linalg.norm(offset[:3]))
    tilt = float(np.max(np.abs(offset[3:])))
    if distance > max_distance_m:
        problems.append(f"the legs [{text}] m put the tray {distance * 1e3:.1f} mm from neutral "
                        f"(at most {max_distance_m * 1e3:.1f} mm allowed before enabling)")
    if tilt > max_tilt_rad:
        problems.append(f"the legs [{text}] m tilt the tray {math.degrees(tilt):.1f} deg from "
                        f"neutral (at most {math.degrees(max_tilt_rad):.1f} deg allowed)")
    return problems
