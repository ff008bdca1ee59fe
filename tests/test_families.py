"""Generated scenario families (hil/families.py): determinism, spectrum, geometry, smoothness, specs."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import welch

from hil.families import (FAMILY_NAMES, ISO8608_GD_N0_M3, FamilyParams, RoughParams, SillParams,
                          iso8608_psd, make_family, parse_family_spec)
from hil.vehicle import ScenarioError, ScenarioParams, load_scenario
from tools.cli import main
from tools.config import ConfigError, config_from_dict


def _grid(sc, dt=0.002):
    return np.arange(sc.t_start_s, sc.t_end_s, dt)


@pytest.mark.parametrize("name", FAMILY_NAMES)
def test_same_seed_same_trajectory_other_seed_other(name):
    t = _grid(load_scenario(f"{name}:5"))
    a = load_scenario(f"{name}:5").sample(t)
    b = load_scenario(f"{name}:5").sample(t)
    c = load_scenario(f"{name}:6").sample(t)
    for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
        assert np.array_equal(x, y)
    assert not np.array_equal(a.q, c.q)


@pytest.mark.parametrize("name", FAMILY_NAMES)
@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_derivatives_are_analytic_and_consistent(name, seed):
    """qd and qdd agree with central differences of q and qd: the trajectory is C2 (no steps in
    acceleration that a difference would show as spikes), starting at rest on level floor."""
    sc = load_scenario(f"{name}:{seed}")
    h = 1e-5
    t = np.arange(sc.t_start_s + h, sc.t_end_s - h, 0.003)
    m, mp, mm = sc.sample(t), sc.sample(t + h), sc.sample(t - h)
    scale_v = np.max(np.abs(m.qd), axis=0) + 1e-9
    scale_a = np.max(np.abs(m.qdd), axis=0) + 1e-9
    assert np.all(np.max(np.abs((mp.q - mm.q) / (2 * h) - m.qd), axis=0) <= 1e-3 * scale_v + 1e-9)
    assert np.all(np.max(np.abs((mp.qd - mm.qd) / (2 * h) - m.qdd), axis=0) <= 2e-3 * scale_a + 1e-9)
    # continuity of the acceleration: the largest change over one fine step is about half the
    # largest over two (a step in acceleration would give the same change over both)
    fine = np.arange(sc.t_start_s, min(sc.t_end_s, 4.0), 1e-4)
    acc = sc.sample(fine).qdd
    one = np.max(np.abs(acc[1:] - acc[:-1]), axis=0)
    two = np.max(np.abs(acc[2:] - acc[:-2]), axis=0)
    assert np.all(one <= 0.6 * two + 1e-12)
    start = sc.sample(np.array([sc.t_start_s]))
    assert abs(start.q[0, 1]) < 1e-12 and abs(start.q[0, 2]) < 1e-12  # starts on the level


@pytest.mark.parametrize("iso_class", ["A", "B", "C"])
def test_rough_floor_matches_iso8608_class(iso_class):
    """The profile's PSD (Welch) over octave bands carries the power of Gd(n) within a factor 1.6,
    and the classes differ by a factor 4 of Gd(n0)."""
    p = RoughParams(iso_class=iso_class, components=400)
    sc = make_family("rough", 11, FamilyParams(rough=p))
    dx = 0.05
    x = np.arange(0.0, 1600.0, dx)
    z = sc.profile(x)[0]
    n, psd = welch(z, fs=1.0 / dx, nperseg=2**13)
    gd0 = ISO8608_GD_N0_M3[iso_class]
    for lo in (0.1, 0.2, 0.4, 0.8, 1.6):
        band = (n >= lo) & (n < 2 * lo)
        measured = np.trapezoid(psd[band], n[band])
        expected = np.trapezoid(iso8608_psd(n[band], gd0), n[band])
        assert expected / 1.6 <= measured <= expected * 1.6, (lo, measured, expected)
    # Gd(n0) and w read back from a straight-line fit in log-log of the third-octave band means
    # (a line spectrum: single Welch bins between the lines are empty)
    edges = 0.08 * 2.0 ** (np.arange(17) / 3.0)
    centres, means = [], []
    for lo, hi in zip(edges, edges[1:]):
        band = (n >= lo) & (n < hi)
        centres.append(math.sqrt(lo * hi))
        means.append(np.trapezoid(psd[band], n[band]) / (n[band][-1] - n[band][0]))
    slope, icpt = np.polyfit(np.log(np.array(centres) / 0.1), np.log(means), 1)
    assert slope == pytest.approx(-2.0, abs=0.2)
    assert gd0 / 1.6 <= math.exp(icpt) <= gd0 * 1.6


def test_rough_wheelbase_turns_profile_into_pitch_and_heave():
    """Heave is the axles' mean, pitch their difference over the wheelbase (checked at the floor)."""
    sc = load_scenario("rough:3")
    t = np.linspace(2.0, 8.0, 301)
    m = sc.sample(t)
    x = sc.p.speed_m_s * t
    zf, zr = sc.floor(x + 0.4)[0], sc.floor(x - 0.4)[0]
    assert np.allclose(m.q[:, 1], 0.5 * (zf + zr), atol=1e-15)
    assert np.allclose(np.tan(m.q[:, 2]), (zf - zr) / 0.8, atol=1e-14)
    assert np.allclose(m.q[:, 0], x) and np.allclose(m.qd[:, 0], 1.5)


