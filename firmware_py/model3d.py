"""3-D model of a loose object on the tray (DESIGN.md section 10, docs/PHYSICS3D.md).

Frames: {1} world (x right of the initial heading, y forward, z up, gravity along -z); {2} vehicle
(origin at the centre of the platform's base); {3} tray (origin at the tray's centre of rotation
in the tray surface). Rotations are ``R = Rz(rz) Ry(ry) Rx(rx)`` (:func:`firmware_py.kinematics.
rotation_matrix`); ``rx`` is the planar theta (pitch), ``ry`` the roll, ``rz`` the yaw.

A 6-DOF motion (:class:`Motion6`) holds coordinates ``(x, y, z, rx, ry, rz)`` and their first two
*time derivatives* (Euler-angle rates, not angular velocities) on the last axis. The vehicle's
motion is its pose in {1}; the platform's motion is the tray's pose relative to its neutral pose in
{2}: the tray origin sits at ``(x2, y2, h0 + z2)`` with ``R_2 = Rz(rz2) Ry(ry2) Rx(rx2)``;
``R_3 = R_1 R_2``. Angular velocities and accelerations returned here are in *body axes* (of the
frame they belong to) unless a name says ``_world``.

Two independent forms give the contact quantities (:class:`Contact3D`):

- the *world form* (:func:`contact_world3`), the HIL's truth: the object's acceleration from the
  second time derivatives of the rotation matrices (Euler-angle partial derivatives), its angular
  velocity and acceleration from ``R_3^T R_3'`` and ``R_3^T R_3''``;
- the *vehicle form* (:func:`contact_vehicle3`), what the firmware can compute: a 6-axis IMU's
  specific force and body rates, carried along a 3-D lever arm by rigid-body kinematics
  (``alpha x r + omega x (omega x r)``), then to the object through the platform's motion.

Both reduce exactly to :mod:`firmware_py.model` for motion in the y-z plane (x = ry = rz = 0).
:func:`contact_vehicle3_scalar_fn` is the vehicle form for one instant in plain floats, for the
online planners' inner loop; it is tested against the array form. Everything else is vectorised
over leading axes and holds no I/O.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import kinematics as _kin
from .model import ContactForces, ObjectParams

__all__ = [
    "Object3DParams",
    "Motion6",
    "Contact3D",
    "rotation_derivatives",
    "euler_body_rates",
    "vehicle_body_rates",
    "object_position_world3",
    "specific_force_vehicle3",
    "base_specific_force3_scalar",
    "base_specific_force3_rate_scalar",
    "base_specific_force3",
    "specific_force_at_point3",
    "contact_from_tray3",
    "contact_world3",
    "contact_vehicle3",
    "contact_vehicle3_scalar",
    "contact_vehicle3_scalar_fn",
    "contact_outputs3_fn",
    "contact_outputs3_scalar_fn",
    "spin_lever_m",
    "planar_contact",
]


def spin_lever_m(b_x: float, b_y: float) -> float:
    """Mean distance of a b_x by b_y rectangle's points from its centre [m].

    A uniformly loaded base with Coulomb friction mu_s can resist a yaw moment of at most
    ``mu_s * N * spin_lever_m`` (no tangential load at the same time). Closed form of
    ``(1/A) integral sqrt(x^2 + y^2) dA``; a 10 cm square gives 0.03826 m.
    """
    p, q = 0.5 * b_x, 0.5 * b_y
    r = math.hypot(p, q)
    return (2.0 * p * q * r + p**3 * math.log((q + r) / p) + q**3 * math.log((p + r) / q)) / (6.0 * p * q)


@dataclass(frozen=True)
class Object3DParams:
    """The object on the tray in 3-D and the model's constants.

    Defaults: the 10 cm cube of the planar model (DESIGN.md sections 4 and 10).

    Attributes:
        g: gravitational acceleration [m/s^2], along -z of the world.
        h0: neutral height of the tray origin above the base centre [m].
        dz: height of the object's centre of mass above the tray surface [m].
        b_x, b_y: the base rectangle's sides along the tray's x and y axes [m].
        mu_s: static friction coefficient [-].
        k_xx, k_yy, k_zz: principal inertia per unit mass about the centre of mass, principal axes
            along the tray's axes (an object standing square on the tray) [m^2]; ``None``: the
            solid box b_x by b_y by 2 dz (k_xx = (b_y^2 + (2 dz)^2) / 12, k_yy = (b_x^2 +
            (2 dz)^2) / 12, k_zz = (b_x^2 + b_y^2) / 12).

    Raises ValueError naming the first bad field.
    """

    g: float = 9.81
    h0: float = 0.40
    dz: float = 0.05
    b_x: float = 0.10
    b_y: float = 0.10
    mu_s: float = 0.3
    k_xx: float | None = None
    k_yy: float | None = None
    k_zz: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.dz, (int, float)) and math.isfinite(self.dz) and self.dz >= 0.0):
            raise ValueError(f"object.dz must be a finite number >= 0, got {self.dz!r}")
        for name in ("b_x", "b_y"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"object.{name} must be a positive finite number, got {value!r}")
        h2 = (2.0 * self.dz) ** 2
        defaults = {"k_xx": (self.b_y**2 + h2) / 12.0, "k_yy": (self.b_x**2 + h2) / 12.0,
                    "k_zz": (self.b_x**2 + self.b_y**2) / 12.0}
        for name, value in defaults.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        for name in ("g", "h0", "mu_s", "k_xx", "k_yy", "k_zz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"object.{name} must be a positive finite number, got {value!r}")

    @classmethod
    def from_planar(cls, p: ObjectParams, b_x: float | None = None, **overrides) -> "Object3DParams":
        """The 3-D object whose y-z section is the planar ``p`` (b_y = b, k_xx = k2; b_x = b
        unless given)."""
        values = dict(g=p.g, h0=p.h0, dz=p.dz, b_x=p.b if b_x is None else b_x, b_y=p.b,
                      mu_s=p.mu_s, k_xx=float(p.k2))
        values.update(overrides)
        return cls(**values)

    def planar(self) -> ObjectParams:
        """The planar model of the y-z section (b = b_y, k2 = k_xx)."""
        return ObjectParams(g=self.g, h0=self.h0, dz=self.dz, b=self.b_y, mu_s=self.mu_s, k2=self.k_xx)

    @property
    def inertia(self) -> np.ndarray:
        """K, the inertia per unit mass about the centre of mass in tray axes [m^2], (3, 3)."""
        return np.diag([self.k_xx, self.k_yy, self.k_zz])

    @property
    def spin_lever_m(self) -> float:
        return spin_lever_m(self.b_x, self.b_y)

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in
                ("g", "h0", "dz", "b_x", "b_y", "mu_s", "k_xx", "k_yy", "k_zz")}


class Motion6(NamedTuple):
    """A 6-DOF motion: coordinates (x, y, z, rx, ry, rz) [m, rad] on the last axis and their first
    and second time derivatives (Euler-angle rates, not angular velocities)."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @staticmethod
    def zeros(shape: tuple[int, ...] = ()) -> "Motion6":
        z = np.zeros(shape + (6,))
        return Motion6(z, z.copy(), z.copy())

    @staticmethod
    def from_planar(q, qd, qdd) -> "Motion6":
        """Embed a planar motion (last axis (y, z, theta)) as (0, y, z, theta, 0, 0)."""
        def embed(a):
            a = np.asarray(a, dtype=float)
            out = np.zeros(a.shape[:-1] + (6,))
            out[..., 1:4] = a
            return out
        return Motion6(embed(q), embed(qd), embed(qdd))

    def at(self, index) -> "Motion6":
        return Motion6(self.q[index], self.qd[index], self.qdd[index])


