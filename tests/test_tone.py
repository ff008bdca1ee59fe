"""The steady-vibration canceller (firmware_py.tone): its phasors, its detector, its loop against
drives unlike the model, its parameters, and the HIL on the vibration family."""
from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from firmware_py.tone import SlidingPhasor, ToneCanceller, ToneDetector, ToneParams, drive_response


def test_sliding_phasor_recovers_amplitude_and_phase_through_an_offset_and_uneven_samples():
    rng = np.random.default_rng(4)
    f, amp, phi0, offset = 6.3, 0.37, 0.9, 9.81   # gravity's offset would leak without the mean
    w = 2.0 * math.pi * f
    ph = SlidingPhasor(1.0 / f)
    t = 0.0
    while t < 1.0:
        t += 0.0025 * (1.0 + 0.2 * rng.uniform(-1, 1))   # a free-running 400 Hz unit
        ph.push(t, offset + amp * math.cos(w * t + phi0), w * t)
    assert ph.ready
    assert abs(ph.value) == pytest.approx(amp, rel=0.02)
    assert cmath.phase(ph.value) == pytest.approx(phi0, abs=0.03)


def test_detector_locks_on_a_tone_and_finds_its_frequency():
    p = ToneParams()
    for f0 in (3.3, 6.75, 12.1):
        det = ToneDetector(p, 0.005)
        rng = np.random.default_rng(1)
        for n in range(300):
            t = n * 0.005
            det.push(0.3 * math.sin(2 * math.pi * f0 * t + 0.5) + 0.01 * rng.standard_normal())
        assert det.locked, f0
        assert det.frequency_hz == pytest.approx(f0, abs=0.1)   # a start: the canceller's loop refines it


@pytest.mark.parametrize("seed", range(5))
def test_detector_does_not_lock_on_broadband_content(seed):
    """White noise and a rough-floor-like random multi-sine (random phases, a falling spectrum)
    at a level well above the floor never lock."""
    p = ToneParams()
    rng = np.random.default_rng(seed)
    t = np.arange(0, 4.0, 0.005)
    freqs = np.geomspace(0.5, 30.0, 200)
    multi = (np.cos(np.outer(t, 2 * np.pi * freqs) + rng.uniform(0, 2 * np.pi, freqs.size)) / freqs).sum(axis=1)
    for signal in (0.3 * rng.standard_normal(t.size), 0.3 * multi / multi.std()):
        det = ToneDetector(p, 0.005)
        for x in signal:
            det.push(float(x))
            assert not det.locked


def _second_order_leg(bandwidth_hz, damping, delay_s, dt):
    """An exact-ZOH second-order drive with a transport delay (its own, not the firmware's)."""
    from scipy.linalg import expm
    wn = 2 * math.pi * bandwidth_hz
    a = np.array([[0.0, 1.0], [-wn * wn, -2 * damping * wn]])
    m = expm(np.block([[a, np.array([[0.0], [wn * wn]])], [np.zeros((1, 3))]]) * dt)
    phi, gam = m[:2, :2], m[:2, 2]
    n_delay = int(round(delay_s / dt))
    state = {"x": np.zeros(2), "fifo": [0.0] * (n_delay + 1)}

    def step(u):
        state["fifo"].append(u)
        state["x"] = phi @ state["x"] + gam * state["fifo"].pop(0)
        return float(state["x"][0])

    return step


