"""GMA: the paper's global min-max planner (offline, tilting only).

theta2(t) is a finite sum of basis functions over the run's window [t_0, t_end] (T_w its length,
tau = (t - t_0) / T_w), and the coefficients minimise the MAXIMUM of L over the run (paper section
4.1.1, docs/PHYSICS.md), not its integral; y2 = z2 = 0.

- ``basis = "sine"``: sin(k pi tau), k = 1..K (theta2(t_0) = 0 built in);
- ``basis = "poly"``: Chebyshev polynomials T_j(2 tau - 1), j = 0..K (well conditioned on the
  window, unlike monomials).

Start at rest: theta2(t_0) = theta2'(t_0) = 0 are linear equalities in the coefficients; they are
built into the basis by working in the null space of those rows (orthonormal, so the conditioning
of the basis is kept). The planned motion is what the limiter will execute: the rate is the basis's
derivative on the control grid, the per-step acceleration is its forward difference, theta2 follows
by exact double integration from rest (so the optimiser scores exactly the executed rows).

Min-max by the epigraph form, solved by SLSQP with analytic Jacobians:

    min s   s.t.  s - L_k(a) / sigma >= 0                          (every step k)
                  (1 - margin) limit -+ theta2_k(a), -+ theta2'_k(a) >= 0, alpha_max -+ theta2''_k(a) >= 0

(sigma scales L so that the solver's tolerances act on friction of order 1e-3.) The start point is the
least-squares fit of the basis to the tilt-ahead reference of :func:`.oca.tilt_ahead_guess`, and
dL_k/da = dL_k/dtheta Theta_k + dL_k/dtheta' W_k + dL_k/du U_k with the basis matrices Theta, W, U.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev
from scipy.linalg import null_space
from scipy.optimize import minimize

from ..cost import CostParams
from ..model import ObjectParams
from ..platform import PlatformLimits
from .base import PlannerError
from .oca import OfflineTiltPlanner, TiltProblem, tilt_ahead_guess

__all__ = ["GmaParams", "GmaPlanner", "BASES"]

BASES = ("sine", "poly")


@dataclass(frozen=True)
class GmaParams:
    """Parameters of the GMA planners (shared by both bases).

    Attributes:
        n_sine: number of sine terms K (highest frequency K / (2 T_w): 1.7 Hz over the default 9 s
            horizontal run). Measured on horizontal, K = 30, 60, 90 all give mu_peak ~0.023: past
            that level the maximum of L is set by its other terms (-c2 f_n differs by ~8e-4 between
            rest and the pulse, more than mu^2 = 4e-4), so the min-max of L stops pushing mu down,
            and 30 solves in ~2 s against ~20 s for 90.
        poly_degree: degree of the Chebyshev expansion (30: horizontal 0.027, wave 0.027 in ~3-5 s;
            60 gains little for ~10-30x the time).
        max_iter: SLSQP iteration limit.
        ftol: SLSQP tolerance on the scaled objective (sigma units).
        sigma: scale of L for the solver (1e-4: 0.01 of friction is one unit of mu^2 / 1e-4).
        limit_margin: share of the tilt and tilt-rate limits kept free.
        smooth_abs: width of the smoothed |x| inside L (see :meth:`.oca.TiltProblem.pointwise`).
        tracking_hz, tracking_zeta: PD correction towards the plan at each step.
    """

    n_sine: int = 30
    poly_degree: int = 30
    max_iter: int = 200
    ftol: float = 1e-8
    sigma: float = 1e-4
    limit_margin: float = 0.02
    smooth_abs: float = 1e-3
    tracking_hz: float = 5.0
    tracking_zeta: float = 1.0

    def __post_init__(self) -> None:
        for name in ("n_sine", "poly_degree", "max_iter"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 2):
                raise ValueError(f"planner.gma.{name} must be an integer >= 2, got {value!r}")
        for name in ("ftol", "sigma", "tracking_hz", "tracking_zeta"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.gma.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.limit_margin) and 0.0 <= self.limit_margin < 0.5):
            raise ValueError(f"planner.gma.limit_margin must lie in [0, 0.5), got {self.limit_margin!r}")
        if not (math.isfinite(self.smooth_abs) and 0.0 <= self.smooth_abs <= 0.1):
            raise ValueError(f"planner.gma.smooth_abs must lie in [0, 0.1], got {self.smooth_abs!r}")


def basis_values(basis: str, t: np.ndarray, t0: float, t_w: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """theta-basis Phi (len(t), m) and its time derivative at times ``t``."""
    tau = (np.asarray(t, dtype=float) - t0) / t_w
    if basis == "sine":
        k = np.arange(1, order + 1) * math.pi
        return np.sin(np.outer(tau, k)), np.cos(np.outer(tau, k)) * (k / t_w)
    if basis == "poly":
        x = 2.0 * tau - 1.0
        phi = chebyshev.chebvander(x, order)
        eye = np.eye(order + 1)
        dphi = np.stack([chebyshev.chebval(x, chebyshev.chebder(eye[j])) for j in range(order + 1)], -1)
        return phi, dphi * (2.0 / t_w)
    raise PlannerError(f"unknown GMA basis {basis!r}: choose one of {', '.join(BASES)}")


class GmaPlanner(OfflineTiltPlanner):
    """Min-max of L over a sine or Chebyshev expansion of theta2(t) (see the module docstring)."""

    def __init__(self, params: GmaParams = GmaParams(), model: ObjectParams = ObjectParams(),
                 cost: CostParams = CostParams(), limits: PlatformLimits = PlatformLimits(), basis: str = "sine"):
        if basis not in BASES:
            raise PlannerError(f"unknown GMA basis {basis!r}: choose one of {', '.join(BASES)}")
        super().__init__(model, cost, limits, params.tracking_hz, params.tracking_zeta)
        self.p = params
        self.basis = basis
        self.name = f"gma-{basis}"

    def basis_matrices(self, problem: TiltProblem, t_s: np.ndarray):
        """Theta, W, U (N, m): tilt, rate and per-step acceleration per unit reduced coefficient."""
        dt, n = problem.dt, problem.n
        t0, t_w = float(t_s[0]), float(t_s[-1] - t_s[0])
        order = self.p.n_sine if self.basis == "sine" else self.p.poly_degree
        t_ext = t0 + dt * np.arange(n + 1)
        phi, dphi = basis_values(self.basis, t_ext[:1], t0, t_w, order)
        rest = np.vstack([phi, dphi])
        rest = rest[np.any(np.abs(rest) > 1e-12, axis=1)]
        reduce = null_space(rest)  # coefficients a = reduce @ b satisfy the rest conditions exactly
        _, dphi_all = basis_values(self.basis, t_ext, t0, t_w, order)
        rates = dphi_all @ reduce
        rates -= rates[0]  # exactly zero at the start (the null space holds it to rounding)
        U = np.diff(rates, axis=0) / dt
        theta, W = problem.integrate(U)
        return theta, W, U

    def _solve(self, problem: TiltProblem) -> np.ndarray:
        p, lim = self.p, self.limits
        t_s = self._series_t
        Th, W, U = self.basis_matrices(problem, t_s)
        m = Th.shape[1]
        th_cap = lim.theta2_max_rad * (1.0 - p.limit_margin)
        w_cap = lim.theta2_rate_max_rad_s * (1.0 - p.limit_margin)
        a_max = lim.theta2_acc_max_rad_s2
        guess = tilt_ahead_guess(problem, th_cap)
        b0 = np.linalg.lstsq(Th, guess, rcond=None)[0]
        sig = p.sigma

        def cost_of(b, grad=False):
            self.evaluations += 1
            theta, rate, u = Th @ b, W @ b, U @ b
            return problem.pointwise(theta, rate, u, grad, smooth=p.smooth_abs)

        L0 = cost_of(b0) / sig
        offset = float(np.median(L0))  # L's near-constant barrier floor, so s stays O(1)
        x0 = np.concatenate([b0, [float(np.max(L0)) - offset + 1e-6]])

        def epi(x):
            return x[-1] - (cost_of(x[:-1]) / sig - offset)

        def epi_jac(x):
            _, g_th, g_w, g_u = cost_of(x[:-1], True)
            jb = -(g_th[:, None] * Th + g_w[:, None] * W + g_u[:, None] * U) / sig
            return np.hstack([jb, np.ones((jb.shape[0], 1))])

        lin = np.vstack([Th, W, U])
        cap = np.concatenate([np.full(len(Th), th_cap), np.full(len(W), w_cap), np.full(len(U), a_max)])
        lin_jac = np.hstack([np.vstack([-lin, lin]), np.zeros((2 * lin.shape[0], 1))])
        constraints = [
            {"type": "ineq", "fun": epi, "jac": epi_jac},
            {"type": "ineq", "fun": lambda x: np.concatenate([cap - lin @ x[:-1], cap + lin @ x[:-1]]),
             "jac": lambda x: lin_jac},
        ]
        grad_s = np.zeros(m + 1)
        grad_s[-1] = 1.0
        iterations = [0]

        def iterated(_xk):
            iterations[0] += 1
            self._report("slsqp", iterations[0], p.max_iter)

        res = minimize(lambda x: x[-1], x0, jac=lambda x: grad_s, method="SLSQP", constraints=constraints,
                       options={"maxiter": p.max_iter, "ftol": p.ftol}, callback=iterated)
        if not np.all(np.isfinite(res.x)):
            raise PlannerError(f"GMA solve failed: {res.message}")
        b = res.x[:-1]
        u = U @ b
        theta, rate = Th @ b, W @ b
        feasible = (np.all(np.abs(theta) <= th_cap + 1e-9) and np.all(np.abs(rate) <= w_cap + 1e-9)
                    and np.all(np.abs(u) <= a_max + 1e-9))
        if not feasible:  # SLSQP stopped outside: fall back to the best feasible point it started from
            u = np.clip(U @ b0, -a_max, a_max)
        self._diag.update({"iterations": int(res.nit), "converged": bool(res.success), "message": str(res.message),
                           "coefficients": int(m), "basis": self.basis, "feasible": bool(feasible),
                           "start_L_max": float(np.max(L0) * sig)})
        return u

    def prepare(self, series, progress=None) -> None:
        self._series_t = np.asarray(series.t_s, dtype=float)
        super().prepare(series, progress)
