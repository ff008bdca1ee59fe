"""Drive identification: the pure fit (firmware_py.identification), the excitation and
``aac identify`` end to end against emulated drives of known, different parameters."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.app import FirmwareParams
from firmware_py.identification import FitError, FitSettings, fit_drive, simulate_drive
from firmware_py.trajectory import LeadAdapter, LegLimits
from hil.drive_model import DriveModel, DriveModelParams
from tools.cli import main
from tools.config import ConfigError, load_config
from tools.identify import (ExcitationError, ExcitationParams, check_excitation, chirp_offsets)

DT = 0.005
X0 = 0.39


def emulated_response(targets, bandwidth, damping, delay, n_legs=1, params=None):
    """Positions at each SYNC of hil.drive_model's drive (the emulator), the targets taken at
    SYNC k dt: the independent implementation the fit's model is checked against."""
    model = DriveModel(params or DriveModelParams(bandwidth_hz=bandwidth, damping=damping,
                                                  transport_delay_s=delay), n_legs=n_legs)
    model.reset(np.full(n_legs, X0), 0.0)
    t = DT * np.arange(len(targets))
    out = []
    for k, tk in enumerate(t):
        model.advance(tk)
        out.append(model.position.copy())
        model.set_target(tk, np.broadcast_to(targets[k], (n_legs,)))
    return t, np.array(out)


def chirp_targets(duration=3.0, amplitude=0.005):
    offsets = chirp_offsets(ExcitationParams(amplitude_m=amplitude, duration_s=duration), DT)
    return X0 + np.concatenate((np.zeros(5), offsets, np.zeros(20)))


@settings(max_examples=8, deadline=None, derandomize=True)
@given(bandwidth=st.floats(1.5, 6.0), damping=st.floats(0.3, 1.2), delay=st.floats(0.0, 0.025),
       seed=st.integers(0, 1000))
def test_model_equals_the_emulated_drive(bandwidth, damping, delay, seed):
    rng = np.random.default_rng(seed)
    steps = np.repeat(rng.uniform(-0.002, 0.002, 30), 10)  # random steps held 50 ms, smoothed
    targets = X0 + np.convolve(steps, np.ones(10) / 10, mode="same")  # (no saturation reached)
    t, y = emulated_response(targets, bandwidth, damping, delay)
    x = simulate_drive(t, targets, X0, bandwidth, damping, delay)
    # a delay off the 0.5 ms grid puts kinks of the demand between grid points: O(h^2) error,
    # far below the TPDO1 resolution of 1 um
    assert np.max(np.abs(x - y[:, 0])) < 1e-7


@pytest.mark.parametrize("bandwidth, damping, delay", [(2.0, 0.4, 0.002), (5.0, 1.0, 0.020),
                                                       (3.3, 0.65, 0.009)])
def test_fit_recovers_known_parameters_from_noisy_responses(bandwidth, damping, delay):
    targets = chirp_targets()
    t, y = emulated_response(targets, bandwidth, damping, delay)
    rng = np.random.default_rng(7)
    measured = np.round((y[:, 0] + rng.normal(0.0, 5e-6, t.size)) * 1e6) / 1e6  # noise + TPDO 1 um
    fit = fit_drive(t, targets, measured, x0_m=X0, nominal_cycle_s=DT)
    assert fit.bandwidth_hz == pytest.approx(bandwidth, rel=0.02)
    assert fit.damping == pytest.approx(damping, rel=0.03)
    assert fit.delay_s == pytest.approx(delay, abs=0.1 * max(delay, 0.002))
    assert fit.relative_residual < 0.01
    # the reported uncertainty is consistent with the error made
    assert abs(fit.bandwidth_hz - bandwidth) < 6 * fit.bandwidth_std_hz + 1e-3


