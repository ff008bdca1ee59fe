import dataclasses
import math
import timeit

import numpy as np
import pytest

from firmware_py.estimator import (EstimatorParams, FilterpyVehicleMotionEstimator, VehicleMotionEstimate,
                                   VehicleMotionEstimator)

DT = 0.005
T_PROFILE = 6 * math.pi / 8  # docs/PHYSICS.md, scenarios: horizontal
T0 = 1.0
G = 9.81
ACC_STEP = 0.01
GYRO_STEP = math.radians(1 / 128)


def f_y_true(t):
    t = np.asarray(t, dtype=float)
    inside = (t >= T0) & (t <= T0 + T_PROFILE)
    return np.where(inside, 4.0 * np.sin(np.pi * (t - T0) / T_PROFILE), 0.0)


def f_y_rate_true(t):
    t = np.asarray(t, dtype=float)
    inside = (t >= T0) & (t <= T0 + T_PROFILE)
    return np.where(inside, 4.0 * np.pi / T_PROFILE * np.cos(np.pi * (t - T0) / T_PROFILE), 0.0)


W_OMEGA = 2 * np.pi * 0.7


def omega_true(t):
    return 0.3 * np.sin(W_OMEGA * t)


def alpha_true(t):
    return 0.3 * W_OMEGA * np.cos(W_OMEGA * t)


def alpha_rate_true(t):
    return -0.3 * W_OMEGA ** 2 * np.sin(W_OMEGA * t)


def noisy_samples(seed=1, duration=6.0):
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, duration, DT)
    f = np.stack([f_y_true(ts), np.full_like(ts, G)], axis=1) + rng.normal(0, 0.0147, (ts.size, 2))
    f = np.round(f / ACC_STEP) * ACC_STEP
    w = omega_true(ts) + rng.normal(0, 1.745e-3, ts.size)
    w = np.round(w / GYRO_STEP) * GYRO_STEP
    return ts, f, w


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def run_tracking(lead_s=0.0, seed=1):
    ts, f, w = noisy_samples(seed)
    est = VehicleMotionEstimator()
    rows = []
    for t, fk, wk in zip(ts, f, w):
        est.update(t, fk, wk)
        if t >= 0.5:
            rows.append((t, fk, est.estimate_at(t + lead_s)))
    return est, rows


def test_tracks_smooth_profile_and_its_derivatives():
    est, rows = run_tracking()
    t = np.array([r[0] for r in rows])
    f_est = np.array([r[2].f_imu_vehicle for r in rows])
    rate_est = np.array([r[2].f_imu_rate_vehicle for r in rows])
    assert rms(f_est[:, 0] - f_y_true(t)) < 0.015  # noise std is 0.015
    assert np.max(np.abs(f_est[:, 0] - f_y_true(t))) < 0.07
    assert rms(f_est[:, 1] - G) < 0.01
    # derivative (jerk-like): peak 5.3 m/s^3, rms error well below
    assert rms(rate_est[:, 0] - f_y_rate_true(t)) < 1.0
    mid = (t > T0 + 0.3) & (t < T0 + T_PROFILE - 0.3)
    corr = np.corrcoef(rate_est[mid, 0], f_y_rate_true(t[mid]))[0, 1]
    assert corr > 0.97
    omega = np.array([r[2].omega1_rad_s for r in rows])
    alpha = np.array([r[2].alpha1_rad_s2 for r in rows])
    alpha_rate = np.array([r[2].alpha1_rate_rad_s3 for r in rows])
    assert rms(omega - omega_true(t)) < 0.0015
    assert rms(alpha - alpha_true(t)) < 0.1 * 0.3 * W_OMEGA
    assert rms(alpha_rate - alpha_rate_true(t)) < 0.5 * 0.3 * W_OMEGA ** 2
    assert est.rejected_count == 0


def test_prediction_ahead_beats_holding_last_sample():
    lead = 0.020
    _, rows = run_tracking(lead_s=lead)
    t = np.array([r[0] for r in rows])
    predicted = np.array([r[2].f_imu_vehicle[0] for r in rows])
    held = np.array([r[1][0] for r in rows])
    err_pred = rms(predicted - f_y_true(t + lead))
    err_hold = rms(held - f_y_true(t + lead))
    assert err_pred < 0.6 * err_hold, (err_pred, err_hold)
    for _, _, e in rows:
        assert e.age_s == pytest.approx(lead)


def test_estimate_at_does_not_change_the_filter():
    est = VehicleMotionEstimator()
    ts, f, w = noisy_samples(duration=1.5)
    for t, fk, wk in zip(ts, f, w):
        est.update(t, fk, wk)
    x_before, p_before = est.x, est.P
    a = est.estimate_at(ts[-1] + 0.03)
    b = est.estimate_at(ts[-1] + 0.03)
    assert np.array_equal(est.x, x_before) and np.array_equal(est.P, p_before)
    assert np.array_equal(a.f_imu_vehicle, b.f_imu_vehicle)
    assert a.covariance_trace == b.covariance_trace
    now = est.estimate_at(ts[-1])
    assert now.age_s == 0.0


