"""The do-no-harm supervisor (firmware_py.supervisor): the authority k from the predicted mu on
the compensated and the flat tray, its ramp, the blend of the planner's reference, the tray
realisation model, its configuration, and the firmware wiring (one short HIL run)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.app import FirmwareParams
from firmware_py.filters import lowpass2
from firmware_py.supervisor import (AuthoritySupervisor, BandSplit, MeasuredRealisationError, SupervisorParams, TrayRealisation, blend_target,
                                   ease_in_target, fast_band_params)
from firmware_py.trajectory import LagCompensator
from tools.config import ConfigError, config_from_dict

DT = 0.005


def run(sup: AuthoritySupervisor, mu_comp, mu_flat, seconds: float) -> np.ndarray:
    """k, k' and k'' over ``seconds`` of constant (or callable of the step) predictions."""
    out = []
    for i in range(int(round(seconds / DT))):
        a = mu_comp(i) if callable(mu_comp) else mu_comp
        b = mu_flat(i) if callable(mu_flat) else mu_flat
        sup.step(a, b)
        out.append((sup.k, sup.k_rate, sup.k_acc))
    return np.array(out)


def supervisor(**kw) -> AuthoritySupervisor:
    return AuthoritySupervisor(SupervisorParams(enabled=True, **kw), DT)


def test_k_falls_to_zero_when_the_commanded_tray_predicts_more_force_than_the_flat_one():
    sup = supervisor()
    k = run(sup, 0.06, 0.04, 3.0)[:, 0]
    assert k[0] == 1.0
    assert k[-1] < 0.01 and sup.target == 0.0 and sup.releases == 1
    # the fall takes about fall_s (plus the filter's lag), not one step
    t_half = np.argmax(k < 0.5) * DT
    assert 0.3 * sup.params.fall_s < t_half - sup.params.warmup_s < 2.0 * sup.params.fall_s


def test_soft_start_rises_slowly_and_smoothly_unless_the_windows_show_harm():
    """reset(0): k stays near 0 over the first tenth of start_rise_s, reaches full authority in
    about start_rise_s, continuous with bounded k'' and no overshoot; the windows' harm (above
    the floor) during the rise takes it back to 0 at the fall rate."""
    sup = supervisor(start_rise_s=1.0)
    sup.reset(0.0)
    out = run(sup, 0.0, 0.0, 4.0)    # neither matters: the soft start runs its course
    k = out[:, 0]
    w = int(sup.params.warmup_s / DT)    # (k is held through the warm-up)
    assert np.all(k[:w] == 0.0) and k[w + int(0.1 / DT)] < 0.02
    assert 0.2 < k[w + int(1.0 / DT)] < 0.8 and k[w + int(2.0 / DT)] > 0.95 and k[-1] > 0.995
    assert np.all(np.diff(k) >= -1e-12) and np.max(k) <= 1.0
    assert np.max(np.abs(np.diff(out[:, 1]))) / DT < 30.0       # k'' bounded (w^2 / ramp ~ 16)
    sup.reset(0.0)
    k = run(sup, 0.06, 0.04, 3.0)[:, 0]   # harm: the rise turns into a fall
    assert np.max(k) < 0.3 and k[-1] < 0.01
    sup.reset(1.0)   # the planar default: full authority at once, no soft start
    assert sup.k == 1.0 and run(sup, 0.0, 0.0, 0.5)[-1, 0] == 1.0
    with pytest.raises(ValueError, match="k0"):
        sup.reset(1.5)


def test_k_stays_one_when_compensation_clearly_helps():
    sup = supervisor()
    noise = np.random.default_rng(1).normal(0.0, 0.003, 2000)
    k = run(sup, lambda i: 0.02 + abs(noise[i]), 0.3, 10.0)[:, 0]
    assert np.all(k == 1.0) and sup.releases == 0


def test_neither_matters_below_the_floor_keeps_the_course():
    sup = supervisor(mu_floor=0.02)
    k = run(sup, 0.012, 0.001, 5.0)[:, 0]   # 12x "worse" but both below the floor
    assert np.all(k == 1.0)


def test_hysteresis_between_the_help_and_harm_ratios():
    sup = supervisor(harm_ratio=1.0, help_ratio=0.8)
    run(sup, 0.06, 0.04, 3.0)
    assert sup.k < 0.01
    run(sup, 0.036, 0.04, 3.0)   # ratio 0.9: between the two, k keeps its course (at 0)
    assert sup.k < 0.01 and sup.target == 0.0
    k = run(sup, 0.02, 0.04, 3.0)[:, 0]   # ratio 0.5: clearly better, k back to 1
    assert k[-1] > 0.999 and sup.target == 1.0


