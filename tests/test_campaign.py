"""aac campaign: the shipped smoke campaign on the local pool and on a Dask cluster of separate
processes (identical rows), resume after an interruption, a raising run, reproduction of a row
by its command line, the report, designs and bad specs."""
from __future__ import annotations

import csv
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tools.campaign import TIMING_COLUMNS, read_rows, run_campaign
from tools.campaign_spec import load_spec, spec_from_dict, toml_dumps
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "campaigns" / "smoke.toml"
BIN = Path(sys.executable).parent

TINY = """
[campaign]
name = "tiny"
planners = ["fmpa3"]
seeds = [0]
scenarios = ["vibration:1"]

[config.hil]
duration_s = 0.6
bringup_s = 0.3

[config.scenario.vibration]
start_s = 0.05
fade_s = 0.2

[config.scenario.accel]
t0_s = 0.05

[factors]
"hil.drive.bandwidth_hz" = [3.0, 4.0]
"""


def _comparable(rows, out_dir):
    """Rows without the wall-clock columns, the folder's path taken out of the command line."""
    skip = set(TIMING_COLUMNS)
    return [{k: (v.replace(str(out_dir), "DIR") if isinstance(v, str) else v)
             for k, v in r.items() if k not in skip} for r in rows]


@pytest.fixture(scope="module")
def smoke_local(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "local"
    state = run_campaign(load_spec(SMOKE), out, workers=2, quiet=True)
    return out, state


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    spec = folder / "tiny.toml"
    spec.write_text(TINY)
    out = folder / "ref"
    run_campaign(load_spec(spec), out, workers=2, quiet=True, report=False)
    return spec, out


def test_smoke_campaign_runs_every_run_and_writes_consistent_tables(smoke_local):
    out, state = smoke_local
    rows = read_rows(out)
    assert state["status"] == "complete" and len(rows) == state["runs"] == 20
    assert all(r["outcome"] == "ok" for r in rows)
    assert [r["index"] for r in rows] == list(range(20))
    runs = [r for r in rows if r["role"] == "run"]
    base = {r["key"]: r for r in rows if r["role"] == "baseline"}
    assert len(runs) == len(base) == 10
    for r in runs:  # paired: same world (scenario, factors) and seed, the baseline's planner
        b = next(x for x in base.values() if x["scenario"] == r["scenario"] and x["point"] == r["point"])
        assert b["seed"] == r["seed"] and b["planner"] == "unactuated"
        assert r["baseline_mu_peak"] == b["mu_peak"]
        assert r["mu_ratio"] == pytest.approx(r["mu_peak"] / max(b["mu_peak"], 0.01))
        assert r["fail_baseline_ratio"] == (r["mu_ratio"] > 1.0)
        assert r["fail_slid"] == r["slid"] and r["fail_mu_peak"] == (r["mu_peak"] > r["mu_s"])
    # the unactuated tray on horizontal: 4 m/s^2 peak would need 0.408, but the 1.2 s window ends
    # during the pulse; the planner must beat it there by far
    hz = [r for r in runs if r["scenario"] == "horizontal"]
    assert all(r["mu_ratio"] < 0.5 for r in hz)
    # CSV and parquet hold the same values
    with open(out / "runs.csv", newline="") as handle:
        csv_rows = list(csv.DictReader(handle))
    assert len(csv_rows) == 20
    for c, p in zip(csv_rows, rows):
        assert c["key"] == p["key"]
        assert float(c["mu_peak"]) == p["mu_peak"]
        assert c["failed"] == ("true" if p["failed"] else "false")
    assert not [p for p in out.iterdir() if ".tmp" in p.name]


def test_report_has_every_part_and_rebuilds(smoke_local, capsys):
    out, _ = smoke_local
    text = (out / "report.md").read_text()
    for part in ("## Per planner", "## The ten worst runs", "## Sensitivity of mu_peak to each factor",
                 "**hil.drive.bandwidth_hz**", "**family**", "mu_peak.png", "ratio.png", "failures.png"):
        assert part in text
    worst = [line for line in text.splitlines() if line.startswith("| fmpa3 |") and "`aac hil" in line]
    assert len(worst) == 10 and all("--config " in line and "--seed 0" in line for line in worst)
    for name in ("mu_peak.png", "ratio.png", "failures.png", "sensitivity.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    (out / "report.md").unlink()
    assert main(["campaign", "report", str(out)]) == 0
    assert (out / "report.md").read_text() == text


def test_worst_run_reproduces_alone_from_its_command_line(smoke_local, tmp_path):
    out, _ = smoke_local
    rows = [r for r in read_rows(out) if r["role"] == "run"]
    row = max(rows, key=lambda r: r["mu_peak"])
    argv = shlex.split(row["command"])
    assert argv[:2] == ["aac", "hil"]
    argv[argv.index("--out") + 1] = str(tmp_path / "repro")
    assert main(argv[1:] + ["--quiet"]) == 0
    metrics = json.loads((tmp_path / "repro" / "summary.json").read_text())["metrics"]
    for k in ("mu_peak", "mu_rms", "n_min_min", "theta2_peak", "stroke_peak"):
        assert metrics[k] == row[k], k


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dask_cluster_gives_identical_rows(tiny, tmp_path):
    """A scheduler and a worker as separate processes on 127.0.0.1 (no dashboard)."""
    port = _free_port()
    env = dict(os.environ)
    logs = [open(tmp_path / n, "w") for n in ("scheduler.log", "worker.log")]
    scheduler = subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], stdout=logs[0], stderr=subprocess.STDOUT, env=env,
                                 cwd=tmp_path, start_new_session=True)
    procs = [scheduler]
    try:
        worker = subprocess.Popen([str(BIN / "dask"), "worker", f"tcp://127.0.0.1:{port}", "--host", "127.0.0.1",
                                   "--nthreads", "1", "--nworkers", "2", "--no-dashboard"],
                                  stdout=logs[1], stderr=subprocess.STDOUT, env=env, cwd=tmp_path,
                                  start_new_session=True)
        procs.append(worker)
        from distributed import Client

        # Start-up only: two worker processes importing numpy, scipy and the HIL on a loaded 2-core
        # machine have taken over a minute. A process that died fails at once, with both logs.
        deadline = time.monotonic() + 180
        while True:
            try:
                with Client(f"tcp://127.0.0.1:{port}", timeout="5s") as c:
                    if len(c.scheduler_info()["workers"]) >= 2:
                        break
            except OSError:
                pass
            alive = all(p.poll() is None for p in procs)
            if not alive or time.monotonic() > deadline:
                for f in logs:
                    f.flush()
                pytest.fail(f"{'a dask process exited' if not alive else 'workers did not register in 180 s'}:\n"
                            + "\n".join(f"--- {n}\n{(tmp_path / n).read_text()}"
                                         for n in ("scheduler.log", "worker.log")))
            time.sleep(0.5)
        out = tmp_path / "dask"
        spec, ref = tiny
        state = run_campaign(load_spec(spec), out, scheduler=f"tcp://127.0.0.1:{port}", quiet=True, report=False)
        assert state["engine"] == "dask" and state["status"] == "complete" and state["workers"] == 2
        rows = read_rows(out)
        assert len(rows) == 4 and all(r["outcome"] == "ok" for r in rows)
        assert _comparable(rows, out) == _comparable(read_rows(ref), ref)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in logs:
            f.close()


