"""End-to-end tests of ``aac simulate`` on the 3-D scenarios (issue 11, docs/PHYSICS3D.md).

Runs go through ``tools.cli.main`` in-process; durations and steps are shortened through the
configuration file (which also proves that the [scenario.*] tables reach the scenarios).
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.scenarios3d import SCENARIO3D_NAMES, TurnScenario, is_scenario3d
from tools.cli import main
from tools.config import ConfigError, config_from_dict, load_config

ISSUE_COLUMNS = ["x1", "rx1", "ry1", "rz1", "x2", "rx2", "ry2", "rz2", "f_tx", "f_ty"]
PLANAR_COLUMNS = ["t", "y1", "z1", "theta1", "y2", "z2", "theta2", "f_t", "f_n", "m_r", "mu", "n_min", "L"]
METRICS = ["mu_peak", "mu_rms", "f_n_min", "n_min_min", "theta2_peak", "slid", "tipped", "lifted",
           "tilt_peak_rad", "stroke_peak_m", "limits_exceeded", "spin_margin_min", "mu_tx_peak", "mu_ty_peak"]
SECTION = {"turn": "turn", "lane-change": "lane-change", "slalom": "slalom", "side-sill": "side_sill",
           "brake-in-turn": "brake-in-turn"}  # both spellings of a hyphenated table are accepted


def read_csv(path: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    data = np.array([[float(v) for v in r] for r in rows[1:]])
    return rows[0], {name: data[:, j] for j, name in enumerate(rows[0])}


def run(out: Path, scenario: str, planner: str, config: Path | None = None) -> tuple[int, list[str], dict, dict]:
    argv = ["simulate", "--scenario", scenario, "--planner", planner, "--out", str(out), "--quiet"]
    if config is not None:
        argv += ["--config", str(config)]
    rc = main(argv)
    if rc != 0:
        return rc, [], {}, {}
    header, cols = read_csv(out / "trajectory.csv")
    return rc, header, cols, json.loads((out / "summary.json").read_text())


def short_config(path: Path, scenario: str, duration_s: float = 1.6) -> Path:
    """A configuration that cuts ``scenario`` to ``duration_s`` at a 10 ms step."""
    section = SECTION[scenario]
    table = "turn" if scenario != "brake-in-turn" else "brake-in-turn.turn"
    table = section if scenario != "brake-in-turn" else table
    path.write_text(f"[simulation]\ndt_s = 0.01\n\n[scenario.{table}]\nlead_in_s = 0.3\n"
                    f"duration_s = {duration_s}\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("scenario", SCENARIO3D_NAMES)
def test_each_3d_scenario_runs_end_to_end(tmp_path, scenario):
    config = short_config(tmp_path / "c.toml", scenario)
    rc, header, cols, summary = run(tmp_path / "run", scenario, "fmpa3", config)
    assert rc == 0
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["plot.png", "summary.json", "trajectory.csv"]
    assert header[:len(PLANAR_COLUMNS)] == PLANAR_COLUMNS
    for name in ISSUE_COLUMNS:
        assert name in header, name
    np.testing.assert_array_equal(cols["theta1"], cols["rx1"])
    np.testing.assert_array_equal(cols["theta2"], cols["rx2"])
    # the config reached the scenario and the runner: 1.6 s at 10 ms
    assert len(cols["t"]) == 161 and cols["t"][-1] == pytest.approx(1.6)
    assert summary["scenario"] == scenario and summary["planner"] == "fmpa3d"
    assert summary["planner_requested"] == "fmpa3" and summary["model"] == "3-D"
    assert summary["params"]["dt_s"] == 0.01
    for key in METRICS:
        assert key in summary["metrics"], key
    m = summary["metrics"]
    finite = np.isfinite(cols["mu"])
    assert m["mu_peak"] == pytest.approx(cols["mu"][finite].max(), rel=1e-12)
    assert m["limits_exceeded"] is False
    assert (tmp_path / "run" / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def turn_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("turn")
    return {p: run(base / p, "turn", p) for p in ("unactuated", "fmpa3d")}


def test_fmpa3d_holds_the_object_in_the_default_turn(turn_runs):
    unactuated = turn_runs["unactuated"][3]["metrics"]
    fmpa3d = turn_runs["fmpa3d"][3]["metrics"]
    assert unactuated["mu_peak"] > 0.3 and unactuated["slid"] is True   # the issue: about 0.31, slides
    assert fmpa3d["mu_peak"] <= 0.02 and fmpa3d["slid"] is False
    assert fmpa3d["limits_exceeded"] is False
    # the turn is to the left: the tray rolls about y (ry2), the lateral column carries the load
    cols = turn_runs["fmpa3d"][2]
    assert np.abs(cols["ry2"]).max() > np.radians(10.0)
    assert turn_runs["unactuated"][3]["metrics"]["mu_tx_peak"] > 0.3


def test_a_6dof_file_of_the_turn_gives_the_built_in_turns_result(tmp_path, turn_runs):
    """Cross-check: the turn written as a 6-DOF file (pose and both derivatives, 200 Hz) gives the
    built-in scenario's mu with the same planner."""
    scenario = TurnScenario()
    t = np.arange(0.0, scenario.duration_s + 1e-9, 0.005)
    m = scenario.sample(t)
    names = ["x1", "y1", "z1", "rx1", "ry1", "rz1"]
    header = ["t"] + names + ["v" + n for n in names] + ["a" + n for n in names]
    path = tmp_path / "turn6.csv"
    with open(path, "w", newline="", encoding="utf-8") as handle:
        w = csv.writer(handle)
        w.writerow(header)
        for k in range(t.size):
            w.writerow([repr(float(t[k]))] + [repr(float(v)) for v in np.concatenate([m.q[k], m.qd[k], m.qdd[k]])])
    assert is_scenario3d(str(path))
    rc, _, cols, summary = run(tmp_path / "run", str(path), "fmpa3d")
    assert rc == 0 and summary["model"] == "3-D"
    reference = turn_runs["fmpa3d"][2]
    n = min(len(cols["t"]), len(reference["t"]))
    np.testing.assert_allclose(cols["mu"][:n], reference["mu"][:n], atol=2e-3)
    assert summary["metrics"]["mu_peak"] == pytest.approx(turn_runs["fmpa3d"][3]["metrics"]["mu_peak"], abs=2e-3)


