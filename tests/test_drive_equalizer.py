"""The drive equaliser (firmware_py.trajectory.DriveEqualizer): identified drives of another lag
made to move as the reference drive the output stage was calibrated for (issue 9, item 4)."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.app import FirmwareParams
from firmware_py.filters import bilinear2
from firmware_py.trajectory import DriveEqualizer, LagCompensator
from hil.drive_model import DriveModel, DriveModelParams

DT = 0.005
REFERENCE = (3.0, 0.7)


def emulated(targets, bandwidth, damping, delay=0.004):
    """Positions at each SYNC of hil.drive_model's emulated drive fed ``targets`` (one leg)."""
    model = DriveModel(DriveModelParams(bandwidth_hz=bandwidth, damping=damping,
                                        transport_delay_s=delay), n_legs=1)
    model.reset(np.array([targets[0]]), 0.0)
    out = []
    for k, x in enumerate(targets):
        model.advance(k * DT)
        out.append(float(model.position[0]))
        model.set_target(k * DT, np.array([x]))
    return np.array(out)


def test_bilinear2_matches_the_continuous_section_well_below_nyquist():
    w = 2 * np.pi * 4.0
    b = bilinear2((0.0, 0.0, w * w), (1.0, 2 * 0.5 * w, w * w), 200.0)
    for f in (0.5, 2.0, 4.0, 8.0):
        s = 2j * np.pi * f
        z = np.exp(-2j * np.pi * f / 200.0)
        discrete = (b.b0 + b.b1 * z + b.b2 * z * z) / (1 + b.a1 * z + b.a2 * z * z)
        assert abs(discrete - w * w / (s * s + w * s + w * w)) < 0.02 * abs(discrete)  # warping ~(pi f / fs)^2


@pytest.mark.parametrize("bandwidth, damping, delay", [(5.0, 0.4, 0.004), (2.0, 1.0, 0.0015),
                                                       (4.0, 0.9, 0.0), (3.0, 0.7, 0.001)])
def test_an_equalised_drive_moves_as_the_reference_drive(bandwidth, damping, delay):
    """Against the HIL's emulated drives (an independent implementation): the drive fed E u
    follows the reference drive (4 ms of delay) fed u to a small fraction of the motion,
    unequalised it does not."""
    rng = np.random.default_rng(7)
    steps = np.repeat(rng.uniform(-0.004, 0.004, 40), 12)
    u = 0.39 + np.convolve(steps, np.ones(6) / 6, mode="same")   # steps smoothed over 30 ms
    eq = DriveEqualizer([(bandwidth, damping, 0.004 - delay)], REFERENCE, 1.0 / DT)
    assert eq.active
    e_u = np.array([eq.apply([x])[0] for x in u])
    reference = emulated(u, *REFERENCE, 0.004)
    equalised = emulated(e_u, bandwidth, damping, delay)
    plain = emulated(u, bandwidth, damping, delay)
    motion = np.std(reference)
    assert np.max(np.abs(equalised - reference)) < 0.03 * motion
    assert np.max(np.abs(plain - reference)) > 3.0 * np.max(np.abs(equalised - reference))


def test_reference_legs_pass_unchanged_priming_does_not_jump_and_the_stroke_holds():
    eq = DriveEqualizer([REFERENCE, (5.0, 0.4)], REFERENCE, 200.0, stroke_m=(0.27, 0.52))
    assert eq.active
    assert np.all(eq.frequency_response(0, [0.5, 5.0, 50.0]) == 1.0)
    first = eq.apply([0.4, 0.4])
    assert first[0] == 0.4 and first[1] == pytest.approx(0.4, abs=1e-12)   # primed: no jump
    for _ in range(600):   # 3 s: the reference's poles settle
        out = eq.apply([0.3, 0.3])
    assert out[0] == 0.3 and out[1] == pytest.approx(0.3, abs=1e-9)   # DC gain 1
    eq.reset()
    assert eq.apply([0.45, 0.45])[1] == pytest.approx(0.45, abs=1e-12)
    for _ in range(3):   # a target step near the stroke end: the equalised command stays inside
        out = eq.apply([0.2, 0.519])
    assert 0.27 <= out[1] <= 0.52
    assert not DriveEqualizer([REFERENCE] * 6, REFERENCE, 200.0).active
    delayed = DriveEqualizer([(3.0, 0.7, 0.0075)], REFERENCE, 200.0)   # 1.5 cycles
    out = [delayed.apply([x])[0] for x in (0.3, 0.3, 0.4, 0.4, 0.4)]
    assert out == pytest.approx([0.3, 0.3, 0.3, 0.35, 0.4])
    assert np.angle(delayed.frequency_response(0, [1.0])[0]) == pytest.approx(-2 * np.pi * 0.0075, rel=1e-3)
    # a faster drive's fast content is smoothed by (w_ref / wn)^2, a slower one's amplified
    assert abs(eq.frequency_response(1, [90.0])[0]) == pytest.approx((3.0 / 5.0) ** 2, rel=0.05)


