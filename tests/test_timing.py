"""``aac timing`` (tools/timing.py): report shapes, bus load and latency against hand
calculations, budget checks and exit codes.

Runs are short and on the simulated clock; the one real-time run asserts nothing about wall-clock
figures (docs/CONTRACTS.md), only that it completes and writes its files.
"""
from __future__ import annotations

import json
import math

import numpy as np

import pytest

from bus.messages import DEFAULT_TABLE
from firmware_py.app import STAGES
from tools.cli import main
from tools.timing import (DEFAULT_BUDGET_PATH, TimingBudget, bus_bound_hz, bus_load_report,
                          cyclic_frame_rates, latency_budget, load_budget)

STAT_KEYS = {"p50_us", "p99_us", "p999_us", "max_us"}
LENIENT = """
[cycle]
p99_us = 1e9
p99_period_fraction = 1e9
[deadlines]
max_misses = 1000000
max_miss_fraction_realtime = 1.0
[bus]
max_load = 10.0
[latency]
max_worst_ms = 1e9
max_typical_ms = 1e9
"""


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("timing")
    budget = root / "lenient.toml"
    budget.write_text(LENIENT)
    out = root / "report"
    rc = main(["timing", "--rate", "200", "--duration", "0.3", "--simulated-clock", "--quiet",
               "--budget", str(budget), "--report", str(out)])
    return rc, out


def test_report_files_keys_and_shapes(sim_run):
    rc, out = sim_run
    assert rc == 0
    for name in ("timing.md", "timing.json", "timing.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0
    data = json.loads((out / "timing.json").read_text())
    for key in ("rate_hz", "cycle", "stages", "deadline_misses", "bus_load", "max_rate_hz",
                "jitter", "cpu", "latency", "budget"):
        assert key in data
    assert data["rate_hz"] == 200.0
    assert data["mode"] == "simulated" and data["jitter"] is None
    assert STAT_KEYS <= set(data["cycle"])
    assert set(data["stages"]) == set(STAGES)
    for stats in list(data["stages"].values()) + [data["cycle"]]:
        assert STAT_KEYS <= set(stats)
        assert 0 < stats["p50_us"] <= stats["p99_us"] <= stats["p999_us"] <= stats["max_us"]
    assert data["cycles"] > 0 and data["cycle"]["n"] == data["cycles"]
    assert isinstance(data["deadline_misses"], int) and data["deadline_misses"] >= 0
    assert 0.0 < data["bus_load"] < 1.0
    assert data["max_rate_hz"] is None or data["max_rate_hz"] > 0
    assert data["budget"]["ok"] is True
    assert data["cpu"]["cores"] >= 1 and data["cpu"]["wall_s"] > 0
    md = (out / "timing.md").read_text()
    assert "| **cycle** |" in md and "End-to-end latency" in md


def test_bus_load_matches_hand_calculation(sim_run):
    # worst-case bits (docs/BUS.md): RPDO1/TPDO1 6 B std 115, SYNC 55, ACC/ARI 8 B ext 160,
    # heartbeat 1 B 65, FW_STATUS 8 B std 135
    bits_per_s = (6 * 115 * 200 + 55 * 200 + 6 * 115 * 200 + 2 * 160 * 200
                  + 6 * 65 * 10 + 135 * 10)
    assert bits_per_s == 356_250
    report = bus_load_report(cyclic_frame_rates(200.0), 1_000_000, DEFAULT_TABLE)
    assert report["load"] == pytest.approx(0.35625)
    assert bus_load_report(cyclic_frame_rates(200.0), 500_000, DEFAULT_TABLE)["load"] == \
        pytest.approx(0.7125)
    assert sum(r["bits_per_s"] for r in report["frames"]) == pytest.approx(bits_per_s)
    # the default run: 200 Hz, no [bus] bitrate -> 1 Mbit/s
    data = json.loads((sim_run[1] / "timing.json").read_text())
    assert data["bus_load"] == pytest.approx(0.35625)
    assert data["bus"]["bitrate"] == 1_000_000
    # rate at which the load reaches 0.5: (500000 - 64000 - 5250) / (2 * 690 + 55)
    assert bus_bound_hz(cyclic_frame_rates(200.0), 1_000_000, DEFAULT_TABLE, 0.5) == \
        pytest.approx((500_000 - 69_250) / 1435)


def test_latency_terms_add_up():
    lat = latency_budget(rate_hz=200.0, bitrate=1_000_000, table=DEFAULT_TABLE,
                         imu_latency_s=0.003, transport_delay_s=0.004, cycle_p50_us=400.0,
                         cycle_p99_us=900.0, jitter_p50_us=100.0, jitter_p99_us=2000.0)
    terms = lat["terms"]
    assert len(terms) == 6
    assert lat["total_worst_ms"] == pytest.approx(sum(t["worst_ms"] for t in terms))
    assert lat["total_typical_ms"] == pytest.approx(sum(t["typical_ms"] for t in terms))
    by = {t["term"]: t for t in terms}
    assert by["ACC + ARI on the bus"]["worst_ms"] == pytest.approx((160 + 2 * 160) / 1000)
    assert by["ACC + ARI on the bus"]["typical_ms"] == pytest.approx(2 * 131 / 1000)
    assert by["wait for the next cycle"]["worst_ms"] == pytest.approx(5.0 + 2.0)
    assert by["wait for the next cycle"]["typical_ms"] == pytest.approx(2.5 + 0.1)
    assert by["cycle compute"]["worst_ms"] == pytest.approx(0.9)
    assert by["6 RPDO1 + SYNC on the bus"]["worst_ms"] == pytest.approx((160 + 6 * 115 + 55) / 1000)
    assert by["6 RPDO1 + SYNC on the bus"]["typical_ms"] == pytest.approx((6 * 95 + 47) / 1000)
    assert lat["total_worst_ms"] == pytest.approx(3 + 0.48 + 7 + 0.9 + 0.905 + 4)
    assert all(t["worst_ms"] >= t["typical_ms"] for t in terms)


def test_exceeded_budget_exits_1_naming_the_line(tmp_path, capsys):
    budget = tmp_path / "tight.toml"
    budget.write_text("[cycle]\np99_us = 0.001\n[bus]\nmax_load = 0.9\n")
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--simulated-clock", "--quiet",
               "--budget", str(budget)])
    assert rc == 1
    err = capsys.readouterr().err
    assert "over budget: cycle.p99_us" in err
    assert "bus.max_load" not in err