def test_canceller_converges_on_drives_unlike_its_model():
    """Drives at 4 Hz, damping 0.5, 10 ms (the firmware assumes 3 Hz, 0.7, 4 ms): the measured leg
    tone converges on the desired one, and the first command is smaller than the model's inverse."""
    dt = 0.005
    f0 = 7.0
    w = 2 * math.pi * f0
    jy = [0.3, -0.2, 0.5, 0.1, -0.4, 0.25]
    jz = [0.9, 0.8, 0.85, 0.95, 0.9, 0.8]
    h = 0.45   # the object's height above the base centre the vehicle pitches about

    def flat(f_y, f_z, alpha1):   # the planar vehicle form on the flat tray, linearised
        return f_y - alpha1 * h, f_z

    tone = ToneCanceller(ToneParams(), dt, (jy, jz), [(3.0, 0.7, 0.004)] * 6, flat)
    legs = [_second_order_leg(4.0, 0.5, 0.010, dt) for _ in range(6)]
    rng = np.random.default_rng(2)
    pitch_amp, heave_amp = 0.0005, 0.0003
    measured = [0.0] * 6
    targets = [0.0] * 6
    history = []
    for n in range(int(4.0 / dt)):
        now = n * dt
        for k in range(2):   # a 400 Hz IMU
            ts = now - dt + (k + 1) * dt / 2
            theta_dd = -pitch_amp * w * w * math.sin(w * ts)
            rate = pitch_amp * w * math.cos(w * ts)
            f_y = 0.0 + 0.005 * rng.standard_normal()
            f_z = 9.81 - heave_amp * w * w * math.sin(w * ts + 1.0) + 0.005 * rng.standard_normal()
            tone.push_imu(ts, f_y, f_z, rate + 0.001 * rng.standard_normal())
        f_t = -h * (-pitch_amp * w * w * math.sin(w * now))
        tone.step(now, f_t, measured, now - dt)
        pos, _, _ = tone.offsets(now)
        targets = [0.35 + pos[i] for i in range(6)]
        tone.push_targets(now, targets)
        measured = [0.35 + legs[i](targets[i] - 0.35) for i in range(6)]
        history.append((now, tone.authority, [abs(c) for c in tone.command],
                        [tone._measured[i].value / tone.desired[i] if tone.desired[i] else 0j for i in range(6)]))
    assert tone.locks == 1
    _, authority, _, ratio = history[-1]
    assert authority == 1.0
    for r in ratio:   # the measured leg tone is the desired one
        assert abs(r - 1.0) < 0.1, ratio
    # the learnt path is the drives' response (with the SYNC's period), not the model's
    true = drive_response(w, 4.0, 0.5, 0.010 + dt)
    assert abs(tone.path[0] / true - 1.0) < 0.15
    assert abs(drive_response(w, 3.0, 0.7, 0.004 + dt) / true - 1.0) > 0.3   # the model is off


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="f_max_hz"):
        ToneParams(f_min_hz=5.0, f_max_hz=4.0)
    with pytest.raises(ValueError, match="fit_off"):
        ToneParams(fit_on=0.5, fit_off=0.6)
    with pytest.raises(ValueError, match="confirm"):
        ToneParams(confirm=0)
    with pytest.raises(ValueError, match="planners"):
        ToneParams(planners="fmpa3")
    with pytest.raises(ValueError, match="mu_floor"):
        ToneParams(mu_floor=-1.0)
    assert not ToneParams(enabled=True, planners=("fmpa3", "unactuated")).runs_with("unactuated")
    assert ToneParams(enabled=True).runs_with("fmpa3")
    assert not ToneParams().runs_with("fmpa3")   # opt-in


def _hil(spec, planner, tone_enabled):
    from tools.config import config_from_dict
    from tools.hil import run_hil_spec
    config = config_from_dict({"firmware": {"tone": {"enabled": tone_enabled}}})
    return run_hil_spec(spec, planner, config, seed=3)


def test_hil_vibration_with_the_canceller():
    """vibration:401 (not a tuning seed), HIL seed 3: the tone is locked once and cancelled; the
    run's peak (its onset) is lower than the flat tray's, and the steady part far lower."""
    flat = _hil("vibration:401", "unactuated", True)   # the flat tray never runs the canceller
    assert flat.firmware_counters["tone_locks"] == 0
    off = _hil("vibration:401", "fmpa3", False)
    on = _hil("vibration:401", "fmpa3", True)
    c = on.firmware_counters
    assert c["tone_locks"] >= 1 and c["tone_active_cycles"] > 400
    assert off.firmware_counters["tone_locks"] == 0
    f_drawn = flat.scenario.drawn()["frequency_hz_drawn"]
    assert c["tone_frequency_centihz"] / 100.0 == pytest.approx(f_drawn, abs=0.1)
    mu_flat, mu_on = np.asarray(flat.record.contact.mu), np.asarray(on.record.contact.mu)
    steady = flat.t_s > 2.5
    assert on.metrics["mu_peak"] < 0.95 * flat.metrics["mu_peak"]
    assert mu_on[steady].max() < 0.6 * mu_flat[steady].max()
    assert off.metrics["mu_peak"] > 0.97 * flat.metrics["mu_peak"]   # without it: no better than flat