def test_coasting_over_gap_grows_age_and_covariance():
    est = VehicleMotionEstimator()
    ts, f, w = noisy_samples(duration=2.0)
    gap = (ts > 1.5) & (ts < 1.55)
    last_before_gap = ts[~gap & (ts <= 1.5)][-1]
    traces, ages = [], []
    for t, fk, wk, missing in zip(ts, f, w, gap):
        if missing:
            e = est.estimate_at(t)
            traces.append(e.covariance_trace)
            ages.append(e.age_s)
            continue
        est.update(t, fk, wk)
    assert len(ages) == 9
    assert ages == pytest.approx([t - last_before_gap for t in ts[gap]])
    assert np.all(np.diff(traces) > 0) and np.all(np.diff(ages) > 0)
    steady = est.estimate_at(ts[-1])
    assert steady.age_s == 0.0
    assert traces[-1] > 2 * steady.covariance_trace
    # predict_to commits the coast: same age and spread as the look-ahead
    est2 = VehicleMotionEstimator()
    est2.update(0.0, (0.0, G), 0.0)
    look = est2.estimate_at(0.05)
    est2.predict_to(0.05)
    committed = est2.estimate_at(0.05)
    assert committed.age_s == pytest.approx(0.05)
    assert committed.covariance_trace == pytest.approx(look.covariance_trace)
    # the estimate stays close to the truth after the gap
    assert abs(steady.f_imu_vehicle[0] - f_y_true(ts[-1])) < 0.06


REOPEN = EstimatorParams(reopen_on_rejection=True)


@pytest.mark.parametrize("params", [EstimatorParams(), REOPEN], ids=["hard", "reopen"])
def test_spike_is_rejected_and_counted(params):
    est = VehicleMotionEstimator(params)
    ts, f, w = noisy_samples(duration=2.0)
    spike_index = int(1.5 / DT)
    errors = []
    for k, (t, fk, wk) in enumerate(zip(ts, f, w)):
        fk = fk.copy()
        if k == spike_index:
            fk[0] += 3.0
            wk += 0.5
            assert est.update(t, fk, wk) is False
        else:
            est.update(t, fk, wk)
        errors.append(est.estimate_at(t).f_imu_vehicle[0] - f_y_true(t))
    assert est.rejected_count == 2  # f_y and omega at the spike
    assert est.reinitialised_count == 0
    assert abs(errors[spike_index]) < 0.06
    assert max(abs(e) for e in errors[spike_index:spike_index + 40]) < 0.06  # and after it


def test_persistent_step_is_followed_at_once_with_a_reopened_covariance():
    """reopen_on_rejection: a step confirmed by the next sample is taken then (one rejection, no
    re-initialisation) and the rate is not reset nor kicked; with max_consecutive_rejections = 1
    the hard re-initialisation still comes first."""
    est = VehicleMotionEstimator(REOPEN)
    for k in range(200):
        est.update(k * DT, (0.0, G), 0.0)
    for k in range(200, 230):
        est.update(k * DT, (0.0, G + 2.0), 0.0)
        if k == 201:
            assert est.estimate_at(k * DT).f_imu_vehicle[1] == pytest.approx(G + 2.0, abs=0.05)
    assert (est.rejected_count, est.reinitialised_count) == (1, 0)
    e = est.estimate_at(229 * DT)
    assert e.f_imu_vehicle[1] == pytest.approx(G + 2.0, abs=0.02)
    assert abs(e.f_imu_rate_vehicle[1]) < 1.0
    hard = VehicleMotionEstimator(dataclasses.replace(REOPEN, max_consecutive_rejections=1))
    for k in range(230):
        hard.update(k * DT, (0.0, G + 2.0 * (k >= 200)), 0.0)
    assert (hard.rejected_count, hard.reinitialised_count) == (1, 1)


