"""End-to-end tests of ``aac simulate`` (docs/CONTRACTS.md: the command line and its files).

The runs go through ``tools.cli.main`` in-process (fast); one subprocess run of the installed
console script proves that ``aac`` itself works.
"""
from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.model import ObjectParams
from tools.cli import main
from tools.config import load_config

REQUIRED = ["t", "y1", "z1", "theta1", "y2", "z2", "theta2", "f_t", "f_n", "m_r", "mu", "n_min", "L"]
LEGS = [f"leg{i}" for i in range(1, 7)]
METRICS = ["mu_peak", "mu_rms", "f_n_min", "n_min_min", "theta2_peak", "slid", "tipped", "lifted"]
AAC = Path(sys.executable).with_name("aac")


def read_csv(path: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    header = rows[0]
    data = np.array([[float(v) for v in r] for r in rows[1:]])
    return header, {name: data[:, j] for j, name in enumerate(header)}


class Run:
    def __init__(self, out: Path):
        self.out = out
        self.header, self.cols = read_csv(out / "trajectory.csv")
        self.summary = json.loads((out / "summary.json").read_text())

    @property
    def metrics(self) -> dict:
        return self.summary["metrics"]


def simulate(out: Path, scenario: str, planner: str, *extra: str) -> Run:
    rc = main(["simulate", "--scenario", scenario, "--planner", planner, "--out", str(out), "--quiet", *extra])
    assert rc == 0
    return Run(out)


def braking_csv(path: Path) -> Path:
    """A user's braking manoeuvre: 3 m/s, then -3 m/s^2 with smooth 0.4 s ramps, to rest; 100 Hz."""
    from scipy.integrate import cumulative_trapezoid

    tt = np.arange(0.0, 4.0 + 1e-9, 1e-4)
    up = np.clip((tt - 1.0) / 0.4, 0.0, 1.0)
    down = np.clip((tt - 2.0) / 0.4, 0.0, 1.0)
    a = -3.0 * (0.5 * (1 - np.cos(np.pi * up)) - 0.5 * (1 - np.cos(np.pi * down)))
    y = cumulative_trapezoid(3.0 + cumulative_trapezoid(a, tt, initial=0.0), tt, initial=0.0)
    lines = ["# braking manoeuvre written by hand", "t,y1,z1,theta1"]
    lines += [f"{tt[k]:.2f},{float(y[k])!r},0,0" for k in range(0, tt.size, 100)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    brake = braking_csv(base / "brake.csv")
    return {
        (s, p): simulate(base / f"{s}-{p}", str(brake) if s == "brake" else s, p)
        for s in ("horizontal", "wave", "brake") for p in ("unactuated", "washout")
    }


def test_files_and_columns(runs):
    run = runs[("horizontal", "unactuated")]
    assert sorted(os.listdir(run.out)) == ["plot.png", "summary.json", "trajectory.csv"]
    assert run.header[:len(REQUIRED)] == REQUIRED
    assert run.header[len(REQUIRED):len(REQUIRED) + 6] == LEGS
    assert len(set(run.header)) == len(run.header)
    assert (run.out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    t = run.cols["t"]
    assert t[0] == 0.0 and t[-1] == pytest.approx(9.0) and len(t) == 1801  # one row per 5 ms step
    np.testing.assert_allclose(np.diff(t), 0.005, atol=1e-12)


def test_summary(runs):
    run = runs[("horizontal", "unactuated")]
    s = run.summary
    assert s["scenario"] == "horizontal" and s["planner"] == "unactuated"
    p = ObjectParams()
    params = s["params"]
    for key in ("g", "h0", "dz", "k2", "b", "mu_s"):
        assert params[key] == pytest.approx(getattr(p, key)), key
    assert params["k2"] == pytest.approx((0.1**2 + 0.1**2) / 12)
    m = run.metrics
    for key in METRICS:
        assert key in m
    for key in ("slid", "tipped", "lifted"):
        assert isinstance(m[key], bool)
    # the metrics agree with the trajectory they summarise
    mu = run.cols["mu"]
    assert m["mu_peak"] == pytest.approx(mu.max(), rel=1e-12)
    assert m["mu_rms"] == pytest.approx(math.sqrt(np.mean(mu**2)), rel=1e-9)
    assert m["f_n_min"] == pytest.approx(run.cols["f_n"].min())
    assert m["n_min_min"] == pytest.approx(run.cols["n_min"].min())
    assert m["theta2_peak"] == 0.0
    assert m["slid"] is True and m["tipped"] is False and m["lifted"] is False


def test_flat_tray_on_horizontal_needs_4_over_g(runs):
    m = runs[("horizontal", "unactuated")].metrics
    assert m["mu_peak"] == pytest.approx(4.0 / 9.81, rel=0.01)
    cols = runs[("horizontal", "unactuated")].cols
    np.testing.assert_array_equal(cols["theta2"], 0.0)
    assert cols["y1"][-1] == pytest.approx(6.0 * (9.0 - 1.0 - 6 * math.pi / 8) + 4 * (6 * math.pi / 8) ** 2 / math.pi,
                                           rel=1e-6)


@pytest.mark.parametrize("scenario", ["horizontal", "wave", "brake"])
def test_washout_beats_unactuated(runs, scenario):
    flat = runs[(scenario, "unactuated")].metrics["mu_peak"]
    wash = runs[(scenario, "washout")].metrics["mu_peak"]
    assert wash < flat
    if scenario == "horizontal":
        assert wash < 0.5 * flat


@pytest.mark.parametrize("scenario", ["horizontal", "wave", "brake"])
def test_limits_never_exceeded(runs, scenario):
    run = runs[(scenario, "washout")]
    cfg = load_config(None)
    lim, geo = cfg.platform.limits, cfg.platform.geometry
    cols = run.cols
    assert np.max(np.abs(cols["theta2"])) <= lim.theta2_max_rad + 1e-9
    assert np.max(np.abs(cols["theta2_d"])) <= lim.theta2_rate_max_rad_s + 1e-9
    assert np.max(np.abs(cols["y2"])) <= lim.stroke_max_m + 1e-9
    assert np.max(np.abs(cols["z2"])) <= lim.stroke_max_m + 1e-9
    for leg in LEGS:
        assert np.all(cols[leg] >= geo.leg_min_m) and np.all(cols[leg] <= geo.leg_max_m), leg
    assert run.metrics["limits_exceeded"] is False
    # the platform really moved
    assert np.max(np.abs(cols["theta2"])) > 0.02
    assert np.ptp(cols["leg1"]) > 1e-3


def test_wave_vehicle_columns(runs):
    cols = runs[("wave", "unactuated")].cols
    assert np.max(cols["theta1"]) == pytest.approx(math.atan(0.2), rel=0.01)
    assert cols["z1"][-1] > 0.5  # it climbed


def test_braking_file_runs_end_to_end(runs):
    run = runs[("brake", "unactuated")]
    assert Path(run.summary["scenario"]).name == "brake.csv"
    assert run.cols["t"][-1] == pytest.approx(4.0)
    assert run.metrics["mu_peak"] == pytest.approx(3.0 / 9.81, rel=0.02)
    # braking pushes the object forward on the tray: the tray pulls it back (f_t < 0)
    assert run.cols["f_t"].min() == pytest.approx(-3.0, rel=0.02)
    assert run.metrics["slid"] is True  # 0.306 > mu_s = 0.3
    wash = runs[("brake", "washout")]
    assert wash.cols["theta2"].max() > 0.05  # nose-up while braking


# ---------------------------------------------------------------------------------------------
# Bad input: exit 2, the file named, nothing written
# ---------------------------------------------------------------------------------------------

def _leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if "staging" in p.name]


@pytest.mark.parametrize("content", [
    "t,y1,z1\n0,0,0\n1,0,0\n2,0,0\n3,0,0\n4,0,0\n",
    "t,y1,z1,theta1\n0,0,0,0\n1,0,0,0\n1,0,0,0\n3,0,0,0\n4,0,0,0\n",
    "t,y1,z1,theta1\n0,0,0,0\n1,0,x,0\n2,0,0,0\n3,0,0,0\n4,0,0,0\n",
])
def test_bad_csv_exits_2_and_writes_nothing(tmp_path, capsys, content):
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    out = tmp_path / "out"
    rc = main(["simulate", "--scenario", str(bad), "--planner", "unactuated", "--out", str(out), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "error" in err
    assert not out.exists()
    assert _leftovers(tmp_path) == []
    # an existing, empty out dir stays empty
    out.mkdir()
    assert main(["simulate", "--scenario", str(bad), "--planner", "unactuated", "--out", str(out), "--quiet"]) == 2
    assert list(out.iterdir()) == []


def test_missing_csv_exits_2(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["simulate", "--scenario", str(tmp_path / "nope.csv"), "--planner", "unactuated", "--out", str(out)])
    assert rc == 2
    assert "nope.csv" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("content,fragment", [
    ("[object]\ndz = 'tall'\n", "object.dz"),
    ("[objekt]\n", "objekt"),
    ("[cost\n", "TOML"),
    ("[platform.geometry]\nleg_min_m = 0.6\n", "leg_min_m"),
])
def test_bad_config_exits_2_and_writes_nothing(tmp_path, capsys, content, fragment):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(content)
    out = tmp_path / "out"
    rc = main(["simulate", "--scenario", "horizontal", "--planner", "unactuated", "--out", str(out),
               "--config", str(cfg), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(cfg) in err and fragment in err
    assert "Traceback" not in err
    assert not out.exists()
    assert _leftovers(tmp_path) == []


def test_missing_config_exits_2(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["simulate", "--scenario", "horizontal", "--out", str(out), "--config", str(tmp_path / "no.toml")])
    assert rc == 2
    assert "no.toml" in capsys.readouterr().err
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# argparse
# ---------------------------------------------------------------------------------------------

def test_help(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    assert "simulate" in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--scenario", "--planner", "--out", "--config"):
        assert flag in out


def test_unknown_planner_rejected(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--scenario", "horizontal", "--planner", "magic", "--out", str(tmp_path / "o")])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_missing_required_arguments_rejected(capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--planner", "unactuated"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        main([])
    assert info.value.code == 2


# ---------------------------------------------------------------------------------------------
# The installed console script
# ---------------------------------------------------------------------------------------------

@pytest.mark.skipif(shutil.which(str(AAC)) is None, reason=f"console script not installed at {AAC}")
def test_console_script_runs_with_a_config(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text("[scenario.horizontal]\nduration_s = 4.0\n\n[simulation]\ndt_s = 0.01\n")
    out = tmp_path / "run"
    proc = subprocess.run(
        [str(AAC), "simulate", "--scenario", "horizontal", "--planner", "unactuated", "--out", str(out),
         "--config", str(cfg)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert str(out) in proc.stderr  # the one-line report
    run = Run(out)
    assert len(run.cols["t"]) == 401  # 4 s at 10 ms: the config was applied
    assert run.summary["params"]["dt_s"] == 0.01
    assert run.metrics["mu_peak"] == pytest.approx(4.0 / 9.81, rel=0.01)
    assert (out / "plot.png").stat().st_size > 1000
