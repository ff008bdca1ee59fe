"""Tests of hil.vehicle: the built-in scenarios and trajectory files (docs/PHYSICS.md, scenarios; docs/CONTRACTS.md, trajectory files)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.vehicle import (
    CsvTrajectory,
    HorizontalParams,
    HorizontalScenario,
    ScenarioError,
    ScenarioParams,
    WaveParams,
    WaveScenario,
    load_scenario,
)


# ---------------------------------------------------------------------------------------------
# horizontal
# ---------------------------------------------------------------------------------------------

def test_horizontal_reaches_6_m_s_with_a_4_m_s2_peak_at_mid_pulse():
    sc = HorizontalScenario()
    p = sc.p
    T = p.pulse_s
    assert T == pytest.approx(6 * math.pi / 8)
    assert sc.t_start_s == 0.0 and sc.t_end_s >= 9.0
    t = np.linspace(0.0, sc.t_end_s, 90001)
    m = sc.sample(t)
    k = int(np.argmax(m.qdd[:, 0]))
    assert m.qdd[k, 0] == pytest.approx(4.0, rel=1e-6)
    assert t[k] == pytest.approx(p.t0_s + T / 2, abs=1e-3)
    peak = sc.sample(np.array([p.t0_s + T / 2]))
    assert float(peak.qdd[0, 0]) == pytest.approx(4.0, rel=1e-12)
    after = t > p.t0_s + T
    np.testing.assert_allclose(m.qd[after, 0], 6.0, rtol=1e-12)
    np.testing.assert_array_equal(m.qdd[after, 0], 0.0)
    assert np.all(np.diff(m.q[:, 0]) >= 0.0)
    # level and straight: z1 = theta1 = 0 throughout
    for arr in (m.q, m.qd, m.qdd):
        np.testing.assert_array_equal(arr[:, 1:], 0.0)


def test_horizontal_rests_before_t0():
    sc = HorizontalScenario()
    t = np.linspace(0.0, sc.p.t0_s, 201)[:-1]
    m = sc.sample(t)
    for arr in (m.q, m.qd, m.qdd):
        np.testing.assert_array_equal(arr, 0.0)


def test_horizontal_derivatives_match_finite_differences():
    sc = HorizontalScenario()
    h = 1e-4
    t = np.linspace(0.05, sc.t_end_s - 0.05, 2000)
    kinks = np.array([sc.p.t0_s, sc.p.t0_s + sc.p.pulse_s])
    t = t[np.min(np.abs(t[:, None] - kinks[None, :]), axis=1) > 3 * h]
    y = [sc.sample(t + k * h).q[:, 0] for k in (-1, 0, 1)]
    m = sc.sample(t)
    np.testing.assert_allclose((y[2] - y[0]) / (2 * h), m.qd[:, 0], atol=1e-6)
    np.testing.assert_allclose((y[2] - 2 * y[1] + y[0]) / h**2, m.qdd[:, 0], atol=2e-3)


def test_horizontal_params_scale_and_are_exposed():
    p = HorizontalParams(a_peak_m_s2=2.0, v_final_m_s=3.0, t0_s=0.5, duration_s=6.0)
    sc = HorizontalScenario(p)
    m = sc.sample(np.array([0.5 + p.pulse_s / 2, 5.9]))
    assert float(m.qdd[0, 0]) == pytest.approx(2.0)
    assert float(m.qd[1, 0]) == pytest.approx(3.0)
    params = sc.params()
    assert params["a_peak_m_s2"] == 2.0 and params["v_final_m_s"] == 3.0 and params["pulse_s"] == pytest.approx(p.pulse_s)
    for bad in (dict(a_peak_m_s2=0.0), dict(v_final_m_s=-1.0), dict(duration_s=math.nan), dict(t0_s=-1.0)):
        with pytest.raises(ScenarioError, match=rf"scenario\.horizontal\.{next(iter(bad))}"):
            HorizontalScenario(HorizontalParams(**bad))


# ---------------------------------------------------------------------------------------------
# wave
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=["smooth", "cosine"])
def wave(request):
    return WaveScenario(WaveParams(profile=request.param))


def _time_at_y(sc: WaveScenario, y: float) -> float:
    t = np.linspace(0.0, sc.t_end_s, 20001)
    return float(np.interp(y, sc.sample(t).q[:, 0], t))


def test_wave_path_speed_is_constant_and_pitch_is_tangential(wave):
    t = np.linspace(0.0, wave.t_end_s, 5001)
    m = wave.sample(t)
    speed = np.hypot(m.qd[:, 0], m.qd[:, 1])
    np.testing.assert_allclose(speed, wave.p.v_m_s, rtol=1e-9)
    np.testing.assert_allclose(m.q[:, 2], np.arctan2(m.qd[:, 1], m.qd[:, 0]), atol=1e-12)
    np.testing.assert_allclose(np.tan(m.q[:, 2]), m.qd[:, 1] / m.qd[:, 0], atol=1e-12)  # theta1 = atan(dz/dy)
    # the road climbs: dz/dy = f (1 - cos ky) in [0, 2 f]
    assert m.q[:, 2].min() >= -1e-12
    assert m.q[:, 2].max() == pytest.approx(math.atan(2 * wave.p.f), rel=1e-3)
    assert math.degrees(m.q[:, 2].max()) == pytest.approx(11.3, abs=0.2)
    # starts at the origin, level
    np.testing.assert_allclose(m.q[0], 0.0, atol=1e-12)


def test_wave_starts_level_at_speed(wave):
    y_start = getattr(wave, "y_start", 0.0)
    t = np.linspace(0.0, wave.t_end_s, 14001)
    m = wave.sample(t)
    before = m.q[:, 0] < y_start - 1e-9
    np.testing.assert_allclose(m.qd[before, 0], wave.p.v_m_s, rtol=1e-9)
    np.testing.assert_allclose(m.q[before, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.qdd[before], 0.0, atol=1e-12)


def test_wave_derivatives_match_finite_differences_of_positions(wave):
    h = 1e-3
    t = np.linspace(0.01, wave.t_end_s - 0.01, 3000)
    # the cosine profile's curvature steps where the waves begin and where the plateau begins
    kinks = np.array([_time_at_y(wave, getattr(wave, "y_start", 0.0)), _time_at_y(wave, wave.y_end)])
    t = t[np.min(np.abs(t[:, None] - kinks[None, :]), axis=1) > 3 * h]
    m = wave.sample(t)
    h1 = 2e-4  # first derivative: a shorter step keeps the h^2 truncation error below 1e-7
    q1 = [wave.sample(t + k * h1).q for k in (-1, 1)]
    np.testing.assert_allclose((q1[1] - q1[0]) / (2 * h1), m.qd, atol=1e-6)
    q = [wave.sample(t + k * h).q for k in (-1, 0, 1)]
    np.testing.assert_allclose((q[2] - 2 * q[1] + q[0]) / h**2, m.qdd, atol=1e-4)
    # not trivial: there is real pitch acceleration and vertical acceleration
    assert np.max(np.abs(m.qdd[:, 2])) > 0.5 and np.max(np.abs(m.qdd[:, 1])) > 0.2


def test_wave_ends_on_a_level_plateau(wave):
    t = np.linspace(0.0, wave.t_end_s, 14001)
    m = wave.sample(t)
    after = m.q[:, 0] > wave.y_end + 1e-9
    assert after.any() and 9.5 <= t[after][0] <= 11.0  # paper Fig. 8: near 10 s
    assert wave.t_end_s - t[after][0] > 2.0  # and the run shows the plateau for a while
    # mean slope over whole waves: f for f (1 - cos), 2 f * 3/8 for 2 f sin^4
    mean_slope = wave.p.f if wave.p.profile == "cosine" else 0.75 * wave.p.f
    z_end = mean_slope * (wave.y_end - getattr(wave, "y_start", 0.0))
    np.testing.assert_allclose(m.q[after, 1], z_end, rtol=1e-12)
    np.testing.assert_allclose(m.q[after, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.qd[after, 0], wave.p.v_m_s, rtol=1e-9)
    np.testing.assert_allclose(m.qd[after, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.qdd[after], 0.0, atol=1e-9)


def test_wave_parameters_are_exposed_and_used():
    p = WaveParams(v_m_s=2.0, omega_rad_s=2.0, f=0.05, n_waves=2, duration_s=8.0)
    sc = WaveScenario(p)
    params = sc.params()
    for key in ("v_m_s", "omega_rad_s", "f", "n_waves", "duration_s", "k_rad_m", "y_end_m"):
        assert key in params
    y_start = params.get("y_start_m", 0.0)
    assert params["k_rad_m"] == pytest.approx(1.0)
    assert params["y_end_m"] - y_start == pytest.approx(2 * math.pi * 2)  # two waves of 2 pi / k
    assert sc.t_end_s == 8.0
    m = sc.sample(np.linspace(0.0, 8.0, 801))
    np.testing.assert_allclose(np.hypot(m.qd[:, 0], m.qd[:, 1]), 2.0, rtol=1e-9)
    assert m.q[:, 2].max() == pytest.approx(math.atan(0.1), rel=1e-3)
    with pytest.raises(ScenarioError, match=r"scenario\.wave\.n_waves"):
        WaveScenario(WaveParams(n_waves=0))
    with pytest.raises(ScenarioError, match=r"scenario\.wave\.v_m_s"):
        WaveScenario(WaveParams(v_m_s=-1.0))


def test_load_scenario_by_name():
    params = ScenarioParams(horizontal=HorizontalParams(duration_s=5.0))
    assert load_scenario("horizontal", params).t_end_s == 5.0
    assert isinstance(load_scenario("wave"), WaveScenario)
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        load_scenario("nope")


# ---------------------------------------------------------------------------------------------
# trajectory files
# ---------------------------------------------------------------------------------------------

def braking(t, v0=3.0, decel=3.0, t1=1.0, ramp=0.4):
    """A braking manoeuvre: 3 m/s, then -3 m/s^2 with smooth (half-cosine) 0.4 s ramps, to rest.

    Returns y, y', y'' at times t (integrated on a 0.1 ms grid)."""
    from scipy.integrate import cumulative_trapezoid

    hold = v0 / decel - ramp
    tt = np.arange(0.0, float(np.max(t)) + 1e-3, 1e-4)
    up = np.clip((tt - t1) / ramp, 0.0, 1.0)
    down = np.clip((tt - (t1 + ramp + hold)) / ramp, 0.0, 1.0)
    a = -decel * (0.5 * (1 - np.cos(np.pi * up)) - 0.5 * (1 - np.cos(np.pi * down)))
    v = v0 + cumulative_trapezoid(a, tt, initial=0.0)
    y = cumulative_trapezoid(v, tt, initial=0.0)
    return tuple(np.interp(t, tt, q) for q in (y, v, a))


