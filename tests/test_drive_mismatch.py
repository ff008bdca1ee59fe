"""Drives unlike the firmware's model (issue 9, item 4), a seeded sample of the mismatch grid
in the HIL with the default planner; the full grid is benchmarks/bench_drive_mismatch.py.

Seeds 31 and 32 are neither the acceptance tests' (0) nor those the compensation was tuned on
(100..110)."""
from __future__ import annotations

import dataclasses
import math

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


def hil_run(cfg, scenario, seed):
    """(mu_peak, the firmware's learnt extra lead [s]) of one HIL run."""
    from hil.harness import default_firmware_factory

    holder = {}

    def factory(c, planner, bus, clock):
        holder["fw"] = default_firmware_factory(c, planner, bus, clock)
        return holder["fw"]

    result = run_hil(load_scenario(scenario, cfg.scenario), "fmpa3", cfg, seed=seed,
                     firmware_factory=factory)
    adapter = holder["fw"].lead_adapter
    return result.metrics["mu_peak"], (adapter.lead_s if adapter is not None else None)


def expected_shift_s(bandwidth, damping, delay, model=(3.0, 0.7, 0.004)):
    """First-order shift of a drive behind the model: (2 zeta / wn + delay) difference."""
    lag = lambda f, z, d: 2.0 * z / (2.0 * math.pi * f) + d  # noqa: E731
    return lag(bandwidth, damping, delay) - lag(*model)


@pytest.mark.parametrize("scenario, drive, seed", [
    ("wave", (2.2, 0.9, 0.012), 32),         # slower, more damped and delayed: legs trail
    # faster, less damped: the onset over-drives it (0.081 before the supervisor's authority per
    # band, which takes the fast response away where it predicts harm: 0.058 now, a thin margin)
    ("horizontal", (4.0, 0.5, 0.0), 31),
])
def test_without_identification_mismatched_drives_stay_within_0_06(scenario, drive, seed):
    mu, lead = hil_run(drive_config(*drive), scenario, seed)
    print(f"{scenario} drive {drive} seed {seed}: mu_peak {mu:.4f}, learnt lead {lead * 1e3:.1f} ms")
    # the tracking-error correction found the drives' shift behind the model
    assert lead == pytest.approx(expected_shift_s(*drive), rel=0.3)  # first order only
    assert mu <= 0.06


def identified_keys(drive, seed):
    runner = identify_in_hil(drive_config(*drive), [1], ExcitationParams(duration_s=2.0), seed=seed)
    assert runner.phase == "done", runner.error
    fit = runner.fit()[1]
    return fit, fits_to_firmware_keys({leg: fit for leg in range(1, 7)})


def test_identification_at_a_far_corner_is_within_10_percent():
    fit, keys = identified_keys((5.0, 0.4, 0.020), 33)
    assert fit.bandwidth_hz == pytest.approx(5.0, rel=0.1)
    assert fit.damping == pytest.approx(0.4, rel=0.1)
    assert fit.delay_s == pytest.approx(0.020, rel=0.1)
    assert keys["drive_leg_delay_s"] == [keys["drive_delay_s"]] * 6
    assert keys["lead_cautious_scale"] == [1.0, 1.0]


@pytest.mark.parametrize("drive, seed", [
    ((5.0, 0.4, 0.002), 33),   # equalised to the 3 Hz reference: as the reference drive itself
    ((5.0, 0.4, 0.020), 33),
    ((5.0, 0.4, 0.020), 102),   # 0.064 behind the setpoints' old 1000 m/s^3 jerk limit
])
def test_with_the_identified_model_a_far_corner_stays_within_0_05(drive, seed):
    """The identified 5 Hz / 0.4 drives are equalised to the 3 Hz / 0.7 / 4 ms reference drive
    the output stage was calibrated for (before: 0.072 at 5 Hz / 0.4 / 20 ms, seed 33)."""
    fit, keys = identified_keys(drive, 33)
    mu, lead = hil_run(drive_config(*drive, keys), "horizontal", seed)
    print(f"identified {fit.bandwidth_hz:.3f} Hz / {fit.damping:.3f} / {fit.delay_s * 1e3:.2f} ms: "
          f"horizontal seed {seed} mu_peak {mu:.4f}, learnt lead {lead * 1e3:.1f} ms")
    assert abs(lead) < 0.005  # the model is right: nothing to correct
    assert mu <= 0.05
