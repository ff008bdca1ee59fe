"""3-D vehicle scenarios: turns, lane changes, slaloms, a sill under one side, braking in a turn,
and 6-DOF trajectory files (DESIGN.md section 10, docs/PHYSICS3D.md "Scenarios").

A :class:`VehicleTrajectory3D` gives the vehicle's pose in the world {1} (x right of the initial
heading, y forward, z up) as a :class:`~firmware_py.model3d.Motion6`: coordinates ``(x1, y1, z1,
rx1, ry1, rz1)`` (m, rad; ``R_1 = Rz(rz1) Ry(ry1) Rx(rx1)``: rx1 = pitch = theta1, ry1 = roll,
rz1 = yaw / heading, 0 along +y) and their first two time derivatives (Euler-angle rates).
:meth:`VehicleTrajectory3D.state` adds R_1 and the angular velocity and acceleration, in vehicle
(body) axes, what a gyro reads, and in world axes.

Generated 3-D families (``FAMILY:SEED``, hil/families.py): ``turn:SEED`` (:class:`TurnFamily`: the
turn with a random radius, speed and direction, ``[scenario.turn-family]``), ``sill-left:SEED`` and
``sill-right:SEED`` (:class:`FloorDrive3D`: the ``sill`` family's bumps under one side's wheels,
``[scenario.sill]``).

The path scenarios drive along a curvature profile kappa(s) over the path length s at a path speed
v(t) on level ground: heading psi' = v kappa, lateral acceleration v^2 kappa (to the left for
kappa > 0), psi'' = v' kappa + v^2 dkappa/ds. Curvature and speed are analytic, so are s(t) and
psi(s); only x(s), y(s) (integrals of (-sin psi, cos psi)) are integrated numerically (DOP853, 1e-11).

Pure (no I/O apart from reading a trajectory file, no clock).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from firmware_py.kinematics import rotation_matrix
from firmware_py.model3d import Motion6, euler_body_rates
from hil.families import FAMILY3D_NAMES, FloorDrive, SillCrossing, four_wheel_motion, parse_family_spec
from hil.vehicle import (SCENARIO_NAMES, CsvTrajectory, ScenarioError, ScenarioParams,
                         VehicleTrajectory, load_scenario)

__all__ = [
    "VehicleState3D",
    "VehicleTrajectory3D",
    "PlanarAs3D",
    "TurnParams",
    "LaneChangeParams",
    "SlalomParams",
    "SideSillParams",
    "BrakeInTurnParams",
    "TurnFamilyParams",
    "Scenario3DParams",
    "PathScenario",
    "TurnScenario",
    "LaneChangeScenario",
    "SlalomScenario",
    "BrakeInTurnScenario",
    "SideSillScenario",
    "TurnFamily",
    "FloorDrive3D",
    "make_family3d",
    "CsvTrajectory3D",
    "load_scenario3d",
    "is_scenario3d",
    "SCENARIO3D_NAMES",
]

SCENARIO3D_NAMES = ("turn", "lane-change", "slalom", "side-sill", "brake-in-turn")


class VehicleState3D(NamedTuple):
    """The vehicle's full state at times t (arrays over leading axes).

    motion: coordinates (x1, y1, z1, rx1, ry1, rz1) and their time derivatives; position,
        velocity and acceleration of the vehicle's origin are ``motion.q[..., :3]``,
        ``motion.qd[..., :3]``, ``motion.qdd[..., :3]`` in world axes [m, m/s, m/s^2].
    rotation: R_1, vehicle axes in the world, (..., 3, 3).
    omega_body, alpha_body: angular velocity [rad/s] / acceleration [rad/s^2] in vehicle axes
        (a gyro's reading and its derivative).
    omega_world, alpha_world: the same vectors in world axes (R_1 omega_body, R_1 alpha_body).
    """

    motion: Motion6
    rotation: np.ndarray
    omega_body: np.ndarray
    alpha_body: np.ndarray
    omega_world: np.ndarray
    alpha_world: np.ndarray


class VehicleTrajectory3D(ABC):
    """The vehicle's 6-DOF motion over ``[t_start_s, t_end_s]``."""

    name: str
    t_start_s: float = 0.0
    t_end_s: float
    defined_past_end: bool = False
    """As :attr:`hil.vehicle.VehicleTrajectory.defined_past_end`; the 3-D scenarios clip their own
    time, so the HIL holds their end state."""

    @abstractmethod
    def sample(self, t_s) -> Motion6:
        """Coordinates and their two time derivatives at times ``t_s`` (array, s)."""

    def state(self, t_s) -> VehicleState3D:
        m = self.sample(t_s)
        rot = rotation_matrix(m.q[..., 3], m.q[..., 4], m.q[..., 5])
        omega, alpha = euler_body_rates(m.q[..., 3:], m.qd[..., 3:], m.qdd[..., 3:])
        to_world = lambda v: np.einsum("...ij,...j->...i", rot, v)  # noqa: E731
        return VehicleState3D(m, rot, omega, alpha, to_world(omega), to_world(alpha))

    def params(self) -> dict:
        """The parameters that define this scenario (for summary.json)."""
        return {}

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


class PlanarAs3D(VehicleTrajectory3D):
    """A planar scenario (hil.vehicle) as a 6-DOF one: (0, y1, z1, theta1, 0, 0)."""

    def __init__(self, planar: VehicleTrajectory):
        self.planar = planar
        self.name = planar.name
        self.t_start_s = planar.t_start_s
        self.t_end_s = planar.t_end_s

    def sample(self, t_s) -> Motion6:
        return Motion6.from_planar(*self.planar.sample(t_s))

    def params(self) -> dict:
        return self.planar.params()


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------

def _positive(section: str, **values) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ScenarioError(f"scenario.{section}.{name} must be a positive number, got {value!r}")


def _non_negative(section: str, **values) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ScenarioError(f"scenario.{section}.{name} must be a number >= 0, got {value!r}")


def _choice(section: str, name: str, value, options) -> None:
    if value not in options:
        raise ScenarioError(f"scenario.{section}.{name} must be one of {', '.join(map(repr, options))}, got {value!r}")


def _duration(section: str, value) -> None:
    if value is not None:
        _positive(section, duration_s=value)


@dataclass(frozen=True)
class TurnParams:
    """``turn``: straight at speed v, a clothoid entry (curvature rising linearly over
    ``clothoid_s`` of travel), a constant-radius arc, a clothoid exit, straight again.

    Defaults: 2 m/s (a brisk AGV) and 3 m/s^2 lateral, so R = v^2 / a = 1.33 m and the flat tray
    needs mu = 3 / 9.81 = 0.31; 0.5 s clothoids (lateral jerk 6 m/s^3); a 90 deg turn to the
    left. ``duration_s`` None: the manoeuvre plus ``run_out_s``.
    """

    lead_in_s: float = 1.0
    v_m_s: float = 2.0
    a_lat_m_s2: float = 3.0
    clothoid_s: float = 0.5
    turn_deg: float = 90.0
    direction: str = "left"
    run_out_s: float = 1.0
    duration_s: float | None = None

    def validate(self, section: str = "turn") -> None:
        _non_negative(section, lead_in_s=self.lead_in_s, run_out_s=self.run_out_s)
        _positive(section, v_m_s=self.v_m_s, a_lat_m_s2=self.a_lat_m_s2, clothoid_s=self.clothoid_s,
                  turn_deg=self.turn_deg)
        _choice(section, "direction", self.direction, ("left", "right"))
        _duration(section, self.duration_s)
        radius = self.v_m_s**2 / self.a_lat_m_s2
        clothoid_turn = self.v_m_s * self.clothoid_s / radius  # both clothoids together [rad]
        if clothoid_turn > math.radians(self.turn_deg) + 1e-12:
            raise ScenarioError(
                f"scenario.{section}.turn_deg ({self.turn_deg}) is less than the two clothoids turn "
                f"({math.degrees(clothoid_turn):.1f} deg): shorten clothoid_s or lower a_lat_m_s2")


@dataclass(frozen=True)
class LaneChangeParams:
    """``lane-change``: at speed v, one full sine of curvature kappa = K sin(2 pi s / L) moves
    the vehicle sideways by about ``offset_m`` (small-angle: K L^2 / (2 pi)) and returns its
    heading to the start's. K = a_lat_peak / v^2. Defaults: 2 m/s, 1 m to the left, 2.5 m/s^2
    peak (L = 3.2 m, 1.6 s)."""

    lead_in_s: float = 1.0
    v_m_s: float = 2.0
    offset_m: float = 1.0
    a_lat_peak_m_s2: float = 2.5
    direction: str = "left"
    run_out_s: float = 1.0
    duration_s: float | None = None

    def validate(self, section: str = "lane-change") -> None:
        _non_negative(section, lead_in_s=self.lead_in_s, run_out_s=self.run_out_s)
        _positive(section, v_m_s=self.v_m_s, offset_m=self.offset_m, a_lat_peak_m_s2=self.a_lat_peak_m_s2)
        _choice(section, "direction", self.direction, ("left", "right"))
        _duration(section, self.duration_s)


@dataclass(frozen=True)
class SlalomParams:
    """``slalom``: at speed v, the curvature swings as a sine of wavelength ``wavelength_m`` for
    ``n_cycles`` cycles, with half-amplitude half-cycles first and last so the heading swings
    symmetrically about the straight line. Defaults: 2 m/s, 2.5 m/s^2 peak, 6 m wavelength (a
    cone every 3 m), 2 cycles."""

    lead_in_s: float = 1.0
    v_m_s: float = 2.0
    a_lat_peak_m_s2: float = 2.5
    wavelength_m: float = 6.0
    n_cycles: int = 2
    run_out_s: float = 1.0
    duration_s: float | None = None

    def validate(self, section: str = "slalom") -> None:
        _non_negative(section, lead_in_s=self.lead_in_s, run_out_s=self.run_out_s)
        _positive(section, v_m_s=self.v_m_s, a_lat_peak_m_s2=self.a_lat_peak_m_s2,
                  wavelength_m=self.wavelength_m)
        if isinstance(self.n_cycles, bool) or not (isinstance(self.n_cycles, int) and self.n_cycles >= 1):
            raise ScenarioError(f"scenario.{section}.n_cycles must be an integer >= 1, got {self.n_cycles!r}")
        _duration(section, self.duration_s)


@dataclass(frozen=True)
class BrakeInTurnParams:
    """``brake-in-turn``: the ``turn`` (its parameters in ``turn``, defaults a 180 deg turn) with
    a braking pulse v' = -b sin^2(pi tau / T) starting ``brake_delay_s`` after the arc begins.
    Defaults: 3 m/s^2 peak over 0.8 s (the speed drops from 2 to 0.8 m/s; lateral and braking
    acceleration combine in the friction cone: the flat tray needs about 0.33 where the turn
    alone needs 0.31)."""

    turn: TurnParams = field(default_factory=lambda: TurnParams(turn_deg=180.0))
    brake_delay_s: float = 0.2
    brake_peak_m_s2: float = 3.0
    brake_s: float = 0.8

    def validate(self, section: str = "brake-in-turn") -> None:
        self.turn.validate(section + ".turn")
        _non_negative(section, brake_delay_s=self.brake_delay_s)
        _positive(section, brake_peak_m_s2=self.brake_peak_m_s2, brake_s=self.brake_s)
        if self.brake_peak_m_s2 * self.brake_s / 2.0 >= self.turn.v_m_s:
            raise ScenarioError(
                f"scenario.{section}.brake_peak_m_s2 x brake_s / 2 ({self.brake_peak_m_s2 * self.brake_s / 2:g} "
                f"m/s) must be less than turn.v_m_s ({self.turn.v_m_s:g}): the vehicle would stop or reverse")


@dataclass(frozen=True)
class SideSillParams:
    """``side-sill``: driving straight at v, one side's wheels (``side``) roll over a sill of
    height h and length l (profile h sin^2(pi u / l)), front axle first, then rear.

    The vehicle's origin follows the four wheels' mean height; pitch rx1 = atan((z_front -
    z_rear) / wheelbase), roll ry1 = atan((z_left - z_right) / track) (each side's, each axle's
    mean). Defaults: 0.8 m/s, a 2 cm sill 0.3 m long (a door threshold with ramps), track 0.6 m,
    wheelbase 0.8 m, left side; the front wheel reaches the sill after ``lead_in_s``.

    ``profile``: "sin2" (default) h sin^2(pi u / l): its curvature steps where each wheel meets
    and leaves the sill, so the vehicle's roll and pitch accelerations step (2.9 rad/s^2 with the
    defaults), a step of about 1.3 m/s^2 sideways at an object 0.45 m above the base that no
    planner can cancel before it has seen it (docs/PHYSICS3D.md); "sin4" h sin^4(pi u / l):
    curvature continuous (a sharper bump of the same height and length).
    """

    lead_in_s: float = 1.0
    v_m_s: float = 0.8
    height_m: float = 0.02
    length_m: float = 0.3
    track_m: float = 0.6
    wheelbase_m: float = 0.8
    side: str = "left"
    profile: str = "sin2"
    run_out_s: float = 1.0
    duration_s: float | None = None

    def validate(self, section: str = "side-sill") -> None:
        _non_negative(section, lead_in_s=self.lead_in_s, run_out_s=self.run_out_s)
        _positive(section, v_m_s=self.v_m_s, height_m=self.height_m, length_m=self.length_m,
                  track_m=self.track_m, wheelbase_m=self.wheelbase_m)
        _choice(section, "side", self.side, ("left", "right"))
        _choice(section, "profile", self.profile, ("sin2", "sin4"))
        _duration(section, self.duration_s)


@dataclass(frozen=True)
class TurnFamilyParams:
    """``[scenario.turn-family]``: the ``turn:SEED`` family, the ``turn`` scenario (clothoid entry,
    arc, clothoid exit) with a drawn speed, radius and direction.

    v_min_m_s, v_max_m_s: the speed is drawn uniformly in between [m/s] (AGVs: 0.8 to 2.5).
    radius_min_m, radius_max_m: the radius is drawn log-uniformly in between [m], then raised to
        v^2 / a_lat_max_m_s2 if the lateral acceleration would exceed a_lat_max_m_s2 [m/s^2]
        (4: the flat tray needs mu = 0.41, beyond any loose object's grip).
    clothoid_s: each clothoid's duration [s] (shortened if the two would turn more than the turn).
    turn_deg: the heading change [deg]; direction: "left", "right" or "random" (drawn).
    lead_in_s, run_out_s: straight driving before and after [s].
    """

    v_min_m_s: float = 0.8
    v_max_m_s: float = 2.5
    radius_min_m: float = 1.0
    radius_max_m: float = 6.0
    a_lat_max_m_s2: float = 4.0
    clothoid_s: float = 0.5
    turn_deg: float = 90.0
    direction: str = "random"
    lead_in_s: float = 1.0
    run_out_s: float = 1.0

    def validate(self, section: str = "turn-family") -> None:
        _positive(section, v_min_m_s=self.v_min_m_s, v_max_m_s=self.v_max_m_s, radius_min_m=self.radius_min_m,
                  radius_max_m=self.radius_max_m, a_lat_max_m_s2=self.a_lat_max_m_s2,
                  clothoid_s=self.clothoid_s, turn_deg=self.turn_deg)
        _non_negative(section, lead_in_s=self.lead_in_s, run_out_s=self.run_out_s)
        _choice(section, "direction", self.direction, ("left", "right", "random"))
        if self.v_max_m_s < self.v_min_m_s:
            raise ScenarioError(f"scenario.{section}.v_max_m_s ({self.v_max_m_s}) must be >= v_min_m_s ({self.v_min_m_s})")
        if self.radius_max_m < self.radius_min_m:
            raise ScenarioError(f"scenario.{section}.radius_max_m ({self.radius_max_m}) must be >= radius_min_m "
                                f"({self.radius_min_m})")
        if self.turn_deg > 360.0:
            raise ScenarioError(f"scenario.{section}.turn_deg must be at most 360, got {self.turn_deg!r}")


@dataclass(frozen=True)
class Scenario3DParams:
    """Parameters of the built-in 3-D scenarios (the configuration's ``[scenario.turn]``,
    ``[scenario.lane-change]``, ``[scenario.slalom]``, ``[scenario.side-sill]``,
    ``[scenario.brake-in-turn]``: :class:`tools.config.ScenarioSection`) and of the turn family
    (``[scenario.turn-family]``)."""

    turn: TurnParams = field(default_factory=TurnParams)
    lane_change: LaneChangeParams = field(default_factory=LaneChangeParams)
    slalom: SlalomParams = field(default_factory=SlalomParams)
    side_sill: SideSillParams = field(default_factory=SideSillParams)
    brake_in_turn: BrakeInTurnParams = field(default_factory=BrakeInTurnParams)
    turn_family: TurnFamilyParams = field(default_factory=TurnFamilyParams)


# ---------------------------------------------------------------------------------------------
# Path scenarios: curvature over path length, speed over time
# ---------------------------------------------------------------------------------------------

class _Curvature:
    """Piecewise curvature kappa(s) [1/m]: segments (s0, s1, kind, a, b) with kind "ramp" (linear
    from a to b: a clothoid; a == b: an arc or a straight) or "sine" (a sin(2 pi (s - s0) / b))."""

    def __init__(self, segments):
        self.segments = list(segments)
        self.s_end = self.segments[-1][1] if self.segments else 0.0
        # heading at each segment's start (the analytic integral of kappa)
        self.psi0 = []
        psi = 0.0
        for s0, s1, kind, a, b in self.segments:
            self.psi0.append(psi)
            psi += self._integral(kind, a, b, s1 - s0, s1 - s0)
        self.psi_end = psi

    @staticmethod
    def _integral(kind, a, b, u, length):
        if kind == "ramp":
            return a * u + (b - a) * u * u / (2.0 * length)
        return a * b / (2.0 * math.pi) * (1.0 - np.cos(2.0 * math.pi * u / b))

    def __call__(self, s):
        """kappa(s), dkappa/ds(s), psi(s) (heading from the start) for path lengths s (array)."""
        s = np.asarray(s, dtype=float)
        kappa, dkappa, psi = np.zeros_like(s), np.zeros_like(s), np.zeros_like(s)
        for (s0, s1, kind, a, b), p0 in zip(self.segments, self.psi0):  # in order of s
            on = (s >= s0) & (s < s1)
            u = np.clip(s - s0, 0.0, s1 - s0)
            if kind == "ramp":
                k, dk = a + (b - a) * u / (s1 - s0), np.full_like(u, (b - a) / (s1 - s0))
            else:
                k, dk = a * np.sin(2.0 * math.pi * u / b), a * 2.0 * math.pi / b * np.cos(2.0 * math.pi * u / b)
            kappa = np.where(on, k, kappa)
            dkappa = np.where(on, dk, dkappa)
            psi = np.where(s >= s0, p0 + self._integral(kind, a, b, u, s1 - s0), psi)
        return kappa, dkappa, psi


class _Speed:
    """Path speed v(t) = v0, less a braking pulse v' = -b sin^2(pi (t - t_b) / T): s, v, v', v''."""

    def __init__(self, v0: float, t_brake: float = math.inf, peak: float = 0.0, length: float = 1.0):
        self.v0, self.tb, self.b, self.T = v0, t_brake, peak, length

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        v0, b, T = self.v0, self.b, self.T
        tau = np.clip(t - self.tb, 0.0, T) if math.isfinite(self.tb) else np.zeros_like(t)
        w = 2.0 * math.pi / T
        on = (tau > 0.0) & (tau < T)
        dv = b * (tau / 2.0 - np.sin(w * tau) / (2.0 * w))
        ds = b * (tau**2 / 4.0 + (np.cos(w * tau) - 1.0) / (2.0 * w * w))
        after = np.maximum(t - self.tb - T, 0.0) if math.isfinite(self.tb) else np.zeros_like(t)
        s = v0 * t - ds - (b * T / 2.0) * after
        v = v0 - dv
        a = np.where(on, -b * np.sin(0.5 * w * tau) ** 2, 0.0)
        j = np.where(on, -b * 0.5 * w * np.sin(w * tau), 0.0)
        return s, v, a, j


class PathScenario(VehicleTrajectory3D):
    """Level-ground driving along a curvature profile at a path speed (see the module docstring).
    Starts at the origin heading +y at speed v (already moving: the object rests on the tray)."""

    def __init__(self, name: str, curvature: _Curvature, speed: _Speed, duration_s: float, params: dict):
        from scipy.integrate import solve_ivp

        self.name = name
        self.curvature = curvature
        self.speed = speed
        self.t_end_s = float(duration_s)
        self._params = params
        s_max = float(speed(np.array([self.t_end_s]))[0][0]) + 1.0

        def rhs(s, _y):
            psi = self.curvature(np.array([s]))[2][0]
            return [-math.sin(psi), math.cos(psi)]

        breaks = sorted({0.0, s_max, *(x for seg in curvature.segments for x in seg[:2] if 0 < x < s_max)})
        self._pieces = []
        y0 = [0.0, 0.0]
        for a, b in zip(breaks[:-1], breaks[1:]):  # integrate piecewise: kappa's kinks are breaks
            sol = solve_ivp(rhs, (a, b), y0, method="DOP853", rtol=1e-11, atol=1e-11, dense_output=True)
            self._pieces.append((a, b, sol.sol))
            y0 = sol.y[:, -1]

    def params(self) -> dict:
        return dict(self._params)

    def _xy(self, s):
        out = np.empty(s.shape + (2,))
        for k, (a, b, fn) in enumerate(self._pieces):
            on = (s >= a) & ((s < b) | (k == len(self._pieces) - 1))
            if np.any(on):
                out[on] = fn(s[on]).T
        return out

    def sample(self, t_s) -> Motion6:
        t = np.clip(np.asarray(t_s, dtype=float), self.t_start_s, self.t_end_s)
        s, v, a, _ = self.speed(t)
        kappa, dkappa, psi = self.curvature(s)
        xy = self._xy(s)
        c, sn = np.cos(psi), np.sin(psi)
        psi_d = v * kappa
        psi_dd = a * kappa + v * v * dkappa
        zero = np.zeros_like(t)
        q = np.stack([xy[..., 0], xy[..., 1], zero, zero, zero, psi], -1)
        qd = np.stack([-v * sn, v * c, zero, zero, zero, psi_d], -1)
        qdd = np.stack([-a * sn - v * psi_d * c, a * c - v * psi_d * sn, zero, zero, zero, psi_dd], -1)
        return Motion6(q, qd, qdd)


def _turn_segments(p: TurnParams, s_start: float):
    """Clothoid, arc, clothoid from path length s_start: segments and the turn's length [m]."""
    sign = 1.0 if p.direction == "left" else -1.0
    kappa = sign * p.a_lat_m_s2 / p.v_m_s**2
    l_c = p.v_m_s * p.clothoid_s
    l_arc = (math.radians(p.turn_deg) - abs(kappa) * l_c) / abs(kappa)
    s1, s2, s3 = s_start + l_c, s_start + l_c + l_arc, s_start + 2 * l_c + l_arc
    segs = [(s_start, s1, "ramp", 0.0, kappa), (s1, s2, "ramp", kappa, kappa), (s2, s3, "ramp", kappa, 0.0)]
    return segs, s3 - s_start


class TurnScenario(PathScenario):
    """The ``turn`` scenario (:class:`TurnParams`)."""

    def __init__(self, p: TurnParams = TurnParams()):
        p.validate()
        s0 = p.v_m_s * p.lead_in_s
        segs, length = _turn_segments(p, s0)
        manoeuvre_s = p.lead_in_s + length / p.v_m_s
        super().__init__("turn", _Curvature(segs), _Speed(p.v_m_s),
                         p.duration_s or manoeuvre_s + p.run_out_s,
                         {**asdict(p), "radius_m": p.v_m_s**2 / p.a_lat_m_s2, "manoeuvre_end_s": manoeuvre_s})


class BrakeInTurnScenario(PathScenario):
    """The ``brake-in-turn`` scenario (:class:`BrakeInTurnParams`)."""

    def __init__(self, p: BrakeInTurnParams = BrakeInTurnParams()):
        p.validate()
        tp = p.turn
        s0 = tp.v_m_s * tp.lead_in_s
        segs, length = _turn_segments(tp, s0)
        t_brake = tp.lead_in_s + tp.clothoid_s + p.brake_delay_s
        speed = _Speed(tp.v_m_s, t_brake, p.brake_peak_m_s2, p.brake_s)
        # the time at which the turn ends (s(t) increases: the speed stays above v0 - b T / 2 > 0)
        from scipy.optimize import brentq

        s_end = s0 + length
        v_min = tp.v_m_s - p.brake_peak_m_s2 * p.brake_s / 2.0
        manoeuvre_s = brentq(lambda t: float(speed(np.array([t]))[0][0]) - s_end, 0.0, s_end / v_min + 1.0)
        super().__init__("brake-in-turn", _Curvature(segs), speed, tp.duration_s or manoeuvre_s + tp.run_out_s,
                         {**asdict(p), "radius_m": tp.v_m_s**2 / tp.a_lat_m_s2, "brake_start_s": t_brake,
                          "manoeuvre_end_s": manoeuvre_s})


class LaneChangeScenario(PathScenario):
    """The ``lane-change`` scenario (:class:`LaneChangeParams`)."""

    def __init__(self, p: LaneChangeParams = LaneChangeParams()):
        p.validate()
        sign = 1.0 if p.direction == "left" else -1.0
        k = p.a_lat_peak_m_s2 / p.v_m_s**2
        length = math.sqrt(2.0 * math.pi * p.offset_m / k)
        s0 = p.v_m_s * p.lead_in_s
        manoeuvre_s = p.lead_in_s + length / p.v_m_s
        super().__init__("lane-change", _Curvature([(s0, s0 + length, "sine", sign * k, length)]),
                         _Speed(p.v_m_s), p.duration_s or manoeuvre_s + p.run_out_s,
                         {**asdict(p), "length_m": length, "manoeuvre_end_s": manoeuvre_s})


class SlalomScenario(PathScenario):
    """The ``slalom`` scenario (:class:`SlalomParams`)."""

    def __init__(self, p: SlalomParams = SlalomParams()):
        p.validate()
        k, lam = p.a_lat_peak_m_s2 / p.v_m_s**2, p.wavelength_m
        s = p.v_m_s * p.lead_in_s
        half = 0.5 * lam
        # half amplitude over the first half cycle (heading 0 -> psi_max), then full-amplitude
        # half cycles alternating in sign (psi_max <-> -psi_max), half amplitude to return to 0.
        segs = [(s, s + half, "sine", 0.5 * k, lam)]
        s += half
        sign = -1.0
        for _ in range(2 * p.n_cycles - 1):
            segs.append((s, s + half, "sine", sign * k, lam))
            s += half
            sign = -sign
        segs.append((s, s + half, "sine", sign * 0.5 * k, lam))
        s += half
        manoeuvre_s = s / p.v_m_s
        super().__init__("slalom", _Curvature(segs), _Speed(p.v_m_s), p.duration_s or manoeuvre_s + p.run_out_s,
                         {**asdict(p), "manoeuvre_end_s": manoeuvre_s})


class SideSillScenario(VehicleTrajectory3D):
    """The ``side-sill`` scenario (:class:`SideSillParams`)."""

    name = "side-sill"

    def __init__(self, p: SideSillParams = SideSillParams()):
        p.validate()
        self.p = p
        self.y_sill = p.v_m_s * p.lead_in_s + 0.5 * p.wheelbase_m  # front wheel reaches it at lead_in_s
        manoeuvre_s = p.lead_in_s + (p.wheelbase_m + p.length_m) / p.v_m_s
        self.manoeuvre_s = manoeuvre_s
        self.t_end_s = p.duration_s or manoeuvre_s + p.run_out_s

    def params(self) -> dict:
        return {**asdict(self.p), "sill_y_m": self.y_sill, "manoeuvre_end_s": self.manoeuvre_s}

    def _bump(self, y):
        """Sill height under a wheel at y, and its first two derivatives along y."""
        p = self.p
        u = y - self.y_sill
        on = (u >= 0.0) & (u <= p.length_m)
        k = math.pi / p.length_m
        if p.profile == "sin4":
            sn, cs = np.sin(k * u), np.cos(k * u)
            return (np.where(on, p.height_m * sn**4, 0.0),
                    np.where(on, 4.0 * p.height_m * k * sn**3 * cs, 0.0),
                    np.where(on, 4.0 * p.height_m * k * k * sn**2 * (3.0 * cs**2 - sn**2), 0.0))
        return (np.where(on, p.height_m * np.sin(k * u) ** 2, 0.0),
                np.where(on, p.height_m * k * np.sin(2 * k * u), 0.0),
                np.where(on, 2 * p.height_m * k * k * np.cos(2 * k * u), 0.0))

    def sample(self, t_s) -> Motion6:
        p = self.p
        t = np.clip(np.asarray(t_s, dtype=float), self.t_start_s, self.t_end_s)
        y = p.v_m_s * t
        front, rear = self._bump(y + 0.5 * p.wheelbase_m), self._bump(y - 0.5 * p.wheelbase_m)
        level = (np.zeros_like(t),) * 3
        wheels = (front, level, rear, level) if p.side == "left" else (level, front, level, rear)
        return _floor_motion6(y, p.v_m_s, four_wheel_motion(p.v_m_s, p.wheelbase_m, p.track_m, *wheels))


def _floor_motion6(y, v: float, heave_pitch_roll) -> Motion6:
    """The 6-DOF motion of a vehicle driving straight along +y at v over a floor: (0, y, heave,
    pitch, roll, 0) and its derivatives (:func:`hil.families.four_wheel_motion`'s triples)."""
    heave, pitch, roll = heave_pitch_roll
    zero = np.zeros_like(y)
    return Motion6(np.stack([zero, y, heave[0], pitch[0], roll[0], zero], -1),
                   np.stack([zero, zero + v, heave[1], pitch[1], roll[1], zero], -1),
                   np.stack([zero, zero, heave[2], pitch[2], roll[2], zero], -1))


# ---------------------------------------------------------------------------------------------
# Generated 3-D families
# ---------------------------------------------------------------------------------------------

class FloorDrive3D(VehicleTrajectory3D):
    """A planar floor family's drive (:class:`hil.families.FloorDrive`) with its profile under
    one side's wheels only (``side`` "left" or "right"): the four-wheel model's heave, pitch and
    roll. ``sill-left:SEED`` / ``sill-right:SEED`` are the ``sill`` family's (same bumps as
    ``sill:SEED``)."""

    def __init__(self, drive: FloorDrive, side: str):
        if side not in ("left", "right"):
            raise ScenarioError(f"FloorDrive3D: side must be 'left' or 'right', got {side!r}")
        self.drive, self.side = drive, side
        self.name = f"{drive.family}-{side}:{drive.seed}"
        self.t_start_s, self.t_end_s = drive.t_start_s, drive.t_end_s

    def params(self) -> dict:
        return {**self.drive.params(), "family": f"{self.drive.family}-{self.side}", "side": self.side}

    def sample(self, t_s) -> Motion6:
        t = np.clip(np.asarray(t_s, dtype=float), self.t_start_s, self.t_end_s)
        y, heave, pitch, roll = self.drive.floor_motion(t, self.side)
        return _floor_motion6(y, self.drive.speed_m_s, (heave, pitch, roll))


class TurnFamily(TurnScenario):
    """``turn:SEED``: the turn scenario with a speed, radius and direction drawn from the seed
    (:class:`TurnFamilyParams`; numpy's PCG64 seeded by ``SeedSequence([seed, salt])`` as the
    planar families, so the same seed gives the same turn on any machine)."""

    def __init__(self, p: TurnFamilyParams, seed: int):
        from hil.families import _rng

        p.validate()
        rng = _rng("turn", seed)
        v = float(rng.uniform(p.v_min_m_s, p.v_max_m_s))
        radius = float(math.exp(rng.uniform(math.log(p.radius_min_m), math.log(p.radius_max_m))))
        left = bool(rng.random() < 0.5)  # drawn even when the direction is given (keeps the stream)
        radius = max(radius, v * v / p.a_lat_max_m_s2)
        direction = p.direction if p.direction != "random" else ("left" if left else "right")
        # the two clothoids turn v clothoid_s / R together: at most 90 % of the turn
        clothoid_s = min(p.clothoid_s, 0.9 * math.radians(p.turn_deg) * radius / v)
        turn = TurnParams(lead_in_s=p.lead_in_s, v_m_s=v, a_lat_m_s2=v * v / radius, clothoid_s=clothoid_s,
                          turn_deg=p.turn_deg, direction=direction, run_out_s=p.run_out_s)
        super().__init__(turn)
        self.seed = int(seed)
        self.name = f"turn:{self.seed}"
        self._params = {"family": "turn", "seed": self.seed, **asdict(p), "v_m_s_drawn": v, "radius_m_drawn": radius,
                        "direction_drawn": direction, "a_lat_m_s2_drawn": v * v / radius,
                        "clothoid_s_used": clothoid_s, "manoeuvre_end_s": self._params["manoeuvre_end_s"]}


def make_family3d(name: str, seed: int, params: "Scenario3DParams" = None,
                  planar_params: ScenarioParams = ScenarioParams()) -> VehicleTrajectory3D:
    """The 3-D family ``name`` (:data:`hil.families.FAMILY3D_NAMES`) for ``seed``."""
    params = Scenario3DParams() if params is None else params
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"scenario {name}: the seed must be an integer >= 0, got {seed!r}")
    if name == "turn":
        return TurnFamily(params.turn_family, seed)
    if name in ("sill-left", "sill-right"):
        return FloorDrive3D(SillCrossing(planar_params.families().sill, seed), name.split("-")[1])
    raise ScenarioError(f"unknown 3-D scenario family {name!r} (3-D families: {', '.join(FAMILY3D_NAMES)})")


