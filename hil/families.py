"""Generated scenario families: seeded vehicle motions for campaigns (issue 8, item 6).

A family scenario is named ``FAMILY:SEED`` (``rough:7``, ``sill:3``, ``vibration:0``, ``accel:12``,
``ramp:5``; the 3-D families ``turn:4``, ``sill-left:3``, ``sill-right:3``): the family's parameters come from the configuration's ``[scenario.FAMILY]`` table
(frozen dataclasses below, every key with a documented default), the seed (an integer >= 0) draws
what is random in it. The same seed and parameters give the same trajectory, bit for bit, on any
machine (numpy's PCG64 stream seeded by ``SeedSequence([seed, family salt])``, so ``rough:7`` and
``sill:7`` are independent draws).

Families:

- ``rough``: a random floor with an ISO 8608 displacement spectrum
  ``Gd(n) = Gd(n0) (n / n0)^-w`` (n0 = 0.1 cycles/m, w = 2), classes A..H (class A: Gd(n0) =
  16e-6 m^3, each class four times the one before). The floor is a sum of ``components`` cosines at
  log-spaced spatial frequencies in [n_min, n_max] with random phases (harmonic superposition, the
  standard way to synthesise an ISO 8608 profile), each of amplitude ``sqrt(2 Gd(n_i) dn_i)``; it
  fades in smoothly after a level lead-in.
- ``sill``: door sills (a flat top, ``top_m`` > 0) or cable protectors (``top_m`` = 0): a bump of
  ``height_m`` and total length ``length_m`` whose ramps are quintic smoothsteps (the tyre rounds
  the edges; curvature continuous, so the vehicle's acceleration is continuous).
- ``vibration``: the floor (or the vehicle standing on it) vibrates in pitch and heave at
  ``frequency_hz``, random phases, a smooth onset.
- ``accel``: accelerate to ``v_max_m_s`` and brake to rest on a level floor with random peak
  acceleration / deceleration and jerk; each change of acceleration is a raised-cosine, so the
  jerk is continuous and its peak is the drawn jerk.
- ``ramp``: a ramp up (or down) of ``slope_deg`` with smooth transitions of ``transition_m``
  (quintic smoothstep in slope) at the foot and at the top, then a level plateau.

The floor families (rough, sill, ramp) drive a two-axle, four-wheel vehicle at constant horizontal
speed over the floor profile z(x) (:func:`four_wheel_motion`): axles ``wheelbase_m`` apart, wheels
``track_m`` apart on each axle, the base centre midway between them; each axle's height is the mean
of its two wheels', each side's the mean of its two wheels'; heave = the mean of the axle
heights, pitch = atan((z_front - z_rear) / wheelbase), roll = atan((z_left - z_right) / track)
(horizontal wheel separations are taken as the wheelbase and track: slopes are small). The planar
families lay the profile under both sides (roll 0: the planar motion). The 3-D families
``sill-left`` and ``sill-right`` are the ``sill`` family's bumps (the same seed draws the same
bumps) under the left or right wheels only, which rolls the vehicle as well
(:class:`hil.scenarios3d.FloorDrive3D`); ``turn`` is the built-in turn with a random radius,
speed and direction (:class:`hil.scenarios3d.TurnFamily`, ``[scenario.turn-family]``). The 3-D
families run through the 3-D path only (``hil.scenarios3d.load_scenario3d``); the planar
``load_scenario`` refuses them with a message that says so. Positions and their first two time
derivatives are analytic (no numerical differentiation): every trajectory is C2 or smoother.

``spread`` (rough has none: its randomness is the spectrum) draws each geometric or dynamic
parameter uniformly in ``value * [1 - spread, 1 + spread]`` per seed; ``spread = 0`` makes them
exact (only phases and positions stay random), which is what a campaign factor sweeping, e.g.,
``scenario.sill.height_m`` usually wants.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "FAMILY_NAMES", "FAMILY3D_NAMES", "ISO8608_GD_N0_M3", "ISO8608_N0_CYCLES_M", "four_wheel_motion",
    "family_table", "is_family3d",
    "RoughParams", "SillParams", "VibrationParams", "AccelParams", "RampParams", "FamilyParams",
    "iso8608_psd", "parse_family_spec", "make_family",
]

ISO8608_N0_CYCLES_M = 0.1
"""ISO 8608's reference spatial frequency n0 [cycles/m]."""

