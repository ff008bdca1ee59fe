"""Leg-space setpoints: a jerk-limited online generator (Ruckig) and a drive-lag compensator.

`SetpointGenerator` runs Ruckig in its online mode: one `update` per control cycle from the
generator's own last setpoint (p, v, a) towards the current target state. The target carries
the desired leg velocity and acceleration (from the planner via the kinematics Jacobian), so
Ruckig arrives *on* the moving target instead of stopping at each sample of it; with a smooth
target the lag is below one cycle. Every target is made valid before Ruckig sees it:

- positions are clipped into [length_min_m, length_max_m];
- accelerations into +-a_max and velocities into +-(v_max - a^2/(2 j_max)), so the target
  state's velocity stays within +-v_max before and after it (Ruckig's target-state validity);
- the velocity towards a stroke end is limited to what can still stop before that end under
  a_max, j_max (and an acceleration towards the end is dropped when it would not stop).

Every new state is checked to be able to brake within v_max and the stroke; if not (Ruckig
extrapolates past a reached target with the target's acceleration when a target with v, a != 0
is held still), that cycle is re-planned to rest at the target (`unsafe_output_count`). A failed
time-synchronised solve is retried once unsynchronised (`unsynchronised_retry_count`).
A Ruckig error (result < 0, or an exception) is never passed on: the legs whose target the state
already sits on to below the drives' resolution (``RESOLUTION_M``; Ruckig's profile degenerates
there: a tray held at home, the legs micrometres off) start on their targets and the solve is
repeated (`degenerate_count`); otherwise the generator brakes to rest within the jerk limit with a
velocity-interface Ruckig (hold position, v = a = 0, as a last resort) and counts it in
`error_count`.

`LagCompensator` inverts the drive's closed position loop, modelled as the second-order lag
x'' = wn^2 (u - x) - 2 zeta wn x' (see `hil.drive_model`): feeding u = x + 2 zeta/wn x' +
x''/wn^2 makes the drive follow x(t) exactly (up to saturation). The drive's transport delay
is not inverted here: the caller plans for the time the command will act (estimator
`estimate_at(t + delay)`), i.e. passes a reference already predicted ahead by the delay;
`transport_delay_s > 0` adds a Taylor lead by that delay inside `command` as a convenience.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import (ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError,
                    Synchronization)

from .checks import is_finite_real
from .filters import bilinear2, highpass2, lowpass2

__all__ = ["LegLimits", "LegSetpoint", "SetpointGenerator", "LagCompensator", "DriveEqualizer",
           "BandLimitedInverse", "LeadAdapter"]

# targets are shrunk by this factor of the limit so rounding never lands on the boundary
_LIMIT_SAFETY = 0.999


def _check_positive(owner: str, name: str, value) -> None:
    if not (is_finite_real(value) and value > 0):
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class LegLimits:
    """Limits of each linear actuator's *setpoints* (the same for all legs), SI units.

    Defaults describe a fast ball-screw actuator of 0.25 m stroke (matching the default
    `GeometryParams` legs 0.27-0.52 m): 0.5 m/s, 20 m/s^2 (~2 g, the drive model's own
    saturation), 20000 m/s^3. These bound the target stream sent to the drives, not the legs'
    motion (the drives' closed loop filters it): the inverse of the drives' 3 Hz lag leads the
    reference by 2 zeta / w_n ~ 74 ms of velocity, so the command carries the reference's
    derivatives amplified, and each change of the planner's (piecewise constant) acceleration
    steps the command's rate. The jerk limit lets the setpoint's acceleration reach a_max within
    a fifth of a cycle: it keeps the stream continuous inside a cycle without reshaping the
    command across cycles. With 1000 m/s^3 Ruckig turned each such step into a time-optimal
    excursion away from the command (up to 8 mm and 190 mm/s, median 0.17 mm; HIL turn, seed 3)
    and mu_peak was 0.048 instead of 0.026 (turn) and 0.035 instead of 0.026 (horizontal),
    HIL seeds 3-6 (docs/DRIVES.md, "The setpoints' jerk limit"); with 8 m/s^2 and 200 m/s^3
    Ruckig could not follow the lead at an onset at all.
    """

    v_max_m_s: float = 0.5
    a_max_m_s2: float = 20.0
    j_max_m_s3: float = 20000.0
    length_min_m: float = 0.27
    length_max_m: float = 0.52

    def validate(self) -> "LegLimits":
        for name in ("v_max_m_s", "a_max_m_s2", "j_max_m_s3", "length_min_m", "length_max_m"):
            _check_positive("LegLimits", name, getattr(self, name))
        if self.length_max_m <= self.length_min_m:
            raise ValueError(f"LegLimits.length_max_m ({self.length_max_m!r}) must exceed "
                             f"length_min_m ({self.length_min_m!r})")
        return self


@dataclass(frozen=True, eq=False)
class LegSetpoint:
    """One cycle's leg setpoint, arrays (n_legs,) in m, m/s, m/s^2.

    `result` is Ruckig's result for this cycle (`Result.Working`/`Finished`, or the error that
    triggered the fallback); `fallback_used` tells the setpoint came from the safe brake;
    `target_clamped` tells some target component was changed to be valid.
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    result: Result
    fallback_used: bool = False
    target_clamped: bool = False


def _float_list(name: str, value, n: int) -> list:
    """``_vector(name, value, n).tolist()``, without numpy for a list or tuple of n floats."""
    if value.__class__ is list or value.__class__ is tuple:
        if len(value) == n:
            out = [float(v) for v in value]
            total = sum(out)
            if total - total == 0.0:  # no nan, no inf (else: let _vector name the problem)
                return out
    elif value.__class__ is np.ndarray and value.shape == (n,) and value.dtype == np.float64:
        out = value.tolist()
        total = sum(out)
        if total - total == 0.0:
            return out
    return _vector(name, value, n).tolist()