def test_ramp_is_smooth_and_bounded_without_overshoot():
    sup = supervisor(fall_s=0.8, rise_s=0.3)
    down = run(sup, 0.06, 0.04, 3.0)
    up = run(sup, 0.01, 0.2, 3.0)
    k = np.concatenate((down[:, 0], up[:, 0]))
    acc = np.concatenate((down[:, 2], up[:, 2]))
    assert k.min() >= 0.0 and k.max() <= 1.0
    # no step of k's rate or acceleration: the jerk stays near w^2 / ramp time
    jerk = np.abs(np.diff(acc)) / DT
    w_rise = 4.0 / 0.3
    assert jerk.max() < 2.0 * w_rise ** 2 / 0.3
    assert np.abs(acc).max() < 2.0 * w_rise / 0.3
    # k, k' and k'' agree with each other (k moves by k' dt + k'' dt^2 / 2 each step)
    kk = np.concatenate((down, up))
    pred = kk[:-1, 0] + kk[:-1, 1] * DT + 0.5 * kk[:-1, 2] * DT * DT
    inside = (kk[1:, 0] > 0.0) & (kk[1:, 0] < 1.0)
    assert np.allclose(pred[inside], kk[1:, 0][inside], rtol=0.0, atol=1e-8)


def test_onset_raises_k_at_once_and_holds_it():
    sup = supervisor()
    run(sup, 0.06, 0.04, 3.0)
    assert sup.k < 0.01
    # a braking onset: the flat tray's force jumps, the compensated one stays low
    out = run(sup, 0.02, 0.3, 0.1)
    assert sup.target == 1.0 and out[-1, 0] > 0.05
    # a moment later the slow windows still hold the old harm, but the onset hold wins
    out = run(sup, 0.02, 0.3, 0.4)
    assert sup.target == 1.0 and out[-1, 0] > 0.9


def test_non_finite_predictions_count_as_large():
    sup = supervisor()
    run(sup, math.nan, 0.05, 3.0)
    assert sup.target == 0.0
    sup = supervisor()
    run(sup, 0.01, math.inf, 3.0)
    assert sup.k == 1.0


def test_uncertain_fast_contribution_is_charged_to_the_compensated_tray():
    # the same mean benefit; made of fast (5 Hz) cancellation it must not count as help
    t = np.arange(0, 4.0, DT)
    flat = 0.3 * np.sin(2 * np.pi * 5.0 * t)
    comp = 0.1 * np.sin(2 * np.pi * 5.0 * t)   # the tray cancels two thirds at 5 Hz
    sup = supervisor()
    for a, b in zip(comp, flat):
        sup.step_forces(float(a), 9.81, float(b), 9.81)
    assert sup.target == 0.0
    slow_flat = 0.3 * np.sin(2 * np.pi * 0.3 * t)
    slow_comp = 0.1 * np.sin(2 * np.pi * 0.3 * t)
    sup = supervisor()
    for a, b in zip(slow_comp, slow_flat):
        sup.step_forces(float(a), 9.81, float(b), 9.81)
    assert sup.k == 1.0


@pytest.mark.parametrize("elapsed", [0.013, 0.1, 0.2, 0.31])
def test_ease_in_target_is_the_blend_and_its_derivatives(elapsed):
    """q0 + w(t / T) (q(t) - q0) against finite differences of itself, two coordinates."""
    duration, h = 0.4, 1e-5
    q0, qd0 = [0.03, -0.3], [0.2, -0.1]

    def target(t):
        return ([0.01 * math.sin(5 * t), -0.2 + 0.1 * t * t], [0.05 * math.cos(5 * t), 0.2 * t],
                [-0.25 * math.sin(5 * t), 0.2])

    def eased(t):
        return ease_in_target(t, duration, q0, qd0, *target(t))

    (p_lo, _, _), (p0, v0, a0), (p_hi, _, _) = eased(elapsed - h), eased(elapsed), eased(elapsed + h)
    for i in range(2):
        assert v0[i] == pytest.approx((p_hi[i] - p_lo[i]) / (2 * h), rel=1e-6, abs=1e-9)
        assert a0[i] == pytest.approx((p_hi[i] - 2 * p0[i] + p_lo[i]) / h ** 2, rel=1e-3, abs=1e-5)


def test_ease_in_target_starts_on_the_tray_s_motion_and_ends_on_the_target():
    q0, qd0, q, qd, qdd = [0.05, -0.3], [0.12, 0.0], [0.0, -0.2], [0.1, 0.4], [2.0, -3.0]
    start = ease_in_target(0.0, 0.6, q0, qd0, q, qd, qdd)
    assert start[0] == q0 and start[1] == qd0
    assert start[2] == pytest.approx([-0.12 / 0.1, 0.0])    # the rate brought to rest, tau 0.1 s
    assert ease_in_target(0.6, 0.6, q0, qd0, q, qd, qdd) == (q, qd, qdd)
    assert ease_in_target(1.0, 0.6, q0, qd0, q, qd, qdd) == (q, qd, qdd)
    end = ease_in_target(0.6 - 1e-9, 0.6, q0, qd0, q, qd, qdd)
    for got, want in zip(end, (q, qd, qdd)):
        assert got == pytest.approx(want, abs=1e-6)