# ---------------------------------------------------------------------------------------------
# Trajectory files
# ---------------------------------------------------------------------------------------------

_POSE = ("x1", "y1", "z1", "rx1", "ry1", "rz1")
_VEL = ("vx1", "vy1", "vz1", "vrx1", "vry1", "vrz1")
_ACC = ("ax1", "ay1", "az1", "arx1", "ary1", "arz1")
#: a planar file's names for the 6-DOF columns (theta1 = rx1)
_PLANAR_NAMES = {"theta1": "rx1", "omega1": "vrx1", "alpha1": "arx1"}
_SIX_DOF_ONLY = ("x1", "rx1", "ry1", "rz1", "vx1", "vrx1", "vry1", "vrz1", "ax1", "arx1", "ary1", "arz1")


class CsvTrajectory3D(CsvTrajectory, VehicleTrajectory3D):
    """A 6-DOF trajectory file: columns ``t, x1, y1, z1, rx1, ry1, rz1`` (s, m, rad; t strictly
    increasing), optionally the velocities ``vx1, vy1, vz1, vrx1, vry1, vrz1`` and accelerations
    ``ax1, ay1, az1, arx1, ary1, arz1`` (time derivatives of the coordinates: Euler-angle rates,
    not angular velocities). A planar file (``t, y1, z1, theta1`` with ``vy1, vz1, omega1, ay1,
    az1, alpha1``) is read as one with x1 = ry1 = rz1 = 0 and rx1 = theta1. Missing derivatives
    come from a smoothing spline, as for planar files (the reading, the checks and the error
    messages are :class:`hil.vehicle.CsvTrajectory`'s)."""

    _REQUIRED = ("t",)
    _KNOWN = ("t",) + _POSE + _VEL + _ACC + tuple(_PLANAR_NAMES)
    _TRIPLES = tuple(zip(_POSE, _VEL, _ACC))

    @classmethod
    def _read(cls, path: Path) -> dict[str, np.ndarray]:
        columns = super()._read(path)
        planar = [name for name in _PLANAR_NAMES if name in columns]
        if planar:
            clash = [name for name in _SIX_DOF_ONLY if name in columns]
            if clash:
                raise ScenarioError(f"{path}: column {planar[0]!r} (planar files) cannot be combined with "
                                    f"{clash[0]!r} (6-DOF files): use rx1 for the pitch")
            required = ("y1", "z1", "theta1")
        else:
            required = _POSE
        for name in required:
            if name not in columns:
                raise ScenarioError(f"{path}: missing required column {name!r} (a 6-DOF file has "
                                    f"{', '.join(('t',) + _POSE)}; a planar file t, y1, z1, theta1)")
        return {_PLANAR_NAMES.get(name, name): values for name, values in columns.items()}

    def _build(self, columns: dict[str, np.ndarray]) -> None:
        self._file_columns = sorted(columns)
        filled = dict(columns)
        zero = np.zeros_like(columns["t"])
        for pos, vel, acc in self._TRIPLES:
            if pos not in filled:  # a planar file: x1, ry1, rz1 are 0 with their derivatives
                filled[pos], filled[vel], filled[acc] = zero, zero, zero
        super()._build(filled)

    def params(self) -> dict:
        return {"file": str(self.path), "rows": int(self._t.size), "columns": self._file_columns}

    def sample(self, t_s) -> Motion6:
        t = np.clip(np.asarray(t_s, dtype=float), self.t_start_s, self.t_end_s)
        return Motion6(*(np.stack([s[k](t) for s in self._splines], -1) for k in range(3)))