def _kink_run(params, seed):
    """f_y ramps at 20 m/s^3 from 0.25 s, 60 m/s^3 from 0.5 s, stops at 0.75 s; omega1 the same
    at 1.5 and 4.5 rad/s^2 (kinks: steps of the jerk and of alpha1; the IMU's noise): per
    channel (f_y, omega1) the metrics below, and the estimator."""
    rng = np.random.default_rng(seed)
    est = VehicleMotionEstimator(params)
    ts = np.arange(int(1.5 / DT)) * DT
    slope = np.select([ts <= 0.25, ts <= 0.5, ts <= 0.75], [0.0, 1.0, 3.0], 0.0)  # of the truth
    ramp = np.concatenate(([0.0], np.cumsum(slope[1:] * DT)))
    f_true, w_true = 20.0 * ramp, 1.5 * ramp
    f, f_rate, w, alpha = [], [], [], []
    for t, fk, wk in zip(ts, f_true, w_true):
        noise = rng.normal(0.0, (0.015, 0.015, 1.75e-3))
        est.update(t, (fk + noise[0], G + noise[1]), wk + noise[2])
        e = est.estimate_at(t)
        f.append(e.f_imu_vehicle[0])
        f_rate.append(e.f_imu_rate_vehicle[0])
        w.append(e.omega1_rad_s)
        alpha.append(e.alpha1_rad_s2)

    def metrics(value, derivative, truth, derivative_truth):
        """(largest error of the value, largest change of the value in a sample, largest setback
        of the derivative in a sample: growth of its error while the true derivative stays)."""
        value, derivative = np.array(value), np.array(derivative)
        error = np.abs(derivative - derivative_truth)
        steady = np.diff(derivative_truth) == 0.0
        return (np.max(np.abs(value - truth)), np.max(np.abs(np.diff(value))),
                np.max(np.diff(error)[steady]))
    return metrics(f, f_rate, f_true, 20.0 * slope), metrics(w, alpha, w_true, 1.5 * slope), est


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_reopen_on_rejection_follows_a_kink_in_the_jerk_without_a_jump(seed):
    """Ramps whose slope changes at once: the hard re-initialisation coasts blind for 4 samples,
    then jumps onto the measurement with the derivative reset to zero; with the reopened
    covariance the filter takes each kink after one or two rejections, with no
    re-initialisation, a third to a half of the error, no jump of the value and no setback of
    its derivative (force and rate channel)."""
    f_hard, w_hard, hard = _kink_run(EstimatorParams(), seed)
    f_new, w_new, est = _kink_run(REOPEN, seed)
    # the failure is real: re-initialised at the kinks, the rates reset to zero mid-ramp
    assert hard.reinitialised_count >= 4
    assert f_hard[0] > 0.8 and f_hard[2] > 15.0 and w_hard[2] > 1.0
    assert est.reinitialised_count == 0 and est.rejected_count <= 8
    err, jump, setback = f_new          # f_y: the ramp moves 0.3 m/s^2 a sample at 60 m/s^3
    assert err < 0.4 and jump < 0.6 and setback < 8.0
    err, jump, setback = w_new          # omega1: 0.0225 rad/s a sample at 4.5 rad/s^2
    assert err < 0.04 and err < 0.5 * w_hard[0] and jump < 0.055 and setback < 0.5 * w_hard[2]


def test_persistent_step_is_accepted_after_reinitialisation():
    params = EstimatorParams()
    est = VehicleMotionEstimator(params)
    for k in range(200):
        est.update(k * DT, (0.0, G), 0.0)
    for k in range(200, 230):
        est.update(k * DT, (0.0, G + 2.0), 0.0)
    assert est.reinitialised_count == 1
    assert est.rejected_count == params.max_consecutive_rejections
    assert est.estimate_at(229 * DT).f_imu_vehicle[1] == pytest.approx(G + 2.0, abs=0.05)


@pytest.mark.parametrize(
    "args, match",
    [
        ((math.nan, (0.0, G), 0.0), "t_sample"),
        ((1.0, (math.nan, G), 0.0), "f_imu"),
        ((1.0, (0.0, math.inf), 0.0), "f_imu"),
        ((1.0, (0.0, G), math.nan), "omega1"),
        ((1.0, (0.0, G, 1.0), 0.0), "shape"),
        ((0.5, (0.0, G), 0.0), "backwards"),
    ],
)
def test_bad_input_raises_value_error(args, match):
    est = VehicleMotionEstimator()
    est.update(1.0, (0.0, G), 0.0)
    with pytest.raises(ValueError, match=match):
        est.update(*args)


def test_bad_lookup_times_and_uninitialised():
    est = VehicleMotionEstimator()
    with pytest.raises(RuntimeError, match="no sample"):
        est.estimate_at(0.0)
    est.update(1.0, (0.0, G), 0.0)
    with pytest.raises(ValueError, match="before the filter time"):
        est.estimate_at(0.9)
    with pytest.raises(ValueError, match="before the filter time"):
        est.predict_to(0.9)
    with pytest.raises(ValueError, match="finite"):
        est.estimate_at(math.nan)


