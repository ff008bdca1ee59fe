"""Tests of firmware_py/platform3d.py: the 6-DOF limiter (tilt cone, translation box, legs)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py import kinematics as kin
from firmware_py.kinematics import LegKinematics6, StewartGeometry
from firmware_py.model import PlanarMotion
from firmware_py.model3d import Motion6
from firmware_py.platform import LegChecker, PlatformLimiter, PlatformLimits
from firmware_py.platform3d import (
    LegChecker3D,
    Platform3DLimiter,
    Platform3DLimits,
    ScalarLegChecker3D,
    ScalarPlatform3DLimiter,
    motion_limits_report,
    tilt_angle_rad,
)

DT = 0.005
GEOM = StewartGeometry.default()
LIMITS = Platform3DLimits()
LEG_RATE = 0.5


def _run(limiter, commands):
    rows = [limiter.step(c, DT) for c in commands]
    return Motion6(*(np.array([getattr(r, f) for r in rows]) for f in ("q", "qd", "qdd")))


def _within(motion, limits=LIMITS, checker=None):
    """Every limit holds; rates to 1e-6 (the cone's end-point correction changes the rate a little)."""
    report = motion_limits_report(motion, limits, checker, tol=1e-6)
    assert not report["limits_exceeded"], report
    assert report["tilt_norm_peak_rad"] <= limits.tilt_max_rad + 1e-12
    assert report["stroke_peak_m"] <= limits.stroke_max_m + 1e-12
    return report


@settings(derandomize=True, max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([5.0, 40.0, 400.0]))
def test_random_commands_never_leave_the_limits(seed, scale):
    """Random, bang-bang-like commands (up to 20x every acceleration limit) held for random
    stretches: the cone, the box, the rates and every leg stay within their limits."""
    rng = np.random.default_rng(seed)
    n = 400
    holds = rng.integers(1, 40, n)
    cmd = np.repeat(rng.normal(size=(n, 6)) * scale * np.array([0.2, 0.2, 0.2, 1.0, 1.0, 0.5]), holds, axis=0)[:n]
    checker = LegChecker3D(GEOM, LEG_RATE, LIMITS.leg_margin_m)
    motion = _run(Platform3DLimiter(LIMITS, checker), cmd)
    report = _within(motion, checker=checker)
    assert report["leg_min_m"] >= GEOM.leg_min_m and report["leg_max_m"] <= GEOM.leg_max_m


def test_small_commands_pass_unchanged_and_integrate_exactly():
    limiter = Platform3DLimiter(LIMITS, LegChecker3D(GEOM, LEG_RATE))
    t = np.arange(200) * DT
    # q = A (1 - cos w t) from rest: 1-2 cm, 6 deg, 3 deg of yaw
    amplitude = np.array([0.01, 0.02, 0.01, 0.1, -0.1, 0.05])
    w = np.array([3.0, 2.0, 4.0, 3.0, 5.0, 1.0])
    cmd = amplitude * w**2 * np.cos(np.outer(t, w))
    motion = _run(limiter, cmd)
    assert limiter.clamped_steps == 0 and limiter.leg_interventions == 0
    np.testing.assert_array_equal(motion.qdd, cmd)
    # exact constant-acceleration integration: q_k+1 = q_k + qd_k dt + qdd_k dt^2 / 2
    np.testing.assert_allclose(motion.q[1:], motion.q[:-1] + motion.qd[:-1] * DT + 0.5 * cmd[:-1] * DT**2, atol=1e-15)


@pytest.mark.parametrize("direction_deg", [0.0, 45.0, 120.0, 225.0])
def test_the_tilt_limit_is_a_cone_in_every_direction(direction_deg):
    """Pushing the tilt outwards in any direction stops it at the cone's edge: 25 deg along an
    axis, and on the diagonal too (a box of +-25 deg per axis would allow 35 deg there)."""
    d = np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))])
    limiter = Platform3DLimiter(LIMITS)  # no legs: the cone alone
    cmd = np.zeros((600, 6))
    cmd[:, 3:5] = 50.0 * d
    motion = _run(limiter, cmd)
    norm = np.hypot(motion.q[:, 3], motion.q[:, 4])
    assert norm.max() <= LIMITS.tilt_max_rad + 1e-12
    assert norm[-1] == pytest.approx(LIMITS.tilt_max_rad, abs=math.radians(0.5))  # it gets there
    np.testing.assert_allclose(motion.q[-1, 3:5] / norm[-1], d, atol=1e-9)     # in that direction
    assert np.hypot(motion.qd[:, 3], motion.qd[:, 4]).max() <= LIMITS.tilt_rate_max_rad_s * (1 + 1e-6)
    assert tilt_angle_rad(motion.q).max() <= LIMITS.tilt_max_rad