def test_blend_target_is_the_product_and_its_derivatives():
    t = np.arange(0.0, 1.0, 1e-4)
    k = 0.5 + 0.4 * np.sin(3.0 * t)
    kd, kdd = 1.2 * np.cos(3.0 * t), -3.6 * np.sin(3.0 * t)
    q = 0.02 * np.cos(7.0 * t)
    qd, qdd = -0.14 * np.sin(7.0 * t), -0.98 * np.cos(7.0 * t)
    i = 5000
    tq, tqd, tqdd = blend_target(k[i], kd[i], kdd[i], [q[i]], [qd[i]], [qdd[i]])
    prod = k * q
    assert tq[0] == pytest.approx(prod[i])
    assert tqd[0] == pytest.approx((prod[i + 1] - prod[i - 1]) / 2e-4, rel=1e-5)
    assert tqdd[0] == pytest.approx((prod[i + 1] - 2 * prod[i] + prod[i - 1]) / 1e-8, rel=1e-4)
    assert blend_target(1.0, 0.0, 0.0, [0.1, -0.2], [0.3, 0.4], [0.5, 0.6]) == ([0.1, -0.2], [0.3, 0.4], [0.5, 0.6])


def realisation(gate_hz=3.0) -> TrayRealisation:
    lag = LagCompensator(3.0, 0.7, 0.05)
    k_v, k_a = lag.feedforward_gains(True)
    return TrayRealisation(1, 200.0, 1.5, 0.0, k_v, k_a, 3.0, 0.7, 0.05, lambda: lowpass2(5.0, 200.0))


@pytest.mark.parametrize("f_hz, gate, gain_range", [(0.3, 1.0, (0.95, 1.05)), (0.3, 0.0, (0.9, 1.05)),
                                                     (6.0, 0.0, (0.0, 0.2))])
def test_realisation_follows_slow_motion_and_drops_fast_content_with_the_gate_shut(f_hz, gate, gain_range):
    model = realisation()
    t = np.arange(0.0, 12.0, DT)
    w = 2 * np.pi * f_hz
    q = 0.01 * np.sin(w * t)
    out = np.array([model.step([x], [0.01 * w * math.cos(w * s)], [-w * w * x], gate)[0][0]
                    for s, x in zip(t, q)])
    tail = t > 6.0
    gain = np.std(out[tail]) / np.std(q[tail])
    assert gain_range[0] < gain < gain_range[1]


def test_realisation_at_rest_stays_put():
    model = realisation()
    model.reset([0.02])
    for _ in range(400):
        x, v, a = model.step([0.02], [0.0], [0.0], 1.0)
    assert x[0] == pytest.approx(0.02, abs=1e-9) and abs(v[0]) < 1e-9 and abs(a[0]) < 1e-6


@pytest.mark.parametrize("key, value, fragment", [
    ("window_s", 0.0, "firmware.supervisor.window_s"),
    ("mu_floor", -0.1, "firmware.supervisor.mu_floor"),
    ("help_ratio", 1.2, "firmware.supervisor.help_ratio"),
    ("fall_s", float("nan"), "firmware.supervisor.fall_s"),
    ("warmup_s", -1.0, "firmware.supervisor.warmup_s"),
    ("enabled", 1, "firmware.supervisor.enabled"),
    ("planners", ("fmpa4",), "firmware.supervisor.planners"),
    ("planners", "fmpa3", "firmware.supervisor.planners"),
    ("start_authority", 1.5, "firmware.supervisor.start_authority"),
    ("start_rise_s", 0.0, "firmware.supervisor.start_rise_s"),
    ("split_hz", -1.0, "firmware.supervisor.split_hz"),
    ("fast_mu_floor", float("inf"), "firmware.supervisor.fast_mu_floor"),
    ("flat_floor", -0.01, "firmware.supervisor.flat_floor"),
    ("onset_compare", 0, "firmware.supervisor.onset_compare"),
    ("fast_uncertain_gain", -1.0, "firmware.supervisor.fast_uncertain_gain"),
    ("fast_uncertain_gain", True, "firmware.supervisor.fast_uncertain_gain"),
    ("fast_uncertain_gain", float("nan"), "firmware.supervisor.fast_uncertain_gain"),
    ("measured_error_gain", -1.0, "firmware.supervisor.measured_error_gain"),
    ("measured_error_gain", None, "firmware.supervisor.measured_error_gain"),
    ("measured_error_hz", 0.0, "firmware.supervisor.measured_error_hz"),
])
def test_bad_parameters_name_the_key(key, value, fragment):
    with pytest.raises(ValueError, match=fragment.replace(".", r"\.")):
        SupervisorParams(**{key: value})


def test_planners_are_named_as_the_firmware_runs_them():
    """``planners`` lists planar or 6-DOF names, each covering exactly itself: the default
    supervises the planar fmpa3, not the 6-DOF fmpa3d (what fmpa3 runs as on 3-D scenarios),
    which is opted into by name; nothing is supervised when disabled."""
    p = SupervisorParams()
    assert p.supervises("fmpa3") and not p.supervises("fmpa3d") and not p.supervises("washout")
    both = SupervisorParams(planners=("fmpa3", "fmpa3d"))
    assert both.supervises("fmpa3") and both.supervises("fmpa3d") and not both.supervises("mpc3d")
    assert not SupervisorParams(enabled=False, planners=("fmpa3d",)).supervises("fmpa3d")


