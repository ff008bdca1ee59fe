"""Do-no-harm supervisor (authority monitor): scale the planner's motion down where it predicts
no benefit over the flat tray.

Each control cycle the firmware predicts, with the object model's vehicle form and the
estimator's vehicle motion, the object's required friction mu on

(a) the tray as the planner commands it (the planner's own, unscaled reference, as the output
    stage and the drives will realise it: :class:`TrayRealisation`), and
(b) a flat tray held at home,

and hands both to :class:`AuthoritySupervisor` (:meth:`~AuthoritySupervisor.step_forces`: the
tray's own contribution above ``uncertain_hz``, whose phase through the drives is uncertain, is
charged to (a), and so is the force of the drives' measured departure from the drive model). It
tracks each over a sliding window (an exponential rms over ``window_s``) and sets the authority
k in [0, 1]: when (a) is not clearly below (b) (ratio above ``harm_ratio``) k
ramps to 0 and the tray returns home; when (a) is clearly below (b) (ratio under ``help_ratio``,
or at an onset on a fast window) k ramps back to 1. Between the two ratios, and while both
windows stay under ``mu_floor`` (the start of a run, standing still: neither tray matters), k
keeps its course. The ramp (``fall_s``, ``rise_s``: the time of a full 1 -> 0 / 0 -> 1 move) is
smoothed by a critically damped filter, so k, k' and k'' are continuous and the blend itself
adds only a small, bounded acceleration.

The decision compares two fixed alternatives (full compensation against none), never the blend
it produced, so there is no loop through k: the prediction (a) is of the planner's own reference,
which does not depend on k. One charge is the exception: the measured realisation error
(:class:`MeasuredRealisationError`, ``measured_error_gain``), the drives' reported legs against
the drive model's, is of the tray as it moved, k times the planner's motion; it shrinks as k
does, and the hysteresis between the two ratios and the slow ramps are what keep it from
cycling.

Blend (:func:`blend_target`): the planner keeps running on its own reference (the firmware keeps
a shadow limiter for it), so its fed-back state and internal filters stay consistent whatever k
is; the reference sent on to the limiter, kinematics and drives is k times the planner's
(home = 0), with the velocity and acceleration of that product (k q)' = k q' + k' q,
(k q)'' = k q'' + 2 k' q' + k'' q, tracked by the firmware's limiter with a stiff PD on the
remaining difference. With k = 1 the blend is the planner's reference exactly.

Authority per band (``split_hz`` > 0, opt-in): :class:`BandSplit` splits the planner's reference
into a slow band (a critically damped low-pass) and the rest; the slow band gets k as above, the
fast band k times the authority of a second supervisor with a lower floor
(:func:`fast_band_params`), so the planner's fast response can be taken away at levels where
taking the whole motion away would cost the next start (docs/SUPERVISOR.md).

Pure algorithm: no I/O, floats only on the cycle path; any number of coordinates (the planar
(y2, z2, theta2) and the 6-DOF pose alike).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .checks import is_finite_real
from .filters import highpass2, lowpass2
from .trajectory import BandLimitedInverse, LagCompensator

__all__ = ["SupervisorParams", "AuthoritySupervisor", "TrayRealisation", "SecondOrderLag", "BandSplit",
           "blend_target"]


@dataclass(frozen=True)
class SupervisorParams:
    """The ``[firmware.supervisor]`` section (see the module docstring).

    Attributes:
        enabled: run the supervisor (False: the planner's reference goes on unscaled).
        planners: the planners it supervises (others run unscaled), by the name the firmware
            runs: planar names, or 6-DOF ones (``fmpa3d``: on the 3-D scenarios ``fmpa3`` runs
            as ``fmpa3d``, not supervised by default: :meth:`supervises`, docs/SUPERVISOR.md).
            Measured on the robustness campaign for
            fmpa3; on washout it lowered the floors' ratios too, but cost its braking and ramps
            (accel median 0.67 -> 0.75, ramp worst 0.31 -> 1.01).
        window_s: time constant [s] of the exponential rms of each predicted mu.
        peak_window_s: time constant [s] over which each predicted peak decays.
        peak_weight: weight of the peak ratio against the rms ratio (0: the rms ratio alone
            decides; the predicted peaks are dominated by the estimate's noise at low levels).
        mu_floor: windows below this mu are "neither matters": k keeps its course; also the
            smallest flat-tray figure a ratio is taken against.
        flat_floor: while the flat tray's rms stays below this mu, k keeps its course whatever
            the compensated one predicts (0: no such condition). A quiet standstill, where the
            estimate's noise is all the flat tray would feel, is no evidence to take the authority
            away before the next onset. Default 0.01: on the wall clock (``aac firmware`` and
            ``aac emulate`` as separate processes) the IMU frames' jitter lifted the compensated
            prediction at standstill above ``mu_floor``, k fell to 0.003 before the braking and
            the onset test did not restore it in time (horizontal mu_peak 0.23 in 2 of 9 runs,
            0.055-0.10 otherwise; with 0.01, 15 of 16 runs 0.035-0.12, k >= 0.56, but one 0.285:
            the jitter inflates the flat prediction too, not closed). On the simulated clock it
            changes little (tuning campaign, docs/SUPERVISOR.md). The fast band supervisor's own
            is ``fast_flat_floor``.
        harm_ratio: compensated / flat (the larger of the rms and peak ratios) above which k
            falls to 0.
        help_ratio: ratio below which k rises to 1 (below harm_ratio: the hysteresis).
        fall_s: time [s] of a full 1 -> 0 ramp (k follows it smoothly, see ``_move``).
        rise_s: time [s] of a full 0 -> 1 ramp.
        realise_drives: predict (a) on the tray as the output stage and the drives will move
            it (False: on the reference itself, as if the drives followed it exactly).
        warmup_s: after a reset (the start of tracking) the windows stay empty this long [s]:
            the planner's start-up transient (its filters settling on the first input) is no
            evidence either way.
        fast_window_s: time constant [s] of the fast rms that catches onsets.
        help_floor: the flat tray's fast rms mu above which an onset counts: when the
            compensated fast rms is under help_ratio times the flat one, k rises at once ...
        help_hold_s: ... and the slow windows cannot lower it for this long [s].
        onset_compare: the onset test needs the compensated fast rms under help_ratio times the
            flat one (False: the flat tray's onset alone restores the authority; the fast band
            supervisor's setting, where the uncertainty charge on the onset's own fast tilt would
            otherwise hold the fast band back through a braking onset).
        uncertain_hz: corner [Hz] above which the tray's own contribution to the force counts
            as uncertain (:meth:`AuthoritySupervisor.step_forces`; 0: none).
        uncertain_gain: how much of that uncertain part is charged to the compensated tray.
        start_authority: k when tracking (re)starts (1: full authority until the windows show
            harm). Below 1 it is a soft start: k rises to full authority over ``start_rise_s``
            (unless the windows lower it first; at ``rise_s`` once an onset or the windows show
            a benefit). On the 6-DOF firmware the planner's first motion is a static tilt made
            of the estimate's bias, harm when an event (a sill) comes before the windows show
            anything: 0 lowers the sills' harm there but costs the lane change (docs/SUPERVISOR.md).
        start_rise_s: time [s] of the soft start's full 0 -> 1 ramp (k follows it through the
            same critically damped filter, w = 4 / start_rise_s: k stays near its start value
            over the first tenth of it; k is held through ``warmup_s`` first).
        split_hz: authority per band (0: one k for the whole reference). The planner's reference
            is split by a complementary pair (:class:`BandSplit`: a critically damped
            second-order low-pass at ``split_hz`` [Hz] and the rest); the slow band (braking,
            ramps, slow floor waves) keeps the authority k decided as above, the fast band gets
            its own, ``k_fast``, decided by a second supervisor on the same predictions with
            ``fast_mu_floor`` as its floor: the fast band can be taken away at levels where
            taking the whole motion away would cost the next onset.
        fast_mu_floor: the fast band supervisor's floor (``mu_floor``'s meaning) [-].
        fast_rise_s, fast_help_floor: the fast band supervisor's ``rise_s`` [s] and
            ``help_floor`` [-] (0: the same as the slow band's).
        fast_flat_floor: the fast band supervisor's ``flat_floor`` [-].
        fast_band_window_s, fast_band_fall_s: the fast band supervisor's ``window_s`` and
            ``fall_s`` [s] (0: the same as the slow band's).
        fast_uncertain_gain: the fast band supervisor's ``uncertain_gain`` (None: the slow
            band's). Above 2 it takes the fast band away before a floor's burst but also before
            a braking onset (opt-in; docs/SUPERVISOR.md, "Floors against braking").
        measured_error_gain: how much of the measured realisation error is charged to the
            compensated tray (0: none), by the fast band's supervisor where the authority is
            split (``split_hz`` > 0; else by the one supervisor). The error is the tray's pose
            as the drives report it (TPDO1, through the legs' Jacobian) minus the drive model's
            (:class:`MeasuredRealisationError`), turned into the force it changes with the
            same object model: drives unlike the model show it where their fast motion goes
            wrong. Needs the firmware's drive model run forward (``lead_adaptation``). On the
            slow band it cost the braking with drives slower and more damped than the model
            (docs/SUPERVISOR.md, "Drives unlike the model").
        measured_error_hz: the low-pass [Hz] on that pose error before it is differenced.
    """

    enabled: bool = True
    planners: tuple[str, ...] = ("fmpa3",)
    window_s: float = 0.5
    peak_window_s: float = 1.0
    peak_weight: float = 0.0
    mu_floor: float = 0.03
    flat_floor: float = 0.01
    harm_ratio: float = 1.0
    help_ratio: float = 0.8
    fall_s: float = 0.8
    rise_s: float = 0.3
    realise_drives: bool = True
    warmup_s: float = 0.3
    fast_window_s: float = 0.05
    help_floor: float = 0.05
    help_hold_s: float = 0.5
    onset_compare: bool = True
    uncertain_hz: float = 2.0
    uncertain_gain: float = 2.0
    start_authority: float = 1.0
    start_rise_s: float = 1.0
    split_hz: float = 2.0
    fast_mu_floor: float = 0.022
    fast_rise_s: float = 0.0
    fast_help_floor: float = 0.02
    fast_flat_floor: float = 0.0
    fast_band_window_s: float = 0.0
    fast_band_fall_s: float = 0.0
    fast_uncertain_gain: float | None = None
    measured_error_gain: float = 2.0
    measured_error_hz: float = 15.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"firmware.supervisor.enabled must be true or false, got {self.enabled!r}")
        from .planners import PLANNER_NAMES
        from .planners3d import PLANNER3D_NAMES
        known = PLANNER_NAMES + tuple(n for n in PLANNER3D_NAMES if n not in PLANNER_NAMES)
        if isinstance(self.planners, str) or not all(name in known for name in self.planners):
            raise ValueError(f"firmware.supervisor.planners must be a list of planner names "
                             f"({', '.join(known)}), got {self.planners!r}")
        if not isinstance(self.onset_compare, bool):
            raise ValueError(f"firmware.supervisor.onset_compare must be true or false, "
                             f"got {self.onset_compare!r}")
        if not isinstance(self.realise_drives, bool):
            raise ValueError(f"firmware.supervisor.realise_drives must be true or false, "
                             f"got {self.realise_drives!r}")
        for name in ("window_s", "peak_window_s", "fall_s", "rise_s", "harm_ratio", "help_ratio",
                     "fast_window_s", "help_floor", "start_rise_s", "measured_error_hz"):
            value = getattr(self, name)
            if not (is_finite_real(value) and value > 0.0):
                raise ValueError(f"firmware.supervisor.{name} must be a finite number > 0, got {value!r}")
        for name in ("warmup_s", "help_hold_s", "uncertain_hz", "uncertain_gain", "peak_weight",
                     "split_hz", "fast_mu_floor", "fast_rise_s", "fast_help_floor",
                     "flat_floor", "fast_flat_floor", "fast_band_window_s", "fast_band_fall_s",
                     "mu_floor", "fast_uncertain_gain", "measured_error_gain"):
            value = getattr(self, name)
            if value is None and name == "fast_uncertain_gain":   # unset: the slow band's
                continue
            if not (is_finite_real(value) and value >= 0.0):
                raise ValueError(f"firmware.supervisor.{name} must be a finite number >= 0, got {value!r}")
        value = self.start_authority
        if not (is_finite_real(value) and 0.0 <= value <= 1.0):
            raise ValueError(f"firmware.supervisor.start_authority must be a number in [0, 1], got {value!r}")
        if self.help_ratio >= self.harm_ratio:
            raise ValueError(f"firmware.supervisor.help_ratio ({self.help_ratio}) must be below "
                             f"harm_ratio ({self.harm_ratio})")


    def supervises(self, planner: str) -> bool:
        """Whether the firmware running ``planner`` (the name the firmware runs: planar, or
        6-DOF with ``motion = "3d"``, e.g. ``fmpa3d`` for a 3-D scenario's ``fmpa3``) is
        supervised: the name is listed (``fmpa3`` does not cover ``fmpa3d``: the 6-DOF path is
        opted into by name). False when not ``enabled``."""
        return self.enabled and planner in self.planners


def fast_band_params(params: SupervisorParams) -> SupervisorParams:
    """The fast band supervisor's parameters (``split_hz`` > 0): the slow band's with the
    ``fast_*`` keys in place of their counterparts."""
    import dataclasses
    return dataclasses.replace(params, mu_floor=params.fast_mu_floor, flat_floor=params.fast_flat_floor,
                               onset_compare=False,
                               window_s=params.fast_band_window_s or params.window_s,
                               fall_s=params.fast_band_fall_s or params.fall_s,
                               rise_s=params.fast_rise_s or params.rise_s,
                               help_floor=params.fast_help_floor or params.help_floor,
                               uncertain_gain=(params.uncertain_gain if params.fast_uncertain_gain is None
                                               else params.fast_uncertain_gain))


class AuthoritySupervisor:
    """The authority k from the two predicted mu per cycle (see the module docstring).

    :meth:`step` takes mu of the compensated and of the flat tray (non-finite values, e.g. a
    predicted lift-off, count as a large mu: 10) and returns k; ``k_rate`` [1/s] and ``k_acc``
    [1/s^2] are k's derivatives over the coming step (k moves with ``k_acc`` held over it).
    """

    MU_CAP = 10.0

    def __init__(self, params: SupervisorParams, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"AuthoritySupervisor: dt_s must be > 0, got {dt_s!r}")
        self.params = params
        self.dt_s = float(dt_s)
        self._alpha_rms = min(1.0, self.dt_s / params.window_s)
        self._alpha_fast = min(1.0, self.dt_s / params.fast_window_s)
        self._help_hold = int(round(params.help_hold_s / self.dt_s))
        self._uncertain_hz = min(params.uncertain_hz, 0.45 / self.dt_s)
        self._uncertain_gain = float(params.uncertain_gain)
        self._error_gain = float(params.measured_error_gain)
        self._peak_decay = math.exp(-self.dt_s / params.peak_window_s)
        self._w_fall, self._w_rise = 4.0 / params.fall_s, 4.0 / params.rise_s
        self._w_start = 4.0 / params.start_rise_s
        self.k_min = 1.0           # over the supervisor's life (diagnostics)
        self.reduced_cycles = 0
        self.releases = 0
        self.reset()

    def reset(self, k0: float = 1.0) -> None:
        """Start of tracking: authority ``k0`` (at rest there; below 1 the soft start towards
        full authority over ``start_rise_s``), empty windows (the diagnostics counters stay)."""
        if not (0.0 <= k0 <= 1.0):
            raise ValueError(f"AuthoritySupervisor.reset: k0 must lie in [0, 1], got {k0!r}")
        self.k = float(k0)
        self.k_rate = 0.0
        self.k_acc = 0.0
        self.target = 1.0
        self._r = float(k0)
        self._soft = k0 < 1.0   # the soft start: until the ramp first reaches 1 or falls
        self._w = self._w_start if self._soft else self._w_fall
        self.ms_comp = self.ms_flat = 0.0
        self._uncertain = (highpass2(self._uncertain_hz, 1.0 / self.dt_s)
                           if self.params.uncertain_hz > 0.0 and self._uncertain_gain > 0.0 else None)
        # the second tangential axis of the tray plane (step_forces3)
        self._uncertain_y = (highpass2(self._uncertain_hz, 1.0 / self.dt_s)
                             if self._uncertain is not None else None)
        self.uncertain = 0.0
        self.measured = 0.0   # the last measured realisation error's force [m/s^2]
        self.fast_comp = self.fast_flat = 0.0
        self._help_left = 0
        self._warmup_left = int(round(self.params.warmup_s / self.dt_s))
        self.peak_comp = self.peak_flat = 0.0
        self.ratio = 1.0

    @property
    def rms_comp(self) -> float:
        return math.sqrt(self.ms_comp)

    @property
    def rms_flat(self) -> float:
        return math.sqrt(self.ms_flat)

    def step_forces(self, f_t_comp: float, f_n_comp: float, f_t_flat: float, f_n_flat: float,
                    f_error: float = 0.0) -> float:
        """One cycle from the predicted tangential and normal forces per unit mass [m/s^2] on the
        compensated and the flat tray: the compensated mu is charged with the uncertain part of
        what the tray adds (below), then :meth:`step`.

        The tray's own contribution f_t_comp - f_t_flat above ``uncertain_hz`` (second-order
        high-pass) is content the drives realise with a phase the firmware does not know well
        (their bandwidth and damping vary, the lead and the inverse fade there): it is counted
        as ``uncertain_gain`` times its magnitude against the compensated tray, so a benefit made
        of fast cancellation must be large to count, a slow one (braking, ramps, the wave) hardly
        pays anything. ``f_error`` [m/s^2, >= 0]: the measured realisation error's force
        (:class:`MeasuredRealisationError`), charged ``measured_error_gain`` times (the firmware
        hands it to the fast band's supervisor only, where the authority is split)."""
        d = f_t_comp - f_t_flat
        hp = self._uncertain(d) if self._uncertain is not None else 0.0
        self.uncertain = hp
        self.measured = f_error
        if not (f_n_comp > 0.0):
            mu_c = math.inf
        else:
            mu_c = ((f_t_comp if f_t_comp >= 0.0 else -f_t_comp)
                    + self._uncertain_gain * (hp if hp >= 0.0 else -hp)
                    + self._error_gain * f_error) / f_n_comp
        mu_f = (f_t_flat if f_t_flat >= 0.0 else -f_t_flat) / f_n_flat if f_n_flat > 0.0 else math.inf
        return self.step(mu_c, mu_f)

    def step_forces3(self, f_tx_comp: float, f_ty_comp: float, f_n_comp: float,
                     f_tx_flat: float, f_ty_flat: float, f_n_flat: float, f_error: float = 0.0) -> float:
        """:meth:`step_forces` with the tangential force a vector in the tray plane (the 6-DOF
        firmware; tray axes x, y [m/s^2] per unit mass): mu = |f_t| / f_n, and the uncertain
        part is the high-pass of each component of the tray's contribution, charged by its
        magnitude; ``f_error`` as there (the in-plane magnitude). With f_ty = 0 on both trays it is
        :meth:`step_forces` on f_tx (to rounding)."""
        if self._uncertain is not None:
            hx = self._uncertain(f_tx_comp - f_tx_flat)
            hy = self._uncertain_y(f_ty_comp - f_ty_flat)
            hp = math.sqrt(hx * hx + hy * hy)
        else:
            hp = 0.0
        self.uncertain = hp
        self.measured = f_error
        if not (f_n_comp > 0.0):
            mu_c = math.inf
        else:
            mu_c = (math.sqrt(f_tx_comp * f_tx_comp + f_ty_comp * f_ty_comp)
                    + self._uncertain_gain * hp + self._error_gain * f_error) / f_n_comp
        mu_f = math.sqrt(f_tx_flat * f_tx_flat + f_ty_flat * f_ty_flat) / f_n_flat if f_n_flat > 0.0 \
            else math.inf
        return self.step(mu_c, mu_f)

    def step(self, mu_comp: float, mu_flat: float) -> float:
        """One cycle: update the windows with the two predictions, then move k (returned)."""
        p = self.params
        if self._warmup_left > 0:
            self._warmup_left -= 1
            return self.k
        cap = self.MU_CAP
        a = mu_comp if mu_comp < cap else cap   # nan compares False: capped too
        b = mu_flat if mu_flat < cap else cap
        if not a >= 0.0:
            a = cap
        if not b >= 0.0:
            b = cap
        alpha = self._alpha_rms
        self.ms_comp += alpha * (a * a - self.ms_comp)
        self.ms_flat += alpha * (b * b - self.ms_flat)
        d = self._peak_decay
        pc, pf = self.peak_comp * d, self.peak_flat * d
        self.peak_comp = a if a > pc else pc
        self.peak_flat = b if b > pf else pf
        alpha = self._alpha_fast
        self.fast_comp += alpha * (a * a - self.fast_comp)
        self.fast_flat += alpha * (b * b - self.fast_flat)
        floor = p.mu_floor
        if self._help_left > 0:
            self._help_left -= 1
        rc, rf = math.sqrt(self.ms_comp), math.sqrt(self.ms_flat)
        if (rc > floor or rf > floor) and rf >= p.flat_floor:
            r = rc / (rf if rf > floor else floor)
            if p.peak_weight > 0.0:
                r_peak = p.peak_weight * self.peak_comp / (self.peak_flat if self.peak_flat > floor else floor)
                r = r if r > r_peak else r_peak
            self.ratio = r
            if r > p.harm_ratio and self._help_left == 0:
                if self.target != 0.0:
                    self.releases += 1
                self.target = 0.0
            elif r < p.help_ratio:
                self.target = 1.0
                self._soft = False   # evidence of a benefit: the normal rise
        # an onset (braking, a ramp): the flat tray's force rises fast and the compensated one
        # stays clearly below it -- full authority at once, held for help_hold_s
        ff = self.fast_flat
        if ff > p.help_floor * p.help_floor and (not p.onset_compare
                                                  or self.fast_comp < p.help_ratio * p.help_ratio * ff):
            self.target = 1.0
            self._help_left = self._help_hold
            self._soft = False
        self._move()
        if self.k < 1.0:
            self.reduced_cycles += 1
            if self.k < self.k_min:
                self.k_min = self.k
        return self.k

    def _move(self) -> None:
        """k towards the target: a ramp r moves to the target at 1 / fall_s (or 1 / rise_s) and k
        follows r through a critically damped second-order filter (w = 4 / ramp time): k, its
        rate and its acceleration are continuous, its jerk is bounded (w^2 / ramp time), and k
        does not overshoot [0, 1]. First k moves over the step just ended with the acceleration
        announced for it; then the acceleration of the coming step is set, so ``k``, ``k_rate``
        and ``k_acc`` describe the step ahead: k(t + s) = k + k_rate s + k_acc s^2 / 2."""
        dt = self.dt_s
        k, v, a = self.k, self.k_rate, self.k_acc
        if a != 0.0 or v != 0.0:
            k = k + v * dt + 0.5 * a * dt * dt
            v = v + a * dt
            if k <= 0.0 or k >= 1.0:
                k, v = (0.0 if k <= 0.0 else 1.0), 0.0
        r, t = self._r, self.target
        if self._soft and (t < r or r >= 1.0):
            self._soft = False
        if r != t:
            step = dt / (self.params.fall_s if t < r else
                         self.params.start_rise_s if self._soft else self.params.rise_s)
            r = t if abs(t - r) <= step else r + (step if t > r else -step)
            self._r = r
            self._w = self._w_fall if t < k else self._w_start if self._soft else self._w_rise
        w = self._w
        e = r - k
        if abs(e) < 1e-9 and abs(v) < 1e-7:   # settled: land exactly
            self.k, self.k_rate, self.k_acc = r, 0.0, 0.0
            return
        self.k, self.k_rate, self.k_acc = k, v, w * w * e - 2.0 * w * v

    def diagnostics(self) -> dict:
        return {"supervisor_k_min": self.k_min, "supervisor_reduced_cycles": self.reduced_cycles,
                "supervisor_releases": self.releases}


def blend_target(k: float, k_rate: float, k_acc: float, q, qd, qdd) -> tuple[list, list, list]:
    """The scaled reference (k q, (k q)', (k q)'') towards home 0, from the planner's (q, qd,
    qdd) (sequences of floats, any length) and k's rate [1/s] and acceleration [1/s^2]."""
    tq = [k * x for x in q]
    tqd = [k * v + k_rate * x for x, v in zip(q, qd)]
    tqdd = [k * a + 2.0 * k_rate * v + k_acc * x for x, v, a in zip(q, qd, qdd)]
    return tq, tqd, tqdd


def ease_in_target(elapsed_s: float, duration_s: float, q0, qd0, q, qd, qdd) -> tuple[list, list, list]:
    """The reference eased from the tray's motion at the start onto the target (q, qd, qdd)
    over ``duration_s`` [s]: a + w (q - a) and its exact derivatives, w the quintic smoothstep of
    elapsed / duration (w, w', w'' are 0 at the start and w = 1, w' = w'' = 0 at the end: no
    step in acceleration either side), a the start pose ``q0`` carried on at its rate ``qd0``
    and brought to rest with the time constant duration / 6 (a = q0 + qd0 tau (1 - e^(-t/tau))).
    After ``duration_s`` it is the target itself. Used when tracking resumes after an IMU hold
    or ramp: the planner's catch-up from a reset runs on its own reference and the tray, still
    moving as the ramp left it, is brought onto it smoothly."""
    if elapsed_s >= duration_s:
        return list(q), list(qd), list(qdd)
    t = max(elapsed_s, 0.0)
    u = t / duration_s
    w = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    w_d = 30.0 * u * u * (1.0 - u) * (1.0 - u) / duration_s
    w_dd = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (duration_s * duration_s)
    tau = duration_s / 6.0
    decay = math.exp(-t / tau)
    a = [p0 + v0 * tau * (1.0 - decay) for p0, v0 in zip(q0, qd0)]
    a_d = [v0 * decay for v0 in qd0]
    a_dd = [-v0 * decay / tau for v0 in qd0]
    tq = [x0 + w * (x - x0) for x0, x in zip(a, q)]
    tqd = [v0 + w * (v - v0) + w_d * (x - x0) for x0, v0, x, v in zip(a, a_d, q, qd)]
    tqdd = [c0 + w * (c - c0) + 2.0 * w_d * (v - v0) + w_dd * (x - x0)
            for x0, v0, c0, x, v, c in zip(a, a_d, a_dd, q, qd, qdd)]
    return tq, tqd, tqdd


class SecondOrderLag:
    """n independent copies of x'' = w^2 (u - x) - 2 zeta w x' (``f_hz``, ``damping``), exact
    zero-order-hold discretisation at ``rate_hz``. :meth:`step` returns (x, x', x'') at this
    cycle (x'' from the state and this cycle's u) and then advances the state with u held over
    the step."""

    def __init__(self, n: int, f_hz: float, damping: float, rate_hz: float, name: str = "SecondOrderLag") -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"{name}: n must be an integer >= 1, got {n!r}")
        for key, value in (("f_hz", f_hz), ("damping", damping), ("rate_hz", rate_hz)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: {key} must be > 0, got {value!r}")
        self.n = n
        self.rate_hz = float(rate_hz)
        w = 2.0 * math.pi * f_hz
        self._w2, self._2zw = w * w, 2.0 * damping * w
        a_mat = np.array([[0.0, 1.0], [-w * w, -2.0 * damping * w]])
        phi = expm(a_mat / rate_hz)
        gamma = np.linalg.solve(a_mat, (phi - np.eye(2)) @ np.array([0.0, w * w]))
        self._phi = [float(v) for v in phi.ravel()]
        self._gamma = [float(v) for v in gamma]
        self.reset()

    def reset(self, x0=None) -> None:
        """At rest at ``x0`` (None: 0)."""
        self._x = [0.0] * self.n if x0 is None else [float(v) for v in x0]
        self._v = [0.0] * self.n

    def step(self, u) -> tuple[list, list, list]:
        p00, p01, p10, p11 = self._phi
        g0, g1 = self._gamma
        w2, zw = self._w2, self._2zw
        xs, vs = self._x, self._v
        pos, vel = list(xs), list(vs)
        acc = [0.0] * self.n
        for i in range(self.n):
            x, v, ui = xs[i], vs[i], u[i]
            acc[i] = w2 * (ui - x) - zw * v
            xs[i] = p00 * x + p01 * v + g0 * ui
            vs[i] = p10 * x + p11 * v + g1 * ui
        return pos, vel, acc

    def frequency_response(self, f_hz) -> np.ndarray:
        """x over u at ``f_hz`` (array) for this discretisation: :meth:`step` returns the state
        before the update, so x = C (zI - Phi)^-1 Gamma u."""
        f = np.atleast_1d(np.asarray(f_hz, dtype=float))
        phi = np.array(self._phi).reshape(2, 2)
        gamma = np.array(self._gamma)
        z = np.exp(2j * np.pi * f / self.rate_hz)
        out = np.empty(f.shape, dtype=complex)
        for i, zi in enumerate(z):
            out[i] = np.linalg.solve(zi * np.eye(2) - phi, gamma)[0]
        return out


class BandSplit(SecondOrderLag):
    """Complementary band split of a reference (any number of coordinates) with exact
    derivatives: the slow band x is a critically damped second-order low-pass at ``split_hz``
    driven by q (:class:`SecondOrderLag` with damping 1), the fast band is q - x. :meth:`step`
    returns the slow band's (x, x', x'') at this cycle; the fast band's derivatives are
    (q' - x', q'' - x''). Slow + fast is the reference, so equal authorities on both reproduce
    k q exactly (up to rounding)."""

    def __init__(self, n: int, split_hz: float, rate_hz: float) -> None:
        for name, value in (("split_hz", split_hz), ("rate_hz", rate_hz)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"BandSplit: {name} must be > 0, got {value!r}")
        super().__init__(n, split_hz, 1.0, rate_hz, name="BandSplit")


class TrayRealisation:
    """The tray as the output stage and the drives will move it, in pose coordinates (a
    linearised copy of what the firmware does to each leg, applied to each pose coordinate).

    Per coordinate: the output stage's filter on the acceleration (``lead_acceleration_shelf_hz``
    and ``lead_acceleration_hz``; ``acceleration_filter`` makes one per coordinate),
    the lag inverse + lead faded above ``band_hz`` with the gate weight g the firmware's output
    gate uses this cycle (:class:`firmware_py.trajectory.BandLimitedInverse`, the same class),
    the pipeline delay the lead covers (``delay_s``), then the reference drive's second-order
    lag (``drive_hz``, ``damping``; exact zero-order-hold discretisation). Returns the predicted
    pose, velocity and acceleration. Below the drives' bandwidth it is the reference itself (the
    inverse and the lead cancel the lag and the delay); above it, what the faded inverse and the
    drives make of the fast content: the part of the planner's motion the tray does not realise.
    The legs' kinematics are linearised away (fine for the small poses of the tray).
    """

    def __init__(self, n: int, rate_hz: float, band_hz: float, passthrough: float, k_v_s: float,
                 k_a_s2: float, drive_hz: float, damping: float, delay_s: float,
                 acceleration_filter=None) -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"TrayRealisation: n must be an integer >= 1, got {n!r}")
        for name, value in (("rate_hz", rate_hz), ("drive_hz", drive_hz), ("damping", damping)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"TrayRealisation: {name} must be > 0, got {value!r}")
        if not (math.isfinite(delay_s) and 0.0 <= delay_s <= 0.5):
            raise ValueError(f"TrayRealisation: delay_s must lie in [0, 0.5] s, got {delay_s!r}")
        self.n = n
        self.dt_s = 1.0 / rate_hz
        self.k_v_s, self.k_a_s2 = float(k_v_s), float(k_a_s2)
        self.band = BandLimitedInverse(band_hz, rate_hz, passthrough, 0.0, n_legs=n)
        self._acc_filters = ([acceleration_filter() for _ in range(n)]
                             if acceleration_filter is not None else None)
        self.delay_steps = int(round(delay_s * rate_hz))
        self._drive = SecondOrderLag(n, drive_hz, damping, rate_hz, name="TrayRealisation")
        self.reset()

    @classmethod
    def of_output_stage(cls, params, drive=None, n: int = 1) -> "TrayRealisation":
        """The output stage of firmware parameters ``params`` (a ``FirmwareParams``: its lead, its
        acceleration filter, its band-limited inverse, calibrated for ``output_reference_drive``)
        in front of ``drive`` = (bandwidth_hz, damping, delay_s), None: that reference drive; n
        coordinates. For looking at the stage (``frequency_response``) rather than the firmware's
        own prediction, which also follows its legs' models."""
        lead, _, _ = params.output_lead_terms()
        ref = tuple(params.output_reference_drive) or tuple(params.drive_models()[0])   # (): leg 1's model
        k_v, k_a = LagCompensator(ref[0], ref[1], lead + ref[2]).feedforward_gains(params.lag_compensation)
        bw, zeta, delay = ref if drive is None else drive
        return cls(n, params.rate_hz, params.output_band_hz, params.output_band_passthrough, k_v, k_a,
                   bw, zeta, lead + delay, params.lead_acceleration_filter())

    def reset(self, q0=None) -> None:
        """At rest at ``q0`` (None: home)."""
        q0 = [0.0] * self.n if q0 is None else [float(v) for v in q0]
        self.band.reset()
        self._primed = False
        self._drive.reset(q0)
        self._ring = [list(q0) for _ in range(self.delay_steps + 1)]
        self._j = 0

    def step(self, q, qd, qdd, gate: float = 0.0) -> tuple[list, list, list]:
        """The realised (pose, velocity, acceleration) this cycle for the reference (q, qd, qdd)
        (sequences of n floats); ``gate``: the output gate's weight (1: unfaded inverse)."""
        n = self.n
        filters = self._acc_filters
        if not self._primed:
            if filters is not None:
                for f, a in zip(filters, qdd):
                    f.reset(a)
            self._primed = True
        kv, ka = self.k_v_s, self.k_a_s2
        band = self.band
        u = [0.0] * n
        for i in range(n):
            a = qdd[i] if filters is None else filters[i](qdd[i])
            faded, _ = band.step(i, q[i], qd[i], a, kv, ka)
            if gate > 0.0:
                faded += gate * (q[i] + kv * qd[i] + ka * a - faded)
            u[i] = faded
        ring = self._ring
        ring[self._j] = u
        self._j = (self._j + 1) % len(ring)
        return self._drive.step(ring[self._j])   # the oldest: delay_steps cycles ago

    def frequency_response(self, f_hz, gate: float = 0.0) -> np.ndarray:
        """The realised pose over the reference at ``f_hz`` (array), the same for every coordinate,
        with the reference's rate and acceleration exact (j w x, -w^2 x) and the output gate at
        ``gate``: the exact response of :meth:`step` in the steady state (tested against it)."""
        f = np.atleast_1d(np.asarray(f_hz, dtype=float))
        acc = 1.0 if self._acc_filters is None else self._acc_filters[0].response(f, 1.0 / self.dt_s)
        command = self.band.frequency_response(f, self.k_v_s, self.k_a_s2, acceleration_response=acc, gate=gate)
        delay = np.exp(-2j * np.pi * f * self.delay_steps * self.dt_s)
        return command * delay * self._drive.frequency_response(f)


class MeasuredRealisationError:
    """How far the drives' tray is from the drive model's, from the positions they report.

    Each cycle the firmware's drive model, run forward on the targets it sent
    (:class:`firmware_py.identification.DrivePredictor`), says where each leg should be at the
    last SYNC; the drives' TPDO1 says where it is. Their difference, mapped to the tray's pose
    through the legs' Jacobian at the neutral pose (``pose_from_legs``: the n x 6 rows of its
    pseudo-inverse, pose coordinates in the firmware's order, [m] and [rad]), is the pose
    error the prediction (a) of the supervisor does not know about. :meth:`step` returns that
    error (measured minus model) and its rate and acceleration: the error is low-passed
    (second order, ``lowpass_hz``) and differenced, so position quantisation and the
    reports' jitter are damped before the second difference amplifies them.

    With drives that are the model, the error is the rounding of the reports (micrometres); a
    drive faster or less damped than the model rings where the model does not, and the error
    is of the size of the harm it does (docs/SUPERVISOR.md, "Drives unlike the model").
    A cycle without a full, finite report holds the last result.
    """

    def __init__(self, pose_from_legs, dt_s: float, lowpass_hz: float = 15.0) -> None:
        rows = [[float(v) for v in row] for row in pose_from_legs]
        if not rows or any(len(row) != 6 or not all(math.isfinite(v) for v in row) for row in rows):
            raise ValueError("MeasuredRealisationError: pose_from_legs must be n rows of 6 finite numbers")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"MeasuredRealisationError: dt_s must be > 0, got {dt_s!r}")
        if not (math.isfinite(lowpass_hz) and lowpass_hz > 0.0):
            raise ValueError(f"MeasuredRealisationError: lowpass_hz must be > 0, got {lowpass_hz!r}")
        self._rows = rows
        self.n = len(rows)
        self.dt_s = float(dt_s)
        rate = 1.0 / self.dt_s
        self._filters = [lowpass2(min(lowpass_hz, 0.45 * rate), rate) for _ in rows]
        self.reset()

    def reset(self) -> None:
        """No error known (the start of tracking, another drive set)."""
        for f in self._filters:
            f.reset(0.0)
        zeros = [0.0] * self.n
        self._x1, self._x2 = list(zeros), list(zeros)
        self._seen = 0
        self.error = (list(zeros), list(zeros), list(zeros))

    def step(self, model_legs_m, measured_legs_m) -> tuple[list, list, list]:
        """One cycle: the model's and the drives' leg positions [m] for the same SYNC
        (sequences of 6). Returns (pose error, its rate, its acceleration), measured - model."""
        diff = []
        for r, x in zip(model_legs_m, measured_legs_m):
            d = float(x) - float(r)
            if not (d - d == 0.0):   # nan / inf or a missing report: hold
                return self.error
            diff.append(d)
        if len(diff) != 6:
            return self.error
        dt = self.dt_s
        x0 = [f(sum(c * d for c, d in zip(row, diff))) for f, row in zip(self._filters, self._rows)]
        x1, x2 = self._x1, self._x2
        seen = self._seen = min(self._seen + 1, 3)   # differences need one / two earlier samples
        zeros = [0.0] * self.n
        v = [(a - b) / dt for a, b in zip(x0, x1)] if seen >= 2 else zeros
        acc = [(a - 2.0 * b + c) / (dt * dt) for a, b, c in zip(x0, x1, x2)] if seen == 3 else zeros
        self._x2, self._x1 = x1, x0
        self.error = (x0, v, acc)
        return self.error