def test_bad_data_is_refused():
    targets = chirp_targets(duration=2.0)
    t, y = emulated_response(targets, 3.0, 0.7, 0.004)
    y = y[:, 0]
    with pytest.raises(FitError, match="non-finite"):
        fit_drive(t, targets, np.where(np.arange(t.size) == 40, np.nan, y))
    with pytest.raises(FitError, match="values"):
        fit_drive(t, targets, y[:-1])
    with pytest.raises(FitError, match="strictly increasing"):
        fit_drive(t[::-1], targets, y)
    with pytest.raises(FitError, match="samples"):
        fit_drive(t[:20], targets[:20], y[:20])
    with pytest.raises(FitError, match="moved"):  # a drive that did not move (not enabled)
        fit_drive(t, targets, np.full(t.size, X0))
    with pytest.raises(FitError, match="poor fit"):  # not a second-order lag: backlash-like noise
        rng = np.random.default_rng(3)
        fit_drive(t, targets, y + rng.normal(0.0, 0.3 * np.std(y), t.size))
    with pytest.raises(FitError, match="bound"):  # a 60 Hz loop is outside the search box
        t2, y2 = emulated_response(targets, 60.0, 0.7, 0.004,
                                   params=DriveModelParams(bandwidth_hz=60.0, substep_s=0.0002,
                                                           transport_delay_s=0.004))
        fit_drive(t2, targets, y2[:, 0])
    with pytest.raises(ValueError, match="bandwidth_bounds_hz"):
        FitSettings(bandwidth_bounds_hz=(5.0, 1.0))


def test_default_excitation_respects_the_leg_limits_and_bad_ones_are_refused():
    limits = LegLimits()
    neutral = np.full(6, X0)
    offsets = chirp_offsets(ExcitationParams(), DT)
    check_excitation(offsets, neutral, DT, limits)
    assert offsets[0] == 0.0 and abs(offsets[-1]) < 1e-12  # starts and ends at rest
    assert np.max(np.abs(offsets)) <= ExcitationParams().amplitude_m
    with pytest.raises(ExcitationError, match="stroke"):
        check_excitation(chirp_offsets(ExcitationParams(amplitude_m=0.2), DT), neutral, DT, limits)
    with pytest.raises(ExcitationError, match="speed|acceleration|jerk"):
        check_excitation(chirp_offsets(ExcitationParams(amplitude_m=0.01, f_end_hz=20.0), DT),
                         neutral, DT, limits)
    with pytest.raises(ExcitationError, match="f_end_hz"):
        ExcitationParams(f_start_hz=5.0, f_end_hz=2.0)


def test_per_leg_emulated_drives_follow_their_own_parameters():
    bw, zeta, delay = (2.0, 3.0, 4.0), (0.5, 0.7, 0.9), (0.002, 0.01, 0.016)
    bank = DriveModelParams(leg_bandwidth_hz=bw, leg_damping=zeta, leg_transport_delay_s=delay)
    targets = chirp_targets(duration=1.0)
    _, y = emulated_response(targets, None, None, None, n_legs=3, params=bank)
    for i in range(3):
        _, yi = emulated_response(targets, bw[i], zeta[i], delay[i])
        np.testing.assert_allclose(y[:, i], yi[:, 0], atol=1e-12)
    with pytest.raises(ValueError, match="leg_damping"):
        DriveModel(DriveModelParams(leg_damping=(0.5, 0.7)), n_legs=3)
    with pytest.raises(ValueError, match="leg_bandwidth_hz"):
        DriveModelParams(leg_bandwidth_hz=(1.0, -2.0)).validate()


def test_firmware_per_leg_drive_keys_are_validated(tmp_path):
    p = FirmwareParams(drive_leg_bandwidth_hz=(2, 3, 4, 5, 3, 3), drive_delay_s=0.01)
    models = p.drive_models()
    assert models[3] == (5, 0.7, 0.01) and len(models) == 6
    bad = tmp_path / "bad.toml"
    bad.write_text("[firmware]\ndrive_leg_delay_s = [0.01, 0.02]\n")
    with pytest.raises(ConfigError, match="drive_leg_delay_s"):
        load_config(bad)