def is_scenario3d(spec: str) -> bool:
    """Whether ``spec`` needs the 3-D runner: a built-in 3-D scenario, a 3-D family
    (``turn:SEED``, ``sill-left:SEED``, ``sill-right:SEED``), or a trajectory file whose
    header names a 6-DOF-only column (x1, rx1, ry1, rz1 or their derivatives). A planar file, a
    planar scenario, or a file that cannot be read is not (the planar reader then reports it)."""
    if spec in SCENARIO3D_NAMES:
        return True
    from hil.families import is_family3d

    if is_family3d(spec):
        return True
    if not spec.lower().endswith(".csv"):
        return False
    try:
        with open(spec, newline="", encoding="utf-8-sig") as handle:
            for line in handle:
                if line.strip() and not line.lstrip().startswith("#"):
                    header = {h.strip() for h in line.split(",")}
                    return bool(header & set(_SIX_DOF_ONLY))
    except (OSError, UnicodeDecodeError):
        return False
    return False


def load_scenario3d(spec: str, params: Scenario3DParams = Scenario3DParams(),
                    planar_params: ScenarioParams = ScenarioParams()) -> VehicleTrajectory3D:
    """A 3-D scenario by name (``turn``, ``lane-change``, ``slalom``, ``side-sill``,
    ``brake-in-turn``), a 3-D family (``turn:SEED``, ``sill-left:SEED``, ``sill-right:SEED``), a trajectory file (6-DOF or planar ``.csv``), or anything
    :func:`hil.vehicle.load_scenario` accepts (the planar scenarios, lifted to 6-DOF).
    Raises ScenarioError naming the scenario, the file or the parameter."""
    builders = {"turn": lambda: TurnScenario(params.turn),
                "lane-change": lambda: LaneChangeScenario(params.lane_change),
                "slalom": lambda: SlalomScenario(params.slalom),
                "side-sill": lambda: SideSillScenario(params.side_sill),
                "brake-in-turn": lambda: BrakeInTurnScenario(params.brake_in_turn)}
    if spec in builders:
        return builders[spec]()
    family = parse_family_spec(spec) if ":" in spec and not Path(spec).exists() else None
    if family is not None and family[0] in FAMILY3D_NAMES:
        return make_family3d(family[0], family[1], params, planar_params)
    if spec.lower().endswith(".csv") or Path(spec).exists():
        return CsvTrajectory3D(spec)
    if spec in SCENARIO_NAMES or ":" in spec:  # the planar built-ins and generated families
        return PlanarAs3D(load_scenario(spec, planar_params))
    raise ScenarioError(f"unknown scenario {spec!r}: use one of "
                        f"{', '.join(SCENARIO3D_NAMES + tuple(SCENARIO_NAMES))} or a .csv file")
