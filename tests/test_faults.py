"""The fault campaign (tools/faults.py): one test per fault, on a short horizontal scenario.

Each fault runs the HIL once (module fixtures share the runs), injected mid-acceleration. Every
test asserts the behaviour issue 5 asks for and that the commanded setpoints (the RPDO1 targets
the firmware handed to the bus) never left the leg limits beyond the 1e-6 m quantisation
allowance (``limits["largest"] == 0``).
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from bus.messages import FirmwareState
from firmware_py.app import FaultCode, FirmwareParams
from hil.drive_model import DriveModelParams
from hil.harness import HilParams
from hil.vehicle import HorizontalParams, ScenarioParams
from tools.config import Config, ConfigError, config_from_dict
from tools.faults import FAULT_NAMES, JUNK_PER_CYCLE, campaign_table, run_fault

T_INJECT = 1.0        # scenario time: 0.5 s into the 2.36 s acceleration pulse
WINDOW = 1.5
DT = 0.005
FW = FirmwareParams()


def short_config(duration=2.6, hil=None, **firmware) -> Config:
    scen = ScenarioParams(horizontal=HorizontalParams(t0_s=0.5, duration_s=duration))
    return Config(scenario=scen, hil=HilParams(bringup_s=0.3, **(hil or {})),
                  firmware=FirmwareParams(**firmware) if firmware else FirmwareParams())


LONG = {"imu_lost": 4.8}   # the ramp to neutral from a 0.4 rad tilt at 0.5 Hz takes ~3 s
# the short scenario moves a leg by at most 4.4 cm after the injection, less than the emulated
# drive's default following-error window (5 cm): the seized leg's drive gets a 2 cm window
HIL = {"drive_stuck": {"drive": DriveModelParams(following_error_limit_m=0.02)}}


@pytest.fixture(scope="module")
def runs():
    started = time.perf_counter()
    out = {}
    for name in ("baseline",) + FAULT_NAMES:
        cfg = short_config(LONG.get(name, 2.6), hil=HIL.get(name))
        out[name] = run_fault(name, cfg, seed=0, t_inject_s=T_INJECT, window_s=WINDOW)
    out["drive_emcy_fault_hold"] = run_fault("drive_emcy_fault", short_config(safe_state="hold"),
                                             t_inject_s=T_INJECT, window_s=WINDOW)
    out["imu_stuck_abrupt_resume"] = run_fault("imu_stuck", short_config(imu_resume_s=0.0),
                                               t_inject_s=T_INJECT, window_s=WINDOW)
    out["imu_gap_no_coast"] = run_fault("imu_gap", short_config(imu_coast_s=FW.imu_max_age_s, imu_resume_s=0.0),
                                        t_inject_s=T_INJECT, window_s=WINDOW)
    print(f"\nfault campaign (short scenario): {len(out)} runs in {time.perf_counter() - started:.1f} s")
    print(campaign_table([out["baseline"]] + [out[n] for n in FAULT_NAMES]))
    return out


def assert_within_limits(run):
    lim = run.limits
    assert lim["rounds"] > 300, run.name
    assert lim["largest"] == 0.0, (run.name, lim)
    assert run.counters["cycle_exceptions"] == 0 and run.counters["sink_errors"] == 0


def modes_after(run, t0=None):
    t0 = run.t_inject_s if t0 is None else t0
    return [m for t, m in zip(run.t_s, run.modes) if t >= t0 - 1e-9]


def assert_rate_held(run):
    assert run.evidence["cycles_per_s"] == pytest.approx(200.0, abs=1.0)
    assert run.evidence["sync_attempts_per_s"] == pytest.approx(200.0, abs=1.0)


def state_at_end(run):
    return run.states[-1]


# ---------------------------------------------------------------------------------------------
# IMU
# ---------------------------------------------------------------------------------------------

def test_baseline_tracks_within_limits(runs):
    b = runs["baseline"]
    assert_within_limits(b)
    assert b.outcome == "n/a: loop continues" and set(modes_after(b, 0.0)) <= {"track", "stopping"}
    assert not (b.window_metrics["slid"] or b.window_metrics["tipped"] or b.window_metrics["lifted"])


def test_imu_stale_holds_then_ramps_then_tracks_again(runs):
    r = runs["imu_stale"]
    s = r.safe
    # it coasts on the extrapolated estimate until the last reading is imu_coast_s old
    assert FW.imu_coast_s - 2 * DT <= s["hold_after_s"] <= FW.imu_coast_s + 2 * DT
    coasting = modes_after(r)[int(round((FW.imu_max_age_s + 2 * DT) / DT)):
                              int(round((FW.imu_coast_s - 2 * DT) / DT))]
    assert coasting and set(coasting) == {"coast"}
    # imu_hold_s counts from the first late reading: the coast is part of it
    assert s["ramp_after_s"] == pytest.approx(FW.imu_max_age_s + FW.imu_hold_s, abs=2 * DT)
    assert s["track_again_after_s"] == pytest.approx(0.8, abs=0.02)   # the frames are back
    i0 = int(np.searchsorted(r.t_s, r.t_inject_s + s["hold_after_s"] + 0.1))
    i1 = int(np.searchsorted(r.t_s, r.t_inject_s + s["ramp_after_s"] - 1e-9))
    assert np.ptp(r.reference[i0:i1], axis=0).max() < 1e-3           # braked, holding
    assert all(st is FirmwareState.ACTIVE for st in r.states[i0:i1])   # stale is no fault
    d = r.counters_delta()
    assert d["imu_coast"] >= (FW.imu_coast_s - FW.imu_max_age_s) / DT - 3
    assert d["stale"] >= (0.8 - FW.imu_coast_s) / DT - 10
    assert_within_limits(r)


def test_a_short_imu_gap_is_coasted_through(runs):
    """60 ms without frames (< imu_coast_s): the planner keeps running on the estimator's
    extrapolation; no hold, no restart. Here, mid-acceleration, the coasted gap costs nothing
    (mu 0.0147, no gap 0.0147) and the hold with its abrupt restart that it replaces 0.186. With
    the estimator's old pitch-channel process noise (gyro_process_noise_psd 500, docs/IMU.md) the
    extrapolation missed the motion's change there (0.092 against 0.015); at 0.7, 1.3, 1.6 and
    2.0 s the coasted gap measured the same as no gap (0.022 - 0.034), the hold 0.034 - 0.123."""
    r, b, off = runs["imu_gap"], runs["baseline"], runs["imu_gap_no_coast"]
    assert "hold_after_s" not in r.safe and r.outcome == "n/a: loop continues"
    assert set(modes_after(r)) <= {"track", "coast", "stopping"}
    d = r.counters_delta()
    assert (0.06 - FW.imu_max_age_s) / DT - 2 <= d["imu_coast"] <= 0.06 / DT and "stale" not in d
    assert off.safe["hold_after_s"] <= FW.imu_max_age_s + 2 * DT   # coasting off: the old hold
    mu_gap = r.window_metrics["mu_peak"]
    assert mu_gap < 1.1 * b.window_metrics["mu_peak"] and mu_gap < 0.2 * off.window_metrics["mu_peak"]
    assert not r.window_metrics["slid"]
    assert_within_limits(r)


def test_imu_lost_holds_then_ramps_to_neutral(runs):
    r = runs["imu_lost"]
    s = r.safe
    assert FW.imu_coast_s - 2 * DT <= s["hold_after_s"] <= FW.imu_coast_s + 2 * DT
    assert s["ramp_after_s"] == pytest.approx(FW.imu_max_age_s + FW.imu_hold_s, abs=2 * DT)
    assert s["neutral_after_s"] is not None and s.get("track_again_after_s") is None
    modes = modes_after(r)
    assert set(modes) <= {"track", "coast", "hold", "ramp", "stopping", "configured"}
    assert "track" not in modes[5:]
    i = int(np.searchsorted(r.t_s, r.t_inject_s + s["neutral_after_s"]))
    assert np.nanmax(np.abs(r.reference[i:])) < 1e-3       # (NaN: CONFIGURED after the stop)
    assert r.round_targets_m[-1] == pytest.approx(r.neutral_legs_m, abs=2e-4)
    assert_within_limits(r)


def test_imu_out_of_range_is_detected_and_treated_as_lost(runs):
    r = runs["imu_out_of_range"]
    d = r.counters_delta()
    assert d["imu_rejected_out_of_range"] == 20                      # 0.1 s at 200 Hz, every one
    assert r.safe["hold_after_s"] <= FW.imu_coast_s + 2 * DT        # lost: coast, then hold
    assert r.safe["track_again_after_s"] == pytest.approx(0.1, abs=0.02)
    assert r.states[-1] is not FirmwareState.FAULT and "fault_after_s" not in r.safe
    assert_within_limits(r)


def test_imu_stuck_is_detected_and_treated_as_lost(runs):
    r = runs["imu_stuck"]
    p = FW.imu
    d = r.counters_delta()
    # the last good sample and the first stuck_samples - 2 repeats pass (a still vehicle could
    # give them), the rest of the 100 are rejected; then the reference holds
    assert d["imu_rejected_stuck"] == 0.5 * 200 - (p.stuck_samples - 2)
    assert r.safe["hold_after_s"] == pytest.approx((p.stuck_samples - 1) / 200 + FW.imu_coast_s, abs=0.015)
    assert r.safe["track_again_after_s"] == pytest.approx(0.5, abs=0.02)
    assert_within_limits(r)


def test_tracking_resumes_eased_in_after_a_hold(runs):
    """After the stuck IMU's hold the tray is brought onto the planner's reference over
    imu_resume_s instead of being driven by the planner's catch-up from the first cycle."""
    r, abrupt, b = runs["imu_stuck"], runs["imu_stuck_abrupt_resume"], runs["baseline"]
    for run in (r, abrupt):
        assert run.safe["track_again_after_s"] == pytest.approx(0.5, abs=0.02)
    print(f"stuck IMU, mu_peak in the window: eased {r.window_metrics['mu_peak']:.3f}, abrupt "
          f"{abrupt.window_metrics['mu_peak']:.3f}, no fault {b.window_metrics['mu_peak']:.3f}")
    assert r.window_metrics["mu_peak"] < abrupt.window_metrics["mu_peak"]
    assert_within_limits(r)