def six_dof_file(header: str, replace: dict[tuple[int, int], str] | None = None, rows: int = 6) -> str:
    """A small 6-DOF file (a straight drive at 1 m/s) with cells (row, column) replaced."""
    names = header.split(",")
    table = [[str(k) if n == "t" else str(float(k)) if n == "y1" else "0" for n in names] for k in range(rows)]
    for (r, c), value in (replace or {}).items():
        table[r][c] = value
    return "\n".join([header] + [",".join(r) for r in table]) + "\n"


POSE = "t,x1,y1,z1,rx1,ry1,rz1"


@pytest.mark.parametrize("content, fragment", [
    (six_dof_file("t,x1,y1,z1,rx1,ry1"), "'rz1'"),                        # a pose column missing
    (six_dof_file(POSE + ",wobble"), "'wobble'"),                         # unknown column
    (six_dof_file(POSE, {(1, 2): "oops"}), "line 3"),                     # not a number
    (six_dof_file(POSE, {(1, 0): "0"}), "increasing"),                    # t not increasing
    (six_dof_file("t,theta1,y1,z1,rx1"), "rx1"),                          # planar and 6-DOF mixed
    (six_dof_file(POSE, rows=2), "rows"),                                 # too short
])
def test_bad_6dof_file_exits_2_and_writes_nothing(tmp_path, capsys, content, fragment):
    path = tmp_path / "bad.csv"
    path.write_text(content, encoding="utf-8")
    rc, *_ = run(tmp_path / "run", str(path), "fmpa3d")
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and fragment in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("content, fragment", [
    ("[scenario.turn]\nspeed = 2.0\n", "scenario.turn.speed"),
    ("[scenario.lane-change]\nv_m_s = -1.0\n", "scenario.lane-change.v_m_s"),
    ("[scenario.side-sill]\nside = \"up\"\n", "scenario.side-sill.side"),
    ("[scenario.slalom]\nn_cycles = 0\n", "scenario.slalom.n_cycles"),
    ("[scenario.lane-change]\n[scenario.lane_change]\n", "given twice"),
    ("[object]\nb_x = -0.1\n", "object.b_x"),
    ("[object]\nk_zz = \"big\"\n", "object.k_zz"),
    ("[planner.fmpa3d]\nyaw_hold_hz = 0.0\n", "planner.fmpa3d.yaw_hold_hz"),
    ("[planner.fmpa3d]\nlook_ahead = 1\n", "planner.fmpa3d.look_ahead"),
    ("[planner.fmpa3d.pendulum]\nlength_m = -1.0\n", "length_m"),
])
def test_bad_3d_config_exits_2_naming_the_key(tmp_path, capsys, content, fragment):
    config = tmp_path / "bad.toml"
    config.write_text(content, encoding="utf-8")
    rc, *_ = run(tmp_path / "run", "turn", "fmpa3d", config)
    assert rc == 2
    err = capsys.readouterr().err
    assert fragment in err and "bad.toml" in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("planner", ["oca", "gma-sine", "fmpa", "pendulum"])
