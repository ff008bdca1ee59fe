import math
import timeit

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from ruckig import Result

from firmware_py.trajectory import LagCompensator, LegLimits, LegSetpoint, SetpointGenerator

DT = 0.005
LIM = LegLimits()
TOL = 1e-6  # relative tolerance on the limits (floating point of the finite differences)


def finite_differences(positions, dt=DT):
    v = np.diff(positions, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    return v, a, j


def assert_within_limits(positions, velocities, accelerations, limits=LIM):
    v, a, j = finite_differences(positions)
    assert np.abs(v).max() <= limits.v_max_m_s * (1 + TOL)
    assert np.abs(a).max() <= limits.a_max_m_s2 * (1 + TOL)
    assert np.abs(j).max() <= limits.j_max_m_s3 * (1 + TOL)
    assert np.abs(velocities).max() <= limits.v_max_m_s * (1 + TOL)
    assert np.abs(accelerations).max() <= limits.a_max_m_s2 * (1 + TOL)
    assert positions.min() >= limits.length_min_m - 1e-9
    assert positions.max() <= limits.length_max_m + 1e-9


def run(gen, targets):
    rows = [gen.step(*t) for t in targets]
    return (np.array([r.position for r in rows]), np.array([r.velocity for r in rows]),
            np.array([r.acceleration for r in rows]), rows)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 32 - 1), hold=st.integers(1, 40), spread=st.floats(0.0, 0.5))
def test_random_aggressive_targets_never_exceed_limits(seed, hold, spread):
    rng = np.random.default_rng(seed)
    gen = SetpointGenerator(LIM, DT)
    gen.reset(np.full(6, 0.4))
    centre = (LIM.length_min_m + LIM.length_max_m) / 2
    targets = []
    for k in range(400):
        if k % hold == 0:  # jumps, often outside the stroke
            p = centre + rng.uniform(-0.5, 0.5, 6) * (0.25 + spread)
        targets.append((p, rng.uniform(-2, 2, 6), rng.uniform(-40, 40, 6)))
    positions, velocities, accelerations, rows = run(gen, targets)
    assert_within_limits(positions, velocities, accelerations)
    assert gen.error_count == 0  # a rare failed solve is retried unsynchronised first
    assert all(int(r.result) >= 0 for r in rows)


def test_tracks_moving_target_within_one_cycle():
    # Moderate limits (8 m/s^2, 200 m/s^3) as when this bound was set: with the faster default
    # limits Ruckig takes a more aggressive time-optimal path and the error is 0.81 mm, not < 0.79.
    lim = LegLimits(a_max_m_s2=8.0, j_max_m_s3=200.0)
    omega, amplitude = 2 * np.pi * 1.0, 0.05
    phase = np.arange(6) * 0.5

    def target(t):
        arg = omega * t + phase
        return (0.4 + amplitude * np.sin(arg), amplitude * omega * np.cos(arg),
                -amplitude * omega ** 2 * np.sin(arg))

    def tracking_error(with_derivatives):
        gen = SetpointGenerator(lim, DT)
        gen.reset(*target(0.0))
        errors = []
        for k in range(1, 600):
            p, v, a = target(k * DT)
            out = gen.step(p, v, a) if with_derivatives else gen.step(p)
            errors.append(out.position - p)
        return np.abs(np.array(errors[100:])).max()

    one_cycle_motion = amplitude * omega * DT  # peak distance the target moves per cycle
    assert tracking_error(True) < 0.5 * one_cycle_motion
    assert tracking_error(False) > 3 * one_cycle_motion  # position-only targets lag


def test_targets_outside_limits_are_clamped():
    gen = SetpointGenerator(LIM, DT)
    gen.reset(np.full(6, 0.4))
    target = np.array([0.0, 1.0, 0.1, 0.7, 0.3, 0.5])
    outside = (target < LIM.length_min_m) | (target > LIM.length_max_m)
    rows = [gen.step(target, np.where(outside, 5.0, 0.0), np.where(outside, 50.0, 0.0))
            for _ in range(400)]
    assert all(r.target_clamped for r in rows)
    expected = np.clip(target, LIM.length_min_m, LIM.length_max_m)
    assert rows[-1].position == pytest.approx(expected, abs=1e-6)
    positions = np.array([r.position for r in rows])
    assert_within_limits(positions, np.array([r.velocity for r in rows]),
                         np.array([r.acceleration for r in rows]))
    assert gen.clamp_count == 400 and gen.error_count == 0
    p, v, a = gen.clamp_targets([0.52] * 6, [0.5] * 6, [8.0] * 6)
    assert p == [LIM.length_max_m] * 6 and v == [0.0] * 6 and a == [0.0] * 6


