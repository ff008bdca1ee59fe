"""OCA: the paper's optimal-control planner (offline, tilting only), by direct transcription.

With the whole input known, choose the tray's tilt acceleration theta2'' on the control grid to
minimise the integral of the performance function L over the run (paper section 4.1.1,
docs/PHYSICS.md); y2 = z2 = 0.

Transcription. The decision variable is ``u_k = theta2''`` held over each control step
``[t_k, t_k + dt)``, on the control grid itself rather than a coarser knot grid: the optimum tilts
ahead of the vehicle with the inverted-pendulum time constant ``sqrt(dz / g)`` (about 70 ms for the
default object), which a grid of tens of ms would blur, and the control grid is exactly what the
platform limiter integrates (constant acceleration per step), so the plan that the optimiser scores
is, to rounding, the motion that is executed and scored.

Solver. The transcribed problem is badly conditioned in u (a change of u early in the run moves the
tilt for the rest of it), and plain L-BFGS-B crawls (thousands of iterations on the wave run). Since
the dynamics are linear, the Newton step is a time-varying LQ problem: it is solved exactly in O(N)
by a Riccati recursion (projected Gauss-Newton, :meth:`OcaPlanner._newton`, 10..20 iterations on the
default runs), then a short L-BFGS-B polish on the exact box ``|u| <= alpha_max`` follows. theta2 and theta2' follow from ``u`` by exact
double integration from rest (linear maps, applied as cumulative sums, their adjoints as reversed
cumulative sums):

    theta2'_k = dt sum_{j<k} u_j,    theta2_k = sum_{j<k} (theta2'_j dt + u_j dt^2 / 2).

The objective is ``J(u) = (1/T) sum_k L_k dt`` (the time-mean of L; scaling does not move the
optimum), plus an exact quadratic penalty on any excursion past ``(1 - limit_margin)`` of the tilt and
tilt-rate limits (zero inside, so inside the limits J is the integral of L and nothing else); the
box ``|u| <= alpha_max`` is a bound of L-BFGS-B. The gradient is analytic: L is a sum of pointwise
terms of ``(theta2_k, theta2'_k, u_k)`` (their derivatives in :meth:`TiltProblem.pointwise`), composed
with the linear maps above, so ``dJ/du = dl/du + A_rate^T dl/dtheta' + A_tilt^T dl/dtheta``.

Initial guess. The tilt that cancels f_t exactly satisfies ``dz (theta2'' + alpha1) = R sin(theta2 -
theta_g)`` (``theta_g`` the g-tilt ``-atan2(f_y', f_z')``, R the specific force's magnitude at the
pivot): an inverted pendulum. Linearised, its bounded solution is the two-sided (non-causal)
exponential smoothing of ``theta_g`` with the time constant ``sqrt(dz / R)``: the "tilt ahead". It is
computed by one tridiagonal solve and is already close to the optimum.

Integral and peak. The integral of L, not its maximum, is what this minimises (the paper's own
criticism of OCA). With the preview the default run has, the integral optimum's f_t is near zero
everywhere, so its peak is small as well. For inputs where an integral optimum leaves a peak, the
option ``lp_exponent = p > 1`` minimises ``mean(|mu|^p)^(1/p)``-like weighting instead: each L_k's
friction term ``c1 (f_t/f_n)^2`` becomes ``c1 ((f_t/f_n)^2)^(p/2) / mu_ref^(p-2)`` (p = 2 is the
integral of L itself, the default; larger p leans towards the min-max).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.linalg import solve_banded
from scipy.optimize import minimize

from ..cost import CostParams, performance
from ..model import ContactForces, ObjectParams, PlanarMotion, contact_from_tray_force
from ..platform import PlatformLimiter, PlatformLimits
from .base import Planner, PlannerError, VehicleInput, VehicleInputSeries

__all__ = ["OcaParams", "OcaPlanner", "TiltProblem", "OfflineTiltPlanner", "tilt_ahead_guess", "accelerations_for",
           "SolveProgress"]

_F_N_FLOOR = 1e-3  # the same floor as firmware_py.cost (f_t / f_n finite at lift-off)

SolveProgress = Callable[[str, int, int, int], None]
"""``progress(phase, iteration, max_iterations, evaluations)``: called by an offline solve after
each iteration of its current phase (e.g. "gauss-newton", "l-bfgs-b", "slsqp"); evaluations of
L along the run so far, all phases. The caller shows it; the solver holds no I/O and its result
does not depend on the callback."""


@dataclass(frozen=True)
class OcaParams:
    """Parameters of the OCA planner.

    Attributes:
        newton_max_iter: iteration limit of the Gauss-Newton solver (see :meth:`OcaPlanner._newton`).
        newton_tol: it stops when an iteration lowers the scaled objective by less than this.
        max_iter: iteration limit of the L-BFGS-B polish that follows (bounds handled exactly).
        gtol: L-BFGS-B projected-gradient tolerance on the scaled objective.
        objective_scale: the time-mean of L is divided by this before the solver sees it, so the
            solver's tolerances act on friction of the order sqrt(scale) (1e-6: mu ~ 1e-3).
        limit_margin: share of the tilt and tilt-rate limits kept free (the quadratic penalty
            starts at ``(1 - margin)`` of each limit; the platform limiter's braking rule then never
            has reason to act).
        penalty_weight: weight of that penalty (per rad^2 and (rad/s)^2, on the scaled objective).
        lp_exponent: exponent p of the friction term (2: the integral of L, the paper's OCA; larger
            values lean towards the peak; see the module docstring).
        mu_ref: the friction scale of the p != 2 option (makes the weight dimensionally right).
        smooth_abs: the optimiser sees L with each |x| smoothed over this width (see
            :meth:`TiltProblem.pointwise`; changes L by less than 1e-5 at the default, 0 = exact L).
        tracking_hz, tracking_zeta: the light PD correction towards the planned theta2, theta2'
            added at each step (only acts when the executed motion departs from the plan).
    """

    newton_max_iter: int = 60
    newton_tol: float = 1e-6
    max_iter: int = 50
    gtol: float = 1e-7
    objective_scale: float = 1e-6
    limit_margin: float = 0.02
    penalty_weight: float = 1e4
    lp_exponent: float = 2.0
    mu_ref: float = 0.01
    smooth_abs: float = 1e-3
    tracking_hz: float = 5.0
    tracking_zeta: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_iter", "newton_max_iter"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"planner.oca.{name} must be an integer >= 0, got {value!r}")
        if not (math.isfinite(self.newton_tol) and self.newton_tol >= 0.0):
            raise ValueError(f"planner.oca.newton_tol must be >= 0, got {self.newton_tol!r}")
        if not (math.isfinite(self.smooth_abs) and 0.0 <= self.smooth_abs <= 0.1):
            raise ValueError(f"planner.oca.smooth_abs must lie in [0, 0.1], got {self.smooth_abs!r}")
        for name in ("gtol", "objective_scale", "penalty_weight", "mu_ref", "tracking_hz", "tracking_zeta"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.oca.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.limit_margin) and 0.0 <= self.limit_margin < 0.5):
            raise ValueError(f"planner.oca.limit_margin must lie in [0, 0.5), got {self.limit_margin!r}")
        if not (math.isfinite(self.lp_exponent) and 2.0 <= self.lp_exponent <= 64.0):
            raise ValueError(f"planner.oca.lp_exponent must lie in [2, 64], got {self.lp_exponent!r}")


# --------------------------------------------------------------------------------------------------
# The tilt-only problem: L along a run as a function of the tilt plan, with analytic derivatives.
# --------------------------------------------------------------------------------------------------


def _abs(x: np.ndarray, eps: float):
    """|x| (eps = 0) or its smooth version sqrt(x^2 + eps^2) - eps, and the derivative."""
    if eps <= 0.0:
        return np.abs(x), np.sign(x)
    root = np.sqrt(x * x + eps * eps)
    return root - eps, x / root


def _excl_cumsum(x: np.ndarray) -> np.ndarray:
    """S x: y_k = sum_{j<k} x_j (along axis 0)."""
    y = np.zeros_like(x)
    np.cumsum(x[:-1], axis=0, out=y[1:])
    return y


def _excl_cumsum_t(x: np.ndarray) -> np.ndarray:
    """S^T x: y_j = sum_{k>j} x_k (along axis 0)."""
    y = np.zeros_like(x)
    y[:-1] = np.cumsum(x[:0:-1], axis=0)[::-1]
    return y


class TiltProblem:
    """L along a run for a tilting-only platform (y2 = z2 = 0), vectorised over the control grid.

    With y2 = z2 = 0 the vehicle form of the model (:func:`firmware_py.model.contact_vehicle`, inputs at
    the base centre) reduces to a closed form in ``theta = theta2``, ``w = theta2'``, ``u = theta2''``
    (c = cos theta, s = sin theta; tested against the full form):

        A = f_y - alpha1 h0,   B = f_z - omega1^2 h0          (specific force at the pivot)
        f_t = A c + B s - dz (u + alpha1)
        f_n = -A s + B c - dz (w + omega1)^2
        m_r = k2 (alpha1 + u) - dz f_t,    n_min = f_n / 2 - |m_r| / b
    """

    def __init__(self, series: VehicleInputSeries, dt_s: float, model: ObjectParams, cost: CostParams):
        f = np.asarray(series.f_vehicle, dtype=float)
        if f.ndim != 2 or f.shape[1] != 2 or f.shape[0] < 2:
            raise PlannerError(f"input series needs shape (N >= 2, 2) specific forces, got {f.shape}")
        self.n = f.shape[0]
        self.dt = float(dt_s)
        self.model, self.cost = model, cost
        self.omega = np.asarray(series.omega1_rad_s, dtype=float)
        self.alpha = np.asarray(series.alpha1_rad_s2, dtype=float)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(self.omega)) and np.all(np.isfinite(self.alpha))):
            raise PlannerError("input series holds non-finite values")
        self.f = f
        self.A = f[:, 0] - self.alpha * model.h0
        self.B = f[:, 1] - self.omega**2 * model.h0
        c = cost
        self._stroke_term = c.c13 * math.atan(c.c14 * (0.0 - c.stroke_limit))

    # ---- linear maps -------------------------------------------------------------------------
    def integrate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """theta2, theta2' at the start of every step, from rest, u held over each step (exact)."""
        dt = self.dt
        rate = dt * _excl_cumsum(u)
        theta = _excl_cumsum(rate * dt + u * (0.5 * dt * dt))
        return theta, rate

    def integrate_adjoint(self, g_theta: np.ndarray, g_rate: np.ndarray) -> np.ndarray:
        """Gradient with respect to u of ``g_theta . theta + g_rate . rate`` (the maps' transpose)."""
        dt = self.dt
        w = _excl_cumsum_t(g_theta)
        g_rate_total = g_rate + w * dt
        return w * (0.5 * dt * dt) + dt * _excl_cumsum_t(g_rate_total)

    # ---- pointwise model and cost ------------------------------------------------------------
    def contact(self, theta, rate, u) -> ContactForces:
        m = self.model
        c, s = np.cos(theta), np.sin(theta)
        f_t = self.A * c + self.B * s - m.dz * (u + self.alpha)
        f_n = -self.A * s + self.B * c - m.dz * (rate + self.omega) ** 2
        return contact_from_tray_force(f_t, f_n, self.alpha + u, m)

    def platform_motion(self, theta, rate, u) -> PlanarMotion:
        z = np.zeros((self.n, 3))
        q, qd, qdd = z.copy(), z.copy(), z.copy()
        q[:, 2], qd[:, 2], qdd[:, 2] = theta, rate, u
        return PlanarMotion(q, qd, qdd)

    def cost_values(self, theta, rate, u) -> np.ndarray:
        """L_k through the library's own :func:`firmware_py.cost.performance` (for reports and tests)."""
        return performance(self.contact(theta, rate, u), theta, rate, self.model.mu_s, self.cost)

    def pointwise(self, theta, rate, u, grad: bool = True, friction_exponent: float = 2.0, mu_ref: float = 1.0,
                  smooth: float = 0.0, gauss_newton: bool = False):
        """L_k and its partial derivatives dL_k/dtheta_k, dL_k/drate_k, dL_k/du_k (analytic).

        With ``gauss_newton`` it also returns ``(r_th, r_w, r_u, h_rr)``: the gradient of
        ``r = f_t / f_n`` and the (non-negative) curvature of L's friction terms in r, so that
        ``h_rr grad(r) grad(r)^T`` is the Gauss-Newton Hessian of the terms that dominate L.

        ``friction_exponent`` p replaces ``c1 r^2`` by ``c1 |r|^p / mu_ref^(p-2)`` (p = 2: L itself).
        ``smooth`` > 0 replaces each |x| inside L (of f_t/f_n, theta2, theta2', m_r) by the smooth
        ``sqrt(x^2 + e^2) - e`` with ``e = smooth`` times the quantity's scale (1, 1 rad, 1 rad/s,
        b * 1 m/s^2): L has a V-shaped kink at f_t = 0 (the c7 barrier's slope there is about 0.011,
        more than the c1 term's 2 |f_t/f_n| once |f_t/f_n| < 0.005), exactly where a good plan sits,
        and a quasi-Newton solver stalls on it. 0 gives L exactly.
        """
        m, cp = self.model, self.cost
        dz = m.dz
        c, s = np.cos(theta), np.sin(theta)
        A, B = self.A, self.B
        wr = rate + self.omega
        f_t = A * c + B * s - dz * (u + self.alpha)
        f_n = -A * s + B * c - dz * wr * wr
        m_r = m.k2 * (self.alpha + u) - dz * f_t
        abs_m, sgn_m = _abs(m_r, smooth * m.b)
        n_min = 0.5 * f_n - abs_m / m.b
        floor = f_n <= _F_N_FLOOR
        fns = np.where(floor, _F_N_FLOOR, f_n)
        r = f_t / fns
        ar, sgn_r = _abs(r, smooth)
        ath, sgn_th = _abs(theta, smooth)
        aw, sgn_w = _abs(rate, smooth)
        x3 = cp.c4 * (f_n - cp.f_n_limit)
        x5 = cp.c6 * (n_min - cp.n_min_limit)
        x7 = cp.c8 * (ar - m.mu_s)
        x9 = cp.c10 * (ath - cp.theta2_limit)
        x11 = cp.c12 * (aw - cp.theta2_rate_limit)
        p = float(friction_exponent)
        if p == 2.0:
            fric = cp.c1 * r * r
            dfric_dr = 2.0 * cp.c1 * r
        else:
            scale = cp.c1 / mu_ref ** (p - 2.0)
            fric = scale * ar**p
            dfric_dr = scale * p * ar ** (p - 1.0) * sgn_r
        L = (
            fric - cp.c2 * f_n - cp.c3 * np.arctan(x3) - cp.c5 * np.arctan(x5) + cp.c7 * np.arctan(x7)
            + cp.c9 * np.arctan(x9) + cp.c11 * np.arctan(x11) + self._stroke_term
        )
        if not grad:
            return L
        # partial derivatives of f_t, f_n (the rest follows by the chain rule)
        ft_th = -A * s + B * c          # = f_n + dz wr^2
        fn_th = -A * c - B * s          # = -(f_t + dz (u + alpha))
        fn_w = -2.0 * dz * wr
        ft_u = -dz
        sm = sgn_m / m.b
        # n_min = f_n / 2 - |m_r| / b,  m_r = k2 (alpha + u) - dz f_t
        nm_th = 0.5 * fn_th + sm * dz * ft_th
        nm_w = 0.5 * fn_w
        nm_u = -sm * (m.k2 - dz * ft_u)
        dfns = np.where(floor, 0.0, 1.0)
        inv = 1.0 / fns
        r_th = ft_th * inv - r * inv * dfns * fn_th
        r_w = -r * inv * dfns * fn_w
        r_u = ft_u * inv
        k3 = -cp.c3 * cp.c4 / (1.0 + x3 * x3)
        k5 = -cp.c5 * cp.c6 / (1.0 + x5 * x5)
        k7 = cp.c7 * cp.c8 / (1.0 + x7 * x7) * sgn_r
        dL_dr = dfric_dr + k7
        dL_dfn = -cp.c2 + k3
        g_th = dL_dr * r_th + dL_dfn * fn_th + k5 * nm_th + cp.c9 * cp.c10 / (1.0 + x9 * x9) * sgn_th
        g_w = dL_dr * r_w + dL_dfn * fn_w + k5 * nm_w + cp.c11 * cp.c12 / (1.0 + x11 * x11) * sgn_w
        g_u = dL_dr * r_u + k5 * nm_u
        if not gauss_newton:
            return L, g_th, g_w, g_u
        if p == 2.0:
            h_rr = np.full_like(r, 2.0 * cp.c1)
        else:
            h_rr = scale * p * (p - 1.0) * ar ** (p - 2.0)
        if smooth > 0.0:
            h_rr = h_rr + cp.c7 * cp.c8 / (1.0 + x7 * x7) * smooth**2 / (r * r + smooth**2) ** 1.5
        return L, g_th, g_w, g_u, (r_th, r_w, r_u, h_rr)

    def g_tilt(self) -> np.ndarray:
        """The ideal g-tilt at the pivot, -atan2(A, B) [rad] (f_t = 0 with theta2'' = 0)."""
        return -np.arctan2(self.A, self.B)


