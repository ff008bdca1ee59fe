"""Tests of firmware_py.model3d: the 3-D object model (DESIGN.md section 10, docs/PHYSICS3D.md).

The world form (rotation-matrix derivatives) and the vehicle form (a 6-axis IMU, body rates, 3-D
lever arms) are derived independently and checked against each other, against finite
differences of sampled positions and rotations, and against the planar model for planar motion.
The MuJoCo cross-check is in tests/test_model3d_mujoco.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py import model as planar
from firmware_py.kinematics import rotation_matrix
from firmware_py.model import ObjectParams, PlanarMotion
from firmware_py.model3d import (
    Contact3D,
    Motion6,
    Object3DParams,
    base_specific_force3,
    contact_from_tray3,
    contact_vehicle3,
    contact_vehicle3_scalar,
    contact_world3,
    euler_body_rates,
    object_position_world3,
    planar_contact,
    rotation_derivatives,
    specific_force_at_point3,
    specific_force_vehicle3,
    spin_lever_m,
    vehicle_body_rates,
)

HYP = settings(derandomize=True, max_examples=120, deadline=None)
P = Object3DParams()

unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


def motion6(pos, angle, rate, acc):
    """Random instantaneous 6-DOF motions (coordinates, rates, accelerations)."""
    scale_q = np.array([pos] * 3 + [angle] * 3)

    def build(v):
        a = np.array(v).reshape(3, 6)
        return Motion6(a[0] * scale_q, a[1] * rate, a[2] * acc)
    return st.lists(unit, min_size=18, max_size=18).map(build)


vehicle_motions = motion6(pos=50.0, angle=math.pi, rate=3.0, acc=8.0)
platform_motions = motion6(pos=0.05, angle=0.45, rate=1.5, acc=20.0)
lever_arms = st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3).map(np.array)
objects = st.builds(
    Object3DParams, dz=st.floats(0.0, 0.2), b_x=st.floats(0.02, 0.3), b_y=st.floats(0.02, 0.3),
    mu_s=st.floats(0.05, 1.0), h0=st.floats(0.1, 0.6),
    k_zz=st.one_of(st.none(), st.floats(1e-4, 0.02)),
)


def assert_contact_close(a: Contact3D, b: Contact3D, atol=1e-9):
    for name in Contact3D._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if name == "mu":
            finite = np.isfinite(x)
            assert np.array_equal(finite, np.isfinite(y)), name
            x, y = x[finite], y[finite]
        np.testing.assert_allclose(x, y, atol=atol, rtol=1e-9, err_msg=name)


# -------------------------------------------------------------------------------------------
# Parameters
# -------------------------------------------------------------------------------------------

def test_default_object_is_the_planar_cube():
    assert P.k_xx == pytest.approx((0.1**2 + 0.1**2) / 12)
    assert P.k_zz == pytest.approx(0.1**2 / 6)
    assert P.planar() == ObjectParams()
    assert Object3DParams.from_planar(ObjectParams()) == P
    np.testing.assert_allclose(P.inertia, np.diag([P.k_xx, P.k_yy, P.k_zz]))


@pytest.mark.parametrize("field, value", [
    ("dz", -0.01), ("b_x", 0.0), ("b_y", math.nan), ("mu_s", 0.0), ("g", -9.81), ("h0", math.inf),
    ("k_zz", -1.0), ("k_xx", 0.0),
])
def test_bad_object_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"object.{field}"):
        Object3DParams(**{field: value})


@pytest.mark.parametrize("b_x, b_y", [(0.1, 0.1), (0.05, 0.2), (0.3, 0.02)])
def test_spin_lever_is_the_mean_distance_of_the_base(b_x, b_y):
    n = 800
    x = (np.arange(n) + 0.5) / n * b_x - b_x / 2
    y = (np.arange(n) + 0.5) / n * b_y - b_y / 2
    mean = np.hypot(x[:, None], y[None, :]).mean()
    assert spin_lever_m(b_x, b_y) == pytest.approx(mean, rel=1e-5)


# -------------------------------------------------------------------------------------------
# Rotations and rates: two independent paths
# -------------------------------------------------------------------------------------------

@HYP
@given(vehicle_motions)
def test_euler_body_rates_match_the_rotation_derivatives(m):
    rot, rot_d, rot_dd = rotation_derivatives(m.q[3:], m.qd[3:], m.qdd[3:])
    np.testing.assert_allclose(rot, rotation_matrix(*m.q[3:]), atol=1e-15)
    omega, alpha = euler_body_rates(m.q[3:], m.qd[3:], m.qdd[3:])
    skew = rot.T @ rot_d
    np.testing.assert_allclose(skew, -skew.T, atol=1e-12)  # R^T R' is antisymmetric
    np.testing.assert_allclose([skew[2, 1], skew[0, 2], skew[1, 0]], omega, atol=1e-12)
    # R^T R'' = skew(alpha) + skew(omega)^2
    w = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    a = np.array([[0, -alpha[2], alpha[1]], [alpha[2], 0, -alpha[0]], [-alpha[1], alpha[0], 0]])
    np.testing.assert_allclose(rot.T @ rot_dd, a + w @ w, atol=1e-10)


# -------------------------------------------------------------------------------------------
# World form against vehicle form, array form against scalar form
# -------------------------------------------------------------------------------------------

@HYP
@given(vehicle_motions, platform_motions, lever_arms, objects)
def test_vehicle_form_agrees_with_world_form(vehicle, platform, r_imu, p):
    world = contact_world3(vehicle, platform, p)
    f_imu = specific_force_vehicle3(vehicle, r_imu, p)
    omega1, alpha1 = vehicle_body_rates(vehicle)
    assert_contact_close(contact_vehicle3(f_imu, omega1, alpha1, r_imu, platform, p), world, atol=1e-8)


@HYP
@given(vehicle_motions, lever_arms)
def test_lever_arm_carries_the_specific_force_both_ways(vehicle, r):
    omega1, alpha1 = vehicle_body_rates(vehicle)
    f_base = specific_force_vehicle3(vehicle, np.zeros(3), P)
    f_point = specific_force_vehicle3(vehicle, r, P)
    np.testing.assert_allclose(specific_force_at_point3(f_base, omega1, alpha1, r), f_point, atol=1e-9)
    np.testing.assert_allclose(base_specific_force3(f_point, omega1, alpha1, r), f_base, atol=1e-9)


@HYP
@given(vehicle_motions, platform_motions, objects)
def test_scalar_form_agrees_with_array_form(vehicle, platform, p):
    f_base = specific_force_vehicle3(vehicle, np.zeros(3), p)
    omega1, alpha1 = vehicle_body_rates(vehicle)
    array = contact_vehicle3(f_base, omega1, alpha1, np.zeros(3), platform, p)
    scalar = contact_vehicle3_scalar(tuple(f_base), tuple(omega1), tuple(alpha1), tuple(platform.q),
                                     tuple(platform.qd), tuple(platform.qdd), p)
    assert all(isinstance(v, float) for v in scalar)
    assert_contact_close(Contact3D(*scalar), array, atol=1e-9)


def test_batched_forms_agree_with_per_sample_calls():
    rng = np.random.default_rng(7)
    n = 16
    vehicle = Motion6(rng.normal(size=(n, 6)), rng.normal(size=(n, 6)), rng.normal(size=(n, 6)))
    platform = Motion6(0.1 * rng.normal(size=(n, 6)), rng.normal(size=(n, 6)), rng.normal(size=(n, 6)))
    batch = contact_world3(vehicle, platform, P)
    for k in range(n):
        one = contact_world3(vehicle.at(k), platform.at(k), P)
        assert_contact_close(Contact3D(*(np.asarray(v)[k] for v in batch)), one, atol=1e-12)


# -------------------------------------------------------------------------------------------
# Finite differences of sampled positions and rotations
# -------------------------------------------------------------------------------------------

def _sines(t, rng, amplitude, n_terms=3):
    """A smooth random signal and its two derivatives (sum of sines)."""
    w = rng.uniform(0.5, 4.0, n_terms)
    a = rng.uniform(-1, 1, n_terms) * amplitude / n_terms
    ph = rng.uniform(0, 2 * math.pi, n_terms)
    arg = np.outer(t, w) + ph
    return (np.sin(arg) @ a, np.cos(arg) @ (a * w), -np.sin(arg) @ (a * w * w))


def _smooth_motion(t, rng, pos, angle):
    cols = [_sines(t, rng, s) for s in [pos] * 3 + [angle] * 3]
    return Motion6(*(np.stack([c[k] for c in cols], -1) for k in range(3)))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_world_form_matches_finite_differences(seed):
    """f from the second difference of p_Q; omega, alpha (through H, m_x, m_y, m_z) from
    differences of the sampled R_3."""
    rng = np.random.default_rng(seed)
    h = 1e-4
    t = np.linspace(0.0, 3.0, 31)
    n = t.size
    stencil = np.arange(-2, 3) * h
    tt = (t[None, :] + stencil[:, None]).ravel()
    vehicle = _smooth_motion(tt, rng, pos=5.0, angle=1.0)
    platform = _smooth_motion(tt, rng, pos=0.05, angle=0.4)
    pq = object_position_world3(vehicle, platform, P).reshape(5, n, 3)
    a_q = (pq[3] - 2 * pq[2] + pq[1]) / h**2
    rot = (rotation_matrix(*np.moveaxis(vehicle.q[:, 3:], -1, 0))
           @ rotation_matrix(*np.moveaxis(platform.q[:, 3:], -1, 0))).reshape(5, n, 3, 3)

    def omega_at(j):  # body angular velocity at stencil point j from R^T dR/dt
        d = np.einsum("nji,njk->nik", rot[j], (rot[j + 1] - rot[j - 1]) / (2 * h))
        return np.stack([d[:, 2, 1], d[:, 0, 2], d[:, 1, 0]], -1)

    omega = omega_at(2)
    alpha = (omega_at(3) - omega_at(1)) / (2 * h)
    mid = Motion6(*(a.reshape(5, n, 6)[2] for a in vehicle)), Motion6(*(a.reshape(5, n, 6)[2] for a in platform))
    c = contact_world3(*mid, P)
    f_fd = np.einsum("nji,nj->ni", rot[2], a_q + [0.0, 0.0, P.g])
    np.testing.assert_allclose(np.stack([c.f_tx, c.f_ty, c.f_n], -1), f_fd, atol=2e-4)
    k = np.array([P.k_xx, P.k_yy, P.k_zz])
    h_fd = k * alpha + np.cross(omega, k * omega)
    np.testing.assert_allclose(c.m_z, h_fd[:, 2], atol=2e-5)
    np.testing.assert_allclose(c.m_x, h_fd[:, 0] - P.dz * f_fd[:, 1], atol=2e-5)
    np.testing.assert_allclose(c.m_y, h_fd[:, 1] + P.dz * f_fd[:, 0], atol=2e-5)


# -------------------------------------------------------------------------------------------
# Exact reduction to the planar model
# -------------------------------------------------------------------------------------------

def _planar(pos, angle, vel, acc):
    def build(v):
        a = np.array(v).reshape(3, 3)
        return PlanarMotion(a[0] * [pos, pos, angle], a[1] * vel, a[2] * acc)
    return st.lists(unit, min_size=9, max_size=9).map(build)


planar_objects = st.builds(ObjectParams, dz=st.floats(0.0, 0.2), b=st.floats(0.02, 0.3),
                           mu_s=st.floats(0.05, 1.0), h0=st.floats(0.1, 0.6))


@HYP
@given(_planar(50.0, math.pi, 5.0, 10.0), _planar(0.05, 0.5, 1.5, 20.0), planar_objects,
       st.floats(0.02, 0.3))
def test_planar_motion_reduces_exactly_to_the_planar_model(vehicle, platform, p2, b_x):
    p3 = Object3DParams.from_planar(p2, b_x=b_x)
    v6, pl6 = Motion6.from_planar(*vehicle), Motion6.from_planar(*platform)
    c3 = contact_world3(v6, pl6, p3)
    c2 = planar.contact_world(vehicle, platform, p2)
    assert float(c3.f_tx) == pytest.approx(0.0, abs=1e-12)
    assert float(c3.m_y) == pytest.approx(0.0, abs=1e-12)
    assert float(c3.m_z) == pytest.approx(0.0, abs=1e-12)
    reduced = planar_contact(c3)
    for name in ("f_t", "f_n", "m_r", "n_min"):
        assert float(getattr(reduced, name)) == pytest.approx(float(getattr(c2, name)), abs=1e-10), name
    if math.isfinite(c2.mu):
        assert float(reduced.mu) == pytest.approx(float(c2.mu), rel=1e-10, abs=1e-12)
    else:
        assert math.isinf(reduced.mu)
    # and the vehicle form reduces to the planar vehicle form
    r_imu2 = np.array([0.2, -0.1])
    f2 = planar.specific_force_vehicle(vehicle, r_imu2, p2)
    c2v = planar.contact_vehicle(f2, vehicle.qd[2], vehicle.qdd[2], r_imu2, platform, p2)
    omega1 = np.array([vehicle.qd[2], 0.0, 0.0])
    alpha1 = np.array([vehicle.qdd[2], 0.0, 0.0])
    c3v = contact_vehicle3([0.0, *f2], omega1, alpha1, [0.0, *r_imu2], pl6, p3)
    for name, value in (("f_ty", c2v.f_t), ("f_n", c2v.f_n), ("m_x", c2v.m_r)):
        assert float(getattr(c3v, name)) == pytest.approx(float(value), abs=1e-9), name


# -------------------------------------------------------------------------------------------
# Reference cases
# -------------------------------------------------------------------------------------------

def test_at_rest_on_level_ground():
    c = contact_world3(Motion6.zeros(), Motion6.zeros(), P)
    assert (float(c.mu), float(c.f_n), float(c.n_min)) == pytest.approx((0.0, P.g, P.g / 2))
    assert float(c.spin_margin) == pytest.approx(P.mu_s * P.g * P.spin_lever_m)


@pytest.mark.parametrize("direction_deg", [0.0, 30.0, 45.0, 90.0, 200.0])
def test_static_tilt_needs_tan_of_the_cone_angle_whatever_its_direction(direction_deg):
    tilt = math.radians(20.0)
    axis = np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg)), 0.0])
    # a rotation by tilt about a horizontal axis, as Euler angles: rotate e_z, read rx, ry
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(tilt) * k + (1 - math.cos(tilt)) * k @ k
    ry = math.asin(-rot[2, 0])
    rx = math.atan2(rot[2, 1], rot[2, 2])
    rz = math.atan2(rot[1, 0], rot[0, 0])
    q = np.array([0.0, 0.0, 0.0, rx, ry, rz])
    c = contact_world3(Motion6(q, np.zeros(6), np.zeros(6)), Motion6.zeros(), P)
    assert float(c.mu) == pytest.approx(math.tan(tilt), rel=1e-12)
    assert float(c.f_n) == pytest.approx(P.g * math.cos(tilt), rel=1e-12)


def test_steady_turn_centripetal_and_tipping_about_the_narrow_side():
    # vehicle on a circle of radius R at yaw rate w, turning left: centre at (-R, 0)
    R, w, t = 5.0, 0.8, 0.7
    phi = w * t
    q = np.array([-R + R * math.cos(phi), R * math.sin(phi), 0.0, 0.0, 0.0, phi])
    qd = np.array([-R * w * math.sin(phi), R * w * math.cos(phi), 0.0, 0.0, 0.0, w])
    qdd = np.array([-R * w * w * math.cos(phi), -R * w * w * math.sin(phi), 0.0, 0.0, 0.0, 0.0])
    p = Object3DParams(b_x=0.05, b_y=0.2, dz=0.1)
    c = contact_world3(Motion6(q, qd, qdd), Motion6.zeros(), p)
    # the centripetal acceleration points to the left (-x of the vehicle): the tray pulls left
    assert float(c.f_tx) == pytest.approx(-R * w * w, rel=1e-12)
    assert float(c.f_ty) == pytest.approx(0.0, abs=1e-12)
    assert float(c.mu) == pytest.approx(R * w * w / P.g)
    # k_zz w^2 terms cancel in omega x K omega for a pure yaw; m_y = dz f_tx decides the tipping
    assert float(c.m_y) == pytest.approx(p.dz * -R * w * w)
    assert float(c.n_min) == pytest.approx(P.g / 2 - p.dz * R * w * w / p.b_x)


def test_lift_off_gives_infinite_mu():
    c = contact_from_tray3(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -1.0]]), np.zeros((2, 3)),
                           np.zeros((2, 3)), P)
    assert np.isinf(c.mu).all() and (c.n_min < 0).all()


def test_yaw_spin_of_the_object_itself():
    alpha_z = 80.0
    c = contact_from_tray3(np.array([0.0, 0.0, P.g]), np.zeros(3), np.array([0.0, 0.0, alpha_z]), P)
    assert float(c.m_z) == pytest.approx(P.k_zz * alpha_z)
    assert float(c.spin_margin) == pytest.approx(P.mu_s * P.g * P.spin_lever_m - P.k_zz * alpha_z)
    assert float(c.spin_margin) < 0.0 < float(c.n_min)
