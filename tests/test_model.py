"""Tests of firmware_py.model: the planar object model (docs/PHYSICS.md).

The world form (the HIL's truth) and the vehicle form (what the firmware can compute from an IMU
reading) are derived independently; they are checked against each other, against finite
differences of the object's sampled position, and against the reference figures of docs/PHYSICS.md.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py import model as model_mod
from firmware_py.model import (
    ContactForces,
    ObjectParams,
    PlanarMotion,
    base_specific_force,
    contact_from_tray_force,
    contact_vehicle,
    contact_world,
    object_position_world,
    rot2,
    specific_force_at_point,
    specific_force_vehicle,
    specific_force_vehicle_scalar,
)
from hil.vehicle import HorizontalScenario

P = ObjectParams()
G = P.g
HYP = settings(derandomize=True, max_examples=150, deadline=None)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


def motion_strategy(pos_scale, vel_scale, acc_scale, angle_scale=1.0):
    """Random planar motions (q, qd, qdd), last axis (y, z, theta)."""
    def build(v):
        s = np.array(v, dtype=float).reshape(3, 3)
        q = s[0] * np.array([pos_scale, pos_scale, angle_scale])
        qd = s[1] * vel_scale
        qdd = s[2] * acc_scale
        return PlanarMotion(q, qd, qdd)
    return st.lists(finite, min_size=9, max_size=9).map(build)


vehicle_motions = motion_strategy(pos_scale=50.0, vel_scale=5.0, acc_scale=10.0, angle_scale=math.pi)
platform_motions = motion_strategy(pos_scale=0.05, vel_scale=1.5, acc_scale=20.0, angle_scale=0.5)
lever_arms = st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)).filter(lambda r: math.hypot(*r) > 1e-3)
object_params = st.builds(
    ObjectParams,
    dz=st.floats(0.0, 0.2), b=st.floats(0.02, 0.3), mu_s=st.floats(0.05, 1.0), h0=st.floats(0.1, 0.6),
)


def assert_contact_close(a: ContactForces, b: ContactForces, atol=1e-9, rtol=1e-9):
    for name in ("f_t", "f_n", "m_r", "n_min"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, rtol=rtol, err_msg=name)
    mu_a, mu_b = np.asarray(a.mu), np.asarray(b.mu)
    np.testing.assert_array_equal(np.isfinite(mu_a), np.isfinite(mu_b))
    fin = np.isfinite(mu_a)
    # mu = |f_t| / f_n blows up as f_n -> 0+: compare it through its definition there.
    np.testing.assert_allclose(mu_a[fin] * np.asarray(a.f_n)[fin], mu_b[fin] * np.asarray(b.f_n)[fin],
                               atol=atol, rtol=rtol, err_msg="mu * f_n")


def vehicle_form(vehicle: PlanarMotion, platform: PlanarMotion, r_imu, p: ObjectParams) -> ContactForces:
    """What the firmware computes: an ideal IMU at r_imu, the gyro rate and its derivative."""
    f_imu = specific_force_vehicle(vehicle, r_imu, p)
    return contact_vehicle(f_imu, vehicle.qd[..., 2], vehicle.qdd[..., 2], r_imu, platform, p)


# ---------------------------------------------------------------------------------------------
# World form vs vehicle form
# ---------------------------------------------------------------------------------------------

@HYP
@given(vehicle=vehicle_motions, platform=platform_motions, r_imu=lever_arms, p=object_params)
def test_world_and_vehicle_forms_agree(vehicle, platform, r_imu, p):
    assert_contact_close(contact_world(vehicle, platform, p), vehicle_form(vehicle, platform, r_imu, p))


def test_forms_agree_vectorised_over_a_batch():
    rng = np.random.default_rng(7)
    n = 500
    vehicle = PlanarMotion(rng.normal(size=(n, 3)) * [10, 1, 0.5], rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 5)
    platform = PlanarMotion(rng.normal(size=(n, 3)) * [0.03, 0.03, 0.3], rng.normal(size=(n, 3)),
                            rng.normal(size=(n, 3)) * 10)
    r_imu = (0.15, -0.08)
    world = contact_world(vehicle, platform, P)
    assert world.f_t.shape == (n,)
    assert_contact_close(world, vehicle_form(vehicle, platform, r_imu, P))
    # and row by row equals the unbatched call
    for k in (0, 17, n - 1):
        one = contact_world(vehicle.at(k), platform.at(k), P)
        for name in ContactForces._fields:
            assert getattr(one, name) == pytest.approx(getattr(world, name)[k], rel=1e-12, abs=1e-12)


def test_lever_arm_matters():
    """With pitch motion the IMU offset changes the reading; ignoring it must give a different answer
    (otherwise the agreement test above could not see a missing lever-arm term)."""
    vehicle = PlanarMotion(np.array([0.0, 0.0, 0.1]), np.array([1.0, 0.0, 0.8]), np.array([0.5, 0.2, 3.0]))
    platform = PlanarMotion.zeros()
    r_imu = np.array([0.3, -0.1])
    f_imu = specific_force_vehicle(vehicle, r_imu, P)
    wrong = contact_vehicle(f_imu, 0.8, 3.0, (0.0, 0.0), platform, P)
    right = contact_vehicle(f_imu, 0.8, 3.0, r_imu, platform, P)
    assert abs(float(wrong.f_t) - float(right.f_t)) > 0.1
    assert float(right.f_t) == pytest.approx(float(contact_world(vehicle, platform, P).f_t), abs=1e-12)


@HYP
@given(vehicle=vehicle_motions, platform=platform_motions, p=object_params)
def test_scalar_vehicle_form_equals_array_form(vehicle, platform, p):
    f_base = specific_force_vehicle(vehicle, (0.0, 0.0), p)
    arr = contact_vehicle(f_base, vehicle.qd[2], vehicle.qdd[2], (0.0, 0.0), platform, p)
    sc = model_mod.contact_vehicle_scalar(
        float(f_base[0]), float(f_base[1]), float(vehicle.qd[2]), float(vehicle.qdd[2]),
        *map(float, platform.q), *map(float, platform.qd), *map(float, platform.qdd), p,
    )
    for got, want in zip(sc, arr):
        if math.isinf(float(want)):
            assert math.isinf(got)
        else:
            assert got == pytest.approx(float(want), rel=1e-9, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# Finite differences of the sampled object position
# ---------------------------------------------------------------------------------------------

def _smooth(t, amp, omega, phase):
    """amp sin(omega t + phase) per component and its two derivatives (arrays (..., 3))."""
    arg = omega * t[..., None] + phase
    return (amp * np.sin(arg), amp * omega * np.cos(arg), -amp * omega**2 * np.sin(arg))


def _trajectories(t):
    vq = _smooth(t, np.array([3.0, 0.4, 0.3]), np.array([1.3, 2.1, 1.7]), np.array([0.2, 1.0, -0.4]))
    vq = (vq[0] + np.stack([2.0 * t, 0 * t, 0 * t], -1), vq[1] + np.array([2.0, 0, 0]), vq[2])
    pq = _smooth(t, np.array([0.04, 0.03, 0.35]), np.array([5.0, 4.0, 6.0]), np.array([0.5, -1.1, 0.3]))
    return PlanarMotion(*vq), PlanarMotion(*pq)


@pytest.mark.parametrize("p", [P, ObjectParams(dz=0.12, b=0.05, h0=0.3)])
def test_forms_agree_with_finite_differences_of_positions(p):
    t = np.linspace(0.0, 4.0, 81)
    h = 1e-3
    vehicle, platform = _trajectories(t)
    pos = [object_position_world(*_trajectories(t + k * h), p) for k in (-1, 0, 1)]
    a_fd = (pos[2] - 2.0 * pos[1] + pos[0]) / h**2
    f = a_fd + np.array([0.0, p.g])
    phi = vehicle.q[:, 2] + platform.q[:, 2]
    e_y = rot2(phi) @ np.array([1.0, 0.0])
    e_z = rot2(phi) @ np.array([0.0, 1.0])
    f_t_fd = np.sum(f * e_y, -1)
    f_n_fd = np.sum(f * e_z, -1)
    world = contact_world(vehicle, platform, p)
    veh = vehicle_form(vehicle, platform, (0.2, 0.05), p)
    for c in (world, veh):
        np.testing.assert_allclose(c.f_t, f_t_fd, atol=2e-4)
        np.testing.assert_allclose(c.f_n, f_n_fd, atol=2e-4)
    # the trajectory is not trivial: the forces vary a lot
    assert np.ptp(f_t_fd) > 2.0 and np.ptp(f_n_fd) > 2.0


def test_object_position_world_geometry():
    """p_Q = p_1 + R(theta1) (y2, h0 + z2) + R(theta1 + theta2) (0, dz), checked by hand."""
    vehicle = PlanarMotion(np.array([1.0, 2.0, math.pi / 2]), np.zeros(3), np.zeros(3))
    platform = PlanarMotion(np.array([0.01, 0.02, -math.pi / 2]), np.zeros(3), np.zeros(3))
    # theta1 = 90 deg: the vehicle's y axis points up, its z axis points back (-y of the world)
    expected = np.array([1.0 - (P.h0 + 0.02), 2.0 + 0.01]) + np.array([0.0, P.dz])
    np.testing.assert_allclose(object_position_world(vehicle, platform, P), expected, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Reference figures (docs/PHYSICS.md) and sign conventions
# ---------------------------------------------------------------------------------------------

def _horizontal(dt=1e-3):
    sc = HorizontalScenario()
    t = np.arange(0.0, sc.t_end_s + 1e-9, dt)
    return sc, t, sc.sample(t)


def test_flat_tray_on_horizontal_needs_4_over_g():
    sc, t, vehicle = _horizontal()
    c = contact_world(vehicle, PlanarMotion.zeros(t.shape), P)
    k = int(np.argmax(c.mu))
    assert float(c.mu[k]) == pytest.approx(4.0 / 9.81, rel=1e-5)
    assert t[k] == pytest.approx(sc.p.t0_s + sc.p.pulse_s / 2, abs=2e-3)
    np.testing.assert_allclose(c.f_n, G)  # no vertical motion: f_n = g
    assert np.all(c.mu[t < sc.p.t0_s] == 0.0)


@given(a=st.floats(-8.0, 8.0), theta1=st.floats(-0.3, 0.3))
@HYP
def test_ideal_g_tilt_cancels_tangential_force_statically(a, theta1):
    """theta2 = -atan(a/g) with the tray not rotating: f_t = 0 (level vehicle), and for a pitched
    vehicle the tilt that uses the vehicle-frame specific force does the same."""
    vehicle = PlanarMotion(np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([a, 0.0, 0.0]))
    theta2 = -math.atan(a / G)
    platform = PlanarMotion(np.array([0.0, 0.0, theta2]), np.zeros(3), np.zeros(3))
    c = contact_world(vehicle, platform, P)
    assert float(c.f_t) == pytest.approx(0.0, abs=1e-12)
    assert float(c.f_n) == pytest.approx(math.hypot(a, G), rel=1e-12)
    assert float(c.mu) == pytest.approx(0.0, abs=1e-12)
    # pitched, not rotating: tilt towards the specific force measured in the vehicle frame
    vehicle = PlanarMotion(np.array([0.0, 0.0, theta1]), np.zeros(3), np.array([a, 0.0, 0.0]))
    f = specific_force_vehicle(vehicle, (0.0, 0.0), P)
    platform = PlanarMotion(np.array([0.0, 0.0, -math.atan2(f[0], f[1])]), np.zeros(3), np.zeros(3))
    assert float(contact_world(vehicle, platform, P).f_t) == pytest.approx(0.0, abs=1e-12)


def test_ideal_g_tilt_on_horizontal_leaves_about_0p003():
    sc, t, vehicle = _horizontal(dt=1e-3)
    dt = t[1] - t[0]
    theta2 = -np.arctan(vehicle.qdd[:, 0] / G)
    theta2_d = np.gradient(theta2, dt)
    theta2_dd = np.gradient(theta2_d, dt)
    z = np.zeros_like(t)
    platform = PlanarMotion(np.stack([z, z, theta2], -1), np.stack([z, z, theta2_d], -1),
                            np.stack([z, z, theta2_dd], -1))
    c = contact_world(vehicle, platform, P)
    t0, T = sc.p.t0_s, sc.p.pulse_s
    away = (np.abs(t - t0) > 0.05) & (np.abs(t - t0 - T) > 0.05)
    mu_away = float(np.max(c.mu[away]))
    assert 0.002 < mu_away < 0.004, mu_away
    # ... while at the kinks theta2'' is an impulse and the -dz theta2'' term is large
    assert float(np.max(c.mu)) > 0.1


def test_sign_conventions():
    accel = PlanarMotion(np.zeros(3), np.zeros(3), np.array([2.0, 0.0, 0.0]))
    flat = contact_world(accel, PlanarMotion.zeros(), P)
    assert float(flat.f_t) == pytest.approx(2.0)
    assert float(flat.f_n) == pytest.approx(G)
    assert float(flat.m_r) == pytest.approx(-2.0 * P.dz)  # no rotation: m_r = -f_t dz
    prev = float(flat.f_t)
    for deg in (-2.0, -5.0, -10.0):  # nose-down tilts reduce f_t step by step
        tilted = PlanarMotion(np.array([0.0, 0.0, math.radians(deg)]), np.zeros(3), np.zeros(3))
        ft = float(contact_world(accel, tilted, P).f_t)
        assert ft < prev
        prev = ft
    nose_up = PlanarMotion(np.array([0.0, 0.0, math.radians(5.0)]), np.zeros(3), np.zeros(3))
    assert float(contact_world(accel, nose_up, P).f_t) > float(flat.f_t)
    # at rest on a vehicle pitched nose-up, gravity pulls the object backwards: the tray pushes forward
    pitched = PlanarMotion(np.array([0.0, 0.0, 0.1]), np.zeros(3), np.zeros(3))
    assert float(contact_world(pitched, PlanarMotion.zeros(), P).f_t) == pytest.approx(G * math.sin(0.1))
    # braking gives f_t < 0; f_n > 0 at rest
    brake = PlanarMotion(np.zeros(3), np.zeros(3), np.array([-3.0, 0.0, 0.0]))
    assert float(contact_world(brake, PlanarMotion.zeros(), P).f_t) == pytest.approx(-3.0)


def test_tray_rotation_pushes_object_sideways():
    """theta2'' > 0 about a centre dz below the centre of mass pushes the object backwards (the
    -dz theta2'' term, docs/PHYSICS.md) and gives m_r = k2 theta2'' + dz^2 theta2''."""
    rest = PlanarMotion.zeros()
    spin = PlanarMotion(np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 10.0]))
    c = contact_world(rest, spin, P)
    assert float(c.f_t) == pytest.approx(-P.dz * 10.0)
    assert float(c.m_r) == pytest.approx(P.k2 * 10.0 + P.dz**2 * 10.0)


# ---------------------------------------------------------------------------------------------
# Contact quantities from tray forces
# ---------------------------------------------------------------------------------------------

tray_values = st.floats(-30.0, 30.0)


@HYP
@given(f_t=tray_values, f_n=tray_values, phi_dd=st.floats(-50.0, 50.0), p=object_params)
def test_contact_formulas(f_t, f_n, phi_dd, p):
    c = contact_from_tray_force(f_t, f_n, phi_dd, p)
    m_r = p.k2 * phi_dd - f_t * p.dz
    assert float(c.m_r) == pytest.approx(m_r, rel=1e-12, abs=1e-12)
    assert float(c.n_min) == pytest.approx(f_n / 2.0 - abs(m_r) / p.b, rel=1e-12, abs=1e-12)
    if f_n > 0.0:
        assert float(c.mu) == pytest.approx(abs(f_t) / f_n, rel=1e-12)
    else:
        assert float(c.mu) == math.inf


def test_lift_off_gives_infinite_mu_and_is_scored_lifted():
    from hil.scoring import score

    c = contact_from_tray_force(np.array([0.0, 1.0, 1.0, 0.5]), np.array([9.81, 0.0, -2.0, 1e-12]), 0.0, P)
    assert c.mu[0] == 0.0
    assert c.mu[1] == math.inf and c.mu[2] == math.inf
    assert np.isfinite(c.mu[3]) and c.mu[3] > 1e11
    m = score(c, np.zeros(4), P)
    assert m["lifted"] is True and m["mu_peak"] is None and m["slid"] is True
    # free fall (vehicle dropping at g): f_n = 0 exactly -> lifted
    fall = PlanarMotion(np.zeros(3), np.zeros(3), np.array([0.0, -G, 0.0]))
    cf = contact_world(fall, PlanarMotion.zeros(), P)
    assert float(cf.f_n) == 0.0
    assert float(cf.mu) == math.inf


def test_n_min_tipping():
    # A strong tangential force on a tall narrow object tips it: n_min < 0.
    tall = ObjectParams(dz=0.2, b=0.05)
    c = contact_from_tray_force(5.0, G, 0.0, tall)
    assert float(c.n_min) == pytest.approx(G / 2 - 5.0 * 0.2 / 0.05)
    assert float(c.n_min) < 0.0
    # the moment's sign does not matter
    c2 = contact_from_tray_force(-5.0, G, 0.0, tall)
    assert float(c2.n_min) == pytest.approx(float(c.n_min))


# ---------------------------------------------------------------------------------------------
# Lever arm: carrying a specific force between points of the vehicle
# ---------------------------------------------------------------------------------------------

@HYP
@given(vehicle=vehicle_motions, r=lever_arms)
def test_specific_force_at_point_and_base_specific_force_invert_each_other(vehicle, r):
    omega, alpha = vehicle.qd[2], vehicle.qdd[2]
    f_base = specific_force_vehicle(vehicle, (0.0, 0.0), P)
    f_point = specific_force_at_point(f_base, omega, alpha, r)
    # ... is what an accelerometer at r reads
    np.testing.assert_allclose(f_point, specific_force_vehicle(vehicle, r, P), atol=1e-9, rtol=1e-12)
    np.testing.assert_allclose(base_specific_force(f_point, omega, alpha, r), f_base, atol=1e-9, rtol=1e-12)
    np.testing.assert_allclose(specific_force_at_point(base_specific_force(f_base, omega, alpha, r), omega, alpha, r),
                               f_base, atol=1e-9, rtol=1e-12)


@HYP
@given(vehicle=vehicle_motions, r=lever_arms, p=object_params)
def test_specific_force_vehicle_scalar_is_the_array_form_bit_for_bit(vehicle, r, p):
    """The HIL's per-sample scalar twin does the array form's operations in its order."""
    r_y, r_z = (float(v) for v in np.asarray(r, dtype=float))
    expected = specific_force_vehicle(vehicle, (r_y, r_z), p)
    got = specific_force_vehicle_scalar(float(vehicle.q[2]), float(vehicle.qd[2]), float(vehicle.qdd[2]),
                                        float(vehicle.qdd[0]), float(vehicle.qdd[1]), r_y, r_z, p.g)
    assert got == (float(expected[0]), float(expected[1]))


def test_specific_force_vehicle_at_rest_and_pitched():
    rest = PlanarMotion.zeros()
    np.testing.assert_allclose(specific_force_vehicle(rest, (0.3, 0.1), P), [0.0, G], atol=1e-15)
    pitched = PlanarMotion(np.array([5.0, 1.0, 0.2]), np.zeros(3), np.zeros(3))
    # a nose-up vehicle at rest: the accelerometer sees gravity tipped backwards, +y component
    np.testing.assert_allclose(specific_force_vehicle(pitched, (0.0, 0.0), P), [G * math.sin(0.2), G * math.cos(0.2)])
    spinning = PlanarMotion(np.zeros(3), np.array([0.0, 0.0, 2.0]), np.zeros(3))
    # centripetal: a point 0.5 m ahead feels -omega^2 r
    np.testing.assert_allclose(specific_force_vehicle(spinning, (0.5, 0.0), P), [-2.0, G], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# ObjectParams
# ---------------------------------------------------------------------------------------------

def test_k2_default_is_the_cube_formula():
    assert P.k2 == pytest.approx((0.10**2 + 0.10**2) / 12.0)
    o = ObjectParams(dz=0.08, b=0.06)
    assert o.k2 == pytest.approx((0.06**2 + 0.16**2) / 12.0)
    assert ObjectParams(k2=0.5).k2 == 0.5
    d = P.as_dict()
    assert set(d) >= {"g", "h0", "dz", "k2", "b", "mu_s"}
    assert d["k2"] == pytest.approx(P.k2)


@pytest.mark.parametrize("field,value", [
    ("g", 0.0), ("g", -9.81), ("g", math.nan), ("h0", 0.0), ("h0", math.inf), ("b", 0.0), ("b", -0.1), ("b", math.inf),
    ("k2", 0.0), ("k2", -1.0), ("k2", math.nan), ("dz", -0.01), ("dz", math.inf), ("mu_s", 0.0),
    ("mu_s", -0.3), ("mu_s", math.nan),
])
def test_object_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"object\.{field}\b"):
        ObjectParams(**{field: value})


def test_zero_dz_is_allowed():
    assert ObjectParams(dz=0.0).dz == 0.0