class Contact3D(NamedTuple):
    """What the tray must supply to keep the object still, per unit mass (tray axes {3}).

    f_tx, f_ty: tangential specific force along the tray's x and y axes [m/s^2].
    f_n: normal specific force along the tray's z axis [m/s^2]; lift-off when <= 0.
    mu: required static friction sqrt(f_tx^2 + f_ty^2) / f_n (friction cone) [-]; +inf where
        f_n <= 0.
    m_x, m_y: reaction moment per unit mass about the base point below the centre of mass, tray x
        and y axes [m^2/s^2] (planar: m_r = m_x).
    m_z: the yaw moment per unit mass the base's friction must supply (= H_z) [m^2/s^2].
    n_min: f_n / 2 - max(|m_x| / b_y, |m_y| / b_x) [m/s^2]: >= 0 iff the centre of pressure lies
        inside the base rectangle (tipping when < 0).
    spin_margin: mu_s f_n spin_lever - |m_z| [m^2/s^2]: the base spins when < 0 (a check that
        ignores the tangential load the same friction carries).
    """

    f_tx: np.ndarray
    f_ty: np.ndarray
    f_n: np.ndarray
    mu: np.ndarray
    m_x: np.ndarray
    m_y: np.ndarray
    m_z: np.ndarray
    n_min: np.ndarray
    spin_margin: np.ndarray


