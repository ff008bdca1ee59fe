import dataclasses
import math

import numpy as np
import pytest

from hil.imu_model import ImuModel, ImuModelParams, ImuSample

G = 9.81
QUIET = dict(accel_bias_random_walk_m_s2_rt_s=0.0, gyro_bias_random_walk_rad_s_rt_s=0.0)


def collect(model, n, f_true=(0.0, G), omega=0.0):
    times = model.sample_times(0.0, n / model.params.rate_hz)
    return [model.sample(t, f_true, omega) for t in times]


def test_noise_std_matches_density_times_sqrt_half_rate():
    params = ImuModelParams(accel_quantisation_m_s2=0.0, gyro_quantisation_rad_s=0.0, **QUIET)
    samples = collect(ImuModel(params, np.random.default_rng(1)), 20000)
    f = np.array([s.f_measured for s in samples])
    w = np.array([s.omega_measured for s in samples])
    expected_f = params.accel_noise_density_m_s2_rt_hz * math.sqrt(params.rate_hz / 2)
    expected_w = params.gyro_noise_density_rad_s_rt_hz * math.sqrt(params.rate_hz / 2)
    assert expected_f == pytest.approx(0.0147, abs=1e-4)
    assert f.std(axis=0) == pytest.approx([expected_f] * 2, rel=0.03)
    assert w.std() == pytest.approx(expected_w, rel=0.03)
    assert f.mean(axis=0) == pytest.approx([0.0, G], abs=4 * expected_f / math.sqrt(20000))


def test_quantisation_steps_and_noise_with_them():
    params = ImuModelParams(**QUIET)
    samples = collect(ImuModel(params, np.random.default_rng(2)), 20000, omega=0.1)
    f = np.array([s.f_measured for s in samples])
    w = np.array([s.omega_measured for s in samples])
    steps_f = f / 0.01
    steps_w = w / math.radians(1 / 128)
    assert np.abs(steps_f - np.round(steps_f)).max() < 1e-6
    assert np.abs(steps_w - np.round(steps_w)).max() < 1e-6
    assert np.round(np.diff(np.unique(f[:, 0])), 6).min() == pytest.approx(0.01)
    expected_f = math.hypot(params.accel_noise_std_m_s2, 0.01 / math.sqrt(12))
    assert f[:, 0].std() == pytest.approx(expected_f, rel=0.04)


def test_full_scale_saturation():
    params = ImuModelParams()
    model = ImuModel(params, np.random.default_rng(0))
    s = model.sample(0.0, (100.0, -100.0), 10.0)
    assert s.f_measured == pytest.approx([params.accel_full_scale_m_s2, -params.accel_full_scale_m_s2],
                                         abs=0.006)
    assert s.omega_measured == pytest.approx(params.gyro_full_scale_rad_s, abs=1e-4)


def test_latency_and_schedule():
    model = ImuModel(ImuModelParams(), np.random.default_rng(0))
    times = model.sample_times(0.0, 0.05)
    assert times == pytest.approx(np.arange(10) * 0.005)
    s = model.sample(times[3], (0.0, G), 0.0)
    assert isinstance(s, ImuSample) and s.available
    assert s.t_sample == times[3] and s.t_publish == pytest.approx(times[3] + 0.003)


def test_random_dropouts_at_the_configured_rate():
    params = ImuModelParams(dropout_probability=0.1)
    model = ImuModel(params, np.random.default_rng(5))
    samples = collect(model, 10000)
    missing = np.array([not s.available for s in samples])
    assert missing.mean() == pytest.approx(0.1, abs=0.01)
    assert model.unavailable_count == missing.sum()
    assert all(math.isnan(s.omega_measured) and np.isnan(s.f_measured).all()
               for s in samples if not s.available)


