"""The plant: the actual leg motion of the emulated drives -> tray pose -> forces on the object.

Per control step: the six actual leg lengths, rates and accelerations (from the drive models) go
through forward kinematics (Newton from the previous pose) to the tray's 6-DOF pose, and through
``pose_derivatives_from_legs`` to its rates and accelerations. The planar part (y2, z2, theta2) and
the true vehicle motion give the object's contact forces in the world form (``contact_world``, the
HIL's truth): f_t, f_n, m_r, mu, n_min, and the cost L. The out-of-plane part (x, ry, rz) is kept
too: the symmetric legs of a planar command leave it at ~0, a faulty leg does not.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_py.cost import CostParams, performance
from firmware_py.kinematics import PoseKinematics, StewartGeometry, neutral_pose
from firmware_py.model import ContactForces, ObjectParams, PlanarMotion, contact_world

__all__ = ["PlantRecord", "Plant"]

_PLANAR = [1, 2, 3]  # pose6 indices of y, z, rx


@dataclass
class PlantRecord:
    """Arrays over the recorded steps."""

    t_s: np.ndarray
    vehicle: PlanarMotion
    platform: PlanarMotion
    pose6: np.ndarray          # (N, 6)
    legs_m: np.ndarray         # (N, 6) actual leg lengths
    contact: ContactForces
    cost: np.ndarray


class Plant:
    """Legs -> FK -> pose and derivatives -> contact forces; :meth:`step` once per control step."""

    def __init__(self, geometry: StewartGeometry, model_params: ObjectParams,
                 cost_params: CostParams | None = None) -> None:
        self.geometry = geometry
        self.model_params = model_params
        self.cost_params = cost_params or CostParams()
        self.pose6 = neutral_pose(geometry)
        self._kin = PoseKinematics(geometry)
        self._pose = self.pose6.tolist()   # plain floats of the last pose6 and its derivatives
        self._rates = [0.0] * 6
        self._accs = [0.0] * 6
        self._t_last: float | None = None
        self._rows: list[tuple] = []
        self.fk_failures = 0

    def pose_from_legs(self, lengths, rates, accs, dt_s: float = 0.0):
        """(pose6, pose6_rates, pose6_accs) of the actual legs. Newton starts from the previous
        pose carried ``dt_s`` ahead by its rates and accelerations (one iteration instead of
        two at the HIL's 5 ms steps; the result is the same to the 1e-10 m tolerance). Runs
        ``kinematics.PoseKinematics`` (plain floats; the array forms' results to rounding)."""
        guess = self.pose6.tolist()
        if dt_s > 0:
            guess = [q + dt_s * (v + 0.5 * dt_s * a)
                     for q, v, a in zip(guess, self._rates, self._accs)]
        pose, qd, qdd = self._kin.solve(lengths, rates, accs, guess, tol_m=1e-10)
        self._pose, self._rates, self._accs = pose, qd, qdd
        self.pose6 = np.array(pose)
        return self.pose6, np.array(qd), np.array(qdd)

    def step(self, t_s: float, vehicle: PlanarMotion, lengths, rates, accs,
             record: bool = True) -> None:
        """One step at (scenario) time ``t_s`` with the vehicle's true motion (scalars)."""
        dt = 0.0 if self._t_last is None else min(max(t_s - self._t_last, 0.0), 0.05)
        self._t_last = float(t_s)
        self.pose_from_legs(lengths, rates, accs, dt)
        if record:  # the pose lists are fresh per step: kept as they are
            self._rows.append((float(t_s), np.asarray(vehicle.q, float).copy(),
                               np.asarray(vehicle.qd, float).copy(), np.asarray(vehicle.qdd, float).copy(),
                               self._pose, self._rates, self._accs, np.asarray(lengths, float).copy()))

    def __len__(self) -> int:
        return len(self._rows)

    def record(self) -> PlantRecord:
        """The recorded steps with their contact forces and L (vectorised over the run)."""
        h0 = self.geometry.h0_m
        if not self._rows:
            raise ValueError("the plant recorded no steps")
        cols = list(zip(*self._rows))
        t = np.array(cols[0])
        vehicle = PlanarMotion(np.array(cols[1]), np.array(cols[2]), np.array(cols[3]))
        pose = np.array(cols[4])
        q2 = pose[:, _PLANAR] - np.array([0.0, h0, 0.0])
        platform = PlanarMotion(q2, np.array(cols[5])[:, _PLANAR], np.array(cols[6])[:, _PLANAR])
        legs = np.array(cols[7])
        contact = contact_world(vehicle, platform, self.model_params)
        stroke = np.max(np.abs(q2[:, :2]), axis=1)
        cost = performance(contact, q2[:, 2], platform.qd[:, 2], self.model_params.mu_s,
                           self.cost_params, stroke)
        return PlantRecord(t, vehicle, platform, pose, legs, contact, cost)
