"""The mpc planner: its linearisation, its QP's constraints, warm start, fallback, frequency
separation and do-no-harm on seeded floor cases (seeds here are not the tuning seeds 100..120)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.kinematics import inverse_kinematics, planar_to_pose6
from firmware_py.model import ObjectParams, PlanarMotion, contact_vehicle
from firmware_py.planners import make_planner
from firmware_py.planners.base import VehicleInput
from firmware_py.planners.mpc import AXES, BlockedModel, MpcParams, MpcPlanner, contact_linear
from firmware_py.platform import PlatformLimiter
from hil.vehicle import HorizontalScenario, load_scenario
from tools.config import ConfigError, config_from_dict, load_config
from tools.simulate import run_simulation, simulate, vehicle_inputs

CFG = load_config()
DT = CFG.simulation.dt_s


def _finite(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_contact_linearisation_matches_model_and_finite_differences(seed):
    """contact_linear's values equal the array vehicle form; its Jacobian equals central
    differences of the vehicle form (an independent implementation)."""
    p = ObjectParams()
    rng = np.random.default_rng(seed)
    k = 5
    f_y, f_z = rng.normal(0, 3, k), 9.81 + rng.normal(0, 1, k)
    w, a = rng.normal(0, 0.5, k), rng.normal(0, 2, k)
    q = rng.normal(0, [0.02, 0.02, 0.2], (k, 3))
    qd = rng.normal(0, [0.2, 0.2, 1.0], (k, 3))
    qdd = rng.normal(0, [3, 3, 10], (k, 3))
    vals, jac = contact_linear(p, f_y, f_z, w, a, q, qd, qdd)

    def model(q_, qd_, qdd_):
        c = contact_vehicle(np.stack([f_y, f_z], -1), w, a, (0.0, 0.0), PlanarMotion(q_, qd_, qdd_), p)
        return np.stack([c.f_t, c.f_n, c.m_r])

    np.testing.assert_allclose(vals, model(q, qd, qdd), rtol=1e-12, atol=1e-12)
    h = 1e-6
    for der in range(3):
        for axis in range(3):
            args_p = [q.copy(), qd.copy(), qdd.copy()]
            args_m = [q.copy(), qd.copy(), qdd.copy()]
            args_p[der][:, axis] += h
            args_m[der][:, axis] -= h
            fd = (model(*args_p) - model(*args_m)) / (2 * h)
            np.testing.assert_allclose(jac[:, :, der, axis], fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("delay, bandwidth", [(0, None), (2, None), (0, 3.0), (3, 2.5)])
def test_blocked_model_maps_match_step_by_step_simulation(delay, bandwidth):
    """The knot maps (built once) equal a direct simulation of the same model."""
    bm = BlockedModel(DT, (1, 2, 3, 5), delay, bandwidth, 0.7)
    rng = np.random.default_rng(7)
    x0 = rng.normal(size=bm.nx)
    U = rng.normal(size=bm.n_blocks)
    (mqx, mqu), (mvx, mvu), (max_, mau) = bm.maps(np.arange(bm.n_steps))
    x = x0.copy()
    w = 2 * math.pi * (bandwidth or 1.0)
    for n in range(bm.n_steps):
        u = U[bm.block_of_step[n]]
        if bandwidth is None:
            q, v = x[0], x[1]
            acc = (x[2] if delay else u)
        else:
            q, v = x[2], x[3]
            acc = w * w * (x[0] - x[2]) - 2 * 0.7 * w * x[3]
        assert mqx[n] @ x0 + mqu[n] @ U == pytest.approx(q, abs=1e-12)
        assert mvx[n] @ x0 + mvu[n] @ U == pytest.approx(v, abs=1e-12)
        assert max_[n] @ x0 + mau[n] @ U == pytest.approx(acc, abs=1e-9)
        x = bm.advance(x, u)
    if bandwidth is None and delay == 0:   # the delay-free double integrator, exactly
        q_end = x0[0] + x0[1] * bm.n_steps * DT
        for n in range(bm.n_steps):
            rest = (bm.n_steps - n - 1) * DT
            q_end += U[bm.block_of_step[n]] * (0.5 * DT * DT + DT * rest)
        assert x[0] == pytest.approx(q_end, abs=1e-12)


def _plan_states(planner: MpcPlanner):
    """The plan's predicted (q, qd) at the state knots, per axis: (ks, na) each."""
    X, U = planner.x_axes, planner.U
    return planner.Sq_x @ X.T + planner.Sq_u @ U.T, planner.Sqd_x @ X.T + planner.Sqd_u @ U.T


