import dataclasses
import math
import timeit

import numpy as np
import pytest

from hil.drive_model import DriveModel, DriveModelParams

CYCLE = 0.005
MID = 0.4


def run_csp(model, target_fn, duration, cycle=CYCLE, t0=0.0):
    """SYNC every cycle: set_target(t), then advance to t + cycle; returns samples at SYNC."""
    ts, xs, vs, accs = [], [], [], []
    n = int(round(duration / cycle))
    for k in range(n):
        t = t0 + k * cycle
        model.set_target(t, target_fn(t))
        model.advance(t + cycle)
        ts.append(t + cycle)
        xs.append(model.position)
        vs.append(model.velocity)
        accs.append(model.acceleration)
    return np.array(ts), np.array(xs), np.array(vs), np.array(accs)


def gain_at(freq_hz, params=DriveModelParams(), amplitude=0.005):
    model = DriveModel(params)
    model.reset(np.full(6, MID))
    cycles = max(6, int(math.ceil(freq_hz * 3)))
    duration = 2.0 + cycles / freq_hz
    t, x, _, _ = run_csp(model, lambda t: np.full(6, MID + amplitude * math.sin(2 * math.pi * freq_hz * t)),
                         duration)
    settled = t > 2.0
    w = 2 * math.pi * freq_hz
    basis = np.stack([np.sin(w * t[settled]), np.cos(w * t[settled]), np.ones(settled.sum())], 1)
    coef, *_ = np.linalg.lstsq(basis, x[settled, 0], rcond=None)
    return math.hypot(coef[0], coef[1]) / amplitude


def test_minus_3db_at_bandwidth_on_a_sine_sweep():
    assert gain_at(3.0) == pytest.approx(1 / math.sqrt(2), rel=0.10)
    freqs = np.array([0.5, 1.0, 2.0, 2.5, 3.0, 3.5, 4.0, 6.0])
    gains = np.array([gain_at(f) for f in freqs])
    assert gains[0] == pytest.approx(1.0, abs=0.01)
    assert np.all(np.diff(gains) < 0)  # zeta = 0.7: no resonant peak, monotonic roll-off
    f_3db = np.interp(-1 / math.sqrt(2), -gains, freqs)
    assert f_3db == pytest.approx(3.0, rel=0.10)


def test_step_response_rise_time_and_overshoot():
    params = DriveModelParams(transport_delay_s=0.0)
    model = DriveModel(params)
    model.reset(np.full(6, MID))
    step = 0.01  # small: no velocity or acceleration saturation
    t, x, _, _ = run_csp(model, lambda t: np.full(6, MID + step), 1.5, cycle=0.001)
    y = (x[:, 0] - MID) / step
    t10, t90 = np.interp(0.1, y[:300], t[:300]), np.interp(0.9, y[:300], t[:300])
    wn, zeta = params.omega_n_rad_s, params.damping
    expected_rise = (1 - 0.4167 * zeta + 2.917 * zeta ** 2) / wn  # standard 2nd-order fit
    assert t90 - t10 == pytest.approx(expected_rise, rel=0.10)
    overshoot = y.max() - 1
    assert overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), abs=0.01)
    assert y[-1] == pytest.approx(1.0, abs=1e-3)


def test_transport_delay_is_a_pure_time_shift():
    target = lambda t: MID + 0.02 * np.sin(2 * np.pi * 1.3 * t + np.arange(6))
    delayed, prompt = (DriveModel(DriveModelParams(transport_delay_s=d)) for d in (0.004, 0.0))
    for m in (delayed, prompt):
        m.reset(target(0.0))
    xs = {id(delayed): [], id(prompt): []}
    for k in range(1000):  # targets every 5 ms, samples every 1 ms
        t = k * 0.001
        if k % 5 == 0:
            for m in (delayed, prompt):
                m.set_target(t, target(t))
        for m in (delayed, prompt):
            m.advance(t + 0.001)
            xs[id(m)].append(m.position)
    a, b = np.array(xs[id(delayed)]), np.array(xs[id(prompt)])
    shift = 4  # 4 ms
    assert np.abs(a[shift + 10:] - b[10:-shift]).max() < 1e-9
    assert np.abs(a[10:] - b[10:]).max() > 1e-4  # and the delay is really there


