"""The plant: the actual leg motion of the emulated drives -> tray pose -> forces on the object.

Per control step: the six actual leg lengths, rates and accelerations (from the drive models) go
through forward kinematics (Newton from the previous pose) to the tray's 6-DOF pose, and through
``pose_derivatives_from_legs`` to its rates and accelerations. The planar part (y2, z2, theta2) and
the true vehicle motion give the object's contact forces in the world form (``contact_world``, the
HIL's truth): f_t, f_n, m_r, mu, n_min, and the cost L. The out-of-plane part (x, ry, rz) is kept
too: the symmetric legs of a planar command leave it at ~0, a faulty leg does not.

In 3-D (``model3d`` given; the vehicle's motion a 6-DOF :class:`~firmware_py.model3d.Motion6`)
the whole 6-DOF pose is scored with the 3-D model's world form (``contact_world3``); the record
keeps the planar columns (y, z, rx of vehicle and platform; f_t = f_ty, m_r = m_x, mu and n_min
in their 3-D meaning) beside the 6-DOF motions and the 3-D contact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_py.cost import CostParams, performance, performance3d
from firmware_py.kinematics import (StewartGeometry, forward_kinematics_with_ik, neutral_pose,
                                    pose_derivatives_from_legs)
from firmware_py.model import ContactForces, ObjectParams, PlanarMotion, contact_world
from firmware_py.model3d import Contact3D, Motion6, Object3DParams, contact_world3, planar_contact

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
    vehicle6: Motion6 | None = None     # 3-D: the vehicle's 6-DOF motion (N, 6)
    platform6: Motion6 | None = None    # 3-D: the platform's coordinates q2 (z from h0) (N, 6)
    contact3d: Contact3D | None = None  # 3-D: the world form's contact quantities


class Plant:
    """Legs -> FK -> pose and derivatives -> contact forces; :meth:`step` once per control step."""

    def __init__(self, geometry: StewartGeometry, model_params: ObjectParams,
                 cost_params: CostParams | None = None, model3d: Object3DParams | None = None) -> None:
        self.geometry = geometry
        self.model_params = model_params
        self.model3d = model3d
        self.cost_params = cost_params or CostParams()
        self.pose6 = neutral_pose(geometry)
        self._rates = np.zeros(6)
        self._accs = np.zeros(6)
        self._t_last: float | None = None
        self._rows: list[tuple] = []
        self.fk_failures = 0

    def pose_from_legs(self, lengths, rates, accs, dt_s: float = 0.0):
        """(pose6, pose6_rates, pose6_accs) of the actual legs. Newton starts from the previous
        pose carried ``dt_s`` ahead by its rates and accelerations (one iteration instead of
        two at the HIL's 5 ms steps; the result is the same to the 1e-10 m tolerance)."""
        guess = self.pose6 + dt_s * (self._rates + 0.5 * dt_s * self._accs) if dt_s > 0 else self.pose6
        pose, ik = forward_kinematics_with_ik(self.geometry, np.asarray(lengths, dtype=float),
                                              guess, tol_m=1e-10)
        self.pose6 = pose
        qd, qdd = pose_derivatives_from_legs(self.geometry, pose, rates, accs, _ik=ik)
        self._rates, self._accs = qd, qdd
        return pose, qd, qdd

    def step(self, t_s: float, vehicle: PlanarMotion, lengths, rates, accs,
             record: bool = True) -> None:
        """One step at (scenario) time ``t_s`` with the vehicle's true motion (planar: a
        PlanarMotion of 3 values; 3-D: a Motion6 of 6)."""
        dt = 0.0 if self._t_last is None else min(max(t_s - self._t_last, 0.0), 0.05)
        self._t_last = float(t_s)
        pose, qd, qdd = self.pose_from_legs(lengths, rates, accs, dt)
        if record:
            self._rows.append((float(t_s), np.asarray(vehicle.q, float).copy(),
                               np.asarray(vehicle.qd, float).copy(), np.asarray(vehicle.qdd, float).copy(),
                               pose.copy(), qd.copy(), qdd.copy(), np.asarray(lengths, float).copy()))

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
        if self.model3d is not None:
            return self._record3d(t, vehicle, pose, np.array(cols[5]), np.array(cols[6]), legs)
        contact = contact_world(vehicle, platform, self.model_params)
        stroke = np.max(np.abs(q2[:, :2]), axis=1)
        cost = performance(contact, q2[:, 2], platform.qd[:, 2], self.model_params.mu_s,
                           self.cost_params, stroke)
        return PlantRecord(t, vehicle, platform, pose, legs, contact, cost)

    def _record3d(self, t, vehicle: PlanarMotion, pose, qd, qdd, legs) -> PlantRecord:
        """The 3-D record: the 6-DOF pose scored with contact_world3 (``vehicle`` holds the
        6-DOF rows here)."""
        vehicle6 = Motion6(vehicle.q, vehicle.qd, vehicle.qdd)
        q2 = pose - neutral_pose(self.geometry)
        platform6 = Motion6(q2, qd, qdd)
        c = contact_world3(vehicle6, platform6, self.model3d)
        cost = performance3d(c.f_tx, c.f_ty, c.f_n, c.m_x, c.mu, c.n_min, q2, qd, self.model3d.mu_s,
                             self.cost_params)
        planar = PlanarMotion(vehicle6.q[:, _PLANAR], vehicle6.qd[:, _PLANAR], vehicle6.qdd[:, _PLANAR])
        platform = PlanarMotion(q2[:, _PLANAR], qd[:, _PLANAR], qdd[:, _PLANAR])
        return PlantRecord(t, planar, platform, pose, legs, planar_contact(c), cost, vehicle6, platform6, c)
