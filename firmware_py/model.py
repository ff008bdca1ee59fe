"""Planar model of a loose object on the tray (paper section 2, docs/PHYSICS.md).

Frames: {1} world (y forward, z up, gravity along -z), {2} vehicle (origin at the centre of the
platform's base), {3} tray (origin at the tray's centre of rotation in the tray surface). Angles are
counter-clockwise about x: a positive angle rotates +y towards +z.

Planar motions are arrays whose last axis is ``(y, z, theta)``: the vehicle's pose ``q1`` in {1}, the
platform's pose ``q2 = (y2, z2, theta2)`` relative to its neutral pose in {2} (the tray's origin sits
at ``(y2, h0 + z2)``). Every function here is vectorised over leading axes (a whole run at once) and
holds no I/O.

Two independent forms give the object's contact forces:

- the *world form* (:func:`contact_world`): from the vehicle's and platform's poses and their
  derivatives, the truth that the HIL scores by;
- the *vehicle form* (:func:`contact_vehicle`): from what the firmware can measure, the specific force
  at the IMU's mount point in the vehicle frame, the gyro rate, its derivative, and the IMU's lever arm.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "ObjectParams",
    "PlanarMotion",
    "ContactForces",
    "rot2",
    "contact_world",
    "contact_vehicle",
    "contact_from_tray_force",
    "contact_vehicle_scalar",
    "contact_vehicle_scalar_fn",
    "object_position_world",
    "specific_force_vehicle",
    "specific_force_vehicle_scalar",
    "specific_force_at_point",
    "base_specific_force",
]


@dataclass(frozen=True)
class ObjectParams:
    """The object on the tray and the constants of the model.

    Defaults: a 10 cm cube standing on the tray (docs/PHYSICS.md).

    Attributes:
        g: gravitational acceleration [m/s^2], along -z of the world frame.
        h0: neutral height of the tray's centre of rotation above the base centre [m].
        dz: height of the object's centre of mass above the tray surface [m].
        b: width of the object's base in the plane of motion [m] (two contact edges b apart).
        mu_s: static friction coefficient between object and tray [-].
        k2: I_xx / m about the centre of mass [m^2]; ``None`` means the solid cube of base ``b``
            and height ``2 dz``: ``(b^2 + (2 dz)^2) / 12``.
    """

    g: float = 9.81
    h0: float = 0.40
    dz: float = 0.05
    b: float = 0.10
    mu_s: float = 0.3
    k2: float | None = None

    def __post_init__(self) -> None:
        if self.k2 is None:
            object.__setattr__(self, "k2", (self.b**2 + (2.0 * self.dz) ** 2) / 12.0)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        # dz first: a bad dz or b would otherwise surface as a bad derived k2.
        if not (math.isfinite(self.dz) and self.dz >= 0.0):
            raise ValueError(f"object.dz must be a finite number >= 0, got {self.dz!r}")
        for name in ("g", "h0", "b", "k2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"object.{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.mu_s) and self.mu_s > 0.0):
            raise ValueError(f"object.mu_s must be > 0, got {self.mu_s!r}")

    def as_dict(self) -> dict[str, float]:
        return {"g": self.g, "h0": self.h0, "dz": self.dz, "k2": float(self.k2), "b": self.b, "mu_s": self.mu_s}


class PlanarMotion(NamedTuple):
    """A planar motion and its first two time derivatives; last axis ``(y, z, theta)``.

    Units: m, m, rad; m/s, m/s, rad/s; m/s^2, m/s^2, rad/s^2.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @staticmethod
    def zeros(shape: tuple[int, ...] = ()) -> "PlanarMotion":
        z = np.zeros(shape + (3,))
        return PlanarMotion(z, z.copy(), z.copy())

    def at(self, index) -> "PlanarMotion":
        return PlanarMotion(self.q[index], self.qd[index], self.qdd[index])


class ContactForces(NamedTuple):
    """What the tray must supply to keep the object still, per unit mass.

    f_t: tangential (friction) specific force along the tray's y axis [m/s^2].
    f_n: normal specific force along the tray's z axis [m/s^2]; lift-off when <= 0.
    m_r: reaction moment / mass about the centre of mass [m^2/s^2] (paper eq. 4).
    mu: required static friction |f_t| / f_n [-]; +inf where f_n <= 0.
    n_min: smaller edge normal force / mass of a two-edge contact [m/s^2]; tipping when < 0.
    """

    f_t: np.ndarray
    f_n: np.ndarray
    m_r: np.ndarray
    mu: np.ndarray
    n_min: np.ndarray