def test_velocity_and_acceleration_saturation_hold():
    params = DriveModelParams()
    model = DriveModel(params)
    model.reset(np.full(6, 0.30))
    t, x, v, a = run_csp(model, lambda t: np.full(6, 0.50), 1.5, cycle=0.001)
    assert np.abs(v).max() <= params.v_max_m_s + 1e-12
    assert np.abs(v).max() == pytest.approx(params.v_max_m_s)  # it does saturate
    assert np.abs(a).max() <= params.a_max_m_s2 + 1e-12
    dv = np.diff(v[:, 0]) / 0.001
    assert np.abs(dv).max() <= params.a_max_m_s2 * 1.01
    assert x[-1, 0] == pytest.approx(0.50, abs=1e-4)
    assert model.following_error.all() == False  # noqa: E712  settled again


def test_following_error_flag_on_large_step():
    model = DriveModel()
    model.reset(np.full(6, 0.30))
    model.set_target(0.0, np.full(6, 0.50))
    model.advance(0.05)
    assert model.following_error.all()
    assert model.following_error_m[0] > 0.05


def test_stroke_is_never_exceeded():
    params = DriveModelParams()
    model = DriveModel(params)
    model.reset(np.full(6, MID))
    rng = np.random.default_rng(3)
    positions = []
    for k in range(600):
        if k % 40 == 0:
            goal = rng.choice([0.0, 0.27, 0.52, 1.0], 6)  # at and beyond both ends
        model.set_target(k * CYCLE, goal)
        model.advance((k + 1) * CYCLE)
        positions.append(model.position)
        assert np.all(model.acceleration[model.at_stroke_limit & (model.position >= 0.52)] <= 0)
    positions = np.array(positions)
    assert positions.min() >= params.length_min_m
    assert positions.max() <= params.length_max_m
    assert positions.max() == params.length_max_m  # the 4.6 % overshoot hits the end stop


def test_csp_interpolates_linearly_within_the_cycle():
    model = DriveModel(DriveModelParams(transport_delay_s=0.0))
    model.reset(np.full(6, MID))
    model.set_target(0.0, np.full(6, MID))
    model.advance(0.005)
    model.set_target(0.005, np.full(6, MID + 0.01))
    model.advance(0.0075)
    assert model.demand_position == pytest.approx(np.full(6, MID + 0.005))
    model.advance(0.02)
    assert model.demand_position == pytest.approx(np.full(6, MID + 0.01))


def test_deterministic():
    def once():
        m = DriveModel()
        m.reset(np.full(6, MID))
        return run_csp(m, lambda t: MID + 0.05 * np.sin(7 * t + np.arange(6)), 1.0)[1]

    assert np.array_equal(once(), once())


def test_bad_input_raises():
    model = DriveModel()
    with pytest.raises(RuntimeError, match="reset"):
        model.advance(1.0)
    model.reset(np.full(6, MID), t=1.0)
    with pytest.raises(ValueError, match="shape"):
        model.set_target(1.0, np.full(5, MID))
    with pytest.raises(ValueError, match="finite"):
        model.set_target(1.0, np.full(6, np.nan))
    model.set_target(1.0, np.full(6, MID))
    with pytest.raises(ValueError, match="backwards"):
        model.set_target(0.9, np.full(6, MID))
    model.advance(1.1)
    with pytest.raises(ValueError, match="before the model time"):
        model.advance(1.05)
    with pytest.raises(ValueError, match="finite"):
        model.advance(math.nan)
    for field, value in [("bandwidth_hz", 0.0), ("transport_delay_s", -1.0), ("length_max_m", 0.1)]:
        with pytest.raises(ValueError, match=field):
            DriveModel(dataclasses.replace(DriveModelParams(), **{field: value}))


