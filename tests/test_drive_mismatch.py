"""Drives unlike the firmware's model (issue 9, item 4), a seeded sample of the mismatch grid
in the HIL with the default planner; the full grid is benchmarks/bench_drive_mismatch.py.

Seeds 31 and 32 are neither the acceptance tests' (0) nor those the compensation was tuned on
(100..110)."""
from __future__ import annotations

import dataclasses

import pytest

from hil.harness import run_hil
from hil.vehicle import load_scenario
from tools.config import Config
from tools.identify import ExcitationParams, fits_to_firmware_keys, identify_in_hil


def drive_config(bandwidth, damping, delay, firmware_keys=None) -> Config:
    base = Config()
    hil = dataclasses.replace(base.hil, drive=dataclasses.replace(
        base.hil.drive, bandwidth_hz=bandwidth, damping=damping, transport_delay_s=delay))
    cfg = dataclasses.replace(base, hil=hil)
    if firmware_keys:
        keys = {k: tuple(v) if isinstance(v, list) else v for k, v in firmware_keys.items()}
        cfg = dataclasses.replace(cfg, firmware=dataclasses.replace(cfg.firmware, **keys))
    return cfg


def mu_peak(cfg, scenario, seed):
    return run_hil(load_scenario(scenario, cfg.scenario), "fmpa3", cfg, seed=seed).metrics["mu_peak"]


@pytest.mark.parametrize("scenario, drive, seed", [
    ("horizontal", (4.0, 0.5, 0.0), 31),     # faster and less damped: the onset over-drives it
    ("wave", (2.2, 0.9, 0.012), 32),         # slower, more damped and delayed: legs trail
])
def test_without_identification_mismatched_drives_stay_within_0_06(scenario, drive, seed):
    mu = mu_peak(drive_config(*drive), scenario, seed)
    print(f"{scenario} drive {drive} seed {seed}: mu_peak {mu:.4f}")
    assert mu <= 0.06


def test_with_the_identified_model_a_far_corner_stays_within_0_05():
    """5 Hz, damping 0.4, 20 ms: identified in the HIL (leg 1; the six drives are equal), then
    the horizontal run with the identified model."""
    drive = (5.0, 0.4, 0.020)
    runner = identify_in_hil(drive_config(*drive), [1], ExcitationParams(duration_s=2.0), seed=33)
    assert runner.phase == "done", runner.error
    fit = runner.fit()[1]
    assert fit.bandwidth_hz == pytest.approx(5.0, rel=0.1)
    assert fit.damping == pytest.approx(0.4, rel=0.1)
    assert fit.delay_s == pytest.approx(0.020, rel=0.1)
    keys = fits_to_firmware_keys({leg: fit for leg in range(1, 7)})
    mu = mu_peak(drive_config(*drive, keys), "horizontal", 33)
    print(f"identified {fit.bandwidth_hz:.3f} Hz / {fit.damping:.3f} / {fit.delay_s * 1e3:.2f} ms: "
          f"horizontal mu_peak {mu:.4f}")
    assert mu <= 0.05