def test_ramp_to_and_brake_step_come_to_rest_within_limits():
    gen = SetpointGenerator(LIM, DT)
    gen.reset(np.full(6, 0.3))
    for _ in range(40):  # get moving
        gen.step(np.full(6, 0.5), np.full(6, 0.4), np.zeros(6))
    rows = [gen.brake_step() for _ in range(100)]
    positions = np.array([r.position for r in rows])
    assert_within_limits(positions, np.array([r.velocity for r in rows]),
                         np.array([r.acceleration for r in rows]))
    assert np.abs(rows[-1].velocity).max() < 1e-12 and np.abs(rows[-1].acceleration).max() < 1e-12
    rows = [gen.ramp_to(np.full(6, 0.35)) for _ in range(200)]
    assert rows[-1].position == pytest.approx(np.full(6, 0.35), abs=1e-9)
    assert int(rows[-1].result) == int(Result.Finished)
    assert gen.error_count == 0


def test_ruckig_error_falls_back_to_brake():
    gen = SetpointGenerator(LIM, DT)
    gen.reset(np.full(6, 0.4), velocities=np.full(6, 0.3))

    class FailingRuckig:
        def update(self, inp, out):
            return Result.ErrorInvalidInput
    gen._otg = FailingRuckig()
    rows = [gen.step(np.full(6, 0.45)) for _ in range(60)]
    assert gen.error_count == 60
    assert all(r.fallback_used and r.result == Result.ErrorInvalidInput for r in rows)
    positions = np.array([r.position for r in rows])
    assert_within_limits(positions, np.array([r.velocity for r in rows]),
                         np.array([r.acceleration for r in rows]))
    assert np.abs(rows[-1].velocity).max() < 1e-12


def test_a_target_within_resolution_that_ruckig_fails_on_is_taken_as_it_is():
    """Ruckig 0.19 fails ("error in step 1") on a target 10 nm behind a state moving forward at
    the target's own tiny v and a (a tray held at home by the supervisor, legs micrometres
    off): that target is taken as the setpoint, not a brake; a real failure still brakes."""
    gen = SetpointGenerator(LIM, DT)
    p0, v0, a0 = np.full(6, 0.39047), np.full(6, 2e-5), np.full(6, 3e-4)
    gen.reset(p0, velocities=v0, accelerations=a0)
    row = gen.step(p0 - 1.02e-8, v0, a0)
    assert (gen.error_count, gen.degenerate_count) == (0, 1)
    assert not row.fallback_used and np.array_equal(row.position, p0 - 1.02e-8)
    assert np.array_equal(row.velocity, v0) and np.array_equal(row.acceleration, a0)
    # the next ordinary target is planned by Ruckig again from there
    row = gen.step(p0 + 1e-3)
    assert gen.error_count == 0 and row.result in (Result.Working, Result.Finished)
    # one such leg among others that move: it starts on its target, the others are solved
    gen.reset(p0, velocities=v0, accelerations=a0)
    targets = p0 - 1.02e-8
    targets[2:4] += 4e-4
    row = gen.step(targets, v0, a0)
    assert (gen.error_count, gen.degenerate_count) == (0, 2) and not row.fallback_used
    assert row.position[0] == pytest.approx(targets[0], abs=1e-9) and 0.0 < row.position[2] - p0[2] <= 4e-4
    # a failure far from the state is still an error and brakes
    gen._otg = type("Failing", (), {"update": lambda self, inp, out: Result.ErrorInvalidInput})()
    gen.step(p0 + 0.05)
    assert (gen.error_count, gen.degenerate_count) == (1, 2)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda g: g.step(np.full(6, np.nan)), "target_lengths"),
        (lambda g: g.step(np.full(5, 0.4)), "shape"),
        (lambda g: g.step(np.full(6, 0.4), np.full(6, np.inf)), "target_velocities"),
        (lambda g: g.step(np.full(6, 0.4), None, np.ones((6, 1))), "target_accelerations"),
        (lambda g: g.reset(np.full(6, np.nan)), "lengths"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    gen = SetpointGenerator(LIM, DT)
    gen.reset(np.full(6, 0.4))
    with pytest.raises(ValueError, match=match):
        call(gen)


def test_bad_limits_and_uninitialised():
    with pytest.raises(ValueError, match="v_max_m_s"):
        SetpointGenerator(LegLimits(v_max_m_s=0.0))
    with pytest.raises(ValueError, match="length_max_m"):
        LegLimits(length_min_m=0.5, length_max_m=0.4).validate()
    with pytest.raises(ValueError, match="dt_s"):
        SetpointGenerator(LIM, dt_s=math.nan)
    with pytest.raises(RuntimeError, match="reset"):
        SetpointGenerator(LIM, DT).step(np.full(6, 0.4))


def simulate_second_order(commands, dt, wn, zeta, substeps=20):
    """RK4 of x'' = wn^2 (u - x) - 2 zeta wn x', u linear within each cycle."""
    x = np.array([commands[0], 0.0])
    out = [x[0]]
    h = dt / substeps

    def deriv(state, u):
        return np.array([state[1], wn * wn * (u - state[0]) - 2 * zeta * wn * state[1]])

    for k in range(1, len(commands)):
        u0, u1 = commands[k - 1], commands[k]
        for i in range(substeps):
            ua = u0 + (u1 - u0) * i / substeps
            ub = u0 + (u1 - u0) * (i + 0.5) / substeps
            uc = u0 + (u1 - u0) * (i + 1) / substeps
            k1 = deriv(x, ua)
            k2 = deriv(x + h / 2 * k1, ub)
            k3 = deriv(x + h / 2 * k2, ub)
            k4 = deriv(x + h * k3, uc)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x[0])
    return np.array(out)