class _CheckedMpc(MpcPlanner):
    """Records, every step, the worst violation of the limits by the plan's own prediction
    (tilt, rates, stroke; the legs read back through the nonlinear inverse kinematics)."""

    def reset(self, dt_s):
        super().reset(dt_s)
        self.worst = {"q": 0.0, "qd": 0.0, "leg": 0.0, "leg_rate": 0.0}

    def step(self, u, state):
        cmd = super().step(u, state)
        q, qd = _plan_states(self)
        lim = self.limits
        self.worst["q"] = max(self.worst["q"], float(np.max(np.abs(q) - lim.q_max)))
        self.worst["qd"] = max(self.worst["qd"], float(np.max(np.abs(qd) - lim.qd_max)))
        legs = inverse_kinematics(self.geometry, planar_to_pose6(q[:, 0], q[:, 1], q[:, 2], self.geometry.h0_m))
        g = self.geometry
        self.worst["leg"] = max(self.worst["leg"], float(np.max(np.maximum(g.leg_min_m - legs, legs - g.leg_max_m))))
        from firmware_py.kinematics import jacobian
        J = jacobian(self.geometry, planar_to_pose6(q[:, 0], q[:, 1], q[:, 2], self.geometry.h0_m))[:, :, 1:4]
        rates = np.einsum("kij,kj->ki", J, qd)
        self.worst["leg_rate"] = max(self.worst["leg_rate"], float(np.max(np.abs(rates)) - self.leg_rate_max_m_s))
        return cmd


@pytest.fixture(scope="module")
def horizontal_run():
    planner = _CheckedMpc(CFG.planner.mpc, CFG.model_params(), CFG.cost, CFG.platform.limits, CFG.geometry(),
                          CFG.platform.leg_rate_max_m_s)
    return run_simulation(HorizontalScenario(CFG.scenario.horizontal), planner, CFG)


def test_plans_respect_the_limits_on_horizontal(horizontal_run):
    """Over the whole run every plan keeps tilt, stroke, rates and legs (read back through the
    nonlinear kinematics) within the limits, to a small tolerance (linearisation, soft rows)."""
    worst = horizontal_run.planner.worst
    assert worst["q"] <= 2e-3, worst
    assert worst["qd"] <= 2e-2, worst
    assert worst["leg"] <= 0.0, worst
    assert worst["leg_rate"] <= 2e-2, worst
    r = horizontal_run
    lim = CFG.platform.limits
    assert not r.metrics["limits_exceeded"]
    assert np.max(np.abs(r.platform.q[:, 2])) <= lim.theta2_max_rad + 1e-12
    assert np.max(np.abs(r.platform.qd[:, 2])) <= lim.theta2_rate_max_rad_s + 1e-12
    assert r.planner.fallbacks == 0


def test_mpc_horizontal_figure_and_settles(horizontal_run):
    """Ideal horizontal: at most the 1-DOF bound (0.035; the default's rate weights trade the ideal
    0.017 of lighter damping for 4x less in the HIL, docs/PLANNERS.md), and back at rest at the end."""
    r = horizontal_run
    assert r.metrics["mu_peak"] <= 0.036, r.metrics["mu_peak"]
    tail = r.t_s > r.t_s[-1] - 1.0
    assert np.max(np.abs(r.platform.q[tail, 2])) < math.radians(1.0)
    assert np.max(np.abs(r.platform.q[tail, :2])) < 0.005


def _inputs(case, n):
    t = DT * np.arange(n)
    return vehicle_inputs(case.sample(t), t, CFG)


def _run_closed_loop(planner, series, n, perturb=None):
    limiter = PlatformLimiter(CFG.platform.limits, None, planner.translates)
    planner.reset(DT)
    out = []
    for k in range(n):
        if perturb is not None:
            perturb(planner, k)
        cmd = planner.step(series.at(k), limiter.state)
        out.append(limiter.step(cmd, DT).qdd.copy())
    return np.array(out)


def test_warm_start_gives_the_cold_answer():
    """At every tenth step a fresh (cold) solver on the same QP gives the warm solver's command."""
    params = replace(CFG.planner.mpc, eps=1e-7, max_iter=20000)
    series = _inputs(HorizontalScenario(CFG.scenario.horizontal), 300)
    warm = MpcPlanner(params)
    cold = MpcPlanner(params)

    def go_cold(planner, k):
        if k % 10 == 0:
            planner._solver = None
    a = _run_closed_loop(warm, series, 300)       # rest, then the onset at 1 s
    b = _run_closed_loop(cold, series, 300, go_cold)
    np.testing.assert_allclose(a, b, atol=2e-3 * np.max(np.abs(a)))
    assert warm.fallbacks == cold.fallbacks == 0