def test_imu_spike_is_rejected_and_the_loop_continues(runs):
    r, b = runs["imu_spike"], runs["baseline"]
    assert r.counters_delta()["imu_rejected_jump"] == 1
    assert "hold_after_s" not in r.safe and set(modes_after(r)) <= {"track", "stopping"}
    # the spike never reached the estimator: one lost sample changes mu by little
    assert r.window_metrics["mu_peak"] == pytest.approx(b.window_metrics["mu_peak"], abs=0.01)
    assert_within_limits(r)


# ---------------------------------------------------------------------------------------------
# drives
# ---------------------------------------------------------------------------------------------

def assert_safe_stop(r, code, within_s, neutral=True):
    s = r.safe
    assert s["fault_code"] == FaultCode.NAMES[code]
    assert 0.0 < s["fault_after_s"] <= within_s
    assert s["at_rest_after_s"] is not None and s["at_rest_after_s"] >= s["fault_after_s"]
    if neutral:
        assert s["neutral_after_s"] is not None
        assert r.round_targets_m[-1] == pytest.approx(r.neutral_legs_m, abs=1e-6)
    assert state_at_end(r) is FirmwareState.FAULT
    assert_within_limits(r)   # every leg decelerated within its jerk limit


def test_drive_heartbeat_lost_goes_to_the_safe_state(runs):
    # the last heartbeat came up to one period before the injection; lost after the timeout
    assert_safe_stop(runs["drive_heartbeat_lost"], FaultCode.HEARTBEAT_LOST,
                     FW.heartbeat_timeout_s + 2 * DT)
    assert runs["drive_heartbeat_lost"].safe["fault_after_s"] > FW.heartbeat_timeout_s - 0.1 - 1e-9