def test_lead_adapter_learns_the_drives_shift_behind_the_model():
    """Drives trailing the model by 30 ms get 30 ms of extra lead, whatever lead is applied
    (model and drives see the same commands); at rest nothing is learnt or forgotten."""
    adapter = LeadAdapter(DT, bounds_s=(-0.04, 0.08))
    shift = 0.030
    phases = np.arange(6)

    def ref(tt):
        return X0 + 0.02 * np.sin(2 * np.pi * 0.7 * tt + phases)

    def rate(tt):
        return 0.02 * 2 * np.pi * 0.7 * np.cos(2 * np.pi * 0.7 * tt + phases)

    for _ in range(400):  # at rest: the model does not move, nothing to learn
        adapter.update([X0] * 6, [0.0] * 6, [X0 + 1e-4] * 6)
    assert adapter.lead_s == 0.0
    leads = []
    for tk in DT * np.arange(1200):
        lead = adapter.lead_s  # commands led by the learnt lead: the model follows them at once
        adapter.update(ref(tk + lead).tolist(), rate(tk + lead).tolist(),
                       ref(tk + lead - shift).tolist())
        leads.append(adapter.lead_s)
    assert adapter.lead_s == pytest.approx(shift, rel=0.05)
    assert np.max(np.abs(np.diff(leads[400:]))) < 1e-3  # settled, no oscillation
    learnt = adapter.lead_s
    for _ in range(2000):  # a long stop: the learnt lead is kept
        adapter.update([X0] * 6, [0.0] * 6, [X0] * 6)
    assert adapter.lead_s == pytest.approx(learnt, rel=1e-6)
    adapter.update([X0] * 6, [0.1] * 6, [math.nan] * 6)  # no feedback: no update
    assert adapter.lead_s == pytest.approx(learnt, rel=1e-6)
    with pytest.raises(ValueError, match="bounds_s"):
        LeadAdapter(DT, bounds_s=(0.01, 0.05))


def test_lead_adapter_keeps_the_rms_and_peak_of_the_model_s_departure():
    """The residual statistics (the firmware's drive_model_error counters): every leg of every
    cycle with a full report counts, a cycle with a nan report does not; reset forgets them."""
    adapter = LeadAdapter(DT)
    assert adapter.residual_rms_m == 0.0 and adapter.residual_peak_m == 0.0
    adapter.update([X0] * 6, [0.0] * 6, [X0 + 3e-4] * 6)
    adapter.update([X0] * 6, [0.0] * 6, [X0 - 4e-4] + [X0] * 5)
    adapter.update([X0] * 6, [0.0] * 6, [math.nan] + [X0 + 1.0] * 5)   # skipped
    assert adapter.residual_count == 12
    assert adapter.residual_rms_m == pytest.approx(math.sqrt((6 * 9e-8 + 16e-8) / 12))
    assert adapter.residual_peak_m == pytest.approx(4e-4)
    adapter.reset()
    assert adapter.residual_rms_m == 0.0 and adapter.residual_count == 0


def test_drive_predictor_steps_the_fitted_model_at_the_control_period():
    """DrivePredictor (the firmware's per-cycle model) against simulate_drive (the fit's)."""
    from firmware_py.identification import DrivePredictor

    targets = chirp_targets(duration=2.0)
    t = DT * np.arange(targets.size)
    for delay, tol in ((0.0, 1e-12), (0.0123, 5e-3 * 0.005)):  # a delay off the grid: FOH error
        predictor = DrivePredictor([(3.0, 0.7, delay), (4.5, 0.5, delay)], DT)
        predictor.reset([X0, X0])
        out = []
        for u in targets:
            predictor.push([u, u])
            out.append(list(predictor.position))
        out = np.array(out)
        np.testing.assert_allclose(out[:, 0], simulate_drive(t, targets, X0, 3.0, 0.7, delay), atol=tol)
        np.testing.assert_allclose(out[:, 1], simulate_drive(t, targets, X0, 4.5, 0.5, delay), atol=tol)


