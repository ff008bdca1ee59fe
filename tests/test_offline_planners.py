"""Offline 1-DOF planners (OCA, GMA with sines and with polynomials): end to end and their parts."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from firmware_py.cost import CostParams, performance
from firmware_py.model import ObjectParams, PlanarMotion, contact_vehicle
from firmware_py.planners import PlannerError, PlannerParams, VehicleInputSeries, make_planner
from firmware_py.planners.gma import GmaParams, GmaPlanner
from firmware_py.planners.oca import OcaParams, OcaPlanner, TiltProblem
from firmware_py.platform import PlatformLimits
from hil.vehicle import HorizontalScenario, WaveScenario
from tools.config import Config, config_from_dict
from tools.simulate import simulate

OFFLINE = ("oca", "gma-sine", "gma-poly")


@functools.lru_cache(maxsize=None)
def run(scenario: str, planner: str):
    sc = HorizontalScenario() if scenario == "horizontal" else WaveScenario()
    return simulate(sc, planner, Config())


def _check_within_limits(result):
    assert result.metrics["limits_exceeded"] is False
    assert result.diagnostics["limiter_clamped_steps"] == 0
    assert result.diagnostics["limiter_leg_interventions"] == 0
    assert result.diagnostics["planned_steps_outside_limiter"] == 0


def test_oca_horizontal_reaches_target():
    result = run("horizontal", "oca")
    assert result.metrics["mu_peak"] <= 0.02
    assert run("horizontal", "unactuated").metrics["mu_peak"] == pytest.approx(0.408, abs=2e-3)
    _check_within_limits(result)


@pytest.mark.parametrize("name", ["gma-sine", "gma-poly"])
def test_gma_horizontal_quarter_of_unactuated(name):
    result = run("horizontal", name)
    assert result.metrics["mu_peak"] <= 0.102
    _check_within_limits(result)


@pytest.mark.parametrize("name", OFFLINE)
def test_wave_improves_on_unactuated(name):
    base = run("wave", "unactuated").metrics
    result = run("wave", name)
    assert result.metrics["mu_peak"] < base["mu_peak"]
    assert result.metrics["mu_rms"] < base["mu_rms"]
    _check_within_limits(result)


@pytest.mark.parametrize("name", OFFLINE)
def test_plan_is_what_is_executed(name):
    """The optimiser scores the executed rows: planned and simulated (world form) peaks agree."""
    result = run("horizontal", name)
    assert result.diagnostics["planned_mu_peak"] == pytest.approx(result.metrics["mu_peak"], rel=1e-3, abs=1e-5)


@pytest.mark.parametrize("name", OFFLINE)
def test_offline_planner_refuses_to_step_without_prepare(name):
    planner = make_planner(name)
    assert planner.online is False
    planner.reset(0.005)
    with pytest.raises(PlannerError, match="prepare"):
        planner.step(_series(10).at(0), PlanarMotion.zeros())


def test_registry_and_config_sections():
    cfg = config_from_dict({"planner": {"oca": {"max_iter": 7}, "gma": {"n_sine": 12, "poly_degree": 9}}})
    assert isinstance(cfg.planner, PlannerParams)
    assert cfg.planner.oca.max_iter == 7 and cfg.planner.gma.n_sine == 12
    assert isinstance(make_planner("oca", cfg.planner), OcaPlanner)
    sine, poly = make_planner("gma-sine", cfg.planner), make_planner("gma-poly", cfg.planner)
    assert isinstance(sine, GmaPlanner) and (sine.name, sine.basis) == ("gma-sine", "sine")
    assert poly.name == "gma-poly" and poly.p.poly_degree == 9
    with pytest.raises(ValueError):
        OcaParams(lp_exponent=1.0)
    with pytest.raises(ValueError):
        GmaParams(n_sine=0)


# ---- parts --------------------------------------------------------------------------------------


def _series(n: int, seed: int = 1) -> VehicleInputSeries:
    """A rough random input with pitch: exercises every term of the closed form."""
    rng = np.random.default_rng(seed)
    t = 0.005 * np.arange(n)
    f = np.stack([rng.normal(0.0, 2.0, n), 9.81 + rng.normal(0.0, 1.0, n)], -1)
    return VehicleInputSeries(t, f, rng.normal(0.0, 0.5, n), rng.normal(0.0, 3.0, n))


def _problem(n: int = 200):
    model, cost = ObjectParams(), CostParams()
    series = _series(n)
    return series, TiltProblem(series, 0.005, model, cost), model, cost


def test_closed_form_matches_vehicle_form_and_cost():
    series, problem, model, cost = _problem()
    rng = np.random.default_rng(2)
    u = rng.normal(0.0, 3.0, problem.n)
    theta, rate = problem.integrate(u)
    platform = problem.platform_motion(theta, rate, u)
    full = contact_vehicle(series.f_vehicle, series.omega1_rad_s, series.alpha1_rad_s2, (0.0, 0.0), platform, model)
    reduced = problem.contact(theta, rate, u)
    for a, b in zip(full, reduced):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(problem.pointwise(theta, rate, u, grad=False),
                               performance(full, theta, rate, model.mu_s, cost), atol=1e-12)


def test_integration_is_exact_and_adjoint_is_its_transpose():
    _, problem, _, _ = _problem(50)
    rng = np.random.default_rng(3)
    u = rng.normal(size=problem.n)
    theta, rate = problem.integrate(u)
    q = qd = 0.0
    for k in range(problem.n):  # the limiter's constant-acceleration step
        assert theta[k] == pytest.approx(q, abs=1e-14) and rate[k] == pytest.approx(qd, abs=1e-14)
        q, qd = q + qd * 0.005 + 0.5 * u[k] * 0.005**2, qd + u[k] * 0.005
    a, b = rng.normal(size=problem.n), rng.normal(size=problem.n)
    assert a @ theta + b @ rate == pytest.approx(problem.integrate_adjoint(a, b) @ u, rel=1e-12)


@pytest.mark.parametrize("smooth", [0.0, 1e-3])
def test_pointwise_derivatives_against_central_differences(smooth):
    _, problem, _, _ = _problem()
    rng = np.random.default_rng(4)
    theta, rate, u = rng.normal(0, 0.2, problem.n), rng.normal(0, 0.5, problem.n), rng.normal(0, 3, problem.n)
    _, g_th, g_w, g_u = problem.pointwise(theta, rate, u, smooth=smooth)
    h = 1e-6
    for grad, bump in ((g_th, (h, 0, 0)), (g_w, (0, h, 0)), (g_u, (0, 0, h))):
        up = problem.pointwise(theta + bump[0], rate + bump[1], u + bump[2], grad=False, smooth=smooth)
        down = problem.pointwise(theta - bump[0], rate - bump[1], u - bump[2], grad=False, smooth=smooth)
        np.testing.assert_allclose(grad, (up - down) / (2 * h), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("params", [OcaParams(), OcaParams(lp_exponent=4.0)])
def test_oca_objective_gradient_against_finite_differences(params):
    _, problem, model, cost = _problem()
    planner = OcaPlanner(params, model, cost, PlatformLimits())
    fun = planner.objective(problem)
    rng = np.random.default_rng(5)
    u = rng.normal(0.0, 3.0, problem.n)
    _, grad = fun(u)
    direction = rng.normal(size=problem.n)
    h = 1e-6
    fd = (fun(u + h * direction)[0] - fun(u - h * direction)[0]) / (2 * h)
    assert grad @ direction == pytest.approx(fd, rel=1e-5)
    for k in (0, 17, problem.n // 2, problem.n - 1):
        e = np.zeros(problem.n)
        e[k] = h
        assert grad[k] == pytest.approx((fun(u + e)[0] - fun(u - e)[0]) / (2 * h), rel=1e-4, abs=1e-3)


def test_gma_rest_start_built_into_basis():
    series = _series(400)
    for basis in ("sine", "poly"):
        planner = GmaPlanner(GmaParams(n_sine=8, poly_degree=8), basis=basis)
        planner.reset(0.005)
        problem = TiltProblem(series, 0.005, planner.model, planner.cost)
        theta, rate, acc = planner.basis_matrices(problem, series.t_s)
        assert np.all(theta[0] == 0.0) and np.all(rate[0] == 0.0)
        b = np.random.default_rng(6).normal(size=theta.shape[1])
        th_int, rate_int = problem.integrate(acc @ b)  # columns are consistent with exact integration
        np.testing.assert_allclose(th_int, theta @ b, atol=1e-12)
        np.testing.assert_allclose(rate_int, rate @ b, atol=1e-12)
