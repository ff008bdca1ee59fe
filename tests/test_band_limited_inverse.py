"""The output stage's band-limited lag inverse + lead (issue 9: do no harm on fast content)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.app import FirmwareParams
from firmware_py.trajectory import BandLimitedInverse, LagCompensator

RATE_HZ = 200.0


def _default_stage():
    p = FirmwareParams()
    lag = LagCompensator(p.drive_bandwidth_hz, p.drive_damping, p.output_lead_s + p.drive_delay_s)
    k_v, k_a = lag.feedforward_gains(True)
    return p, BandLimitedInverse(p.output_band_hz, p.rate_hz, p.output_band_passthrough), k_v, k_a


def _drive_with_delay(p, f_hz, lead_s=None):
    """The firmware's drive model with the delay the lead covers (``lead_s``, default
    ``p.output_lead_s``, plus the drive's delay): x / u (complex)."""
    lead_s = p.output_lead_s if lead_s is None else lead_s
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    wn = 2 * np.pi * p.drive_bandwidth_hz
    return wn ** 2 / (s * s + 2 * p.drive_damping * wn * s + wn ** 2) * np.exp(-s * (lead_s + p.drive_delay_s))


@pytest.mark.parametrize("corner_hz, passthrough", [(1.5, 0.0), (2.5, 1.0), (3.0, 0.4)])
def test_step_matches_frequency_response(corner_hz, passthrough):
    """The scalar step driven by a sine settles to the amplitude and phase the response predicts."""
    stage = BandLimitedInverse(corner_hz, RATE_HZ, passthrough, n_legs=1)
    k_v, k_a = 0.12, 0.008
    for f in (0.4, 2.0, 7.0):
        w = 2 * math.pi * f
        t = np.arange(0.0, 8.0, 1.0 / RATE_HZ)
        x = 0.4 + 0.01 * np.sin(w * t)
        u = np.array([stage.step(0, xi, 0.01 * w * math.cos(w * ti), -0.01 * w * w * math.sin(w * ti), k_v, k_a)[0]
                      for xi, ti in zip(x, t)])
        settled = t > 4.0
        basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])[settled]
        c, *_ = np.linalg.lstsq(basis, u[settled], rcond=None)
        measured = complex(c[0], c[1]) / 0.01  # u = Im(F e^{jwt}) * A: sin coefficient Re F, cos Im F
        predicted = complex(stage.frequency_response([f], k_v, k_a)[0])
        assert abs(measured - predicted) < 0.02 * max(1.0, abs(predicted)), (f, measured, predicted)
        assert c[2] == pytest.approx(0.4 * (passthrough + (1 - passthrough)), abs=1e-6)  # DC gain 1
        stage.reset()


def test_default_faded_stage_never_amplifies_fast_content_and_unfaded_inverts_the_lag():
    p, stage, k_v, k_a = _default_stage()
    assert p.output_band_hz > 0.0
    high = np.linspace(6.0, 0.45 * RATE_HZ, 200)
    faded = stage.frequency_response(high, k_v, k_a)
    assert np.max(np.abs(faded)) <= 1.0
    unfaded = BandLimitedInverse(0.0, RATE_HZ).frequency_response(high, k_v, k_a)
    assert np.max(np.abs(unfaded)) > 5.0   # the plain inverse + lead amplifies it many times over
    # the unfaded inverse (what the open gate applies): below 2 Hz gain ~1 and the lag inverted
    low = np.array([0.25, 0.5, 1.0, 2.0])
    full = BandLimitedInverse(0.0, RATE_HZ).frequency_response(low, k_v, k_a) * _drive_with_delay(p, low)
    plain = _drive_with_delay(p, low)
    assert np.all(np.abs(full[:3] - 1.0) < 0.25 * np.abs(plain[:3] - 1.0)), np.abs(full - 1)
    assert np.all(np.abs(np.angle(full[:3])) < np.radians(6.0)), np.degrees(np.angle(full))
    assert np.all(np.abs(np.angle(full)) < 0.5 * np.abs(np.angle(plain))), np.degrees(np.angle(full))


def _sine_run(stage, f_hz, amplitude_m, duration_s, k_v=0.12, k_a=0.008):
    w = 2 * math.pi * f_hz
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    out, gates = [], []
    for ti in t:
        x = 0.4 + amplitude_m * math.sin(w * ti)
        v = amplitude_m * w * math.cos(w * ti)
        a = -amplitude_m * w * w * math.sin(w * ti)
        out.append((stage.step(0, x, v, a, k_v, k_a)[0], x + k_v * v + k_a * a))
        gates.append(stage.gate[0])
    return t, np.array(out), np.array(gates)


def test_gate_keeps_slow_motion_unfaded_and_fades_fast_content():
    p = FirmwareParams()
    stage = BandLimitedInverse(p.output_band_hz, RATE_HZ, p.output_band_passthrough, p.output_gate_hz,
                               p.output_gate_speed_m_s, n_legs=1)
    t, out, gates = _sine_run(stage, 0.5, 0.02, 6.0)   # a wave-like slow motion
    assert np.all(gates == 1.0)
    assert out[:, 0] == pytest.approx(out[:, 1], abs=1e-12)  # the full inverse + lead
    stage.reset()
    t, out, gates = _sine_run(stage, 8.0, 0.001, 3.0)  # vibration: 50 mm/s of fast leg speed
    closed = t > 0.5
    assert np.all(gates[closed] == 0.0)
    assert np.ptp(out[closed, 0]) < 0.5 * np.ptp(out[closed, 1])   # faded: far less than the plain stage
    assert np.ptp(out[closed, 0]) <= 2.0 * 0.001                  # and no more than the reference