def test_bus_line_over_at_500_kbit(tmp_path, capsys):
    budget = tmp_path / "b.toml"
    budget.write_text(LENIENT.replace("max_load = 10.0", "max_load = 0.5"))
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--simulated-clock", "--quiet",
               "--budget", str(budget), "--bitrate", "500000"])
    assert rc == 1
    assert "over budget: bus.max_load" in capsys.readouterr().err


@pytest.mark.parametrize("text, key", [
    ("[cycle]\np99_x = 3.0\n", "cycle.p99_x"),
    ("[deadlines]\nmax_misses = \"none\"\n", "deadlines.max_misses"),
    ("[deadlines]\nmax_misses = 1.5\n", "deadlines.max_misses"),
    ("[bus]\nmax_load = true\n", "bus.max_load"),
    ("[stages]\nplanning = 100.0\n", "stages.planning"),
    ("[timing]\nx = 1\n", "timing"),
])
def test_bad_budget_exits_2_naming_the_key(tmp_path, capsys, text, key):
    budget = tmp_path / "bad.toml"
    budget.write_text(text)
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--simulated-clock", "--quiet",
               "--budget", str(budget)])
    assert rc == 2
    err = capsys.readouterr().err
    assert key in err and str(budget) in err


def test_shipped_budget_is_the_default():
    assert DEFAULT_BUDGET_PATH.is_file()
    shipped = load_budget(None)
    default = TimingBudget()
    for name in ("cycle_p99_us", "cycle_p99_period_fraction", "max_misses",
                 "max_miss_fraction_realtime", "max_bus_load", "max_latency_worst_ms",
                 "max_latency_typical_ms"):
        assert getattr(shipped, name) == getattr(default, name), name
    assert shipped.cycle_p99_us == 500.0 and shipped.max_misses == 0