@pytest.mark.parametrize(
    "field, value",
    [("accel_process_noise_psd", 0.0), ("gate_nis_threshold", -1.0),
     ("accel_quantisation_m_s2", math.nan), ("max_consecutive_rejections", 0),
     ("reopen_on_rejection", 1), ("reopen_on_rejection", "yes")],
)
def test_params_validate_names_bad_field(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleMotionEstimator(dataclasses.replace(EstimatorParams(), **{field: value}))


def test_default_measurement_noise_matches_datasheet():
    p = EstimatorParams()
    assert p.accel_measurement_std_m_s2 == pytest.approx(0.0150, abs=0.0003)
    assert p.gyro_measurement_std_rad_s == pytest.approx(1.75e-3, abs=0.02e-3)


def test_deterministic_and_frozen_output():
    _, rows_a = run_tracking(lead_s=0.01)
    _, rows_b = run_tracking(lead_s=0.01)
    for (_, _, a), (_, _, b) in zip(rows_a, rows_b):
        assert np.array_equal(a.f_imu_vehicle, b.f_imu_vehicle)
        assert a.alpha1_rate_rad_s3 == b.alpha1_rate_rad_s3
    e = rows_a[0][2]
    assert isinstance(e, VehicleMotionEstimate)
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.age_s = 1.0
    with pytest.raises(ValueError):
        e.f_imu_vehicle[0] = 1.0


def test_update_cost_is_reported(capsys):
    """Measures (does not assert) the per-call cost; the 60 us target is reported."""
    est = VehicleMotionEstimator()
    est.update(0.0, (0.0, G), 0.0)
    state = {"t": 0.0}

    def cycle():
        state["t"] += DT
        est.update(state["t"], (0.01, G), 0.001)
        est.estimate_at(state["t"] + 0.02)

    n = 2000
    cost = min(timeit.repeat(cycle, number=n, repeat=3)) / n
    with capsys.disabled():
        print(f"\n[estimator] update + estimate_at: {cost * 1e6:.1f} us per cycle")
    assert cost < 0.01  # sanity only (shared machine): 10 ms


# ---- the lean predict / update against filterpy (the reference implementation) ----

from hypothesis import given, settings, strategies as st  # noqa: E402
from filterpy.kalman import KalmanFilter  # noqa: E402

from firmware_py.estimator import _inverse_diagonal_first, kalman_predict, kalman_update  # noqa: E402


@settings(derandomize=True, max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), dim_z=st.integers(1, 3), diagonal_s=st.booleans())
def test_lean_kalman_predict_and_update_are_filterpy_bit_for_bit(seed, dim_z, diagonal_s):
    """Random SPD P, random F, Q, H, R, z: kalman_predict / kalman_update give filterpy's x and P
    exactly (same products in the same order), with numpy's inverse and the diagonal hook."""
    rng = np.random.default_rng(seed)
    n = 7
    a = rng.normal(size=(n, n))
    cov = a @ a.T + n * np.eye(n)
    x = rng.normal(size=(n, 1))
    f = np.eye(n) + 0.01 * rng.normal(size=(n, n))
    b = rng.normal(size=(n, n))
    q = 1e-3 * (b @ b.T)
    if diagonal_s:  # the estimator's case: H picks states, P's picked block diagonal, R diagonal
        h = np.zeros((dim_z, n))
        for k, i in enumerate(rng.choice(n, dim_z, replace=False)):
            h[k, i] = 1.0
        r = np.diag(rng.uniform(0.01, 1.0, dim_z))
    else:
        h = rng.normal(size=(dim_z, n))
        c = rng.normal(size=(dim_z, dim_z))
        r = c @ c.T + np.eye(dim_z)
    z = rng.normal(size=(dim_z, 1))
    inv = _inverse_diagonal_first if diagonal_s else np.linalg.inv
    kf = KalmanFilter(dim_x=n, dim_z=dim_z)
    kf.x, kf.P, kf.inv = x.copy(), cov.copy(), inv
    kf.predict(F=f, Q=q)
    x1, cov1 = kalman_predict(x, cov, f, q)
    assert np.array_equal(x1, kf.x) and np.array_equal(cov1, kf.P)
    kf.update(z, R=r, H=h)
    x2, cov2 = kalman_update(x1, cov1, z, r, h, inv)
    np.testing.assert_allclose(x2, kf.x, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(cov2, kf.P, rtol=1e-12, atol=1e-15)
    assert np.array_equal(x2, kf.x) and np.array_equal(cov2, kf.P)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(dt=st.floats(1e-5, 0.5))
def test_extrapolation_terms_are_the_transition_bit_for_bit(dt):
    """estimate_at's F(h) and diag Q(h) (no full Q built) and the scalar form's terms equal the
    filter's predict terms."""
    est = VehicleMotionEstimator()
    f_x, h, q_diag = est._extrapolation(dt)
    f, q = est._transition(dt)
    assert np.array_equal(f_x, f) and q_diag == tuple(q.diagonal().tolist())
    h_s, hh, qf00, qf01, qf11, q00, q01, q02, q11, q12, q22 = est._terms(dt, {})
    assert (h_s, hh) == (h, f[4, 6]) and f[0, 1] == f[2, 3] == f[4, 5] == f[5, 6] == h
    assert (qf00, qf01, qf11) == (q[0, 0], q[0, 1], q[1, 1]) == (q[2, 2], q[2, 3], q[3, 3])
    assert (q00, q01, q02, q11, q12, q22) == (q[4, 4], q[4, 5], q[4, 6], q[5, 5], q[5, 6], q[6, 6])
    assert h == round(dt / est.params.dt_resolution_s) * est.params.dt_resolution_s


def _vibration_run(params):
    """Standing on a floor that vibrates at 8 Hz: f_z +-1.5 m/s^2, omega +-0.05 rad/s, f_y small."""
    est = VehicleMotionEstimator(params)
    rng = np.random.default_rng(7)
    errors = []
    for k in range(int(4.0 / DT)):
        t = k * DT
        s = math.sin(2 * math.pi * 8.0 * t)
        f = np.array([0.1 * s, G + 1.5 * s]) + rng.normal(0.0, 0.02, 2)
        est.update(t, f, 0.05 * math.cos(2 * math.pi * 8.0 * t))
        if t > 1.0:
            errors.append(est.estimate_at(t).f_imu_vehicle - np.array([0.1 * s, G + 1.5 * s]))
    return est, np.array(errors)


def test_vibration_is_signal_not_outliers_with_the_adaptive_gate():
    """A fixed gate rejects a sustained 8 Hz band sample after sample and re-initialises at its
    peaks, which biases the estimate; the adaptive gate tracks it (what made the 3DOF-FMPA tilt
    the tray on vibrating floors)."""
    fixed, fixed_err = _vibration_run(EstimatorParams(gate_adapt_s=0.0))
    adaptive, adaptive_err = _vibration_run(EstimatorParams())
    assert fixed.reinitialised_count > 10  # the failure this guards against is real
    assert adaptive.reinitialised_count <= 3  # at the abrupt onset only
    assert adaptive.rejected_count < 0.02 * adaptive.update_count
    assert np.max(np.abs(adaptive_err[:, 1])) < 0.5 * np.max(np.abs(fixed_err[:, 1]))
    assert abs(np.mean(adaptive_err[:, 1])) < 0.05


# ---- the scalar (firmware) form against the filterpy array form ----

@settings(derandomize=True, max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), gate_adapt_s=st.sampled_from([0.0, 0.05, 0.5]),
       n=st.integers(2, 400))