def test_sill_geometry():
    """Exact bump (spread 0): height, length and flat top as configured; the front axle then the
    rear one lift the vehicle by half the height and pitch it by atan(h / wheelbase)."""
    p = SillParams(height_m=0.01, length_m=0.3, top_m=0.1, spread=0.0, speed_m_s=0.5, duration_s=8.0)
    sc = make_family("sill", 4, FamilyParams(sill=p))
    (start, h, length, top), = sc.bumps
    assert (h, length, top) == (0.01, 0.3, 0.1) and 1.0 <= start <= 2.5
    x = np.linspace(start - 0.5, start + 0.8, 13001)
    z = sc.floor(x)[0]
    assert z.max() == pytest.approx(0.01, abs=1e-12)
    assert np.all(z[x <= start] == 0) and np.all(z[x >= start + length] == 0)
    on_top = x[np.isclose(z, 0.01, atol=1e-12)]
    assert on_top.min() == pytest.approx(start + 0.1, abs=2e-3)
    assert on_top.max() - on_top.min() == pytest.approx(0.1, abs=4e-3)
    m = sc.sample(np.linspace(0.0, 8.0, 16001))
    assert m.q[:, 1].max() == pytest.approx(0.005, abs=1e-9)  # one axle on top
    assert m.q[:, 2].max() == pytest.approx(math.atan(0.01 / 0.8), abs=1e-9)
    assert m.q[:, 2].min() == pytest.approx(-math.atan(0.01 / 0.8), abs=1e-9)


def test_spread_draws_within_bounds_and_cable_protector_hump():
    p = SillParams(count=5, spread=0.25, top_m=0.0)
    sc = make_family("sill", 9, FamilyParams(sill=p))
    heights = np.array([b[1] for b in sc.bumps])
    assert np.all((heights >= 0.006) & (heights <= 0.010)) and np.ptp(heights) > 0
    assert all(b[3] == 0.0 for b in sc.bumps)
    starts = [b[0] for b in sc.bumps]
    assert all(b - a > 0 for a, b in zip(starts, starts[1:]))


def test_accel_reaches_speed_with_drawn_peak_and_jerk_and_stops():
    sc = load_scenario("accel:2")
    t = np.arange(0.0, sc.t_end_s, 1e-4)
    m = sc.sample(t)
    a = m.qdd[:, 0]
    assert a.max() == pytest.approx(sc.accel, rel=1e-6)
    assert -a.min() == pytest.approx(sc.brake, rel=1e-6)
    jerk = np.diff(a) / 1e-4
    assert np.max(np.abs(jerk)) == pytest.approx(sc.jerk, rel=1e-3)
    assert m.qd[:, 0].max() == pytest.approx(sc.v_max, rel=1e-6)
    assert abs(m.qd[-1, 0]) < 1e-9 and np.all(m.qd[:, 0] >= -1e-9)
    assert np.all(m.qdd[t < sc.p.t0_s] == 0)