ISO8608_GD_N0_M3 = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}
"""Geometric mean of each ISO 8608 class's Gd(n0) [m^3]: A 16e-6, B 64e-6, C 256e-6, ..."""

_SALT = {"rough": 0x5EED01, "sill": 0x5EED02, "vibration": 0x5EED03, "accel": 0x5EED04, "ramp": 0x5EED05,
         "turn": 0x5EED06}


def _fail(msg: str):
    # ScenarioError lives in hil.vehicle, which imports this module's parameter classes; import it
    # where it is raised so that either module can be imported first.
    from hil.vehicle import ScenarioError

    return ScenarioError(msg)


def _check(section: str, positive: dict | None = None, nonneg: dict | None = None) -> None:
    for name, v in (positive or {}).items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise _fail(f"scenario.{section}.{name} must be a positive number, got {v!r}")
    for name, v in (nonneg or {}).items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise _fail(f"scenario.{section}.{name} must be a finite number >= 0, got {v!r}")


def _check_spread(section: str, spread: float) -> None:
    _check(section, nonneg={"spread": spread})
    if spread >= 1.0:
        raise _fail(f"scenario.{section}.spread must lie in [0, 1), got {spread!r}")


# ---------------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class RoughParams:
    """``[scenario.rough]``: a random ISO 8608 floor driven at constant speed.

    iso_class: ISO 8608 class "A".."H" (Gd(n0) = 16e-6 m^3 x 4^i; A..C are the road classes a
        campaign sweeps; a good factory floor is smoother than class A). gd_n0_m3 > 0 overrides it.
    waviness: the spectrum's exponent w (ISO 8608: 2).
    speed_m_s: horizontal speed [m/s] (1.5: a brisk AGV).
    wheelbase_m: distance between the axles [m]; it filters the profile into pitch and heave.
    n_min_cycles_m / n_max_cycles_m: the synthesised band [cycles/m] (20 m to 0.2 m wavelength:
        longer waves hardly pitch a 0.8 m vehicle, shorter ones are swallowed by the tyres).
    components: number of cosines (log-spaced frequencies, each drawn inside its band).
    lead_in_m: level floor before the profile starts [m]; fade_m: its smooth fade-in [m].
    duration_s: run length [s].
    """

    iso_class: str = "A"
    gd_n0_m3: float = 0.0
    waviness: float = 2.0
    speed_m_s: float = 1.5
    wheelbase_m: float = 0.8
    n_min_cycles_m: float = 0.05
    n_max_cycles_m: float = 5.0
    components: int = 200
    lead_in_m: float = 1.0
    fade_m: float = 1.0
    duration_s: float = 10.0

    def validate(self) -> "RoughParams":
        if self.iso_class not in ISO8608_GD_N0_M3:
            raise _fail(f"scenario.rough.iso_class must be one of {', '.join(ISO8608_GD_N0_M3)}, "
                        f"got {self.iso_class!r}")
        _check("rough", positive=dict(waviness=self.waviness, speed_m_s=self.speed_m_s,
                                      wheelbase_m=self.wheelbase_m, n_min_cycles_m=self.n_min_cycles_m,
                                      n_max_cycles_m=self.n_max_cycles_m, fade_m=self.fade_m,
                                      duration_s=self.duration_s),
               nonneg=dict(gd_n0_m3=self.gd_n0_m3, lead_in_m=self.lead_in_m))
        if self.n_max_cycles_m <= self.n_min_cycles_m:
            raise _fail("scenario.rough.n_max_cycles_m must exceed n_min_cycles_m")
        if isinstance(self.components, bool) or not isinstance(self.components, int) or not 1 <= self.components <= 5000:
            raise _fail(f"scenario.rough.components must be an integer in [1, 5000], got {self.components!r}")
        return self

    @property
    def gd_n0(self) -> float:
        """Gd(n0) [m^3] in use."""
        return self.gd_n0_m3 if self.gd_n0_m3 > 0 else ISO8608_GD_N0_M3[self.iso_class]