def test_scalar_form_follows_the_filterpy_form(seed, gate_adapt_s, n):
    """Random sample sequences with irregular dt (incl. repeated times), spikes that the gate
    rejects, steps long enough for re-initialisation, shift and predict_to: the scalar
    per-channel filter gives the 7x7 filterpy filter's gate decisions, counters, state,
    covariance and estimates, to rounding."""
    rng = np.random.default_rng(seed)
    params = EstimatorParams(gate_adapt_s=gate_adapt_s, max_consecutive_rejections=int(rng.integers(1, 6)),
                             reopen_on_rejection=bool(rng.random() < 0.5))
    fast, ref = VehicleMotionEstimator(params), FilterpyVehicleMotionEstimator(params)
    t = float(rng.uniform(-5.0, 5.0))
    offset = np.zeros(3)
    for _ in range(n):
        t += float(rng.choice([0.0, 0.005, rng.uniform(1e-4, 0.05), rng.uniform(0.05, 0.5)],
                              p=[0.05, 0.6, 0.3, 0.05]))
        if rng.random() < 0.02:               # a step: the gate rejects it until re-initialisation
            offset += rng.normal(0.0, (2.0, 2.0, 0.3)) * (rng.random(3) < 0.5)
        z = offset + np.array([math.sin(3 * t), G + 0.5 * math.cos(t), 0.2 * math.sin(5 * t)])
        z += rng.normal(0.0, (0.015, 0.015, 2e-3))
        if rng.random() < 0.05:               # a spike on some channels
            z += rng.normal(0.0, (3.0, 3.0, 0.5)) * (rng.random(3) < 0.5)
        f_imu = (float(z[0]), float(z[1])) if rng.random() < 0.5 else z[:2]
        assert fast.update(t, f_imu, float(z[2])) == ref.update(t, f_imu, float(z[2]))
        if rng.random() < 0.02:
            d = rng.normal(0.0, 0.1, 3)
            fast.shift(*d)
            ref.shift(*d)
        if rng.random() < 0.02:
            t += float(rng.uniform(0.0, 0.02))
            fast.predict_to(t)
            ref.predict_to(t)
    assert (fast.rejected_count, fast.reinitialised_count, fast.update_count) == \
        (ref.rejected_count, ref.reinitialised_count, ref.update_count)
    assert fast.t_last_accepted_s == ref.t_last_accepted_s and fast.t_filter_s == ref.t_filter_s
    p_fast, p_ref = fast.P, ref.P
    np.testing.assert_allclose(fast.x, ref.x, rtol=1e-9, atol=1e-12)
    scale = np.sqrt(np.outer(np.diag(p_ref), np.diag(p_ref)))   # correlations to 1e-9
    assert np.all(np.abs(p_fast - p_ref) <= 1e-9 * scale)
    assert np.all(p_fast[np.abs(p_ref) == 0.0] == 0.0)        # the blocks stay independent
    for lead in (0.0, 0.013, 0.2):
        a, b = fast.estimate_at(t + lead), ref.estimate_at(t + lead)
        for name in ("f_imu_vehicle", "f_imu_rate_vehicle", "omega1_rad_s", "alpha1_rad_s2",
                     "alpha1_rate_rad_s3", "covariance_trace", "f_imu_std_vehicle", "omega1_std_rad_s"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-12,
                                       err_msg=name)
        assert a.age_s == b.age_s