def test_drive_predictor_without_correction_is_the_model_on_the_uncorrected_commands():
    """The model run on commands u + tau u' (the learnt lead; kappa is off by default), taken
    back by without_correction, is the model run on u within a quarter of the lead's own effect
    (first order: 18 % here, the (tau x')' term left; the supervisor's measured error relies on
    it), where leaving the lead in would be off by all of it."""
    from firmware_py.identification import DrivePredictor

    t = DT * np.arange(600)
    u = X0 + 0.01 * np.sin(2 * np.pi * 0.8 * t) + 0.004 * np.sin(2 * np.pi * 2.1 * t + 0.3)
    du, ddu = np.gradient(u, DT), np.gradient(np.gradient(u, DT), DT)
    tau, kappa = 0.02, 0.0
    plain, led = (DrivePredictor([(3.0, 0.7, 0.004)], DT) for _ in range(2))
    plain.reset([u[0]])
    led.reset([u[0]])
    err, raw = [], []
    for k in range(t.size):
        plain.push([u[k]])
        led.push([u[k] + tau * du[k] + kappa * ddu[k]])
        err.append(led.without_correction(tau, kappa)[0] - plain.position[0])
        raw.append(led.position[0] - plain.position[0])
    err = np.abs(np.array(err[100:]))
    effect = np.abs(np.array(raw[100:]))   # the lead's effect on the model's legs: ~1.9 mm
    assert err.max() < 0.25 * effect.max()
    assert plain.without_correction(0.0, 0.0) == plain.position


KNOWN = {"leg_bandwidth_hz": [2.0, 2.6, 3.1, 3.7, 4.4, 5.0],
         "leg_damping": [0.45, 0.6, 0.75, 0.9, 1.0, 0.5],
         "leg_transport_delay_s": [0.002, 0.018, 0.007, 0.012, 0.004, 0.015]}


def test_aac_identify_in_the_hil_recovers_each_drive_within_10_percent(tmp_path, capsys):
    cfg = tmp_path / "plant.toml"
    cfg.write_text("[object]\nmu_s = 0.35\n\n[hil.drive]\n" + "".join(
        f"{k} = {v}\n" for k, v in KNOWN.items()))
    out = tmp_path / "identified.toml"
    rc = main(["identify", "--hil", "--config", str(cfg), "--out", str(out), "--duration", "2",
               "--quiet"])
    assert rc == 0, capsys.readouterr().err
    identified = load_config(out)
    assert identified.object.mu_s == 0.35  # the --config settings are kept
    assert identified.hil.drive.leg_damping == tuple(KNOWN["leg_damping"])
    fw = identified.firmware
    for key_fw, key_hil in (("drive_leg_bandwidth_hz", "leg_bandwidth_hz"),
                            ("drive_leg_damping", "leg_damping"),
                            ("drive_leg_delay_s", "leg_transport_delay_s")):
        np.testing.assert_allclose(getattr(fw, key_fw), KNOWN[key_hil], rtol=0.10)
    assert fw.drive_bandwidth_hz == pytest.approx(float(np.median(KNOWN["leg_bandwidth_hz"])), rel=0.1)
    assert "residual" in out.read_text().splitlines()[1]


def test_aac_identify_bad_input_and_bus_failure(tmp_path, capsys):
    out = tmp_path / "x.toml"
    assert main(["identify", "--hil", "--out", str(out), "--legs", "0..7"]) == 2
    assert "--legs" in capsys.readouterr().err
    assert main(["identify", "--hil", "--out", str(out), "--amplitude", "0.3"]) == 2
    assert "stroke" in capsys.readouterr().err
    assert main(["identify", "--hil", "--out", str(tmp_path / "no" / "x.toml")]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[firmware]\nnope = 1\n")
    assert main(["identify", "--hil", "--config", str(bad), "--out", str(out)]) == 2
    assert main(["identify", "-i", "socketcan", "-c", "aac-no-such-can", "--out", str(out)]) == 3
    assert not out.exists()  # nothing half-written