@dataclass(frozen=True)
class SillParams:
    """``[scenario.sill]``: door sills or cable protectors crossed at constant speed.

    height_m: bump height [m] (8 mm: a door sill); length_m: its total length along the path [m]
        (0.20 with a 4 cm top: 8 cm ramps, a bevelled sill under a small tyre; a sharp edge under
        a 10 cm wheel is nearer 4 cm and lifts a loose object off at 0.8 m/s);
    top_m: the flat top within it [m] (0: a cable protector, a hump); the two ramps share the rest.
    speed_m_s: horizontal speed [m/s]; wheelbase_m: axle distance [m]; track_m: the distance
        between the left and right wheels [m] (``sill-left`` / ``sill-right`` only: a bump under
        one side rolls the vehicle by about height / (2 track) while one axle is on it, height /
        track while both are).
    count: number of bumps; first_m: where the first one starts [m] (the front axle starts at
        wheelbase / 2 ahead of the vehicle's origin at x = 0); spacing_m: between bump starts [m]
        (the seed adds up to half a spacing).
    spread: relative random jitter of height, length and top per bump (see the module doc).
    duration_s: run length [s].
    """

    height_m: float = 0.008
    length_m: float = 0.20
    top_m: float = 0.04
    speed_m_s: float = 0.8
    wheelbase_m: float = 0.8
    track_m: float = 0.6
    count: int = 1
    first_m: float = 1.0
    spacing_m: float = 3.0
    spread: float = 0.25
    duration_s: float = 5.0

    def validate(self) -> "SillParams":
        _check("sill", positive=dict(height_m=self.height_m, length_m=self.length_m,
                                     speed_m_s=self.speed_m_s, wheelbase_m=self.wheelbase_m,
                                     track_m=self.track_m, spacing_m=self.spacing_m,
                                     duration_s=self.duration_s),
               nonneg=dict(top_m=self.top_m, first_m=self.first_m))
        _check_spread("sill", self.spread)
        if self.top_m >= self.length_m:
            raise _fail(f"scenario.sill.top_m ({self.top_m!r}) must be shorter than length_m ({self.length_m!r})")
        if isinstance(self.count, bool) or not isinstance(self.count, int) or not 1 <= self.count <= 1000:
            raise _fail(f"scenario.sill.count must be an integer in [1, 1000], got {self.count!r}")
        return self


@dataclass(frozen=True)
class VibrationParams:
    """``[scenario.vibration]``: the floor vibrates in pitch and heave.

    frequency_hz: vibration frequency [Hz] (8 Hz: machinery on a suspended floor, or the AGV's own
        suspension mode); amplitude_pitch_rad / amplitude_heave_m: amplitudes [rad], [m]
        (0.5 mrad and 0.3 mm: about 1.3 rad/s^2 and 0.8 m/s^2 peak at 8 Hz).
    speed_m_s: horizontal speed while it vibrates [m/s] (0: standing at a station).
    start_s / fade_s: the vibration's onset and its smooth fade-in [s].
    spread: relative random jitter of frequency and amplitudes; the phases are always random.
    duration_s: run length [s].
    """

    frequency_hz: float = 8.0
    amplitude_pitch_rad: float = 0.0005
    amplitude_heave_m: float = 0.0003
    speed_m_s: float = 0.0
    start_s: float = 0.5
    fade_s: float = 0.5
    spread: float = 0.2
    duration_s: float = 5.0

    def validate(self) -> "VibrationParams":
        _check("vibration", positive=dict(frequency_hz=self.frequency_hz, fade_s=self.fade_s,
                                          duration_s=self.duration_s),
               nonneg=dict(amplitude_pitch_rad=self.amplitude_pitch_rad,
                           amplitude_heave_m=self.amplitude_heave_m, speed_m_s=self.speed_m_s,
                           start_s=self.start_s))
        _check_spread("vibration", self.spread)
        return self


@dataclass(frozen=True)
class AccelParams:
    """``[scenario.accel]``: accelerate from rest to a speed, cruise, brake to rest (level floor).

    t0_s: rest before starting [s]; accel_m_s2 / brake_m_s2: peak acceleration and deceleration
        [m/s^2] (positive numbers); jerk_m_s3: peak jerk of every change of acceleration [m/s^3];
    v_max_m_s: cruise speed [m/s] (the peak is lowered when it cannot be reached);
    cruise_s: time at cruise speed [s]; spread: relative random jitter of the peaks, the jerk and
        the speed; duration_s: run length [s] (0: up to 1 s after the stop).
    """

    t0_s: float = 1.0
    accel_m_s2: float = 1.5
    brake_m_s2: float = 2.0
    jerk_m_s3: float = 5.0
    v_max_m_s: float = 1.5
    cruise_s: float = 1.0
    spread: float = 0.3
    duration_s: float = 0.0

    def validate(self) -> "AccelParams":
        _check("accel", positive=dict(accel_m_s2=self.accel_m_s2, brake_m_s2=self.brake_m_s2,
                                      jerk_m_s3=self.jerk_m_s3, v_max_m_s=self.v_max_m_s),
               nonneg=dict(t0_s=self.t0_s, cruise_s=self.cruise_s, duration_s=self.duration_s))
        _check_spread("accel", self.spread)
        return self


