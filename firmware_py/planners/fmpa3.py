"""3DOF-FMPA (paper section 4.2, Fig. 5): FMPA for the tilt, the pendulum for the translation.

The vehicle's signals (specific force f, pitch acceleration alpha1) are split at ``low_hz`` and
``mid_hz`` (3 Hz, what the platform can follow): low = LP(low_hz), mid = LP(mid_hz) - LP(low_hz).

- tilt: theta2'' = FMPA choice - alpha1_mid (the negated mid-range rotation of Fig. 5). The FMPA's
  search runs on the full model with the pendulum's translation and the mid-band feedforward held
  over its look-ahead, so it optimises the tilt it will really get.
- translation: the virtual pendulum (:mod:`.pendulum`), plus the rotation's push (below), minus
  the mid-band heave (z2'' gets -f_z,mid), both double-integrated with a return-to-centre spring
  at ``heave_return_hz`` so they cannot drift, plus the translation that turns the tray about the
  object's centre of mass (further below).

The rotation's push (``push_feedforward``, 1; 0: the paper's structure). A pitch acceleration
alpha1 of the vehicle pushes the object's centre of mass, (h0 + dz) above the base centre,
sideways with the specific force -(h0 + dz) alpha1; the translation y2'' = (h0 + dz) alpha1
cancels it outright. The pendulum also answers it (its pivot's force carries the same lever
arm), but as a second-order high-pass at its own 2 Hz: at 3 Hz its counter-acceleration is 0.92
of the push and 59 deg early, so it leaves 0.95 of it. Without this channel the tilt search
cancelled that remainder with gravity, which at 3 Hz takes 16 times the pitch in tilt: offline
(ideal loop, 1 mrad vehicle pitch at 3 Hz) the tray tilted 13.6 mrad for a force 0.93x the flat
tray's, and in the HIL the drives' errors on that motion made the object's force worse than on
a flat tray (a 3.1 Hz floor vibration: mu_peak 0.0167 against 0.0081). The channel takes
alpha1's band up to ``mid_hz`` (the low-pass the band split already runs, scaled by the quiet
gate's weight); with the pendulum's own share on top, the push at 2-3 Hz is left at 0.3-0.4, and
the same 1 mrad at 3 Hz takes 4.6 mrad of tilt for 0.29x. Measured (docs/PLANNERS.md): ideal wave
0.0296 -> 0.0213; on the tuning campaign vibration worst 2.35 -> 1.51 and ramps 0.194 -> 0.167
(median); a gain of 0.75 or a 0.3 Hz return did worse there, and the push on its full band (the
pendulum then seeing none of it) ran the wave into the stroke (HIL 0.13).

Do no harm (the quiet gate, ``quiet_gate_hz`` > 0): a :class:`~firmware_py.filters.QuietInput` (its SpectralGate) on
the vehicle's heave force f_z and the rotation's push at the object (h0 + dz) alpha1 above
``quiet_gate_hz`` (3 Hz) blends the planner's input from the input itself (gate open: what follows)
to its low band (``quiet_band_hz``, 0.7 Hz; gate closed) and scales the mid band by the same weight.
alpha1's low band is the derivative of the pitch rate's (``quiet_alpha1_from_omega1``): the
estimator differences alpha1 out of the gyro and re-initialises it at 0 when a shock trips its
outlier gate, so a low-pass of alpha1 itself could keep a false push for a second after a sill
(a 1 Hz low band at -1.9 rad/s^2 with the vehicle at rest again, and the tray tilted 0.12 rad
for it; docs/PLANNERS.md, "The gate's low band").
Rough floors, sills and vibration put a sustained band there that the 3 Hz drives cannot follow:
the FMPA's tilt search chased it at its full tilt acceleration, and what the drives made of that
was a low-frequency tilt wander of 10-40 mrad against a 5 mrad floor pitch (HIL vibration:100,
seed 100: mu_peak 0.150, unactuated 0.086; with the gate and the estimator's adaptive gate 0.086).
The paper's scenarios and smooth driving leave it open (their band, mostly the estimate's noise,
stays at or below 0.10 m/s^2 rms in the HIL, 0.09 on braking and ramps; the flat-tray runs of the
robustness campaign that it did not close, class-A floors below 1 m/s and 3-6 Hz vibrations, sit
at 0.12-0.25; in ideal simulation horizontal and wave are bit-identical with and without it). In ideal simulation, where the platform follows
everything, the gate gives up what a perfect platform could do (vibration:5 0.013 without the
gate, 0.038 with it, 0.037 unactuated): the gate describes the drives, not the physics.
The corner was 4 Hz until the setpoints' jerk limit rose to 20000 m/s^3; 3.5 Hz also catches
the 3.5-4 Hz band the output stage with its gate open realises at 2-2.5x (robustness campaign,
fmpa3: p90 of the ratio to the flat tray 1.19 -> 1.09, worst 2.83 -> 2.57, braking and ramps
unchanged; 2.5 Hz doubled the wave's mu on seeds 3-6, docs/PLANNERS.md). 3 Hz since the push
feedforward (above): the 3.5-4.7 Hz vibrations that a gate at 3.5 Hz left half open were made
worse by the push's 3 Hz channel, -115 deg off there (robustness campaign, fmpa3: vibration p90
1.305 -> 1.231, worst 1.655 -> 1.531, 9 worlds better and none worse; the paper's scenarios and
braking and ramps the same; before the push, 3 Hz was no better than 3.5).

Small motion is not chased (``small_signal_m_s2``, 0.15 m/s^2; 0: off): after the quiet gate, the
heave force f_z and the rotation's push (h0 + dz) alpha1 pass a
:class:`~firmware_py.filters.SmallSignalShrink`: each one's deviation from its slow baseline
(``small_signal_baseline_hz``, 0.1 Hz) is shrunk as e^3 / (e^2 + s^2), s the scale (the push's in
m/s^2 at the object, alpha1's s / (h0 + dz)). What is small against s (the estimate's noise, a weak
floor, a vibration's first cycles before the gate closes, its residue in the gate's low band) is
not answered; what is large (a sill, a start, the wave's pitch steps) passes nearly whole and,
unlike a low-pass, at once. Why: on a weak floor the flat tray's force is small, and chasing it
with 3 Hz drives, a 28 ms late pitch acceleration and the estimate's noise made it larger (HIL,
robustness campaign world 13, a class-A floor at 0.8 m/s: 1.43x the flat tray; a 3.7 Hz vibration
0.5 mrad strong: 1.53x, its peak in the fade-in before the gate closed, and 1.15x in the steady
state, the gate's low band chased). f_y (the vehicle's acceleration and slope) is left as it is:
shrinking it cost the slow small cases (ideal, a 0.1 mrad pitch at 1 Hz: 1.02x against 0.67x). In
the ideal loop no pitch of 0.1-1 mrad at 1-4 Hz is made worse than the flat tray by it; what it
gives up is the small motion's benefit (1 mrad at 1 Hz: 0.65x against 0.16x). Measured in
docs/PLANNERS.md ("Small motion is not chased").

Where we depart from the paper's figure, and why (measured with ``aac simulate``, ideal):

- The FMPA sees the input itself, not its low band. Our FMPA evaluates the full model including
  the pendulum's translation, which answers to the low + mid band; feeding it only the low band
  made its model of the object's force wrong, and any low-pass in front of it adds lag (a 3 Hz
  second-order low-pass delays by ~75 ms): horizontal mu_peak 0.06-0.10 that way, against 0.007.
- The tray turns about the object's centre of mass (``rotate_about_m``, default dz): with y2 =
  r sin theta2, z2 = r (1 - cos theta2) added, the object does not move when the tray turns, so the
  sideways push -dz theta2'' that limits every tilt-only planner (the right-half-plane zero at
  sqrt(g / dz), see :mod:`.fmpa`) is gone, and the FMPA can look ahead only 30-60 ms and act fast.
  This is what three degrees of freedom buy over one; set ``rotate_about_m = 0`` for the plain
  structure: with the default 30/60 ms look-ahead the search then runs away (horizontal 1.12),
  with the 1-DOF look-ahead (0.13, 0.17, 0.21 s) it gives horizontal 0.037, wave 0.065 (0.101 before
  small motion was not chased).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..cost import CostParams
from ..filters import QuietInput, SmallSignalShrink, check_quiet_gate, lowpass2
from ..model import ObjectParams, PlanarMotion
from ..platform import PlatformLimits
from .base import Planner, VehicleInput
from .fmpa import FmpaCore, FmpaParams, InputPredictor
from .pendulum import PendulumParams, PendulumPlanner

__all__ = ["Fmpa3Params", "Fmpa3Planner"]


@dataclass(frozen=True)
class Fmpa3Params:
    """Band split [Hz], the heave channel's return to centre [Hz], the height of the tray's turning
    point above its surface ``rotate_about_m`` [m] (omit: the object's centre of mass, dz); the FMPA
    and pendulum parts take their parameters from ``[planner.fmpa3.fmpa]`` and
    ``[planner.fmpa3.pendulum]`` (the FMPA here looks ahead 30 and 60 ms: without the sideways push
    nothing forces the look-ahead past 0.1 s).

    The quiet gate (module docstring): ``quiet_gate_hz`` its corner [Hz] (0: off),
    ``quiet_gate_m_s2`` the rms [m/s^2] of the band where it starts to close and where it is shut,
    ``quiet_band_hz`` the low band kept when shut [Hz], ``quiet_attack_s`` / ``quiet_release_s``
    how fast it closes and reopens [s], ``quiet_alpha1_from_omega1`` whether alpha1's low band is
    the derivative of the pitch rate's (true) or a low-pass of alpha1 itself (false).
    ``push_feedforward``: the share (>= 0) of the vehicle
    rotation's push at the object, (h0 + dz) alpha1 up to ``mid_hz``, that the translation takes
    directly (module docstring; 0: off). ``heave_return_hz`` returns both feedforwards (the push's
    and the heave's) to centre. ``small_signal_m_s2``: the scale [m/s^2] below which the heave
    force's and the push's deviations from their ``small_signal_baseline_hz`` [Hz] baseline are
    not chased (module docstring; 0: off)."""

    low_hz: float = 1.5
    mid_hz: float = 3.0
    heave_return_hz: float = 0.5
    rotate_about_m: float | None = None
    quiet_gate_hz: float = 3.0
    quiet_gate_m_s2: tuple[float, float] = (0.10, 0.16)
    quiet_band_hz: float = 0.7
    quiet_attack_s: float = 0.05
    quiet_release_s: float = 1.0
    quiet_alpha1_from_omega1: bool = True
    small_signal_m_s2: float = 0.15
    small_signal_baseline_hz: float = 0.1
    push_feedforward: float = 1.0
    fmpa: FmpaParams = field(default_factory=lambda: FmpaParams(horizon_points_s=(0.03, 0.06)))
    pendulum: PendulumParams = field(default_factory=PendulumParams)

    def __post_init__(self) -> None:
        if self.rotate_about_m is not None and not (math.isfinite(self.rotate_about_m) and self.rotate_about_m >= 0):
            raise ValueError(f"planner.fmpa3.rotate_about_m must be >= 0, got {self.rotate_about_m!r}")
        for name in ("low_hz", "mid_hz", "heave_return_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.fmpa3.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.small_signal_m_s2) and self.small_signal_m_s2 >= 0.0):
            raise ValueError(f"planner.fmpa3.small_signal_m_s2 must be a number >= 0 (0: off), "
                             f"got {self.small_signal_m_s2!r}")
        if not (math.isfinite(self.small_signal_baseline_hz) and self.small_signal_baseline_hz > 0.0):
            raise ValueError(f"planner.fmpa3.small_signal_baseline_hz must be a positive number, "
                             f"got {self.small_signal_baseline_hz!r}")
        if not (math.isfinite(self.push_feedforward) and self.push_feedforward >= 0.0):
            raise ValueError(f"planner.fmpa3.push_feedforward must be a number >= 0, got {self.push_feedforward!r}")
        check_quiet_gate("planner.fmpa3", self.quiet_gate_hz, self.quiet_gate_m_s2, self.quiet_band_hz,
                         self.quiet_attack_s, self.quiet_release_s)
        if not isinstance(self.quiet_alpha1_from_omega1, bool):
            raise ValueError(f"planner.fmpa3.quiet_alpha1_from_omega1 must be true or false, "
                             f"got {self.quiet_alpha1_from_omega1!r}")
        if self.low_hz >= self.mid_hz:
            raise ValueError(f"planner.fmpa3.low_hz ({self.low_hz}) must be below mid_hz ({self.mid_hz})")


class Fmpa3Planner(Planner):
    """Tilt by FMPA (on the input itself, with the mid-band rotation negated), translation by the
    pendulum (see the module docstring)."""

    name = "fmpa3"
    translates = True

    def __init__(self, params: Fmpa3Params = Fmpa3Params(), model: ObjectParams = ObjectParams(),
                 cost: CostParams = CostParams(), limits: PlatformLimits = PlatformLimits()):
        self.params = params
        self.model = model
        self.rotate_about_m = model.dz if params.rotate_about_m is None else params.rotate_about_m
        # the object's centre of mass above the base centre [m]: the rotation's push is this times alpha1
        self.lever_m = model.h0 + model.dz
        self.core = FmpaCore(params.fmpa, model, cost, limits)
        self.pendulum = PendulumPlanner(params.pendulum, model)

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        fs = 1.0 / dt_s
        p = self.params
        self.low = [lowpass2(min(p.low_hz, 0.45 * fs), fs) for _ in range(3)]
        self.mid = [lowpass2(min(p.mid_hz, 0.45 * fs), fs) for _ in range(3)]
        self.core.reset()
        self.pendulum.reset(dt_s)
        self.predictor = InputPredictor(dt_s, p.fmpa.rate_filter_hz)
        # the translation feedforward's reference (y, z) [m] and its rate (y', z') [m/s]: the
        # rotation's push (y) and the mid-band heave (z), each returned to centre
        self.feedforward_pos = (0.0, 0.0)
        self.feedforward_vel = (0.0, 0.0)
        # on (f_y, f_z, alpha1), gated on the heave force and the rotation's push; alpha1's low
        # band from the pitch rate's (quiet_alpha1_from_omega1). None: off
        self._quiet_from_omega1 = p.quiet_alpha1_from_omega1
        self.quiet = QuietInput.from_params(p, fs, 3, 2, (2,) if self._quiet_from_omega1 else ())
        # on (f_y, f_z, alpha1): the heave force and the rotation's push at the object; f_y (the
        # vehicle's own acceleration and slope) as it is. None: off
        small = p.small_signal_m_s2
        self.small = None if not small > 0.0 else SmallSignalShrink(
            (0.0, small, small / self.lever_m), p.small_signal_baseline_hz, fs)
        self._first = True

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        dt, p = self.dt_s, self.params
        x = (float(u.f_vehicle[0]), float(u.f_vehicle[1]), float(u.alpha1_rad_s2))
        if self._first:
            for filt, x0 in zip(self.low + self.mid, x + x):
                filt.reset(x0)
            self._first = False
        # Do no harm: where the vehicle's motion has a sustained band the drives cannot follow
        # (rough floors, sills, vibration), the planner sees only the input's low band and drops the
        # mid band, so it stops chasing what the tray cannot follow (see the module docstring).
        if self.quiet is not None:
            w, x = self.quiet.step(x, x[1], self.lever_m * x[2],
                                   integrals=(float(u.omega1_rad_s),) if self._quiet_from_omega1 else ())
        else:
            w = 1.0
        # ... and what is small against small_signal_m_s2 is not chased at all (module docstring)
        if self.small is not None:
            x = self.small.step(x)
            _, g_z, g_a = self.small.gain
        else:
            g_z = g_a = 1.0
        if w < 1.0 or self.small is not None:   # the rates go with their channels
            rate = u.f_vehicle_rate
            u = VehicleInput(u.t_s, np.array(x[:2]), u.omega1_rad_s, x[2],
                             None if rate is None else np.array([w * rate[0], w * g_z * rate[1]]),
                             None if u.alpha1_rate_rad_s3 is None else w * g_a * u.alpha1_rate_rad_s3)
        low = [filt(v) for filt, v in zip(self.low, x)]
        upto_mid = [filt(v) for filt, v in zip(self.mid, x)]
        mid = [w * (b - a) for a, b in zip(low, upto_mid)]
        # Translation: pendulum on low + mid; plus the rotation's push at the object's centre of mass
        # up to mid_hz (its sideways specific force -(h0 + dz) alpha1, which the pendulum answers
        # late: see the module docstring), minus the mid-band heave; both returned to centre.
        self.pendulum.drive_pendulum(u)
        w_c = 2.0 * math.pi * p.heave_return_hz
        (ff_y, ff_z), (ff_y_d, ff_z_d) = self.feedforward_pos, self.feedforward_vel
        push_acc = p.push_feedforward * self.lever_m * w * upto_mid[2]
        ff_acc = (push_acc - w_c * w_c * ff_y - 2.0 * w_c * ff_y_d,
                  -mid[1] - w_c * w_c * ff_z - 2.0 * w_c * ff_z_d)
        # Turning about a point r above the tray surface (default: the object's centre of mass, which
        # removes the sideways push -dz theta2'' and with it the tilt's bandwidth limit):
        # the platform adds y2 = r sin(theta2), z2 = r (1 - cos theta2).
        r = self.rotate_about_m
        th, th_d = float(state.q[2]), float(state.qd[2])
        c, s = math.cos(th), math.sin(th)
        pivot_pos = (r * s, r * (1.0 - c))
        pivot_vel = (r * c * th_d, r * s * th_d)
        trans = self.pendulum.translation_command(
            state, extra_acc=ff_acc, extra_pos=(pivot_pos[0] + ff_y, pivot_pos[1] + ff_z),
            extra_vel=(pivot_vel[0] + ff_y_d, pivot_vel[1] + ff_z_d))
        self.feedforward_pos = (ff_y + dt * (ff_y_d + 0.5 * ff_acc[0] * dt), ff_z + dt * (ff_z_d + 0.5 * ff_acc[1] * dt))
        self.feedforward_vel = (ff_y_d + dt * ff_acc[0], ff_z_d + dt * ff_acc[1])
        # Tilt: FMPA on the input itself (see the module docstring), with the translation and the mid-band
        # feedforward held over its look-ahead. The negated mid-band pitch acceleration cancels the
        # vehicle's mid-band rotation, so the search sees the vehicle's pitch acceleration as is.
        fy_rate, fz_rate, a1_rate = self.predictor.rates(u)
        feedforward = -mid[2]
        delta = self.core.choose(
            dt, x[0], x[1], fy_rate, fz_rate, float(u.omega1_rad_s), x[2], a1_rate, th, th_d,
            (float(state.q[0]) - pivot_pos[0], float(state.q[1]) - pivot_pos[1],
             float(state.qd[0]) - pivot_vel[0], float(state.qd[1]) - pivot_vel[1],
             float(trans[0]), float(trans[1])),
            theta2_dd_offset=feedforward, rotate_about_m=r,
        )
        alpha = delta + feedforward
        pivot_acc = (r * (c * alpha - s * th_d * th_d), r * (s * alpha + c * th_d * th_d))
        return np.array([trans[0] + pivot_acc[0], trans[1] + pivot_acc[1], alpha])

    def diagnostics(self) -> dict:
        return {**self.core.diagnostics(),
                "quiet_gate_open_min": 1.0 if self.quiet is None else self.quiet.open_min}