def test_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["timing", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--rate", "--duration", "--budget", "--report", "--simulated-clock",
                   "--config", "--scenario", "--planner", "--find-max-rate", "--bitrate"):
        assert option in out


def test_short_realtime_run_completes_and_writes_files(tmp_path):
    budget = tmp_path / "lenient.toml"
    budget.write_text(LENIENT)
    out = tmp_path / "rt"
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--quiet", "--budget", str(budget),
               "--report", str(out)])
    assert rc in (0, 1)  # no wall-clock assertion: the lenient budget only makes 0 likely
    data = json.loads((out / "timing.json").read_text())
    assert data["mode"] == "realtime"
    assert {"p50_us", "p99_us", "max_us"} <= set(data["jitter"])
    assert (out / "timing.md").is_file() and (out / "timing.png").is_file()


@pytest.mark.slow
def test_find_max_rate_simulated(tmp_path):
    budget = tmp_path / "lenient.toml"
    budget.write_text(LENIENT.replace("max_load = 10.0", "max_load = 0.5"))
    out = tmp_path / "fmr"
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--simulated-clock", "--quiet",
               "--find-max-rate", "--trial-duration", "0.1", "--budget", str(budget),
               "--report", str(out)])
    assert rc == 0
    data = json.loads((out / "timing.json").read_text())
    trials = data["max_rate"]["trials"]
    assert [round(t["rate_hz"]) for t in trials] == [200, 250, 333, 500, 1000]
    # the bus alone (1 Mbit/s, 0.5) stops at 300 Hz: 333 Hz and above cannot fit
    assert data["max_rate_hz"] in (200.0, 250.0)
    assert all(not t["fits"] for t in trials if t["rate_hz"] > 300)
    assert not math.isnan(data["max_rate"]["bus_bound_hz"])


# ---------------------------------------------------------------------------------------------
# Compute alone: record the firmware's bus input in the HIL, replay it on a ReplayBus
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def recorded():
    from hil.vehicle import load_scenario
    from tools.config import load_config
    from tools.timing import _run_config, record_hil

    config = load_config(None)
    cfg = _run_config(config, 200.0, 0.3)
    return record_hil(load_scenario("horizontal", config.scenario), "fmpa3", cfg)


