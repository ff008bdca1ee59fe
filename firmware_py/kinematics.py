"""Kinematics of the 6-6 Gough-Stewart platform that carries the tray.

Pure numpy, no I/O, no clock.

Frames (see docs/ARCHITECTURE.md): {2} base/vehicle frame, origin at the centre of the base
joint circle, x right, y forward, z up; {3} tray frame, origin at the tray's centre of rotation in
the tray surface. The 6-DOF pose ``pose6 = (x, y, z, rx, ry, rz)`` is the position of the tray
origin in {2} (m, ``z`` includes ``h0``) and Euler angles (rad) with
``R_23 = Rz(rz) @ Ry(ry) @ Rx(rx)`` (columns: tray axes in {2}). Leg ``i`` runs from base joint
``b_i`` (in {2}) to platform joint ``p + R a_i`` (``a_i`` in {3}); its length is the distance.

Rates: ``pose6_rates`` are the time derivatives of the six pose coordinates (Euler-angle rates,
not the angular velocity), so ``leg_rates = J @ pose6_rates`` and
``leg_accs = J @ pose6_accs + h(pose6_rates)``.

Everything that takes a pose is vectorised over leading axes (a whole trajectory ``(N, 6)`` at
once) unless stated otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import operator

import numpy as np

__all__ = [
    "ForwardKinematicsError",
    "LegKinematics6",
    "PlanarLegKinematics",
    "PoseKinematics",
    "GeometryParams",
    "StewartGeometry",
    "WorkspaceError",
    "check_workspace",
    "forward_kinematics",
    "forward_kinematics_batch",
    "forward_kinematics_with_ik",
    "in_workspace",
    "lengths_and_jacobian",
    "inverse_kinematics",
    "jacobian",
    "leg_margins",
    "leg_second_order_term",
    "leg_vectors",
    "neutral_pose",
    "planar_to_pose6",
    "pose6_to_planar",
    "pose_derivatives_from_legs",
    "rotation_matrix",
]


class ForwardKinematicsError(ValueError):
    """Forward kinematics failed: bad lengths, singular Jacobian or no convergence."""


class WorkspaceError(ValueError):
    """A pose (or leg rate) lies outside the platform's workspace / actuator limits."""


# ---------------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------------

def _rot_factors(angles):
    """Return (cos, sin) arrays of shape (..., 3) for angles (..., 3)."""
    a = np.asarray(angles, dtype=float)
    return np.cos(a), np.sin(a)


def _rx(c, s, d=0):
    """d-th derivative (d in 0,1,2) of Rx(a) w.r.t. a, batched: c, s of shape (...)."""
    z, o = np.zeros_like(c), np.ones_like(c)
    if d == 0:
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif d == 1:
        m = [[z, z, z], [z, -s, -c], [z, c, -s]]
    else:
        m = [[z, z, z], [z, -c, s], [z, -s, -c]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def _ry(c, s, d=0):
    z, o = np.zeros_like(c), np.ones_like(c)
    if d == 0:
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    elif d == 1:
        m = [[-s, z, c], [z, z, z], [-c, z, -s]]
    else:
        m = [[-c, z, -s], [z, z, z], [s, z, -c]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def _rz(c, s, d=0):
    z, o = np.zeros_like(c), np.ones_like(c)
    if d == 0:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    elif d == 1:
        m = [[-s, -c, z], [c, -s, z], [z, z, z]]
    else:
        m = [[-c, s, z], [-s, -c, z], [z, z, z]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def _factors(angles, orders=(0, 1, 2)):
    """Per-axis rotation factors and their derivatives: dict[(axis, order)] -> (..., 3, 3)."""
    c, s = _rot_factors(angles)
    out = {}
    for axis, fn in enumerate((_rx, _ry, _rz)):
        for d in orders:
            out[(axis, d)] = fn(c[..., axis], s[..., axis], d)
    return out


def rotation_matrix(rx, ry, rz):
    """R = Rz(rz) @ Ry(ry) @ Rx(rx) (angles in rad; broadcast over leading shapes -> (..., 3, 3)).

    Positive ``rx`` rotates +y toward +z (counter-clockwise about +x, the planar theta).
    """
    angles = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (rx, ry, rz))),
                      axis=-1)
    f = _factors(angles, orders=(0,))
    return f[(2, 0)] @ f[(1, 0)] @ f[(0, 0)]


def _rotation_and_partials(angles):
    """R (..., 3, 3) and dR/d(rx, ry, rz) stacked as (..., 3, 3, 3) (last axis: angle index)."""
    f = _factors(angles, orders=(0, 1))
    X, Y, Z = f[(0, 0)], f[(1, 0)], f[(2, 0)]
    Xd, Yd, Zd = f[(0, 1)], f[(1, 1)], f[(2, 1)]
    R = Z @ Y @ X
    dR = np.stack((Z @ Y @ Xd, Z @ Yd @ X, Zd @ Y @ X), axis=-1)
    return R, dR


# Factor indices of the six second-order products (Z.. @ Y.. @ X..) in the stacked factors of
# _rotation_second_order_single: 0-2 X, X', X''; 3-5 Y, Y', Y''; 6-8 Z, Z', Z''.
_SECOND_ORDER_Z = np.array([6, 6, 8, 6, 7, 7])
_SECOND_ORDER_Y = np.array([3, 5, 3, 4, 3, 4])
_SECOND_ORDER_X = np.array([2, 0, 0, 1, 1, 0])


def _rotation_second_order_single(angles, rates) -> np.ndarray:
    """Fast path of _rotation_second_order for one pose (plain floats, 3x3 products): the HIL
    plant calls it once per step, where the batched form's array building dominated. The nine
    factors are built in one array and the six products taken as one stacked matmul; the
    weighted sum runs in the batched form's order (w_x^2, w_y^2, w_z^2, 2 w_x w_y, 2 w_x w_z,
    2 w_y w_z), so it gives the same bits as six separate products summed left to right."""
    (cx, cy, cz), (sx, sy, sz) = np.cos(angles).tolist(), np.sin(angles).tolist()
    f = np.array([
        [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]],      # X
        [[0.0, 0.0, 0.0], [0.0, -sx, -cx], [0.0, cx, -sx]],    # X'
        [[0.0, 0.0, 0.0], [0.0, -cx, sx], [0.0, -sx, -cx]],    # X''
        [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]],      # Y
        [[-sy, 0.0, cy], [0.0, 0.0, 0.0], [-cy, 0.0, -sy]],    # Y'
        [[-cy, 0.0, -sy], [0.0, 0.0, 0.0], [sy, 0.0, -cy]],    # Y''
        [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]],      # Z
        [[-sz, -cz, 0.0], [cz, -sz, 0.0], [0.0, 0.0, 0.0]],    # Z'
        [[-cz, sz, 0.0], [-sz, -cz, 0.0], [0.0, 0.0, 0.0]]])   # Z''
    wx, wy, wz = (float(w) for w in rates)
    products = np.matmul(np.matmul(f[_SECOND_ORDER_Z], f[_SECOND_ORDER_Y]), f[_SECOND_ORDER_X])
    weights = np.array([wx * wx, wy * wy, wz * wz, 2.0 * wx * wy, 2.0 * wx * wz, 2.0 * wy * wz])
    return (weights[:, None, None] * products).sum(axis=0)


