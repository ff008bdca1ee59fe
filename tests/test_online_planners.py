"""The online planners (FMPA, pendulum, 3DOF-FMPA): figures, stability, causality, limits."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import fminbound

from firmware_py.model import ObjectParams, PlanarMotion, contact_vehicle, contact_vehicle_scalar
from firmware_py.optimize import brent_bounded
from firmware_py.planners import PlannerError, make_planner
from firmware_py.planners.base import VehicleInputSeries
from hil.vehicle import HorizontalScenario, load_scenario
from tools.config import load_config
from tools.simulate import simulate

CFG = load_config()
ONLINE = ("unactuated", "washout", "fmpa", "pendulum", "fmpa3")


@pytest.fixture(scope="module")
def runs():
    out = {}
    for s in ("horizontal", "wave"):
        scenario = load_scenario(s, CFG.scenario)
        for p in ONLINE:
            out[(s, p)] = simulate(scenario, p, CFG)
    return out


def test_fmpa_horizontal_figure(runs):
    mu = runs[("horizontal", "fmpa")].metrics["mu_peak"]
    assert mu <= 0.05, mu
    # a tilt-only planner cannot beat the ~0.035 bound without tilting ahead of the start
    assert mu > 0.03


def test_fmpa3_beats_fmpa_on_horizontal(runs):
    assert runs[("horizontal", "fmpa3")].metrics["mu_peak"] < runs[("horizontal", "fmpa")].metrics["mu_peak"]


def test_fmpa3_wave_quarter_of_unactuated_and_below_washout(runs):
    mu3 = runs[("wave", "fmpa3")].metrics["mu_peak"]
    assert mu3 <= 0.25 * runs[("wave", "unactuated")].metrics["mu_peak"]
    assert mu3 < runs[("wave", "washout")].metrics["mu_peak"]


@pytest.mark.parametrize("scenario", ["horizontal", "wave"])
@pytest.mark.parametrize("planner", ONLINE)
def test_limits_never_exceeded(runs, scenario, planner):
    r = runs[(scenario, planner)]
    lim = CFG.platform.limits
    geom = CFG.geometry()
    assert not r.metrics["limits_exceeded"]
    assert np.max(np.abs(r.platform.q[:, 2])) <= lim.theta2_max_rad + 1e-12
    assert np.max(np.abs(r.platform.qd[:, 2])) <= lim.theta2_rate_max_rad_s + 1e-12
    assert np.max(np.abs(r.platform.q[:, :2])) <= lim.stroke_max_m + 1e-12
    assert r.legs_m.min() >= geom.leg_min_m and r.legs_m.max() <= geom.leg_max_m


@pytest.mark.parametrize("planner", ["fmpa", "fmpa3"])
@pytest.mark.parametrize("scenario", ["horizontal", "wave"])
def test_fmpa_is_stable_and_smooth(runs, planner, scenario):
    """No run-away: the tilt settles back to neutral once the input is steady, and theta2'' does
    not chatter (its sign changes are few, its step-to-step change bounded by the jerk bound)."""
    r = runs[(scenario, planner)]
    q = r.platform.q[:, 2]
    tail = r.t_s > r.t_s[-1] - 1.0
    assert np.max(np.abs(q[tail])) < math.radians(0.5)
    acc = r.platform.qdd[:, 2]
    jerk_bound = CFG.planner.fmpa.tilt_jerk_max_rad_s3 * CFG.simulation.dt_s
    # 3DOF-FMPA: its tilt adds the mid-range theta1'' term to the FMPA's jerk-limited output;
    # measured max step 2.92 rad/s^2 (horizontal), 0.20 (wave) against the 3.0 jerk bound: a
    # 20 % margin, not a free pass
    allowance = 0.2 * jerk_bound if planner == "fmpa3" else 0.0
    assert np.max(np.abs(np.diff(acc))) <= jerk_bound + 1e-9 + allowance
    significant = acc[np.abs(acc) > 0.05]
    assert np.count_nonzero(np.diff(np.sign(significant))) < 40


def test_literal_one_step_fmpa_is_the_trap():
    """With the look-ahead shortened to one 5 ms step the search is destabilising (docs/PHYSICS.md, "The one-step trap")."""
    cfg = replace(CFG, planner=replace(CFG.planner, fmpa=replace(CFG.planner.fmpa, horizon_points_s=(0.005,))))
    r = simulate(HorizontalScenario(CFG.scenario.horizontal), "fmpa", cfg)
    good = simulate(HorizontalScenario(CFG.scenario.horizontal), "fmpa", CFG)
    assert r.metrics["mu_peak"] > 3 * good.metrics["mu_peak"]


class _ChangedFuture(HorizontalScenario):
    """The horizontal scenario, but from ``t_change`` on the vehicle brakes and pitches instead."""

    def __init__(self, t_change: float):
        super().__init__(CFG.scenario.horizontal)
        self.t_change = t_change

    def sample(self, t_s):
        m = super().sample(t_s)
        late = np.asarray(t_s) >= self.t_change
        qdd = m.qdd.copy()
        qdd[late, 0] = -3.0
        qdd[late, 2] = 0.5
        return PlanarMotion(m.q, m.qd, qdd)


@pytest.mark.parametrize("planner", ONLINE + ("mpc",))
def test_online_planners_never_look_ahead(planner):
    """Changing the future of a scenario leaves the past output unchanged, to the bit."""
    ra = simulate(HorizontalScenario(CFG.scenario.horizontal), planner, CFG)
    rb = simulate(_ChangedFuture(2.0), planner, CFG)
    past = ra.t_s < 2.0
    if planner != "unactuated":  # the change is seen once it happens
        assert np.any(ra.platform.qdd[~past] != rb.platform.qdd[~past])
    np.testing.assert_array_equal(ra.platform.q[past], rb.platform.q[past])
    np.testing.assert_array_equal(ra.platform.qdd[past], rb.platform.qdd[past])


def test_online_planner_refuses_the_future():
    planner = make_planner("fmpa")
    planner.reset(0.005)
    series = VehicleInputSeries(np.zeros(3), np.zeros((3, 2)), np.zeros(3), np.zeros(3))
    with pytest.raises(PlannerError):
        planner.prepare(series)


def test_unknown_planner_name():
    with pytest.raises(PlannerError, match="unknown planner"):
        make_planner("greedy")


def test_fmpa_per_step_evaluations_are_capped(runs):
    for s in ("horizontal", "wave"):
        d = runs[(s, "fmpa")].diagnostics
        assert d["fmpa_evaluations_max"] <= CFG.planner.fmpa.max_evaluations + 1


def test_brent_matches_scipy_fminbound():
    rng = np.random.default_rng(3)
    for _ in range(50):
        c, w = rng.uniform(-1, 1), rng.uniform(0.1, 3)
        f = lambda x: (x - c) ** 2 * w + 0.3 * math.cos(3 * x)
        ours = brent_bounded(f, -2.0, 2.0, 1e-8, 200)
        ref = fminbound(f, -2.0, 2.0, xtol=1e-8)
        assert abs(f(ours.x) - f(ref)) < 1e-9


def test_brent_cap_and_bad_interval():
    calls = []
    res = brent_bounded(lambda x: calls.append(x) or math.sin(5 * x), -3, 3, 1e-12, 5)
    assert len(calls) <= 6 and not res.converged
    with pytest.raises(ValueError):
        brent_bounded(lambda x: x, 1.0, 0.0)
    with pytest.raises(ValueError):
        brent_bounded(lambda x: x, float("nan"), 1.0)


def test_scalar_vehicle_form_matches_array_form():
    p = ObjectParams()
    rng = np.random.default_rng(11)
    for _ in range(200):
        q, qd, qdd = rng.normal(size=(3, 3)) * [0.05, 0.05, 0.4]
        f = rng.normal(size=2) * 3 + [0.0, 9.81]
        w, a = rng.normal(size=2)
        vec = contact_vehicle(f, w, a, (0.0, 0.0), PlanarMotion(q, qd, qdd), p)
        sca = contact_vehicle_scalar(*f, w, a, *q, *qd, *qdd, p)
        np.testing.assert_allclose(np.array(vec, dtype=float), np.array(sca), rtol=1e-12, atol=1e-12)


def test_bad_planner_params_named():
    from firmware_py.planners.fmpa import FmpaParams
    from firmware_py.planners.fmpa3 import Fmpa3Params
    with pytest.raises(ValueError, match="horizon_points_s"):
        FmpaParams(horizon_points_s=(-0.1,))
    with pytest.raises(ValueError, match="low_hz"):
        Fmpa3Params(low_hz=5.0, mid_hz=3.0)
    with pytest.raises(ValueError, match="quiet_gate_m_s2"):
        Fmpa3Params(quiet_gate_m_s2=(0.3, 0.1))
    with pytest.raises(ValueError, match="quiet_gate_hz"):
        Fmpa3Params(quiet_gate_hz=-1.0)
    with pytest.raises(ValueError, match="quiet_band_hz"):
        Fmpa3Params(quiet_band_hz=0.0)
    for bad in (-0.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="push_feedforward"):
            Fmpa3Params(push_feedforward=bad)


def _fmpa3_without_quiet_gate():
    from tools.config import config_from_dict
    return config_from_dict({"planner": {"fmpa3": {"quiet_gate_hz": 0.0}}})


def test_fmpa3_quiet_gate_never_closes_on_the_papers_scenarios(runs):
    """The paper's manoeuvres have no sustained band above 4 Hz: with the gate the runs are bit
    for bit those without it (so the paper's figures stand)."""
    without = _fmpa3_without_quiet_gate()
    for s in ("horizontal", "wave"):
        gated = runs[(s, "fmpa3")]
        assert gated.diagnostics["quiet_gate_open_min"] == 1.0
        plain = simulate(load_scenario(s, CFG.scenario), "fmpa3", without)
        np.testing.assert_array_equal(gated.platform.q, plain.platform.q)


def test_fmpa3_quiet_gate_closes_on_a_vibrating_floor_and_stops_the_chase():
    """On a floor vibrating at 8 Hz the gate shuts and the planner sees the input's low band: the
    tray's commanded tilt acceleration falls from the search's limits to a small fraction."""
    scenario = load_scenario("vibration:31", CFG.scenario)
    gated = simulate(scenario, "fmpa3", CFG)
    plain = simulate(scenario, "fmpa3", _fmpa3_without_quiet_gate())
    assert gated.diagnostics["quiet_gate_open_min"] == 0.0
    late = gated.t_s > 2.0
    tilt_acc_gated = np.max(np.abs(gated.platform.qdd[late, 2]))
    tilt_acc_plain = np.max(np.abs(plain.platform.qdd[late, 2]))
    assert tilt_acc_gated < 0.2 * tilt_acc_plain, (tilt_acc_gated, tilt_acc_plain)


def test_fmpa3_quiet_gate_corner_takes_the_band_the_open_output_stage_amplifies():
    """A sustained 3.8 Hz floor vibration (the band the output stage with its gate open realises
    at 1.4-1.7x, and where the push's 3 Hz feedforward is -115 deg off): the default corner
    (3 Hz) shuts the gate, 3.5 Hz most of the way, the old 4 Hz corner only half; a 3.3 Hz one
    starts to close the default gate and leaves the 3.5 Hz one open; 2.8 Hz leaves it open."""
    from tools.config import config_from_dict

    def open_min(frequency_hz: float, corner_hz: float | None = None) -> float:
        table = {"scenario": {"vibration": {"frequency_hz": frequency_hz, "spread": 0.0}}}
        if corner_hz is not None:
            table["planner"] = {"fmpa3": {"quiet_gate_hz": corner_hz}}
        cfg = config_from_dict(table)
        return simulate(load_scenario("vibration:31", cfg.scenario), "fmpa3", cfg).diagnostics["quiet_gate_open_min"]

    assert open_min(3.8) < 0.05 and open_min(3.8, corner_hz=3.5) < 0.3 < open_min(3.8, corner_hz=4.0)
    assert open_min(3.3) < 0.9 and open_min(3.3, corner_hz=3.5) == 1.0
    assert open_min(2.8) == 1.0


def _pitch_response(push_feedforward: float, frequency_hz: float, amplitude_rad: float = 1e-3, **params):
    """The 3DOF-FMPA in an ideal loop (its commanded accelerations integrated exactly) against a
    vehicle pitching sinusoidally about the base centre: (tilt amplitude [rad] over the last
    3 s, peak mu on the tray / peak mu on a flat tray). ``params``: more Fmpa3Params keys
    (the small-signal shrink is off unless given: these tests measure the channels themselves)."""
    from firmware_py.planners.base import VehicleInput
    from firmware_py.planners.fmpa3 import Fmpa3Params, Fmpa3Planner

    model, dt = ObjectParams(), 0.005
    params.setdefault("small_signal_m_s2", 0.0)
    planner = Fmpa3Planner(Fmpa3Params(push_feedforward=push_feedforward, **params), model)
    planner.reset(dt)
    q, qd = np.zeros(3), np.zeros(3)
    w = 2.0 * math.pi * frequency_hz
    tilt, mu_tray, mu_flat = [], [], []
    for k in range(int(6.0 / dt)):
        t = k * dt
        theta1 = amplitude_rad * math.sin(w * t)
        omega1, alpha1 = amplitude_rad * w * math.cos(w * t), -amplitude_rad * w * w * math.sin(w * t)
        f = (model.g * math.sin(theta1), model.g * math.cos(theta1))
        acc = planner.step(VehicleInput(t, np.array(f), omega1, alpha1), PlanarMotion(q.copy(), qd.copy(), np.zeros(3)))
        q, qd = q + qd * dt + 0.5 * acc * dt * dt, qd + acc * dt
        if t >= 3.0:
            tilt.append(q[2])
            mu_tray.append(contact_vehicle_scalar(*f, omega1, alpha1, *q, *qd, *acc, model)[3])
            mu_flat.append(contact_vehicle_scalar(*f, omega1, alpha1, *([0.0] * 9), model)[3])
    return 0.5 * (max(tilt) - min(tilt)), max(mu_tray) / max(mu_flat)


def test_fmpa3_push_feedforward_cancels_the_rotations_push_by_translation():
    """A 1 mrad, 3 Hz vehicle pitch pushes the object (0.44 m up) sideways with (h0 + dz) alpha1,
    11 times the gravity share it tilts in. Without the push feedforward the pendulum answers the
    push late and the tilt search cancels the rest with gravity: about 14 mrad of tilt for a force
    barely below the flat tray's. With it the translation takes the push: a third of the tilt
    and less than half the force. At 1 Hz both work (tilting is cheap there)."""
    tilt_off, ratio_off = _pitch_response(0.0, 3.0)
    tilt_on, ratio_on = _pitch_response(1.0, 3.0)
    assert tilt_off > 0.010 and ratio_off > 0.85, (tilt_off, ratio_off)
    assert tilt_on < 0.4 * tilt_off and ratio_on < 0.45, (tilt_on, ratio_on)
    for push in (0.0, 1.0):
        assert _pitch_response(push, 1.0)[1] < 0.35


def test_fmpa3_small_signal_shrink_leaves_small_motion_alone_and_is_never_worse_than_flat():
    """The shrink (small_signal_m_s2 = 0.1) on heave and on the rotation's push, ideal loop, gate
    off: a 0.1 mrad, 4 Hz vehicle pitch (push 0.028 m/s^2) barely moves the tray (measured 0.1
    against 0.6 mrad of tilt); a 3 mrad, 1.5 Hz pitch is still answered (0.47x the flat tray,
    0.22x without the shrink); and, because it takes small motion away rather than low-passing
    it, no pitch of 0.1-1 mrad at 1-4 Hz is made worse than the flat tray (the largest ratio
    measured, 0.91, is the smallest, fastest one: left nearly alone). The gate is off here: with
    it, 1 mrad at 4-6 Hz is 1.01-1.03x with or without the shrink (the gate's low band)."""
    tilt_plain, _ = _pitch_response(1.0, 4.0, 1e-4, quiet_gate_hz=0.0)
    tilt_shrunk, _ = _pitch_response(1.0, 4.0, 1e-4, quiet_gate_hz=0.0, small_signal_m_s2=0.1)
    assert tilt_shrunk < 0.3 * tilt_plain, (tilt_shrunk, tilt_plain)
    _, ratio = _pitch_response(1.0, 1.5, 3e-3, quiet_gate_hz=0.0, small_signal_m_s2=0.1)
    assert ratio < 0.6, ratio
    from firmware_py.planners.fmpa3 import Fmpa3Params
    for scale in sorted({0.1, Fmpa3Params().small_signal_m_s2}):   # and the default's (0.15)
        for amplitude in (1e-4, 3e-4, 1e-3):
            for frequency in (1.0, 2.5, 4.0):
                _, ratio = _pitch_response(1.0, frequency, amplitude, quiet_gate_hz=0.0, small_signal_m_s2=scale)
                assert ratio < 1.0, (scale, amplitude, frequency, ratio)


def _shock_behind_a_shut_gate(from_omega1: bool):
    """The 3DOF-FMPA in an ideal loop, its quiet gate shut by a steady 8 Hz heave, meets a
    sill-like pitch pulse (10 mrad, 0.2 s) whose alpha1 lost 40 ms in the middle, as the
    estimator's re-initialisation at 0 does: (largest tilt after the pulse began, largest tilt
    from 0.8 s after it) [rad]."""
    from firmware_py.planners.base import VehicleInput
    from firmware_py.planners.fmpa3 import Fmpa3Params, Fmpa3Planner

    model, dt = ObjectParams(), 0.005
    planner = Fmpa3Planner(Fmpa3Params(quiet_alpha1_from_omega1=from_omega1), model)
    planner.reset(dt)
    q, qd = np.zeros(3), np.zeros(3)
    t = np.arange(int(4.0 / dt)) * dt
    theta1 = np.where((t > 1.0) & (t < 1.2), 0.01 * np.sin(math.pi * (t - 1.0) / 0.2) ** 2, 0.0)
    omega1 = np.gradient(theta1, dt)
    alpha1 = np.gradient(omega1, dt)
    alpha1[(t > 1.1) & (t < 1.14)] = 0.0
    tilt = []
    for k, tk in enumerate(t):
        f = (model.g * math.sin(theta1[k]), model.g + (math.sin(2 * math.pi * 8.0 * tk) if tk > 0.3 else 0.0))
        acc = planner.step(VehicleInput(tk, np.array(f), omega1[k], alpha1[k]),
                           PlanarMotion(q.copy(), qd.copy(), np.zeros(3)))
        q, qd = q + qd * dt + 0.5 * acc * dt * dt, qd + acc * dt
        tilt.append(q[2])
        if tk > 0.9:
            assert planner.quiet.open == 0.0
    tilt = np.abs(np.array(tilt))
    return tilt[t > 1.0].max(), tilt[t > 2.0].max()


def test_fmpa3_quiet_gate_takes_alpha1s_low_band_from_the_pitch_rate():
    """quiet_alpha1_from_omega1 (the default): behind a shut gate, alpha1's low band is the
    derivative of omega1's, so a pulse whose alpha1 lost a stretch leaves no false push: 0.8 s
    after it the tray is back within 0.1 mrad (measured), where the low-pass of alpha1 itself
    still holds 1.7 mrad. The pulse itself is answered alike (2.4 against 2.2 mrad)."""
    peak_on, after_on = _shock_behind_a_shut_gate(True)
    peak_off, after_off = _shock_behind_a_shut_gate(False)
    assert after_off > 1e-3 and after_on < 0.2 * after_off, (after_on, after_off)
    assert 0.5 * peak_off < peak_on < 2.0 * peak_off, (peak_on, peak_off)


def test_fmpa3_small_signal_shrink_off_and_bad_keys():
    from firmware_py.planners.fmpa3 import Fmpa3Params, Fmpa3Planner

    planner = Fmpa3Planner(Fmpa3Params(small_signal_m_s2=0.0))
    planner.reset(0.005)
    assert planner.small is None
    for key, bad in (("small_signal_m_s2", -0.1), ("small_signal_m_s2", float("nan")),
                     ("small_signal_baseline_hz", 0.0), ("quiet_alpha1_from_omega1", 1)):
        with pytest.raises(ValueError, match=f"planner.fmpa3.{key}"):
            Fmpa3Params(**{key: bad})


def test_fmpa3_push_feedforward_leaves_level_driving_alone_and_helps_the_wave(runs):
    """No pitch, no push: horizontal is bit for bit the same without the channel. The wave's pitch
    steps are won partly by it (ideal: 0.021 with, 0.030 without)."""
    from tools.config import config_from_dict
    off = config_from_dict({"planner": {"fmpa3": {"push_feedforward": 0.0}}})
    plain = simulate(load_scenario("horizontal", CFG.scenario), "fmpa3", off)
    np.testing.assert_array_equal(runs[("horizontal", "fmpa3")].platform.q, plain.platform.q)
    wave_off = simulate(load_scenario("wave", CFG.scenario), "fmpa3", off).metrics["mu_peak"]
    assert runs[("wave", "fmpa3")].metrics["mu_peak"] < 0.85 * wave_off


# ---- the pendulum's plain-float translation command against its two-element array form ----

from hypothesis import given, settings, strategies as st  # noqa: E402

from firmware_py.planners.pendulum import PendulumParams, PendulumPlanner  # noqa: E402

_v = st.floats(-2.0, 2.0, allow_nan=False)


@settings(derandomize=True, max_examples=80, deadline=None)
@given(beta=st.tuples(_v, _v, _v), q=st.tuples(_v, _v, _v), qd=st.tuples(_v, _v, _v),
       extra=st.tuples(_v, _v, _v, _v, _v, _v))
def test_pendulum_translation_command_is_the_array_form_bit_for_bit(beta, q, qd, extra):
    """translation_command (plain floats per axis) gives the bits of ref'' + w^2 (ref - q) +
    2 w (ref' - q') on numpy arrays, with the bob from bob() (arrays of bob_floats())."""
    planner = PendulumPlanner(PendulumParams(), ObjectParams())
    planner.reset(0.005)
    planner.pendulum.beta, planner.pendulum.beta_d, planner.pendulum.beta_dd = beta
    state = PlanarMotion(np.array(q), np.array(qd), np.zeros(3))
    extra_pos, extra_vel, extra_acc = extra[0:2], extra[2:4], extra[4:6]
    got = planner.translation_command(state, extra_acc=extra_acc, extra_pos=extra_pos, extra_vel=extra_vel)
    pos, vel, acc = planner.pendulum.bob()
    assert all(np.array_equal(a, np.array(b)) for a, b in zip((pos, vel, acc), planner.pendulum.bob_floats()))
    w = 2.0 * math.pi * planner.params.tracking_hz
    expected = (acc + np.asarray(extra_acc)) + w * w * (pos + np.asarray(extra_pos) - state.q[:2]) \
        + 2.0 * w * (vel + np.asarray(extra_vel) - state.qd[:2])
    assert np.array_equal(got, expected)