def write_braking_csv(path: Path, rate_hz=100.0, duration_s=4.0) -> Path:
    t = np.round(np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz), 10)
    y, _, _ = braking(t)
    lines = ["t,y1,z1,theta1"] + [f"{float(a)!r},{float(b)!r},0.0,0.0" for a, b in zip(t, y)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_csv_with_positions_only_gets_derivatives_by_smoothing(tmp_path):
    traj = CsvTrajectory(write_braking_csv(tmp_path / "brake.csv"))
    assert traj.t_start_s == 0.0 and traj.t_end_s == pytest.approx(4.0)
    t = np.linspace(0.0, 4.0, 1201)  # between the samples too
    m = traj.sample(t)
    y, v, a = braking(t)
    np.testing.assert_allclose(m.q[:, 0], y, atol=1e-4)
    np.testing.assert_allclose(m.qd[:, 0], v, atol=5e-3)
    np.testing.assert_allclose(m.qdd[:, 0], a, atol=0.05)
    assert m.qdd[:, 0].min() == pytest.approx(-3.0, abs=0.05)
    for arr in (m.q, m.qd, m.qdd):
        np.testing.assert_allclose(arr[:, 1:], 0.0, atol=1e-9)
    params = traj.params()
    assert params["rows"] == 401 and params["columns"] == ["t", "theta1", "y1", "z1"]
    # the loader picks the file by its name
    assert isinstance(load_scenario(str(tmp_path / "brake.csv")), CsvTrajectory)


def test_csv_with_given_derivatives_uses_them(tmp_path):
    t = np.linspace(0.0, 2.0, 21).tolist()
    # deliberately inconsistent with the positions: the given derivatives must win
    rows = ["t,y1,z1,theta1,vy1,vz1,omega1,ay1,az1,alpha1"]
    for ti in t:
        rows.append(f"{ti!r},{ti**2!r},0.5,0.1,7.0,{-ti!r},0.25,1.5,-2.0,{3 * ti!r}")
    path = tmp_path / "given.csv"
    path.write_text("\n".join(rows) + "\n")
    m = CsvTrajectory(path).sample(np.array([0.33, 1.0, 1.77]))
    np.testing.assert_allclose(m.q[:, 0], [0.33**2, 1.0, 1.77**2], atol=1e-12)
    np.testing.assert_allclose(m.q[:, 1:], [[0.5, 0.1]] * 3, atol=1e-12)
    np.testing.assert_allclose(m.qd, [[7.0, -0.33, 0.25], [7.0, -1.0, 0.25], [7.0, -1.77, 0.25]], atol=1e-12)
    np.testing.assert_allclose(m.qdd, [[1.5, -2.0, 0.99], [1.5, -2.0, 3.0], [1.5, -2.0, 5.31]], atol=1e-12)


def test_csv_with_velocities_only_differentiates_them(tmp_path):
    t = np.linspace(0.0, 2.0, 41).tolist()
    rows = ["t,y1,z1,theta1,vy1,vz1,omega1"] + [f"{ti!r},{ti**3!r},0,0,{3 * ti**2!r},0,0" for ti in t]
    path = tmp_path / "vel.csv"
    path.write_text("\n".join(rows) + "\n")
    m = CsvTrajectory(path).sample(np.array([0.5, 1.0, 1.5]))
    np.testing.assert_allclose(m.qd[:, 0], 3 * np.array([0.5, 1.0, 1.5]) ** 2, atol=1e-3)
    np.testing.assert_allclose(m.qdd[:, 0], 6 * np.array([0.5, 1.0, 1.5]), atol=0.05)


def test_csv_comments_blank_lines_whitespace_and_bom_are_accepted(tmp_path):
    path = tmp_path / "c.csv"
    body = "# a braking test\n\nt, y1, z1, theta1\n" + "".join(f" {i * 0.1!r} , {i * 0.3!r} ,0,0\n" for i in range(8))
    path.write_bytes(b"\xef\xbb\xbf" + body.encode())  # spreadsheets write a UTF-8 BOM
    m = CsvTrajectory(path).sample(np.array([0.35]))
    assert float(m.qd[0, 0]) == pytest.approx(3.0, abs=1e-3)


GOOD_ROWS = ["0,0,0,0", "0.1,0.1,0,0", "0.2,0.2,0,0", "0.3,0.3,0,0", "0.4,0.4,0,0", "0.5,0.5,0,0"]


def _write(tmp_path, text, name="bad.csv", binary=False):
    path = tmp_path / name
    if binary:
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def _body(*rows, header="t,y1,z1,theta1"):
    return "\n".join([header, *rows]) + "\n"


@pytest.mark.parametrize("text,pattern", [
    (_body(*GOOD_ROWS, header="t,y1,z1"), r"missing required column 'theta1'"),
    (_body(*(r + ",1" for r in GOOD_ROWS), header="t,y1,z1,theta1,speed"), r"unknown column 'speed'"),
    (_body(*GOOD_ROWS, header="t,y1,y1,theta1"), r"appears twice"),
    (_body(*GOOD_ROWS[:3], "0.2,0,0,0", *GOOD_ROWS[3:]), r"line 5, column 't'.*strictly increasing"),
    (_body(*GOOD_ROWS[:2], "0.1,0,0,0", *GOOD_ROWS[2:]), r"line 4, column 't'.*strictly increasing"),
    (_body(*GOOD_ROWS[:4], "0.35,nan,0,0", *GOOD_ROWS[4:]), r"line 6, column 'y1'.*finite"),
    (_body(*GOOD_ROWS[:1], "0.05,0,inf,0", *GOOD_ROWS[1:]), r"line 3, column 'z1'.*finite"),
    (_body(*GOOD_ROWS[:1], "0.05,0,0,-Infinity", *GOOD_ROWS[1:]), r"line 3, column 'theta1'.*finite"),
    (_body(*GOOD_ROWS[:2], "0.15,0,abc,0", *GOOD_ROWS[2:]), r"line 4, column 'z1'.*not a number.*'abc'"),
    (_body(*GOOD_ROWS[:2], "0.15,,0,0", *GOOD_ROWS[2:]), r"line 4, column 'y1'.*not a number"),
    (_body(*GOOD_ROWS[:3], "0.25,0,0", *GOOD_ROWS[3:]), r"line 5: expected 4 values, found 3"),
    (_body(*GOOD_ROWS[:3], "0.25,0,0,0,0", *GOOD_ROWS[3:]), r"line 5: expected 4 values, found 5"),
    ("", r"empty file"),
    ("\n\n# only a comment\n", r"empty file"),
    (_body(), r"at least 5 data rows, found 0"),
    (_body(*GOOD_ROWS[:2]), r"at least 5 data rows, found 2"),
    # line numbers count comments and blank lines, as an editor shows them
    ("# comment\n\n" + _body(*GOOD_ROWS[:2], "0.15,0,x,0", *GOOD_ROWS[2:]), r"line 6, column 'z1'"),
])
def test_bad_files_name_file_and_place(tmp_path, text, pattern):
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError, match=pattern) as info:
        CsvTrajectory(path)
    assert str(path) in str(info.value)
    # and through the loader
    with pytest.raises(ScenarioError, match=pattern):
        load_scenario(str(path))


def test_non_utf8_file(tmp_path):
    path = _write(tmp_path, _body(*GOOD_ROWS).encode() + b"0.6,\xff\xfe,0,0\n", binary=True)
    with pytest.raises(ScenarioError, match="not a readable CSV file") as info:
        CsvTrajectory(path)
    assert str(path) in str(info.value)


def test_unreadable_files(tmp_path):
    missing = tmp_path / "missing.csv"
    with pytest.raises(ScenarioError, match="cannot read") as info:
        load_scenario(str(missing))
    assert str(missing) in str(info.value)
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    with pytest.raises(ScenarioError, match="cannot read") as info:
        load_scenario(str(folder))
    assert str(folder) in str(info.value)
    plain_dir = tmp_path / "plain"
    plain_dir.mkdir()
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(str(plain_dir))


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)