@pytest.fixture(scope="module")
def longer(tmp_path_factory):
    """TINY with twelve drive bandwidths (twelve runs, several seconds on one worker): runs are
    left to interrupt after the first rows are written (every 2 s)."""
    folder = tmp_path_factory.mktemp("longer")
    spec = folder / "longer.toml"
    spec.write_text(TINY.replace("[3.0, 4.0]", str([2.2 + 0.25 * i for i in range(12)])))
    out = folder / "ref"
    run_campaign(load_spec(spec), out, workers=2, quiet=True, report=False)
    return spec, out


def test_interrupted_campaign_resumes_to_the_same_rows(longer, tmp_path):
    spec, ref = longer
    out = tmp_path / "run"
    cmd = [str(BIN / "aac"), "campaign", str(spec), "--out", str(out), "--workers", "1", "--quiet"]
    # Ctrl-C's default disposition in the child: a test run started in the background of a shell
    # without job control (nohup, `make test &` in a script) inherits SIGINT ignored, and Python
    # then installs no KeyboardInterrupt handler: the campaign would run to its end
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out / "runs.parquet").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err
    partial = read_rows(out)
    total = len(read_rows(ref))
    assert 1 <= len(partial) < total
    assert not [p for p in out.iterdir() if ".tmp" in p.name]
    # without --resume the folder is refused; with it, only the missing runs run
    assert main(["campaign", str(spec), "--out", str(out), "--quiet"]) == 2
    assert main(["campaign", str(spec), "--out", str(out), "--resume", "--workers", "1", "--quiet"]) == 0
    state = json.loads((out / "campaign.json").read_text())
    assert state["skipped"] == len(partial) and state["ran_now"] == total - len(partial)
    assert _comparable(read_rows(out), out) == _comparable(read_rows(ref), ref)