@pytest.mark.parametrize("kwargs, match", [
    (dict(models=[(0.0, 0.7)]), "leg 1 bandwidth_hz"),
    (dict(models=[(3.0, -1.0)]), "leg 1 damping"),
    (dict(reference=(3.0,)), "reference"),
    (dict(rate_hz=0.0), "rate_hz"),
    (dict(stroke_m=(0.5, 0.3)), "stroke_m"),
    (dict(models=[(3.0, 0.7, -0.001)]), "leg 1 delay_s"),
])
def test_bad_parameters_raise(kwargs, match):
    args = dict(models=[(3.0, 0.7)], reference=REFERENCE, rate_hz=200.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        DriveEqualizer(**args)


def test_firmware_wiring_and_the_config_key():
    import can

    from firmware_py.app import Firmware, FirmwareConfig
    from hal.clock import SimulatedClock

    def firmware(**keys):
        bus = can.Bus(interface="virtual", channel="drive-equalizer-test")
        try:
            return Firmware(FirmwareConfig(firmware=FirmwareParams(**keys)), bus, SimulatedClock(0.0))
        finally:
            bus.shutdown()

    nominal = firmware()
    assert nominal.equalizer is None and nominal.delay_shift_s == 0.0   # the model is the reference
    fast = firmware(drive_bandwidth_hz=5.0, drive_damping=0.4, drive_delay_s=0.02)
    assert fast.equalizer is not None
    # the reference's lag inverse, led by the 16 ms of delay beyond the reference's on top of
    # its lead (the estimator's look-ahead unchanged)
    lead = FirmwareParams().output_lead_s + 0.004
    expected = LagCompensator(3.0, 0.7, lead + 0.016).feedforward_gains(True)
    assert fast._k_v_legs == pytest.approx([expected[0]] * 6) and fast._k_a_legs == pytest.approx([expected[1]] * 6)
    assert nominal._k_v_legs == pytest.approx([LagCompensator(3.0, 0.7, lead).feedforward_gains(True)[0]] * 6)
    assert fast.lookahead_s == nominal.lookahead_s
    spread = firmware(drive_leg_delay_s=(0.002, 0.004, 0.004, 0.004, 0.004, 0.008))
    assert spread.delay_shift_s == pytest.approx(0.004)   # all legs made the longest delay
    assert spread.equalizer is not None and spread._k_v_legs[0] > nominal._k_v_legs[0]
    assert [m[2] for m in spread.equalizer.models] == pytest.approx([0.006, 0.004, 0.004, 0.004, 0.004, 0.0])
    short = firmware(drive_delay_s=0.0)   # a shorter delay is made the reference's by delaying
    assert short.delay_shift_s == 0.0 and short.equalizer is not None
    own = firmware(drive_bandwidth_hz=5.0, drive_damping=0.4, output_reference_drive=())
    assert own.equalizer is None and own._k_v_legs[0] < nominal._k_v_legs[0]
    assert firmware(drive_bandwidth_hz=5.0, lag_compensation=False).equalizer is None
    for bad in ((3.0, 0.7), (3.0, 0.0, 0.004), (float("nan"), 0.7, 0.004), (3.0, 0.7, -0.001)):
        with pytest.raises(ValueError, match="output_reference_drive"):
            FirmwareParams(output_reference_drive=bad)