def planar_contact(c: Contact3D) -> ContactForces:
    """The planar columns of a 3-D contact: f_t = f_ty, m_r = m_x, with the 3-D mu and n_min."""
    return ContactForces(c.f_ty, c.f_n, c.m_x, c.mu, c.n_min)


# ---------------------------------------------------------------------------------------------
# Rotations and angular rates
# ---------------------------------------------------------------------------------------------

def rotation_derivatives(angles, rates, accs):
    """R = Rz Ry Rx and its first two time derivatives, each (..., 3, 3).

    ``angles`` (rx, ry, rz) [rad], ``rates`` their time derivatives [rad/s], ``accs`` their second
    derivatives [rad/s^2], shape (..., 3). Uses the Euler-angle partial derivatives of
    :mod:`firmware_py.kinematics`.
    """
    angles = np.asarray(angles, dtype=float)
    rates = np.asarray(rates, dtype=float)
    accs = np.asarray(accs, dtype=float)
    rot, d_rot = _kin._rotation_and_partials(angles)
    rot_d = np.einsum("...ijk,...k->...ij", d_rot, rates)
    rot_dd = np.einsum("...ijk,...k->...ij", d_rot, accs) + _kin._rotation_second_order(angles, rates)
    return rot, rot_d, rot_dd


def euler_body_rates(angles, rates, accs):
    """Angular velocity and acceleration in body axes from Euler angles and their derivatives.

    For R = Rz(c) Ry(b) Rx(a): omega = (a' - c' sin b, b' cos a + c' cos b sin a,
    c' cos b cos a - b' sin a); alpha = d omega / dt (body-axis components of the angular
    acceleration, since omega x omega = 0). Shapes (..., 3) [rad/s], [rad/s^2].
    """
    angles = np.asarray(angles, dtype=float)
    rates = np.asarray(rates, dtype=float)
    accs = np.asarray(accs, dtype=float)
    a, b = angles[..., 0], angles[..., 1]
    ad, bd, cd = rates[..., 0], rates[..., 1], rates[..., 2]
    add, bdd, cdd = accs[..., 0], accs[..., 1], accs[..., 2]
    sa, ca, sb, cb = np.sin(a), np.cos(a), np.sin(b), np.cos(b)
    omega = np.stack([ad - cd * sb, bd * ca + cd * cb * sa, cd * cb * ca - bd * sa], -1)
    alpha = np.stack([
        add - cdd * sb - cd * cb * bd,
        bdd * ca - bd * sa * ad + cdd * cb * sa - cd * sb * bd * sa + cd * cb * ca * ad,
        cdd * cb * ca - cd * sb * bd * ca - cd * cb * sa * ad - bdd * sa - bd * ca * ad,
    ], -1)
    return omega, alpha


def vehicle_body_rates(vehicle: Motion6):
    """What an ideal gyro on the vehicle reads (and its derivative): omega_1, alpha_1 in vehicle
    axes [rad/s], [rad/s^2], each (..., 3)."""
    return euler_body_rates(vehicle.q[..., 3:], vehicle.qd[..., 3:], vehicle.qdd[..., 3:])


def _vee(m: np.ndarray) -> np.ndarray:
    """The vector of the antisymmetric part of m (..., 3, 3): skew(w) -> w."""
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], -1)


def _mv(m, v):
    return np.einsum("...ij,...j->...i", m, v)


def _mtv(m, v):
    return np.einsum("...ji,...j->...i", m, v)


def _tray_offset(platform: Motion6, p: Object3DParams):
    """r_23 and its derivatives: the tray origin relative to the base centre, vehicle axes [m]."""
    r = platform.q[..., :3] + np.array([0.0, 0.0, p.h0])
    return r, platform.qd[..., :3], platform.qdd[..., :3]


# ---------------------------------------------------------------------------------------------
# Contact quantities
# ---------------------------------------------------------------------------------------------