def test_tilt_moves_along_the_cone_edge_but_not_past_it():
    limiter = Platform3DLimiter(LIMITS)
    cmd = np.zeros((400, 6))
    cmd[:200, 3] = 50.0                      # out to the edge along rx
    cmd[200:, 4] = 5.0                       # then sideways along ry
    motion = _run(limiter, cmd)
    norm = np.hypot(motion.q[:, 3], motion.q[:, 4])
    assert norm.max() <= LIMITS.tilt_max_rad + 1e-12
    assert abs(motion.q[-1, 4]) > math.radians(5.0)  # the tangential motion is not blocked


def test_planar_commands_give_the_planar_limiters_motion():
    """A planar command (y2, z2, theta2) through the 6-DOF limiter with the planar limits gives
    the planar limiter's motion (the same braking rule; planar poses have the same legs)."""
    planar_limits = PlatformLimits()
    limits = Platform3DLimits.from_planar(planar_limits)
    limiter3 = Platform3DLimiter(limits, LegChecker3D(GEOM, LEG_RATE, planar_limits.leg_margin_m))
    limiter2 = PlatformLimiter(planar_limits, LegChecker(GEOM, LEG_RATE, planar_limits.leg_margin_m))
    t = np.arange(800) * DT
    cmd2 = np.column_stack([6.0 * np.sign(np.sin(2.0 * t)), 3.0 * np.sin(5.0 * t), 15.0 * np.sign(np.sin(1.3 * t))])
    cmd3 = np.zeros((t.size, 6))
    cmd3[:, 1:4] = cmd2
    m3 = _run(limiter3, cmd3)
    rows = [limiter2.step(c, DT) for c in cmd2]
    m2 = PlanarMotion(*(np.array([getattr(r, f) for r in rows]) for f in ("q", "qd", "qdd")))
    assert limiter2.clamped_steps > 50  # the limits were reached
    np.testing.assert_allclose(m3.q[:, 1:4], m2.q, atol=1e-12)
    np.testing.assert_allclose(m3.qdd[:, 1:4], m2.qdd, atol=1e-9)
    assert np.all(m3.q[:, [0, 4, 5]] == 0.0)


def test_the_legs_stop_a_pose_the_box_and_cone_allow():
    """Full stroke in x, y and z with a full tilt is inside the box and the cone but outside the
    legs' reach: the leg check stops it, and every leg stays in range."""
    limits = Platform3DLimits(stroke_max_m=0.12)
    checker = LegChecker3D(GEOM, LEG_RATE, limits.leg_margin_m)
    limiter = Platform3DLimiter(limits, checker)
    cmd = np.tile([8.0, 8.0, 8.0, 20.0, 20.0, 0.0], (400, 1))
    motion = _run(limiter, cmd)
    assert limiter.leg_interventions > 0
    legs = checker.legs(motion.q)
    assert legs.min() >= GEOM.leg_min_m + limits.leg_margin_m - 1e-6
    assert legs.max() <= GEOM.leg_max_m - limits.leg_margin_m + 1e-6


def test_report_flags_a_motion_outside_the_cone():
    q = np.zeros((3, 6))
    q[1, 3:5] = math.radians(20.0)  # 20 deg about both axes: inside a 25 deg box, outside the cone
    report = motion_limits_report(Motion6(q, np.zeros_like(q), np.zeros_like(q)), LIMITS)
    assert report["limits_exceeded"]
    assert report["tilt_peak_rad"] == pytest.approx(math.acos(math.cos(math.radians(20.0)) ** 2))


@pytest.mark.parametrize("field", ["tilt_max_rad", "stroke_rate_max_m_s", "yaw_acc_max_rad_s2"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, True])
def test_bad_limits_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"platform.limits3d.{field}"):
        Platform3DLimits(**{field: value})


@pytest.mark.parametrize("cmd", [np.zeros(5), np.array([0, 0, 0, math.nan, 0, 0])])
def test_bad_commands_are_refused(cmd):
    with pytest.raises(ValueError, match="6 finite numbers"):
        Platform3DLimiter().step(cmd, DT)


# ---------------------------------------------------------------------------------------------
# The scalar fast paths against the array forms
# ---------------------------------------------------------------------------------------------

def test_scalar_leg_kinematics_equal_the_array_forms():
    """LegKinematics6: lengths, J qd and J qdd + h of random 6-DOF motions (kinematics' array forms)."""
    rng = np.random.default_rng(11)
    fast = LegKinematics6(GEOM)
    neutral = np.array([0.0, 0.0, GEOM.h0_m, 0.0, 0.0, 0.0])
    for _ in range(50):
        q = rng.normal(size=6) * [0.03, 0.03, 0.03, 0.3, 0.3, 0.2]
        qd, qdd = rng.normal(size=6), 5.0 * rng.normal(size=6)
        pose = q + neutral
        jac = kin.jacobian(GEOM, pose)
        lengths, rates, accs = fast.motion(q.tolist(), qd.tolist(), qdd.tolist())
        np.testing.assert_allclose(lengths, kin.inverse_kinematics(GEOM, pose), rtol=0, atol=1e-14)
        np.testing.assert_allclose(fast.lengths(q.tolist()), lengths, rtol=0, atol=1e-15)
        np.testing.assert_allclose(rates, jac @ qd, rtol=0, atol=1e-13)
        np.testing.assert_allclose(accs, jac @ qdd + kin.leg_second_order_term(GEOM, pose, qd), rtol=0, atol=1e-12)
        assert fast.motion(q.tolist(), qd.tolist())[2] is None
        out = [[0.0] * 6 for _ in range(3)]
        fast.full(q.tolist(), qd.tolist(), qdd.tolist(), *out)
        assert out == [lengths, rates, accs]