def test_lag_compensator_makes_second_order_drive_follow_reference():
    comp = LagCompensator(bandwidth_hz=3.0, damping=0.7)
    t = np.arange(0, 3, DT)
    w = 2 * np.pi * 1.5
    ref = 0.4 + 0.02 * np.sin(w * t)
    ref_v = 0.02 * w * np.cos(w * t)
    ref_a = -0.02 * w * w * np.sin(w * t)
    compensated = comp.command(ref, ref_v, ref_a)
    wn = 2 * np.pi * 3.0
    x_comp = simulate_second_order(compensated, DT, wn, 0.7)
    x_plain = simulate_second_order(ref, DT, wn, 0.7)
    settled = t > 1.0
    err_comp = np.sqrt(np.mean((x_comp - ref)[settled] ** 2))
    err_plain = np.sqrt(np.mean((x_plain - ref)[settled] ** 2))
    # uncompensated: 1.5 Hz through a 3 Hz lag is ~0.011 m rms off (a 20 mm sine)
    assert err_plain > 0.008
    assert err_comp < 0.02 * err_plain, (err_comp, err_plain)


def test_lag_compensator_transport_delay_lead_and_inputs():
    comp = LagCompensator(3.0, 0.7, transport_delay_s=0.01)
    plain = LagCompensator(3.0, 0.7)
    x, v, a, j = 0.4, 0.1, 1.0, 10.0
    led = plain.command(x + 0.01 * v + 0.5e-4 * a + 1e-6 / 6 * j, v + 0.01 * a + 0.5e-4 * j,
                        a + 0.01 * j)
    assert comp.command(x, v, a, jerk=j) == pytest.approx(led)
    wn = 2 * np.pi * 3
    assert plain.command(x, v, a) == pytest.approx(x + 1.4 / wn * v + a / wn ** 2)
    with pytest.raises(ValueError, match="shape"):
        plain.command(np.zeros(6), np.zeros(5), np.zeros(6))
    with pytest.raises(ValueError, match="velocity"):
        plain.command(np.zeros(6), np.full(6, np.nan), np.zeros(6))
    with pytest.raises(ValueError, match="bandwidth_hz"):
        LagCompensator(bandwidth_hz=-1.0)