@pytest.mark.parametrize("layer", ["wrapper", "extension"])
def test_solver_failure_brakes_and_is_counted(layer):
    """A solver that fails (exception, infeasible) makes the planner brake the tray and count it;
    the next step sets the solver up afresh and plans again. Both call paths: OSQP's Python
    wrapper and its extension object (which the planner calls directly when it has the methods)."""
    planner = MpcPlanner()
    planner.reset(DT)
    u = VehicleInput(0.0, np.array([2.0, 9.81]), 0.0, 0.0)
    state = PlanarMotion(np.array([0.01, 0.0, 0.1]), np.array([0.05, -0.02, 0.3]), np.zeros(3))
    planner.step(u, state)
    assert planner._ext is not None      # OSQP 1.x: the fast path is the one in use

    class Broken:
        def update(self, **kw):
            pass

        def update_data_vec(self, **kw):
            pass

        def update_data_mat(self, **kw):
            pass

        def solve(self, raise_error=False):
            raise RuntimeError("solver crashed")
    if layer == "wrapper":
        planner._solver, planner._ext = Broken(), None
    else:
        planner._ext = Broken()
    cmd = planner.step(u, state)
    np.testing.assert_allclose(cmd, -state.qd / planner.params.brake_time_s)
    assert planner.fallbacks == 1
    cmd2 = planner.step(u, state)
    assert planner.fallbacks == 1 and np.all(np.isfinite(cmd2))
    assert planner.diagnostics()["mpc_fallbacks"] == 1


def _tilt_at(r, f_hz, after_s):
    steady = r.t_s > after_s
    basis = np.exp(-2j * math.pi * f_hz * r.t_s[steady])
    return abs(np.mean(r.platform.q[steady, 2] * basis)), abs(np.mean(r.vehicle.q[steady, 2] * basis))


def test_pitch_band_sets_how_much_vibration_is_chased():
    """9 Hz vehicle pitch of 4 mrad (above what 3 Hz drives follow; the generated vibration family
    with a larger amplitude). The pitch band of the prediction is what separates frequencies:
    the tray's tilt at 9 Hz falls as the band is lowered, and at 1 Hz it is a small fraction
    of the vehicle's pitch, with no more friction than the flat tray's."""
    table = {"scenario": {"vibration": {"frequency_hz": 9.0, "amplitude_pitch_rad": 0.004, "spread": 0.0}}}
    tilts = []
    for band in (3.0, 1.0):
        cfg = config_from_dict({**table, "planner": {"mpc": {"pitch_lowpass_hz": band}}})
        case = load_scenario("vibration:7", cfg.scenario)          # seed 7: not a tuning seed
        r = simulate(case, "mpc", cfg)
        tray, vehicle = _tilt_at(r, 9.0, 1.5)
        assert vehicle > 1e-3
        tilts.append(tray / vehicle)
    # measured: 1.72 of the vehicle's pitch at the default 3 Hz band, 0.55 at 1 Hz (0.29 with the
    # earlier, lighter rate weights 0.3; the default stays at 3 Hz: at 1 Hz the wave's pitch is
    # followed too late, see docs/PLANNERS.md)
    assert tilts[1] < 0.5 * tilts[0], tilts
    assert tilts[1] <= 0.6, tilts


_HARMS = pytest.mark.xfail(strict=True, reason="issue 9 open: measured (ideal) mpc 0.084 vs flat 0.063 on "
                           "rough:3, 0.334 vs 0.253 on sill:5; see docs/PLANNERS.md")


@pytest.mark.parametrize("spec", ["accel:6", pytest.param("rough:3", marks=_HARMS)])
def test_do_no_harm_on_generated_cases(spec):
    """Ideal simulation: the mpc planner is never worse than the flat tray on a seeded sample of
    the generated families (seeds not used for tuning: those were 100..120)."""
    case = load_scenario(spec, CFG.scenario)
    mu = simulate(case, "mpc", CFG).metrics["mu_peak"]
    mu_flat = simulate(case, "unactuated", CFG).metrics["mu_peak"]
    assert mu <= mu_flat, (spec, mu, mu_flat)


def test_mpc_params_from_config_and_bad_values_named():
    cfg = config_from_dict({"planner": {"mpc": {"weight_friction": 50.0, "block_steps": [1, 2, 4, 8]}}})
    assert cfg.planner.mpc.weight_friction == 50.0 and cfg.planner.mpc.block_steps == (1, 2, 4, 8)
    planner = make_planner("mpc", cfg.planner)
    planner.reset(DT)
    assert planner.bm.n_steps == 15 and planner.n_u == len(AXES) * 4
    for table, key in (({"block_steps": [1]}, "block_steps"), ({"weight_jerk": [1.0, -1.0, 0.0]}, "weight_jerk"),
                       ({"friction_share": 1.5}, "friction_share"), ({"max_iter": 0}, "max_iter"),
                       ({"no_such_key": 1}, "no_such_key")):
        with pytest.raises(ConfigError, match=key):
            config_from_dict({"planner": {"mpc": table}})