def _rpdo_targets(sent):
    """[(node, raw target bytes, target_position)] of the RPDO1 frames in (id, bytes) pairs."""
    import can

    from bus.codec import DEFAULT_CODEC

    out = []
    for fid, data in sent:
        d = DEFAULT_CODEC.try_decode(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        if d.ok and d.name == "RPDO1":
            out.append((d.node, data[:4], d.values["target_position"]))
    return out


def test_replay_reexecutes_the_hil_runs_computation(recorded):
    from firmware_py.app import Firmware
    from tools.timing import replay

    r = replay(recorded, keep_sent=True)
    n_cycles = sum(1 for name, _, _ in recorded.events if name == "cycle")
    assert r["cycles_compared"] == n_cycles == len(recorded.setpoints) > 0
    assert r["setpoint_mismatches"] == 0 and r["first_mismatch_cycle"] is None
    assert isinstance(r["timed"]._fw, Firmware)
    assert r["timed"].first_active == recorded.timed.first_active is not None
    # the same frames, step by step (NMT, RPDO1, SYNC, FW_STATUS: ids and bytes)
    assert r["frames_sent"] == recorded.frames_sent
    assert r["frames_received"] == recorded.frames_received > 0
    assert [list(s) for s in r["sent_per_step"]] == [sent for _, sent in recorded.steps]
    # ... in particular the commanded RPDO1 target positions, bit-identical, and the run moved
    hil_targets = _rpdo_targets(x for _, sent in recorded.steps for x in sent)
    replay_targets = _rpdo_targets(x for sent in r["sent_per_step"] for x in sent)
    assert len(hil_targets) > 6 * 40 and replay_targets == hil_targets
    assert len({t for _, _, t in hil_targets}) > 6
    setpoints = [np.frombuffer(b) for b in recorded.setpoints if b is not None]
    assert len(setpoints) > 40 and np.ptp(np.array(setpoints), axis=0).max() > 0
    # the replay's stage times cover the same ACTIVE cycles as the HIL run's
    assert len(r["timed"]._fw.stage_times()["total"]) == len(recorded.timed._fw.stage_times()["total"])


def test_replay_detects_a_divergence(recorded):
    import dataclasses

    from tools.timing import replay

    setpoints = list(recorded.setpoints)
    k = max(i for i, b in enumerate(setpoints) if b is not None)
    setpoints[k] = (np.frombuffer(setpoints[k]) + 1e-12).tobytes()
    r = replay(dataclasses.replace(recorded, setpoints=setpoints))
    assert r["setpoint_mismatches"] == 1 and r["first_mismatch_cycle"] == k


def test_replay_bus_returns_the_frames_then_none_and_counts_sends():
    import can

    from hal.replay_bus import ReplayBus

    bus = ReplayBus()
    frames = [can.Message(arbitration_id=i, data=bytes([i]), timestamp=0.1 * i) for i in (1, 2)]
    bus.load(frames)
    assert bus.recv(timeout=0) is frames[0] and bus.recv(0) is frames[1]
    assert bus.recv(timeout=0) is None and bus.recv(0) is None
    msg = can.Message(arbitration_id=0x80, data=b"")
    bus.send(msg)
    bus.send(msg, timeout=0)
    assert bus.frames_sent == 2 and bus.sent is None and bus.frames_received == 2
    bus.load([])
    assert bus.recv(0) is None
    bus.shutdown()


def test_simulated_clock_is_the_replay_and_gates_on_it(sim_run):
    rc, out = sim_run
    data = json.loads((out / "timing.json").read_text())
    assert data["simulated_clock_mode"] == "replay"
    rp = data["replay"]
    assert rp["verified"] is True and rp["setpoint_mismatches"] == 0 and rp["cycles_compared"] > 0
    assert len(rp["runs"]) == rp["runs_count"] >= 1
    best = rp["runs"][rp["best_run"] - 1]
    assert best["cycle"]["p99_us"] == data["cycle"]["p99_us"]
    assert best["cycle_cpu_p99_us"] == data["cycle_cpu"]["p99_us"]
    assert best["cycle_cpu_p99_us"] == min(x["cycle_cpu_p99_us"] for x in rp["runs"])
    lines = {x["line"]: x for x in data["budget"]["lines"]}
    assert lines["cycle.p99_us"]["value"] == data["cycle_cpu"]["p99_us"]  # gates on CPU time
    assert "CPU time" in lines["cycle.p99_us"]["what"]
    assert data["cycle"]["p99_us"] is not None  # the wall clock is reported beside it
    cycle_term = next(t for t in data["latency"]["terms"] if "cycle" in t["note"])
    assert cycle_term["worst_ms"] == pytest.approx(1e-3 * data["cycle_cpu"]["p99_us"])
    ih = data["in_hil"]
    assert set(ih["stages"]) == set(STAGES) and STAT_KEYS <= set(ih["cycle"])
    assert ih["cycles"] == data["cycles"]
    md = (out / "timing.md").read_text()
    assert "Compute alone (replay) vs inside the HIL run" in md


def test_in_hil_keeps_the_old_figures(tmp_path):
    budget = tmp_path / "lenient.toml"
    budget.write_text(LENIENT)
    out = tmp_path / "inhil"
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--simulated-clock", "--in-hil",
               "--quiet", "--budget", str(budget), "--report", str(out)])
    assert rc == 0
    data = json.loads((out / "timing.json").read_text())
    assert data["mode"] == "simulated" and data["simulated_clock_mode"] == "in_hil"
    assert "replay" not in data and "in_hil" not in data
    for key in ("rate_hz", "cycle", "stages", "deadline_misses", "bus_load", "max_rate_hz"):
        assert key in data
    for stats in list(data["stages"].values()) + [data["cycle"]]:
        assert STAT_KEYS <= set(stats)


def test_in_hil_needs_the_simulated_clock(capsys):
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--in-hil", "--quiet"])
    assert rc == 2
    assert "--in-hil" in capsys.readouterr().err


