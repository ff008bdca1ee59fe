"""The plant: the actual leg motion of the emulated drives -> tray pose -> forces on the object.

Per control step the six actual leg lengths, rates and accelerations (from the drive models) are
kept; :meth:`Plant.record` takes them through forward kinematics (Newton on all rows at once,
``forward_kinematics_batch``) to the tray's 6-DOF pose, and through ``pose_derivatives_from_legs``
to its rates and accelerations (nothing in the loop reads the pose: the IMU is on the vehicle).
The planar part (y2, z2, theta2) and the true vehicle motion give the object's contact forces in
the world form (``contact_world``, the HIL's truth): f_t, f_n, m_r, mu, n_min, and the cost L.
The out-of-plane part (x, ry, rz) is kept too: the symmetric legs of a planar command leave it at
~0, a faulty leg does not.

In 3-D (``model3d`` given; the vehicle's motion a 6-DOF :class:`~firmware_py.model3d.Motion6`)
the whole 6-DOF pose is scored with the 3-D model's world form (``contact_world3``); the record
keeps the planar columns (y, z, rx of vehicle and platform; f_t = f_ty, m_r = m_x, mu and n_min
in their 3-D meaning) beside the 6-DOF motions and the 3-D contact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_py.cost import CostParams, performance, performance3d
from firmware_py.kinematics import (PoseKinematics, StewartGeometry, forward_kinematics_batch,
                                    neutral_pose, pose_derivatives_from_legs)
from firmware_py.model import ContactForces, ObjectParams, PlanarMotion, contact_world
from firmware_py.model3d import Contact3D, Motion6, Object3DParams, contact_world3, planar_contact

__all__ = ["PlantRecord", "Plant"]

_PLANAR = [1, 2, 3]  # pose6 indices of y, z, rx
# a pose change between two recorded rows no motion of the tray makes in a step (2 m/s, 10 rad/s
# at 5 ms): the batch found another branch of the forward kinematics there
_JUMP_M, _JUMP_RAD = 0.01, 0.05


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
    """Legs -> FK -> pose and derivatives -> contact forces; :meth:`step` once per control step.

    The recorded steps are solved at once in :meth:`record` (``forward_kinematics_batch``; nothing
    in the loop reads them). :attr:`pose6` is solved on demand: the latest step's pose, Newton
    from the pose solved last (``kinematics.PoseKinematics``)."""

    def __init__(self, geometry: StewartGeometry, model_params: ObjectParams,
                 cost_params: CostParams | None = None, model3d: Object3DParams | None = None) -> None:
        self.geometry = geometry
        self.model_params = model_params
        self.model3d = model3d
        self.cost_params = cost_params or CostParams()
        self._pose6 = neutral_pose(geometry)
        self._kin = PoseKinematics(geometry)
        self._rates = [0.0] * 6   # plain floats: the derivatives of the pose solved last
        self._accs = [0.0] * 6
        self._t_last: float | None = None
        self._t_solved: float | None = None
        self._pending: tuple | None = None   # (t, lengths, rates, accs) not yet solved
        self._rows: list[tuple] = []
        self.fk_failures = 0

    @property
    def pose6(self) -> np.ndarray:
        """The tray's pose6 at the latest step (solved now if not yet)."""
        if self._pending is not None:
            t, lengths, rates, accs = self._pending
            self._pending = None
            dt = 0.0 if self._t_solved is None else min(max(t - self._t_solved, 0.0), 0.05)
            self.pose_from_legs(lengths, rates, accs, dt)
            self._t_solved = t
        return self._pose6

    @pose6.setter
    def pose6(self, value) -> None:
        self._pending = None
        self._pose6 = np.array(value, dtype=float)

    def pose_from_legs(self, lengths, rates, accs, dt_s: float = 0.0):
        """(pose6, pose6_rates, pose6_accs) of the actual legs. Newton starts from the previous
        pose carried ``dt_s`` ahead by its rates and accelerations (one iteration instead of
        two at the HIL's 5 ms steps; the result is the same to the 1e-10 m tolerance). Runs
        ``kinematics.PoseKinematics`` (plain floats; the array forms' results to rounding)."""
        guess = self._pose6.tolist()
        if dt_s > 0:
            guess = [q + dt_s * (v + 0.5 * dt_s * a)
                     for q, v, a in zip(guess, self._rates, self._accs)]
        pose, qd, qdd = self._kin.solve(lengths, rates, accs, guess, tol_m=1e-10)
        self._rates, self._accs = qd, qdd
        self._pending = None
        self._pose6 = np.array(pose)
        return self._pose6, np.array(qd), np.array(qdd)

    def step(self, t_s: float, vehicle: PlanarMotion, lengths, rates, accs,
             record: bool = True) -> None:
        """One step at (scenario) time ``t_s`` with the vehicle's true motion (planar: a
        PlanarMotion of 3 values; 3-D: a Motion6 of 6) and the legs' lengths [m], rates [m/s],
        accelerations [m/s^2] (six each)."""
        self._t_last = float(t_s)
        lengths = np.array(lengths, dtype=float)
        rates = np.array(rates, dtype=float)
        accs = np.array(accs, dtype=float)
        self._pending = (self._t_last, lengths, rates, accs)
        if record:
            self._rows.append((self._t_last, np.asarray(vehicle.q, float).copy(),
                               np.asarray(vehicle.qd, float).copy(), np.asarray(vehicle.qdd, float).copy(),
                               lengths, rates, accs))

    def _solve_in_turn(self, t, legs, rates, accs):
        """The recorded rows one after the other, each Newton from the one before (the branch
        a continuous motion stays on; for the rare run where the batch's starts at neutral
        land on another branch somewhere)."""
        solver = Plant(self.geometry, self.model_params, self.cost_params)
        out = [solver.pose_from_legs(legs[k], rates[k], accs[k],
                                     min(max(t[k] - t[k - 1], 0.0), 0.05) if k else 0.0)
               for k in range(len(t))]
        return tuple(np.array(c) for c in zip(*out))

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
        legs, rates, accs = np.array(cols[4]), np.array(cols[5]), np.array(cols[6])
        pose, ik = forward_kinematics_batch(self.geometry, legs, tol_m=1e-10)
        pose_rates, pose_accs = pose_derivatives_from_legs(self.geometry, pose, rates, accs, _ik=ik)
        jump = np.abs(np.diff(pose, axis=0)) if len(pose) > 1 else np.zeros((0, 6))
        if np.any(jump[:, :3] > _JUMP_M) or np.any(jump[:, 3:] > _JUMP_RAD):
            pose, pose_rates, pose_accs = self._solve_in_turn(t, legs, rates, accs)
        q2 = pose[:, _PLANAR] - np.array([0.0, h0, 0.0])
        platform = PlanarMotion(q2, pose_rates[:, _PLANAR], pose_accs[:, _PLANAR])
        if self.model3d is not None:
            return self._record3d(t, vehicle, pose, pose_rates, pose_accs, legs)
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