def test_a_raising_run_is_recorded_and_the_campaign_goes_on(tmp_path, monkeypatch):
    import tools.hil

    real = tools.hil.run_hil_spec

    def flaky(scenario, planner, config, **kw):
        if scenario == "vibration:1" and planner == "fmpa3":
            raise RuntimeError("drive 3 exploded")
        return real(scenario, planner, config, **kw)

    monkeypatch.setattr(tools.hil, "run_hil_spec", flaky)
    table = read_toml_text(TINY)
    table["factors"] = {}
    spec = spec_from_dict(table, None, "x")
    state = run_campaign(spec, tmp_path / "c", workers=0, quiet=True, report=True)
    rows = read_rows(tmp_path / "c")
    assert state["errors"] == 1 and len(rows) == 2
    bad = [r for r in rows if r["outcome"] == "error"]
    assert len(bad) == 1 and "RuntimeError: drive 3 exploded" in bad[0]["error"] and bad[0]["failed"]
    assert all(r["outcome"] == "ok" for r in rows if r is not bad[0])
    assert "## Runs that raised" in (tmp_path / "c" / "report.md").read_text()


def read_toml_text(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def test_designs_are_deterministic_and_cover_the_ranges():
    base = {"campaign": {"planners": ["fmpa3"], "scenarios": ["horizontal"], "samples": 16, "seed": 3},
            "factors": {"hil.drive.bandwidth_hz": {"distribution": "uniform", "low": 2.0, "high": 4.0},
                        "hil.drive.damping": {"distribution": "log-uniform", "low": 0.4, "high": 1.0},
                        "object.mu_s": {"distribution": "normal", "mean": 0.3, "std": 0.05, "low": 0.1},
                        "hil.imu_lever_arm_m": [[0.0, 0.0], [0.1, 0.2]]}}
    for design in ("random", "lhs", "sobol"):
        table = json.loads(json.dumps(base))
        table["campaign"]["design"] = design
        a, b = spec_from_dict(table), spec_from_dict(table)
        assert a.points == b.points and len(a.points) == 16
        bw = np.array([p["hil.drive.bandwidth_hz"] for p in a.points])
        damping = np.array([p["hil.drive.damping"] for p in a.points])
        assert np.all((bw >= 2.0) & (bw <= 4.0)) and np.all((damping >= 0.4) & (damping <= 1.0))
        assert all(p["object.mu_s"] >= 0.1 for p in a.points)
        assert {tuple(p["hil.imu_lever_arm_m"]) for p in a.points} == {(0.0, 0.0), (0.1, 0.2)}
        if design in ("lhs", "sobol"):  # stratified: one point per 1/16 of the range
            assert sorted(np.floor((bw - 2.0) / 2.0 * 16).astype(int)) == list(range(16))
        assert len(a.tasks) == 32  # 16 points x (fmpa3 + baseline)
    table = json.loads(json.dumps(base))
    table["factors"] = {"hil.drive.bandwidth_hz": [2.0, 3.0, 4.0], "object.dz": [0.03, 0.05]}
    table["campaign"].update(design="grid", planners=["fmpa3", "washout"], seeds=[0, 1],
                             scenarios=["horizontal", "sill:0..2"])
    spec = spec_from_dict(table)
    assert len(spec.points) == 6 and spec.scenarios == ["horizontal", "sill:0", "sill:1", "sill:2"]
    assert len(spec.tasks) == 6 * 4 * 2 * 3
    assert len({t.key for t in spec.tasks}) == len(spec.tasks)


def test_run_config_files_round_trip():
    table = {"hil": {"drive": {"bandwidth_hz": 3.25}, "imu_lever_arm_m": [0.1, -0.2]},
             "object": {"mu_s": 0.1 + 0.2}, "scenario": {"rough": {"iso_class": "B"}}, "firmware": {}}
    import tomllib

    back = tomllib.loads(toml_dumps(table))
    assert back["hil"] == table["hil"] and back["object"]["mu_s"] == 0.1 + 0.2
    assert back["scenario"] == table["scenario"]


@pytest.mark.parametrize("patch, message", [
    ({"campaign": {"nmae": "x"}}, "unknown key 'campaign.nmae'"),
    ({"campaing": {"name": "x"}}, "unknown key 'campaing'"),
    ({"campaign": {"design": "taguchi"}}, "campaign.design"),
    ({"campaign": {"design": "lhs"}}, "campaign.samples"),
    ({"campaign": {"planners": ["fmpa9"]}}, "unknown planner 'fmpa9'"),
    ({"campaign": {"baseline": "nothing"}}, "unknown planner 'nothing'"),
    ({"campaign": {"seeds": [-1]}}, "campaign.seeds"),
    ({"campaign": {"scenarios": ["rough:x"]}}, "seed must be an integer"),
    ({"campaign": {"scenarios": ["bumpy:1"]}}, "unknown scenario family 'bumpy'"),
    ({"campaign": {"scenarios": ["sill:3..1"]}}, "empty seed range"),
    ({"campaign": {"config": "missing.toml"}}, "missing.toml"),
    ({"config": {"hil": {"drive": {"bandwith_hz": 3}}}}, "hil.drive.bandwith_hz"),
    ({"factors": {"hil.drive.bandwith_hz": [3.0]}}, "hil.drive.bandwith_hz"),
    ({"factors": {"hil.drive.bandwidth_hz": ["fast"]}}, "hil.drive.bandwidth_hz: expected a number"),
    ({"factors": {"hil.drive.bandwidth_hz": [-3.0]}}, "bandwidth_hz"),
    ({"factors": {"hil.drive.bandwidth_hz": []}}, "empty"),
    ({"factors": {"object.mu_s": {"distribution": "cauchy"}}}, "distribution must be one of"),
    ({"factors": {"object.mu_s": {"distribution": "uniform", "low": 0.5, "high": 0.2}}}, "low < high"),
    ({"factors": {"object.mu_s": {"distribution": "log-uniform", "low": 0.0, "high": 0.2}}}, "low > 0"),
    ({"factors": {"object.mu_s": {"distribution": "normal", "mean": 0.3}}}, "std"),
    ({"factors": {"object.mu_s": {"distribution": "uniform", "low": 0.1, "high": 0.5, "scale": 2}}},
     "unknown key"),
    ({"factors": {"object.mu_s": {"distribution": "uniform", "low": 0.1, "high": 0.5}}}, "needs levels"),
    ({"factors": {"hil.seed": [1, 2]}}, "campaign.seeds"),
    ({"thresholds": {"baseline_ratio_max": -1.0}}, "thresholds.baseline_ratio_max"),
    ({"thresholds": {"slid": "yes"}}, "thresholds.slid"),
])
def test_bad_specs_exit_2_naming_the_key(tmp_path, capsys, patch, message):
    table = {"campaign": {"planners": ["fmpa3"], "scenarios": ["horizontal"]}}
    for section, values in patch.items():
        table.setdefault(section, {}).update(values)
    path = tmp_path / "bad.toml"
    path.write_text(toml_dumps(table))
    assert main(["campaign", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "bad.toml" in err
    assert not (tmp_path / "out").exists()


def test_bad_command_lines_exit_2(tmp_path, capsys):
    (tmp_path / "s.toml").write_text("[campaign]\nscenarios = ['horizontal']\n")
    assert main(["campaign", str(tmp_path / "s.toml")]) == 2                      # no --out
    assert main(["campaign", "report", str(tmp_path)]) == 2                      # not a campaign
    assert main(["campaign", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    assert main(["campaign", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"),
                 "--scheduler", "127.0.0.1:8786"]) == 2
    (tmp_path / "t.toml").write_text("[campaign\n")
    assert main(["campaign", str(tmp_path / "t.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_resume_refuses_a_changed_spec(tiny, tmp_path):
    spec, ref = tiny
    changed = tmp_path / "changed.toml"
    changed.write_text(spec.read_text().replace("[3.0, 4.0]", "[3.0, 5.0]"))
    assert main(["campaign", str(changed), "--out", str(ref), "--resume", "--quiet"]) == 2


def test_shipped_specs_are_valid():
    for name, at_least in (("smoke.toml", 20), ("robustness.toml", 500), ("tuning.toml", 10),
                           ("families3d.toml", 60)):
        spec = load_spec(ROOT / "campaigns" / name)
        assert len(spec.tasks) >= at_least, name


def test_keys_hash_only_what_a_run_reads():
    """The tuning grid sweeps planner.fmpa3: its unactuated baseline is one run per scenario and
    seed; a family parameter changes only that family's runs; anything the run reads changes it."""
    spec = load_spec(ROOT / "campaigns" / "tuning.toml")
    base = [t for t in spec.tasks if t.role == "baseline"]
    assert len(base) == len(spec.scenarios) * len(spec.campaign.seeds) == 8
    assert all(t.baseline_key in {b.key for b in base} for t in spec.tasks if t.role == "run")
    from tools.campaign_spec import run_key
    from tools.config import Config, config_to_dict

    d = config_to_dict(Config())
    k = run_key(d, "rough:1", "fmpa3", 0)
    changed = json.loads(json.dumps(d))
    changed["scenario"]["sill"]["height_m"] = 0.02
    assert run_key(changed, "rough:1", "fmpa3", 0) == k and run_key(changed, "sill:1", "fmpa3", 0) != run_key(d, "sill:1", "fmpa3", 0)
    changed["planner"]["washout"]["tilt_lp_hz"] = 0.5
    assert run_key(changed, "rough:1", "fmpa3", 0) == k
    changed["hil"]["drive"]["damping"] = 0.6
    assert run_key(changed, "rough:1", "fmpa3", 0) != k
    assert run_key(d, "rough:1", "fmpa3", 1) != k and run_key(d, "rough:2", "fmpa3", 0) != k


def test_unreachable_scheduler_exits_3(tmp_path, capsys, monkeypatch):
    import tools.campaign

    monkeypatch.setattr(tools.campaign, "DASK_CONNECT_TIMEOUT", "2s")
    port = _free_port()
    (tmp_path / "s.toml").write_text(TINY)
    assert main(["campaign", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--quiet",
                 "--scheduler", f"tcp://127.0.0.1:{port}"]) == 3
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


TINY3D = """
[campaign]
name = "tiny3d"
planners = ["fmpa3"]
seeds = [0]
scenarios = ["turn:1", "sill-left:1"]

[config.hil]
duration_s = 1.6
bringup_s = 0.3

[config.scenario.turn-family]
lead_in_s = 0.2
run_out_s = 0.2

[config.scenario.sill]
first_m = 0.1
duration_s = 2.0
"""


def test_3d_families_run_in_the_3d_hil(tmp_path):
    """turn:SEED and sill-left:SEED in a campaign: the 3-D HIL (the 6-DOF firmware, fmpa3 as
    fmpa3d), paired with the unactuated baseline on the same world and seed; a row's command is
    the aac hil one and reproduces the row's metrics, the 3-D ones included."""
    spec_file = tmp_path / "tiny3d.toml"
    spec_file.write_text(TINY3D)
    spec = load_spec(spec_file)
    assert spec.scenarios == ["turn:1", "sill-left:1"]
    out = tmp_path / "out"
    run_campaign(spec, out, workers=0, quiet=True, report=False)
    rows = read_rows(out)
    assert len(rows) == 4 and all(r["outcome"] == "ok" and r["runner"] == "hil" and r["motion"] == "3d"
                                  for r in rows), [(r["scenario"], r["error"]) for r in rows]
    assert {r["family"] for r in rows} == {"turn", "sill-left"}
    assert {(r["planner"], r["planner_run"]) for r in rows} == {("fmpa3", "fmpa3d"), ("unactuated", "unactuated")}
    assert all(r["bringup_complete"] and r["tilt_peak_rad"] is not None and r["spin_margin_min"] is not None
               for r in rows)
    base = {r["scenario"]: r for r in rows if r["role"] == "baseline"}
    assert all(base[s]["tilt_peak_rad"] < 1e-3 for s in base)  # the flat tray stays flat
    runs = [r for r in rows if r["role"] == "run"]
    for r in runs:
        assert r["baseline_mu_peak"] == base[r["scenario"]]["mu_peak"]
        assert r["mu_ratio"] == pytest.approx(r["mu_peak"] / r["baseline_mu_peak"])
        # the 6-DOF firmware tilted the tray (turn:1 about 4.6 deg, sill-left:1 about 0.5 deg)
        assert r["tilt_peak_rad"] > (0.03 if r["family"] == "turn" else 0.003), r["scenario"]
    row = next(r for r in runs if r["family"] == "turn")
    argv = shlex.split(row["command"])
    assert argv[:4] == ["aac", "hil", "--scenario", "turn:1"]
    argv[argv.index("--out") + 1] = str(tmp_path / "repro")
    assert main(argv[1:] + ["--quiet"]) == 0
    summary = json.loads((tmp_path / "repro" / "summary.json").read_text())
    assert summary["model"] == "3-D" and summary["planner"] == "fmpa3d"
    for k in ("mu_peak", "mu_rms", "n_min_min", "theta2_peak", "stroke_peak", "tilt_peak_rad",
              "stroke_peak_m", "spin_margin_min", "mu_ty_peak"):
        assert summary["metrics"][k] == row[k], k


def test_3d_family_keys_hash_their_own_tables():
    from tools.campaign_spec import run_key
    from tools.config import Config, config_to_dict

    d = config_to_dict(Config())
    changed = json.loads(json.dumps(d))
    changed["scenario"]["turn_family"]["v_max_m_s"] = 2.0
    assert run_key(changed, "turn:1", "fmpa3", 0) != run_key(d, "turn:1", "fmpa3", 0)
    assert run_key(changed, "sill-left:1", "fmpa3", 0) == run_key(d, "sill-left:1", "fmpa3", 0)
    changed["scenario"]["sill"]["track_m"] = 0.5
    assert run_key(changed, "sill-right:1", "fmpa3", 0) != run_key(d, "sill-right:1", "fmpa3", 0)
    changed["scenario"]["side_sill"]["height_m"] = 0.03
    assert run_key(changed, "side-sill", "fmpa3", 0) != run_key(d, "side-sill", "fmpa3", 0)
    # fmpa3 runs as fmpa3d on a 3-D scenario: its table, not fmpa3's
    other = json.loads(json.dumps(d))
    other["planner"]["fmpa3d"]["yaw_hold_hz"] = 3.0
    assert run_key(other, "turn:1", "fmpa3", 0) != run_key(d, "turn:1", "fmpa3", 0)
    assert run_key(other, "rough:1", "fmpa3", 0) == run_key(d, "rough:1", "fmpa3", 0)