@dataclass(frozen=True)
class RampParams:
    """``[scenario.ramp]``: a ramp with smooth transitions, then a level plateau.

    slope_deg: the ramp's slope [deg] (negative: down); transition_m: length over which the slope
        changes at the foot and at the top (quintic smoothstep) [m]; length_m: horizontal length
        between the transitions' centres [m]; start_m: where the foot's transition starts [m];
    speed_m_s: horizontal speed [m/s]; wheelbase_m: axle distance [m];
    spread: relative random jitter of slope and transition length; duration_s: run length [s].
    """

    slope_deg: float = 4.0
    transition_m: float = 0.6
    length_m: float = 3.0
    start_m: float = 1.0
    speed_m_s: float = 1.0
    wheelbase_m: float = 0.8
    spread: float = 0.2
    duration_s: float = 8.0

    def validate(self) -> "RampParams":
        if not (isinstance(self.slope_deg, (int, float)) and math.isfinite(self.slope_deg)
                and abs(self.slope_deg) < 30.0):
            raise _fail(f"scenario.ramp.slope_deg must lie in (-30, 30), got {self.slope_deg!r}")
        _check("ramp", positive=dict(transition_m=self.transition_m, length_m=self.length_m,
                                     speed_m_s=self.speed_m_s, wheelbase_m=self.wheelbase_m,
                                     duration_s=self.duration_s),
               nonneg=dict(start_m=self.start_m))
        _check_spread("ramp", self.spread)
        if self.transition_m > self.length_m:
            raise _fail("scenario.ramp.transition_m must not exceed length_m")
        return self


@dataclass(frozen=True)
class FamilyParams:
    """The families' tables, one per family (held by ``hil.vehicle.ScenarioParams``)."""

    rough: RoughParams = field(default_factory=RoughParams)
    sill: SillParams = field(default_factory=SillParams)
    vibration: VibrationParams = field(default_factory=VibrationParams)
    accel: AccelParams = field(default_factory=AccelParams)
    ramp: RampParams = field(default_factory=RampParams)


FAMILY_NAMES = ("rough", "sill", "vibration", "accel", "ramp")
"""The planar families (hil.vehicle.load_scenario plays them)."""

FAMILY3D_NAMES = ("turn", "sill-left", "sill-right")
"""The 3-D families (hil.scenarios3d.load_scenario3d plays them)."""

_TABLE = {"turn": "turn_family", "sill-left": "sill", "sill-right": "sill"}


def family_table(name: str) -> str:
    """The ``[scenario.X]`` table (field name) a family reads: its own name, ``sill`` for
    sill-left / sill-right, ``turn_family`` (``[scenario.turn-family]``) for turn."""
    return _TABLE.get(name, name)


def is_family3d(spec: str) -> bool:
    """Whether ``spec`` is ``FAMILY:SEED`` of a 3-D family (no error for anything else)."""
    m = _SPEC.match(spec.strip())
    return m is not None and m.group(1) in FAMILY3D_NAMES


# ---------------------------------------------------------------------------------- helpers


def iso8608_psd(n_cycles_m, gd_n0_m3: float, waviness: float = 2.0) -> np.ndarray:
    """ISO 8608 displacement PSD Gd(n) [m^3] (one-sided, per cycles/m) at spatial frequencies n."""
    n = np.asarray(n_cycles_m, dtype=float)
    return gd_n0_m3 * (n / ISO8608_N0_CYCLES_M) ** (-waviness)