def rot2(angle_rad):
    """Rotation matrices R(a) = [[cos a, -sin a], [sin a, cos a]], shape (..., 2, 2)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    if np.ndim(c) == 0:  # one angle (the HIL's per-step calls): one small array, no stacking
        return np.array([[c, -s], [s, c]], dtype=float)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _apply(rotation: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", rotation, v)


def _perp(v: np.ndarray) -> np.ndarray:
    """J v with J = R(pi/2): (y, z) -> (-z, y)."""
    if np.ndim(v) == 1:  # one vector: no stacking
        return np.array([-v[1], v[0]], dtype=float)
    return np.stack([-v[..., 1], v[..., 0]], -1)


def _second_derivative_rotated(angle, rate, acc, v, vd, vdd):
    """d^2/dt^2 [R(a) v] = R(a) [v'' + 2 a' J v' + a'' J v - a'^2 v]."""
    rate = np.asarray(rate)[..., None]
    acc = np.asarray(acc)[..., None]
    inner = vdd + 2.0 * rate * _perp(vd) + acc * _perp(v) - rate**2 * v
    return _apply(rot2(angle), inner)


def contact_from_tray_force(f_t, f_n, phi_dd, p: ObjectParams) -> ContactForces:
    """Contact quantities from the specific force in tray axes and the object's angular acceleration.

    ``phi_dd`` is the object's (= tray's) angular acceleration in the world [rad/s^2].
    """
    f_t = np.asarray(f_t, dtype=float)
    f_n = np.asarray(f_n, dtype=float)
    m_r = p.k2 * np.asarray(phi_dd, dtype=float) - f_t * p.dz
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # tiny f_n: mu = inf
        mu = np.where(f_n > 0.0, np.abs(f_t) / np.where(f_n > 0.0, f_n, 1.0), np.inf)
    n_min = f_n / 2.0 - np.abs(m_r) / p.b
    return ContactForces(f_t, f_n, m_r, mu, n_min)


def _tray_offset(q2: np.ndarray, p: ObjectParams) -> np.ndarray:
    """r_23: position of the tray origin relative to the base centre, in the vehicle frame [m]."""
    return np.stack([q2[..., 0], p.h0 + q2[..., 1]], -1)


def object_position_world(vehicle: PlanarMotion, platform: PlanarMotion, p: ObjectParams) -> np.ndarray:
    """p_Q in the world frame [m] (used to cross-check accelerations by finite differences)."""
    r_3q = np.array([0.0, p.dz])
    theta1, theta2 = vehicle.q[..., 2], platform.q[..., 2]
    return (
        vehicle.q[..., :2]
        + _apply(rot2(theta1), _tray_offset(platform.q, p))
        + _apply(rot2(theta1 + theta2), np.broadcast_to(r_3q, vehicle.q.shape[:-1] + (2,)))
    )


def _tray_axes_components(f: np.ndarray, phi: np.ndarray):
    c, s = np.cos(phi), np.sin(phi)
    f_t = f[..., 0] * c + f[..., 1] * s
    f_n = -f[..., 0] * s + f[..., 1] * c
    return f_t, f_n


def contact_world(vehicle: PlanarMotion, platform: PlanarMotion, p: ObjectParams) -> ContactForces:
    """World form: contact forces from world-frame poses and derivatives (the HIL's truth).

    a_Q = a_1 + d2/dt2[R(theta1) r_23] + d2/dt2[R(theta1 + theta2) r_3Q]; f = a_Q + (0, g);
    f_t, f_n are f's components along the tray's axes R(phi) e_y, R(phi) e_z, phi = theta1 + theta2.
    """
    theta1, w1, a1 = vehicle.q[..., 2], vehicle.qd[..., 2], vehicle.qdd[..., 2]
    phi = theta1 + platform.q[..., 2]
    phi_d = w1 + platform.qd[..., 2]
    phi_dd = a1 + platform.qdd[..., 2]
    r_23 = _tray_offset(platform.q, p)
    r_23_d = platform.qd[..., :2]
    r_23_dd = platform.qdd[..., :2]
    r_3q = np.broadcast_to(np.array([0.0, p.dz]), r_23.shape)
    zero = np.zeros_like(r_3q)
    a_q = (
        vehicle.qdd[..., :2]
        + _second_derivative_rotated(theta1, w1, a1, r_23, r_23_d, r_23_dd)
        + _second_derivative_rotated(phi, phi_d, phi_dd, r_3q, zero, zero)
    )
    f = a_q + np.array([0.0, p.g])
    f_t, f_n = _tray_axes_components(f, phi)
    return contact_from_tray_force(f_t, f_n, phi_dd, p)


def specific_force_vehicle(vehicle: PlanarMotion, r_vehicle, p: ObjectParams) -> np.ndarray:
    """Specific force R(theta1)^T (a_P + (0, g)) at a point fixed on the vehicle, in the vehicle frame.

    ``r_vehicle`` is the point's offset from the base centre in the vehicle frame [m] (shape (2,)).
    This is what an ideal accelerometer mounted there reads.
    """
    r = np.broadcast_to(np.asarray(r_vehicle, dtype=float), vehicle.q.shape[:-1] + (2,))
    theta1 = vehicle.q[..., 2]
    a_p = vehicle.qdd[..., :2] + _second_derivative_rotated(
        theta1, vehicle.qd[..., 2], vehicle.qdd[..., 2], r, np.zeros_like(r), np.zeros_like(r)
    )
    return _apply(np.swapaxes(rot2(theta1), -1, -2), a_p + np.array([0.0, p.g]))


def specific_force_vehicle_scalar(theta1: float, omega1: float, alpha1: float,
                                  a_y: float, a_z: float, r_y: float, r_z: float,
                                  g: float) -> tuple[float, float]:
    """Scalar twin of :func:`specific_force_vehicle` for one instant (the HIL's IMU, per sample).

    Vehicle pitch ``theta1`` [rad], rate ``omega1`` [rad/s], acceleration ``alpha1`` [rad/s^2],
    base-centre acceleration ``(a_y, a_z)`` in the world [m/s^2], point ``(r_y, r_z)`` in the
    vehicle frame [m], gravity ``g`` [m/s^2]. Returns ``(f_y, f_z)`` in the vehicle frame
    [m/s^2], the same floating-point operations in the same order as the array form (the test
    suite checks they agree bit for bit).
    """
    c, s = math.cos(theta1), math.sin(theta1)
    ww = omega1 * omega1
    in_y = alpha1 * -r_z - ww * r_y  # R(theta1) [alpha1 J r - omega1^2 r]
    in_z = alpha1 * r_y - ww * r_z
    b_y = a_y + (c * in_y + -s * in_z)
    b_z = a_z + (s * in_y + c * in_z) + g
    return c * b_y + s * b_z, -s * b_y + c * b_z


def _lever_arm_term(omega1, alpha1, r_vehicle, shape) -> np.ndarray:
    """alpha1 J r - omega1^2 r: how much more specific force a point r ahead of the base centre feels."""
    r = np.broadcast_to(np.asarray(r_vehicle, dtype=float), shape)
    omega1 = np.asarray(omega1, dtype=float)[..., None]
    alpha1 = np.asarray(alpha1, dtype=float)[..., None]
    return alpha1 * _perp(r) - omega1**2 * r


def specific_force_at_point(f_base_vehicle, omega1, alpha1, r_vehicle) -> np.ndarray:
    """Carry a vehicle-frame specific force from the base centre to a point r on the vehicle.

    f_P = f_O + alpha1 J r - omega1^2 r (rigid-body lever arm, all in the vehicle frame) [m/s^2].
    """
    f = np.asarray(f_base_vehicle, dtype=float)
    return f + _lever_arm_term(omega1, alpha1, r_vehicle, f.shape)


def base_specific_force(f_imu_vehicle, omega1, alpha1, r_imu_vehicle) -> np.ndarray:
    """Specific force at the base centre from an IMU reading at lever arm ``r_imu_vehicle`` [m]."""
    f = np.asarray(f_imu_vehicle, dtype=float)
    return f - _lever_arm_term(omega1, alpha1, r_imu_vehicle, f.shape)


def contact_vehicle(
    f_imu_vehicle, omega1, alpha1, r_imu_vehicle, platform: PlanarMotion, p: ObjectParams
) -> ContactForces:
    """Vehicle form: contact forces from what the firmware measures (docs/PHYSICS.md).

    Args:
        f_imu_vehicle: specific force at the IMU's mount point, vehicle frame [m/s^2], shape (..., 2).
        omega1: vehicle pitch rate theta1' [rad/s].
        alpha1: vehicle pitch acceleration theta1'' [rad/s^2].
        r_imu_vehicle: IMU mount point relative to the base centre, vehicle frame [m], shape (2,).
        platform: the platform's motion relative to the vehicle.
    """
    f_base = base_specific_force(f_imu_vehicle, omega1, alpha1, r_imu_vehicle)
    omega1 = np.asarray(omega1, dtype=float)
    alpha1 = np.asarray(alpha1, dtype=float)
    theta2, theta2_d, theta2_dd = platform.q[..., 2], platform.qd[..., 2], platform.qdd[..., 2]
    r_3q = np.broadcast_to(np.array([0.0, p.dz]), platform.q.shape[:-1] + (2,))
    rot_r3q = _apply(rot2(theta2), r_3q)
    s = _tray_offset(platform.q, p) + rot_r3q  # Q relative to base centre, vehicle frame
    s_d = platform.qd[..., :2] + theta2_d[..., None] * _perp(rot_r3q)
    s_dd = platform.qdd[..., :2] + theta2_dd[..., None] * _perp(rot_r3q) - theta2_d[..., None] ** 2 * rot_r3q
    w = omega1[..., None]
    f_q = f_base + s_dd + 2.0 * w * _perp(s_d) + alpha1[..., None] * _perp(s) - w**2 * s
    f_t, f_n = _tray_axes_components(f_q, theta2)
    return contact_from_tray_force(f_t, f_n, alpha1 + theta2_dd, p)


@functools.lru_cache(maxsize=16)
def contact_vehicle_scalar_fn(p: ObjectParams):
    """The scalar vehicle form with the object's constants bound: ``fn(f_y, f_z, omega1, alpha1,
    y2, z2, theta2, y2_d, z2_d, theta2_d, y2_dd, z2_dd, theta2_dd) -> (f_t, f_n, m_r, mu, n_min)``.

    The online planners call it tens of times per control step, so the constants are closure
    locals rather than attribute look-ups (about a third faster); see :func:`contact_vehicle_scalar`.
    """
    dz, h0, k2, b = float(p.dz), float(p.h0), float(p.k2), float(p.b)
    cos, sin, inf = math.cos, math.sin, math.inf

    def fn(f_y, f_z, omega1, alpha1, y2, z2, theta2, y2_d, z2_d, theta2_d, y2_dd, z2_dd, theta2_dd):
        c, s = cos(theta2), sin(theta2)
        # Q relative to the base centre, vehicle frame, and its derivatives.
        s_y = y2 - dz * s
        s_z = h0 + z2 + dz * c
        sd_y = y2_d - dz * c * theta2_d
        sd_z = z2_d - dz * s * theta2_d
        w2 = theta2_d * theta2_d
        sdd_y = y2_dd + dz * (s * w2 - c * theta2_dd)
        sdd_z = z2_dd - dz * (c * w2 + s * theta2_dd)
        ww = omega1 * omega1
        fq_y = f_y + sdd_y - 2.0 * omega1 * sd_z - alpha1 * s_z - ww * s_y
        fq_z = f_z + sdd_z + 2.0 * omega1 * sd_y + alpha1 * s_y - ww * s_z
        f_t = fq_y * c + fq_z * s
        f_n = -fq_y * s + fq_z * c
        m_r = k2 * (alpha1 + theta2_dd) - f_t * dz
        mu = (f_t if f_t >= 0.0 else -f_t) / f_n if f_n > 0.0 else inf
        return f_t, f_n, m_r, mu, f_n * 0.5 - (m_r if m_r >= 0.0 else -m_r) / b

    return fn


def contact_vehicle_scalar(
    f_y: float, f_z: float, omega1: float, alpha1: float,
    y2: float, z2: float, theta2: float,
    y2_d: float, z2_d: float, theta2_d: float,
    y2_dd: float, z2_dd: float, theta2_dd: float,
    p: ObjectParams,
):
    """Scalar twin of :func:`contact_vehicle` for the online planners' inner loop.

    ``(f_y, f_z)`` is the specific force at the *base centre* in the vehicle frame [m/s^2] (carry an
    IMU reading there with :func:`base_specific_force` first). Returns ``(f_t, f_n, m_r, mu, n_min)``.
    The test suite checks it against the array form. Hot loops should hold
    ``contact_vehicle_scalar_fn(p)`` instead.
    """
    return contact_vehicle_scalar_fn(p)(f_y, f_z, omega1, alpha1, y2, z2, theta2, y2_d, z2_d, theta2_d,
                                        y2_dd, z2_dd, theta2_dd)