def test_step_forces3_is_step_forces_in_the_tray_plane():
    """The 6-DOF charge: with the tangential force on one axis it is the planar one; rotated in
    the tray plane it is unchanged (a magnitude, not a component)."""
    rng = np.random.default_rng(3)
    n = 1500
    t = np.arange(n) * 0.005
    ft_c = 0.6 * np.sin(2 * np.pi * 4.0 * t) + 0.3 + 0.05 * rng.standard_normal(n)
    ft_f = 0.5 * np.sin(2 * np.pi * 0.7 * t) + 0.4
    planar, axis, turned = supervisor(), supervisor(), supervisor()
    c, s = math.cos(0.7), math.sin(0.7)
    for a, b in zip(ft_c, ft_f):
        k0 = planar.step_forces(a, 9.81, b, 9.81)
        k1 = axis.step_forces3(a, 0.0, 9.81, b, 0.0, 9.81)
        k2 = turned.step_forces3(c * a, s * a, 9.81, c * b, s * b, 9.81)
        assert k1 == pytest.approx(k0, abs=1e-12) and k2 == pytest.approx(k0, abs=1e-9)
        assert abs(axis.uncertain) == pytest.approx(abs(planar.uncertain), abs=1e-12)
    assert planar.k_min < 1.0   # the case exercised the decision


def test_k_falls_when_the_3d_model_predicts_more_force_on_the_commanded_tray():
    """The 3-D object model's vehicle form at standstill: a tray held tilted (the static tilt of
    an IMU bias) predicts |f_t| / f_n of about the tilt on the object, the flat tray none, so k
    falls; the same tilt against a steady lateral force it cancels keeps k at 1. (Without the
    flat-tray floor: by default a standstill whose flat tray predicts under 0.01 keeps k's course,
    test_flat_floor_keeps_the_course_while_the_flat_tray_is_quiet.)"""
    from firmware_py.model3d import Object3DParams, contact_outputs3_scalar_fn
    forces = contact_outputs3_scalar_fn(Object3DParams())
    zeros = (0.0,) * 6
    g = 9.81
    tilted = (0.0, 0.0, 0.0, 0.08, 0.0, 0.0)   # roll 0.08 rad (coordinates x, y, z, rx, ry, rz)

    def k_after(f_base, q, seconds=3.0):
        sup = supervisor(flat_floor=0.0)
        for _ in range(int(seconds / 0.005)):
            c = forces(f_base, (0.0,) * 3, (0.0,) * 3, q, zeros, zeros)
            f = forces(f_base, (0.0,) * 3, (0.0,) * 3, zeros, zeros, zeros)
            sup.step_forces3(c[0], c[1], c[2], f[0], f[1], f[2])
        return sup, c, f

    sup, c, f = k_after((0.0, 0.0, g), tilted)
    assert math.hypot(c[0], c[1]) / c[2] == pytest.approx(0.08, rel=0.05) and math.hypot(f[0], f[1]) < 1e-12
    assert sup.k < 0.01 and sup.releases == 1
    # a lateral specific force the roll leans into: the tilted tray helps
    for f_y in (g * math.tan(0.08), -g * math.tan(0.08)):
        sup, c, f = k_after((0.0, f_y, g), tilted)
        if math.hypot(c[0], c[1]) < 0.5 * math.hypot(f[0], f[1]):
            assert sup.k == 1.0 and sup.releases == 0
            break
    else:
        raise AssertionError("neither sign of the lateral force is cancelled by the roll")


def test_config_section_and_unknown_key():
    cfg = config_from_dict({"firmware": {"supervisor": {"enabled": True, "mu_floor": 0.01}}})
    assert cfg.firmware.supervisor.enabled and cfg.firmware.supervisor.mu_floor == 0.01
    with pytest.raises(ConfigError, match="firmware.supervisor.mu_flor"):
        config_from_dict({"firmware": {"supervisor": {"mu_flor": 0.01}}})
    with pytest.raises(ConfigError, match="firmware.supervisor.harm_ratio"):
        config_from_dict({"firmware": {"supervisor": {"harm_ratio": -1.0}}})
    assert isinstance(FirmwareParams().supervisor, SupervisorParams)
    assert FirmwareParams().supervisor.enabled and FirmwareParams().supervisor.planners == ("fmpa3",)


def test_hil_run_with_the_supervisor_releases_on_vibration():
    """Short HIL runs (3 s) through the firmware's wiring: on a floor vibration the supervisor
    takes the authority away; switched off, it never acts."""
    from tools.hil import run_hil_spec
    on = {"firmware": {"supervisor": {"enabled": True, "mu_floor": 0.01}}, "hil": {"duration_s": 3.0}}
    r = run_hil_spec("vibration:7", "fmpa3", config_from_dict(on), seed=11)
    c = r.firmware_counters
    assert c["supervisor_releases"] >= 1 and c["supervisor_k_min_permille"] < 100
    off = {"firmware": {"supervisor": {"enabled": False}}, "hil": {"duration_s": 3.0}}
    r_off = run_hil_spec("vibration:7", "fmpa3", config_from_dict(off), seed=11)
    assert r_off.firmware_counters["supervisor_releases"] == 0
    assert r_off.firmware_counters["supervisor_k_min_permille"] == 1000


