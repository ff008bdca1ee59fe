"""Tests of firmware_py.platform: the limiter that every planner's command passes through."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.kinematics import GeometryParams, StewartGeometry
from firmware_py.model import PlanarMotion
from firmware_py.platform import LegChecker, PlatformLimiter, PlatformLimits

LIMITS = PlatformLimits()
TOL = 1e-9

# A command: three accelerations up to 3x the limits (so clamping happens), held for some steps.
segment = st.tuples(
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    st.integers(1, 150),
)
programs = st.lists(segment, min_size=5, max_size=25)


def _run(limiter: PlatformLimiter, program, dt, check_row=None):
    scale = limiter.qdd_max
    steps = 0
    for unit_cmd, hold in program:
        cmd = np.asarray(unit_cmd) * scale
        for _ in range(hold):
            before = limiter.state
            row = limiter.step(cmd, dt)
            steps += 1
            # the row is the state at the start of the step with the acceleration applied; the
            # state advances exactly (plain numpy checks: this loop runs ~10^5 times per session)
            after = limiter.state
            ok = (
                np.array_equal(row.q, before.q) and np.array_equal(row.qd, before.qd)
                and np.all(np.abs(after.q - (row.q + row.qd * dt + 0.5 * row.qdd * dt * dt)) <= 1e-15)
                and np.all(np.abs(after.qd - (row.qd + row.qdd * dt)) <= 1e-15)
            )
            assert ok, (before, row, after)
            assert np.all(np.abs(row.qdd) <= limiter.qdd_max * (1 + 1e-12)), row.qdd
            assert np.all(np.abs(after.q) <= limiter.q_max + TOL), after.q
            assert np.all(np.abs(after.qd) <= limiter.qd_max + TOL), after.qd
            if check_row is not None:
                check_row(after)
    return steps


@settings(derandomize=True, max_examples=40, deadline=None)
@given(program=programs, dt=st.sampled_from([0.001, 0.005, 0.01]), translates=st.booleans())
def test_random_commands_never_exceed_position_rate_or_acceleration_limits(program, dt, translates):
    limiter = PlatformLimiter(LIMITS, None, translates=translates)
    _run(limiter, program, dt)
    if not translates:
        assert np.all(limiter.state.q[:2] == 0.0) and np.all(limiter.state.qd[:2] == 0.0)


def test_bang_bang_at_the_limits_for_a_long_run():
    """Full commands that flip sign at random for about 12 000 steps (60 s at 200 Hz): the hardest case
    for the braking rule, since the axes keep arriving at their limits at full rate."""
    rng = np.random.default_rng(11)
    limiter = PlatformLimiter(LIMITS, None)
    program = [(list(rng.choice([-3.0, 3.0], 3)), int(rng.integers(20, 400))) for _ in range(60)]
    assert _run(limiter, program, 0.005) > 9000
    assert limiter.clamped_steps > 0


def test_limits_are_used_fully():
    """Not over-conservative: a constant command drives the tilt to (nearly) its limit and holds it."""
    limiter = PlatformLimiter(LIMITS, None)
    for _ in range(2000):
        limiter.step(np.array([100.0, -100.0, 100.0]), 0.005)
    q = limiter.state.q
    np.testing.assert_allclose(q, [LIMITS.stroke_max_m, -LIMITS.stroke_max_m, LIMITS.theta2_max_rad], rtol=0.02)
    np.testing.assert_allclose(limiter.state.qd, 0.0, atol=1e-2)


def _tight_geometry():
    """Legs of 0.37 .. 0.41 m: much tighter than the +-5 cm / +-25 deg box, so the legs bind first."""
    return StewartGeometry.from_params(GeometryParams(leg_min_m=0.37, leg_max_m=0.41))


@settings(derandomize=True, max_examples=15, deadline=None)
@given(program=programs)
def test_leg_checker_keeps_legs_inside_their_range(program):
    geometry = _tight_geometry()
    checker = LegChecker(geometry, leg_rate_max_m_s=0.5, margin_m=LIMITS.leg_margin_m)
    limiter = PlatformLimiter(LIMITS, checker)

    def legs_inside(state):
        legs = checker.legs(state.q)
        assert np.all(legs >= geometry.leg_min_m) and np.all(legs <= geometry.leg_max_m), legs

    _run(limiter, program, 0.005, legs_inside)


def test_leg_checker_binds_before_the_box_on_a_tight_platform():
    geometry = _tight_geometry()
    checker = LegChecker(geometry, 0.5, LIMITS.leg_margin_m)
    limiter = PlatformLimiter(LIMITS, checker)
    extreme = []
    for _ in range(1500):
        limiter.step(np.array([0.0, 100.0, 0.0]), 0.005)  # push up as hard as possible
        extreme.append(checker.legs(limiter.state.q).max())
    assert limiter.leg_interventions > 0
    assert max(extreme) <= geometry.leg_max_m
    assert max(extreme) > geometry.leg_max_m - 0.01  # and it did get close: the limit binds
    assert limiter.state.q[1] < LIMITS.stroke_max_m - 0.005  # before the stroke limit


def test_default_geometry_legs_stay_inside_for_the_whole_box():
    checker = LegChecker(StewartGeometry.default(), 0.5, LIMITS.leg_margin_m)
    corners = np.array([[y, z, th] for y in (-1, 1) for z in (-1, 1) for th in (-1, 1)]) * LIMITS.q_max
    legs = checker.legs(corners)
    g = checker.geometry
    assert legs.shape == (8, 6)
    assert np.all(legs > g.leg_min_m + 0.02) and np.all(legs < g.leg_max_m - 0.02)
    assert checker.ok(np.zeros(3), np.zeros(3))
    assert not checker.ok(np.zeros(3), np.array([0.0, 10.0, 0.0]))  # leg rate 10 m/s > 0.5


def test_rest_with_zero_command_stays_at_zero():
    limiter = PlatformLimiter(LIMITS, LegChecker(StewartGeometry.default(), 0.5, LIMITS.leg_margin_m))
    for _ in range(2000):
        row = limiter.step(np.zeros(3), 0.005)
        assert np.all(row.q == 0.0) and np.all(row.qd == 0.0) and np.all(row.qdd == 0.0)
    assert np.all(limiter.state.q == 0.0) and np.all(limiter.state.qd == 0.0)
    assert limiter.clamped_steps == 0 and limiter.leg_interventions == 0


def test_reset_forgets_state_and_counters():
    limiter = PlatformLimiter(LIMITS, None)
    for _ in range(100):
        limiter.step(np.full(3, 1e3), 0.005)
    assert limiter.clamped_steps > 0
    limiter.reset()
    assert limiter.clamped_steps == 0 and np.all(limiter.state.q == 0.0)
    start = PlanarMotion(np.array([0.01, 0.0, 0.1]), np.array([0.0, 0.0, 0.2]), np.zeros(3))
    limiter.reset(start)
    np.testing.assert_array_equal(limiter.state.q, start.q)


@pytest.mark.parametrize("cmd", [
    [math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf], [0.0, 0.0], [0.0, 0.0, 0.0, 0.0],
    [[0.0, 0.0, 0.0]], 0.0, "abc",
])
def test_bad_command_raises(cmd):
    limiter = PlatformLimiter(LIMITS, None)
    with pytest.raises(ValueError):
        limiter.step(np.asarray(cmd) if not isinstance(cmd, str) else cmd, 0.005)
    assert np.all(limiter.state.q == 0.0)  # and nothing moved


@pytest.mark.parametrize("name", ["theta2_max_rad", "theta2_rate_max_rad_s", "theta2_acc_max_rad_s2",
                                  "stroke_max_m", "stroke_rate_max_m_s", "stroke_acc_max_m_s2"])
def test_limits_validation_names_the_field(name):
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=rf"platform\.limits\.{name}"):
            PlatformLimits(**{name: bad})
    PlatformLimits(leg_margin_m=0.0)
    with pytest.raises(ValueError, match="leg_margin_m"):
        PlatformLimits(leg_margin_m=-0.001)
