"""Tests of firmware_py.filters: the biquads behind the planners' band splits."""
from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from hypothesis import given, settings, strategies as st

from firmware_py.filters import (Biquad, BiquadChain, QuietInput, SmallSignalShrink, SpectralGate, highpass1,
                                 highpass2, lowpass1, lowpass2, lowpass2_rate, shelf1, soft_shrink)

FS = 200.0
MINUS_3DB = 1.0 / math.sqrt(2.0)


def response(f: Biquad, f_hz: float, fs_hz: float = FS) -> complex:
    """Frequency response H(e^{jw}) from the coefficients."""
    z1 = cmath.exp(-2j * math.pi * f_hz / fs_hz)
    return (f.b0 + f.b1 * z1 + f.b2 * z1 * z1) / (1.0 + f.a1 * z1 + f.a2 * z1 * z1)


def measured_gain(make, f_hz: float, fs_hz: float = FS, seconds: float = 20.0) -> float:
    """Amplitude ratio of a sine run through the filter, after the transient."""
    filt = make()
    n = int(seconds * fs_hz)
    t = np.arange(n) / fs_hz
    x = np.sin(2 * math.pi * f_hz * t)
    y = np.array([filt(v) for v in x])
    tail = slice(n // 2, n)
    return math.sqrt(np.mean(y[tail] ** 2) / np.mean(x[tail] ** 2))


@pytest.mark.parametrize("fc,fs", [(1.0, 200.0), (3.0, 200.0), (0.3, 200.0), (20.0, 100.0), (45.0, 100.0)])
@pytest.mark.parametrize("design", [lowpass2, highpass2, lowpass1, highpass1])
def test_minus_3db_at_the_corner(design, fc, fs):
    """Butterworth damping (and first order): |H| = 1/sqrt(2) at the corner at any sample rate
    (pre-warping), within 2 %."""
    f = design(fc, fs)
    assert abs(response(f, fc, fs)) == pytest.approx(MINUS_3DB, rel=0.02)


@pytest.mark.parametrize("design,fc", [(lowpass2, 3.0), (highpass2, 1.0), (lowpass1, 2.0), (highpass1, 0.5)])
def test_minus_3db_measured_by_simulation(design, fc):
    assert measured_gain(lambda: design(fc, FS), fc) == pytest.approx(MINUS_3DB, rel=0.02)


def test_dc_gain_and_roll_off():
    for fc in (0.3, 1.0, 3.0):
        lp, hp = lowpass2(fc, FS), highpass2(fc, FS)
        assert abs(response(lp, 0.0)) == pytest.approx(1.0, abs=1e-12)
        assert abs(response(hp, 0.0)) == pytest.approx(0.0, abs=1e-12)
        assert abs(response(lowpass1(fc, FS), 0.0)) == pytest.approx(1.0, abs=1e-12)
        assert abs(response(highpass1(fc, FS), 0.0)) == pytest.approx(0.0, abs=1e-12)
        # a decade away: second order -40 dB, first order -20 dB
        assert 0.007 < abs(response(lp, 10 * fc)) < 0.0105  # the bilinear map steepens it near Nyquist
        assert abs(response(hp, fc / 10)) == pytest.approx(0.01, rel=0.1)
        assert abs(response(hp, 0.49 * FS)) == pytest.approx(1.0, abs=0.01)
    # pass band: a constant input settles to 1x (low-pass) and 0x (high-pass)
    lp, hp = lowpass2(2.0, FS), highpass2(2.0, FS)
    for _ in range(2000):
        y_lp, y_hp = lp(3.5), hp(3.5)
    assert y_lp == pytest.approx(3.5, abs=1e-9)
    assert y_hp == pytest.approx(0.0, abs=1e-9)


def test_damping_parameter_shapes_the_response():
    # zeta = 1 (critically damped): the corner gain is 1/2, not 1/sqrt(2)
    assert abs(response(lowpass2(1.0, FS, zeta=1.0), 1.0)) == pytest.approx(0.5, rel=1e-9)
    assert abs(response(highpass2(1.0, FS, zeta=1.0), 1.0)) == pytest.approx(0.5, rel=1e-9)
    # a step into a critically damped low-pass does not overshoot, a lightly damped one does
    for zeta, overshoots in ((1.0, False), (0.3, True)):
        f = lowpass2(2.0, FS, zeta)
        peak = max(f(1.0) for _ in range(1000))
        assert (peak > 1.01) is overshoots


@pytest.mark.parametrize("design", [lowpass2, highpass2, lowpass1, highpass1])
@pytest.mark.parametrize("x0", [0.0, 9.81, -3.2])
def test_reset_gives_steady_state(design, x0):
    f = design(1.5, FS)
    f.reset(x0)
    expected = x0 if design in (lowpass2, lowpass1) else 0.0
    for _ in range(50):
        assert f(x0) == pytest.approx(expected, abs=1e-12)


def test_reset_after_use_forgets_history():
    f = lowpass2(1.0, FS)
    for v in np.sin(np.arange(300)):
        f(v)
    f.reset(0.0)
    assert f(0.0) == 0.0 and f.s1 == 0.0 and f.s2 == 0.0


@pytest.mark.parametrize("design", [lowpass2, highpass2, lowpass1, highpass1])
@pytest.mark.parametrize("fc", [0.0, -1.0, 100.0, 150.0, math.nan, math.inf])
def test_bad_corner_frequency_rejected(design, fc):
    with pytest.raises(ValueError, match="corner frequency"):
        design(fc, FS)


def test_biquad_is_a_direct_form_ii_transposed_section():
    """Impulse response of y[n] = x[n] + 0.5 x[n-1] - 0.25 y[n-1] (by hand)."""
    f = Biquad(1.0, 0.5, 0.0, 0.25, 0.0)
    out = [f(1.0), f(0.0), f(0.0), f(0.0)]
    np.testing.assert_allclose(out, [1.0, 0.25, -0.0625, 0.015625])


def _gate_run(gate, signal):
    return np.array([gate.step(v) for v in signal])


def test_spectral_gate_stays_open_below_its_corner_and_closes_on_a_sustained_band():
    fs = 200.0
    t = np.arange(0.0, 3.0, 1.0 / fs)
    # 1 Hz at 2 m/s^2 (a vehicle's manoeuvre) is far below a 4 Hz corner: stays open
    slow = _gate_run(SpectralGate(4.0, fs, 0.15, 0.3, attack_s=0.05), 2.0 * np.cos(2 * math.pi * 1.0 * t))
    assert slow.min() == 1.0
    # 8 Hz at 0.6 m/s^2 rms (a vibrating floor): closed within a few attack times, and stays closed
    fast = _gate_run(SpectralGate(4.0, fs, 0.15, 0.3, attack_s=0.05),
                     0.6 * math.sqrt(2) * np.sin(2 * math.pi * 8.0 * t))
    closed_at = t[np.argmax(fast == 0.0)]
    assert fast[-1] == 0.0 and closed_at < 0.2 and np.all(fast[t > 0.3] == 0.0)


def test_spectral_gate_weight_is_linear_in_rms_between_the_thresholds():
    fs = 200.0
    gate = SpectralGate(4.0, fs, 0.2, 0.4, attack_s=0.05, release_s=0.05)
    t = np.arange(0.0, 3.0, 1.0 / fs)
    w = _gate_run(gate, 0.3 * math.sqrt(2) * np.sin(2 * math.pi * 20.0 * t))  # 0.3 rms, well above 4 Hz
    assert abs(np.mean(w[t > 2.0]) - 0.5) < 0.08  # halfway between 0.2 and 0.4


def test_spectral_gate_short_burst_barely_moves_it_and_release_reopens():
    fs = 200.0
    gate = SpectralGate(4.0, fs, 0.15, 0.3, attack_s=0.1, release_s=0.5)
    burst = np.zeros(int(2.0 * fs))
    burst[100] = 1.0  # one 1 m/s^2 sample: a spike, not a band
    w = _gate_run(gate, burst)
    assert w.min() > 0.5 and w[-1] == 1.0  # never closes, and opens again
    t = np.arange(0.0, 4.0, 1.0 / fs)
    sustained = np.where(t < 1.0, 1.0 * np.sin(2 * math.pi * 10.0 * t), 0.0)
    w = _gate_run(gate, sustained)
    assert w[int(0.9 * fs)] == 0.0 and w[-1] == 1.0  # closed during, open again after the release


def test_spectral_gate_reset_and_bad_parameters():
    gate = SpectralGate(4.0, 200.0, 0.1, 0.2, n_channels=2)
    gate.step(5.0, 5.0)  # first sample primes the filters: a constant input is no band
    assert gate.step(5.0, 5.0) == 1.0 and gate.power == 0.0
    gate.reset()
    assert gate.weight == 1.0 and gate.power == 0.0
    for kwargs, match in (({"rms_lo": 0.3, "rms_hi": 0.2}, "0 <= lo < hi"),
                          ({"rms_lo": -1.0, "rms_hi": 0.2}, "0 <= lo < hi"),
                          ({"attack_s": 0.0}, "attack_s"), ({"release_s": math.nan}, "release_s"),
                          ({"n_channels": 0}, "n_channels")):
        args = {"rms_lo": 0.1, "rms_hi": 0.2, **kwargs}
        with pytest.raises(ValueError, match=match):
            SpectralGate(4.0, 200.0, **args)
    with pytest.raises(ValueError, match="corner"):
        SpectralGate(150.0, 200.0, 0.1, 0.2)


def test_quiet_input_passes_the_input_while_open_and_blends_to_its_low_band_when_shut():
    """QuietInput (the 6-DOF planners' quiet gate): a quiet gate signal leaves the input as it
    is; a sustained 8 Hz band on the gate signal shuts the gate and the output is then the
    input's 0.1 Hz low band (the step's fast part gone); off (quiet_gate_hz = 0) is None."""
    from types import SimpleNamespace

    fs = 200.0
    keys = SimpleNamespace(quiet_gate_hz=4.0, quiet_gate_m_s2=(0.15, 0.3), quiet_band_hz=0.1,
                           quiet_attack_s=0.05, quiet_release_s=1.0)
    gate = QuietInput.from_params(keys, fs, 2, 1)
    for k in range(200):
        w, x = gate.step([1.0 + 0.01 * k, -2.0], 0.0)
        assert w == 1.0 and x == [1.0 + 0.01 * k, -2.0]
    t = np.arange(400) / fs
    for tk in t:
        w, x = gate.step([5.0, -2.0], 1.0 * math.sin(2 * math.pi * 8.0 * tk))
    assert w == 0.0 and gate.open_min == 0.0
    assert 1.0 < x[0] < 3.5 and x[1] == pytest.approx(-2.0)   # the low band of the 1 -> 5 step
    assert QuietInput.from_params(SimpleNamespace(**{**vars(keys), "quiet_gate_hz": 0.0}), fs, 2, 1) is None


@pytest.mark.parametrize("f_c", [0.5, 1.0, 3.0])
def test_lowpass2_rate_is_the_derivative_of_lowpass2_and_starts_at_rest(f_c):
    """lowpass2_rate(f) on a signal = d/dt of lowpass2(f) on it: two ways, the frequency response
    (j w times the low-pass's, to the bilinear map's warp) and a sampled chirp against the
    low-pass's own output differenced (the trapezoidal rule, exact); at rest on a constant."""
    lp, rate = lowpass2(f_c, FS), lowpass2_rate(f_c, FS)
    for fq in (0.1, f_c, 2.0 * f_c, 10.0):
        # the bilinear derivative is 2 fs tanh(j w / (2 fs)) = j 2 fs tan(w / (2 fs)): j w at low f
        d = 2j * FS * math.tan(math.pi * fq / FS)
        assert rate.response(fq, FS) == pytest.approx(d * lp.response(fq, FS), rel=1e-9)
        if fq <= FS / 20:
            assert abs(rate.response(fq, FS)) == pytest.approx(2 * math.pi * fq * abs(lp.response(fq, FS)), rel=0.01)
    t = np.arange(int(8 * FS)) / FS
    x = np.sin(2 * math.pi * (0.2 * t + 0.3 * t * t))          # 0.2 -> 5 Hz
    y_lp = np.array([lp(v) for v in x])
    y_rate = np.array([rate(v) for v in x])
    # the bilinear map is the trapezoidal rule: the mean of two steps' rates is their difference
    step_difference = np.diff(y_lp) * FS
    trapezoid = 0.5 * (y_rate[1:] + y_rate[:-1])
    assert np.max(np.abs(trapezoid - step_difference)) <= 1e-9 * np.max(np.abs(step_difference))
    rate.reset(3.0)
    assert [rate(3.0) for _ in range(4)] == pytest.approx([0.0] * 4, abs=1e-12)
    assert rate.b1 == 0.0 and rate.b0 == -rate.b2      # DC gain 0


def test_quiet_input_derives_a_rate_channel_from_its_integral():
    """QuietInput with ``derived_channels``: a derived channel's low band is the derivative of
    its integral's low band. A shock whose differenced rate lost part of itself (an estimator
    re-initialised at 0 in the middle of it) leaves a false steady rate in a low-pass of the rate,
    none in the derived band, since the integral (the measured omega) came back to 0. Open, the
    input passes as it is; bad indices and a missing integral are refused."""
    from types import SimpleNamespace

    fs = 200.0
    keys = SimpleNamespace(quiet_gate_hz=3.0, quiet_gate_m_s2=(0.1, 0.16), quiet_band_hz=0.5,
                           quiet_attack_s=0.05, quiet_release_s=1.0)
    plain = QuietInput.from_params(keys, fs, 2, 1)
    derived = QuietInput.from_params(keys, fs, 2, 1, derived_channels=(1,))
    # omega: a 0.2 s pulse of rate (a sill's pitch: up and back), alpha its difference with a
    # 40 ms stretch zeroed (the estimate re-initialised); the gate is shut by a steady 8 Hz band
    n = int(8 * fs)
    t = np.arange(n) / fs
    omega = np.where((t > 1.0) & (t < 1.2), 0.2 * np.sin(math.pi * (t - 1.0) / 0.2) ** 2, 0.0)
    alpha = np.gradient(omega, 1.0 / fs)
    zeroed = (t > 1.1) & (t < 1.14)
    lost = -np.sum(alpha[zeroed]) / fs
    alpha[zeroed] = 0.0
    out_plain, out_derived = [], []
    for k in range(n):
        band = math.sin(2 * math.pi * 8.0 * t[k])
        out_plain.append(plain.step([0.0, alpha[k]], band)[1][1])
        w, x = derived.step([0.0, alpha[k]], band, integrals=(omega[k],))
        out_derived.append(x[1])
    assert w == 0.0
    # what each low band integrates to (the rate change it tells the planner of): the measured
    # omega came back to 0, the differenced alpha lost ~0.07 rad/s in the zeroed stretch
    assert np.sum(out_plain) / fs == pytest.approx(lost, rel=0.05)              # a false push
    assert abs(np.sum(out_derived) / fs) < 0.02 * lost
    open_gate = QuietInput.from_params(keys, fs, 2, 1, derived_channels=(1,))
    assert open_gate.step([1.0, 2.0], 0.0, integrals=(5.0,)) == (1.0, [1.0, 2.0])
    for bad in ((2,), (-1,), (1, 1), (0.5,)):
        with pytest.raises(ValueError, match="derived_channels"):
            QuietInput.from_params(keys, fs, 2, 1, derived_channels=bad)
    with pytest.raises(ValueError, match="integrals"):
        derived.step([0.0, 0.0], 0.0)


@pytest.mark.parametrize("pole, zero", [(2.0, 5.7), (0.5, 1.0), (10.0, 40.0)])
def test_shelf_is_whole_at_dc_pole_over_zero_far_above_and_matches_the_analog_shelf(pole, zero):
    f = shelf1(pole, zero, FS)
    assert abs(response(f, 0.0)) == pytest.approx(1.0, abs=1e-12)
    assert abs(response(f, FS / 2)) == pytest.approx(math.tan(math.pi * pole / FS) / math.tan(math.pi * zero / FS),
                                                     rel=1e-9)
    for fq in (0.5 * pole, pole, math.sqrt(pole * zero), zero, 2.0 * zero):
        # pre-warped: the analog shelf at tan-scaled frequencies (exact at each corner)
        x = math.tan(math.pi * fq / FS)
        analog = abs((1 + 1j * x / math.tan(math.pi * zero / FS)) / (1 + 1j * x / math.tan(math.pi * pole / FS)))
        assert abs(response(f, fq)) == pytest.approx(analog, rel=1e-9)
        if fq <= FS / 10:   # and the analog shelf itself well below Nyquist
            assert abs(response(f, fq)) == pytest.approx(abs((1 + 1j * fq / zero) / (1 + 1j * fq / pole)), rel=0.05)
    assert measured_gain(lambda: shelf1(pole, zero, FS), pole) == pytest.approx(abs(response(f, pole)), rel=0.01)
    assert abs(f.response(pole, FS) - response(f, pole)) < 1e-12


def test_shelf_refuses_corners_outside_nyquist():
    for pole, zero in ((0.0, 5.0), (2.0, 100.0), (-1.0, 5.0)):
        with pytest.raises(ValueError):
            shelf1(pole, zero, FS)


def test_a_chain_is_its_sections_in_series_and_resets_to_their_steady_state():
    a, b = shelf1(2.0, 5.7, FS), lowpass2(15.0, FS)
    chain = BiquadChain(shelf1(2.0, 5.7, FS), lowpass2(15.0, FS))
    x = np.random.default_rng(3).normal(size=200)
    assert [chain(v) for v in x] == pytest.approx([b(a(v)) for v in x], abs=1e-15)
    for fq in (0.0, 1.0, 7.0, 60.0):
        assert chain.response(fq, FS) == pytest.approx(response(shelf1(2.0, 5.7, FS), fq) * response(lowpass2(15.0, FS), fq))
    chain.reset(2.5)
    assert [chain(2.5) for _ in range(5)] == pytest.approx([2.5] * 5, abs=1e-12)
    with pytest.raises(ValueError):
        BiquadChain()


# ---- the small-signal shrink (do no harm on small fast content) ----


def test_soft_shrink_passes_large_deviations_and_takes_small_ones_away():
    d = 0.1
    assert soft_shrink(1.0, d)[0] == pytest.approx(0.990099, rel=1e-6)   # 10 delta: 0.99 of it
    assert soft_shrink(d, d)[0] == pytest.approx(0.5 * d)
    assert soft_shrink(d / 3.0, d)[0] == pytest.approx(0.1 * d / 3.0)
    assert soft_shrink(0.0, d) == (0.0, 0.0)
    assert soft_shrink(0.3, 0.0) == (0.3, 1.0)   # 0: the identity


@settings(max_examples=200, deadline=None)
@given(st.floats(-50.0, 50.0, allow_nan=False), st.floats(1e-3, 5.0))
def test_soft_shrink_is_odd_below_its_input_and_its_slope_is_the_derivative(e, d):
    y, slope = soft_shrink(e, d)
    assert soft_shrink(-e, d)[0] == -y
    assert abs(y) <= abs(e) and y * e >= 0.0
    h = 1e-6 * max(d, abs(e))
    numeric = (soft_shrink(e + h, d)[0] - soft_shrink(e - h, d)[0]) / (2 * h)
    assert slope == pytest.approx(numeric, rel=1e-5, abs=1e-8)
    assert 0.0 <= slope <= 9.0 / 8.0 + 1e-12   # steepest at e = sqrt(3) delta


def test_small_signal_shrink_takes_a_small_wobble_away_passes_a_step_at_once_and_keeps_scale_0():
    """Scales (0.1, 0): a 6 Hz wobble of 0.03 on 9.81 comes out of the first channel at about a
    tenth of its size around its baseline, and of the second (scale 0) as it is; a 2.0 step on
    the first passes at once (no lag: the step's first sample is 0.99 of it), with slope ~1."""
    fs = 200.0
    shrink = SmallSignalShrink((0.1, 0.0), 0.1, fs)
    out = []
    for k in range(800):
        wobble = 0.03 * math.sin(2 * math.pi * 6.0 * k / fs)
        out.append(shrink.step([9.81 + wobble, wobble]))
    out = np.array(out[400:])
    assert np.max(np.abs(out[:, 0] - 9.81)) < 0.15 * 0.03
    assert np.max(np.abs(out[:, 1])) == pytest.approx(0.03, rel=0.02)
    assert 0.0 <= shrink.gain[0] < 0.3 and shrink.gain[1] == 1.0
    first = shrink.step([9.81 + 2.0, 0.0])[0]
    assert first - 9.81 > 0.99 * 2.0 - 0.005 and shrink.gain[0] == pytest.approx(1.0, abs=0.01)


def test_small_signal_shrink_refuses_bad_scales():
    for bad in ((), (0.1, -1.0), (float("nan"),), (float("inf"),)):
        with pytest.raises(ValueError, match="small-signal"):
            SmallSignalShrink(bad, 0.1, 200.0)