def _vector(name: str, value, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


class SetpointGenerator:
    """Jerk-limited leg setpoints, one `step` per control cycle of `dt_s` seconds."""

    def __init__(self, limits: LegLimits | None = None, dt_s: float = 0.005, n_legs: int = 6):
        self.limits = (limits or LegLimits()).validate()
        _check_positive("SetpointGenerator", "dt_s", dt_s)
        if not (isinstance(n_legs, int) and n_legs >= 1):
            raise ValueError(f"SetpointGenerator.n_legs must be an int >= 1, got {n_legs!r}")
        self.dt_s = float(dt_s)
        self.n_legs = n_legs
        lim = self.limits
        self._v_lim = lim.v_max_m_s * _LIMIT_SAFETY
        # an acceleration whose ramp to 0 alone would exceed v_max cannot be a target
        self._a_lim = min(lim.a_max_m_s2, math.sqrt(2.0 * lim.j_max_m_s3 * lim.v_max_m_s)) \
            * _LIMIT_SAFETY
        self._otg = Ruckig(n_legs, self.dt_s)
        self._input = InputParameter(n_legs)
        self._output = OutputParameter(n_legs)
        self._brake_otg = Ruckig(n_legs, self.dt_s)
        self._brake_input = InputParameter(n_legs)
        self._brake_output = OutputParameter(n_legs)
        self._brake_input.control_interface = ControlInterface.Velocity
        self._brake_input.target_velocity = [0.0] * n_legs
        self._brake_input.target_acceleration = [0.0] * n_legs
        for inp in (self._input, self._brake_input):
            inp.max_velocity = [lim.v_max_m_s] * n_legs
            inp.max_acceleration = [lim.a_max_m_s2] * n_legs
            inp.max_jerk = [lim.j_max_m_s3] * n_legs
        self._zeros = np.zeros(n_legs)
        self._zero_list = [0.0] * n_legs
        self.error_count = 0
        self.clamp_count = 0
        self.unsafe_output_count = 0
        self.degenerate_count = 0
        self.unsynchronised_retry_count = 0
        self._position = None
        self._velocity = self._zeros.copy()
        self._acceleration = self._zeros.copy()

    # ------------------------------------------------------------- state
    def reset(self, lengths, velocities=None, accelerations=None) -> None:
        """Start from the measured leg state (m, m/s, m/s^2); velocities/accelerations default 0."""
        n = self.n_legs
        self._position = _vector("lengths", lengths, n).copy()
        self._velocity = (self._zeros.copy() if velocities is None
                          else _vector("velocities", velocities, n).copy())
        self._acceleration = (self._zeros.copy() if accelerations is None
                              else _vector("accelerations", accelerations, n).copy())

    @property
    def is_initialised(self) -> bool:
        return self._position is not None

    @property
    def position(self) -> np.ndarray:
        self._require_initialised()
        return self._position.copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._velocity.copy()

    @property
    def acceleration(self) -> np.ndarray:
        return self._acceleration.copy()

    def _require_initialised(self) -> None:
        if self._position is None:
            raise RuntimeError("SetpointGenerator has no state: call reset(lengths) first")

    # ---------------------------------------------------------- clamping
    def _stoppable_speed(self, room: float) -> float:
        """Largest speed (a = 0) that can brake to rest within `room` [m] under a_max, j_max.

        Uses d(v) = v^2/(2a) + v a/(2j), exact for v >= a^2/j and an overestimate below.
        """
        a, j = self.limits.a_max_m_s2, self.limits.j_max_m_s3
        room = max(room, 0.0)
        return 0.5 * (-a * a / j + math.sqrt((a * a / j) ** 2 + 8.0 * a * room)) * _LIMIT_SAFETY

    def _stop_distance(self, speed: float, accel: float) -> float:
        """Conservative distance to rest moving at speed >= 0 with accel >= 0 in that direction."""
        a, j = self.limits.a_max_m_s2, self.limits.j_max_m_s3
        t1 = accel / j
        v_eff = speed + accel * accel / (2.0 * j)
        return (speed * t1 + accel * t1 * t1 / 2.0
                + v_eff * v_eff / (2.0 * a) + v_eff * a / (2.0 * j))

    def clamp_targets(self, position, velocity, acceleration) -> tuple[list, list, list]:
        """Make a target state valid for Ruckig (see module doc); returns three lists.

        A per-leg scalar loop: with six legs it is several times faster than numpy
        (``_stop_distance`` and ``_stoppable_speed`` inlined).
        """
        lim = self.limits
        lo, hi = lim.length_min_m, lim.length_max_m
        a_max, j_max = lim.a_max_m_s2, lim.j_max_m_s3
        j2, a2 = 2.0 * j_max, 2.0 * a_max
        a2_j = a_max * a_max / j_max
        a2_j_sq, eight_a = a2_j ** 2, 8.0 * a_max
        safety = _LIMIT_SAFETY
        sqrt = math.sqrt
        a_lim, v_lim = self._a_lim, self._v_lim
        ps, vs, accs = [], [], []
        for p, v, a in zip(position, velocity, acceleration):
            if p < lo or p > hi:  # outside the stroke: rest at the end instead
                ps.append(lo if p < lo else hi)
                vs.append(0.0)
                accs.append(0.0)
                continue
            a = -a_lim if a < -a_lim else a_lim if a > a_lim else a
            v_cap = v_lim - a * a / j2
            v = -v_cap if v < -v_cap else v_cap if v > v_cap else v
            # a pass-through state needs room on both sides: to stop after it (direction of
            # v) and to have come from before it (against v); either way the speed is |v|
            # and only the acceleration pointing at that end adds to the distance.
            speed = abs(v)
            room_up, room_down = hi - p, p - lo
            acc = a if a > 0.0 else 0.0  # _stop_distance(speed, max(a, 0))
            t1 = acc / j_max
            v_eff = speed + acc * acc / j2
            if (speed * t1 + acc * t1 * t1 / 2.0 + v_eff * v_eff / a2 + v_eff * a_max / j2
                    > room_up * safety):
                a = min(a, 0.0)
                room = room_up if room_up > 0.0 else 0.0  # _stoppable_speed(room_up)
                speed = min(speed, 0.5 * (-a2_j + sqrt(a2_j_sq + eight_a * room)) * safety)
            acc = -a if a < 0.0 else 0.0  # _stop_distance(speed, max(-a, 0))
            t1 = acc / j_max
            v_eff = speed + acc * acc / j2
            if (speed * t1 + acc * t1 * t1 / 2.0 + v_eff * v_eff / a2 + v_eff * a_max / j2
                    > room_down * safety):
                a = max(a, 0.0)
                room = room_down if room_down > 0.0 else 0.0
                speed = min(speed, 0.5 * (-a2_j + sqrt(a2_j_sq + eight_a * room)) * safety)
            v = math.copysign(speed, v)
            ps.append(p)
            vs.append(v)
            accs.append(a)
        return ps, vs, accs

    # -------------------------------------------------------------- steps
    def step(self, target_lengths, target_velocities=None, target_accelerations=None) -> LegSetpoint:
        """One cycle towards the target leg state (m, m/s, m/s^2; vel/acc default 0)."""
        if self._position is None:
            self._require_initialised()
        n = self.n_legs
        p_list = _float_list("target_lengths", target_lengths, n)
        v_list = self._zero_list if target_velocities is None else \
            _float_list("target_velocities", target_velocities, n)
        a_list = self._zero_list if target_accelerations is None else \
            _float_list("target_accelerations", target_accelerations, n)
        p_t, v_t, a_t = self.clamp_targets(p_list, v_list, a_list)
        clamped = p_t != p_list or v_t != v_list or a_t != a_list
        if clamped:
            self.clamp_count += 1
        inp, out = self._input, self._output
        inp.current_position = self._position.tolist()
        inp.current_velocity = self._velocity.tolist()
        inp.current_acceleration = self._acceleration.tolist()
        inp.target_position = p_t
        inp.target_velocity = v_t
        inp.target_acceleration = a_t
        result = self._update(inp, out)
        if int(result) >= 0 and not self._is_safe(out):
            # e.g. Ruckig extrapolating past a reached target with the target's acceleration
            # (a target held still although it has v, a != 0): come to rest at it instead.
            self.unsafe_output_count += 1
            inp.target_velocity = inp.target_acceleration = [0.0] * n
            result = self._update(inp, out)
        if int(result) < 0:
            # Ruckig's time-optimal profile degenerates on a leg whose target it already sits on
            # to below the drives' resolution (e.g. 10 nm behind a state moving forward at the
            # target's own tiny v and a: "error in step 1"), and one such leg fails the whole
            # solve. Those legs start on their targets; the others are solved again.
            snapped = self._snap_within_resolution(inp, p_t, v_t, a_t)
            if snapped == n:
                self.degenerate_count += 1
                return self._take(p_t, v_t, a_t, Result.Working, fallback=False, clamped=clamped)
            if snapped:
                result = self._update(inp, out)
                if int(result) >= 0 and self._is_safe(out):
                    self.degenerate_count += 1
                    return self._accept(out, result, fallback=False, clamped=clamped)
                result = Result.Error if int(result) >= 0 else result
            self.error_count += 1
            return self._brake(result, clamped)
        return self._accept(out, result, fallback=False, clamped=clamped)

    #: a leg whose target state is within this [m] of its current one over a cycle (|dp| + |dv|
    #: dt + |da| dt^2 / 2) starts on its target when Ruckig fails: below the drives' position
    #: resolution (1 um)
    RESOLUTION_M = 1e-6

    def _snap_within_resolution(self, inp: InputParameter, p_t: list, v_t: list, a_t: list) -> int:
        """Set ``inp``'s current state of each leg within ``RESOLUTION_M`` of its target to the
        target; returns how many legs that was."""
        dt, half_dt2, tol = self.dt_s, 0.5 * self.dt_s * self.dt_s, self.RESOLUTION_M
        cur_p, cur_v, cur_a = self._position.tolist(), self._velocity.tolist(), self._acceleration.tolist()
        snapped = 0
        for i, (p, v, a) in enumerate(zip(p_t, v_t, a_t)):
            if abs(p - cur_p[i]) + abs(v - cur_v[i]) * dt + abs(a - cur_a[i]) * half_dt2 <= tol:
                cur_p[i], cur_v[i], cur_a[i] = p, v, a
                snapped += 1
        if 0 < snapped < len(p_t):
            inp.current_position, inp.current_velocity, inp.current_acceleration = cur_p, cur_v, cur_a
        return snapped

    def _update(self, inp: InputParameter, out: OutputParameter):
        """Ruckig update; on a failed time-synchronised solve retry once with each leg on its
        own time-optimal profile (Synchronization.No; rare numerical misses)."""
        try:
            result = self._otg.update(inp, out)
        except RuckigError:
            result = Result.Error
        if int(result) < 0:
            self.unsynchronised_retry_count += 1
            inp.synchronization = Synchronization.No
            try:
                result = self._otg.update(inp, out)
            except RuckigError:
                result = Result.Error
            finally:
                inp.synchronization = Synchronization.Time
        return result

    def _is_safe(self, out: OutputParameter) -> bool:
        """Can the new state still brake to rest within v_max and the stroke?"""
        lim = self.limits
        lo, hi, j2 = lim.length_min_m, lim.length_max_m, 2.0 * lim.j_max_m_s3
        lo_tol, hi_tol = lo - 1e-9, hi + 1e-9
        v_tol = lim.v_max_m_s * (1.0 + 1e-9)
        a_max, j_max, a2 = lim.a_max_m_s2, lim.j_max_m_s3, 2.0 * lim.a_max_m_s2
        for p, v, a in zip(out.new_position, out.new_velocity, out.new_acceleration):
            if not (lo_tol <= p <= hi_tol):
                return False
            if abs(v) + (a * a / j2 if a * v > 0.0 else 0.0) > v_tol:
                return False
            if v == 0.0:
                continue
            # _stop_distance(|v|, acceleration towards the end it moves to, >= 0)
            speed, acc = (v, a) if v > 0.0 else (-v, -a)
            if acc < 0.0:
                acc = 0.0
            t1 = acc / j_max
            v_eff = speed + acc * acc / j2
            stop = speed * t1 + acc * t1 * t1 / 2.0 + v_eff * v_eff / a2 + v_eff * a_max / j2
            if stop > ((hi - p) if v > 0.0 else (p - lo)) + 1e-9:
                return False
        return True

    def ramp_to(self, target_lengths) -> LegSetpoint:
        """One cycle of a safe ramp to rest at `target_lengths` (target v = a = 0)."""
        return self.step(target_lengths, self._zeros, self._zeros)

    def brake_step(self) -> LegSetpoint:
        """One cycle of braking to rest within the jerk limit, wherever that ends."""
        self._require_initialised()
        return self._brake(Result.Working, clamped=False, count_as_fallback=False)

    def _brake(self, result, clamped: bool, count_as_fallback: bool = True) -> LegSetpoint:
        inp, out = self._brake_input, self._brake_output
        inp.current_position = self._position.tolist()
        inp.current_velocity = self._velocity.tolist()
        inp.current_acceleration = self._acceleration.tolist()
        try:
            brake_result = self._brake_otg.update(inp, out)
        except RuckigError:
            brake_result = Result.Error
        if int(brake_result) < 0:  # last resort: hold where we are
            self._velocity = self._zeros.copy()
            self._acceleration = self._zeros.copy()
            return self._setpoint(brake_result, count_as_fallback, clamped)
        return self._accept(out, brake_result if not count_as_fallback else result,
                            fallback=count_as_fallback, clamped=clamped)

    def _accept(self, out: OutputParameter, result, fallback: bool, clamped: bool) -> LegSetpoint:
        return self._take(out.new_position, out.new_velocity, out.new_acceleration, result,
                          fallback, clamped)

    def _take(self, position, velocity, acceleration, result, fallback: bool,
              clamped: bool) -> LegSetpoint:
        """The new state (sequences per leg [m, m/s, m/s^2]) becomes the generator's and the
        setpoint."""
        self._position = np.array(position)
        self._velocity = np.array(velocity)
        self._acceleration = np.array(acceleration)
        return self._setpoint(result, fallback, clamped)

    def _setpoint(self, result, fallback: bool, clamped: bool) -> LegSetpoint:
        return LegSetpoint(self._position.copy(), self._velocity.copy(), self._acceleration.copy(),
                           result, fallback, clamped)


class LagCompensator:
    """Position command that makes a second-order-lag drive follow a reference.

    Drive model (closed position loop): x'' = wn^2 (u - x) - 2 zeta wn x', wn = 2 pi
    bandwidth_hz (for zeta = 0.7 the -3 dB frequency is 1.01 wn). Its inverse:

        u = x_ref + (2 zeta / wn) x_ref' + x_ref'' / wn^2

    With `transport_delay_s = 0` (default) the caller passes a reference already predicted
    for the time the command acts (the recommended way: the estimator extrapolates the vehicle
    motion). With `transport_delay_s = tau > 0`, the reference is first led by tau with a
    Taylor step (x + tau x' + tau^2/2 x'' [+ tau^3/6 jerk]), which needs `jerk` to lead x''.
    The command is not clipped to the stroke: clip it (the drive clamps it anyway).
    """

    def __init__(self, bandwidth_hz: float = 3.0, damping: float = 0.7,
                 transport_delay_s: float = 0.0) -> None:
        _check_positive("LagCompensator", "bandwidth_hz", bandwidth_hz)
        _check_positive("LagCompensator", "damping", damping)
        if not (math.isfinite(transport_delay_s) and transport_delay_s >= 0.0):
            raise ValueError(f"LagCompensator.transport_delay_s must be finite and >= 0, "
                             f"got {transport_delay_s!r}")
        self.bandwidth_hz = float(bandwidth_hz)
        self.damping = float(damping)
        self.transport_delay_s = float(transport_delay_s)
        self.omega_n_rad_s = 2.0 * math.pi * self.bandwidth_hz
        self._k_velocity = 2.0 * self.damping / self.omega_n_rad_s
        self._k_acceleration = 1.0 / self.omega_n_rad_s ** 2

    def feedforward_gains(self, invert_lag: bool = True) -> tuple[float, float]:
        """(k_v [s], k_a [s^2]) with command = x + k_v x' + k_a x'' equal to :meth:`command`
        without jerk: the Taylor lead by tau then the lag inverse (``invert_lag=False``: the
        lead alone)."""
        tau = self.transport_delay_s
        k_v = self._k_velocity if invert_lag else 0.0
        k_a = self._k_acceleration if invert_lag else 0.0
        return k_v + tau, k_a + k_v * tau + 0.5 * tau * tau

    def jerk_gain(self, invert_lag: bool = True) -> float:
        """k_j [s^3]: the jerk's term of the Taylor lead by tau through the lag inverse,
        tau^3 / 6 + k_v tau^2 / 2 + k_a tau (``invert_lag=False``: tau^3 / 6)."""
        tau = self.transport_delay_s
        k_v = self._k_velocity if invert_lag else 0.0
        k_a = self._k_acceleration if invert_lag else 0.0
        return tau ** 3 / 6.0 + k_v * tau * tau / 2.0 + k_a * tau

    def command(self, position, velocity, acceleration, jerk=None) -> np.ndarray:
        """Position command [m] for reference position/velocity/acceleration (same shapes)."""
        x = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        a = np.asarray(acceleration, dtype=float)
        if not (x.shape == v.shape == a.shape):
            raise ValueError(f"position, velocity, acceleration must have one shape, got "
                             f"{x.shape}, {v.shape}, {a.shape}")
        arrays = [("position", x), ("velocity", v), ("acceleration", a)]
        j = None
        if jerk is not None:
            j = np.asarray(jerk, dtype=float)
            if j.shape != x.shape:
                raise ValueError(f"jerk must have shape {x.shape}, got {j.shape}")
            arrays.append(("jerk", j))
        for name, arr in arrays:
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be finite")
        tau = self.transport_delay_s
        if tau > 0.0:
            jj = 0.0 if j is None else j
            x = x + tau * v + tau * tau / 2.0 * a + tau ** 3 / 6.0 * jj
            v = v + tau * a + tau * tau / 2.0 * jj
            a = a + tau * jj
        return x + self._k_velocity * v + self._k_acceleration * a


class DriveEqualizer:
    """Makes drives of other lags and shorter delays respond like a reference drive: per leg
    ``E(s) = G_ref(s) / G(s) e^{-s delay}`` on the targets sent, G(s) = 1 / (s^2 / wn^2 + 2 zeta s /
    wn + 1) the leg's closed position loop (the model of :class:`LagCompensator`), G_ref the
    reference's, ``delay`` >= 0 the delay the leg is short of the reference's.

    A drive fed ``E u`` moves as the reference drive fed ``u``, so everything upstream that was
    designed and calibrated with the reference drive (the lag inverse, output lead, band limit,
    and the setpoint generator's cycle-to-cycle profile) keeps its response on drives of another
    bandwidth, damping or a shorter delay (a longer one cannot be equalised: the caller predicts
    it). It belongs after the setpoint generator: before it, a drive faster than the reference
    passed more of the generator's own fast content (its jerk-limited steps) to the tray (HIL
    horizontal, identified 5 Hz / 1.0 drives, seed 100: mu_peak 0.062 equalised before Ruckig,
    0.034 after; 0.036 with the 3 Hz reference drives themselves). Above both corners E -> (w_ref
    / wn)^2: a faster drive's targets are smoothed, a slower one's amplified (x2.25 for 2 Hz
    against 3 Hz), so the targets sent leave the generator's velocity / acceleration / jerk
    envelope by that much (the drives' own limits still hold); they are clipped into
    ``stroke_m``. The delay is whole cycles plus a linear interpolation between two. Legs equal
    to the reference pass unchanged (exactly). Bilinear transform at ``rate_hz``, scalar per leg;
    the first :meth:`apply` after :meth:`reset` primes each leg to the steady state of its input
    (no jump on activation).
    """

    def __init__(self, models, reference: tuple[float, float], rate_hz: float,
                 stroke_m: tuple[float, float] = (-math.inf, math.inf)) -> None:
        _check_positive("DriveEqualizer", "rate_hz", rate_hz)
        if len(reference) != 2:
            raise ValueError(f"DriveEqualizer.reference must be (bandwidth_hz, damping), got {reference!r}")
        f_ref, z_ref = reference
        _check_positive("DriveEqualizer", "reference bandwidth_hz", f_ref)
        _check_positive("DriveEqualizer", "reference damping", z_ref)
        lo, hi = stroke_m
        if not lo < hi:
            raise ValueError(f"DriveEqualizer.stroke_m must be (lo, hi) with lo < hi, got {stroke_m!r}")
        self.rate_hz = float(rate_hz)
        self.reference = (float(f_ref), float(z_ref))
        self.stroke_m = (float(lo), float(hi))
        self.models = []
        self._filters = []
        self._delays = []   # (whole cycles m, fraction) per leg, or None
        w_ref = 2.0 * math.pi * f_ref
        den = (1.0 / (w_ref * w_ref), 2.0 * z_ref / w_ref, 1.0)
        for i, model in enumerate(models):
            bandwidth, damping, delay = model if len(model) == 3 else (*model, 0.0)
            _check_positive("DriveEqualizer", f"leg {i + 1} bandwidth_hz", bandwidth)
            _check_positive("DriveEqualizer", f"leg {i + 1} damping", damping)
            if not (math.isfinite(delay) and delay >= 0.0):
                raise ValueError(f"DriveEqualizer: leg {i + 1} delay_s must be finite and >= 0, got {delay!r}")
            self.models.append((float(bandwidth), float(damping), float(delay)))
            if (float(bandwidth), float(damping)) == self.reference:
                self._filters.append(None)
            else:
                wn = 2.0 * math.pi * bandwidth
                self._filters.append(bilinear2((1.0 / (wn * wn), 2.0 * damping / wn, 1.0), den, rate_hz))
            cycles = delay * self.rate_hz
            m = int(math.floor(cycles + 1e-9))
            frac = max(0.0, cycles - m)
            self._delays.append((m, frac) if delay > 0.0 else None)
        self.n_legs = len(self._filters)
        self.active = any(f is not None for f in self._filters) or any(d is not None for d in self._delays)
        self._history = [[] for _ in range(self.n_legs)]   # newest last: m + 2 values
        self._primed = False

    def reset(self) -> None:
        """Forget the history: the next :meth:`apply` primes each leg afresh."""
        self._primed = False

    def apply(self, targets_m) -> np.ndarray:
        """The equalised targets [m] (n_legs,) for this cycle's targets (a sequence of n_legs)."""
        if len(targets_m) != self.n_legs:
            raise ValueError(f"DriveEqualizer.apply: {self.n_legs} targets expected, got {len(targets_m)}")
        lo, hi = self.stroke_m
        out = []
        primed = self._primed
        for f, d, hist, x in zip(self._filters, self._delays, self._history, targets_m):
            x = float(x)
            if f is not None:
                if not primed:
                    f.reset(x)
                x = f(x)
            if d is not None:
                m, frac = d
                if not primed:
                    hist[:] = [x] * (m + 2)
                hist.append(x)
                del hist[0]
                x = (1.0 - frac) * hist[-1 - m] + frac * hist[-2 - m]
            if f is not None:
                x = lo if x < lo else hi if x > hi else x
            out.append(x)
        self._primed = True
        return np.array(out)

    def frequency_response(self, leg: int, f_hz) -> np.ndarray:
        """E(e^{j w dt}) of one leg at f_hz (array); ones for a leg that passes unchanged."""
        f = np.asarray(f_hz, dtype=float)
        zi = np.exp(-2j * np.pi * f / self.rate_hz)
        b = self._filters[leg]
        e = np.ones(f.shape, dtype=complex) if b is None else b.response(f, self.rate_hz)
        d = self._delays[leg]
        if d is not None:
            m, frac = d
            e = e * zi ** m * ((1.0 - frac) + frac * zi)
        return e


GATE_ATTACK_S = 0.1
"""Attack time [s] of the spectral gate's fast-content power (its release is gate_window_s)."""


class BandLimitedInverse:
    """The lag inverse and output lead faded above a corner: ``u = h x + L(y)``, y = (1 - h) x +
    k_v x' + k_a x'', L a second-order Butterworth low-pass at ``corner_hz``.

    In the Laplace domain the command is ``F(s) x`` with ``F = h + L(s) (1 - h + k_v s + k_a s^2)``:
    below the corner F is the full inverse + lead ``1 + k_v s + k_a s^2`` (what
    :class:`LagCompensator` with its transport delay gives, ``feedforward_gains``), above it
    ``F -> h``: fast reference content is passed with gain ``h`` (``passthrough``, 0..1) instead of
    being amplified by ``k_v w`` and ``k_a w^2`` (x12 at 8 Hz for the 3 Hz drives with 50 ms of
    lead), which the drives cannot follow anyway: behind their lag that content only rocked the
    tray (issue 9). ``passthrough = 0`` low-passes the whole command (the tray stays flat to fast
    content; the do-no-harm choice, since content the drives follow in the wrong phase harms).
    ``corner_hz = 0`` switches the fading off (``u = x + k_v x' + k_a x''``).

    Spectral gate (``gate_hz > 0``): the power of the reference velocity above ``gate_hz``
    (second-order high-pass; attack ``GATE_ATTACK_S``, release ``gate_window_s``), the largest
    over the legs, sets one weight g for all legs: g = 1 (rms below ``gate_speed_m_s[0]``) gives
    the full unfaded inverse + lead, g = 0 (above ``gate_speed_m_s[1]``) the faded command, linear
    between. Slow motion keeps the low-frequency benefit; the faded command alone lags the slow
    reference (its low-pass) and lost the paper's horizontal and wave figures.

    Scalar per leg, allocation-free (:meth:`step`, legs in order each cycle);
    :meth:`frequency_response` is the exact discrete response of the faded command (gate
    closed). The first :meth:`step` after :meth:`reset` primes the
    filter to the steady state of its input, so activation does not jump.
    """

    def __init__(self, corner_hz: float, rate_hz: float, passthrough: float = 0.0,
                 gate_hz: float = 0.0, gate_speed_m_s: tuple[float, float] = (0.016, 0.022),
                 gate_window_s: float = 0.5, n_legs: int = 6) -> None:
        _check_positive("BandLimitedInverse", "rate_hz", rate_hz)
        if not (math.isfinite(corner_hz) and 0.0 <= corner_hz < 0.5 * rate_hz):
            raise ValueError(f"BandLimitedInverse.corner_hz must lie in [0, {0.5 * rate_hz}) Hz "
                             f"(0: off), got {corner_hz!r}")
        if not (math.isfinite(passthrough) and 0.0 <= passthrough <= 1.0):
            raise ValueError(f"BandLimitedInverse.passthrough must lie in [0, 1], got {passthrough!r}")
        self.corner_hz = float(corner_hz)
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.passthrough = float(passthrough) if corner_hz > 0.0 else 1.0
        self._filters = ([lowpass2(self.corner_hz, self.rate_hz) for _ in range(n_legs)]
                         if corner_hz > 0.0 else None)
        self._last = [0.0] * n_legs
        self._primed = [False] * n_legs
        if not (math.isfinite(gate_hz) and 0.0 <= gate_hz < 0.5 * rate_hz):
            raise ValueError(f"BandLimitedInverse.gate_hz must lie in [0, {0.5 * rate_hz}) Hz "
                             f"(0: no gate), got {gate_hz!r}")
        lo, hi = gate_speed_m_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
            raise ValueError(f"BandLimitedInverse.gate_speed_m_s must be [lo, hi] with 0 <= lo < hi, "
                             f"got {gate_speed_m_s!r}")
        _check_positive("BandLimitedInverse", "gate_window_s", gate_window_s)
        self.gate_hz = float(gate_hz) if self._filters is not None else 0.0
        self.gate_speed_m_s = (float(lo), float(hi))
        self._gate_alpha = min(1.0, self.dt_s / float(gate_window_s))
        self._gate_attack = min(1.0, self.dt_s / GATE_ATTACK_S)
        self._gate_filters = ([highpass2(self.gate_hz, self.rate_hz) for _ in range(n_legs)]
                              if self.gate_hz > 0.0 else None)
        self._power_fast = [0.0] * n_legs
        self._gate_power = (float(lo) ** 2, float(hi) ** 2)
        self.gate = [0.0 if self.gate_hz > 0.0 else 1.0] * n_legs

    def reset(self) -> None:
        """Forget the history: the next step primes each leg's filter afresh."""
        self._primed = [False] * len(self._primed)
        self._power_fast = [0.0] * len(self._primed)

    def step(self, leg: int, position_m: float, velocity_m_s: float, acceleration_m_s2: float,
             k_v_s: float, k_a_s2: float, jerk_m_s3: float = 0.0, k_j_s3: float = 0.0) -> tuple[float, float]:
        """(command position [m], its rate [m/s]) for one leg's reference this cycle; with
        ``k_j_s3`` the command adds ``k_j_s3 * jerk_m_s3`` (its rate ``k_a_s2 * jerk_m_s3``)."""
        if self._filters is None:
            return (position_m + k_v_s * velocity_m_s + k_a_s2 * acceleration_m_s2 + k_j_s3 * jerk_m_s3,
                    velocity_m_s + k_v_s * acceleration_m_s2 + k_a_s2 * jerk_m_s3)
        h = self.passthrough
        y = (1.0 - h) * position_m + k_v_s * velocity_m_s + k_a_s2 * acceleration_m_s2 + k_j_s3 * jerk_m_s3
        filt = self._filters[leg]
        gates = self._gate_filters
        if not self._primed[leg]:
            filt.reset(y)
            self._last[leg] = y
            self._primed[leg] = True
            if gates is not None:
                gates[leg].reset(velocity_m_s)
        y_f = filt(y)
        rate = (y_f - self._last[leg]) / self.dt_s
        self._last[leg] = y_f
        u, u_v = h * position_m + y_f, h * velocity_m_s + rate
        if gates is None:
            return u, u_v
        fast = gates[leg](velocity_m_s)
        p_fast = self._power_fast[leg]
        e = fast * fast - p_fast   # fast attack (the gate closes within the attack time), slow release
        self._power_fast[leg] = p_fast + (self._gate_attack if e > 0.0 else self._gate_alpha) * e
        p_fast = max(self._power_fast)   # one gate for all legs: the platform moves as one
        lo, hi = self._gate_power
        g = 1.0 if p_fast <= lo else 0.0 if p_fast >= hi else (hi - p_fast) / (hi - lo)
        self.gate[leg] = g
        if g == 0.0:
            return u, u_v
        full = position_m + k_v_s * velocity_m_s + k_a_s2 * acceleration_m_s2 + k_j_s3 * jerk_m_s3
        full_v = velocity_m_s + k_v_s * acceleration_m_s2 + k_a_s2 * jerk_m_s3
        return u + g * (full - u), u_v + g * (full_v - u_v)

    def frequency_response(self, f_hz, k_v_s: float, k_a_s2: float, k_j_s3: float = 0.0,
                           acceleration_response=1.0, gate: float = 0.0) -> np.ndarray:
        """F(e^{j w dt}) of command over reference position at f_hz (array), with the reference's
        rate, acceleration and jerk taken exact (j w x, -w^2 x, -j w^3 x), the acceleration (and
        the jerk) through ``acceleration_response`` (the response of the filter the firmware puts
        on it, default none), and the spectral gate held at ``gate`` (0: the faded command)."""
        f = np.asarray(f_hz, dtype=float)
        jw = 2j * np.pi * f
        d = 1.0 + k_v_s * jw + (k_a_s2 * jw * jw + k_j_s3 * jw ** 3) * acceleration_response
        if self._filters is None:
            return d
        lp = self._filters[0].response(f, self.rate_hz)
        h = self.passthrough
        faded = h + lp * (d - h)
        return faded + gate * (d - faded)


class LeadAdapter:
    """Tracking-error correction: the extra output lead that makes drives unlike the firmware's
    model move as the model would, learnt online from their TPDO1 positions.

    The firmware runs its drive model forward on the targets it sends
    (:class:`firmware_py.identification.DrivePredictor`) and compares the model's position at
    each SYNC with the position the drive reports for it. A drive faster, slower or more delayed
    than the model differs from it, to second order, by ``x_model - x = tau x_model' +
    kappa x_model''`` whatever the commands; adding ``tau u' + kappa u''`` to the commands u
    cancels it. Least squares over all legs, with forgetting where the legs move::

        S <- lam S + alpha sum(phi phi^T),  b <- lam b + alpha sum(phi e),  phi = (v, a)
        lam = 1 - alpha min(1, sum(v^2) / (n v_ref^2)),  alpha = dt / window_s

    so at rest nothing is forgotten (the drives do not change) and nothing is learnt. The
    estimate ``(tau, kappa) = S^-1 b`` is used once ``S`` holds the equivalent of
    ``window_s / 4`` of motion at ``v_ref`` (and kappa only while the accelerations make it
    well determined), clipped into ``bounds_s`` / ``kappa_bounds_s2``. It is an estimate, not an
    integrator: the model-to-drive difference does not depend on the lead, so there is no loop
    to destabilise. ``confidence`` rises from 0 to 1 over ``window_s / 4`` once the estimate is
    used (the firmware blends from its cautious gains to the corrected model's with it).
    """

    def __init__(self, dt_s: float, window_s: float = 1.0,
                 bounds_s: tuple[float, float] = (-0.06, 0.08), min_speed_m_s: float = 0.01,
                 kappa_bounds_s2: tuple[float, float] = (-0.006, 0.006), n_legs: int = 6) -> None:
        for name, value in (("dt_s", dt_s), ("window_s", window_s), ("min_speed_m_s", min_speed_m_s)):
            _check_positive("LeadAdapter", name, value)
        for name, (lo, hi) in (("bounds_s", bounds_s), ("kappa_bounds_s2", kappa_bounds_s2)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 <= hi):
                raise ValueError(f"LeadAdapter.{name} must be finite with lo <= 0 <= hi, got {(lo, hi)!r}")
        self.dt_s = float(dt_s)
        self.bounds_s = (float(bounds_s[0]), float(bounds_s[1]))
        self.kappa_bounds_s2 = (float(kappa_bounds_s2[0]), float(kappa_bounds_s2[1]))
        self._alpha = min(1.0, self.dt_s / float(window_s))
        self._v_ref2 = n_legs * float(min_speed_m_s) ** 2
        self._confident = self._v_ref2 * 0.25 * float(window_s) / self.dt_s * self._alpha
        self._confidence_step = 4.0 * self.dt_s / float(window_s)
        self.n_legs = n_legs
        self.updates = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything learnt (another drive set), the residual's statistics too."""
        self.residual_sq_sum_m2 = 0.0   # sum over cycles and legs of (model - reported)^2
        self.residual_count = 0
        self.residual_peak_m = 0.0
        self._s = [0.0, 0.0, 0.0]  # S_vv, S_va, S_aa
        self._b = [0.0, 0.0]       # b_v, b_a
        self.lead_s = 0.0
        self.kappa_s2 = 0.0
        self.confidence = 0.0

    @property
    def shift_estimate_s(self) -> float:
        """The current least-squares shift of the drives behind the model, tau only [s]."""
        return self._b[0] / self._s[0] if self._s[0] > 0.0 else 0.0

    @property
    def residual_rms_m(self) -> float:
        """The rms [m] of model minus reported position over every leg and cycle since the last
        reset: the drives' departure from the firmware's drive model before any correction
        (micrometres with drives that are the model; tenths of a millimetre on a rough floor for a
        3.5 Hz, 0.58 drive against the 3 Hz, 0.7 model: docs/IDENTIFY.md)."""
        return math.sqrt(self.residual_sq_sum_m2 / self.residual_count) if self.residual_count else 0.0

    def update(self, predicted_m, predicted_velocity_m_s, measured_m,
               predicted_acceleration_m_s2=None) -> float:
        """One SYNC: the model's positions, rates (and accelerations) and the positions the
        drives reported for it (sequences of n_legs floats; a non-finite measurement skips the
        cycle). Returns the extra lead tau [s] (``kappa_s2`` holds kappa)."""
        svv = sva = saa = bv = ba = ee = 0.0
        peak = self.residual_peak_m
        accs = predicted_acceleration_m_s2 or (0.0,) * len(predicted_m)
        for r, v, x, a in zip(predicted_m, predicted_velocity_m_s, measured_m, accs):
            if not (x - x == 0.0):  # nan / inf: no feedback for that leg this cycle
                return self.lead_s
            e = r - x
            ee += e * e
            if e > peak or -e > peak:
                peak = e if e > 0.0 else -e
            svv += v * v
            sva += v * a
            saa += a * a
            bv += e * v
            ba += e * a
        self.residual_sq_sum_m2 += ee
        self.residual_count += len(predicted_m)
        self.residual_peak_m = peak
        share = svv / self._v_ref2
        alpha = self._alpha
        lam = 1.0 - alpha * (share if share < 1.0 else 1.0)
        s, b = self._s, self._b
        s[0] = lam * s[0] + alpha * svv
        s[1] = lam * s[1] + alpha * sva
        s[2] = lam * s[2] + alpha * saa
        b[0] = lam * b[0] + alpha * bv
        b[1] = lam * b[1] + alpha * ba
        self.updates += 1
        if s[0] < self._confident:
            return self.lead_s
        if self.confidence < 1.0:
            self.confidence = min(1.0, self.confidence + self._confidence_step)
        det = s[0] * s[2] - s[1] * s[1]
        if predicted_acceleration_m_s2 is not None and det > 0.05 * s[0] * s[2]:
            tau = (s[2] * b[0] - s[1] * b[1]) / det   # correlation of v and a below 0.97
            kappa = (s[0] * b[1] - s[1] * b[0]) / det
        else:
            tau, kappa = b[0] / s[0], 0.0
        lo, hi = self.bounds_s
        self.lead_s = lo if tau < lo else hi if tau > hi else tau
        lo, hi = self.kappa_bounds_s2
        self.kappa_s2 = lo if kappa < lo else hi if kappa > hi else kappa
        return self.lead_s