def tilt_ahead_guess(problem: TiltProblem, theta_max: float) -> np.ndarray:
    """theta2 that cancels f_t to first order: bounded solution of the linearised inverted pendulum.

    dz (theta'' + alpha1) = R (theta - theta_g), theta(0) = 0, theta(end) = theta_g(end), discretised
    by central differences and solved as one tridiagonal system. Clipped to +-theta_max.
    """
    dt, dz = problem.dt, problem.model.dz
    n = problem.n
    theta_g = np.clip(problem.g_tilt(), -theta_max, theta_max)
    if dz <= 0.0:
        return theta_g
    lam2 = np.hypot(problem.A, problem.B) / dz
    ab = np.zeros((3, n))
    ab[0, 1:] = 1.0 / dt**2
    ab[1, :] = -2.0 / dt**2 - lam2
    ab[2, :-1] = 1.0 / dt**2
    rhs = -lam2 * theta_g - problem.alpha
    # boundary rows: theta_0 = 0, theta_{n-1} = theta_g(end)
    ab[1, 0], ab[0, 1], rhs[0] = 1.0, 0.0, 0.0
    ab[1, -1], ab[2, -2], rhs[-1] = 1.0, 0.0, theta_g[-1]
    theta = solve_banded((1, 1), ab, rhs)
    return np.clip(theta, -theta_max, theta_max)


