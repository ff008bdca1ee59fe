"""The 6-DOF MPC (mpc3d): its contact linearisation against model3d, its reduction to the planar
MPC on planar input, its limits under a violent input, a short ideal turn, its configuration."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from firmware_py.kinematics import StewartGeometry, inverse_kinematics
from firmware_py.model3d import Motion6, Object3DParams, contact_outputs3_fn, contact_vehicle3
from firmware_py.planners.mpc import MpcParams, MpcPlanner, contact_linear
from firmware_py.planners3d import Mpc3DParams, Mpc3DPlanner, VehicleInput3D, make_planner3d
from firmware_py.planners3d.mpc3d import contact_linear3
from firmware_py.platform import PlatformLimiter
from firmware_py.platform3d import LegChecker3D, Platform3DLimiter, Platform3DLimits
from hil.scenarios3d import load_scenario3d
from hil.vehicle import HorizontalScenario
from tools.config import Config, ConfigError, config_from_dict, load_config
from tools.simulate import vehicle_inputs
from tools.simulate3d import Simulation3DSettings, planner3d_from_config, planner3d_name, run_simulation3d

CFG = load_config()
DT = CFG.simulation.dt_s


def _knots(seed: int, k: int = 6):
    rng = np.random.default_rng(seed)
    veh = np.concatenate((rng.normal(0, 3, (3, k)) + [[0.0], [0.0], [9.81]],
                          rng.normal(0, 0.5, (3, k)), rng.normal(0, 2, (3, k))))
    q = rng.normal(0, [0.02, 0.02, 0.02, 0.2, 0.2], (k, 5))
    qd = rng.normal(0, [0.2, 0.2, 0.2, 1.0, 1.0], (k, 5))
    qdd = rng.normal(0, [3, 3, 3, 10, 10], (k, 5))
    return veh, q, qd, qdd


def _model3d(p, veh, q, qd, qdd, yaw):
    """The independent array form, contact_vehicle3, at the knots: (5, k)."""
    def six(a, first=0.0):
        out = np.zeros((a.shape[0], 6))
        out[:, :5] = a
        out[:, 5] = first
        return out
    c = contact_vehicle3(veh[0:3].T, veh[3:6].T, veh[6:9].T, np.zeros(3), Motion6(six(q, yaw), six(qd), six(qdd)), p)
    return np.stack([c.f_tx, c.f_ty, c.f_n, c.m_x, c.m_y])


@pytest.mark.parametrize("seed", range(6))
def test_contact_linear3_matches_model3d_and_its_finite_differences(seed):
    """contact_linear3's values equal model3d's array vehicle form (contact_vehicle3, an
    independent implementation), with the yaw it is given; its Jacobian equals central
    differences of that form."""
    p = Object3DParams(b_x=0.12, dz=0.06)
    veh, q, qd, qdd = _knots(seed)
    yaw = 0.05 * (seed - 2)
    vals, jac = contact_linear3(p, veh, q, qd, qdd, yaw)
    np.testing.assert_allclose(vals, _model3d(p, veh, q, qd, qdd, yaw), rtol=1e-11, atol=1e-11)
    assert contact_linear3(p, veh, q, qd, qdd, yaw, jacobian=False)[1] is None
    np.testing.assert_allclose(contact_linear3(p, veh, q, qd, qdd, yaw, jacobian=False)[0], vals, rtol=1e-12, atol=1e-12)
    h = 1e-6
    for der in range(3):
        for axis in range(5):
            plus = [q.copy(), qd.copy(), qdd.copy()]
            minus = [q.copy(), qd.copy(), qdd.copy()]
            plus[der][:, axis] += h
            minus[der][:, axis] -= h
            fd = (_model3d(p, veh, *plus, yaw) - _model3d(p, veh, *minus, yaw)) / (2 * h)
            np.testing.assert_allclose(jac[:, :, der, axis], fd, rtol=1e-5, atol=1e-6,
                                       err_msg=f"derivative {der} of axis {axis}")


def test_contact_outputs3_fn_is_the_array_vehicle_form():
    p = Object3DParams()
    veh, q, qd, qdd = _knots(11, 7)
    six = [np.concatenate((a.T, np.full((1, a.shape[0]), v))) for a, v in ((q, 0.1), (qd, -0.2), (qdd, 0.7))]
    out = contact_outputs3_fn(p)(veh[0:3], veh[3:6], veh[6:9], *six)
    c = contact_vehicle3(veh[0:3].T, veh[3:6].T, veh[6:9].T, np.zeros(3), Motion6(*(a.T for a in six)), p)
    for got, want in zip(out, (c.f_tx, c.f_ty, c.f_n, c.m_x, c.m_y, c.m_z)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_contact_linear3_reduces_to_the_planar_jacobian_in_the_plane():
    """For planar motion (f_x = 0, pitch only, x = ry = 0) the (f_ty, f_n, m_x) rows over
    (y, z, rx) are the planar analytic contact_linear's (f_t, f_n, m_r) over (y, z, theta), and
    nothing planar moves f_tx or m_y."""
    p3 = Object3DParams()
    p2 = p3.planar()
    veh, q, qd, qdd = _knots(3)
    veh[[0, 4, 5, 7, 8]] = 0.0
    for a in (q, qd, qdd):
        a[:, [0, 4]] = 0.0
    vals3, jac3 = contact_linear3(p3, veh, q, qd, qdd)
    vals2, jac2 = contact_linear(p2, veh[1], veh[2], veh[3], veh[6], q[:, 1:4], qd[:, 1:4], qdd[:, 1:4])
    np.testing.assert_allclose(vals3[[1, 2, 3]], vals2, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(jac3[[1, 2, 3]][:, :, :, 1:4], jac2, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vals3[[0, 4]], 0.0, atol=1e-12)
    np.testing.assert_allclose(jac3[[0, 4]][:, :, :, 1:4], 0.0, atol=1e-6)


def test_mpc3d_reduces_to_the_planar_mpc_on_planar_input():
    """The planar horizontal scenario's input in 6-DOF form: x2'' and ry2'' stay 0 and y2'', z2'',
    rx2'' are the planar MPC's (same blocks, legs and tolerances; converged solves), step by step
    from the same states."""
    n = 400                                            # rest, then the onset at 1 s
    t = DT * np.arange(n)
    series = vehicle_inputs(HorizontalScenario(CFG.scenario.horizontal).sample(t), t, CFG)
    base = MpcParams(eps=1e-7, max_iter=20000)
    planar = MpcPlanner(base)
    params3 = Mpc3DParams(block_steps=base.block_steps, leg_knots=base.leg_knots, eps=1e-7, max_iter=20000,
                          friction_faces=8)
    mpc3 = Mpc3DPlanner(params3, Object3DParams.from_planar(planar.model))
    limiter = PlatformLimiter(CFG.platform.limits, None, True)
    planar.reset(DT)
    mpc3.reset(DT)
    a2, a3 = [], []
    for k in range(n):
        u = series.at(k)
        state = limiter.state
        cmd2 = planar.step(u, state)
        u3 = VehicleInput3D(u.t_s, np.array([0.0, *u.f_vehicle]), np.array([u.omega1_rad_s, 0.0, 0.0]),
                            np.array([u.alpha1_rad_s2, 0.0, 0.0]))
        cmd3 = mpc3.step(u3, Motion6.from_planar(state.q, state.qd, state.qdd))
        a2.append(cmd2)
        a3.append(cmd3)
        limiter.step(cmd2, DT)
    a2, a3 = np.array(a2), np.array(a3)
    assert np.max(np.abs(a2)) > 1.0                     # the onset was planned for
    np.testing.assert_allclose(a3[:, [0, 4, 5]], 0.0, atol=1e-6)
    np.testing.assert_allclose(a3[:, 1:4], a2, atol=2e-3 * np.max(np.abs(a2)))
    assert planar.fallbacks == mpc3.fallbacks == 0


def _violent_inputs(n: int, seed: int = 4):
    """A 3-D input far beyond any scenario: sideways and fore-aft forces of +-8 m/s^2 switching
    every 0.2-0.5 s, roll and pitch rates of 1 rad/s."""
    rng = np.random.default_rng(seed)
    out, k = [], 0
    while len(out) < n:
        f = np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), 9.81 + rng.uniform(-3, 3)])
        w = rng.uniform(-1, 1, 3) * [1, 1, 0.3]
        a = rng.uniform(-8, 8, 3) * [1, 1, 0.3]
        for _ in range(int(rng.integers(40, 100))):
            out.append(VehicleInput3D(k * DT, f, w, a))
            k += 1
    return out[:n]


def test_violent_input_keeps_the_limits_and_the_plans_within_them():
    """Closed loop with the 6-DOF limiter (as in the firmware) under a violent input that drives
    the tilt against a 10 degree cone: the QP's own rows keep each command's next pose within
    the cone's octagon (at most 1/cos(pi/8) of tilt_max on its corners, which the limiter then
    clips) and its legs in range, the limiter hardly ever has to intervene for the legs or the
    translation, few solves fail, and the applied motion keeps every limit."""
    limits = Platform3DLimits(tilt_max_rad=math.radians(10.0), stroke_max_m=0.03)
    geom = StewartGeometry.default()
    # the quiet gate off: the whole violent input reaches the QP
    planner = Mpc3DPlanner(Mpc3DParams(quiet_gate_hz=0.0), Object3DParams(), limits, geom)
    limiter = Platform3DLimiter(limits, LegChecker3D(geom, 0.5, limits.leg_margin_m))
    planner.reset(DT)
    limiter.reset()
    n = 1200
    planned_tilt, tilt, legs, planned_legs, moved = [], [], [], [], 0
    for u in _violent_inputs(n):
        state = limiter.state
        fallbacks = planner.fallbacks
        cmd = planner.step(u, state)
        if planner.fallbacks == fallbacks:
            q_next = state.q + state.qd * DT + 0.5 * cmd * DT * DT
            planned_tilt.append(math.hypot(q_next[3], q_next[4]))
            planned_legs.append(inverse_kinematics(geom, q_next + [0, 0, geom.h0_m, 0, 0, 0]))
        row = limiter.step(cmd, DT)
        moved += bool(np.max(np.abs(row.qdd[:3] - cmd[:3])) > 1e-3)
        tilt.append(math.hypot(row.q[3], row.q[4]))
        legs.append(inverse_kinematics(geom, row.q + [0, 0, geom.h0_m, 0, 0, 0]))
    tilt, legs, planned_legs = np.array(tilt), np.array(legs), np.array(planned_legs)
    # the limiter brakes the tilt's radial part and lets it slide along the cone's edge; a few
    # such states cannot be stopped within the QP's per-axis box at its knots (measured 9 of
    # 1200 steps): the QP is infeasible there and the fallback brakes for the step
    assert planner.fallbacks <= 0.02 * n, planner.fallbacks
    assert np.max(tilt) > 0.95 * limits.tilt_max_rad          # the input drove the tilt to the edge
    assert max(planned_tilt) <= limits.tilt_max_rad / math.cos(math.pi / 8) + 1e-4
    margin = limits.leg_margin_m
    assert planned_legs.min() >= geom.leg_min_m + margin - 5e-4
    assert planned_legs.max() <= geom.leg_max_m - margin + 5e-4
    assert limiter.leg_interventions <= 0.01 * n, limiter.leg_interventions     # measured 3
    assert moved <= 0.15 * n, moved          # measured 110 of 1200 (the fallbacks' steps among them)
    assert np.max(tilt) <= limits.tilt_max_rad + 1e-9
    assert legs.min() >= geom.leg_min_m and legs.max() <= geom.leg_max_m


def test_short_ideal_turn_is_well_under_the_flat_tray():
    """Ideal 3-D turn (3.5 s): measured 0.041 (docs/PLANNERS.md) against 0.306 unactuated. The
    solves converge (OSQP's scaling at 2 passes: 9.7 iterations on average, 19 of 710 capped;
    with its default 10 passes 13.1 and 59)."""
    s = Simulation3DSettings()
    scenario = load_scenario3d("turn")
    planner = planner3d_from_config("mpc3d", Config(), s)
    r = run_simulation3d(scenario, planner, s)
    d = planner.diagnostics()
    assert d["mpc_fallbacks"] == 0
    assert d["mpc_inaccurate"] <= 0.05 * d["mpc_solves"], d
    assert d["mpc_iterations_mean"] <= 11.5, d
    flat = run_simulation3d(scenario, make_planner3d("unactuated"), s)
    assert r.metrics["mu_peak"] <= 0.06, r.metrics["mu_peak"]
    assert r.metrics["mu_peak"] <= 0.25 * flat.metrics["mu_peak"]
    assert not r.metrics["limits_exceeded"]
    assert r.planner.fallbacks == 0
    tail = r.t_s > r.t_s[-1] - 0.5                      # the yaw is held
    assert np.max(np.abs(r.platform.q[:, 5])) < 1e-9
    assert r.platform.q[tail].shape[0] > 0


def test_mpc_runs_as_mpc3d_on_3d_scenarios():
    from firmware_py.app import FirmwareParams
    from hil.harness import firmware_config3d
    assert planner3d_name("mpc") == "mpc3d"
    name, cfg = firmware_config3d("mpc", Config())
    assert name == "mpc3d" and cfg.firmware.planner == "mpc3d" and cfg.firmware.is_3d
    assert FirmwareParams(planner="mpc3d").is_3d
    assert isinstance(make_planner3d("mpc3d"), Mpc3DPlanner)


def test_mpc3d_parameters_from_config_and_bad_values_named():
    cfg = config_from_dict({"planner": {"mpc3d": {"weight_friction": 50.0, "friction_faces": 12,
                                                  "weight_rate": [1, 1, 1, 2, 2]}}})
    assert cfg.planner.mpc3d.weight_friction == 50.0 and cfg.planner.mpc3d.weight_rate == (1, 1, 1, 2, 2)
    planner = planner3d_from_config("mpc3d", cfg)
    planner.reset(DT)
    assert planner.n_u == 5 * len(cfg.planner.mpc3d.block_steps)
    assert planner.rows["fric_11"].stop - planner.rows["fric_0"].start == 12 * planner.nb
    for table, key in (({"weight_rate": [1.0, 1.0, 1.0]}, "planner.mpc3d.weight_rate"),
                       ({"friction_faces": 5}, "planner.mpc3d.friction_faces"),
                       ({"yaw_hold_hz": 0.0}, "planner.mpc3d.yaw_hold_hz"),
                       ({"block_steps": [3]}, "planner.mpc3d.block_steps"),
                       ({"no_such_key": 1}, "no_such_key")):
        with pytest.raises(ConfigError, match=key):
            config_from_dict({"planner": {"mpc3d": table}})
    # the planar section keeps its own three axes
    with pytest.raises(ConfigError, match="planner.mpc.weight_rate"):
        config_from_dict({"planner": {"mpc": {"weight_rate": [1, 1, 1, 1, 1]}}})
    assert replace(Mpc3DParams(), eps=1e-4).eps == 1e-4


def test_hil_turn_entry_runs_mpc_as_mpc3d_in_the_6dof_firmware():
    """``aac hil --scenario turn --planner mpc``'s run, cut to the turn's entry (1.6 s, seed 3):
    the 6-DOF firmware runs mpc3d, without faults or planner errors, and compensates (the flat
    tray's mu on this window is ~0.3)."""
    import dataclasses

    from hil.harness import run_hil
    cfg = Config()
    cfg = dataclasses.replace(cfg, hil=dataclasses.replace(cfg.hil, duration_s=1.6))
    scenario = load_scenario3d("turn", cfg.scenario.scenarios3d(), cfg.scenario)
    result = run_hil(scenario, "mpc", cfg, seed=3)
    print("HIL turn entry, mpc3d:", result.planner_name, result.metrics["mu_peak"])
    assert result.planner_name == "mpc3d"
    assert result.firmware_counters["faults"] == 0 and result.firmware_counters["planner_errors"] == 0
    assert result.metrics["mu_peak"] < 0.1


def test_object_rows_predict_the_outputs_change_with_the_plan():
    """The object's rows (the Jacobian through the blocked model's maps, _object_rows) predict
    how the outputs at the force knots move when the plan's blocks move: out(U + dU) - out(U)
    = A_out dU to first order (the outputs' curvature in the tilt angles only)."""
    planner = Mpc3DPlanner(Mpc3DParams(quiet_gate_hz=0.0))
    limiter = Platform3DLimiter(planner.limits, LegChecker3D(planner.geometry, 0.5, planner.limits.leg_margin_m))
    planner.reset(DT)
    limiter.reset()
    for u in _violent_inputs(60, seed=2):
        veh_input = u
        limiter.step(planner.step(u, limiter.state), DT)
    veh, _ = planner._predict_vehicle(veh_input)
    X = planner.x_axes

    def outputs(U, jacobian=False):
        knots = [F_x @ X.T + F_u @ U.T for F_x, F_u in ((planner.Fq_x, planner.Fq_u), (planner.Fqd_x, planner.Fqd_u),
                                                        (planner.Fqdd_x, planner.Fqdd_u))]
        return contact_linear3(planner.model, veh, *knots, planner._yaw, jacobian=jacobian)

    U = planner.U.copy()
    vals, jac = outputs(U, jacobian=True)
    rows = planner._object_rows(jac)
    assert rows.shape == (5, planner.nb, planner.n_u)
    rng = np.random.default_rng(5)
    for scale in (1e-3, 1e-2):
        dU = scale * rng.normal(size=U.shape) * planner._qdd_max[:, None]
        moved = outputs(U + dU)[0] - vals
        np.testing.assert_allclose(rows @ dU.reshape(-1), moved, rtol=2e-2, atol=1e-6 + 1e-3 * np.abs(moved).max())


def test_mpc3d_spreads_a_refresh_over_two_steps():
    """SPREAD_REFRESH: the step that linearises the object (its Jacobian) does not refactorise
    OSQP; the next step installs those very rows and refactorises (P and A); a leg refresh due on
    the linearising step waits for the next. The planar MPC does both in one step."""
    assert Mpc3DPlanner.SPREAD_REFRESH and not MpcPlanner.SPREAD_REFRESH
    planner = Mpc3DPlanner(Mpc3DParams(quiet_gate_hz=0.0))
    limiter = Platform3DLimiter(planner.limits, LegChecker3D(planner.geometry, 0.5, planner.limits.leg_margin_m))
    planner.reset(DT)
    limiter.reset()
    log = []
    contact, solve = planner._contact, planner._solve

    def spy_contact(veh, q, qd, qdd, jacobian):
        log[-1]["linearised"] = jacobian
        return contact(veh, q, qd, qdd, jacobian)

    def spy_solve(matrices_changed, state, p_changed=True):
        log[-1].update(matrices=matrices_changed, p=p_changed, A_out=planner.A_out)
        return solve(matrices_changed, state, p_changed)

    planner._contact, planner._solve = spy_contact, spy_solve
    for u in _violent_inputs(300, seed=3):
        log.append({"fallbacks": planner.fallbacks, "pending": None})
        limiter.step(planner.step(u, limiter.state), DT)
        log[-1]["pending"] = planner._A_out_pending
    assert planner.fallbacks == 0
    linearising = [k for k, e in enumerate(log[:-1]) if e["linearised"] and k > 0]
    assert len(linearising) >= 20, len(linearising)             # the input keeps moving the point
    for k in linearising:
        assert not log[k]["matrices"], k                        # no refactorisation on that step
        assert log[k]["pending"] is not None
        nxt = log[k + 1]
        assert not nxt["linearised"] and nxt["matrices"] and nxt["p"], k
        assert nxt["A_out"] is log[k]["pending"]                # the rows linearised the step before
