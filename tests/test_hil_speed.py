"""The HIL's faster paths give the same answers as the slow ones: the lockstep bus against
python-can's virtual bus, the drives' exact step against RK4, the single-pose rotation term
against the batched one, the plant's warm start against a cold start."""
from __future__ import annotations

import dataclasses

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import kinematics as kin
from firmware_py.model import PlanarMotion
from hil.drive_model import DriveModel, DriveModelParams
from hil.harness import HilParams, run_hil
from hil.lockstep_bus import LockstepChannel
from hil.plant import Plant
from hil.vehicle import load_scenario
from tools.config import Config, config_from_dict


def test_lockstep_bus_delivers_independent_copies_in_order():
    link = LockstepChannel("t")
    a, b, c = link.bus(), link.bus(), link.bus()
    for i in range(3):
        a.send(can.Message(arbitration_id=0x180 + i, data=[i, 2, 3], timestamp=0.5 + i, is_extended_id=False))
    got_b = [b.recv(timeout=0) for _ in range(3)]
    assert [m.arbitration_id for m in got_b] == [0x180, 0x181, 0x182]
    assert [m.timestamp for m in got_b] == [0.5, 1.5, 2.5] and all(m.is_rx for m in got_b)
    got_b[0].data[0] = 99                      # a receiver changing its frame changes nobody else's
    assert c.recv(timeout=0).data[0] == 0
    assert a.recv(timeout=0) is None and b.recv(timeout=1.0) is None  # no own frames, no waiting
    b.set_filters([{"can_id": 0x181, "can_mask": 0x7FF}])
    a.send(can.Message(arbitration_id=0x180, data=[1])); a.send(can.Message(arbitration_id=0x181, data=[2]))
    got = [m for m in (b.recv(timeout=0), b.recv(timeout=0)) if m is not None]  # BusABC: a
    assert [m.arbitration_id for m in got] == [0x181]                           # filtered frame ends a timeout=0 recv
    b.shutdown()
    a.send(can.Message(arbitration_id=1, data=[]))  # b is gone from the channel
    assert len(link.buses) == 2
    with pytest.raises(can.CanOperationError):
        b.send(can.Message(arbitration_id=1, data=[]))
    a.shutdown(); c.shutdown()


@settings(derandomize=True, max_examples=50, deadline=None)
@given(ids=st.lists(st.sampled_from([0x080, 0x181, 0x182, 0x701]), max_size=12),
       filtered=st.booleans(), timeouts=st.lists(st.sampled_from([0, 0.0, None]), min_size=14, max_size=14))
def test_lockstep_recv_returns_what_busabc_recv_returns(ids, filtered, timeouts):
    """LockstepBus.recv (no clock reads) against python-can's BusABC.recv on the same queue:
    the same frames and Nones, call by call, with and without filters."""
    link = LockstepChannel("t")
    sender, fast, reference = link.bus(), link.bus(), link.bus()
    if filtered:
        for bus in (fast, reference):
            bus.set_filters([{"can_id": 0x180, "can_mask": 0x780}])  # TPDO1s only
    for i, fid in enumerate(ids):
        sender.send(can.Message(arbitration_id=fid, data=[i], is_extended_id=False))
    for timeout in timeouts:
        if timeout is None and not reference._queue:
            break  # BusABC.recv(None) would wait for ever on an empty queue
        if timeout is None and filtered and not any(m.arbitration_id & 0x780 == 0x180
                                                    for m in reference._queue):
            break  # ... and on a queue of rejected frames
        got, expected = fast.recv(timeout), can.BusABC.recv(reference, timeout)
        assert (got is None) == (expected is None)
        if got is not None:
            assert (got.arbitration_id, bytes(got.data)) == (expected.arbitration_id, bytes(expected.data))
    for bus in (sender, fast, reference):
        bus.shutdown()