def _hil_with_firmware(scenario: str, table: dict, seed: int, record):
    """A HIL run keeping a handle on the firmware; ``record(firmware)`` after each world step."""
    from hil.harness import default_firmware_factory, run_hil
    from tools.hil import load_hil_scenario
    config = config_from_dict(table)
    held = {}

    def factory(cfg, planner, bus, clock):
        held["fw"] = default_firmware_factory(cfg, planner, bus, clock)
        return held["fw"]

    result = run_hil(load_hil_scenario(scenario, config, "fmpa3"), "fmpa3", config, seed=seed,
                     firmware_factory=factory, on_step=lambda world, step, t: record(held["fw"]))
    return result, held["fw"]


def test_full_authority_is_bit_identical_to_no_supervisor():
    """k held at 1 (a floor nothing reaches), with the authority per band on: the legs get
    exactly the commands of the firmware without the supervisor (the shadow reference and the
    limiter's stay equal)."""
    base = {"hil": {"duration_s": 2.0}}
    off, _ = _hil_with_firmware("vibration:7", {**base, "firmware": {"supervisor": {"enabled": False}}},
                                11, lambda fw: None)
    on, fw = _hil_with_firmware("vibration:7", {**base, "firmware": {"supervisor": {
        "mu_floor": 5.0, "split_hz": 2.0, "fast_mu_floor": 5.0}}}, 11, lambda fw: None)
    assert fw.supervisor is not None and fw.supervisor.k_min == 1.0
    assert fw.fast_supervisor is not None and fw.fast_supervisor.k_min == 1.0
    assert np.array_equal(on.cmd_legs_m, off.cmd_legs_m)


def test_the_planner_runs_on_its_own_reference_whatever_k_is():
    """With the authority taken away, the planner's (shadow) reference is the reference it
    produces without the supervisor: the estimator sees only the vehicle, so the planner's
    inputs are the same, and its fed-back state is its own."""
    base = {"hil": {"duration_s": 2.5}}
    plain, shadow, sent = [], [], []

    def rec_plain(fw):
        if fw.mode == "track":
            plain.append(fw.limiter.state.q.copy())

    def rec_shadow(fw):
        if fw.mode == "track":   # (not in the final stop ramp, where no planner runs)
            shadow.append(fw.shadow_limiter.state.q.copy())
            sent.append(fw.limiter.state.q.copy())

    _hil_with_firmware("vibration:7", {**base, "firmware": {"supervisor": {"enabled": False}}}, 11, rec_plain)
    _, fw = _hil_with_firmware("vibration:7", {**base, "firmware": {"supervisor": {"mu_floor": 0.01}}},
                               11, rec_shadow)
    assert fw.supervisor.k_min < 0.05   # the authority was taken away ...
    plain, shadow, sent = np.array(plain), np.array(shadow), np.array(sent)
    assert np.max(np.abs(sent[-50:, 2])) < 0.2 * np.max(np.abs(shadow[-50:, 2]))   # ... the tray went home
    assert len(plain) > 300 and np.array_equal(plain, shadow)   # ... and the planner never noticed


def test_6dof_full_authority_is_bit_identical_to_no_supervisor():
    """The 6-DOF firmware (a 3-D scenario: fmpa3 runs as fmpa3d): with k held at 1 the legs get
    exactly the commands of the firmware without the supervisor; its shadow is a 6-coordinate
    limiter."""
    from firmware_py.platform3d import ScalarPlatform3DLimiter
    base = {"hil": {"duration_s": 1.5}}
    off, fw_off = _hil_with_firmware("turn", base, 7, lambda fw: None)   # the default: unsupervised
    on, fw = _hil_with_firmware("turn", {**base, "firmware": {"supervisor": {
        "planners": ["fmpa3d"], "mu_floor": 5.0, "help_floor": 5.0}}}, 7, lambda fw: None)
    assert fw_off.supervisor is None and fw.is_3d
    assert isinstance(fw.shadow_limiter, ScalarPlatform3DLimiter) and fw.supervisor.k_min == 1.0
    assert fw.realisation is not None and fw.realisation.n == 6
    assert np.array_equal(on.cmd_legs_m, off.cmd_legs_m)


def test_6dof_standing_tilt_takes_the_authority_away_and_the_turn_gives_it_back():
    """The 6-DOF firmware before the turn: the planner's static tilt (the estimate's bias) and
    jitter predict more force than the flat tray; with floors under that level (mu_floor, and no
    flat-tray floor) k falls and the
    tray goes home (the planner's shadow reference keeps its tilt); the turn's onset, where the
    commanded tray clearly helps, gives the authority back."""
    rows = []

    def rec(fw):
        if fw.mode == "track":
            rows.append((fw.supervisor.k, *fw.limiter.state.q[3:5], *fw.shadow_limiter.state.q[3:5]))

    _, fw = _hil_with_firmware("turn", {"hil": {"duration_s": 2.0}, "firmware": {"supervisor": {
        "planners": ["fmpa3d"], "mu_floor": 0.005, "flat_floor": 0.0}}}, 7, rec)
    a = np.array(rows)
    assert fw.supervisor.releases >= 1 and fw.supervisor.k_min < 0.2
    low = a[:, 0] < 0.25
    assert low.sum() > 10
    sent, shadow = np.hypot(a[low, 1], a[low, 2]), np.hypot(a[low, 3], a[low, 4])
    assert np.max(sent) < 0.5 * np.max(shadow) and np.max(shadow) > 2e-4
    assert a[-1, 0] > 0.99 and np.max(np.hypot(a[-20:, 1], a[-20:, 2])) > 0.1   # in the turn, tilted