def _smoothstep(u):
    """Quintic smoothstep S(u) = 6u^5 - 15u^4 + 10u^3 on [0, 1] (0 before, 1 after), S' and S''."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    s = u**3 * (10.0 + u * (-15.0 + 6.0 * u))
    s1 = 30.0 * u**2 * (1.0 - u) ** 2
    s2 = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    return s, s1, s2


def _smoothstep_integral(u):
    """Integral of S from 0 to u (u^6 - 3u^5 + 2.5u^4 on [0, 1], 0 before, u - 0.5 after)."""
    u = np.asarray(u, dtype=float)
    c = np.clip(u, 0.0, 1.0)
    inside = c**4 * (2.5 + c * (-3.0 + c))
    return np.where(u > 1.0, u - 0.5, inside)


def _jitter(rng: np.random.Generator, value: float, spread: float) -> float:
    """value * U(1 - spread, 1 + spread), drawn even when spread = 0 (keeps the stream aligned)."""
    return float(value * (1.0 + spread * (2.0 * rng.random() - 1.0)))


def _rng(family: str, seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), _SALT[family]]))


def _motion(q, qd, qdd):
    from firmware_py.model import PlanarMotion

    return PlanarMotion(np.stack(q, -1), np.stack(qd, -1), np.stack(qdd, -1))


def _atan_derivatives(u, ud, udd):
    """atan(u) and its time derivatives from u, u', u''."""
    s = 1.0 + u * u
    return np.arctan(u), ud / s, udd / s - 2.0 * u * ud * ud / (s * s)


def four_wheel_motion(v: float, wheelbase_m: float, track_m: float, front_left, front_right, rear_left,
                      rear_right):
    """Heave, pitch and roll of a four-wheel vehicle driven at horizontal speed v [m/s] over the
    floor, each a triple (value, d/dt, d2/dt2) [m or rad and their rates].

    Each wheel's argument is the floor under it, (z, dz/dx, d2z/dx2) [m, -, 1/m] along the path;
    the time derivatives follow from x' = v. Axle heights and side heights are the means of their
    two wheels; heave = the axles' mean, pitch = atan((z_front - z_rear) / wheelbase), roll =
    atan((z_left - z_right) / track) (positive: the left side high, the vehicle's normal tilted
    to its right, +x). The same profile under both sides gives roll 0 and the planar motion bit
    for bit (the mean of two equal floats is exact).
    """
    zf = [0.5 * (a + b) for a, b in zip(front_left, front_right)]
    zr = [0.5 * (a + b) for a, b in zip(rear_left, rear_right)]
    heave = (0.5 * (zf[0] + zr[0]), 0.5 * v * (zf[1] + zr[1]), 0.5 * v * v * (zf[2] + zr[2]))
    pitch = _atan_derivatives((zf[0] - zr[0]) / wheelbase_m, v * (zf[1] - zr[1]) / wheelbase_m,
                              v * v * (zf[2] - zr[2]) / wheelbase_m)
    zl = [0.5 * (a + b) for a, b in zip(front_left, rear_left)]
    zs = [0.5 * (a + b) for a, b in zip(front_right, rear_right)]
    roll = _atan_derivatives((zl[0] - zs[0]) / track_m, v * (zl[1] - zs[1]) / track_m,
                             v * v * (zl[2] - zs[2]) / track_m)
    return heave, pitch, roll


# ---------------------------------------------------------------------------------- trajectories

from hil.vehicle import VehicleTrajectory  # noqa: E402  (after the parameter classes: see _fail)


class _FamilyTrajectory(VehicleTrajectory):
    family: str = ""
    defined_past_end = True   # the floor, the vibration, the speed profile go on past duration_s

    def __init__(self, params, seed: int) -> None:
        params.validate()
        self.p = params
        self.seed = int(seed)
        self.name = f"{self.family}:{self.seed}"
        self.t_end_s = float(params.duration_s)

    def params(self) -> dict:
        return {"family": self.family, "seed": self.seed, **asdict(self.p), **self.drawn()}

    def drawn(self) -> dict:
        """What the seed drew (for summary.json)."""
        return {}