def _short_config(**hil):
    return config_from_dict({"hil": {"duration_s": 1.2, "bringup_s": 0.3, **hil},
                             "scenario": {"horizontal": {"t0_s": 0.2}}})


def test_lockstep_and_virtual_bus_give_identical_runs(tmp_path):
    runs = {}
    for kind in ("lockstep", "virtual"):
        cfg = _short_config(bus_interface=kind)
        log = tmp_path / f"{kind}.log"
        r = run_hil(load_scenario("horizontal", cfg.scenario), "fmpa3", cfg, seed=3, bus_log=log)
        runs[kind] = (r.columns(), log.read_bytes(), r.metrics)
    (cols_a, log_a, m_a), (cols_b, log_b, m_b) = runs["lockstep"], runs["virtual"]
    assert log_a == log_b and len(log_a) > 10_000
    for k in cols_a:
        assert np.array_equal(cols_a[k], cols_b[k], equal_nan=True), k
    assert m_a == m_b and m_a["mu_peak"] < 0.1


def _drive_run(integrator, seed, saturate, substep_s=0.001):
    m = DriveModel(DriveModelParams(integrator=integrator, substep_s=substep_s))
    m.reset(np.full(6, 0.39))
    rng = np.random.default_rng(seed)
    target = np.full(6, 0.39)
    out = []
    for k in range(300):
        t = k * 0.005
        m.advance(t)
        step = 0.03 if saturate and 100 <= k < 160 else 0.002
        target = np.clip(target + rng.normal(0.0, step, 6), 0.27, 0.52)
        m.set_target(t, target)
        m.advance(t + 0.0017)                 # an off-grid advance too (a heartbeat)
        out.append(np.r_[m.position, m.velocity, m.acceleration])
    return np.array(out)


def test_exact_drive_step_matches_rk4():
    """Against RK4 at 0.1 ms substeps (the reference): the exact step at 1 ms is within 1e-9 m and
    closer than RK4 at 1 ms (which misses the demand's kinks between substeps)."""
    ref = _drive_run("rk4", 5, False, substep_s=1e-4)
    exact, rk4 = _drive_run("exact", 5, False), _drive_run("rk4", 5, False)
    err_exact, err_rk4 = np.max(np.abs(exact[:, :6] - ref[:, :6])), np.max(np.abs(rk4[:, :6] - ref[:, :6]))
    assert err_exact < 1e-9 and err_exact <= err_rk4
    assert np.max(np.abs(exact[:, 6:12] - ref[:, 6:12])) < 1e-8


def test_exact_drive_step_falls_back_at_the_limits():
    exact, rk4 = _drive_run("exact", 5, True), _drive_run("rk4", 5, True)
    assert np.max(np.abs(exact[:, 6:12])) == pytest.approx(0.5, abs=1e-9)   # v_max reached, held
    assert np.max(np.abs(exact[:, :6] - rk4[:, :6])) < 5e-5


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3), st.lists(st.floats(-5, 5), min_size=3, max_size=3))
def test_single_pose_rotation_term_equals_batched(angles, rates):
    a, w = np.array(angles), np.array(rates)
    single = kin._rotation_second_order(a, w)
    batched = kin._rotation_second_order(a[None], w[None])[0]
    assert np.allclose(single, batched, rtol=0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3), st.lists(st.floats(-5, 5), min_size=3, max_size=3))
