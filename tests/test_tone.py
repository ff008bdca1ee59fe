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
    ph = SlidingPhasor(1.0 / f, n=2)
    t = 0.0
    while t < 1.0:
        t += 0.0025 * (1.0 + 0.2 * rng.uniform(-1, 1))   # a free-running 400 Hz unit
        x = amp * math.cos(w * t + phi0)
        ph.push(t, (offset + x, -2.0 * x), w * t)   # two channels sampled together
    assert ph.ready
    assert abs(ph.value(0)) == pytest.approx(amp, rel=0.02)
    assert cmath.phase(ph.value(0)) == pytest.approx(phi0, abs=0.03)
    assert ph.values()[1] == pytest.approx(-2.0 * ph.value(0))
    assert ph.mean(0) == pytest.approx(offset, abs=0.01)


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


class _CountingDetector(ToneDetector):
    """Counts the analyses it starts."""

    def __init__(self, *a, **kw):
        self.analyses = 0
        super().__init__(*a, **kw)

    def _analysis(self, buf, count):
        self.analyses += 1
        return super()._analysis(buf, count)


def test_the_detector_skips_its_analysis_on_a_quiet_band_and_decides_the_same():
    """Quiet noise: no analysis is run. A tone's onset out of that noise: the same lock, at the
    same cycle, with the same frequency, as a detector that analyses every time."""
    dt, g = 0.005, 9.81
    rng = np.random.default_rng(11)
    t = np.arange(0.0, 4.0, dt)
    quiet = 0.01 * rng.normal(size=t.size)            # well under mu_floor g = 0.15 m/s^2
    onset = np.clip((t - 1.5) / 0.5, 0.0, 1.0)
    signal = quiet + 0.3 * onset * np.sin(2 * np.pi * 6.2 * t)
    lazy = _CountingDetector(ToneParams(), dt, g)
    for x in quiet:
        lazy.push(float(x))
    assert lazy.analyses == 0 and not lazy.locked
    lazy, eager = _CountingDetector(ToneParams(), dt, g), _CountingDetector(ToneParams(), dt, g)
    eager.QUIET_SHARE = 0.0
    eager._quiet_energy = 0.0
    trace = []
    for x in signal:
        trace.append((lazy.push(float(x)), eager.push(float(x))))
        assert (lazy.locked, lazy.frequency_hz) == (eager.locked, eager.frequency_hz)
    assert lazy.locked and lazy.frequency_hz == pytest.approx(6.2, abs=0.1)
    assert all(a == b for a, b in trace)
    assert lazy.analyses < eager.analyses


_RIG_H_M = 0.45   # the object's height above the base centre the vehicle pitches about


def _canceller_rig(dt: float):
    """A canceller that assumes 3 Hz, 0.7, 4 ms drives, on six legs that are really 4 Hz, 0.5,
    10 ms: (canceller, legs, noise generator). The flat tray's force is the planar vehicle form,
    linearised."""
    jy = [0.3, -0.2, 0.5, 0.1, -0.4, 0.25]
    jz = [0.9, 0.8, 0.85, 0.95, 0.9, 0.8]

    def flat(f_y, f_z, alpha1):
        return f_y - alpha1 * _RIG_H_M, f_z

    tone = ToneCanceller(ToneParams(), dt, (jy, jz), [(3.0, 0.7, 0.004)] * 6, flat)
    legs = [_second_order_leg(4.0, 0.5, 0.010, dt) for _ in range(6)]
    return tone, legs, np.random.default_rng(2)


