"""Issue 9, item 1: the default planner against the flat tray on a seeded sample of the generated
families, in the HIL (the same path as ``aac hil``), nominal hardware.

Seeds 300 (scenario) and 5 (sensor noise) were not used to tune anything. A regression back to
the chasing planner of before the quiet gate and the adaptive estimator gate gave 1.24x on
rough:300, 2.30x on vibration:300 and 1.45x on sill:300; without the do-no-harm supervisor
(``[firmware.supervisor]``) the floors were 1.05x, 1.06x and 1.02x; with it, behind the
setpoints' old 1000 m/s^3 jerk limit, 1.009x, 1.000x, 1.002x. Since the limit is 20000 m/s^3
(``LegLimits``): 0.987x, 0.9999x, 0.9993x, and the braking and the ramp 0.090x and 0.161x (were
0.224x and 0.198x); with the estimator's 7 Hz pitch channel (docs/IMU.md) 0.979x, 0.9995x,
0.997x, 0.089x and 0.150x. With the output stage's acceleration shelf (docs/OUTPUT_STAGE.md)
0.952x, 0.9994x, 1.0002x, 0.082x and 0.150x: the sill, 1.0002x, is over the issue's bound, never
worse than the flat tray, by 2e-4 (the old stage's 0.997 was as near), so that bound is a strict
xfail again; the robustness campaign has runs above it either way (README, "Campaigns"). With
the 3DOF-FMPA's translation taking the rotation's push (docs/PLANNERS.md): 0.9505x, 0.9982x,
1.0002x, 0.075x and 0.108x; with its quiet gate at 3 Hz 0.9516x, 0.998x, 1.0002x, 0.075x, 0.108x.
With small motion not chased (``[planner.fmpa3] small_signal_m_s2``, docs/PLANNERS.md): 0.975x,
0.985x, 0.997x, 0.069x and 0.137x: the sill is no longer above the flat tray, so the never-worse
bound is asserted (it was a strict xfail); the robustness campaign still has runs above it.
With the quiet gate's low band at 0.7 Hz, alpha1's from the pitch rate, and the shrink's scale
at 0.15 m/s^2: 0.996x, 0.987x, 0.9987x, 0.071x and 0.158x.
"""
from __future__ import annotations

import pytest

from tools.config import config_from_dict
from tools.hil import run_hil_spec

NOISE_SEED = 5
FLOORS = ("rough:300", "vibration:300", "sill:300")
MANOEUVRES = ("accel:300", "ramp:300")


@pytest.fixture(scope="module")
def ratios():
    config = config_from_dict({"hil": {"duration_s": 6.0}})
    out = {}
    for scenario in FLOORS + MANOEUVRES:
        mu = {p: run_hil_spec(scenario, p, config, seed=NOISE_SEED).metrics["mu_peak"]
              for p in ("fmpa3", "unactuated")}
        out[scenario] = mu["fmpa3"] / mu["unactuated"]
    return out


@pytest.mark.parametrize("scenario", FLOORS)
def test_floors_no_longer_made_much_worse(ratios, scenario):
    assert ratios[scenario] <= 1.05, ratios


@pytest.mark.parametrize("scenario", MANOEUVRES)
def test_braking_and_ramps_within_0_3_of_the_flat_tray(ratios, scenario):
    assert ratios[scenario] <= 0.3, ratios


def test_floors_never_worse_than_the_flat_tray(ratios):
    assert max(ratios[s] for s in FLOORS) <= 1.0, ratios