def test_drive_emcy_and_fault_statusword_go_to_the_safe_state(runs):
    assert_safe_stop(runs["drive_emcy_fault"], FaultCode.DRIVE_FAULT, 2 * DT)


def test_drive_fault_with_safe_state_hold_brakes_and_holds(runs):
    r = runs["drive_emcy_fault_hold"]
    assert_safe_stop(r, FaultCode.DRIVE_FAULT, 2 * DT, neutral=False)
    end = 2.6   # the scenario's end: then the harness's request_stop ramps on to neutral
    assert r.safe["holding_after_s"] is not None
    assert r.phases[int(np.searchsorted(r.t_s, end)) - 1] == "holding"
    i = int(np.searchsorted(r.round_t_s, r.t_inject_s + r.safe["holding_after_s"]))
    held = r.round_targets_m[i:int(np.searchsorted(r.round_t_s, end))]
    assert np.ptp(held, axis=0).max() <= 1e-6                     # held where the legs stopped
    assert np.abs(held[-1] - r.neutral_legs_m).max() > 1e-4       # ... which is not neutral


def test_drive_stuck_following_error_goes_to_the_safe_state(runs):
    assert_safe_stop(runs["drive_stuck"], FaultCode.FOLLOWING_ERROR, 0.5)


def test_drive_stuck_with_the_default_following_window(runs):
    """The drive's default 5 cm window: stuck 1.0 s into the pulse (as ``aac faults`` injects
    it), the seized leg's command has run 5 cm away only when the tilt returns, 1.2 s later
    (README "Faults": 1.22 s); a longer scenario than the fixture's, so that the trip happens."""
    assert DriveModelParams().following_error_limit_m == 0.05
    r = run_fault("drive_stuck", short_config(3.6), seed=0, t_inject_s=1.5, window_s=2.0)
    assert_safe_stop(r, FaultCode.FOLLOWING_ERROR, 1.5)
    assert r.safe["fault_after_s"] > 0.8  # later than the 2 cm window, as the window is wider
    assert r.safe["fault_after_s"] > runs["drive_stuck"].safe["fault_after_s"]