def _rotation_second_order(angles, rates):
    """sum_jk d2R/(da_j da_k) w_j w_k for Euler rates w (..., 3) -> (..., 3, 3)."""
    if np.ndim(angles) == 1 and np.ndim(rates) == 1:
        return _rotation_second_order_single(np.asarray(angles, dtype=float), rates)
    f = _factors(angles)
    X, Y, Z = f[(0, 0)], f[(1, 0)], f[(2, 0)]
    X1, Y1, Z1 = f[(0, 1)], f[(1, 1)], f[(2, 1)]
    X2, Y2, Z2 = f[(0, 2)], f[(1, 2)], f[(2, 2)]
    w = np.asarray(rates, dtype=float)
    wx, wy, wz = (w[..., k, None, None] for k in range(3))
    return (wx * wx * (Z @ Y @ X2) + wy * wy * (Z @ Y2 @ X) + wz * wz * (Z2 @ Y @ X)
            + 2.0 * wx * wy * (Z @ Y1 @ X1) + 2.0 * wx * wz * (Z1 @ Y @ X1)
            + 2.0 * wy * wz * (Z1 @ Y1 @ X))


# ---------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GeometryParams:
    """Configurable geometry of a semi-regular 6-6 hexapod (SI units, degrees where named).

    Base joints lie on a circle in the z = 0 plane of {2}, in three pairs centred at 90, 210 and
    330 deg (angle from +x toward +y), each joint ``base_half_angle_deg`` either side of its pair
    centre. Platform joints lie on a circle at height ``platform_joint_z_m`` in {3}, in pairs
    centred at 30, 150 and 270 deg, ``platform_half_angle_deg`` either side. The layout is
    mirror-symmetric about the y-z plane, so planar motion (y, z, rx) is symmetric.

    Defaults: a benchtop industrial hexapod (base joint circle 0.40 m across, platform joint
    circle 0.24 m across, actuators of 0.25 m stroke from 0.27 m to 0.52 m, neutral legs
    0.391 m). Over the box y2, z2 in +-5 cm, theta2 in +-25 deg about the neutral pose (all
    combinations) every leg stays within 0.300 .. 0.493 m, i.e. >= 2.7 cm margin to both
    limits; the box +-6.5 cm / +-30 deg is still reachable (see tests/test_kinematics.py).
    """

    base_radius_m: float = 0.20
    """Radius of the base joint circle (m), > 0."""
    platform_radius_m: float = 0.12
    """Radius of the platform joint circle (m), > 0."""
    base_half_angle_deg: float = 12.0
    """Half the angular separation of a base joint pair (deg), in (0, 60)."""
    platform_half_angle_deg: float = 12.0
    """Half the angular separation of a platform joint pair (deg), in (0, 60)."""
    platform_joint_z_m: float = -0.03
    """Height of the platform joints in the tray frame {3} (m), <= 0 (below the tray surface)."""
    h0_m: float = 0.40
    """Neutral height of the tray-frame origin above the base-frame origin (m), > 0."""
    leg_min_m: float = 0.27
    """Shortest leg length, joint centre to joint centre (m), > 0."""
    leg_max_m: float = 0.52
    """Longest leg length (m), > leg_min_m."""

    def validate(self) -> "GeometryParams":
        """Check the numbers; raise ValueError naming the bad field. Returns self."""
        for name in ("base_radius_m", "platform_radius_m", "base_half_angle_deg",
                     "platform_half_angle_deg", "platform_joint_z_m", "h0_m", "leg_min_m",
                     "leg_max_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or isinstance(value, bool):
                raise ValueError(f"GeometryParams.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"GeometryParams.{name} must be finite, got {value!r}")
        for name in ("base_radius_m", "platform_radius_m", "h0_m", "leg_min_m"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"GeometryParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("base_half_angle_deg", "platform_half_angle_deg"):
            if not 0.0 < getattr(self, name) < 60.0:
                raise ValueError(
                    f"GeometryParams.{name} must lie in (0, 60) deg, got {getattr(self, name)!r}")
        if self.platform_joint_z_m > 0.0:
            raise ValueError(
                f"GeometryParams.platform_joint_z_m must be <= 0 (joints below the tray surface), "
                f"got {self.platform_joint_z_m!r}")
        if self.h0_m + self.platform_joint_z_m <= 0.0:
            raise ValueError(
                f"GeometryParams.h0_m ({self.h0_m!r}) must place the platform joints above the "
                f"base (h0_m + platform_joint_z_m > 0)")
        if self.leg_min_m >= self.leg_max_m:
            raise ValueError(
                f"GeometryParams.leg_min_m ({self.leg_min_m!r}) must be < leg_max_m "
                f"({self.leg_max_m!r})")
        geom = StewartGeometry._from_valid_params(self)
        lengths = inverse_kinematics(geom, neutral_pose(geom))
        if np.any(lengths <= self.leg_min_m) or np.any(lengths >= self.leg_max_m):
            raise ValueError(
                f"GeometryParams.h0_m: neutral leg length {lengths.min():.4f} m lies outside "
                f"(leg_min_m, leg_max_m) = ({self.leg_min_m}, {self.leg_max_m}) m")
        jac = jacobian(geom, neutral_pose(geom))
        if np.linalg.cond(jac) > 1e8:
            raise ValueError(
                "GeometryParams: the neutral pose is singular (check base_half_angle_deg, "
                "platform_half_angle_deg)")
        return self


def _read_only(a) -> np.ndarray:
    arr = np.array(a, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class StewartGeometry:
    """Joint positions and leg limits of a 6-6 Stewart platform (read-only arrays).

    ``base_joints_m`` (6, 3): base joint centres in {2}; ``platform_joints_m`` (6, 3): platform
    joint centres in {3}; leg i joins row i of both. ``h0_m``: neutral tray height in {2};
    ``leg_min_m``/``leg_max_m``: actuator length limits (m).
    """

    base_joints_m: np.ndarray
    platform_joints_m: np.ndarray
    h0_m: float
    leg_min_m: float
    leg_max_m: float
    params: GeometryParams | None = field(default=None, compare=False)

    def __post_init__(self):
        for name in ("base_joints_m", "platform_joints_m"):
            arr = _read_only(getattr(self, name))
            if arr.shape != (6, 3) or not np.all(np.isfinite(arr)):
                raise ValueError(f"StewartGeometry.{name} must be a finite (6, 3) array")
            object.__setattr__(self, name, arr)
        for name in ("h0_m", "leg_min_m", "leg_max_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if not self.leg_min_m < self.leg_max_m:
            raise ValueError(
                f"StewartGeometry.leg_min_m ({self.leg_min_m}) must be < leg_max_m "
                f"({self.leg_max_m})")

    @classmethod
    def _from_valid_params(cls, p: GeometryParams) -> "StewartGeometry":
        ab, ap = math.radians(p.base_half_angle_deg), math.radians(p.platform_half_angle_deg)
        base_angles, plat_angles = [], []
        for k in range(3):
            cb = math.radians(90.0 + 120.0 * k)   # base pair centre
            cp = cb + math.radians(60.0)          # platform pair centre, between base pairs
            # Legs 2k and 2k+1 (0-based) come from the + joint of base pair k and the - joint
            # of base pair k+1 and meet at platform pair k, centred between those base pairs;
            # the two legs of one base pair go to different platform pairs (classic layout).
            base_angles += [cb + ab, cb + math.radians(120.0) - ab]
            plat_angles += [cp - ap, cp + ap]
        ba, pa = np.array(base_angles), np.array(plat_angles)
        base = np.column_stack((p.base_radius_m * np.cos(ba), p.base_radius_m * np.sin(ba),
                                np.zeros(6)))
        plat = np.column_stack((p.platform_radius_m * np.cos(pa), p.platform_radius_m * np.sin(pa),
                                np.full(6, p.platform_joint_z_m)))
        return cls(base, plat, p.h0_m, p.leg_min_m, p.leg_max_m, params=p)

    @classmethod
    def from_params(cls, p: GeometryParams) -> "StewartGeometry":
        """Build the joint layout from validated params (raises ValueError on bad params)."""
        p.validate()
        return cls._from_valid_params(p)

    @classmethod
    def default(cls) -> "StewartGeometry":
        """The default benchtop hexapod (``GeometryParams()``)."""
        return cls.from_params(GeometryParams())


# ---------------------------------------------------------------------------------------------
# Pose conventions
# ---------------------------------------------------------------------------------------------

def planar_to_pose6(y2, z2, theta2, h0_m):
    """Planar platform pose (m, m, rad; relative to neutral) -> pose6 (..., 6) = (0, y2, h0+z2, theta2, 0, 0)."""
    y2, z2, theta2 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (y2, z2, theta2)))
    zero = np.zeros_like(y2)
    return np.stack((zero, y2, h0_m + z2, theta2, zero, zero), axis=-1)


def pose6_to_planar(pose6, h0_m):
    """pose6 (..., 6) -> planar (..., 3) = (y2, z2, theta2); x, ry, rz are dropped."""
    q = np.asarray(pose6, dtype=float)
    return np.stack((q[..., 1], q[..., 2] - h0_m, q[..., 3]), axis=-1)


def neutral_pose(geom: StewartGeometry) -> np.ndarray:
    """pose6 of the neutral pose: (0, 0, h0, 0, 0, 0)."""
    return np.array([0.0, 0.0, geom.h0_m, 0.0, 0.0, 0.0])


# ---------------------------------------------------------------------------------------------
# Inverse kinematics and derivatives
# ---------------------------------------------------------------------------------------------

def _as_pose(pose6) -> np.ndarray:
    q = np.asarray(pose6, dtype=float)
    if q.shape[-1:] != (6,):
        raise ValueError(f"pose6 must have last axis 6 (x, y, z, rx, ry, rz), got shape {q.shape}")
    return q


def leg_vectors(geom: StewartGeometry, pose6) -> np.ndarray:
    """Leg vectors (..., 6, 3) in {2} (m), from base joint i to platform joint i."""
    q = _as_pose(pose6)
    R = rotation_matrix(q[..., 3], q[..., 4], q[..., 5])
    a_2 = np.einsum("...jk,ik->...ij", R, geom.platform_joints_m)
    return q[..., None, :3] + a_2 - geom.base_joints_m


def inverse_kinematics(geom: StewartGeometry, pose6) -> np.ndarray:
    """Leg lengths (..., 6) in m for pose6 (..., 6). No limit check (see check_workspace)."""
    return np.linalg.norm(leg_vectors(geom, pose6), axis=-1)


def _rotation_and_partials_single(rx, ry, rz):
    """Fast path of _rotation_and_partials for one pose (plain floats): R (3,3), dR (3,3,3)."""
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                              math.cos(rz), math.sin(rz))
    R = np.array([[cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
                  [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
                  [-sy, cy * sx, cy * cx]])
    dR = np.empty((3, 3, 3))
    dR[:, :, 0] = [[0.0, cz * sy * cx + sz * sx, -cz * sy * sx + sz * cx],
                   [0.0, sz * sy * cx - cz * sx, -sz * sy * sx - cz * cx],
                   [0.0, cy * cx, -cy * sx]]
    dR[:, :, 1] = [[-cz * sy, cz * cy * sx, cz * cy * cx],
                   [-sz * sy, sz * cy * sx, sz * cy * cx],
                   [-cy, -sy * sx, -sy * cx]]
    dR[:, :, 2] = [[-sz * cy, -sz * sy * sx - cz * cx, -sz * sy * cx + cz * sx],
                   [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
                   [0.0, 0.0, 0.0]]
    return R, dR


def _ik_jac(geom: StewartGeometry, q: np.ndarray):
    """Lengths (..., 6), unit legs (..., 6, 3), Jacobian (..., 6, 6), dv/dangles (..., 6, 3, 3)."""
    if q.ndim == 1:
        R, dR = _rotation_and_partials_single(float(q[3]), float(q[4]), float(q[5]))
        a = geom.platform_joints_m
        v = q[:3] + a @ R.T - geom.base_joints_m
        lengths = np.sqrt(np.einsum("ij,ij->i", v, v))
        u = v / lengths[:, None]
        dv_dang = np.einsum("jkm,ik->ijm", dR, a)
        jac = np.empty((6, 6))
        jac[:, :3] = u
        jac[:, 3:] = np.einsum("ij,ijm->im", u, dv_dang)
        return lengths, u, jac, v, dv_dang
    R, dR = _rotation_and_partials(q[..., 3:])
    a = geom.platform_joints_m
    v = q[..., None, :3] + np.einsum("...jk,ik->...ij", R, a) - geom.base_joints_m
    lengths = np.linalg.norm(v, axis=-1)
    u = v / lengths[..., None]
    dv_dang = np.einsum("...jkm,ik->...ijm", dR, a)       # (..., 6, 3, 3): leg, xyz, angle
    jac = np.concatenate((u, np.einsum("...ij,...ijm->...im", u, dv_dang)), axis=-1)
    return lengths, u, jac, v, dv_dang


def jacobian(geom: StewartGeometry, pose6) -> np.ndarray:
    """Analytic Jacobian d(leg lengths)/d(pose6), (6, 6) (or (..., 6, 6) for batched poses).

    Rows: legs; columns: x, y, z (m/m), rx, ry, rz (m/rad). ``leg_rates = J @ pose6_rates``.
    """
    return _ik_jac(geom, _as_pose(pose6))[2]


def lengths_and_jacobian(geom: StewartGeometry, pose6) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`inverse_kinematics`, :func:`jacobian`) at pose6 from one evaluation: leg lengths
    (..., 6) [m] and d(lengths)/d(pose6) (..., 6, 6) (a planner's linearisation of its legs)."""
    lengths, _, jac, _, _ = _ik_jac(geom, _as_pose(pose6))
    return lengths, jac


def leg_second_order_term(geom: StewartGeometry, pose6, pose6_rates, _ik=None) -> np.ndarray:
    """h (..., 6) in m/s^2 with ``leg_accs = J @ pose6_accs + h``.

    Per leg ``h_i = qd^T H_i qd`` (H_i the Hessian of leg length i w.r.t. pose6): the
    centripetal part |v_dot_perp|^2 / l plus the rotation's second-order term along the leg.
    """
    q = _as_pose(pose6)
    qd = np.asarray(pose6_rates, dtype=float)
    lengths, u, _, _, dv_dang = _ik_jac(geom, q) if _ik is None else _ik  # _ik: _ik_jac at q
    vdot = qd[..., None, :3] + np.einsum("...ijm,...m->...ij", dv_dang, qd[..., 3:])
    rdd = _rotation_second_order(q[..., 3:], qd[..., 3:])
    vddot = np.einsum("...jk,ik->...ij", rdd, geom.platform_joints_m)
    along = np.einsum("...ij,...ij->...i", u, vdot)
    perp_sq = np.einsum("...ij,...ij->...i", vdot, vdot) - along ** 2
    return perp_sq / lengths + np.einsum("...ij,...ij->...i", u, vddot)


def pose_derivatives_from_legs(geom: StewartGeometry, pose6, leg_rates, leg_accs, _ik=None):
    """(pose6_rates, pose6_accs) from leg rates (m/s) and accelerations (m/s^2) at pose6.

    Solves ``J qd = leg_rates`` and ``J qdd = leg_accs - h(qd)``. Raises
    ForwardKinematicsError if the Jacobian is singular at pose6. ``_ik``: ``_ik_jac`` at pose6
    when the caller has it (:func:`forward_kinematics_with_ik`), saving its recomputation.
    """
    q = _as_pose(pose6)
    ik = _ik_jac(geom, q) if _ik is None else _ik
    jac = ik[2]
    try:
        qd = np.linalg.solve(jac, np.asarray(leg_rates, dtype=float)[..., None])[..., 0]
        rhs = np.asarray(leg_accs, dtype=float) - leg_second_order_term(geom, q, qd, _ik=ik)
        qdd = np.linalg.solve(jac, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError as exc:
        raise ForwardKinematicsError(f"singular Jacobian at pose {q}: {exc}") from exc
    return qd, qdd


# ---------------------------------------------------------------------------------------------
# Forward kinematics
# ---------------------------------------------------------------------------------------------

_EPS = float(np.finfo(float).eps)


def forward_kinematics(geom: StewartGeometry, leg_lengths, initial_pose=None, tol_m=1e-12,
                       max_iter=50, limit_tol_m=1e-3, max_condition=1e10) -> np.ndarray:
    """pose6 (6,) whose leg lengths equal ``leg_lengths``: see :func:`forward_kinematics_with_ik`
    (this returns its pose only)."""
    return forward_kinematics_with_ik(geom, leg_lengths, initial_pose, tol_m, max_iter,
                                      limit_tol_m, max_condition)[0]


def forward_kinematics_with_ik(geom: StewartGeometry, leg_lengths, initial_pose=None,
                               tol_m=1e-12, max_iter=50, limit_tol_m=1e-3, max_condition=1e10):
    """(pose6 (6,) whose leg lengths equal ``leg_lengths`` (6,) (m), by Newton-Raphson; the
    ``_ik_jac`` tuple at that pose, for :func:`pose_derivatives_from_legs`'s ``_ik``).

    Starts at ``initial_pose`` (default neutral; pass the previous pose for a few iterations)
    and stops when max |IK(pose) - lengths| <= tol_m (m) (tol_m is floored at a few ulps of the
    lengths so a reachable target always converges). Raises ForwardKinematicsError if the
    lengths are not six finite numbers, lie outside [leg_min_m, leg_max_m] by more than
    ``limit_tol_m``, the Jacobian gets singular (1-norm condition > ``max_condition``) or the
    iteration does not converge in ``max_iter`` steps (unreachable lengths).
    """
    target = np.asarray(leg_lengths, dtype=float)
    if target.shape != (6,):
        raise ForwardKinematicsError(f"leg_lengths must have shape (6,), got {target.shape}")
    if not np.all(np.isfinite(target)):
        raise ForwardKinematicsError(f"leg_lengths must be finite, got {target.tolist()}")
    low, high = geom.leg_min_m - limit_tol_m, geom.leg_max_m + limit_tol_m
    target_list = target.tolist()  # six plain floats: cheaper checks than numpy reductions
    target_max = max(target_list)
    if min(target_list) < low or target_max > high:
        i = int(np.flatnonzero((target < low) | (target > high))[0])
        raise ForwardKinematicsError(
            f"leg {i + 1} length {target[i]:.6f} m outside limits [{geom.leg_min_m}, "
            f"{geom.leg_max_m}] m (tolerance {limit_tol_m} m)")
    q = neutral_pose(geom) if initial_pose is None else np.array(initial_pose, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ForwardKinematicsError(f"initial_pose must be 6 finite numbers, got {q.tolist()}")
    tol = max(float(tol_m), 8.0 * _EPS * target_max)
    # A pose this far from neutral means the iteration has run away (unreachable lengths).
    reach_m = 2.0 * (geom.leg_max_m + float(np.max(np.abs(geom.base_joints_m)))
                     + float(np.max(np.abs(geom.platform_joints_m))))
    residual_max = math.inf
    for _ in range(max_iter + 1):
        ik = _ik_jac(geom, q)
        lengths, jac = ik[0], ik[2]
        residual = lengths - target
        residual_max = float(np.abs(residual).max())
        if not math.isfinite(residual_max):
            break
        if residual_max <= tol:
            return q, ik
        q_abs = np.abs(q)
        if q_abs[:3].max() > reach_m or q_abs[3:].max() > 2.0 * math.pi:
            raise ForwardKinematicsError(
                f"forward kinematics diverged (pose {q.tolist()}): leg lengths "
                f"{target.tolist()} are unreachable or the initial pose is too far away")
        try:
            jac_inv = np.linalg.inv(jac)
        except np.linalg.LinAlgError:
            jac_inv = None
        # 1-norm condition number (max column sum of |J| times that of |J^-1|); NaN fails too.
        if jac_inv is None or not (np.abs(jac).sum(axis=0).max()
                                   * np.abs(jac_inv).sum(axis=0).max() <= max_condition):
            raise ForwardKinematicsError(
                f"singular Jacobian during forward kinematics at pose {q.tolist()} "
                f"(leg lengths {target.tolist()})")
        step = jac_inv @ residual
        # Limit the step (0.05 m, 0.2 rad) so a far initial guess cannot jump to a spurious branch.
        step_abs = np.abs(step)
        scale = max(1.0, float(step_abs[:3].max()) / 0.05, float(step_abs[3:].max()) / 0.2)
        q = q - step / scale
    raise ForwardKinematicsError(
        f"forward kinematics did not converge in {max_iter} iterations (residual "
        f"{residual_max:.3e} m > {tol:.1e} m): leg lengths {target.tolist()} are unreachable "
        f"or the initial pose is too far away")


def forward_kinematics_batch(geom: StewartGeometry, leg_lengths, initial_pose=None, tol_m=1e-12,
                             max_iter=30, max_condition=1e10):
    """(poses (N, 6), the ``_ik_jac`` tuple at them) for leg lengths (N, 6) [m]: the rows'
    :func:`forward_kinematics_with_ik`, Newton on all rows at once (the same step limit and
    tolerance), then one Newton step more for every row, so each pose is the exact one to
    rounding whatever its start. ``initial_pose``: (6,) or (N, 6) (default neutral).

    A row that is not finite, lies outside the limits, meets a near-singular Jacobian or does
    not converge in ``max_iter`` steps is solved alone by :func:`forward_kinematics_with_ik`
    from its start (which raises its ForwardKinematicsError where it fails).
    """
    target = np.asarray(leg_lengths, dtype=float)
    if target.ndim != 2 or target.shape[1] != 6:
        raise ForwardKinematicsError(f"leg_lengths must have shape (N, 6), got {target.shape}")
    n = target.shape[0]
    start = np.broadcast_to(neutral_pose(geom) if initial_pose is None
                            else np.asarray(initial_pose, dtype=float), (n, 6)).copy()
    q = start.copy()
    tol = np.maximum(float(tol_m), 8.0 * _EPS * target.max(axis=1, initial=0.0))
    reach_m = 2.0 * (geom.leg_max_m + float(np.max(np.abs(geom.base_joints_m)))
                     + float(np.max(np.abs(geom.platform_joints_m))))
    alone = ~np.all(np.isfinite(target), axis=1) | ~np.all(np.isfinite(q), axis=1)
    alone |= np.any((target < geom.leg_min_m) | (target > geom.leg_max_m), axis=1)
    q[alone] = neutral_pose(geom)
    active = ~alone
    polished = np.zeros(n, dtype=bool)
    for _ in range(max_iter + 2):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        qa = q[idx]
        lengths, _, jac, _, _ = _ik_jac(geom, qa)
        residual = lengths - target[idx]
        done = np.abs(residual).max(axis=1) <= tol[idx]
        bad = ((np.abs(qa[:, :3]).max(axis=1) > reach_m)
               | (np.abs(qa[:, 3:]).max(axis=1) > 2 * math.pi))
        bad |= ~np.isfinite(residual).all(axis=1)
        try:
            jac_inv = np.linalg.inv(jac)
        except np.linalg.LinAlgError:  # some row singular: those rows alone (found row by row)
            jac_inv = np.full_like(jac, np.nan)
            for k in range(len(idx)):
                try:
                    jac_inv[k] = np.linalg.inv(jac[k])
                except np.linalg.LinAlgError:
                    pass
        cond = np.abs(jac).sum(axis=1).max(axis=1) * np.abs(jac_inv).sum(axis=1).max(axis=1)
        bad |= ~(cond <= max_condition)
        step = np.einsum("nij,nj->ni", jac_inv, residual)
        scale = np.maximum(1.0, np.maximum(np.abs(step[:, :3]).max(axis=1) / 0.05,
                                           np.abs(step[:, 3:]).max(axis=1) / 0.2))
        ok = ~bad
        finished = ok & done & polished[idx]   # converged and took their one step more
        move = ok & ~finished
        q[idx[move]] = qa[move] - step[move] / scale[move, None]
        polished[idx[move & done]] = True
        alone[idx[bad]] = True
        active[idx[bad | finished]] = False
    alone |= active  # not converged in max_iter
    for i in np.flatnonzero(alone):
        q[i] = forward_kinematics_with_ik(geom, target[i], start[i], tol_m=tol_m,
                                          max_condition=max_condition)[0]
    return q, _ik_jac(geom, q)


# ---------------------------------------------------------------------------------------------
# Workspace
# ---------------------------------------------------------------------------------------------

def leg_margins(geom: StewartGeometry, pose6) -> np.ndarray:
    """Distance (..., 6) in m of each leg length to its nearer limit (negative outside)."""
    lengths = inverse_kinematics(geom, pose6)
    return np.minimum(lengths - geom.leg_min_m, geom.leg_max_m - lengths)


def in_workspace(geom: StewartGeometry, pose6):
    """True where every leg length lies within [leg_min_m, leg_max_m] and the pose is finite.

    Returns a bool for one pose (6,), a bool array (...) for batched poses.
    """
    q = _as_pose(pose6)
    ok = np.all(leg_margins(geom, q) >= 0.0, axis=-1) & np.all(np.isfinite(q), axis=-1)
    return bool(ok) if ok.ndim == 0 else ok


def check_workspace(geom: StewartGeometry, pose6, leg_rates=None, leg_rate_max=None) -> None:
    """Raise WorkspaceError naming the leg and the limit if pose6 (or a leg rate) is out of range.

    ``pose6`` (6,) or (..., 6); ``leg_rates`` (m/s) of matching shape (..., 6) are checked
    against ``leg_rate_max`` (m/s, scalar or (6,)) when both are given.
    """
    q = _as_pose(pose6)
    def where(idx):
        return f" at sample {tuple(int(k) for k in idx[:-1])}" if len(idx) > 1 else ""

    if not np.all(np.isfinite(q)):
        idx = np.argwhere(~np.isfinite(q))[0]
        raise WorkspaceError(f"pose6 is not finite{where(idx)}: {q[tuple(idx[:-1])].tolist()}")
    lengths = inverse_kinematics(geom, q)
    for mask, limit_name, limit in ((lengths < geom.leg_min_m, "leg_min_m", geom.leg_min_m),
                                    (lengths > geom.leg_max_m, "leg_max_m", geom.leg_max_m)):
        if np.any(mask):
            idx = np.argwhere(mask)[0]
            raise WorkspaceError(
                f"leg {int(idx[-1]) + 1} length {lengths[tuple(idx)]:.6f} m violates "
                f"{limit_name} = {limit} m{where(idx)}")
    if leg_rates is not None and leg_rate_max is not None:
        rates = np.asarray(leg_rates, dtype=float)
        rate_max = np.broadcast_to(np.asarray(leg_rate_max, dtype=float), rates.shape)
        mask = ~(np.abs(rates) <= rate_max)
        if np.any(mask):
            idx = np.argwhere(mask)[0]
            raise WorkspaceError(
                f"leg {int(idx[-1]) + 1} rate {rates[tuple(idx)]:.6f} m/s violates "
                f"leg_rate_max = {rate_max[tuple(idx)]} m/s{where(idx)}")


# ---------------------------------------------------------------------------------------------
# Planar poses, scalar fast path (the tests check it against the general forms above)
# ---------------------------------------------------------------------------------------------

class PlanarLegKinematics:
    """Leg lengths, rates and accelerations of planar poses (0, y2, h0 + z2, theta2, 0, 0).

    Equal to ``inverse_kinematics``, ``jacobian(...) @ rates6`` and ``jacobian @ accs6 +
    leg_second_order_term`` of :mod:`firmware_py.kinematics` for planar poses, in plain floats
    (six legs: a few microseconds instead of a few hundred for the general batched code).
    """

    def __init__(self, geometry: StewartGeometry) -> None:
        a, b = geometry.platform_joints_m, geometry.base_joints_m
        self.h0 = float(geometry.h0_m)
        self._legs = tuple((float(a[i, 0] - b[i, 0]), float(a[i, 1]), float(a[i, 2]),
                            float(b[i, 1]), float(b[i, 2])) for i in range(6))

    def lengths(self, y: float, z: float, theta: float) -> list[float]:
        c, s = math.cos(theta), math.sin(theta)
        zz = self.h0 + z
        sqrt = math.sqrt
        out = []
        for vx, ay, az, by, bz in self._legs:
            vy = y + c * ay - s * az - by
            vz = zz + s * ay + c * az - bz
            out.append(sqrt(vx * vx + vy * vy + vz * vz))
        return out

    def rates(self, y, z, theta, yd, zd, thd) -> list[float]:
        """Leg rates J qd [m/s]."""
        c, s = math.cos(theta), math.sin(theta)
        zz = self.h0 + z
        out = []
        for vx, ay, az, by, bz in self._legs:
            ry = c * ay - s * az
            rz = s * ay + c * az
            vy = y + ry - by
            vz = zz + rz - bz
            inv = 1.0 / math.sqrt(vx * vx + vy * vy + vz * vz)
            out.append(((vy * (yd - thd * rz)) + vz * (zd + thd * ry)) * inv)
        return out

    def full(self, q, qd, qdd, out_l: list, out_v: list, out_a: list) -> None:
        """Lengths, rates, accelerations of planar (q, qd, qdd) into the three lists (len 6)."""
        y, z, th = q
        yd, zd, thd = qd
        ydd, zdd, thdd = qdd
        c, s = math.cos(th), math.sin(th)
        zz = self.h0 + z
        w2 = thd * thd
        sqrt = math.sqrt
        i = 0
        for vx, ay, az, by, bz in self._legs:
            ry = c * ay - s * az
            rz = s * ay + c * az
            vy = y + ry - by
            vz = zz + rz - bz
            length = sqrt(vx * vx + vy * vy + vz * vz)
            inv = 1.0 / length
            vdy = yd - thd * rz
            vdz = zd + thd * ry
            ld = (vy * vdy + vz * vdz) * inv
            vddy = ydd - thdd * rz - w2 * ry
            vddz = zdd + thdd * ry - w2 * rz
            out_l[i] = length
            out_v[i] = ld
            out_a[i] = (vy * vddy + vz * vddz) * inv + (vdy * vdy + vdz * vdz - ld * ld) * inv
            i += 1


# ---------------------------------------------------------------------------------------------

# 6-DOF poses, scalar fast path (the tests check it against the general forms above)
# ---------------------------------------------------------------------------------------------

class LegKinematics6:
    """Leg lengths, rates and accelerations of one 6-DOF pose in plain floats.

    Poses are relative to neutral, ``q2 = (x2, y2, z2, rx2, ry2, rz2)`` (the tray origin at
    (x2, y2, h0 + z2), R = Rz Ry Rx), with their time derivatives (Euler-angle rates). Equal to
    ``inverse_kinematics``, ``jacobian(...) @ rates6`` and ``jacobian @ accs6 +
    leg_second_order_term`` for the pose ``q2 + (0, 0, h0, 0, 0, 0)``: the rotation's
    derivatives are taken through the body rates, R' a = R (w x a), R'' a = R (alpha x a +
    w x (w x a)), which is the same quantity in fewer operations (rounding differs at 1e-16).
    ``full`` has :class:`PlanarLegKinematics`'s interface.
    """

    def __init__(self, geometry: StewartGeometry) -> None:
        a, b = geometry.platform_joints_m, geometry.base_joints_m
        self.geometry = geometry
        self.h0 = float(geometry.h0_m)
        self._legs = tuple(tuple(float(v) for v in (a[i, 0], a[i, 1], a[i, 2], b[i, 0], b[i, 1], b[i, 2]))
                           for i in range(6))

    @staticmethod
    def _rotation(rx: float, ry: float, rz: float):
        sa, ca, sb, cb, sc, cc = (math.sin(rx), math.cos(rx), math.sin(ry), math.cos(ry),
                                  math.sin(rz), math.cos(rz))
        return (cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa,
                sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa,
                -sb, cb * sa, cb * ca), (sa, ca, sb, cb)

    def lengths(self, q2) -> list[float]:
        """Leg lengths [m] of the pose q2 (6 floats)."""
        x, y, z, rx, ry, rz = q2
        (r00, r01, r02, r10, r11, r12, r20, r21, r22), _ = self._rotation(rx, ry, rz)
        z = z + self.h0
        sqrt = math.sqrt
        out = []
        for ax, ay, az, bx, by, bz in self._legs:
            vx = x + r00 * ax + r01 * ay + r02 * az - bx
            vy = y + r10 * ax + r11 * ay + r12 * az - by
            vz = z + r20 * ax + r21 * ay + r22 * az - bz
            out.append(sqrt(vx * vx + vy * vy + vz * vz))
        return out

    def full(self, q, qd, qdd, out_l: list, out_v: list, out_a: list) -> None:
        """Lengths [m], rates [m/s], accelerations [m/s^2] of (q2, qd2, qdd2) (6 floats each) into
        the three lists (len 6)."""
        out_l[:], out_v[:], out_a[:] = self.motion(q, qd, qdd)

    def lengths_rates(self, q2, qd2) -> tuple[list[float], list[float]]:
        """Leg lengths [m] and rates [m/s] of (q2, qd2)."""
        return self.motion(q2, qd2)[:2]

    def motion(self, q2, qd2, qdd2=None):
        """(lengths [m], rates [m/s], accelerations [m/s^2]) of the motion (q2, qd2, qdd2), three
        lists of 6; without ``qdd2`` the accelerations are None (lengths and rates only)."""
        x, y, z, rx, ry, rz = q2
        xd, yd, zd, ad, bd, cd = qd2
        (r00, r01, r02, r10, r11, r12, r20, r21, r22), (sa, ca, sb, cb) = self._rotation(rx, ry, rz)
        # body rates of R (model3d.euler_body_rates)
        wx, wy, wz = ad - cd * sb, bd * ca + cd * cb * sa, cd * cb * ca - bd * sa
        acc = qdd2 is not None
        if acc:
            xdd, ydd, zdd, add, bdd, cdd = qdd2
            alx = add - cdd * sb - cd * cb * bd
            aly = bdd * ca - bd * sa * ad + cdd * cb * sa - cd * sb * bd * sa + cd * cb * ca * ad
            alz = cdd * cb * ca - cd * sb * bd * ca - cd * cb * sa * ad - bdd * sa - bd * ca * ad
        z = z + self.h0
        sqrt = math.sqrt
        lengths, rates, accs = [], [], ([] if acc else None)
        for ax, ay, az, bx, by, bz in self._legs:
            vx = x + r00 * ax + r01 * ay + r02 * az - bx
            vy = y + r10 * ax + r11 * ay + r12 * az - by
            vz = z + r20 * ax + r21 * ay + r22 * az - bz
            length = sqrt(vx * vx + vy * vy + vz * vz)
            inv = 1.0 / length
            # w x a (body axes), carried to {2}
            px, py, pz = wy * az - wz * ay, wz * ax - wx * az, wx * ay - wy * ax
            vdx = xd + r00 * px + r01 * py + r02 * pz
            vdy = yd + r10 * px + r11 * py + r12 * pz
            vdz = zd + r20 * px + r21 * py + r22 * pz
            rate = (vx * vdx + vy * vdy + vz * vdz) * inv
            lengths.append(length)
            rates.append(rate)
            if acc:
                # alpha x a + w x (w x a)
                ex = aly * az - alz * ay + wy * pz - wz * py
                ey = alz * ax - alx * az + wz * px - wx * pz
                ez = alx * ay - aly * ax + wx * py - wy * px
                vddx = xdd + r00 * ex + r01 * ey + r02 * ez
                vddy = ydd + r10 * ex + r11 * ey + r12 * ez
                vddz = zdd + r20 * ex + r21 * ey + r22 * ez
                accs.append((vx * vddx + vy * vddy + vz * vddz + vdx * vdx + vdy * vdy + vdz * vdz
                             - rate * rate) * inv)
        return lengths, rates, accs

# One 6-DOF pose, scalar fast path (the tests check it against the array forms above)
# ---------------------------------------------------------------------------------------------

def _inverse6(rows: list, max_condition: float, norm_bound: float) -> list | None:
    """The inverse (six lists) of the 6x6 ``rows``; None when it is singular or its 1-norm
    condition number exceeds ``max_condition`` (the caller falls back to the array form).
    ``norm_bound`` >= the 1-norm of ``rows``: ||A||_1 ||A^-1||_1 <= norm_bound * 6 max|A^-1_ij|
    decides at once in the usual, well-conditioned case; else the exact 1-norms decide."""
    try:
        inv = np.linalg.inv(rows).tolist()
    except np.linalg.LinAlgError:
        return None
    if 6.0 * norm_bound * max([max(map(abs, r)) for r in inv]) <= max_condition:
        return inv
    norm = max([sum(col) for col in zip(*[list(map(abs, r)) for r in rows])])
    norm_inv = max([sum(col) for col in zip(*[list(map(abs, r)) for r in inv])])
    return inv if norm * norm_inv <= max_condition else None


def _matvec(rows: list, vector: list) -> list:
    mul = operator.mul
    return [sum(map(mul, r, vector)) for r in rows]


def _floats(values) -> list:
    """Plain floats of a sequence or a numpy array."""
    if isinstance(values, np.ndarray):
        return values.astype(float, copy=False).ravel().tolist()
    return [float(v) for v in values]


class PoseKinematics:
    """Forward kinematics and pose derivatives of one 6-DOF pose in plain floats: what
    :func:`forward_kinematics_with_ik` followed by :func:`pose_derivatives_from_legs` gives,
    for a once-per-step caller (the HIL plant's ``pose6``; 3-4x faster than the numpy forms on
    one pose).

    Same Newton iteration (start, step limit 0.05 m / 0.2 rad, tolerance floor), same maths in
    another form: the rotation partials as cross products with the Euler axes in {2}
    (dR/drx a = e_x' x R a with e_x' = Rz Ry e_x, e_y' = Rz e_y, e_z), the second-order term
    from the angular velocity (alpha x r + w x (w x r)); one 6x6 inverse (numpy's, with the
    same 1-norm condition check) per Newton step and one for both derivative solves. The result
    agrees with the array forms to rounding (a few ulps; ``tests/test_kinematics.py``), not bit
    for bit. Anything unusual (lengths outside the limits or not finite, a near-singular
    Jacobian, no convergence) is handed to the array forms, which raise their
    ForwardKinematicsError.
    """

    def __init__(self, geometry: StewartGeometry) -> None:
        self.geometry = geometry
        a, b = geometry.platform_joints_m, geometry.base_joints_m
        self._legs = tuple(tuple(float(x) for x in (*a[i], *b[i])) for i in range(6))
        self._low = geometry.leg_min_m
        self._high = geometry.leg_max_m
        self._reach_m = 2.0 * (geometry.leg_max_m + float(np.max(np.abs(b)))
                               + float(np.max(np.abs(a))))
        # |J_ij| <= max(1, |a_i|) (unit legs; |e . (r x u)| <= |r| = |a_i|): a 1-norm bound
        self._norm_bound = 6.0 * max(1.0, float(np.max(np.linalg.norm(a, axis=1))))

    def _legs_at(self, q):
        """Per leg (length, unit leg u, r = R a, r x u) at pose q (six floats), and the Euler
        axes (e_x', e_y') in {2}."""
        x, y, z, rx, ry, rz = q
        cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                                  math.cos(rz), math.sin(rz))
        r00, r01, r02 = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
        r10, r11, r12 = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
        r20, r21, r22 = -sy, cy * sx, cy * cx
        sqrt = math.sqrt
        out = []
        for ax, ay, az, bx, by, bz in self._legs:
            px = r00 * ax + r01 * ay + r02 * az
            py = r10 * ax + r11 * ay + r12 * az
            pz = r20 * ax + r21 * ay + r22 * az
            vx, vy, vz = x + px - bx, y + py - by, z + pz - bz
            length = sqrt(vx * vx + vy * vy + vz * vz)
            ux, uy, uz = vx / length, vy / length, vz / length
            out.append((length, ux, uy, uz, px, py, pz,
                        py * uz - pz * uy, pz * ux - px * uz, px * uy - py * ux))
        return out, (cz * cy, sz * cy, -sy), (-sz, cz), (cx, sx, cy, sy, cz, sz)

    @staticmethod
    def _jacobian_rows(legs, ex, ey) -> list:
        """J rows [u, e_x'.(r x u), e_y'.(r x u), e_z.(r x u)] (legs from :meth:`_legs_at`)."""
        ex0, ex1, ex2 = ex
        ey0, ey1 = ey
        return [[ux, uy, uz, ex0 * wx + ex1 * wy + ex2 * wz, ey0 * wx + ey1 * wy, wz]
                for _, ux, uy, uz, _, _, _, wx, wy, wz in legs]

    def solve(self, leg_lengths, leg_rates, leg_accs, initial_pose, tol_m: float = 1e-12,
              max_iter: int = 50, max_condition: float = 1e10):
        """(pose6, pose6_rates, pose6_accs) as three lists of six floats for leg lengths [m],
        rates [m/s], accelerations [m/s^2] (six each), Newton from ``initial_pose`` (six
        floats). Raises ForwardKinematicsError as the array forms do."""
        target = _floats(leg_lengths)
        q = _floats(initial_pose)
        ok = (len(target) == 6 and len(q) == 6 and all(map(math.isfinite, target))
              and all(map(math.isfinite, q)))
        ok = ok and min(target) >= self._low and max(target) <= self._high
        result = self._solve(target, q, tol_m, max_iter, max_condition) if ok else None
        if result is not None:
            q, legs, ex, ey, trig = result
            try:
                j_inv = np.linalg.inv(self._jacobian_rows(legs, ex, ey)).tolist()
            except np.linalg.LinAlgError:
                j_inv = None
            if j_inv is not None:
                return (q, *self._derivatives(legs, ex, ey, trig, j_inv, leg_rates, leg_accs))
        # the array forms decide (and raise their errors)
        pose, ik = forward_kinematics_with_ik(self.geometry, np.asarray(leg_lengths, dtype=float),
                                              np.asarray(initial_pose, dtype=float), tol_m=tol_m,
                                              max_iter=max_iter, max_condition=max_condition)
        qd, qdd = pose_derivatives_from_legs(self.geometry, pose, leg_rates, leg_accs, _ik=ik)
        return pose.tolist(), qd.tolist(), qdd.tolist()

    def _solve(self, target: list, q: list, tol_m: float, max_iter: int, max_condition: float):
        tol = max(float(tol_m), 8.0 * _EPS * max(target))
        reach = self._reach_m
        for _ in range(max_iter + 1):
            legs, ex, ey, trig = self._legs_at(q)
            residual = [leg[0] - t for leg, t in zip(legs, target)]
            residual_max = max(map(abs, residual))
            if not math.isfinite(residual_max):
                return None
            if residual_max <= tol:
                return q, legs, ex, ey, trig
            if max(map(abs, q[:3])) > reach or max(map(abs, q[3:])) > 2.0 * math.pi:
                return None
            j_inv = _inverse6(self._jacobian_rows(legs, ex, ey), max_condition, self._norm_bound)
            if j_inv is None:
                return None
            step = _matvec(j_inv, residual)
            scale = max(1.0, max(map(abs, step[:3])) / 0.05, max(map(abs, step[3:])) / 0.2)
            q = [qi - si / scale for qi, si in zip(q, step)]
        return None

    @staticmethod
    def _derivatives(legs, ex, ey, trig, j_inv, leg_rates, leg_accs) -> tuple[list, list]:
        """(pose6_rates, pose6_accs): qd = J^-1 rates, qdd = J^-1 (accs - h(qd))."""
        qd = _matvec(j_inv, _floats(leg_rates))
        pxd, pyd, pzd, wx, wy, wz = qd
        cx, sx, cy, sy, cz, sz = trig
        ex0, ex1, ex2 = ex
        ey0, ey1 = ey
        # angular velocity in {2} and its part from the axes' motion (rates held)
        ox, oy, oz = wx * ex0 + wy * ey0, wx * ex1 + wy * ey1, wx * ex2 + wz
        ax_ = wx * (-sz * cy * wz - cz * sy * wy) - wy * cz * wz
        ay_ = wx * (cz * cy * wz - sz * sy * wy) - wy * sz * wz
        az_ = wx * (-cy * wy)
        rhs = []
        for (length, ux, uy, uz, px, py, pz, _, _, _), acc in zip(legs, _floats(leg_accs)):
            # r' = w x r, r'' (second-order part) = alpha x r + w x (w x r)
            rdx, rdy, rdz = oy * pz - oz * py, oz * px - ox * pz, ox * py - oy * px
            vdx, vdy, vdz = pxd + rdx, pyd + rdy, pzd + rdz
            rddx = ay_ * pz - az_ * py + oy * rdz - oz * rdy
            rddy = az_ * px - ax_ * pz + oz * rdx - ox * rdz
            rddz = ax_ * py - ay_ * px + ox * rdy - oy * rdx
            along = ux * vdx + uy * vdy + uz * vdz
            h = ((vdx * vdx + vdy * vdy + vdz * vdz) - along * along) / length \
                + ux * rddx + uy * rddy + uz * rddz
            rhs.append(acc - h)
        return qd, _matvec(j_inv, rhs)