def _measurement(mode: str, wall_p99_us: float, cpu_p99_us: float) -> dict:
    stats = {"n": 100, "p50_us": 100.0, "p999_us": 0.0, "max_us": 0.0}
    return {"mode": mode, "period_us": 5000.0,
            "cycle": {**stats, "p99_us": wall_p99_us, "max_us": wall_p99_us},
            "cycle_cpu": {**stats, "p99_us": cpu_p99_us, "max_us": cpu_p99_us},
            "stages": {name: {**stats, "p99_us": 10.0} for name in STAGES},
            "deadline_misses": 0, "deadline_detail": {"fraction": 0.0}}


def test_compute_alone_gates_on_cpu_time_real_time_on_the_wall_clock():
    """Issue 12: a busy machine's 4.3 ms wall-clock p99 (CPU time 0.39 ms) must not fail the
    compute-alone check; in real time the same wall clock is over the 500 us budget."""
    from tools.timing import check_budget

    budget = TimingBudget(cycle_max_us=1000.0)
    sim = {x["line"]: x for x in check_budget(_measurement("simulated", 4300.0, 390.0), budget)}
    assert sim["cycle.p99_us"]["ok"] and sim["cycle.p99_us"]["value"] == 390.0
    assert sim["cycle.p99_period_fraction"]["ok"] and sim["cycle.max_us"]["ok"]
    sim = {x["line"]: x for x in check_budget(_measurement("simulated", 300.0, 600.0), budget)}
    assert not sim["cycle.p99_us"]["ok"]  # CPU time over the budget fails, whatever the wall
    rt = {x["line"]: x for x in check_budget(_measurement("realtime", 4300.0, 390.0), budget)}
    assert not rt["cycle.p99_us"]["ok"] and rt["cycle.p99_us"]["value"] == 4300.0


def test_3d_scenario_times_the_6dof_firmware(tmp_path, monkeypatch):
    """``aac timing --simulated-clock --scenario turn``: the 6-DOF firmware as ``aac hil`` runs it
    (fmpa3 as fmpa3d, firmware.motion "3d"), recorded in the 3-D HIL and replayed bit for bit
    into the turn's entry; figures present (none asserted: speed is for benchmarks)."""
    import tools.timing

    recordings = []

    def keep(*args, **kwargs):
        recordings.append(record_hil(*args, **kwargs))
        return recordings[-1]

    record_hil = tools.timing.record_hil
    monkeypatch.setattr(tools.timing, "record_hil", keep)
    budget = tmp_path / "lenient.toml"
    budget.write_text(LENIENT)
    config = tmp_path / "short.toml"
    config.write_text("[scenario.turn]\nlead_in_s = 0.2\n")
    out = tmp_path / "report"
    rc = main(["timing", "--rate", "200", "--duration", "0.6", "--simulated-clock", "--quiet",
               "--scenario", "turn", "--replay-runs", "1", "--config", str(config),
               "--budget", str(budget), "--report", str(out)])
    assert rc == 0
    data = json.loads((out / "timing.json").read_text())
    assert (data["scenario"], data["planner"], data["planner_requested"], data["motion"]) == (
        "turn", "fmpa3d", "fmpa3", "3d")
    rp = data["replay"]
    assert rp["verified"] is True and rp["setpoint_mismatches"] == 0 and rp["cycles_compared"] > 100
    assert STAT_KEYS <= set(data["cycle_cpu"]) and set(STAGES) <= set(data["stages"])
    # the replayed firmware is the one the harness built (6-DOF), not the one requested
    (rec,) = recordings
    assert rec.planner == "fmpa3d" and rec.config.firmware.is_3d and rec.timed._fw.is_3d
    setpoints = np.array([np.frombuffer(b) for b in rec.setpoints if b is not None])
    assert len(setpoints) > 40 and np.ptp(setpoints, axis=0).max() > 1e-4  # the legs moved into the turn


def test_3d_scenario_with_a_planar_only_planner_exits_2(capsys):
    rc = main(["timing", "--rate", "200", "--duration", "0.2", "--simulated-clock", "--quiet",
               "--scenario", "turn", "--planner", "oca"])
    assert rc == 2
    assert "fmpa3d" in capsys.readouterr().err