class FloorDrive(_FamilyTrajectory):
    """A two-axle, four-wheel vehicle at constant horizontal speed over a floor profile z(x)
    (module doc, :func:`four_wheel_motion`); the planar families have the profile under both sides."""

    speed_m_s: float
    wheelbase_m: float
    track_m: float = 0.6

    def floor(self, x_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The floor's height z(x) [m] and its derivatives dz/dx, d2z/dx2 at positions x [m]."""
        raise NotImplementedError

    def floor_motion(self, t_s, side: str = "both"):
        """(y [m], heave, pitch, roll) at times t with the profile under ``side``'s wheels
        ("both", "left" or "right"; the other side on level floor); each of heave, pitch, roll a
        (value, d/dt, d2/dt2) triple."""
        t = np.asarray(t_s, dtype=float)
        y = self.speed_m_s * t
        front = self.floor(y + 0.5 * self.wheelbase_m)
        rear = self.floor(y - 0.5 * self.wheelbase_m)
        if side == "both":
            wheels = (front, front, rear, rear)
        else:
            level = (np.zeros_like(t),) * 3
            wheels = (front, level, rear, level) if side == "left" else (level, front, level, rear)
        return (y,) + four_wheel_motion(self.speed_m_s, self.wheelbase_m, self.track_m, *wheels)

    def sample(self, t_s):
        t = np.asarray(t_s, dtype=float)
        y, heave, pitch, _ = self.floor_motion(t)
        zero = np.zeros_like(t)
        v = self.speed_m_s
        return _motion((y, heave[0], pitch[0]), (zero + v, heave[1], pitch[1]), (zero, heave[2], pitch[2]))


class RoughFloor(FloorDrive):
    family = "rough"

    def __init__(self, p: RoughParams, seed: int) -> None:
        super().__init__(p, seed)
        self.speed_m_s, self.wheelbase_m = p.speed_m_s, p.wheelbase_m
        rng = _rng("rough", seed)
        edges = np.geomspace(p.n_min_cycles_m, p.n_max_cycles_m, p.components + 1)
        dn = np.diff(edges)
        n = edges[:-1] + dn * rng.random(p.components)
        self.n_cycles_m = n
        self.amplitude_m = np.sqrt(2.0 * iso8608_psd(n, p.gd_n0, p.waviness) * dn)
        self.phase_rad = rng.uniform(0.0, 2.0 * math.pi, p.components)
        self._k = 2.0 * math.pi * n

    def drawn(self) -> dict:
        return {"gd_n0_used_m3": self.p.gd_n0,
                "rms_m": float(np.sqrt(0.5 * np.sum(self.amplitude_m**2)))}

    def profile(self, x_m):
        """The unwindowed random profile and its two derivatives (for the spectrum test)."""
        x = np.asarray(x_m, dtype=float)
        flat = x.ravel()
        out = [np.empty_like(flat) for _ in range(3)]
        k, a = self._k, self.amplitude_m
        for i in range(0, flat.size, 2048):  # chunks bound the (points x components) temporary
            arg = np.outer(flat[i:i + 2048], k) + self.phase_rad
            c, s = np.cos(arg), np.sin(arg)
            out[0][i:i + 2048] = c @ a
            out[1][i:i + 2048] = -(s @ (a * k))
            out[2][i:i + 2048] = -(c @ (a * k * k))
        return tuple(o.reshape(x.shape) for o in out)

    def floor(self, x_m):
        p = self.p
        z, z1, z2 = self.profile(x_m)
        w, w1, w2 = _smoothstep((np.asarray(x_m, dtype=float) - p.lead_in_m) / p.fade_m)
        w1, w2 = w1 / p.fade_m, w2 / p.fade_m**2
        return w * z, w1 * z + w * z1, w2 * z + 2.0 * w1 * z1 + w * z2


class SillCrossing(FloorDrive):
    family = "sill"

    def __init__(self, p: SillParams, seed: int) -> None:
        super().__init__(p, seed)
        self.speed_m_s, self.wheelbase_m, self.track_m = p.speed_m_s, p.wheelbase_m, p.track_m
        rng = _rng("sill", seed)
        bumps = []
        x0 = p.first_m
        for i in range(p.count):
            start = x0 + (i * p.spacing_m) + 0.5 * p.spacing_m * rng.random()
            height = _jitter(rng, p.height_m, p.spread)
            length = _jitter(rng, p.length_m, p.spread)
            top = min(_jitter(rng, p.top_m, p.spread), 0.9 * length)
            bumps.append((start, height, length, top))
        self.bumps = bumps  # (start_m, height_m, length_m, top_m)

    def drawn(self) -> dict:
        return {"bumps": [dict(zip(("start_m", "height_m", "length_m", "top_m"), b)) for b in self.bumps]}

    def floor(self, x_m):
        x = np.asarray(x_m, dtype=float)
        z, z1, z2 = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
        for start, h, length, top in self.bumps:
            ramp = 0.5 * (length - top)
            for sign, at in ((1.0, start), (-1.0, start + ramp + top)):
                s, s1, s2 = _smoothstep((x - at) / ramp)
                z += sign * h * s
                z1 += sign * h * s1 / ramp
                z2 += sign * h * s2 / ramp**2
        return z, z1, z2


class RampDrive(FloorDrive):
    family = "ramp"

    def __init__(self, p: RampParams, seed: int) -> None:
        super().__init__(p, seed)
        self.speed_m_s, self.wheelbase_m = p.speed_m_s, p.wheelbase_m
        rng = _rng("ramp", seed)
        self.slope_deg = _jitter(rng, p.slope_deg, p.spread)
        self.transition_m = min(_jitter(rng, p.transition_m, p.spread), p.length_m)

    def drawn(self) -> dict:
        return {"slope_deg_drawn": self.slope_deg, "transition_m_drawn": self.transition_m}

    def floor(self, x_m):
        x = np.asarray(x_m, dtype=float)
        g, lt = math.tan(math.radians(self.slope_deg)), self.transition_m
        foot, top = self.p.start_m, self.p.start_m + self.p.length_m
        z = np.zeros_like(x); z1 = np.zeros_like(x); z2 = np.zeros_like(x)
        for sign, at in ((1.0, foot), (-1.0, top)):
            u = (x - at) / lt
            s, s1, _ = _smoothstep(u)
            z += sign * g * lt * _smoothstep_integral(u)
            z1 += sign * g * s
            z2 += sign * g * s1 / lt
        return z, z1, z2


class FloorVibration(_FamilyTrajectory):
    family = "vibration"

    def __init__(self, p: VibrationParams, seed: int) -> None:
        super().__init__(p, seed)
        rng = _rng("vibration", seed)
        self.frequency_hz = _jitter(rng, p.frequency_hz, p.spread)
        self.amp_pitch = _jitter(rng, p.amplitude_pitch_rad, p.spread)
        self.amp_heave = _jitter(rng, p.amplitude_heave_m, p.spread)
        self.phase_pitch, self.phase_heave = rng.uniform(0.0, 2.0 * math.pi, 2)

    def drawn(self) -> dict:
        return {"frequency_hz_drawn": self.frequency_hz, "amplitude_pitch_rad_drawn": self.amp_pitch,
                "amplitude_heave_m_drawn": self.amp_heave,
                "phase_pitch_rad": float(self.phase_pitch), "phase_heave_rad": float(self.phase_heave)}

    def sample(self, t_s):
        t = np.asarray(t_s, dtype=float)
        p = self.p
        w = 2.0 * math.pi * self.frequency_hz
        e, e1, e2 = _smoothstep((t - p.start_s) / p.fade_s)
        e1, e2 = e1 / p.fade_s, e2 / p.fade_s**2

        def channel(amp, phase):
            s, c = np.sin(w * t + phase), np.cos(w * t + phase)
            f, f1, f2 = amp * s, amp * w * c, -amp * w * w * s
            return e * f, e1 * f + e * f1, e2 * f + 2.0 * e1 * f1 + e * f2

        z, z1, z2 = channel(self.amp_heave, self.phase_heave)
        th, th1, th2 = channel(self.amp_pitch, self.phase_pitch)
        zero = np.zeros_like(t)
        return _motion((p.speed_m_s * t, z, th), (zero + p.speed_m_s, z1, th1), (zero, z2, th2))


class AccelBrake(_FamilyTrajectory):
    """Piecewise a(t) = alpha + beta cos(omega tau) segments, integrated analytically."""

    family = "accel"

    def __init__(self, p: AccelParams, seed: int) -> None:
        super().__init__(p, seed)
        rng = _rng("accel", seed)
        self.accel = _jitter(rng, p.accel_m_s2, p.spread)
        self.brake = _jitter(rng, p.brake_m_s2, p.spread)
        self.jerk = _jitter(rng, p.jerk_m_s3, p.spread)
        self.v_max = _jitter(rng, p.v_max_m_s, p.spread)
        segments = []  # (t_start, T, alpha, beta, omega)
        t = p.t0_s
        for peak in (self.accel, -self.brake):
            a = abs(peak)
            rise = math.pi * a / (2.0 * self.jerk)   # raised-cosine rise: max jerk = pi a / (2 T)
            if a * rise > self.v_max:                # the speed is reached before the peak
                a = math.sqrt(2.0 * self.jerk * self.v_max / math.pi)
                rise = math.pi * a / (2.0 * self.jerk)
            hold = max(0.0, self.v_max / a - rise)
            sgn = math.copysign(1.0, peak)
            om = math.pi / rise
            segments.append((t, rise, sgn * a / 2, -sgn * a / 2, om)); t += rise
            segments.append((t, hold, sgn * a, 0.0, 0.0)); t += hold
            segments.append((t, rise, sgn * a / 2, sgn * a / 2, om)); t += rise
            if peak > 0:
                segments.append((t, p.cruise_s, 0.0, 0.0, 0.0)); t += p.cruise_s
        self.t_stop_s = t
        if p.duration_s <= 0:
            self.t_end_s = t + 1.0
        # starting velocity and position of each segment
        seg = []
        v0 = x0 = 0.0
        for (ts, dur, al, be, om) in segments:
            seg.append((ts, dur, al, be, om, v0, x0))
            v1, x1 = self._integrate(dur, al, be, om, v0, x0)
            v0, x0 = v1, x1
        self._seg = seg
        self._final = (t, v0, x0)

    @staticmethod
    def _integrate(tau, al, be, om, v0, x0):
        if om == 0.0:
            return v0 + al * tau, x0 + v0 * tau + 0.5 * al * tau * tau
        v = v0 + al * tau + be * np.sin(om * tau) / om
        x = x0 + v0 * tau + 0.5 * al * tau * tau + be * (1.0 - np.cos(om * tau)) / om**2
        return v, x

    def drawn(self) -> dict:
        return {"accel_m_s2_drawn": self.accel, "brake_m_s2_drawn": self.brake,
                "jerk_m_s3_drawn": self.jerk, "v_max_m_s_drawn": self.v_max, "t_stop_s": self.t_stop_s}

    def sample(self, t_s):
        t = np.asarray(t_s, dtype=float)
        y = np.zeros_like(t); v = np.zeros_like(t); a = np.zeros_like(t)
        t_final, v_final, x_final = self._final
        after = t >= t_final
        y = np.where(after, x_final + v_final * (t - t_final), y)
        v = np.where(after, v_final, v)
        for ts, dur, al, be, om, v0, x0 in self._seg:
            inside = (t >= ts) & (t < ts + dur)
            if not inside.any():
                continue
            tau = t[inside] - ts
            vi, xi = self._integrate(tau, al, be, om, v0, x0)
            y[inside], v[inside] = xi, vi
            a[inside] = al + be * np.cos(om * tau)
        zero = np.zeros_like(t)
        return _motion((y, zero, zero), (v, zero, zero), (a, zero, zero))


_CLASSES = {"rough": RoughFloor, "sill": SillCrossing, "vibration": FloorVibration,
            "accel": AccelBrake, "ramp": RampDrive}

_SPEC = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*):(.*)$")