# ---------------------------------------------------------------- authority per band


def test_band_split_is_complementary_and_its_derivatives_are_consistent():
    """Slow + fast is the reference; the slow band's (x, x', x'') are one trajectory: x' is the
    derivative of x and x'' that of x' (within the discretisation)."""
    split = BandSplit(2, 2.0, 1.0 / DT)
    split.reset([0.0, 0.0])
    t = np.arange(0, 4.0, DT)
    q = np.stack([0.02 * np.sin(2 * np.pi * 0.5 * t) + 0.003 * np.sin(2 * np.pi * 6.0 * t),
                  np.where(t > 1.0, 0.1, 0.0)], axis=1)
    out = np.array([np.array(split.step(row.tolist())) for row in q])   # (n, 3 [x, x', x''], 2)
    x, xd, xdd = out[:, 0], out[:, 1], out[:, 2]
    # one step ahead with (x, x', x''): the next state, to the discretisation's third order
    assert np.max(np.abs(x[1:] - (x[:-1] + xd[:-1] * DT + 0.5 * xdd[:-1] * DT * DT))) < 1e-5
    assert np.max(np.abs(xd[1:] - (xd[:-1] + xdd[:-1] * DT))) < 0.02 * np.max(np.abs(xd))
    assert abs(x[-1, 1] - 0.1) < 1e-4   # a step settles in the slow band ...
    fast = q - x
    assert abs(fast[-1, 1]) < 1e-4      # ... and leaves the fast band
    # 0.5 Hz passes (within the lag), 6 Hz is attenuated by about (2 / 6)^2 in the slow band
    late = t > 2.0
    slow_6 = x[late, 0] - 0.02 * np.sin(2 * np.pi * 0.5 * (t[late] - 0.16))
    assert np.max(np.abs(slow_6)) < 0.6 * 0.003 + 0.002
    assert np.max(np.abs(fast[late, 0])) > 0.5 * 0.003


def test_band_split_bad_arguments():
    with pytest.raises(ValueError, match="split_hz"):
        BandSplit(3, 0.0, 200.0)
    with pytest.raises(ValueError, match="n must be"):
        BandSplit(0, 2.0, 200.0)


def test_fast_band_parameters_take_the_fast_keys():
    p = SupervisorParams(mu_floor=0.03, fast_mu_floor=0.02, rise_s=0.3, fast_rise_s=0.5,
                         help_floor=0.05, fast_help_floor=0.03, flat_floor=0.0, fast_flat_floor=0.004,
                         window_s=0.5, fast_band_window_s=0.2, fall_s=0.8)
    f = fast_band_params(p)
    assert (f.mu_floor, f.rise_s, f.help_floor, f.flat_floor, f.window_s, f.fall_s) == \
        (0.02, 0.5, 0.03, 0.004, 0.2, 0.8)
    assert f.onset_compare is False and p.onset_compare is True
    assert fast_band_params(SupervisorParams(fast_rise_s=0.0)).rise_s == SupervisorParams().rise_s
    assert fast_band_params(SupervisorParams(uncertain_gain=2.5)).uncertain_gain == 2.5
    assert fast_band_params(SupervisorParams(uncertain_gain=2.5, fast_uncertain_gain=4.0)).uncertain_gain == 4.0


def test_fast_uncertain_gain_charges_the_fast_band_supervisor_alone():
    """A quiet floor (flat mu 0.015 at 0.3 Hz, below every onset floor) that the tray halves,
    with a fast jitter of the tray's own on top (0.08 m/s^2 at 5 Hz): at the default charge the
    fast band supervisor lets it be; with ``fast_uncertain_gain = 4`` the jitter counts as harm
    there and the fast band goes home, while the slow band supervisor (its own
    ``uncertain_gain``, its higher floor) does not move."""
    t = np.arange(0, 4.0, DT)
    flat = 0.15 * np.sin(2 * np.pi * 0.3 * t)
    comp = 0.5 * flat + 0.08 * np.sin(2 * np.pi * 5.0 * t)

    def k_min(params: SupervisorParams) -> float:
        sup = AuthoritySupervisor(params, DT)
        for a, b in zip(comp, flat):
            sup.step_forces(float(a), 9.81, float(b), 9.81)
        return sup.k_min

    p = SupervisorParams(fast_uncertain_gain=4.0)
    assert k_min(fast_band_params(SupervisorParams())) == 1.0
    assert k_min(fast_band_params(p)) < 0.01
    assert k_min(p) == 1.0


def test_flat_floor_keeps_the_course_while_the_flat_tray_is_quiet():
    """A quiet standstill (the flat tray's rms under flat_floor) is no evidence: k stays 1 even
    though the compensated prediction is above the floor; once the flat tray is above it, the
    same ratio takes the authority away."""
    sup = supervisor(mu_floor=0.01, flat_floor=0.006)
    assert run(sup, 0.02, 0.004, 2.0)[-1, 0] == 1.0
    assert run(sup, 0.02, 0.008, 3.0)[-1, 0] < 0.01


