"""Tests of firmware_py.cost: the performance function L (docs/PHYSICS.md)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.cost import CostParams, performance, performance_scalar
from firmware_py.model import ContactForces, ObjectParams, contact_from_tray_force

CP = CostParams()
MU_S = ObjectParams().mu_s
HYP = settings(derandomize=True, max_examples=300, deadline=None)


def L(f_t=0.0, f_n=9.81, n_min=None, theta2=0.0, theta2_d=0.0, stroke=0.0, cp=CP, mu_s=MU_S):
    """L through the array form, from a few scalars (n_min defaults to a comfortable 4 m/s^2)."""
    n_min = 4.0 if n_min is None else n_min
    mu = abs(f_t) / f_n if f_n > 0 else math.inf
    c = ContactForces(np.asarray(f_t), np.asarray(f_n), np.asarray(0.0), np.asarray(mu), np.asarray(n_min))
    return float(performance(c, theta2, theta2_d, mu_s, cp, stroke))


cost_params = st.builds(
    CostParams,
    **{f"c{i}": st.floats(0.0, 100.0) for i in range(1, 15)},
    f_n_limit=st.floats(-5.0, 5.0), n_min_limit=st.floats(-2.0, 2.0),
    theta2_limit=st.floats(0.01, 1.0), theta2_rate_limit=st.floats(0.01, 5.0), stroke_limit=st.floats(0.001, 0.2),
)


@HYP
@given(f_t=st.floats(-30, 30), f_n=st.floats(-15, 30), n_min=st.floats(-20, 20), theta2=st.floats(-1, 1),
       theta2_d=st.floats(-5, 5), stroke=st.floats(0, 0.2), mu_s=st.floats(0.05, 1.0), cp=cost_params)
def test_scalar_equals_array_form(f_t, f_n, n_min, theta2, theta2_d, stroke, mu_s, cp):
    want = L(f_t, f_n, n_min, theta2, theta2_d, stroke, cp, mu_s)
    got = performance_scalar(f_t, f_n, n_min, theta2, theta2_d, mu_s, cp, stroke)
    assert math.isfinite(got)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-9)


def test_array_form_is_vectorised():
    rng = np.random.default_rng(3)
    n = 200
    f_t, f_n, phi_dd = rng.normal(0, 3, n), rng.normal(9.81, 3, n), rng.normal(0, 5, n)
    c = contact_from_tray_force(f_t, f_n, phi_dd, ObjectParams())
    th, thd, stroke = rng.normal(0, 0.3, n), rng.normal(0, 1, n), np.abs(rng.normal(0, 0.03, n))
    arr = performance(c, th, thd, MU_S, CP, stroke)
    assert arr.shape == (n,)
    for k in range(0, n, 23):
        assert arr[k] == pytest.approx(performance_scalar(float(c.f_t[k]), float(c.f_n[k]), float(c.n_min[k]),
                                                          th[k], thd[k], MU_S, CP, stroke[k]), rel=1e-12, abs=1e-12)


def test_lower_for_smaller_mu():
    values = [L(f_t=mu * 9.81) for mu in (0.0, 0.01, 0.05, 0.1, 0.2, 0.29, 0.31, 0.5)]
    assert all(a < b for a, b in zip(values, values[1:]))
    assert L(f_t=-2.0) == pytest.approx(L(f_t=2.0))  # |f_t| only


@pytest.mark.parametrize("kwarg,limit,weight,slope,direction,physically_small", [
    ("theta2", CP.theta2_limit, CP.c9, CP.c10, +1, math.radians(0.6)),
    ("theta2_d", CP.theta2_rate_limit, CP.c11, CP.c12, +1, 0.06),
    ("stroke", CP.stroke_limit, CP.c13, CP.c14, +1, 0.006),
    ("n_min", CP.n_min_limit, CP.c5, CP.c6, -1, 1.2),
])
def test_barriers_rise_steeply_past_their_limit(kwarg, limit, weight, slope, direction, physically_small):
    """Each barrier: monotone, nearly flat well inside, a steep rise of about weight * pi past the limit."""
    span = 10.0 / slope
    assert span <= physically_small  # the defaults put the whole rise within a small distance
    xs = limit + direction * np.linspace(-span, span, 401)  # from inside to outside the limit
    values = [L(**{kwarg: x}) for x in xs]
    assert np.all(np.diff(values) > 0), f"{kwarg}: L must rise monotonically towards and past the limit"
    inside, at, outside = (L(**{kwarg: limit + direction * s * span}) for s in (-1.0, 0.0, 1.0))
    step = outside - inside
    assert step == pytest.approx(2 * weight * math.atan(10.0), rel=0.02)
    assert step > 0.05, f"{kwarg}: crossing the limit must cost more than 0.05, got {step}"
    assert at - inside == pytest.approx(step / 2, rel=0.05)
    # steep: half the rise within +-1/slope of the limit
    near = L(**{kwarg: limit + direction / slope}) - L(**{kwarg: limit - direction / slope})
    assert near > 0.45 * step
    # flat well inside
    deep = [L(**{kwarg: limit - direction * s * span}) for s in (0.6, 1.0)]
    assert abs(deep[0] - deep[1]) < 0.05 * step
    if kwarg in ("theta2", "theta2_d"):  # |.| barriers are symmetric in sign
        assert L(**{kwarg: -(limit + 0.01)}) == pytest.approx(L(**{kwarg: limit + 0.01}))


def test_friction_barrier_rises_past_mu_s():
    below = L(f_t=(MU_S - 0.05) * 9.81)
    above = L(f_t=(MU_S + 0.05) * 9.81)
    quadratic = (MU_S + 0.05) ** 2 - (MU_S - 0.05) ** 2
    # the rise is more than the c1 mu^2 term alone: the barrier adds its step
    assert above - below > quadratic + 0.05


def test_normal_force_barrier_rises_as_f_n_drops_below_its_limit():
    xs = np.linspace(CP.f_n_limit + 1.0, CP.f_n_limit - 1.0, 201)  # decreasing f_n, f_t = 0
    values = [L(f_t=0.0, f_n=x) for x in xs]
    assert np.all(np.diff(values) > 0)
    assert values[-1] - values[0] > 0.05


def test_lift_off_is_finite_and_heavily_penalised():
    value = L(f_t=1.0, f_n=0.0, n_min=-1.0)
    assert math.isfinite(value)
    assert value > L(f_t=1.0, f_n=9.81) + 100.0
    assert math.isfinite(performance_scalar(1.0, -3.0, -2.0, 0.0, 0.0, MU_S, CP))


def test_defaults_keep_the_g_tilt_inside_the_barriers():
    """The tilt minimising L under a steady 4 m/s^2 (22 deg, near the 25 deg limit) leaves less than
    0.005 of mu: the barriers pull on the solution only a little (cost.py's docstring)."""
    from firmware_py.model import PlanarMotion, contact_world

    p = ObjectParams()
    thetas = -math.atan(4.0 / 9.81) + np.linspace(-0.02, 0.02, 4001)
    vehicle = PlanarMotion(np.zeros((thetas.size, 3)), np.zeros((thetas.size, 3)),
                           np.tile([4.0, 0.0, 0.0], (thetas.size, 1)))
    z = np.zeros_like(thetas)
    platform = PlanarMotion(np.stack([z, z, thetas], -1), np.zeros_like(vehicle.q), np.zeros_like(vehicle.q))
    c = contact_world(vehicle, platform, p)
    values = performance(c, thetas, 0.0, p.mu_s, CP)
    k = int(np.argmin(values))
    assert 0 < k < thetas.size - 1
    assert 0.0 < float(c.mu[k]) < 0.005
    # and without the tilt barrier the optimum is the exact g-tilt
    no_barrier = performance(c, thetas, 0.0, p.mu_s, dataclasses.replace(CP, c9=0.0))
    assert float(c.mu[int(np.argmin(no_barrier))]) < 1e-4


# ---------------------------------------------------------------------------------------------
# CostParams validation
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(CostParams)])
def test_non_finite_values_rejected(name):
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match=rf"cost\.{name}\b"):
            CostParams(**{name: bad})


@pytest.mark.parametrize("name", [f"c{i}" for i in range(1, 15)])
def test_negative_weights_rejected(name):
    with pytest.raises(ValueError, match=rf"cost\.{name}\b"):
        CostParams(**{name: -0.1})
    CostParams(**{name: 0.0})  # zero switches a term off


@pytest.mark.parametrize("name", ["theta2_limit", "theta2_rate_limit", "stroke_limit"])
def test_limits_must_be_positive(name):
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match=rf"cost\.{name}\b"):
            CostParams(**{name: bad})


def test_f_n_and_n_min_limits_may_be_any_finite_value():
    CostParams(f_n_limit=-1.0, n_min_limit=0.0)