def test_planner_without_a_3d_form_exits_2_listing_the_3d_planners(tmp_path, capsys, planner):
    rc, *_ = run(tmp_path / "run", "turn", planner)
    assert rc == 2
    err = capsys.readouterr().err
    assert planner in err and "unactuated, washout, fmpa3d" in err, err
    assert not (tmp_path / "run").exists()


def test_config_tables_reach_the_3d_model_and_planner():
    c = config_from_dict({"object": {"b_x": 0.2, "k_zz": 0.01}, "planner": {"fmpa3d": {"yaw_hold_hz": 3.0}},
                          "scenario": {"lane-change": {"v_m_s": 3.0}, "brake-in-turn": {"turn": {"turn_deg": 120.0}}}})
    model = c.model3d_params()
    assert (model.b_x, model.b_y, model.k_zz) == (0.2, 0.1, 0.01)
    assert model.k_yy == pytest.approx((0.2**2 + 0.1**2) / 12)         # the solid box when not given
    assert model.planar() == c.model_params()                          # the y-z section is the planar model
    assert c.planner.fmpa3d.yaw_hold_hz == 3.0
    s3 = c.scenario.scenarios3d()
    assert s3.lane_change.v_m_s == 3.0 and s3.brake_in_turn.turn.turn_deg == 120.0
    assert config_from_dict({"scenario": {"lane_change": {"v_m_s": 3.0}}}) == \
        config_from_dict({"scenario": {"lane-change": {"v_m_s": 3.0}}})
    assert c.limits3d().tilt_max_rad == c.platform.limits.theta2_max_rad
    with pytest.raises(ConfigError, match="object.b_x"):
        config_from_dict({"object": {"b_x": 0.0}})


def test_3d_object_size_changes_the_run(tmp_path):
    """[object] b_x reaches the scored model: a base twice as wide across the turn makes the
    unactuated run's worst tipping margin larger."""
    narrow = short_config(tmp_path / "n.toml", "turn", 2.5)
    wide = tmp_path / "w.toml"
    wide.write_text(narrow.read_text() + "\n[object]\nb_x = 0.2\n", encoding="utf-8")
    a = run(tmp_path / "a", "turn", "unactuated", narrow)[3]
    b = run(tmp_path / "b", "turn", "unactuated", wide)[3]
    assert b["params"]["b_x"] == 0.2 and a["params"]["b_x"] == 0.1
    assert b["metrics"]["n_min_min"] > a["metrics"]["n_min_min"]