def test_stacked_rotation_term_equals_six_separate_products_bit_for_bit(angles, rates):
    """The single-pose path's stacked matmul against the plain formula, product by product."""
    (cx, cy, cz), (sx, sy, sz) = np.cos(angles).tolist(), np.sin(angles).tolist()
    X = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    X1 = np.array([[0.0, 0.0, 0.0], [0.0, -sx, -cx], [0.0, cx, -sx]])
    X2 = -X + np.diag([1.0, 0.0, 0.0])
    Y = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Y1 = np.array([[-sy, 0.0, cy], [0.0, 0.0, 0.0], [-cy, 0.0, -sy]])
    Y2 = -Y + np.diag([0.0, 1.0, 0.0])
    Z = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    Z1 = np.array([[-sz, -cz, 0.0], [cz, -sz, 0.0], [0.0, 0.0, 0.0]])
    Z2 = -Z + np.diag([0.0, 0.0, 1.0])
    wx, wy, wz = rates
    plain = (wx * wx * (Z @ Y @ X2) + wy * wy * (Z @ Y2 @ X) + wz * wz * (Z2 @ Y @ X)
             + 2.0 * wx * wy * (Z @ Y1 @ X1) + 2.0 * wx * wz * (Z1 @ Y @ X1)
             + 2.0 * wy * wz * (Z1 @ Y1 @ X))
    assert np.array_equal(kin._rotation_second_order_single(np.array(angles), rates), plain + 0.0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-10.0, 10.0), st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2))
def test_single_angle_rot2_and_perp_equal_the_batched_forms(angle, v):
    """firmware_py.model's one-angle / one-vector fast paths against the stacked forms."""
    from firmware_py import model

    assert np.array_equal(model.rot2(angle), model.rot2(np.array([angle, 0.3]))[0])
    assert np.array_equal(model.rot2(np.float64(angle)), model.rot2(np.array([[angle]]))[0, 0])
    assert model.rot2(angle).shape == (2, 2) and model.rot2(np.zeros((4, 3))).shape == (4, 3, 2, 2)
    vec = np.array(v)
    assert np.array_equal(model._perp(vec), model._perp(np.stack([vec, vec]))[1])
    assert np.array_equal(model._perp(vec), model.rot2(np.pi / 2).round(12) @ vec)


def test_plant_warm_start_gives_the_cold_start_pose():
    geom = Config().geometry()
    warm, cold = Plant(geom, Config().model_params()), Plant(geom, Config().model_params())
    rng = np.random.default_rng(2)
    pose = kin.neutral_pose(geom)
    for k in range(50):
        pose = pose + np.r_[0.0, 0.001, 0.0005, 0.004, 0.0, 0.0] * np.sin(0.2 * k) + rng.normal(0, 1e-5, 6)
        legs = kin.inverse_kinematics(geom, pose)
        rates = rng.normal(0, 0.01, 6)
        a = warm.pose_from_legs(legs, rates, np.zeros(6), dt_s=0.005)
        cold.pose6 = kin.neutral_pose(geom)
        b = cold.pose_from_legs(legs, rates, np.zeros(6))
        assert np.allclose(a[0], b[0], atol=1e-9) and np.allclose(a[1], b[1], atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.04, 0.04), min_size=3, max_size=3),
       st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3),
       st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6),
       st.lists(st.floats(-5.0, 5.0), min_size=6, max_size=6))
def test_fk_with_ik_hands_the_derivatives_the_ik_at_its_pose(xyz, angles, leg_rates, leg_accs):
    """The plant's shortcut (the FK's last IK/Jacobian reused for the pose derivatives) gives
    bit for bit what computing them afresh at the returned pose gives."""
    geom = Config().geometry()
    truth = kin.neutral_pose(geom) + np.r_[xyz, angles]
    legs = kin.inverse_kinematics(geom, truth)
    pose, ik = kin.forward_kinematics_with_ik(geom, legs, tol_m=1e-10)
    assert np.array_equal(pose, kin.forward_kinematics(geom, legs, tol_m=1e-10))
    for got, fresh in zip(ik, kin._ik_jac(geom, pose)):
        assert np.array_equal(got, fresh)
    reused = kin.pose_derivatives_from_legs(geom, pose, leg_rates, leg_accs, _ik=ik)
    afresh = kin.pose_derivatives_from_legs(geom, pose, leg_rates, leg_accs)
    assert all(np.array_equal(a, b) for a, b in zip(reused, afresh))
    # and the pose is the true one (the lengths pin it down near neutral)
    assert np.allclose(pose, truth, atol=1e-8)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3) | st.sampled_from([0.0, -0.0, 0.35, 0.45]), min_size=6, max_size=6),
       st.floats(-1.0, 0.4), st.floats(0.0, 1.0))
