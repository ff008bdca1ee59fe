"""The 3-D object model against an independent rigid-body simulator (MuJoCo).

Each case drives the tray kinematically (tests/mujoco_tray.py: the vehicle and tray chains, the
contact settings and why) with a box at rest on it, and compares what MuJoCo's box does with what
the model predicts from the same motion: it slides when and only when the model's mu exceeds
mu_s, tips when and only when n_min goes below 0, lifts off when and only when f_n goes below 0.
Every case sits comfortably on one side of its threshold (asserted first, so a case cannot
drift into the ambiguous band), and each threshold is crossed both ways by otherwise similar cases.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.kinematics import rotation_matrix
from firmware_py.model3d import Motion6, Object3DParams, contact_world3

mujoco = pytest.importorskip("mujoco")

from mujoco_tray import chain_pose, ramp, run_tray  # noqa: E402  (tests/ is on sys.path under pytest)

DT = 0.001
#: MuJoCo's outcomes: slid = the box moved over 5 mm along the tray; stuck = under 2 mm (soft-
#: contact creep under a sub-critical load stays under 0.5 mm); tipped = over 10 deg, upright = under
#: 1 deg; lifted = over 2 mm above rest, seated = under 0.5 mm.
SLID_M, STUCK_M = 5e-3, 2e-3
TIPPED_DEG, UPRIGHT_DEG = 10.0, 1.0
LIFTED_M, SEATED_M = 2e-3, 5e-4
#: "comfortably either side": the model's peak at least 15 % past or short of the threshold.
MARGIN = 0.15


def _motion(cols: dict[int, tuple], n: int) -> Motion6:
    q, qd, qdd = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
    for i, (a, b, c) in cols.items():
        q[:, i], qd[:, i], qdd[:, i] = a, b, c
    return Motion6(q, qd, qdd)


def accelerate(ax, ay, az=0.0, rise_s=0.2, duration_s=1.0):
    """The vehicle's acceleration rises to (ax, ay, az) [m/s^2] (smoothstep) and holds."""
    t = np.arange(0.0, duration_s, DT)
    s_ii, s_i, s, _, _ = ramp(t, rise_s)
    vehicle = _motion({i: (a * s_ii, a * s_i, a * s) for i, a in enumerate((ax, ay, az))}, t.size)
    return vehicle, Motion6.zeros((t.size,))


def tilt(rx, ry, rise_s, hold_s=0.5):
    """The vehicle tilts to Euler angles (rx, ry) about its base centre (h0 below the tray)."""
    t = np.arange(0.0, rise_s + hold_s, DT)
    _, _, s, s_d, s_dd = ramp(t, rise_s)
    vehicle = _motion({3: (rx * s, rx * s_d, rx * s_dd), 4: (ry * s, ry * s_d, ry * s_dd)}, t.size)
    return vehicle, Motion6.zeros((t.size,))


def turn(radius_m, a_lat, rise_s=2.0, hold_s=1.0, bank=False):
    """The vehicle drives onto a left-hand circle, its yaw rate rising to sqrt(a_lat / R); with
    ``bank`` the tray rolls into the turn as the lateral acceleration builds (ry2 = -atan(a/g))."""
    t = np.arange(0.0, rise_s + hold_s, DT)
    _, s_i, s, s_d, _ = ramp(t, rise_s)
    w = math.sqrt(a_lat / radius_m)
    phi, phi_d, phi_dd = w * s_i, w * s, w * s_d
    c, sn = np.cos(phi), np.sin(phi)
    r = radius_m
    vehicle = _motion({
        0: (-r + r * c, -r * sn * phi_d, -r * (c * phi_d**2 + sn * phi_dd)),
        1: (r * sn, r * c * phi_d, r * (c * phi_dd - sn * phi_d**2)),
        5: (phi, phi_d, phi_dd),
    }, t.size)
    platform = Motion6.zeros((t.size,))
    if bank:
        # ry2 = -atan(R phi'^2 / g) and its derivatives (u = R phi'^2 / g)
        u = r * phi_d**2 / 9.81
        u_d = 2 * r * phi_d * phi_dd / 9.81
        _, _, _, _, s_dd = ramp(t, rise_s)
        u_dd = 2 * r * (phi_dd**2 + phi_d * w * s_dd) / 9.81
        platform = _motion({4: (-np.arctan(u), -u_d / (1 + u**2),
                                -(u_dd / (1 + u**2) - 2 * u * u_d**2 / (1 + u**2) ** 2))}, t.size)
    return vehicle, platform


def drop(a_down, duration_s=0.4):
    """The vehicle drops with a downward acceleration pulse a_down sin^2(pi t / T) [m/s^2]."""
    t = np.arange(0.0, duration_s, DT)
    w = math.pi / duration_s
    acc = -a_down * np.sin(w * t) ** 2
    vel = -a_down * (t / 2 - np.sin(2 * w * t) / (4 * w))
    pos = -a_down * (t**2 / 4 + (np.cos(2 * w * t) - 1) / (8 * w * w))
    return _motion({2: (pos, vel, acc)}, t.size), Motion6.zeros((t.size,))


CUBE = Object3DParams()                                    # 10 cm cube, mu_s 0.3
TALL = Object3DParams(b_x=0.1, b_y=0.2, dz=0.2, mu_s=1.0)  # 10 x 20 x 40 cm, tips before it slides
G = CUBE.g
TIP_X = G * TALL.b_x / (2 * TALL.dz)  # quasi-static tipping acceleration sideways (x): 2.45 m/s^2
TIP_Y = G * TALL.b_y / (2 * TALL.dz)  # and forward (y): 4.9 m/s^2