def parse_family_spec(spec: str) -> tuple[str, int] | None:
    """``"rough:7"`` -> ("rough", 7); None when ``spec`` has no ``NAME:`` form; a ScenarioError
    for an unknown family or a seed that is not an integer >= 0."""
    m = _SPEC.match(spec.strip())
    if m is None:
        return None
    name, seed_text = m.group(1), m.group(2).strip()
    if name not in _CLASSES and name not in FAMILY3D_NAMES:
        raise _fail(f"unknown scenario family {name!r} in {spec!r} (families: "
                    f"{', '.join(FAMILY_NAMES + FAMILY3D_NAMES)}; syntax FAMILY:SEED, e.g. rough:7)")
    if not re.fullmatch(r"\d+", seed_text):
        raise _fail(f"scenario {spec!r}: the seed must be an integer >= 0 (syntax FAMILY:SEED, e.g. {name}:7)")
    return name, int(seed_text)


def make_family(name: str, seed: int, params: FamilyParams = FamilyParams()) -> VehicleTrajectory:
    """The planar family ``name``'s trajectory for ``seed`` with its parameters from ``params``
    (a 3-D family: a ScenarioError that points to the 3-D path)."""
    if name in FAMILY3D_NAMES:
        raise _fail(f"scenario {name}:{seed} is a 3-D family (it turns or rolls the vehicle): the planar "
                    f"runner cannot play it; aac simulate runs it through the 3-D path "
                    f"(hil.scenarios3d.load_scenario3d)")
    if name not in _CLASSES:
        raise _fail(f"unknown scenario family {name!r} (families: {', '.join(FAMILY_NAMES)})")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _fail(f"scenario {name}: the seed must be an integer >= 0, got {seed!r}")
    return _CLASSES[name](getattr(params, name), seed)