def test_advance_cost_reported(capsys):
    model = DriveModel()
    model.reset(np.full(6, MID))
    state = {"k": 0}

    def cycle():
        t = state["k"] * CYCLE
        model.set_target(t, np.full(6, MID + 0.01 * math.sin(t)))
        model.advance(t + CYCLE)
        state["k"] += 1

    n = 200
    cost = min(timeit.repeat(cycle, number=n, repeat=3)) / n
    with capsys.disabled():
        print(f"\n[drive_model] set_target + advance(5 ms, 5 substeps): {cost * 1e6:.0f} us")


# ---- the exact step's plain-float path against the array forms and against RK4 ----

from hypothesis import given, settings, strategies as st  # noqa: E402

_offsets = st.lists(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), min_size=3, max_size=12)


@settings(derandomize=True, max_examples=40, deadline=None)
@given(offsets=_offsets, amplitude_m=st.sampled_from([0.001, 0.1]), off_grid=st.floats(0.0, 0.0049),
       t_probe=st.floats(0.0, 1.0))
def test_exact_integrator_agrees_with_rk4_and_demand_list_with_demand(offsets, amplitude_m, off_grid,
                                                                       t_probe):
    """Random CSP targets, advances on and off the SYNC grid: the exact step (plain floats per
    leg, RK4 where a limit acts) follows the all-RK4 model to 1e-4 of the step size in position
    (1e-2 / s in velocity: RK4 is only low order across a kink of the demand or a saturation
    edge, an error of about wn^2 * (slope change) * h^2), and the list form of the demand is the
    array form bit for bit. (That the plain-float path gives the all-array path's bits was
    checked on whole HIL runs when it was introduced.)"""
    atol_x, atol_v = 1e-4 * amplitude_m, 1e-2 * amplitude_m
    models = {name: DriveModel(dataclasses.replace(DriveModelParams(), integrator=name))
              for name in ("exact", "rk4")}
    for m in models.values():
        m.reset(np.full(6, MID))
    t = 0.0
    for k, offset in enumerate(offsets):
        t_end = (k + 1) * CYCLE
        for m in models.values():
            m.set_target(t, MID + amplitude_m * np.array(offset))
            m.advance(t + off_grid)  # a knot of the delayed demand can fall inside a substep
            m.advance(t_end)
        exact, rk4 = models["exact"], models["rk4"]
        np.testing.assert_allclose(exact.position, rk4.position, rtol=0.0, atol=atol_x)
        np.testing.assert_allclose(exact.velocity, rk4.velocity, rtol=0.0, atol=atol_v)
        t_demand = t_probe * t_end
        assert exact._demand_list(t_demand) == exact._demand(t_demand).tolist()
        t = t_end


@settings(derandomize=True, max_examples=30, deadline=None)
@given(offsets=st.lists(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), min_size=1, max_size=4))
def test_exact_step_plain_floats_are_the_array_form_bit_for_bit(offsets):
    """While no limit acts, advance() gives the bits of the exact step written on arrays:
    (x, v) <- F (x, v) + G0 u0 + G1 (u1 - u0) / h per substep."""
    model = DriveModel()
    model.reset(np.full(6, MID))
    x, v = np.full(6, MID), np.zeros(6)
    t = 0.0
    for k, offset in enumerate(offsets):
        model.set_target(t, MID + 0.002 * np.array(offset))
        t_end = (k + 1) * CYCLE
        n = max(1, math.ceil((t_end - t) / model.params.substep_s - 1e-9))
        h = (t_end - t) / n
        f00, f01, f10, f11, g0x, g0v, g1x, g1v = model._exact_step(h)
        for j in range(n):
            u0, u1 = model._u(t + j * h), model._u(t + j * h + h)
            slope = (u1 - u0) / h
            x, v = f00 * x + f01 * v + g0x * u0 + g1x * slope, f10 * x + f11 * v + g0v * u0 + g1v * slope
        model.advance(t_end)
        assert np.array_equal(model.position, x) and np.array_equal(model.velocity, v)
        t = t_end