def test_canceller_converges_on_drives_unlike_its_model():
    """Drives at 4 Hz, damping 0.5, 10 ms (the firmware assumes 3 Hz, 0.7, 4 ms): the measured leg
    tone converges on the desired one through the model's path (filtered-x)."""
    dt = 0.005
    f0 = 7.0
    w = 2 * math.pi * f0
    h = _RIG_H_M
    tone, legs, rng = _canceller_rig(dt)
    pitch_amp, heave_amp = 0.0005, 0.0003
    measured = [0.0] * 6
    targets = [0.0] * 6
    history = []
    for n in range(int(6.0 / dt)):
        now = n * dt
        for k in range(2):   # a 400 Hz IMU
            ts = now - dt + (k + 1) * dt / 2
            rate = pitch_amp * w * math.cos(w * ts)
            f_y = 0.0 + 0.005 * rng.standard_normal()
            f_z = 9.81 - heave_amp * w * w * math.sin(w * ts + 1.0) + 0.005 * rng.standard_normal()
            tone.push_imu(ts, f_y, f_z, rate + 0.001 * rng.standard_normal())
        f_t = -h * (-pitch_amp * w * w * math.sin(w * now))
        tone.step(now, f_t, measured, now - dt)
        pos, _, _ = tone.offsets(now)
        targets = [0.35 + pos[i] for i in range(6)]
        measured = [0.35 + legs[i](targets[i] - 0.35) for i in range(6)]
        history.append((now, tone.authority, [abs(c) for c in tone.command],
                        [m / d if d else 0j for m, d in zip(tone._measured.values(), tone.desired)]))
    assert tone.locks == 1
    _, authority, _, ratio = history[-1]
    assert authority == 1.0
    for r in ratio:   # the measured leg tone is the desired one
        assert abs(r - 1.0) < 0.1, ratio
    # ... although the model's response is far from the drives'
    true = drive_response(w, 4.0, 0.5, 0.010 + dt)
    model = drive_response(w, 3.0, 0.7, 0.004 + dt)
    assert abs(abs(model / true) - 1.0) > 0.3   # half the gain
    assert tone.harm_releases == 0


def test_a_tone_weak_on_the_gyro_is_applied_and_a_stopped_tone_is_let_go():
    """A 3.5 Hz vibration, 0.8 mrad of pitch and 0.33 mm of heave: on the gyro the tone (12 mrad/s
    rms) is no larger than the noise (12 mrad/s rms), on f_z it is 30 times the noise (HIL
    vibration:300, world 3 of my weak set: 0.46 mrad, 3.5 Hz, the gyro at 200 Hz). Judged on the
    gyro alone the tone was called stopped while the authority rose and, the residual then no
    longer measured, stayed so (the code before: authority at most 0.017 for the rest of the
    run). Judged on every channel it is applied (authority 1); when the machine stops at 6 s,
    every channel's residual is the old tone and the authority falls to 0."""
    dt = 0.005
    f0 = 3.5
    w = 2 * math.pi * f0
    tone, legs, rng = _canceller_rig(dt)
    pitch_amp, heave_amp = 0.0008, 0.00033
    measured = [0.0] * 6
    authority = {}
    for n in range(int(8.0 / dt)):
        now = n * dt
        on = 1.0 if now < 6.0 else 0.0
        for k in range(2):   # a 400 Hz IMU
            ts = now - dt + (k + 1) * dt / 2
            rate = on * pitch_amp * w * math.cos(w * ts) + 0.012 * rng.standard_normal()
            f_z = 9.81 - on * heave_amp * w * w * math.sin(w * ts + 1.0) + 0.005 * rng.standard_normal()
            tone.push_imu(ts, 0.005 * rng.standard_normal(), f_z, rate)
        f_t = on * _RIG_H_M * pitch_amp * w * w * math.sin(w * now) + 0.002 * rng.standard_normal()
        tone.step(now, f_t, measured, now - dt)
        pos, _, _ = tone.offsets(now)
        measured = [0.35 + legs[i](pos[i]) for i in range(6)]
        authority[round(now, 3)] = tone.authority
    assert tone.locks >= 1
    assert authority[5.995] == 1.0, max(authority.values())
    assert authority[7.995] == 0.0