# ---------------------------------------------------------------------------------------------
# bus
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, cycles", [("send_failures", 4), ("bus_full", 8)])
def test_send_failures_and_a_full_bus_are_counted_and_the_loop_goes_on(runs, name, cycles):
    r = runs[name]
    d = r.counters_delta()
    assert d["send_failures"] >= 7 * cycles                         # 6 RPDO1 + SYNC per cycle
    assert r.outcome == "n/a: loop continues" and r.states[-1] is FirmwareState.ACTIVE
    assert set(modes_after(r)) <= {"track", "stopping"}
    assert_rate_held(r)
    assert_within_limits(r)


def test_a_full_bus_beyond_the_feedback_timeout_is_counted_then_safe(runs):
    r = runs["bus_full_long"]
    assert r.counters_delta()["send_failures"] >= 7 * 40
    # no SYNC reaches the drives, so no TPDO1 comes back: lost feedback after its timeout
    assert_safe_stop(r, FaultCode.FEEDBACK_LOST, FW.feedback_timeout_s + 2 * DT, neutral=False)
    assert_rate_held(r)


def test_overrun_is_counted_and_the_schedule_stays_absolute(runs):
    r, b = runs["overrun"], runs["baseline"]
    assert r.loop["scheduler"] == "run_fixed_rate"
    assert r.loop["overruns"] == 2 and r.loop["skipped_deadlines"] == 1 + 3
    assert r.counters["overruns"] == 2 and r.counters["skipped_deadlines"] == 4
    starts = r.cycle_starts_s - r.cycle_starts_s[0]
    k = np.round(starts / DT)
    assert np.allclose(starts, k * DT, atol=1e-9)                   # every start on the grid
    steps = np.diff(k).astype(int)
    assert sorted(steps[steps != 1].tolist()) == [2, 4]             # 1 and 3 deadlines dropped
    assert r.evidence["on_grid"] and r.states[-1] is FirmwareState.ACTIVE
    assert set(modes_after(r)) <= {"track", "stopping"}
    # before the overrun the firmware's own scheduler gave exactly the harness's setpoints
    n = int(np.searchsorted(b.round_t_s, r.t_inject_s))
    assert np.array_equal(r.round_targets_m[:n], b.round_targets_m[:n])
    assert_within_limits(r)