def test_ramp_reaches_slope_and_plateau():
    sc = load_scenario("ramp:0")
    g = math.tan(math.radians(sc.slope_deg))
    x = np.linspace(0.0, 8.0, 8001)
    z, z1, _ = sc.floor(x)
    assert z1.max() == pytest.approx(g, rel=1e-12)
    top = sc.p.start_m + sc.p.length_m + sc.transition_m
    assert np.allclose(z[x > top], g * sc.p.length_m)   # the plateau's height
    m = sc.sample(np.linspace(0.0, sc.t_end_s, 4001))
    assert m.q[:, 2].max() == pytest.approx(math.atan(g), rel=1e-6)


def test_vibration_amplitudes():
    p = ScenarioParams().vibration
    sc = load_scenario("vibration:1")
    t = np.arange(p.start_s + p.fade_s, sc.t_end_s, 1e-4)
    m = sc.sample(t)
    assert np.max(np.abs(m.q[:, 2])) == pytest.approx(sc.amp_pitch, rel=1e-3)
    assert np.max(np.abs(m.q[:, 1])) == pytest.approx(sc.amp_heave, rel=1e-3)
    w = 2 * math.pi * sc.frequency_hz
    assert np.max(np.abs(m.qdd[:, 2])) == pytest.approx(sc.amp_pitch * w * w, rel=1e-3)


def test_family_parameters_come_from_the_configuration():
    cfg = config_from_dict({"scenario": {"rough": {"iso_class": "C", "speed_m_s": 2.0},
                                         "sill": {"height_m": 0.02, "spread": 0.0}}})
    assert load_scenario("rough:1", cfg.scenario).p.gd_n0 == ISO8608_GD_N0_M3["C"]
    assert load_scenario("sill:1", cfg.scenario).bumps[0][1] == 0.02
    for bad, key in (({"rough": {"iso_class": "Z"}}, "iso_class"),
                     ({"sill": {"top_m": 0.5}}, "top_m"),
                     ({"accel": {"spread": 1.0}}, "spread"),
                     ({"ramp": {"slope": 3}}, "scenario.ramp.slope")):
        with pytest.raises(ConfigError, match=key):
            config_from_dict({"scenario": bad})


@pytest.mark.parametrize("spec, message", [
    ("bogus:3", "unknown scenario family 'bogus'"),
    ("rough:x", "seed must be an integer"),
    ("rough:-1", "seed must be an integer"),
    ("rough:", "seed must be an integer"),
    ("rough", "unknown scenario"),
])
def test_bad_specs(spec, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(spec)


def test_parse_family_spec():
    assert parse_family_spec("sill:12") == ("sill", 12)
    assert parse_family_spec("horizontal") is None


@pytest.mark.parametrize("spec", ["bogus:3", "rough:x", "rough:-2"])
def test_cli_bad_family_spec_exits_2(spec, tmp_path, capsys):
    assert main(["simulate", "--scenario", spec, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert spec.split(":")[0] in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_simulate_family(tmp_path):
    import json

    assert main(["simulate", "--scenario", "vibration:3", "--planner", "unactuated",
                 "--out", str(tmp_path / "o"), "--quiet"]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["scenario"] == "vibration:3" and summary["scenario_params"]["seed"] == 3


def test_a_hil_run_longer_than_its_family_goes_on_with_the_family():
    """A campaign runs every scenario for its own duration_s (6 s): the 5 s vibration family
    went on vibrating past its end only in the firmware's IMU history, not in the world, which
    held the end pose with the last instant's acceleration (the flat tray then felt a constant
    0.07 m/s^2 per mrad for the rest of the run). Past its end the family's own formula runs."""
    from tools.config import config_from_dict
    from tools.hil import run_hil_spec
    r = run_hil_spec("vibration:0", "unactuated", config_from_dict({"hil": {"duration_s": 6.0}}), seed=0)
    t, f_t = r.t_s, np.asarray(r.record.contact.f_t)
    swing = [float(np.ptp(f_t[(t >= a) & (t < a + 0.5)])) for a in (3.0, 5.5)]
    assert swing[0] > 0.5
    assert swing[1] == pytest.approx(swing[0], rel=0.02)