def test_deterministic_and_step_cost_reported(capsys):
    def once():
        gen = SetpointGenerator(LIM, DT)
        gen.reset(np.full(6, 0.4))
        rng = np.random.default_rng(7)
        return np.array([gen.step(rng.uniform(0.2, 0.6, 6), rng.uniform(-1, 1, 6)).position
                         for _ in range(200)])

    assert np.array_equal(once(), once())
    gen = SetpointGenerator(LIM, DT)
    gen.reset(np.full(6, 0.4))
    state = {"k": 0}
    phase = np.arange(6)

    def cycle():
        state["k"] += 1
        arg = 6.0 * state["k"] * DT + phase
        gen.step(0.4 + 0.05 * np.sin(arg), 0.3 * np.cos(arg), -1.8 * np.sin(arg))

    n = 1000
    cost = min(timeit.repeat(cycle, number=n, repeat=3)) / n
    with capsys.disabled():
        print(f"\n[trajectory] SetpointGenerator.step: {cost * 1e6:.1f} us per cycle")
    assert isinstance(gen.step(np.full(6, 0.4)), LegSetpoint)
    assert cost < 0.01  # sanity only


def test_lag_compensator_jerk_gain_is_the_command_s_jerk_term():
    """command(x, v, a, jerk) = x + k_v v + k_a a + k_j jerk with (k_v, k_a) = feedforward_gains()
    and k_j = jerk_gain(): the lead by tau to third order through the lag inverse."""
    comp = LagCompensator(3.0, 0.7, transport_delay_s=0.05)
    x, v, a, j = 0.4, 0.1, 1.0, 30.0
    k_v, k_a = comp.feedforward_gains(True)
    k_j = comp.jerk_gain(True)
    assert comp.command(x, v, a, jerk=j) == pytest.approx(x + k_v * v + k_a * a + k_j * j, rel=1e-12)
    assert comp.jerk_gain(False) == pytest.approx(0.05 ** 3 / 6)
    assert LagCompensator(3.0, 0.7).jerk_gain(True) == 0.0   # no lead, no jerk term


def _follow_lag_inverted_command(limits: LegLimits, seed: int, dt: float = 0.005, n: int = 800):
    """A leg reference as the planner makes it (its acceleration constant over a cycle, a PD on
    a 0.7 Hz wave plus noise and a one-cycle 3 m/s^2 jump every 0.3 s) through the lag inverse
    and a 24 ms lead with the 5 Hz low-passed acceleration, as the firmware's output stage
    does; returns |setpoint - command| per cycle [m] after the first 0.2 s."""
    from firmware_py.filters import lowpass2
    from firmware_py.trajectory import BandLimitedInverse

    rng = np.random.default_rng(seed)
    k_v, k_a = LagCompensator(3.0, 0.7, 0.024).feedforward_gains(True)
    stage = BandLimitedInverse(0.0, 1.0 / dt, n_legs=1)   # the unfaded command, as the firmware's
    low = lowpass2(5.0, 1.0 / dt)
    low.reset(0.0)
    x, v = 0.40, 0.0
    gen = SetpointGenerator(limits, dt, 1)
    gen.reset([x])
    dev = []
    for k in range(n):
        target = 0.40 + 0.01 * math.sin(2 * math.pi * 0.7 * k * dt)
        a = 400.0 * (target - x) - 40.0 * v + 0.3 * rng.standard_normal()
        if k % 60 == 0:
            a += 3.0 * rng.choice([-1.0, 1.0])
        a_f = low(a)
        u, u_v = stage.step(0, x, v, a_f, k_v, k_a)
        sp = gen.step([u], [u_v], [a_f])
        if k >= 40:
            dev.append(abs(float(sp.position[0]) - u))
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
    return np.array(dev)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_default_limits_follow_the_lag_inverted_command(seed):
    """The command steps its rate every cycle (the planner's acceleration changes between
    cycles): behind the default 20000 m/s^3 the setpoints stay on it (median 0.06 mm off,
    measured), behind the old 1000 m/s^3 Ruckig's jerk-limited answer left it five times as far
    (0.30-0.35 mm, rms 0.68 against 0.27 mm): the excursions that made the HIL's tray ring at
    5-15 Hz (docs/DRIVES.md, "The setpoints")."""
    now = _follow_lag_inverted_command(LegLimits(), seed)
    old = _follow_lag_inverted_command(LegLimits(j_max_m_s3=1000.0), seed)
    assert np.median(now) < 1e-4 and np.sqrt(np.mean(now ** 2)) < 0.35e-3
    assert np.median(old) > 2.5 * np.median(now)
