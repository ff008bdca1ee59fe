"""Issue 4's acceptance figures, measured in the HIL with the default realism (3 Hz drives with a
4 ms transport delay, 3 ms IMU latency, datasheet-like IMU noise) and the default seed."""
from __future__ import annotations

import pytest

from hil.harness import run_hil
from hil.vehicle import load_scenario
from tools.config import load_config

CFG = load_config()


@pytest.fixture(scope="module")
def wave_runs():
    scenario = load_scenario("wave", CFG.scenario)
    return {p: run_hil(scenario, p, CFG).metrics for p in ("unactuated", "washout", "fmpa3")}


def test_hil_horizontal_fmpa3_within_0_05():
    m = run_hil(load_scenario("horizontal", CFG.scenario), "fmpa3", CFG).metrics
    print(f"HIL horizontal fmpa3 mu_peak {m['mu_peak']:.4f} (flat tray 0.408)")
    assert m["mu_peak"] <= 0.05
    assert not (m["slid"] or m["tipped"] or m["lifted"])


def test_hil_wave_fmpa3_half_of_washout_and_quarter_of_unactuated(wave_runs):
    mu = {p: m["mu_peak"] for p, m in wave_runs.items()}
    print("HIL wave mu_peak: " + ", ".join(f"{p} {v:.4f}" for p, v in mu.items()))
    assert mu["fmpa3"] <= 0.5 * mu["washout"]
    assert mu["fmpa3"] <= 0.25 * mu["unactuated"]