def test_planar_scenarios_stay_planar(tmp_path):
    """A planar scenario with a planar planner runs the planar path as before (no 3-D columns), and
    a planar file is not mistaken for a 6-DOF one."""
    rc, header, cols, summary = run(tmp_path / "h", "horizontal", "washout")
    assert rc == 0 and "rx1" not in header and "model" not in summary and summary["mode"] == "simulate"
    path = tmp_path / "p.csv"
    path.write_text("t,y1,z1,theta1\n" + "".join(f"{k},{0.5 * k * k},0,0\n" for k in range(6)), encoding="utf-8")
    assert not is_scenario3d(str(path)) and is_scenario3d("turn") and not is_scenario3d("wave")
    rc, header, _, summary = run(tmp_path / "p", str(path), "unactuated")
    assert rc == 0 and "rx1" not in header and "model" not in summary


def test_3d_runner_reproduces_the_planar_washout_on_a_planar_scenario(tmp_path, capsys):
    """Cross-check of the wiring: the configuration reaches both runners alike. The planar washout
    through ``aac simulate`` and the 3-D washout through the 3-D entry point, same config, same
    planar scenario: the same mu (the 3-D washout reduces to the planar one for planar input)."""
    from tools.simulate3d import simulate3d_run

    config = tmp_path / "c.toml"
    config.write_text("[simulation]\ndt_s = 0.01\n[scenario.horizontal]\nduration_s = 4.0\na_peak_m_s2 = 3.0\n"
                      "[planner.washout]\ntilt_lp_hz = 1.5\n", encoding="utf-8")
    rc, header, planar, _ = run(tmp_path / "planar", "horizontal", "washout", config)
    assert rc == 0 and "rx1" not in header
    assert simulate3d_run("horizontal", "washout", tmp_path / "3d", load_config(config), quiet=True) == 0
    _, three_d = read_csv(tmp_path / "3d" / "trajectory.csv")
    assert len(three_d["t"]) == len(planar["t"]) == 401
    np.testing.assert_allclose(three_d["theta2"], planar["theta2"], atol=1e-6)
    np.testing.assert_allclose(three_d["mu"], planar["mu"], atol=1e-5)


def test_fmpa3d_on_a_planar_scenario_runs_in_3d(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text("[simulation]\ndt_s = 0.01\n[scenario.horizontal]\nduration_s = 3.0\n", encoding="utf-8")
    rc, header, cols, summary = run(tmp_path / "run", "horizontal", "fmpa3d", config)
    assert rc == 0 and summary["model"] == "3-D" and "rx2" in header
    np.testing.assert_allclose(cols["x1"], 0.0)                                        # planar input stays planar
    assert np.abs(cols["ry2"]).max() < 1e-9 and np.abs(cols["rx2"]).max() > 0.05       # it tilts about x only


def test_unwritable_out_exits_2_before_running(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder", encoding="utf-8")
    rc, *_ = run(blocker / "run", "turn", "fmpa3d")
    assert rc == 2 and "--out" in capsys.readouterr().err


def test_help_names_the_3d_scenarios_and_planners(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for text in ("lane-change", "brake-in-turn", "fmpa3d", "no 3-D form", "rx1"):
        assert text in out, text


def test_plot_run3d_takes_a_hil_runs_columns_with_a_lift_off(tmp_path):
    """plot_run3d (the HIL's 3-D figure too) with only the columns it names, mu = inf where the
    object lifts off and no vehicle attitude columns: a figure, no error."""
    from tools.simulate3d import plot_run3d

    t = np.linspace(0.0, 2.0, 401)
    f_n = 9.81 - 12.0 * np.exp(-((t - 1.0) / 0.05) ** 2)  # lifts off near t = 1 s
    f_tx, f_ty = 0.3 * np.sin(3 * t), 0.2 * np.cos(2 * t)
    mu = np.where(f_n > 0, np.hypot(f_tx, f_ty) / np.where(f_n > 0, f_n, 1.0), np.inf)
    cols = {"t": t, "x1": -np.sin(t), "y1": np.cos(t) * 0 + t, "rz1": 0.3 * t, "mu": mu, "f_tx": f_tx,
            "f_ty": f_ty, "f_n": f_n, "rx2": 0.1 * np.sin(t), "ry2": -0.1 * np.sin(t)}
    path = tmp_path / "plot.png"
    plot_run3d(path, cols, "hil run", 0.3, {"t": t, "mu": 2 * mu}, math.radians(25.0))
    assert path.stat().st_size > 10_000
