"""Pure model of the six linear-actuator drives in CSP mode (no bus, no clock).

Per leg (vectorised over legs), in the drive's own time t [s], lengths in m:

    demand(t)  = CSP interpolation of the targets taken at SYNC (piecewise linear, below)
    u(t)       = demand(t - transport_delay_s)                     (FIFO of timestamped targets)
    x''        = wn^2 (u - x) - 2 zeta wn x',  wn = 2 pi bandwidth_hz  (closed position loop)

with |x'| <= v_max_m_s, |x''| <= a_max_m_s2 and a hard end stop at [length_min_m, length_max_m]
(targets are first clamped into that stroke, like CiA 402 software position limits).

CSP interpolation: a target taken at SYNC time t_k is reached linearly over one SYNC period
(t_k - t_{k-1}, or `nominal_cycle_s` for the first one), starting from wherever the demand is
at t_k; after that the demand holds.

Integration, at fixed substeps of at most `substep_s` between the times `advance` is asked for:
``integrator = "exact"`` (default) steps the linear loop exactly (the matrix exponential of the
loop with the demand linear over the substep, which the CSP ramps are) while no saturation is
active at either end of the substep, and falls back to the RK4 step otherwise; ``"rk4"`` always
takes RK4 with the saturations inside the derivative. The two agree to ~1e-12 m (RK4's error at
wn h = 0.019); the exact step costs a fifth. The exposed `acceleration` is the model's x'' at the
current state (with the saturations), as the HIL plant needs it.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DriveModelParams", "DriveModel"]


def _clip(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """np.clip(a, lo, hi) for lo <= hi, the same values without np.clip's per-call overhead
    (several microseconds on six legs; the drive model clips a few times per substep)."""
    return np.minimum(np.maximum(a, lo), hi)


@dataclass(frozen=True)
class DriveModelParams:
    """Parameters of one linear-actuator drive (the same for every leg).

    bandwidth_hz: natural frequency of the closed position loop [Hz]; with damping 0.7 its
        -3 dB frequency is 1.01 x this (so "a 3 Hz drive").
    damping: 0.7 ~ 1/sqrt(2), the maximally flat (Butterworth) tuning a position loop is
        usually set to: no resonant peak, 4.6 % step overshoot, shortest settling.
    transport_delay_s: pure delay from taking the target to the loop acting on it (drive
        cycle, interpolation and current-loop latency) [s].
    v_max_m_s / a_max_m_s2: speed limit and the motor's force limit as an acceleration;
        a_max is above the setpoint generator's 8 m/s^2 so a planned trajectory never hits it.
    length_min_m / length_max_m: stroke (matches `GeometryParams` 0.27-0.52 m).
    following_error_limit_m: |demand - actual| above which the following-error flag is set
        (CiA 402 statusword bit 13 in CSP) [m].
    substep_s: longest integration substep [s] (1 kHz: wn * h = 0.019).
    nominal_cycle_s: interpolation period for the first target (before two SYNCs are seen).
    integrator: "exact" (the linear loop's exact step, RK4 where a limit is reached) or "rk4".
    leg_bandwidth_hz / leg_damping / leg_transport_delay_s: per-leg values (one per leg, in
        leg order) that replace bandwidth_hz / damping / transport_delay_s, for drives that
        differ from each other (``aac identify`` is tested against such a bank); empty (the
        default): every leg takes the common value. Legs that differ in bandwidth, damping or
        delay are integrated by RK4 (the exact step's coefficients are the same for all legs).
    """

    bandwidth_hz: float = 3.0
    damping: float = 0.7
    transport_delay_s: float = 0.004
    v_max_m_s: float = 0.5
    a_max_m_s2: float = 20.0
    length_min_m: float = 0.27
    length_max_m: float = 0.52
    following_error_limit_m: float = 0.05
    substep_s: float = 0.001
    nominal_cycle_s: float = 0.005
    integrator: str = "exact"
    leg_bandwidth_hz: tuple[float, ...] = ()
    leg_damping: tuple[float, ...] = ()
    leg_transport_delay_s: tuple[float, ...] = ()

    def validate(self) -> "DriveModelParams":
        if self.integrator not in ("exact", "rk4"):
            raise ValueError(f"DriveModelParams.integrator must be 'exact' or 'rk4', got {self.integrator!r}")
        for name in ("bandwidth_hz", "damping", "v_max_m_s", "a_max_m_s2", "length_min_m",
                     "length_max_m", "following_error_limit_m", "substep_s", "nominal_cycle_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not math.isnan(value) and value > 0):
                raise ValueError(f"DriveModelParams.{name} must be > 0, got {value!r}")
        d = self.transport_delay_s
        if not (isinstance(d, (int, float)) and math.isfinite(d) and d >= 0):
            raise ValueError(f"DriveModelParams.transport_delay_s must be finite and >= 0, got {d!r}")
        if self.length_max_m <= self.length_min_m:
            raise ValueError(f"DriveModelParams.length_max_m ({self.length_max_m!r}) must exceed "
                             f"length_min_m ({self.length_min_m!r})")
        for name, low in (("leg_bandwidth_hz", 0.0), ("leg_damping", 0.0),
                          ("leg_transport_delay_s", None)):
            for value in getattr(self, name):
                ok = isinstance(value, (int, float)) and math.isfinite(value) and \
                    (value >= 0.0 if low is None else value > low)
                if not ok:
                    raise ValueError(f"DriveModelParams.{name} values must be finite and "
                                     f"{'>= 0' if low is None else '> 0'}, got {value!r}")
        return self

    @property
    def omega_n_rad_s(self) -> float:
        return 2.0 * math.pi * self.bandwidth_hz

    def per_leg(self, n_legs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(bandwidth_hz, damping, transport_delay_s) per leg, arrays (n_legs,); a per-leg
        tuple must have n_legs values (ValueError naming it otherwise)."""
        out = []
        for name, common in (("leg_bandwidth_hz", self.bandwidth_hz), ("leg_damping", self.damping),
                             ("leg_transport_delay_s", self.transport_delay_s)):
            values = getattr(self, name)
            if values and len(values) != n_legs:
                raise ValueError(f"DriveModelParams.{name} needs {n_legs} values (one per leg), "
                                 f"got {len(values)}")
            out.append(np.array(values, dtype=float) if values else np.full(n_legs, float(common)))
        return out[0], out[1], out[2]


def _finite_time(name: str, t) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"{name} must be finite, got {t!r}")
    return t


class DriveModel:
    """The six drives (or `n_legs`): targets in with `set_target`, time moved with `advance`."""

    def __init__(self, params: DriveModelParams | None = None, n_legs: int = 6) -> None:
        self.params = (params or DriveModelParams()).validate()
        if not (isinstance(n_legs, int) and n_legs >= 1):
            raise ValueError(f"n_legs must be an int >= 1, got {n_legs!r}")
        self.n_legs = n_legs
        p = self.params
        bandwidth, damping, delay = p.per_leg(n_legs)
        if p.leg_bandwidth_hz or p.leg_damping:  # arrays broadcast in _derivative
            wn = 2.0 * math.pi * bandwidth
            self._wn2 = wn ** 2
            self._two_zeta_wn = 2.0 * damping * wn
        else:
            self._wn2 = p.omega_n_rad_s ** 2
            self._two_zeta_wn = 2.0 * p.damping * p.omega_n_rad_s
        # distinct per-leg delays: the demand is evaluated once per leg (see _u)
        self._leg_delays = delay if p.leg_transport_delay_s and np.ptp(delay) > 0.0 else None
        self._delay_s = float(delay.max())
        # the exact step needs one (wn, zeta, delay) for every leg
        self._exact_allowed = (p.integrator == "exact" and np.ptp(bandwidth) == 0.0
                               and np.ptp(damping) == 0.0 and self._leg_delays is None)
        if self._exact_allowed:
            wn = 2.0 * math.pi * float(bandwidth[0])
            self._wn2, self._two_zeta_wn = wn ** 2, 2.0 * float(damping[0]) * wn
        # per leg, plain floats (the saturation check runs on lists)
        self._wn2_legs = np.broadcast_to(self._wn2, (n_legs,)).tolist()
        self._two_zeta_wn_legs = np.broadcast_to(self._two_zeta_wn, (n_legs,)).tolist()
        self._initialised = False
        self._exact_steps: dict[float, tuple] = {}

    # -------------------------------------------------------------- inputs
    def _lengths(self, name: str, value) -> np.ndarray:
        a = np.asarray(value, dtype=float)
        if a.shape != (self.n_legs,):
            raise ValueError(f"{name} must have shape ({self.n_legs},), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite, got {a.tolist()}")
        return a

    def _lengths_list(self, name: str, value) -> list:
        """:meth:`_lengths` as a list of plain floats (the same checks)."""
        if value.__class__ is np.ndarray and value.shape == (self.n_legs,) and value.dtype == float:
            out = value.tolist()
        elif value.__class__ is list and len(value) == self.n_legs:
            out = [float(v) for v in value]
        else:
            out = None
        if out is not None and all(map(math.isfinite, out)):
            return out
        return self._lengths(name, value).tolist()

    def reset(self, lengths, t: float = 0.0) -> None:
        """Drives at rest at `lengths` [m] (clamped into the stroke) at time `t` [s]."""
        p = self.params
        x = _clip(self._lengths("lengths", lengths), p.length_min_m, p.length_max_m)
        self._t = _finite_time("t", t)
        self._x = x.copy()
        self._v = np.zeros(self.n_legs)
        self._knot_times: list[float] = [self._t]
        self._knot_values: list[list] = [x.tolist()]  # per knot, plain floats per leg
        self._t_last_sync = math.nan
        self._initialised = True
        self._a = np.array(self._derivative_lists(self._x.tolist(), self._v.tolist(),
                                                  self._u_list(self._t)))

    def set_target(self, t: float, target_lengths) -> None:
        """Take a CSP target [m] at SYNC time `t` [s] (non-decreasing between calls)."""
        self._require_initialised()
        t = _finite_time("t", t)
        p = self.params
        target = self._lengths_list("target_lengths", target_lengths)
        lo, hi = p.length_min_m, p.length_max_m
        target = [hi if x > hi else (lo if x < lo else x) for x in target]  # _clip, per leg
        if not math.isnan(self._t_last_sync) and t < self._t_last_sync:
            raise ValueError(f"set_target time {t!r} is before the previous SYNC "
                             f"{self._t_last_sync!r}: time went backwards")
        period = p.nominal_cycle_s if math.isnan(self._t_last_sync) else t - self._t_last_sync
        start = self._demand_list(t)
        # drop any interpolation not yet finished (a SYNC earlier than the last period)
        keep = bisect.bisect_right(self._knot_times, t)
        del self._knot_times[keep:], self._knot_values[keep:]
        self._knot_times.append(t)
        self._knot_values.append(start)
        if period > 0.0:
            self._knot_times.append(t + period)
            self._knot_values.append(target)
        else:  # two targets at one instant: the later one replaces the earlier
            self._knot_values[-1] = target
        self._t_last_sync = t

    # ------------------------------------------------------------- the model
    def _demand(self, t: float) -> np.ndarray:
        """CSP demand position at drive time t (before the transport delay) [m]."""
        return np.array(self._demand_list(t))

    def _demand_list(self, t: float) -> list:
        """:meth:`_demand` as a list of plain floats: v0 + (v1 - v0) * frac per leg."""
        times = self._knot_times
        i = bisect.bisect_right(times, t)
        if i == 0:
            return self._knot_values[0][:]
        if i == len(times):
            return self._knot_values[-1][:]
        t0, t1 = times[i - 1], times[i]
        frac = (t - t0) / (t1 - t0)
        return [a + (b - a) * frac for a, b in zip(self._knot_values[i - 1], self._knot_values[i])]

    def _u(self, t: float) -> np.ndarray:
        delays = self._leg_delays
        if delays is None:
            return self._demand(t - self._delay_s)
        return np.array([self._demand(t - d)[i] for i, d in enumerate(delays.tolist())])

    def _u_list(self, t: float) -> list:
        """:meth:`_u` as a list of plain floats."""
        if self._leg_delays is None:
            return self._demand_list(t - self._delay_s)
        return self._u(t).tolist()

    def _derivative(self, x: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        p = self.params
        a = self._wn2 * (u - x) - self._two_zeta_wn * v
        a = _clip(a, -p.a_max_m_s2, p.a_max_m_s2)
        a = np.where(((v >= p.v_max_m_s) & (a > 0.0)) | ((v <= -p.v_max_m_s) & (a < 0.0)), 0.0, a)
        a = np.where(((x >= p.length_max_m) & (a > 0.0)) | ((x <= p.length_min_m) & (a < 0.0)),
                     0.0, a)
        return a

    def _derivative_lists(self, xs: list, vs: list, us: list) -> list:
        """:meth:`_derivative` on plain-float lists per leg (the same operations per leg)."""
        p = self.params
        a_max, v_max = p.a_max_m_s2, p.v_max_m_s
        x_max, x_min = p.length_max_m, p.length_min_m
        out = []
        for x, v, u, wn2, two_zeta_wn in zip(xs, vs, us, self._wn2_legs, self._two_zeta_wn_legs):
            a = wn2 * (u - x) - two_zeta_wn * v
            a = -a_max if a < -a_max else (a_max if a > a_max else a)  # a is finite here
            if (v >= v_max and a > 0.0) or (v <= -v_max and a < 0.0) \
                    or (x >= x_max and a > 0.0) or (x <= x_min and a < 0.0):
                a = 0.0
            out.append(a)
        return out

    def _saturate(self, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        v = _clip(v, -p.v_max_m_s, p.v_max_m_s)
        at_max, at_min = x >= p.length_max_m, x <= p.length_min_m
        x = _clip(x, p.length_min_m, p.length_max_m)
        v = np.where((at_max & (v > 0.0)) | (at_min & (v < 0.0)), 0.0, v)  # end stop
        return x, v

    def advance(self, t_to: float) -> None:
        """Integrate the drives from the current time to `t_to` [s] (>= current time)."""
        self._require_initialised()
        t_to = _finite_time("t_to", t_to)
        if t_to < self._t:
            raise ValueError(f"advance({t_to!r}) is before the model time {self._t!r}")
        span = t_to - self._t
        if span == 0.0:
            return
        n = max(1, math.ceil(span / self.params.substep_s - 1e-9))
        h = span / n
        t0 = self._t
        p = self.params
        exact = self._exact_step(h) if self._exact_allowed else None
        # The exact path runs on lists of plain floats (six legs: Python floats beat numpy's
        # per-call overhead), the RK4 path on arrays; element by element the operations are the
        # same, so both give the bits the all-array form gave.
        xs, vs = self._x.tolist(), self._v.tolist()
        u1 = self._u_list(t0)
        start_free = self._unsaturated_lists(xs, vs, u1)
        # The knots of the delayed demand inside the span (a wider net than _exact_substep's
        # margins): a substep none of them cuts is one exact piece (_exact_substep's own test).
        delay, times = self._delay_s, self._knot_times
        direct = exact is not None and self._leg_delays is None
        inner = times[bisect.bisect_right(times, t0 - delay + 0.5e-12):
                      bisect.bisect_left(times, t0 + (n - 1) * h + h - delay - 0.5e-12)] \
            if direct else ()
        demand, free = self._demand_list, self._unsaturated_lists
        for k in range(n):
            t = t0 + k * h
            if direct and start_free and not any(
                    t - delay + 1e-12 < knot < t + h - delay - 1e-12 for knot in inner):
                # the common case, as below without the detours
                u0, u1 = u1, demand(t + h - delay)
                step = self._apply_if_free(exact, xs, vs, u0, u1, h)
                if step is not None:
                    xs, vs = step
                    continue
            else:
                u0, u1 = u1, self._u_list(t + h)
                if exact is not None and start_free:
                    xn, vn = self._exact_substep(xs, vs, t, h, u0, u1, exact)
                    if free(xn, vn, u1):
                        xs, vs = xn, vn
                        continue
            x, v = np.array(xs), np.array(vs)
            um = self._u(t + h / 2)
            a1 = self._derivative(x, v, np.array(u0))
            x2, v2 = x + h / 2 * v, v + h / 2 * a1
            a2 = self._derivative(x2, v2, um)
            x3, v3 = x + h / 2 * v2, v + h / 2 * a2
            a3 = self._derivative(x3, v3, um)
            x4, v4 = x + h * v3, v + h * a3
            a4 = self._derivative(x4, v4, np.array(u1))
            x = x + h / 6 * (v + 2 * v2 + 2 * v3 + v4)
            v = v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            x, v = self._saturate(x, v)
            xs, vs = x.tolist(), v.tolist()
            start_free = self._unsaturated_lists(xs, vs, u1)
        self._x, self._v, self._t = np.array(xs), np.array(vs), t_to
        self._a = np.array(self._derivative_lists(xs, vs, self._u_list(t_to)))
        self._prune()

    def _unsaturated_lists(self, xs: list, vs: list, us: list) -> bool:
        """No limit acts at this state (plain-float lists, one entry per leg): every leg inside
        the stroke, below v_max and a_max."""
        p = self.params
        a_max, v_max = p.a_max_m_s2, p.v_max_m_s
        for x, v, u, wn2, two_zeta_wn in zip(xs, vs, us, self._wn2_legs, self._two_zeta_wn_legs):
            a = wn2 * (u - x) - two_zeta_wn * v
            if not (-v_max < v < v_max and -a_max < a < a_max):
                return False
        return max(xs) < p.length_max_m and min(xs) > p.length_min_m

    def _exact_substep(self, xs: list, vs: list, t: float, h: float, u0: list, u1: list,
                       coefficients) -> tuple[list, list]:
        """The exact step over [t, t + h] (plain-float lists per leg); split where the delayed
        demand has a knot inside (an advance off the SYNC grid), so that the demand is linear
        over every piece."""
        delay = self._delay_s
        times = self._knot_times
        lo = bisect.bisect_right(times, t - delay + 1e-12)
        hi = bisect.bisect_left(times, t + h - delay - 1e-12)
        cuts = [times[i] + delay - t for i in range(lo, hi)]
        if not cuts:
            return self._apply(coefficients, xs, vs, u0, u1, h)
        edges = [0.0] + cuts + [h]
        ua = u0
        for a, b in zip(edges, edges[1:]):
            if b - a <= 0.0:
                continue
            ub = u1 if b == h else self._u_list(t + b)
            xs, vs = self._apply(self._exact_step(b - a), xs, vs, ua, ub, b - a)
            ua = ub
        return xs, vs

    def _apply_if_free(self, c, xs: list, vs: list, u0: list, u1: list, length: float):
        """:meth:`_apply` then :meth:`_unsaturated_lists` at its end, in one pass per leg: the
        new (x, v) lists, or None when a limit acts there (the same operations, the same bits)."""
        f00, f01, f10, f11, g0x, g0v, g1x, g1v = c
        p = self.params
        a_max, v_max, x_max, x_min = p.a_max_m_s2, p.v_max_m_s, p.length_max_m, p.length_min_m
        x_out, v_out = [], []
        for x, v, ua, ub, wn2, two_zeta_wn in zip(xs, vs, u0, u1, self._wn2_legs,
                                                 self._two_zeta_wn_legs):
            slope = (ub - ua) / length
            xn = f00 * x + f01 * v + g0x * ua + g1x * slope
            vn = f10 * x + f11 * v + g0v * ua + g1v * slope
            a = wn2 * (ub - xn) - two_zeta_wn * vn
            if not (-v_max < vn < v_max and -a_max < a < a_max and x_min < xn < x_max):
                return None
            x_out.append(xn)
            v_out.append(vn)
        return x_out, v_out

    @staticmethod
    def _apply(c, xs: list, vs: list, u0: list, u1: list, length: float) -> tuple[list, list]:
        """(x, v) after the exact step ``c`` of ``length`` [s] with the demand going linearly from
        u0 to u1 (per leg, plain floats)."""
        f00, f01, f10, f11, g0x, g0v, g1x, g1v = c
        slopes = [(ub - ua) / length for ua, ub in zip(u0, u1)]
        return ([f00 * x + f01 * v + g0x * ua + g1x * slope
                 for x, v, ua, slope in zip(xs, vs, u0, slopes)],
                [f10 * x + f11 * v + g0v * ua + g1v * slope
                 for x, v, ua, slope in zip(xs, vs, u0, slopes)])

    def _exact_step(self, h: float) -> tuple:
        """Coefficients of the exact step of length h of x'' = wn^2 (u - x) - 2 zeta wn x' with
        u(tau) = u0 + slope tau: (x, v)(h) = F (x, v)(0) + G0 u0 + G1 slope."""
        cached = self._exact_steps.get(h)
        if cached is None:
            from scipy.linalg import expm

            m = np.zeros((4, 4))
            m[0, 1] = 1.0
            m[1, 0], m[1, 1], m[1, 2] = -self._wn2, -self._two_zeta_wn, self._wn2
            m[2, 3] = 1.0
            e = expm(m * h)
            cached = (e[0, 0], e[0, 1], e[1, 0], e[1, 1], e[0, 2], e[1, 2], e[0, 3], e[1, 3])
            if len(self._exact_steps) > 256:  # split pieces have arbitrary lengths
                self._exact_steps.clear()
            self._exact_steps[h] = cached
        return cached

    def _prune(self) -> None:
        """Forget knots the delayed demand can no longer reach."""
        horizon = self._t - self._delay_s
        i = bisect.bisect_right(self._knot_times, horizon) - 1
        if i > 0:
            del self._knot_times[:i], self._knot_values[:i]

    def _require_initialised(self) -> None:
        if not self._initialised:
            raise RuntimeError("DriveModel has no state: call reset(lengths) first")

    # ------------------------------------------------------------- outputs
    @property
    def t(self) -> float:
        """Model time [s]."""
        return self._t

    @property
    def position(self) -> np.ndarray:
        """Actual leg lengths [m], (n_legs,)."""
        return self._x.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Leg velocities [m/s]."""
        return self._v.copy()

    @property
    def acceleration(self) -> np.ndarray:
        """Leg accelerations [m/s^2] from the dynamics at the current state."""
        return self._a.copy()

    @property
    def demand_position(self) -> np.ndarray:
        """Interpolated demand the loop is acting on now (after the delay) [m]."""
        return self._u(self._t)

    @property
    def following_error_m(self) -> np.ndarray:
        """demand_position - position [m]."""
        return self._u(self._t) - self._x

    @property
    def following_error(self) -> np.ndarray:
        """Per-leg flag: |following error| > following_error_limit_m."""
        return np.abs(self.following_error_m) > self.params.following_error_limit_m

    @property
    def at_stroke_limit(self) -> np.ndarray:
        """Per-leg flag: on an end stop."""
        p = self.params
        return (self._x <= p.length_min_m) | (self._x >= p.length_max_m)