def test_scalar_form_state_arrays_before_and_after_reset():
    est = VehicleMotionEstimator()
    assert not est.x.any() and not est.P.any()
    est.update(0.0, (0.3, G), 0.01)
    assert est.x[[0, 2, 4], 0].tolist() == [0.3, G, 0.01]
    assert np.array_equal(est.P, _initialised_p(est))
    est.reset()
    assert not est.is_initialised and not est.x.any()


def _initialised_p(est):
    p = est.params
    return np.diag([est._r_f, p.initial_f_rate_std_m_s3 ** 2, est._r_f, p.initial_f_rate_std_m_s3 ** 2,
                    est._r_w, p.initial_alpha_std_rad_s2 ** 2, p.initial_alpha_rate_std_rad_s3 ** 2])


def test_the_3d_filter_gate_adapts_to_vibration_too():
    """The 6-axis filter shares the adaptive gate: on the same 8 Hz floor (z and pitch) the fixed
    gate re-initialises again and again, the adaptive one tracks it."""
    from firmware_py.estimator import VehicleMotionEstimator3D

    def run(params):
        est = VehicleMotionEstimator3D(params)
        rng = np.random.default_rng(7)
        for k in range(int(4.0 / DT)):
            t = k * DT
            s = math.sin(2 * math.pi * 8.0 * t)
            f = np.array([0.0, 0.1 * s, G + 1.5 * s]) + rng.normal(0.0, 0.02, 3)
            est.update(t, f, np.array([0.05 * math.cos(2 * math.pi * 8.0 * t), 0.0, 0.0]))
        return est

    fixed, adaptive = run(EstimatorParams(gate_adapt_s=0.0)), run(EstimatorParams())
    assert fixed.reinitialised_count > 10
    assert adaptive.reinitialised_count <= 3


def test_the_3d_filter_runs_the_planar_filter_channel_for_channel_bit_for_bit():
    """One per-channel filter serves both estimators: with the planar process noise, the 3-D
    filter's (f_y, f_z, omega_x) channels give exactly the planar filter's estimates (state and
    stds, bit for bit) through irregular dt, gaps, a rejected spike, a step taken after
    re-initialisation and a shift, whatever its other three channels see."""
    from firmware_py.estimator import VehicleMotionEstimator3D

    for gate_adapt_s in (0.0, 0.5):
        params = EstimatorParams(gyro_process_noise_psd_3d=None, gate_adapt_s=gate_adapt_s)
        planar, full = VehicleMotionEstimator(params), VehicleMotionEstimator3D(params)
        rng = np.random.default_rng(21)
        t = 0.0
        for k in range(600):
            t += DT * (1.0 + 0.1 * rng.standard_normal()) if k % 50 else 0.15   # a gap every 50
            fy = math.sin(2.0 * t) + 0.02 * rng.standard_normal() + (3.0 if k in (100, 300, 301, 302, 303, 304) else 0.0)
            fz = G + 0.5 * math.cos(5.0 * t) + 0.02 * rng.standard_normal() + (1.0 if k > 400 else 0.0)
            w = 0.2 * math.sin(3.0 * t) + 1e-3 * rng.standard_normal()
            assert planar.update(t, (fy, fz), w) == full.update(
                t, (0.3 * math.sin(7.0 * t), fy, fz), (w, 0.1 * math.cos(t), -0.05))
            if k == 250:
                planar.shift(0.1, -0.2, 0.01)
                full.shift((0.0, 0.1, -0.2), (0.01, 0.0, 0.0))
            for lead in (0.0, 0.0123):
                a, b = planar.estimate_at(t + lead), full.estimate_at(t + lead)
                assert b.f_imu_vehicle[1:].tolist() == a.f_imu_vehicle.tolist()
                assert b.f_imu_rate_vehicle[1:].tolist() == a.f_imu_rate_vehicle.tolist()
                assert b.f_imu_std_vehicle[1:].tolist() == a.f_imu_std_vehicle.tolist()
                assert (b.omega1_rad_s[0], b.alpha1_rad_s2[0], b.alpha1_rate_rad_s3[0], b.omega1_std_rad_s[0]) == \
                    (a.omega1_rad_s, a.alpha1_rad_s2, a.alpha1_rate_rad_s3, a.omega1_std_rad_s)
                assert b.age_s == a.age_s
        assert full.rejected_count == planar.rejected_count > 0
        assert full.reinitialised_count == planar.reinitialised_count >= 1