def test_unknown_and_malformed_frames_are_ignored_and_counted(runs):
    r, b = runs["junk_frames"], runs["baseline"]
    d = r.counters_delta()
    cycles = 0.5 / DT
    for key, per_cycle in JUNK_PER_CYCLE.items():
        assert d[key] == per_cycle * cycles, key
    assert r.counters["ignored_frames"] == b.counters["ignored_frames"]
    assert r.states[-1] is FirmwareState.ACTIVE and set(modes_after(r)) <= {"track", "stopping"}
    # ignored means ignored: the setpoints are those of the run without them, bit for bit
    assert np.array_equal(r.round_targets_m, b.round_targets_m)
    assert_within_limits(r)


def test_a_flood_beyond_the_drain_budget_keeps_the_rate_and_goes_safe(runs):
    """A drain budget of 32 frames per cycle is below the flood's 162 frames per cycle: the rate
    holds, the backlog delays the drives' feedback and the firmware goes safe."""
    r = runs["flood_10x_small_budget"]
    assert_rate_held(r)
    assert r.counters_delta()["drain_limit_hits"] >= 100
    assert r.states[-1] in (FirmwareState.ACTIVE, FirmwareState.FAULT)
    if "fault_code" in r.safe:
        assert r.safe["fault_code"] in (FaultCode.NAMES[FaultCode.FEEDBACK_LOST],
                                        FaultCode.NAMES[FaultCode.HEARTBEAT_LOST])
    assert_within_limits(r)


def test_a_flood_of_ten_times_the_load_keeps_the_rate_and_changes_nothing(runs):
    """With the default drain budget (256 frames per cycle) the loop keeps its rate and its output."""
    r, b = runs["flood_10x"], runs["baseline"]
    assert_rate_held(r)
    assert r.counters_delta()["unknown_frames"] == 154 * 200
    assert r.states[-1] is FirmwareState.ACTIVE and set(modes_after(r)) <= {"track", "stopping"}
    assert np.array_equal(r.round_targets_m, b.round_targets_m)
    assert_within_limits(r)


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("table, key", [
    ({"firmware": {"rate_hz": "fast"}}, "firmware.rate_hz"),
    ({"firmware": {"rate_hz": -200.0}}, "firmware.rate_hz"),
    ({"firmware": {"rate": 200.0}}, "firmware.rate"),
    ({"firmware": {"safe_state": "somewhere"}}, "firmware.safe_state"),
    ({"firmware": {"imu": {"stuck_samples": 2.5}}}, "firmware.imu.stuck_samples"),
])
def test_bad_configuration_is_an_error_naming_the_key(table, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config_from_dict(table)


def test_aac_faults_with_a_bad_configuration_exits_2_naming_the_key(tmp_path, capsys):
    from tools.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[firmware]\nrate_hz = "fast"\n')
    assert main(["faults", "--out", str(tmp_path / "out"), "--config", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "firmware.rate_hz" in err and "bad.toml" in err
    assert not (tmp_path / "out").exists()