@pytest.mark.parametrize("seed, scale, stroke", [(1, 5.0, 0.05), (2, 40.0, 0.05), (3, 400.0, 0.05), (4, 40.0, 0.12)])
def test_scalar_limiter_steps_like_the_array_limiter(seed, scale, stroke):
    """ScalarPlatform3DLimiter with ScalarLegChecker3D against Platform3DLimiter with LegChecker3D,
    step by step from the same state, on random bang-bang commands that reach the cone, the box,
    the rates and (stroke 12 cm) the legs: the same accelerations, states and counts."""
    rng = np.random.default_rng(seed)
    limits = Platform3DLimits(stroke_max_m=stroke)
    n = 400
    holds = rng.integers(1, 40, n)
    cmd = np.repeat(rng.normal(size=(n, 6)) * scale * np.array([0.2, 0.2, 0.2, 1.0, 1.0, 0.5]), holds, axis=0)[:n]
    ref = Platform3DLimiter(limits, LegChecker3D(GEOM, LEG_RATE, limits.leg_margin_m))
    fast = ScalarPlatform3DLimiter(limits, ScalarLegChecker3D(GEOM, LEG_RATE, limits.leg_margin_m))
    for k, c in enumerate(cmd):
        a, b = ref.step(c, DT), fast.step(c.tolist(), DT)
        np.testing.assert_allclose(b.qdd, a.qdd, rtol=1e-9, atol=1e-9, err_msg=f"step {k}")
        np.testing.assert_allclose(fast.state.q, ref.state.q, rtol=0, atol=1e-12, err_msg=f"step {k}")
        np.testing.assert_allclose(fast.state.qd, ref.state.qd, rtol=0, atol=1e-10, err_msg=f"step {k}")
        fast.state = ref.state  # the same start for the next step: no drift between the forms
    assert (fast.clamped_steps, fast.leg_interventions) == (ref.clamped_steps, ref.leg_interventions)
    assert ref.clamped_steps > 0
    if stroke > 0.1:
        assert ref.leg_interventions > 0


def test_scalar_leg_checker_decides_like_the_array_checker():
    rng = np.random.default_rng(5)
    ref, fast = LegChecker3D(GEOM, LEG_RATE, 0.002), ScalarLegChecker3D(GEOM, LEG_RATE, 0.002)
    outcomes = set()
    for _ in range(300):
        q = (rng.normal(size=6) * [0.06, 0.06, 0.06, 0.4, 0.4, 0.2]).tolist()
        qd = (rng.normal(size=6) * 0.3).tolist()
        assert fast.in_range(q) == ref.in_range(q)
        assert fast.ok(q, qd) == ref.ok(q, qd)
        outcomes.add((ref.in_range(q), ref.ok(q, qd)))
        np.testing.assert_allclose(fast.legs(q), ref.legs(q), atol=1e-14)
        np.testing.assert_allclose(fast.leg_rates(q, qd), ref.leg_rates(q, qd), atol=1e-13)
    assert outcomes == {(False, False), (True, False), (True, True)}


def test_scalar_limiter_refuses_bad_commands():
    with pytest.raises(ValueError, match="6 finite numbers"):
        ScalarPlatform3DLimiter().step([0.0, 0.0, 0.0, math.inf, 0.0, 0.0], DT)
    with pytest.raises(ValueError, match="6 finite numbers"):
        ScalarPlatform3DLimiter().step([0.0] * 5, DT)


@pytest.mark.parametrize("make", [lambda: Platform3DLimiter(LIMITS), lambda: ScalarPlatform3DLimiter(LIMITS)])
def test_a_tilt_passing_near_the_centre_is_not_braked(make):
    """Moving sideways 0.1 mrad from the centre, far from the cone's edge: the command passes
    unchanged (the radial rule's v_t^2 / r once grew without bound there: fmpa3d on sill-left:0
    got -207 rad/s^2 for 0 commanded and mu 1.86)."""
    limiter = make()
    limiter.reset(Motion6(np.array([0.0, 0.0, 0.0, 1e-4, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 0.0, 0.25, 0.0]),
                          np.zeros(6)))
    applied = limiter.step(np.array([0.0, 0.0, 0.0, 1.0, -2.0, 0.0]), DT)
    np.testing.assert_allclose(applied.qdd[3:5], [1.0, -2.0], atol=1e-12)
    assert limiter.clamped_steps == 0