def test_off_is_the_plain_inverse_and_priming_does_not_jump():
    off = BandLimitedInverse(0.0, RATE_HZ)
    assert off.step(2, 0.4, 0.1, 1.0, 0.12, 0.008) == pytest.approx((0.4 + 0.012 + 0.008, 0.1 + 0.12))
    stage = BandLimitedInverse(1.5, RATE_HZ, 0.0)
    u, u_v = stage.step(0, 0.4, 0.0, 0.0, 0.12, 0.008)
    assert (u, u_v) == pytest.approx((0.4, 0.0))   # primed at the steady state: no jump from 0
    stage.reset()
    assert stage.step(0, 0.35, 0.0, 0.0, 0.12, 0.008)[0] == pytest.approx(0.35)


@pytest.mark.parametrize("kwargs, match", [
    ({"corner_hz": -1.0}, "corner_hz"), ({"corner_hz": 100.0}, "corner_hz"),
    ({"corner_hz": math.nan}, "corner_hz"), ({"passthrough": 1.5}, "passthrough"),
    ({"rate_hz": 0.0}, "rate_hz"), ({"gate_hz": -1.0}, "gate_hz"),
    ({"gate_speed_m_s": (0.02, 0.01)}, "gate_speed_m_s"), ({"gate_window_s": 0.0}, "gate_window_s")])
def test_bad_parameters_raise(kwargs, match):
    args = {"corner_hz": 1.5, "rate_hz": RATE_HZ, "passthrough": 0.0} | kwargs
    with pytest.raises(ValueError, match=match):
        BandLimitedInverse(**args)


@pytest.mark.parametrize("key, value", [("output_band_hz", -0.5), ("output_band_passthrough", 2.0),
                                        ("output_gate_hz", 500.0), ("output_gate_speed_m_s", (0.03, 0.01))])
def test_firmware_params_reject_bad_band(key, value):
    with pytest.raises(ValueError, match=key):
        FirmwareParams(**{key: value})


def test_jerk_term_enters_the_command_and_its_rate():
    """k_j j is added to the command (and k_a j to its rate) on every path: off, faded, open gate."""
    off = BandLimitedInverse(0.0, RATE_HZ)
    assert off.step(0, 0.4, 0.1, 1.0, 0.12, 0.008, 20.0, 2e-4) == pytest.approx(
        (0.4 + 0.012 + 0.008 + 0.004, 0.1 + 0.12 + 0.16))
    # a sine through the faded stage settles to the response with the jerk's term
    stage = BandLimitedInverse(1.5, RATE_HZ, 0.0, n_legs=1)
    k_v, k_a, k_j = 0.12, 0.008, 2.3e-4
    for f in (0.5, 2.0):
        w = 2 * math.pi * f
        t = np.arange(0.0, 8.0, 1.0 / RATE_HZ)
        u = np.array([stage.step(0, 0.4 + 0.01 * math.sin(w * ti), 0.01 * w * math.cos(w * ti),
                                 -0.01 * w * w * math.sin(w * ti), k_v, k_a,
                                 -0.01 * w ** 3 * math.cos(w * ti), k_j)[0] for ti in t])
        settled = t > 4.0
        basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])[settled]
        c, *_ = np.linalg.lstsq(basis, u[settled], rcond=None)
        measured = complex(c[0], c[1]) / 0.01
        predicted = complex(stage.frequency_response([f], k_v, k_a, k_j)[0])
        assert abs(measured - predicted) < 0.02 * max(1.0, abs(predicted)), (f, measured, predicted)
        stage.reset()


def test_jerk_term_removes_the_lead_s_overshoot_at_the_drives_bandwidth():
    """With a 46 ms output lead (the default before the setpoints' jerk limit was raised) the
    second-order command x + k_v x' + k_a x'' over the drive and the delay it leads overshoots
    1.45x at 2 Hz (the Taylor lead's jerk term left out); with k_j (LagCompensator.jerk_gain)
    the unfaded command over the drive is within 3 % of 1 in gain up to 2 Hz (the phase within
    8 deg: the lead's fourth-order term)."""
    p = FirmwareParams()
    lag = LagCompensator(p.drive_bandwidth_hz, p.drive_damping, 0.046 + p.drive_delay_s)
    k_v, k_a = lag.feedforward_gains(True)
    k_j = lag.jerk_gain(True)
    low = np.array([0.5, 1.0, 1.5, 2.0])
    plain = BandLimitedInverse(0.0, RATE_HZ)
    without = plain.frequency_response(low, k_v, k_a) * _drive_with_delay(p, low, 0.046)
    with_jerk = plain.frequency_response(low, k_v, k_a, k_j) * _drive_with_delay(p, low, 0.046)
    assert abs(without[-1]) > 1.3
    assert np.all(np.abs(np.abs(with_jerk) - 1.0) < 0.03), np.abs(with_jerk)
    assert np.all(np.abs(np.angle(with_jerk)) < np.radians(8.0)), np.degrees(np.angle(with_jerk))