def test_drive_model_clip_equals_np_clip(values, lo, width):
    from hil.drive_model import _clip

    a = np.array(values)
    assert np.array_equal(_clip(a, lo, lo + width), np.clip(a, lo, lo + width))


def test_bad_hil_speed_keys():
    from tools.config import ConfigError

    with pytest.raises(ConfigError, match="bus_interface"):
        config_from_dict({"hil": {"bus_interface": "pcan"}})
    with pytest.raises(ConfigError, match="integrator"):
        config_from_dict({"hil": {"drive": {"integrator": "euler"}}})
    assert dataclasses.replace(HilParams(), bus_interface="virtual").bus_interface == "virtual"


def test_plant_record_solves_the_rows_as_the_step_by_step_pose_does():
    """The plant's record (all rows at once) gives what the per-step solve gives (pose6 read
    every step, Newton from the step before) to the FK tolerance; reading pose6 does not change
    the record."""
    geom, params = Config().geometry(), Config().model_params()
    batch, stepped = Plant(geom, params), Plant(geom, params)
    rng = np.random.default_rng(5)
    pose = kin.neutral_pose(geom)
    poses = []
    for k in range(80):
        qd = np.r_[1e-3, 0.2, 0.1, 0.8, 0.02, -0.03] * np.cos(0.05 * k)
        pose = pose + 0.005 * qd + rng.normal(0, 1e-6, 6)
        legs = kin.inverse_kinematics(geom, pose)
        rates = kin.jacobian(geom, pose) @ qd
        accs = rng.normal(0, 0.5, 6)
        vehicle = PlanarMotion(np.zeros(3), np.zeros(3), np.zeros(3))
        for plant in (batch, stepped):
            plant.step(0.005 * k, vehicle, legs, rates, accs)
        poses.append(stepped.pose6.copy())
    a, b = batch.record(), stepped.record()
    assert np.array_equal(a.pose6, b.pose6) and np.array_equal(a.platform.qdd, b.platform.qdd)
    np.testing.assert_allclose(a.pose6, np.array(poses), rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.pose6, kin.forward_kinematics_batch(geom, a.legs_m)[0], atol=1e-15)
    np.testing.assert_allclose(batch.pose6, stepped.pose6, rtol=0, atol=1e-10)  # cold vs warm start


def test_plant_record_falls_back_to_the_step_by_step_chain_on_a_pose_jump(monkeypatch):
    """A jump between rows (here: any change counts as one) makes the record solve the rows in
    turn, each from the one before: the same poses and derivatives to the FK tolerance."""
    import hil.plant as plant_module

    geom, params = Config().geometry(), Config().model_params()
    plant = Plant(geom, params)
    pose = kin.neutral_pose(geom)
    for k in range(30):
        qd = np.r_[0.0, 0.2, 0.1, 0.8, 0.0, 0.0] * np.sin(0.1 * k)
        pose = pose + 0.005 * qd
        plant.step(0.005 * k, PlanarMotion(np.zeros(3), np.zeros(3), np.zeros(3)),
                   kin.inverse_kinematics(geom, pose), kin.jacobian(geom, pose) @ qd, np.zeros(6))
    batch = plant.record()
    monkeypatch.setattr(plant_module, "_JUMP_M", -1.0)
    in_turn = plant.record()
    np.testing.assert_allclose(in_turn.pose6, batch.pose6, rtol=0, atol=1e-10)
    np.testing.assert_allclose(in_turn.platform.qd, batch.platform.qd, rtol=0, atol=1e-9)
    assert not np.array_equal(in_turn.pose6, batch.pose6)  # the other path did run