def contact_from_tray3(f_tray, omega3, alpha3, p: Object3DParams) -> Contact3D:
    """Contact quantities from the specific force in tray axes and the tray's (= object's) angular
    velocity and acceleration in tray axes, each (..., 3) [m/s^2, rad/s, rad/s^2]."""
    f = np.asarray(f_tray, dtype=float)
    w = np.asarray(omega3, dtype=float)
    a = np.asarray(alpha3, dtype=float)
    k = np.array([p.k_xx, p.k_yy, p.k_zz])
    h = k * a + np.cross(w, k * w)
    f_tx, f_ty, f_n = f[..., 0], f[..., 1], f[..., 2]
    m_x = h[..., 0] - p.dz * f_ty
    m_y = h[..., 1] + p.dz * f_tx
    m_z = h[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.where(f_n > 0.0, np.hypot(f_tx, f_ty) / np.where(f_n > 0.0, f_n, 1.0), np.inf)
    n_min = 0.5 * f_n - np.maximum(np.abs(m_x) / p.b_y, np.abs(m_y) / p.b_x)
    spin_margin = p.mu_s * f_n * p.spin_lever_m - np.abs(m_z)
    return Contact3D(f_tx, f_ty, f_n, mu, m_x, m_y, m_z, n_min, spin_margin)


def _tray_kinematics_world(vehicle: Motion6, platform: Motion6, p: Object3DParams):
    """World path: R_3, R_3', R_3'' and the acceleration of Q in the world."""
    r1, r1d, r1dd = rotation_derivatives(vehicle.q[..., 3:], vehicle.qd[..., 3:], vehicle.qdd[..., 3:])
    r2, r2d, r2dd = rotation_derivatives(platform.q[..., 3:], platform.qd[..., 3:], platform.qdd[..., 3:])
    r3 = r1 @ r2
    r3d = r1d @ r2 + r1 @ r2d
    r3dd = r1dd @ r2 + 2.0 * (r1d @ r2d) + r1 @ r2dd
    s, sd, sdd = _tray_offset(platform, p)
    r3q = np.array([0.0, 0.0, p.dz])
    a_q = (vehicle.qdd[..., :3] + _mv(r1dd, s) + 2.0 * _mv(r1d, sd) + _mv(r1, sdd)
           + np.einsum("...ij,j->...i", r3dd, r3q))
    return r3, r3d, r3dd, a_q


def object_position_world3(vehicle: Motion6, platform: Motion6, p: Object3DParams) -> np.ndarray:
    """p_Q in the world [m], (..., 3) (for finite-difference checks and plots)."""
    r1 = _kin.rotation_matrix(vehicle.q[..., 3], vehicle.q[..., 4], vehicle.q[..., 5])
    r2 = _kin.rotation_matrix(platform.q[..., 3], platform.q[..., 4], platform.q[..., 5])
    s = _tray_offset(platform, p)[0] + np.einsum("...ij,j->...i", r2, np.array([0.0, 0.0, p.dz]))
    return vehicle.q[..., :3] + _mv(r1, s)


def contact_world3(vehicle: Motion6, platform: Motion6, p: Object3DParams) -> Contact3D:
    """World form (the HIL's truth): f = R_3^T (a_Q + (0, 0, g)); omega_3 = vee(R_3^T R_3'),
    alpha_3 = vee(R_3^T R_3'') (the antisymmetric part; omega^2 terms are symmetric)."""
    r3, r3d, r3dd, a_q = _tray_kinematics_world(vehicle, platform, p)
    f = _mtv(r3, a_q + np.array([0.0, 0.0, p.g]))
    r3t = np.swapaxes(r3, -1, -2)
    return contact_from_tray3(f, _vee(r3t @ r3d), _vee(r3t @ r3dd), p)


def specific_force_vehicle3(vehicle: Motion6, r_vehicle_m, p: Object3DParams) -> np.ndarray:
    """What an ideal accelerometer fixed on the vehicle at ``r_vehicle_m`` (vehicle axes, from
    the base centre, (3,) [m]) reads: R_1^T (a_P + (0, 0, g)) in vehicle axes [m/s^2] (world path)."""
    r = np.asarray(r_vehicle_m, dtype=float)
    r1, _, r1dd = rotation_derivatives(vehicle.q[..., 3:], vehicle.qd[..., 3:], vehicle.qdd[..., 3:])
    a_p = vehicle.qdd[..., :3] + np.einsum("...ij,j->...i", r1dd, r)
    return _mtv(r1, a_p + np.array([0.0, 0.0, p.g]))


def _lever_arm_term3(omega, alpha, r) -> np.ndarray:
    """alpha x r + omega x (omega x r) [m/s^2]: how much more specific force a point r feels."""
    omega = np.asarray(omega, dtype=float)
    alpha = np.asarray(alpha, dtype=float)
    r = np.broadcast_to(np.asarray(r, dtype=float), np.broadcast_shapes(omega.shape, alpha.shape))
    return np.cross(alpha, r) + np.cross(omega, np.cross(omega, r))


def specific_force_at_point3(f_base_vehicle, omega1, alpha1, r_vehicle_m) -> np.ndarray:
    """Carry a vehicle-axes specific force from the base centre to the point r (vehicle axes):
    f_P = f_O + alpha x r + omega x (omega x r) [m/s^2]."""
    return np.asarray(f_base_vehicle, dtype=float) + _lever_arm_term3(omega1, alpha1, r_vehicle_m)


def base_specific_force3(f_imu_vehicle, omega1, alpha1, r_imu_vehicle_m) -> np.ndarray:
    """Specific force at the base centre from an IMU reading at lever arm ``r_imu_vehicle_m``."""
    return np.asarray(f_imu_vehicle, dtype=float) - _lever_arm_term3(omega1, alpha1, r_imu_vehicle_m)


def contact_vehicle3(f_imu_vehicle, omega1, alpha1, r_imu_vehicle_m, platform: Motion6,
                     p: Object3DParams) -> Contact3D:
    """Vehicle form: contact quantities from a 6-axis IMU and the platform's motion.

    Args:
        f_imu_vehicle: specific force at the IMU's mount point, vehicle axes [m/s^2], (..., 3).
        omega1, alpha1: the vehicle's angular velocity and acceleration, vehicle axes (..., 3).
        r_imu_vehicle_m: the IMU's mount point from the base centre, vehicle axes (3,) [m].
        platform: the tray's motion relative to its neutral pose in {2}.
    """
    w1 = np.asarray(omega1, dtype=float)
    a1 = np.asarray(alpha1, dtype=float)
    f_base = base_specific_force3(f_imu_vehicle, w1, a1, r_imu_vehicle_m)
    ang = platform.q[..., 3:]
    r2 = _kin.rotation_matrix(ang[..., 0], ang[..., 1], ang[..., 2])
    w2, a2 = euler_body_rates(ang, platform.qd[..., 3:], platform.qdd[..., 3:])
    r3q = np.broadcast_to(np.array([0.0, 0.0, p.dz]), w2.shape)
    o, od, odd = _tray_offset(platform, p)
    s = o + _mv(r2, r3q)
    sd = od + _mv(r2, np.cross(w2, r3q))
    sdd = odd + _mv(r2, np.cross(a2, r3q) + np.cross(w2, np.cross(w2, r3q)))
    f_q = f_base + sdd + 2.0 * np.cross(w1, sd) + _lever_arm_term3(w1, a1, s)
    w1_3 = _mtv(r2, w1)
    return contact_from_tray3(_mtv(r2, f_q), w1_3 + w2, _mtv(r2, a1) + np.cross(w1_3, w2) + a2, p)


def _contact_outputs_fn(p: Object3DParams, sin, cos):
    """The vehicle form's arithmetic up to its outputs, the object's constants bound:
    ``core(f_base, omega1, alpha1, q2, qd2, qdd2) -> (f_tx, f_ty, f_n, m_x, m_y, m_z)``, each
    argument a sequence of its components (3 or 6). Elementwise: plain floats with math's sin and
    cos (:func:`contact_vehicle3_scalar_fn`), arrays with numpy's (:func:`contact_outputs3_fn`)."""
    g_dz, h0 = float(p.dz), float(p.h0)
    kx, ky, kz = float(p.k_xx), float(p.k_yy), float(p.k_zz)

    def core(f_base, omega1, alpha1, q2, qd2, qdd2):
        fx, fy, fz = f_base
        wx, wy, wz = omega1
        ax, ay, az = alpha1
        x2, y2, z2, a, b, c = q2
        x2d, y2d, z2d, ad, bd, cd = qd2
        x2dd, y2dd, z2dd, add, bdd, cdd = qdd2
        sa, ca, sb, cb, sc, cc = sin(a), cos(a), sin(b), cos(b), sin(c), cos(c)
        # R_2 = Rz(c) Ry(b) Rx(a); its third column is the tray normal in vehicle axes.
        r00, r01, r02 = cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa
        r10, r11, r12 = sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa
        r20, r21, r22 = -sb, cb * sa, cb * ca
        # The tray's angular velocity / acceleration relative to the vehicle, tray axes.
        u = ad - cd * sb
        v = bd * ca + cd * cb * sa
        w = cd * cb * ca - bd * sa
        du = add - cdd * sb - cd * cb * bd
        dv = bdd * ca - bd * sa * ad + cdd * cb * sa - cd * sb * bd * sa + cd * cb * ca * ad
        dw = cdd * cb * ca - cd * sb * bd * ca - cd * cb * sa * ad - bdd * sa - bd * ca * ad
        # r_3Q = (0, 0, dz): w2 x r = dz (v, -u, 0); a2 x r + w2 x (w2 x r) = dz (dv + u w, v w - du, -(u^2 + v^2)).
        ex, ey, ez = g_dz * v, -g_dz * u, 0.0
        gx, gy, gz = g_dz * (dv + u * w), g_dz * (v * w - du), -g_dz * (u * u + v * v)
        sx = x2 + r02 * g_dz
        sy = y2 + r12 * g_dz
        sz = h0 + z2 + r22 * g_dz
        sdx = x2d + r00 * ex + r01 * ey
        sdy = y2d + r10 * ex + r11 * ey
        sdz = z2d + r20 * ex + r21 * ey
        sddx = x2dd + r00 * gx + r01 * gy + r02 * gz
        sddy = y2dd + r10 * gx + r11 * gy + r12 * gz
        sddz = z2dd + r20 * gx + r21 * gy + r22 * gz
        # f_Q = f_O + s'' + 2 w1 x s' + a1 x s + w1 x (w1 x s), vehicle axes.
        cx = wy * sz - wz * sy
        cy = wz * sx - wx * sz
        cz = wx * sy - wy * sx
        qx = fx + sddx + 2.0 * (wy * sdz - wz * sdy) + (ay * sz - az * sy) + (wy * cz - wz * cy)
        qy = fy + sddy + 2.0 * (wz * sdx - wx * sdz) + (az * sx - ax * sz) + (wz * cx - wx * cz)
        qz = fz + sddz + 2.0 * (wx * sdy - wy * sdx) + (ax * sy - ay * sx) + (wx * cy - wy * cx)
        f_tx = r00 * qx + r10 * qy + r20 * qz
        f_ty = r01 * qx + r11 * qy + r21 * qz
        f_n = r02 * qx + r12 * qy + r22 * qz
        # Tray (= object) angular velocity and acceleration in tray axes.
        w13x = r00 * wx + r10 * wy + r20 * wz
        w13y = r01 * wx + r11 * wy + r21 * wz
        w13z = r02 * wx + r12 * wy + r22 * wz
        ox, oy, oz = w13x + u, w13y + v, w13z + w
        alx = r00 * ax + r10 * ay + r20 * az + (w13y * w - w13z * v) + du
        aly = r01 * ax + r11 * ay + r21 * az + (w13z * u - w13x * w) + dv
        alz = r02 * ax + r12 * ay + r22 * az + (w13x * v - w13y * u) + dw
        hx = kx * alx + (oy * kz * oz - oz * ky * oy)
        hy = ky * aly + (oz * kx * ox - ox * kz * oz)
        hz = kz * alz + (ox * ky * oy - oy * kx * ox)
        m_x = hx - g_dz * f_ty
        m_y = hy + g_dz * f_tx
        return f_tx, f_ty, f_n, m_x, m_y, hz

    return core


@functools.lru_cache(maxsize=16)
def contact_outputs3_fn(p: Object3DParams):
    """The vehicle form's outputs over arrays (a planner's prediction knots), constants bound:
    ``fn(f_base, omega1, alpha1, q2, qd2, qdd2) -> (f_tx, f_ty, f_n, m_x, m_y, m_z)``, each
    argument with its components on the *first* axis ((3, ...) resp. (6, ...)), f_base at the
    base centre (as for :func:`contact_vehicle3_scalar_fn`). Elementwise numpy: one call
    evaluates many knots (and finite-difference perturbations of them) for the cost of a few;
    tested against :func:`contact_vehicle3`."""
    return _contact_outputs_fn(p, np.sin, np.cos)


@functools.lru_cache(maxsize=16)
def contact_outputs3_scalar_fn(p: Object3DParams):
    """:func:`contact_outputs3_fn` for one instant in plain floats (3- and 6-sequences of floats
    in, six floats out; ~4 us, a few times faster per instant than the array form's call)."""
    return _contact_outputs_fn(p, math.sin, math.cos)


@functools.lru_cache(maxsize=16)
def contact_vehicle3_scalar_fn(p: Object3DParams):
    """The scalar vehicle form with the object's constants bound.

    ``fn(f_base, omega1, alpha1, q2, qd2, qdd2) -> (f_tx, f_ty, f_n, mu, m_x, m_y, m_z, n_min,
    spin_margin)``: ``f_base`` the specific force at the *base centre* in vehicle axes (carry an
    IMU reading there with :func:`base_specific_force3` first), ``omega1``, ``alpha1`` the
    vehicle's body rates (3 floats each), ``q2, qd2, qdd2`` the platform's coordinates and their
    time derivatives (6 floats each). Plain float arithmetic (about 10x faster than the array
    form for one instant); tested against :func:`contact_vehicle3`.
    """
    core = contact_outputs3_scalar_fn(p)
    inv_bx, inv_by = 1.0 / p.b_x, 1.0 / p.b_y
    spin = float(p.mu_s) * p.spin_lever_m
    sqrt, inf = math.sqrt, math.inf

    def fn(f_base, omega1, alpha1, q2, qd2, qdd2):
        f_tx, f_ty, f_n, m_x, m_y, hz = core(f_base, omega1, alpha1, q2, qd2, qdd2)
        mu = sqrt(f_tx * f_tx + f_ty * f_ty) / f_n if f_n > 0.0 else inf
        tip_x = (m_x if m_x >= 0.0 else -m_x) * inv_by
        tip_y = (m_y if m_y >= 0.0 else -m_y) * inv_bx
        n_min = 0.5 * f_n - (tip_x if tip_x >= tip_y else tip_y)
        return (f_tx, f_ty, f_n, mu, m_x, m_y, hz, n_min,
                spin * f_n - (hz if hz >= 0.0 else -hz))

    return fn


def contact_vehicle3_scalar(f_base, omega1, alpha1, q2, qd2, qdd2, p: Object3DParams):
    """Scalar twin of :func:`contact_vehicle3` for one instant (see
    :func:`contact_vehicle3_scalar_fn`; hot loops should hold that function instead)."""
    return contact_vehicle3_scalar_fn(p)(f_base, omega1, alpha1, q2, qd2, qdd2)


def base_specific_force3_scalar(f_imu, omega1, alpha1, r_imu):
    """Scalar twin of :func:`base_specific_force3` for one instant (3-sequences of floats ->
    a 3-tuple): f_O = f_P - (alpha x r + omega x (omega x r)) [m/s^2], vehicle axes."""
    fx, fy, fz = f_imu
    wx, wy, wz = omega1
    ax, ay, az = alpha1
    rx, ry, rz = r_imu
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx     # omega x r
    return (fx - (ay * rz - az * ry) - (wy * cz - wz * cy),
            fy - (az * rx - ax * rz) - (wz * cx - wx * cz),
            fz - (ax * ry - ay * rx) - (wx * cy - wy * cx))


def base_specific_force3_rate_scalar(f_imu_rate, omega1, alpha1, alpha1_rate, r_imu):
    """The time derivative of :func:`base_specific_force3_scalar` (3-sequences of floats -> a
    3-tuple, vehicle axes): f_O' = f_P' - (alpha' x r + alpha x (omega x r) + omega x (alpha x r))
    [m/s^3]. ``alpha1_rate`` may be zeros where alpha1' is too noisy to use."""
    fx, fy, fz = f_imu_rate
    wx, wy, wz = omega1
    ax, ay, az = alpha1
    jx, jy, jz = alpha1_rate
    rx, ry, rz = r_imu
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx     # omega x r
    bx, by, bz = ay * rz - az * ry, az * rx - ax * rz, ax * ry - ay * rx     # alpha x r
    return (fx - (jy * rz - jz * ry) - (ay * cz - az * cy) - (wy * bz - wz * by),
            fy - (jz * rx - jx * rz) - (az * cx - ax * cz) - (wz * bx - wx * bz),
            fz - (jx * ry - jy * rx) - (ax * cy - ay * cx) - (wx * by - wy * bx))
