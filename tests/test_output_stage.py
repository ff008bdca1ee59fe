"""The output stage as the drives realise it: the acceleration's shelf, the lag inverse and lead,
the band-limited inverse with its gate, the delay and the drive (``TrayRealisation``, the
supervisor's model of the firmware's legs; docs/OUTPUT_STAGE.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.app import FirmwareParams
from firmware_py.filters import BiquadChain, lowpass2, shelf1
from firmware_py.supervisor import TrayRealisation

OLD_STAGE = dict(lead_acceleration_hz=5.0, lead_acceleration_shelf_hz=())   # before the shelf


def stage(params: FirmwareParams, drive=None) -> TrayRealisation:
    """The planar output stage of ``params`` in front of ``drive`` (None: its reference drive)."""
    return TrayRealisation.of_output_stage(params, drive)


@pytest.mark.parametrize("f_hz", [0.4, 2.0, 3.3, 7.0])
@pytest.mark.parametrize("gate", [0.0, 0.5, 1.0])
def test_the_realised_response_is_what_its_steps_give(f_hz, gate):
    """frequency_response against a sine run through step() (steady state), two ways."""
    model = stage(FirmwareParams())
    dt = model.dt_s
    w = 2.0 * math.pi * f_hz
    periods = math.ceil(4.0 * f_hz)   # the phasor over whole periods after 4 s of settling
    t = np.arange(round((4.0 + periods / f_hz) / dt)) * dt
    out = np.array([model.step([math.sin(w * s)], [w * math.cos(w * s)], [-w * w * math.sin(w * s)], gate)[0][0]
                    for s in t])
    tail = np.arange(t.size) >= t.size - round(periods / f_hz / dt)
    measured = 2.0 * np.mean(out[tail] * np.exp(-1j * w * t[tail])) / -1j   # phasor of sin: -j
    predicted = model.frequency_response([f_hz], gate)[0]
    assert abs(measured) == pytest.approx(abs(predicted), rel=0.01)
    assert math.degrees(np.angle(measured / predicted)) == pytest.approx(0.0, abs=1.0)


def test_the_default_stage_keeps_slow_motion_and_does_not_double_the_drives_band():
    """Gate open (slow manoeuvres): whole and in phase below 0.5 Hz; at most 1.75x the reference
    at 1.5-10 Hz, where the old 5 Hz acceleration low-pass gave up to 2.45x."""
    slow = np.array([0.1, 0.3, 0.5])
    band = np.linspace(1.5, 10.0, 60)
    new = stage(FirmwareParams())
    h = new.frequency_response(slow, gate=1.0)
    assert np.all(np.abs(np.abs(h) - 1.0) < 0.01)
    assert np.all(np.abs(np.degrees(np.angle(h))) < 1.0)
    assert np.abs(new.frequency_response(band, gate=1.0)).max() <= 1.75
    old = stage(FirmwareParams(**OLD_STAGE))
    assert np.abs(old.frequency_response(band, gate=1.0)).max() > 2.3


@pytest.mark.parametrize("drive, new_max, old_min", [((4.0, 0.5, 0.004), 3.4, 5.0),
                                                     ((3.5, 0.58, 0.004), 2.5, 3.6),
                                                     ((4.0, 0.9, 0.012), 1.9, 2.8),
                                                     ((2.2, 0.9, 0.012), 0.95, 1.2)])
def test_drives_unlike_the_model_are_overdriven_less(drive, new_max, old_min):
    """The stage is calibrated for 3 Hz / 0.7: against faster, less damped drives it overdrives
    their resonance; the shelf takes about a third off the peak (2-8 Hz, gate open)."""
    band = np.linspace(2.0, 8.0, 50)
    new = np.abs(stage(FirmwareParams(), drive).frequency_response(band, gate=1.0)).max()
    old = np.abs(stage(FirmwareParams(**OLD_STAGE), drive).frequency_response(band, gate=1.0)).max()
    assert new <= new_max < old_min <= old
    assert new <= 0.77 * old


def test_the_acceleration_filter_of_each_form_and_setting():
    fs = 200.0
    f = np.array([0.0, 1.0, 3.0, 10.0, 40.0])
    planar = FirmwareParams()
    make = planar.lead_acceleration_filter()
    assert np.allclose(make().response(f, fs), shelf1(2.0, 5.7, fs).response(f, fs))
    both = FirmwareParams(lead_acceleration_hz=15.0).lead_acceleration_filter()()
    assert isinstance(both, BiquadChain)
    assert np.allclose(both.response(f, fs), shelf1(2.0, 5.7, fs).response(f, fs) * lowpass2(15.0, fs).response(f, fs))
    assert FirmwareParams(lead_acceleration_shelf_hz=()).lead_acceleration_filter() is None
    # the 6-DOF firmware keeps the 5 Hz low-pass its figures were measured with, unless told
    six = FirmwareParams(planner="fmpa3d").lead_acceleration_filter()()
    assert np.allclose(six.response(f, fs), lowpass2(5.0, fs).response(f, fs))
    inherit = FirmwareParams(planner="fmpa3d", lead_acceleration_3d_hz=None,
                             lead_acceleration_shelf_3d_hz=None).lead_acceleration_filter()()
    assert np.allclose(inherit.response(f, fs), make().response(f, fs))
    assert make() is not make()   # one filter (state) per leg


@pytest.mark.parametrize("key", ["lead_acceleration_shelf_hz", "lead_acceleration_shelf_3d_hz"])
@pytest.mark.parametrize("bad", [(5.7, 2.0), (0.0, 1.0), (2.0,), (2.0, 5.7, 9.0), (2.0, 150.0),
                                 (2.0, math.nan), (-1.0, 2.0)])
def test_a_bad_shelf_is_refused_with_its_key(key, bad):
    with pytest.raises(ValueError, match=f"firmware.{key}"):
        FirmwareParams(**{key: bad})


def test_a_stage_without_a_reference_drive_is_leg_1s_model():
    f = np.array([0.5, 3.0, 6.0])
    own = TrayRealisation.of_output_stage(FirmwareParams(output_reference_drive=()))
    ref = TrayRealisation.of_output_stage(FirmwareParams())   # the reference is the default model
    assert np.allclose(own.frequency_response(f, 1.0), ref.frequency_response(f, 1.0))
    slower = TrayRealisation.of_output_stage(FirmwareParams(output_reference_drive=(), drive_bandwidth_hz=2.0))
    assert not np.allclose(slower.frequency_response(f, 1.0), ref.frequency_response(f, 1.0))


def test_the_shelf_from_a_configuration_table():
    """As a user writes it: a TOML list, [] for none; a bad one is refused with the key's name."""
    from tools.config import ConfigError, config_from_dict

    fw = config_from_dict({"firmware": {"lead_acceleration_shelf_hz": [1.5, 4.0]}}).firmware
    assert np.allclose(fw.lead_acceleration_filter()().response([0.0, 3.0], 200.0),
                       shelf1(1.5, 4.0, 200.0).response([0.0, 3.0], 200.0))
    none = config_from_dict({"firmware": {"lead_acceleration_shelf_hz": [], "lead_acceleration_hz": 5.0}}).firmware
    assert np.allclose(none.lead_acceleration_filter()().response([3.0], 200.0), lowpass2(5.0, 200.0).response([3.0], 200.0))
    for bad in ([4.0, 1.5], "2, 5.7", [2.0, "x"]):
        with pytest.raises((ConfigError, ValueError), match="lead_acceleration_shelf_hz"):
            config_from_dict({"firmware": {"lead_acceleration_shelf_hz": bad}})