def test_onset_without_the_comparison_raises_k_on_the_flat_tray_alone():
    """The fast band supervisor's onset test (onset_compare = False): a flat-tray onset restores
    the authority even while the (charged) compensated prediction is not below it."""
    for compare, expect_high in ((True, False), (False, True)):
        sup = supervisor(onset_compare=compare)
        run(sup, 0.06, 0.04, 3.0)            # authority taken away
        k = run(sup, 0.2, 0.15, 0.6)[:, 0]   # an onset, the compensated prediction above the flat
        assert (k[-1] > 0.9) == expect_high, (compare, k[-1])


def test_the_fast_band_goes_home_while_the_slow_band_stays():
    """HIL (vibration, standing vehicle): with the fast band's floor low and the slow band's out
    of reach, the fast band's authority is taken away and the slow band's is not; the tray's
    motion above the split is then much smaller than the planner's (shadow) reference's."""
    base = {"hil": {"duration_s": 2.5}}
    shadow, sent, k_fast = [], [], []

    def rec(fw):
        if fw.mode == "track":
            shadow.append(fw.shadow_limiter.state.q.copy())
            sent.append(fw.limiter.state.q.copy())
            k_fast.append(fw.fast_supervisor.k)

    _, fw = _hil_with_firmware("vibration:7", {**base, "firmware": {"supervisor": {
        "mu_floor": 5.0, "split_hz": 2.0, "fast_mu_floor": 0.005, "fast_band_fall_s": 0.3}}}, 11, rec)
    assert fw.supervisor.k_min == 1.0 and fw.fast_supervisor.k_min < 0.05
    gone = np.array(k_fast) < 0.05
    shadow, sent = np.array(shadow)[gone, 2], np.array(sent)[gone, 2]
    hp = lambda v: v - np.convolve(v, np.ones(25) / 25, mode="same")   # crude: above ~8 Hz / 2
    assert np.std(hp(sent)[15:-15]) < 0.3 * np.std(hp(shadow)[15:-15])


# ---- the measured realisation error (drives unlike the model)

def _legs_to_pose():
    from firmware_py.kinematics import StewartGeometry, jacobian, neutral_pose
    g = StewartGeometry.default()
    jac = jacobian(g, neutral_pose(g))
    return jac, np.linalg.pinv(jac)


def test_measured_error_is_the_pose_the_legs_disagree_by_and_its_derivatives():
    """Legs reported off the model's by J dq(t) give back dq(t), dq' and dq'' (here a 2 Hz
    tilt and a 1 Hz translation, after the low-pass's settling; its 15 Hz corner costs a few
    per cent of amplitude and a few degrees of phase at 2 Hz)."""
    jac, inv = _legs_to_pose()
    meas = MeasuredRealisationError(inv[1:4].tolist(), DT, 15.0)   # planar: y, z, rx
    model_legs = [0.4] * 6
    w_t, w_y = 2 * np.pi * 2.0, 2 * np.pi * 1.0
    out = []
    for i in range(400):
        t = i * DT
        dq = np.zeros(6)
        dq[1] = 1e-3 * np.sin(w_y * t)
        dq[3] = 5e-3 * np.sin(w_t * t)
        measured = (np.array(model_legs) + jac @ dq).tolist()
        x, v, a = meas.step(model_legs, measured)
        out.append((t, x[0], x[2], v[2], a[2], a[0], x[1]))
    o = np.array(out)[200:]
    t = o[:, 0]
    lag = 0.0095   # the 15 Hz second-order low-pass's delay at low frequency [s]
    assert np.max(np.abs(o[:, 6])) < 1e-9   # no heave error: none reported
    def close(got, want, amplitude):   # within 8 % of the amplitude (the low-pass's own error)
        return np.max(np.abs(got - want)) < 0.08 * amplitude

    assert close(o[:, 1], 1e-3 * np.sin(w_y * (t - lag)), 1e-3)
    assert close(o[:, 2], 5e-3 * np.sin(w_t * (t - lag)), 5e-3)
    assert close(o[:, 3], 5e-3 * w_t * np.cos(w_t * (t - lag - DT / 2)), 5e-3 * w_t)
    assert close(o[:, 4], -5e-3 * w_t ** 2 * np.sin(w_t * (t - lag - DT)), 5e-3 * w_t ** 2)
    assert close(o[:, 5], -1e-3 * w_y ** 2 * np.sin(w_y * (t - lag - DT)), 1e-3 * w_y ** 2)


def test_measured_error_is_zero_for_drives_that_are_the_model_and_holds_on_a_missing_report():
    _, inv = _legs_to_pose()
    meas = MeasuredRealisationError(inv.tolist(), DT)   # 6-DOF: all six pose coordinates
    legs = [0.41, 0.40, 0.42, 0.39, 0.40, 0.41]
    for _ in range(50):
        x, v, a = meas.step(legs, legs)
    assert x == [0.0] * 6 and v == [0.0] * 6 and a == [0.0] * 6
    off = [v + 1e-3 for v in legs]
    for _ in range(3):
        held = meas.step(legs, off)
    assert any(abs(v) > 0.0 for v in held[0])
    assert meas.step(legs, off[:5] + [float("nan")]) is held   # a nan report: the last result
    meas.reset()
    assert meas.error == ([0.0] * 6, [0.0] * 6, [0.0] * 6)