SLIDE_CASES = {
    # name: (motion, model expects sliding)
    "accelerate 0.7 mu_s g at 37 deg": (accelerate(0.7 * 0.3 * G * 0.6, 0.7 * 0.3 * G * 0.8), False),
    "accelerate 1.3 mu_s g at 37 deg": (accelerate(1.3 * 0.3 * G * 0.6, 1.3 * 0.3 * G * 0.8), True),
    "slow tilt 12 deg (cone)": (tilt(math.radians(12) * 0.6, math.radians(12) * 0.8, 2.0), False),
    "slow tilt 20 deg (cone)": (tilt(math.radians(20) * 0.6, math.radians(20) * 0.8, 2.0), True),
    "fast tilt 12 deg (turning about the base)": (tilt(math.radians(12) * 0.6, math.radians(12) * 0.8, 0.5), True),
    "turn 0.2 g, R = 2 m": (turn(2.0, 0.2 * G), False),
    "turn 0.4 g, R = 2 m": (turn(2.0, 0.4 * G), True),
    "turn 0.4 g, R = 2 m, tray banked": (turn(2.0, 0.4 * G, bank=True), False),
}

TIP_CASES = {
    "sideways 0.7 of tipping": (accelerate(0.7 * TIP_X, 0.0), False),
    "sideways 1.3 of tipping": (accelerate(1.3 * TIP_X, 0.0), True),
    "forward 1.3 of sideways tipping, 0.65 of forward": (accelerate(0.0, 1.3 * TIP_X), False),
    "forward 1.3 of tipping": (accelerate(0.0, 1.3 * TIP_Y), True),
}

LIFT_CASES = {
    "drop at 0.8 g": (drop(0.8 * G), False),
    "drop at 1.3 g": (drop(1.3 * G), True),
}


def _model(motion, p):
    return contact_world3(*motion, p)


@pytest.mark.parametrize("name", SLIDE_CASES)
def test_box_slides_when_and_only_when_mu_exceeds_mu_s(name):
    motion, slides = SLIDE_CASES[name]
    c = _model(motion, CUBE)
    mu_peak = float(np.max(c.mu))
    assert (mu_peak >= (1 + MARGIN) * CUBE.mu_s) if slides else (mu_peak <= (1 - MARGIN) * CUBE.mu_s), mu_peak
    assert float(np.min(c.n_min)) > 0.0 and float(np.min(c.f_n)) > 0.0  # sliding only
    run = run_tray(*motion, CUBE, DT)
    assert run.frame_error < 1e-2  # the chain's integration drift
    if slides:
        assert run.slide_m > SLID_M, (mu_peak, run)
    else:
        assert run.slide_m < STUCK_M and run.tilt_deg < UPRIGHT_DEG, (mu_peak, run)


@pytest.mark.parametrize("name", TIP_CASES)
def test_tall_box_tips_when_and_only_when_n_min_goes_below_zero(name):
    motion, tips = TIP_CASES[name]
    c = _model(motion, TALL)
    n_min = float(np.min(c.n_min))
    scale = TALL.g / 2  # n_min at rest
    assert (n_min <= -MARGIN * scale) if tips else (n_min >= MARGIN * scale), n_min
    assert float(np.max(c.mu)) < (1 - MARGIN) * TALL.mu_s
    run = run_tray(*motion, TALL, DT)
    if tips:
        assert run.tilt_deg > TIPPED_DEG, (n_min, run)
    else:
        assert run.tilt_deg < UPRIGHT_DEG and run.slide_m < STUCK_M, (n_min, run)


@pytest.mark.parametrize("name", LIFT_CASES)
def test_box_lifts_off_when_and_only_when_f_n_goes_below_zero(name):
    motion, lifts = LIFT_CASES[name]
    f_n_min = float(np.min(_model(motion, CUBE).f_n))
    assert (f_n_min <= -MARGIN * G) if lifts else (f_n_min >= MARGIN * G), f_n_min
    run = run_tray(*motion, CUBE, DT)
    assert (run.lift_m > LIFTED_M) if lifts else (run.lift_m < SEATED_M), (f_n_min, run)


def test_chain_has_the_projects_frames():
    rng = np.random.default_rng(11)
    for _ in range(5):
        q1 = rng.uniform(-1, 1, 6) * [3, 3, 0.5, 1.0, 1.0, 3.0]
        q2 = rng.uniform(-1, 1, 6) * [0.05, 0.05, 0.05, 0.4, 0.4, 0.4]
        pos, rot = chain_pose(q1, q2, CUBE)
        r1, r2 = rotation_matrix(*q1[3:]), rotation_matrix(*q2[3:])
        np.testing.assert_allclose(rot, r1 @ r2, atol=1e-12)
        np.testing.assert_allclose(pos, q1[:3] + r1 @ (q2[:3] + [0.0, 0.0, CUBE.h0]), atol=1e-12)


def test_chain_rejects_a_motion_that_does_not_start_at_rest():
    vehicle, platform = accelerate(1.0, 0.0)
    moving = Motion6(vehicle.q, vehicle.qd + 1.0, vehicle.qdd)
    with pytest.raises(ValueError, match="at rest"):
        run_tray(moving, platform, CUBE, DT)