@pytest.mark.parametrize("dt", [0.001, 0.005, 0.0123, 0.2])
def test_the_model_terms_are_the_exact_discretisation(dt):
    """F(h) and Q(h) (both forms' one source, ``_terms_at``) against Van Loan's matrix
    exponential of the continuous models: per force channel x' = A x + (0, 1) w with white
    d2f/dt2 of density q_a, per rate channel the same with three states and white alpha'' of
    density q_g."""
    from scipy.linalg import expm

    params = EstimatorParams(accel_process_noise_psd=30.0, gyro_process_noise_psd=500.0, dt_resolution_s=1e-9)
    est = VehicleMotionEstimator(params)
    f, q = est._transition(dt)
    h = round(dt / params.dt_resolution_s) * params.dt_resolution_s
    for block, n, psd in ((slice(0, 2), 2, 30.0), (slice(2, 4), 2, 30.0), (slice(4, 7), 3, 500.0)):
        a = np.diag(np.ones(n - 1), 1)
        gqg = np.zeros((n, n))
        gqg[-1, -1] = psd
        m = expm(np.block([[-a, gqg], [np.zeros((n, n)), a.T]]) * h)
        f_exact = m[n:, n:].T
        q_exact = f_exact @ m[:n, n:]
        np.testing.assert_allclose(f[block, block], f_exact, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(q[block, block], q_exact, rtol=1e-9, atol=1e-18 * psd)
    # the blocks are independent
    mask = np.zeros((7, 7), dtype=bool)
    for block in (slice(0, 2), slice(2, 4), slice(4, 7)):
        mask[block, block] = True
    assert not f[~mask].any() and not q[~mask].any()


# ---- the measurement noise follows the IMU's real sample rate ----

def _standstill_rms_error(params: EstimatorParams, rate_hz: float, seconds: float = 3.0,
                          pause_at_s: float | None = None) -> tuple[float, VehicleMotionEstimator]:
    """rms error of the f_y estimate over the last second at standstill, the samples taken at
    ``rate_hz`` with the white noise of the configured densities at that rate (the per-sample
    std an IMU of those densities has there); an optional 0.5 s pause in the samples."""
    est = VehicleMotionEstimator(params)
    rng = np.random.default_rng(3)
    std_f, std_w = params.accel_measurement_std_at(rate_hz), params.gyro_measurement_std_at(rate_hz)
    errors, t = [], 0.0
    while t < seconds:
        t += 1.0 / rate_hz
        if pause_at_s is not None and pause_at_s <= t < pause_at_s + 0.5:
            continue
        est.update(t, (float(rng.normal(0.0, std_f)), G + float(rng.normal(0.0, std_f))),
                   float(rng.normal(0.0, std_w)))
        if t > seconds - 1.0:
            e = est.estimate_at(t)
            errors.append((e.f_imu_vehicle[0], e.f_imu_rate_vehicle[0], e.alpha1_rad_s2))
    return np.sqrt(np.mean(np.square(errors), axis=0)), est


@pytest.mark.parametrize("rate_hz", [50.0, 1000.0])
def test_measurement_noise_follows_an_imu_faster_than_configured(rate_hz):
    """Configured for 200 Hz, fed at 50 Hz or 1 kHz: the filter measures the rate (within 2 %).
    At 1 kHz it sets the per-sample variances of the densities at that rate, and its estimates
    of a still vehicle (f_y, its rate, alpha1: what the planner reads) are less noisy than with
    the 200 Hz variances kept, which trust each sample five times too much. At 50 Hz it keeps
    the configured variances (an over-statement there, which keeps the estimate smoother)."""
    tracked, est = _standstill_rms_error(EstimatorParams(), rate_hz)
    fixed, est_fixed = _standstill_rms_error(EstimatorParams(track_sample_rate=False), rate_hz)
    assert est.measured_sample_rate_hz == pytest.approx(rate_hz, rel=0.02)
    assert est_fixed.sample_rate_hz == 200.0
    print(f"{rate_hz:.0f} Hz: rms errors of f_y, f_y', alpha1 {tracked} tracked, {fixed} at the 200 Hz figure")
    if rate_hz > 200.0:
        assert est.sample_rate_hz == pytest.approx(rate_hz, rel=0.02)
        assert est._r_f == pytest.approx(EstimatorParams().accel_measurement_std_at(est.sample_rate_hz) ** 2)
        assert np.all(tracked < 0.85 * fixed)
    else:
        assert est.sample_rate_hz == 200.0 and np.array_equal(tracked, fixed)


def test_sample_rate_tracking_ignores_a_pause_and_keeps_the_nominal_rate_when_it_is_right():
    """A 0.5 s pause in the samples does not count as a slow rate; at the configured rate
    (200 Hz, 1 % off: a free-running clock) the variances stay the configured ones exactly."""
    _, est = _standstill_rms_error(EstimatorParams(), 1000.0, pause_at_s=1.0)
    assert est.sample_rate_hz == pytest.approx(1000.0, rel=0.02)
    _, est = _standstill_rms_error(EstimatorParams(), 198.0)
    assert est.sample_rate_hz == 200.0
    assert est._r_f == EstimatorParams().accel_measurement_std_m_s2 ** 2
    with pytest.raises(ValueError, match="track_sample_rate"):
        EstimatorParams(track_sample_rate=1).validate()


def test_a_fast_imu_switches_the_gate_to_reopening():
    """``reopen_rate_ratio``: an IMU measured to run at least 3.5x faster than configured gets
    ``reopen_on_rejection``'s handling of a gated sample (no hard re-initialisation after a
    count of samples that is a few ms there); 400 Hz keeps the re-initialisation, and so does
    1 kHz with the ratio 0. On a step the reopened filter re-initialises nothing."""
    def step_run(rate_hz, **kw):
        est = VehicleMotionEstimator(EstimatorParams(**kw))
        rng = np.random.default_rng(5)
        std = EstimatorParams().accel_measurement_std_at(rate_hz)
        t = 0.0
        for k in range(int(1.0 * rate_hz)):
            t += 1.0 / rate_hz
            step = 0.8 if t > 0.6 else 0.0          # a step of f_y at 0.6 s
            est.update(t, (step + float(rng.normal(0.0, std)), G + float(rng.normal(0.0, std))),
                       float(rng.normal(0.0, 1e-3)))
        return est
    fast = step_run(1000.0)
    assert fast._reopen and fast.reinitialised_count == 0 and fast.rejected_count >= 1
    assert not step_run(400.0)._reopen and step_run(400.0).reinitialised_count >= 1
    off = step_run(1000.0, reopen_rate_ratio=0.0)
    assert not off._reopen and off.reinitialised_count >= 1
    with pytest.raises(ValueError, match="reopen_rate_ratio"):
        EstimatorParams(reopen_rate_ratio=-1.0).validate()


def _alpha_noise_above_10_hz(params: EstimatorParams, seed: int) -> float:
    """rms [rad/s^2] above 10 Hz of alpha1's error on a 0.5 Hz, 0.3 rad/s pitch oscillation seen
    by the HIL's gyro (0.01 deg/s/sqrt(Hz) white noise, 1/128 deg/s steps, 200 Hz)."""
    rng = np.random.default_rng(seed)
    est = VehicleMotionEstimator(params)
    sigma = math.radians(0.01) * math.sqrt(0.5 / DT)
    step = math.radians(1.0 / 128.0)
    w0 = 2.0 * math.pi * 0.5
    errors = []
    for k in range(2000):
        t = k * DT
        omega = round((0.3 * math.sin(w0 * t) + rng.normal(0.0, sigma)) / step) * step
        est.update(t, (rng.normal(0.0, 0.015), G + rng.normal(0.0, 0.015)), omega)
        if k > 200:
            errors.append(est.estimate_at(t).alpha1_rad_s2 - 0.3 * w0 * math.cos(w0 * t))
    spectrum = np.fft.rfft(np.array(errors))
    freqs = np.fft.rfftfreq(len(errors), DT)
    return float(np.sqrt(2.0 * np.sum(np.abs(spectrum[freqs > 10.0]) ** 2)) / len(errors))


@pytest.mark.parametrize("seed", [1, 2])
def test_pitch_acceleration_carries_little_gyro_noise_above_what_the_drives_follow(seed):
    """alpha1 goes one for one into the 3DOF-FMPA's tilt search, so its noise above 10 Hz became
    a leg chatter (docs/IMU.md, "The gyro's noise in the tilt"). With the default pitch channel
    (7 Hz) it is about 0.03 rad/s^2 rms; with the old 9 Hz one (gyro_process_noise_psd 500),
    0.05."""
    now = _alpha_noise_above_10_hz(EstimatorParams(), seed)
    before = _alpha_noise_above_10_hz(EstimatorParams(gyro_process_noise_psd=500.0), seed)
    assert now < 0.04 and now < 0.7 * before, (now, before)
