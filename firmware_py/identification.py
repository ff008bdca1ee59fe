"""Identification of a leg drive's closed position loop from its CSP targets and TPDO1 feedback.

Pure (no I/O, no clock): the excitation runner (``tools/identify.py``) records, per leg, the
SYNC times t_k [s], the target u_k [m] sent with each SYNC and the actual position y_k [m] that
the drive's TPDO1 reported for that SYNC (sampled at the SYNC, CiA 402 synchronous TPDO); this
module fits the model

    demand(t) = CSP interpolation of the targets: the target taken at SYNC t_k is reached
                linearly over one SYNC period (t_k - t_{k-1}), starting from the demand at t_k
    u(t)      = demand(t - delay_s)                                 (transport delay)
    x''       = wn^2 (u - x) - 2 zeta wn x',  wn = 2 pi bandwidth_hz  (second-order lag)

the same model as the emulated drive (``hil.drive_model``; saturations aside, which a small
excitation never reaches). The response is computed exactly for an input that is linear between
the points of a fine grid (first-order hold, ``grid_s`` = 0.5 ms; the emulator integrates RK4
at 1 ms), as a linear filter (scipy.signal.lfilter), so one simulation of a few seconds costs
well under a millisecond.

Fit: nonlinear least squares (scipy.optimize.least_squares, trust region with bounds) of
y_k - x(t_k) over (log bandwidth, log damping, delay), started from the best point of a coarse
grid. A fit is refused (:class:`FitError`, with the reason) when the data are bad (lengths,
non-finite values, times not increasing, too few samples, too little motion) or the fit is poor:
relative residual rms / motion rms above ``max_relative_residual``, a parameter on its search
bound, or the optimiser not converging.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import linalg, optimize, signal

__all__ = ["DriveFit", "FitError", "FitSettings", "csp_demand", "simulate_drive", "fit_drive"]


class FitError(ValueError):
    """The data cannot be fitted, or the fit is too poor to be trusted (the message says why)."""


@dataclass(frozen=True)
class FitSettings:
    """Search bounds and acceptance limits of :func:`fit_drive`.

    bandwidth_bounds_hz / damping_bounds / delay_bounds_s: the search box (a result within 1 %
        of the box's size of a bound is refused: the true value may lie outside).
    max_relative_residual: refuse a fit whose residual rms exceeds this share of the motion's
        rms (the measured position's deviation from its mean); 0.05 = 5 %.
    min_motion_m: refuse data whose measured motion (peak to peak) is below this [m].
    min_samples: fewest SYNC samples accepted.
    grid_s: step of the simulation grid [s].
    """

    bandwidth_bounds_hz: tuple[float, float] = (0.3, 30.0)
    damping_bounds: tuple[float, float] = (0.05, 3.0)
    delay_bounds_s: tuple[float, float] = (0.0, 0.1)
    max_relative_residual: float = 0.05
    min_motion_m: float = 2e-4
    min_samples: int = 50
    grid_s: float = 0.0005

    def __post_init__(self) -> None:
        for name in ("bandwidth_bounds_hz", "damping_bounds", "delay_bounds_s"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
                raise ValueError(f"FitSettings.{name} must be two finite numbers 0 <= lo < hi, "
                                 f"got {(lo, hi)!r}")
        if self.bandwidth_bounds_hz[0] <= 0.0 or self.damping_bounds[0] <= 0.0:
            raise ValueError("FitSettings: bandwidth and damping bounds must be > 0")
        for name in ("max_relative_residual", "min_motion_m", "grid_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"FitSettings.{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.min_samples, int) and self.min_samples >= 10):
            raise ValueError(f"FitSettings.min_samples must be an integer >= 10, got {self.min_samples!r}")


@dataclass(frozen=True)
class DriveFit:
    """A fitted drive model with its quality.

    bandwidth_hz, damping, delay_s: the model's parameters (see the module doc).
    residual_rms_m: rms of measured - modelled position [m]; relative_residual: that over the
        motion's rms. *_std: one-sigma uncertainties from the Jacobian at the optimum (white
        residuals assumed). n_samples: SYNC samples used.
    """

    bandwidth_hz: float
    damping: float
    delay_s: float
    residual_rms_m: float
    relative_residual: float
    bandwidth_std_hz: float
    damping_std: float
    delay_std_s: float
    n_samples: int

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _check_series(t_sync_s, targets_m, measured_m=None) -> tuple[np.ndarray, ...]:
    t = np.asarray(t_sync_s, dtype=float)
    u = np.asarray(targets_m, dtype=float)
    arrays = [("t_sync_s", t), ("targets_m", u)]
    if measured_m is not None:
        arrays.append(("measured_m", np.asarray(measured_m, dtype=float)))
    for name, a in arrays:
        if a.ndim != 1:
            raise FitError(f"{name} must be one-dimensional, got shape {a.shape}")
        if a.shape != t.shape:
            raise FitError(f"{name} has {a.size} values, t_sync_s has {t.size}")
        if not np.all(np.isfinite(a)):
            raise FitError(f"{name} has non-finite values (first at index "
                           f"{int(np.flatnonzero(~np.isfinite(a))[0])})")
    if t.size >= 2 and not np.all(np.diff(t) > 0.0):
        raise FitError(f"t_sync_s must be strictly increasing (index "
                       f"{int(np.flatnonzero(np.diff(t) <= 0.0)[0]) + 1} is not)")
    return tuple(a for _, a in arrays)


def csp_demand(t_sync_s, targets_m, x0_m: float, nominal_cycle_s: float | None = None):
    """Knots (times [s], values [m]) of the piecewise-linear CSP demand of a target series.

    Before the first SYNC the demand is ``x0_m``; the first target is reached over
    ``nominal_cycle_s`` (default: the first SYNC interval). A SYNC that comes before the
    previous interpolation ended starts from where the demand is (as ``hil.drive_model``)."""
    t, u = _check_series(t_sync_s, targets_m)
    if t.size == 0:
        raise FitError("no SYNC samples")
    cycle = float(nominal_cycle_s) if nominal_cycle_s is not None else \
        (float(t[1] - t[0]) if t.size > 1 else 0.005)
    dt = np.diff(t)
    if dt.size == 0 or np.all(dt[1:] >= dt[:-1] - 1e-12) and abs(cycle - dt[0]) < 1e-12 \
            and np.ptp(dt) < 1e-12 * max(1.0, float(t[-1])):
        # regular SYNCs (the usual case): every interpolation ends at the next SYNC
        times = np.concatenate(([t[0]], t + (dt[0] if dt.size else cycle)))
        return times, np.concatenate(([float(x0_m)], u))
    times = [float(t[0])]
    values = [float(x0_m)]
    previous = math.nan
    for tk, uk in zip(t.tolist(), u.tolist()):
        period = cycle if previous != previous else tk - previous
        # the demand at tk: the interpolation since the last SYNC, cut short if still running
        start = float(np.interp(tk, times, values))
        while times and times[-1] > tk:
            times.pop()
            values.pop()
        if times[-1] != tk:
            times.append(tk)
            values.append(start)
        times.append(tk + period)
        values.append(uk)
        previous = tk
    return np.array(times), np.array(values)


def _discrete_filter(bandwidth_hz: float, damping: float, h: float):
    """(b, a) of the exact first-order-hold discretisation of the lag at step h (x from u)."""
    wn = 2.0 * math.pi * bandwidth_hz
    a_c = np.array([[0.0, 1.0], [-wn * wn, -2.0 * damping * wn]])
    b_c = np.array([[0.0], [wn * wn]])
    # expm of [[A, B, 0], [0, 0, I], [0, 0, 0]] h gives Phi, Gamma1 (hold), Gamma2 (ramp)
    m = np.zeros((4, 4))
    m[:2, :2] = a_c * h
    m[:2, 2:3] = b_c * h
    m[2, 3] = 1.0
    e = linalg.expm(m)
    phi, g1, g2 = e[:2, :2], e[:2, 2:3], e[:2, 3:4]
    # z+ = Phi z + g1 u_n + g2 (u_{n+1} - u_n)  =>  z+ = Phi z + (g1 - g2) u_n + g2 u_{n+1}
    gamma_a, gamma_b = g1 - g2, g2
    # w = z - gamma_b u: w+ = Phi w + (Phi gamma_b + gamma_a) u_n,  x = C w + C gamma_b u
    b_w = (phi @ gamma_b + gamma_a)[:, 0]
    d = float(gamma_b[0, 0])
    # 2x2 transfer function C (zI - Phi)^-1 b_w + d, C = [1, 0]: adj(zI - Phi) row 0 is
    # (z - Phi11, Phi01)
    trace, det = phi[0, 0] + phi[1, 1], phi[0, 0] * phi[1, 1] - phi[0, 1] * phi[1, 0]
    den = np.array([1.0, -trace, det])
    num = d * den + np.array([0.0, b_w[0], -phi[1, 1] * b_w[0] + phi[0, 1] * b_w[1]])
    return num, den


def simulate_drive(t_sync_s, targets_m, x0_m: float, bandwidth_hz: float, damping: float,
                   delay_s: float, *, nominal_cycle_s: float | None = None,
                   grid_s: float = 0.0005) -> np.ndarray:
    """Positions [m] at the SYNC times of a drive at rest at ``x0_m`` taking ``targets_m``.

    The drive's model of the module doc, started at rest at the first SYNC time (the position
    reported with the first SYNC is x0)."""
    t, u = _check_series(t_sync_s, targets_m)
    knots = csp_demand(t, u, x0_m, nominal_cycle_s)
    return _simulate(t, knots, x0_m, bandwidth_hz, damping, delay_s, grid_s)


def _simulate(t: np.ndarray, knots, x0_m: float, bandwidth_hz: float, damping: float,
              delay_s: float, grid_s: float) -> np.ndarray:
    if not (bandwidth_hz > 0.0 and damping > 0.0 and delay_s >= 0.0):
        raise FitError(f"model parameters must be > 0 (delay >= 0), got bandwidth "
                       f"{bandwidth_hz!r}, damping {damping!r}, delay {delay_s!r}")
    knot_t, knot_u = knots
    n = int(math.ceil((t[-1] - t[0]) / grid_s)) + 1
    grid = t[0] + grid_s * np.arange(n)
    demand = np.interp(grid - delay_s, knot_t, knot_u) - x0_m
    b, a = _discrete_filter(bandwidth_hz, damping, grid_s)
    x = signal.lfilter(b, a, demand)
    return x0_m + np.interp(t, grid, x)


def fit_drive(t_sync_s, targets_m, measured_m, *, x0_m: float | None = None,
              settings: FitSettings | None = None,
              nominal_cycle_s: float | None = None) -> DriveFit:
    """Fit bandwidth, damping and delay to one leg's record (see the module doc).

    ``measured_m[k]`` is the position the drive reported for the SYNC at ``t_sync_s[k]``,
    ``targets_m[k]`` the target sent with that SYNC; ``x0_m``: the rest position before the
    first target (default: ``measured_m[0]``). Raises :class:`FitError` for bad data or a poor
    fit."""
    s = settings or FitSettings()
    t, u, y = _check_series(t_sync_s, targets_m, measured_m)
    if t.size < s.min_samples:
        raise FitError(f"{t.size} samples: at least {s.min_samples} are needed")
    motion = float(np.ptp(y))
    if motion < s.min_motion_m:
        raise FitError(f"the measured position moved {motion * 1e3:.3f} mm peak to peak: at least "
                       f"{s.min_motion_m * 1e3:.3f} mm are needed (is the drive enabled?)")
    x0 = float(y[0]) if x0_m is None else float(x0_m)
    motion_rms = float(np.sqrt(np.mean((y - np.mean(y)) ** 2)))
    lo = np.array([math.log(s.bandwidth_bounds_hz[0]), math.log(s.damping_bounds[0]),
                   s.delay_bounds_s[0]])
    hi = np.array([math.log(s.bandwidth_bounds_hz[1]), math.log(s.damping_bounds[1]),
                   s.delay_bounds_s[1]])

    knots = csp_demand(t, u, x0, nominal_cycle_s)

    def residual(p: np.ndarray) -> np.ndarray:
        x = _simulate(t, knots, x0, math.exp(p[0]), math.exp(p[1]), p[2], s.grid_s)
        return (x - y) / motion_rms

    starts = []
    for f in np.geomspace(max(s.bandwidth_bounds_hz[0], 0.5), min(s.bandwidth_bounds_hz[1], 15.0), 7):
        for z in (0.3, 0.6, 1.0, 1.6):
            for d in np.linspace(s.delay_bounds_s[0], min(s.delay_bounds_s[1], 0.04), 5):
                p = np.clip(np.array([math.log(f), math.log(z), d]), lo, hi)
                starts.append((float(np.sum(residual(p) ** 2)), p))
    starts.sort(key=lambda c: c[0])
    sol = None
    for _, p in starts[:3]:  # the best grid points, refined; the lowest cost wins
        trial = optimize.least_squares(residual, p, bounds=(lo, hi),
                                       x_scale=np.array([0.1, 0.1, 0.002]), diff_step=1e-6,
                                       xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
        if trial.status > 0 and (sol is None or trial.cost < sol.cost):
            sol = trial
    if sol is None:
        raise FitError("the fit did not converge from any start")
    if sol.status <= 0:
        raise FitError(f"the fit did not converge ({sol.message})")
    rel = float(np.sqrt(np.mean(sol.fun ** 2)))
    margin = 0.01 * (hi - lo)
    names = ("bandwidth", "damping", "delay")
    for i, name in enumerate(names):
        on_low = sol.x[i] - lo[i] < margin[i] and (i < 2 or lo[i] > 0.0)
        if on_low or hi[i] - sol.x[i] < margin[i]:
            value = math.exp(sol.x[i]) if i < 2 else sol.x[i]
            raise FitError(f"the fitted {name} {value:.4g} lies on its search bound "
                           f"(the drive may not be a second-order lag within the bounds)")
    if rel > s.max_relative_residual:
        raise FitError(f"poor fit: residual rms is {100 * rel:.1f} % of the motion (limit "
                       f"{100 * s.max_relative_residual:.1f} %): the drive does not follow a "
                       "second-order lag with delay, or the record is disturbed")
    # one-sigma uncertainties: (J^T J)^-1 sigma^2, J in the fitted coordinates
    jac = sol.jac
    dof = max(1, t.size - 3)
    sigma2 = float(np.sum(sol.fun ** 2)) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * sigma2
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        std = np.full(3, math.inf)
    f_hat, z_hat, d_hat = math.exp(sol.x[0]), math.exp(sol.x[1]), float(sol.x[2])
    return DriveFit(bandwidth_hz=f_hat, damping=z_hat, delay_s=d_hat,
                    residual_rms_m=rel * motion_rms, relative_residual=rel,
                    bandwidth_std_hz=f_hat * float(std[0]), damping_std=z_hat * float(std[1]),
                    delay_std_s=float(std[2]), n_samples=int(t.size))


def foh_matrices(bandwidth_hz: float, damping: float, h: float):
    """(Phi, gamma_a, gamma_b) of the lag's exact discretisation at step h for an input linear
    between the steps: z+ = Phi z + gamma_a u_n + gamma_b u_{n+1}, z = (x, x')."""
    wn = 2.0 * math.pi * bandwidth_hz
    m = np.zeros((4, 4))
    m[:2, :2] = np.array([[0.0, 1.0], [-wn * wn, -2.0 * damping * wn]]) * h
    m[1, 2] = wn * wn * h
    m[2, 3] = 1.0
    e = linalg.expm(m)
    phi, g1, g2 = e[:2, :2], e[:2, 2], e[:2, 3]
    return phi, g1 - g2, g2


class DrivePredictor:
    """The drive model run forward on the targets sent, one step per SYNC: where each leg
    would be at each SYNC if the drives were the model (the firmware's reference for its
    tracking-error correction). Plain floats, per leg (bandwidth_hz, damping, delay_s).

    :meth:`push` takes the targets sent with the SYNC at t_n and advances the prediction to
    t_n (the target latched at t_n only acts after t_n), so after it ``position`` is what the
    drives will report in their TPDO1 for that SYNC.
    """

    def __init__(self, models, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self._legs = []
        depth = 2
        for bandwidth, damping, delay in models:
            phi, ga, gb = foh_matrices(bandwidth, damping, self.dt_s)
            m = int(math.floor(delay / self.dt_s + 1e-12))
            frac = delay / self.dt_s - m
            depth = max(depth, m + 3)
            wn = 2.0 * math.pi * bandwidth
            self._legs.append((tuple(phi.ravel().tolist()), tuple(ga.tolist()), tuple(gb.tolist()),
                               m, frac, wn * wn, 2.0 * damping * wn))
        self._depth = depth
        self.n = len(self._legs)
        self.position = [0.0] * self.n
        self.velocity = [0.0] * self.n
        self.acceleration = [0.0] * self.n
        self._history: list[list[float]] = []
        self._u_last = [0.0] * self.n

    def without_correction(self, tau_s: float, kappa_s2: float) -> list[float]:
        """Where the model's legs would be [m] on the commands without a learnt correction
        ``tau u' + kappa u''`` (:class:`firmware_py.trajectory.LeadAdapter`), to first order:
        x - tau x' - kappa x'' (the second-order term (tau^2) x'' is left out: with a 20 ms lead
        on the test's 0.8 + 2.1 Hz motion it leaves a fifth of the lead's effect; the
        supervisor's figures were measured with this form). With the correction right, the
        drives report this."""
        return [x - tau_s * v - kappa_s2 * a
                for x, v, a in zip(self.position, self.velocity, self.acceleration)]

    def reset(self, positions) -> None:
        """At rest at ``positions`` [m] with every earlier target there."""
        p = [float(v) for v in positions]
        self.position = list(p)
        self.velocity = [0.0] * self.n
        self.acceleration = [0.0] * self.n
        self._history = [list(p) for _ in range(self._depth)]  # newest last
        self._u_last = list(p)

    def push(self, targets) -> None:
        """The targets [m] sent with this SYNC (see the class doc)."""
        hist = self._history
        hist.append([float(v) for v in targets])
        del hist[0]
        # demand(t_n) is the target of SYNC n-1 (hist[-2]); demand(t_n - d) interpolates
        # between the targets of SYNCs n-1-m and n-2-m
        for i, (phi, ga, gb, m, frac, _, _) in enumerate(self._legs):
            u_new = (1.0 - frac) * hist[-2 - m][i] + frac * hist[-3 - m][i]
            u_old = self._u_last[i]
            x, v = self.position[i], self.velocity[i]
            self.position[i] = phi[0] * x + phi[1] * v + ga[0] * u_old + gb[0] * u_new
            self.velocity[i] = phi[2] * x + phi[3] * v + ga[1] * u_old + gb[1] * u_new
            self._u_last[i] = u_new
        for i, leg in enumerate(self._legs):  # x'' of the model at the new state
            self.acceleration[i] = leg[5] * (self._u_last[i] - self.position[i]) - leg[6] * self.velocity[i]