def test_drop_stuck_and_spike_injection():
    model = ImuModel(ImuModelParams(), np.random.default_rng(7))
    model.drop_between(0.10, 0.15)
    model.stuck_between(0.30, 0.40)
    model.spike_at(0.5, f_offset=(5.0, 0.0), omega_offset=1.0)
    times = model.sample_times(0.0, 1.0)
    samples = [model.sample(t, (np.sin(3 * t), G), 0.2 * np.sin(3 * t)) for t in times]
    by_time = dict(zip(np.round(times, 6), samples))
    dropped = [s for t, s in by_time.items() if 0.10 <= t < 0.15]
    assert len(dropped) == 10 and not any(s.available for s in dropped)
    stuck = [s for t, s in by_time.items() if 0.30 <= t < 0.40]
    before = by_time[0.295]
    assert all(np.array_equal(s.f_measured, before.f_measured)
               and s.omega_measured == before.omega_measured for s in stuck)
    assert not np.array_equal(by_time[0.4].f_measured, before.f_measured)
    spike = by_time[0.5]
    assert spike.f_measured[0] - np.sin(1.5) == pytest.approx(5.0, abs=0.1)
    assert spike.omega_measured - 0.2 * np.sin(1.5) == pytest.approx(1.0, abs=0.02)
    assert abs(by_time[0.505].f_measured[0] - np.sin(1.515)) < 0.1  # once only
    # faults do not shift the noise of later samples
    clean = ImuModel(ImuModelParams(), np.random.default_rng(7))
    clean_samples = [clean.sample(t, (np.sin(3 * t), G), 0.2 * np.sin(3 * t)) for t in times]
    assert np.array_equal(samples[-1].f_measured, clean_samples[-1].f_measured)


def test_bias_constant_and_random_walk():
    params = ImuModelParams(accel_bias_m_s2=(0.05, -0.02), gyro_bias_rad_s=0.001,
                            accel_bias_random_walk_m_s2_rt_s=1e-3)
    finals = []
    for seed in range(40):
        model = ImuModel(params, np.random.default_rng(seed))
        collect(model, 2000)  # 10 s
        finals.append(model.accel_bias_m_s2)
    finals = np.array(finals)
    assert finals.mean(axis=0) == pytest.approx([0.05, -0.02], abs=3 * 1e-3 * math.sqrt(10 / 40))
    assert finals.std(axis=0) == pytest.approx([1e-3 * math.sqrt(10)] * 2, rel=0.35)
    quiet = ImuModel(dataclasses.replace(params, **QUIET), np.random.default_rng(0))
    f = np.array([s.f_measured for s in collect(quiet, 4000)])
    assert f.mean(axis=0) == pytest.approx([0.05, G - 0.02], abs=0.002)


def test_deterministic_per_seed():
    a = [s.f_measured for s in collect(ImuModel(ImuModelParams(), np.random.default_rng(11)), 500)]
    b = [s.f_measured for s in collect(ImuModel(ImuModelParams(), np.random.default_rng(11)), 500)]
    c = [s.f_measured for s in collect(ImuModel(ImuModelParams(), np.random.default_rng(12)), 500)]
    assert np.array_equal(np.array(a), np.array(b))
    assert not np.array_equal(np.array(a), np.array(c))


def test_bad_input_raises():
    model = ImuModel(ImuModelParams(), np.random.default_rng(0))
    model.sample(1.0, (0.0, G), 0.0)
    with pytest.raises(ValueError, match="before the previous"):
        model.sample(0.5, (0.0, G), 0.0)
    with pytest.raises(ValueError, match="f_true_vehicle"):
        model.sample(1.1, (np.nan, G), 0.0)
    with pytest.raises(ValueError, match="f_true_vehicle"):
        model.sample(1.1, (0.0, G, 0.0), 0.0)
    with pytest.raises(ValueError, match="omega_true"):
        model.sample(1.1, (0.0, G), math.inf)
    with pytest.raises(ValueError, match="t0 < t1"):
        model.drop_between(2.0, 1.0)
    with pytest.raises(ValueError, match="rng"):
        ImuModel(ImuModelParams(), rng=42)
    for field, value in [("rate_hz", 0.0), ("dropout_probability", 1.5),
                         ("accel_noise_density_m_s2_rt_hz", -1.0), ("accel_bias_m_s2", (0.0,))]:
        with pytest.raises(ValueError, match=field):
            ImuModel(dataclasses.replace(ImuModelParams(), **{field: value}))