@pytest.mark.parametrize("rows, dt, hz", [([], DT, 15.0), ([[1.0] * 5], DT, 15.0),
                                          ([[float("nan")] * 6], DT, 15.0), ([[1.0] * 6], 0.0, 15.0),
                                          ([[1.0] * 6], DT, 0.0)])
def test_measured_error_bad_arguments(rows, dt, hz):
    with pytest.raises(ValueError, match="MeasuredRealisationError"):
        MeasuredRealisationError(rows, dt, hz)


def test_measured_error_force_is_charged_to_the_compensated_tray():
    """The same predictions; with a measured error of the flat tray's size charged, the
    compensated tray no longer counts as help, and k falls. Without the gain it is ignored."""
    for gain, expect in ((0.0, 1.0), (1.0, 0.0)):
        sup = supervisor(measured_error_gain=gain)
        for _ in range(int(2.0 / DT)):
            sup.step_forces(0.2, 9.81, 0.4, 9.81, f_error=0.4)
        assert sup.target == expect
    sup3 = supervisor(measured_error_gain=1.0)
    for _ in range(int(2.0 / DT)):
        sup3.step_forces3(0.1, 0.1, 9.81, 0.3, 0.3, 9.81, f_error=0.4)
    assert sup3.target == 0.0


def test_hil_measured_error_is_small_on_the_model_s_drives_and_large_on_others():
    """Through the firmware, a rough floor (the charge goes to the fast band's supervisor): with
    the drives the model, the measured error is the reports' rounding and charging it changes
    nothing measurable; with a 3.5 Hz, 0.58-damped drive (the firmware assumes 3 Hz, 0.7) it is
    several times larger (measured: rms 0.003 against 0.018 m/s^2 when this was written; the
    nominal figure is the second difference of the reports' rounding). The drives' departure
    scales with what the planner asks of them, and on this weak floor fmpa3 now asks little (its
    small-motion shrink and the quiet gate's 0.7 Hz band): 0.0031 against 0.0096 before the
    band, 0.0030 against 0.0085 with it (on HIL horizontal 0.0029 against 0.029)."""
    base = {"hil": {"duration_s": 3.0}, "scenario": {"rough": {"iso_class": "A", "speed_m_s": 1.0}}}
    drive = {"bandwidth_hz": 3.5, "damping": 0.58, "transport_delay_s": 0.008}
    rms = {}
    for name, hil, gain in (("nominal, off", {}, 0.0), ("nominal", {}, 2.0), ("unlike", {"drive": drive}, 2.0)):
        # (2: the default)
        table = {**base, "hil": {**base["hil"], **hil}, "firmware": {"supervisor": {"measured_error_gain": gain}}}
        seen = []
        slow = []

        def rec(fw, seen=seen, slow=slow):
            seen.append(fw.fast_supervisor.measured)
            slow.append(fw.supervisor.measured)

        result, fw = _hil_with_firmware("rough:7", table, 11, rec)
        assert (fw.measured_error is not None) == (gain > 0.0)
        assert not any(slow)   # with the authority per band, the fast band's supervisor alone is charged
        rms[name] = (float(np.sqrt(np.mean(np.square(seen)))), result.metrics["mu_peak"],
                     result.firmware_counters["drive_model_error_rms_um"])
    assert rms["nominal, off"][0] == 0.0 and SupervisorParams().measured_error_gain == 2.0
    assert rms["nominal"][0] < 0.006
    assert rms["unlike"][0] > 2.5 * rms["nominal"][0] and rms["unlike"][0] > 0.006
    assert abs(rms["nominal"][1] - rms["nominal, off"][1]) < 1e-3
    # the operator's counter of the same departure (legs, before any correction) [um]
    assert rms["nominal"][2] <= 5 and rms["unlike"][2] >= 20 * max(rms["nominal"][2], 1)


def test_6dof_measured_error_covers_the_six_coordinates():
    """The 6-DOF firmware supervised (fmpa3d): the error maps all six legs to six pose
    coordinates, and a drive unlike the model shows in the turn's in-plane force error."""
    drive = {"bandwidth_hz": 3.5, "damping": 0.58, "transport_delay_s": 0.008}
    seen = {}
    for name, hil in (("nominal", {}), ("unlike", {"drive": drive})):
        out = seen[name] = []
        _, fw = _hil_with_firmware("turn", {"hil": {"duration_s": 2.5, **hil}, "firmware": {"supervisor": {
            "planners": ["fmpa3d"], "measured_error_gain": 2.0}}}, 7,
            lambda fw, out=out: out.append(fw.fast_supervisor.measured))
        assert fw.is_3d and fw.measured_error is not None and fw.measured_error.n == 6
    assert max(seen["unlike"]) > 3.0 * max(seen["nominal"]) > 0.0