def test_a_new_tone_waits_for_the_old_ones_fade_and_is_judged_afresh():
    """The vibration's frequency jumps from 7 to 10 Hz. The old tone fades out at its own
    frequency (retuning the fading command to the new tone would play the old weights at the
    wrong frequency), and the new tone is locked with its learning and its harm judgement started
    afresh (kept, an old tone's seconds of learning let the new one be given up at once), then
    converges as the first did."""
    dt = 0.005
    h = _RIG_H_M
    tone, legs, rng = _canceller_rig(dt)
    pitch_amp, heave_amp = 0.0005, 0.0003
    measured = [0.0] * 6
    phase, t_prev = 0.0, 0.0
    fading, relocked = [], None
    for n in range(int(12.0 / dt)):
        now = n * dt
        w = 2 * math.pi * (7.0 if now < 6.0 else 10.0)
        for k in range(2):   # a 400 Hz IMU; the vibration's phase runs on through the jump
            ts = now - dt + (k + 1) * dt / 2
            ph = phase + w * (ts - t_prev)
            f_z = 9.81 - heave_amp * w * w * math.sin(ph + 1.0) + 0.005 * rng.standard_normal()
            tone.push_imu(ts, 0.005 * rng.standard_normal(), f_z,
                          pitch_amp * w * math.cos(ph) + 0.001 * rng.standard_normal())
        phase, t_prev = phase + w * (now - t_prev), now
        locks = tone.locks
        tone.step(now, h * pitch_amp * w * w * math.sin(phase), measured, now - dt)
        if tone._pending_hz and tone.authority > 0.0:
            fading.append(tone.omega / (2 * math.pi))
        if locks == 1 and tone.locks == 2:
            relocked = (tone.omega / (2 * math.pi), tone.error_ratio, tone._learnt_s)
        pos, _, _ = tone.offsets(now)
        measured = [0.35 + legs[i](pos[i]) for i in range(6)]
    assert fading and max(fading) < 7.5, fading   # the old tone fades at (about) its frequency
    assert relocked is not None and relocked[0] > 8.5 and relocked[1:] == (1.0, 0.0), relocked
    assert tone.locks == 2 and tone.harm_releases == 0
    assert tone.authority == 1.0 and abs(tone.omega / (2 * math.pi) - 10.0) < 0.05
    ratio = [m / d for m, d in zip(tone._measured.values(), tone.desired)]
    assert all(abs(r - 1.0) < 0.1 for r in ratio), ratio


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
    assert not ToneParams(planners=("fmpa3", "unactuated")).runs_with("unactuated")
    assert ToneParams().runs_with("fmpa3")
    assert not ToneParams(enabled=False).runs_with("fmpa3")
    assert not ToneParams().runs_with("washout")


def _hil(spec, planner, tone_enabled):
    from tools.config import config_from_dict
    from tools.hil import run_hil_spec
    config = config_from_dict({"firmware": {"tone": {"enabled": tone_enabled}}})
    return run_hil_spec(spec, planner, config, seed=3)


def test_hil_vibration_with_the_canceller():
    """vibration:401 (not a tuning case), HIL seed 3: the tone is locked once and cancelled once
    its frequency has settled. The run's peak is the onset (before three periods are seen), which
    the canceller must not make worse; the steady part it must cut to well under the flat tray's."""
    flat = _hil("vibration:401", "unactuated", True)   # the flat tray never runs the canceller
    assert flat.firmware_counters["tone_locks"] == 0
    off = _hil("vibration:401", "fmpa3", False)
    on = _hil("vibration:401", "fmpa3", True)
    c = on.firmware_counters
    assert c["tone_locks"] >= 1 and c["tone_active_cycles"] > 400 and c["tone_harm_releases"] == 0
    assert off.firmware_counters["tone_locks"] == 0
    f_drawn = flat.scenario.drawn()["frequency_hz_drawn"]
    assert c["tone_frequency_centihz"] / 100.0 == pytest.approx(f_drawn, abs=0.05)
    mu_flat, mu_on, mu_off = (np.asarray(r.record.contact.mu) for r in (flat, on, off))
    steady = flat.t_s > 2.5
    assert on.metrics["mu_peak"] <= 1.005 * min(flat.metrics["mu_peak"], off.metrics["mu_peak"])
    assert mu_on[steady].max() < 0.6 * mu_flat[steady].max()
    assert mu_off[steady].max() > 0.9 * mu_flat[steady].max()   # without it the planner leaves it


def test_hil_rough_floor_the_canceller_costs_nothing():
    """rough:401 at the default 1.5 m/s (not a tuning case): a rough floor's pitch has narrow-band
    stretches the detector may lock on, but the canceller acts only on a phasor that stands
    still, so the run is within half a percent of the one without it."""
    off = _hil("rough:401", "fmpa3", False)
    on = _hil("rough:401", "fmpa3", True)
    assert on.metrics["mu_peak"] <= 1.005 * off.metrics["mu_peak"]