def accelerations_for(theta: np.ndarray, dt: float, a_max: float, tracking_hz: float = 8.0) -> np.ndarray:
    """Per-step accelerations (|u| <= a_max) whose exact integration from rest tracks ``theta``.

    A feed-forward of theta's second difference plus a critically damped PD (``tracking_hz``) on the
    integrated state, run forward: the result starts at rest and stays near ``theta`` even where
    ``theta`` itself does not start at rest or asks for more than ``a_max``.
    """
    n = theta.size
    ref_rate = np.gradient(theta, dt)
    ref_acc = np.gradient(ref_rate, dt)
    w = 2.0 * math.pi * tracking_hz
    kp, kd = w * w, 2.0 * w
    u = np.empty(n)
    q = qd = 0.0
    for k in range(n):
        a = ref_acc[k] + kp * (theta[k] - q) + kd * (ref_rate[k] - qd)
        a = min(max(a, -a_max), a_max)
        u[k] = a
        q += qd * dt + 0.5 * a * dt * dt
        qd += a * dt
    return u


# --------------------------------------------------------------------------------------------------
# Shared offline tilt planner: holds a plan, returns plan + PD at each step.
# --------------------------------------------------------------------------------------------------


class OfflineTiltPlanner(Planner):
    """Base of the offline tilt planners: ``prepare`` solves for a plan, ``step`` plays it back.

    At each step it returns the planned theta2'' plus a light PD correction towards the planned
    theta2, theta2' (zero when the executed motion follows the plan, as in ``aac simulate``).
    """

    online = False
    translates = False

    def __init__(self, model: ObjectParams, cost: CostParams, limits: PlatformLimits,
                 tracking_hz: float, tracking_zeta: float):
        self.model, self.cost, self.limits = model, cost, limits
        self.tracking_hz, self.tracking_zeta = tracking_hz, tracking_zeta
        self._plan = None
        self._diag: dict = {}
        self._progress: SolveProgress | None = None
        self.evaluations = 0

    def _report(self, phase: str, iteration: int, max_iterations: int) -> None:
        """Hand the solve's progress to the caller's callback, if any."""
        if self._progress is not None:
            self._progress(phase, iteration, max_iterations, self.evaluations)

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        self._plan = None
        self._diag = {}

    def prepare(self, series: VehicleInputSeries, progress: SolveProgress | None = None) -> None:
        """Solve for the plan; ``progress`` (optional, :data:`SolveProgress`) hears of each
        iteration."""
        if not hasattr(self, "dt_s"):
            raise PlannerError(f"planner {self.name!r}: call reset(dt_s) before prepare()")
        t = np.asarray(series.t_s, dtype=float)
        if t.size >= 2 and not np.allclose(np.diff(t), self.dt_s, rtol=1e-6, atol=1e-9):
            raise PlannerError(f"planner {self.name!r}: the input series must be sampled at the step "
                               f"dt_s = {self.dt_s} s")
        problem = TiltProblem(series, self.dt_s, self.model, self.cost)
        started = time.perf_counter()
        self._progress, self.evaluations = progress, 0
        try:
            u = self._solve(problem)
        finally:
            self._progress = None
        theta, rate = problem.integrate(u)
        contact = problem.contact(theta, rate, u)
        lo, hi = _limiter_bounds(self.limits, theta, rate, self.dt_s)
        tol = 1e-9 * max(1.0, self.limits.theta2_acc_max_rad_s2)
        self._diag.update({
            "solve_s": time.perf_counter() - started,
            "planned_mu_peak": float(np.max(contact.mu)),
            "planned_mu_rms": float(np.sqrt(np.mean(contact.mu**2))),
            "planned_L_mean": float(np.mean(problem.cost_values(theta, rate, u))),
            "planned_L_max": float(np.max(problem.cost_values(theta, rate, u))),
            "planned_theta2_peak": float(np.max(np.abs(theta))),
            "planned_rate_peak": float(np.max(np.abs(rate))),
            "planned_steps_outside_limiter": int(np.sum((u < lo - tol) | (u > hi + tol))),
        })
        self._plan = (t, theta, rate, u)

    def _solve(self, problem: TiltProblem) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def plan(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, theta2, theta2', theta2'') of the prepared plan."""
        if self._plan is None:
            raise PlannerError(f"offline planner {self.name!r} has no plan: call prepare(series) first")
        return self._plan

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        t, theta, rate, acc = self.plan()
        k = int(round((u.t_s - t[0]) / self.dt_s))
        if k < 0 or k >= t.size:  # outside the planned run: hold the plan's end at rest
            k = min(max(k, 0), t.size - 1)
            target, target_rate, feed = theta[k], 0.0, 0.0
        else:
            target, target_rate, feed = theta[k], rate[k], acc[k]
        w = 2.0 * math.pi * self.tracking_hz
        correction = w * w * (target - state.q[2]) + 2.0 * self.tracking_zeta * w * (target_rate - state.qd[2])
        return np.array([0.0, 0.0, feed + correction])

    def diagnostics(self) -> dict:
        return dict(self._diag)


def _limiter_bounds(limits: PlatformLimits, theta, rate, dt):
    """The platform limiter's admissible theta2'' interval along a planned motion (vectorised)."""
    limiter = PlatformLimiter(limits, None, translates=False)
    n = theta.size
    q = np.zeros((n, 3)); qd = np.zeros((n, 3))
    q[:, 2], qd[:, 2] = theta, rate
    lo, hi = limiter.bounds(q, qd, dt)
    return lo[:, 2], hi[:, 2]


class OcaPlanner(OfflineTiltPlanner):
    """Minimise the integral of L over theta2''(t) on the control grid (see the module docstring)."""

    name = "oca"

    def __init__(self, params: OcaParams = OcaParams(), model: ObjectParams = ObjectParams(),
                 cost: CostParams = CostParams(), limits: PlatformLimits = PlatformLimits()):
        super().__init__(model, cost, limits, params.tracking_hz, params.tracking_zeta)
        self.p = params

    def _terms(self, problem: TiltProblem, u: np.ndarray, gauss_newton: bool = False):
        """Scaled objective and its pointwise partials (theta, rate, u) at ``u``; optionally GN blocks."""
        p, lim = self.p, self.limits
        th_cap = lim.theta2_max_rad * (1.0 - p.limit_margin)
        w_cap = lim.theta2_rate_max_rad_s * (1.0 - p.limit_margin)
        scale = 1.0 / (problem.n * p.objective_scale)  # mean over the run, in units of objective_scale
        self.evaluations += 1
        theta, rate = problem.integrate(u)
        out = problem.pointwise(theta, rate, u, True, p.lp_exponent, p.mu_ref, p.smooth_abs, gauss_newton)
        L, g_th, g_w, g_u = out[:4]
        ex_th = np.maximum(np.abs(theta) - th_cap, 0.0)
        ex_w = np.maximum(np.abs(rate) - w_cap, 0.0)
        pw = p.penalty_weight
        value = float(np.sum(L) * scale + pw * (np.sum(ex_th**2) + np.sum(ex_w**2)))
        g_th = g_th * scale + 2.0 * pw * ex_th * np.sign(theta)
        g_w = g_w * scale + 2.0 * pw * ex_w * np.sign(rate)
        g_u = g_u * scale
        if not gauss_newton:
            return value, g_th, g_w, g_u
        r_th, r_w, r_u, h_rr = out[4]
        h = h_rr * scale
        blocks = (h * r_th * r_th + 2.0 * pw * (ex_th > 0.0), h * r_th * r_w, h * r_w * r_w + 2.0 * pw * (ex_w > 0.0),
                  h * r_th * r_u, h * r_w * r_u, h * r_u * r_u)
        return value, g_th, g_w, g_u, blocks

    def objective(self, problem: TiltProblem):
        """The scaled objective J(u) and its gradient dJ/du, as a function for scipy (tests use it).

        J = mean_k L_k(theta_k, theta2'_k, u_k) / objective_scale + penalty; the gradient is
        dl/du + A_rate^T dl/dtheta' + A_tilt^T dl/dtheta through :meth:`TiltProblem.integrate_adjoint`.
        """

        def fun(u: np.ndarray):
            value, g_th, g_w, g_u = self._terms(problem, np.asarray(u, dtype=float))
            return value, g_u + problem.integrate_adjoint(g_th, g_w)

        return fun

    def _solve(self, problem: TiltProblem) -> np.ndarray:
        lim, p = self.limits, self.p
        a_max = lim.theta2_acc_max_rad_s2
        guess = tilt_ahead_guess(problem, lim.theta2_max_rad * (1.0 - p.limit_margin))
        u = accelerations_for(guess, problem.dt, a_max)
        f_guess = self._terms(problem, u)[0]
        u, newton_info = self._newton(problem, u, a_max)
        x, f0, res = u, self._terms(problem, u)[0], None
        if p.max_iter > 0:
            x, f0, res = self._polish(problem, u, a_max)
        self._diag.update({**newton_info, "objective_at_guess": float(f_guess), "objective": float(f0),
                           "lbfgsb_iterations": int(res.nit) if res is not None else 0})
        return x

    def _polish(self, problem: TiltProblem, u: np.ndarray, a_max: float):
        """A few L-BFGS-B iterations on the exact box (keeps the Newton result if they fail)."""
        p = self.p
        fun = self.objective(problem)
        f0 = fun(u)[0]  # measured from the start point, so the solver's relative tolerance acts on changes

        def shifted(x):
            value, grad = fun(x)
            return value - f0, grad

        iterations = [0]

        def polished(_xk):
            iterations[0] += 1
            self._report("l-bfgs-b", iterations[0], p.max_iter)

        res = minimize(shifted, u, jac=True, method="L-BFGS-B", bounds=[(-a_max, a_max)] * problem.n,
                       options={"maxiter": p.max_iter, "maxfun": 2 * p.max_iter, "gtol": p.gtol,
                                "ftol": 1e-15, "maxcor": 20}, callback=polished)
        if not np.all(np.isfinite(res.x)):
            raise PlannerError(f"OCA solve failed: {res.message}")
        if res.fun <= 0.0:
            return np.clip(res.x, -a_max, a_max), float(res.fun + f0), res
        return u, f0, res

    def _newton(self, problem: TiltProblem, u: np.ndarray, a_max: float):
        """Projected Gauss-Newton on u: each step solves the LQ problem of the local model exactly.

        The dynamics (theta, theta2') are linear, so the Newton step of the transcribed problem is the
        solution of a time-varying LQ problem, found in O(N) by a Riccati recursion; the Gauss-Newton
        Hessian of the friction terms keeps every stage convex; a Levenberg term on u and a backtracking
        line search on the true objective (projected onto the box) make it globally convergent.
        """
        p = self.p
        dt = problem.dt
        value, g_th, g_w, g_u, blocks = self._terms(problem, u, True)
        lam = 1e-6 * float(np.median(blocks[5]) + 1e-30)
        iterations = 0
        for iterations in range(1, p.newton_max_iter + 1):
            du = _riccati_step(dt, blocks, g_th, g_w, g_u, lam)
            grad = g_u + problem.integrate_adjoint(g_th, g_w)
            slope = float(grad @ du)
            step, accepted = 1.0, False
            while step > 1e-6 and slope < 0.0:
                trial = np.clip(u + step * du, -a_max, a_max)
                trial_value = self._terms(problem, trial)[0]
                if trial_value <= value + 1e-4 * step * slope:
                    accepted = True
                    break
                step *= 0.5
            if not accepted:
                if lam > 1e12:
                    break
                lam *= 100.0
                continue
            decrease = value - trial_value
            u = trial
            value, g_th, g_w, g_u, blocks = self._terms(problem, u, True)
            self._report("gauss-newton", iterations, p.newton_max_iter)
            lam = max(lam / 10.0, 1e-12) if step == 1.0 else lam * 10.0
            if decrease < p.newton_tol:
                break
        return u, {"newton_iterations": iterations, "newton_objective": value}


def _riccati_step(dt: float, blocks, g_th, g_w, g_u, lam: float) -> np.ndarray:
    """Minimiser of sum_k 1/2 z_k^T H_k z_k + g_k^T z_k, z_k = (dtheta_k, drate_k, du_k), under
    (dtheta, drate)_{k+1} = F (dtheta, drate)_k + G du_k from (0, 0): backward Riccati, forward roll-out.

    ``blocks`` = (H_tt, H_tw, H_ww, H_tu, H_wu, H_uu) arrays over k; ``lam`` is added to H_uu.
    """
    h_tt, h_tw, h_ww, h_tu, h_wu, h_uu = (b.tolist() for b in blocks)
    gt, gw, gu = g_th.tolist(), g_w.tolist(), g_u.tolist()
    n = len(gu)
    g1, g2 = 0.5 * dt * dt, dt
    v11 = v12 = v22 = 0.0
    w1 = w2 = 0.0
    kx1 = [0.0] * n; kx2 = [0.0] * n; kf = [0.0] * n
    for k in range(n - 1, -1, -1):
        # F^T V F, G^T V F, G^T V G, F^T v, G^T v with F = [[1, dt], [0, 1]], G = (dt^2/2, dt)
        a11 = v11
        a12 = v11 * dt + v12
        a22 = v11 * dt * dt + 2.0 * v12 * dt + v22
        b1 = g1 * v11 + g2 * v12
        b2 = g1 * v12 + g2 * v22
        q11 = h_tt[k] + a11
        q12 = h_tw[k] + a12
        q22 = h_ww[k] + a22
        qu1 = h_tu[k] + b1
        qu2 = h_wu[k] + b1 * dt + b2
        quu = h_uu[k] + lam + b1 * g1 + b2 * g2
        qx1 = gt[k] + w1
        qx2 = gw[k] + w1 * dt + w2
        qu = gu[k] + g1 * w1 + g2 * w2
        inv = 1.0 / quu
        kx1[k] = -qu1 * inv
        kx2[k] = -qu2 * inv
        kf[k] = -qu * inv
        v11 = q11 - qu1 * qu1 * inv
        v12 = q12 - qu1 * qu2 * inv
        v22 = q22 - qu2 * qu2 * inv
        w1 = qx1 - qu1 * qu * inv
        w2 = qx2 - qu2 * qu * inv
    du = [0.0] * n
    x1 = x2 = 0.0
    for k in range(n):
        d = kf[k] + kx1[k] * x1 + kx2[k] * x2
        du[k] = d
        x1, x2 = x1 + dt * x2 + g1 * d, x2 + g2 * d
    return np.asarray(du)
