"""The vehicle's motion: the paper's scenarios (section 5) and user trajectory files (docs/CONTRACTS.md).

A :class:`VehicleTrajectory` gives the vehicle's planar pose ``q1 = (y1, z1, theta1)`` in the world
frame and its first two derivatives at any time in ``[t_start_s, t_end_s]`` (vectorised).
"""
from __future__ import annotations

import csv
import math
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from firmware_py.model import PlanarMotion

__all__ = [
    "ScenarioError",
    "VehicleTrajectory",
    "HorizontalParams",
    "WaveParams",
    "ScenarioParams",
    "HorizontalScenario",
    "WaveScenario",
    "CsvTrajectory",
    "load_scenario",
    "SCENARIO_NAMES",
]

SCENARIO_NAMES = ("horizontal", "wave")


class ScenarioError(ValueError):
    """A scenario cannot be built: bad parameters or a bad trajectory file (the message says where)."""


class VehicleTrajectory(ABC):
    """The vehicle's motion over a finite time span."""

    name: str
    t_start_s: float = 0.0
    t_end_s: float
    defined_past_end: bool = False
    """Whether :meth:`sample` is the motion's own formula beyond ``t_end_s`` too (a generated
    family's floor, vibration or speed profile): a HIL run longer than the scenario samples it
    there. Otherwise the HIL holds the end state (a trajectory file ends where its data does)."""

    @abstractmethod
    def sample(self, t_s) -> PlanarMotion:
        """Pose, velocity and acceleration at times ``t_s`` (array, s); last axis (y, z, theta)."""

    def params(self) -> dict:
        """The parameters that define this scenario (for summary.json)."""
        return {}

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


def _check_positive(section: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ScenarioError(f"scenario.{section}.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class HorizontalParams:
    """Horizontal scenario: rest for ``t0_s``, then y1'' = a_peak sin(pi (t - t0) / T) for T, then 0.

    T follows from the final speed: integral = 2 a_peak T / pi = v_final (paper: 4 m/s^2, 6 m/s,
    T = 6 pi / 8 s).
    """

    t0_s: float = 1.0
    a_peak_m_s2: float = 4.0
    v_final_m_s: float = 6.0
    duration_s: float = 9.0

    def validate(self) -> None:
        _check_positive("horizontal", a_peak_m_s2=self.a_peak_m_s2, v_final_m_s=self.v_final_m_s,
                        duration_s=self.duration_s)
        if not (math.isfinite(self.t0_s) and self.t0_s >= 0):
            raise ScenarioError(f"scenario.horizontal.t0_s must be >= 0, got {self.t0_s!r}")

    @property
    def pulse_s(self) -> float:
        return math.pi * self.v_final_m_s / (2.0 * self.a_peak_m_s2)


@dataclass(frozen=True)
class WaveParams:
    """Wave scenario: constant path speed over a climbing sinusoidal profile, then a level plateau.

    Over 0 <= y <= 2 pi n_waves / k (y from the start of the waves, k = omega / v) the road's slope
    swings between 0 and 2 f, so the vehicle climbs in waves, and it is level before and after. The
    defaults (1 m/s, 0.5 Hz, f = 0.1, five waves) put the plateau near 10 s and pitch the vehicle
    between 0 and 11 deg, like the paper's Fig. 8. The vehicle first drives ``lead_in_s`` on level
    ground at speed v, so the run starts in a steady state.

    ``profile`` chooses the slope's shape:

    - ``"smooth"`` (default): z'(y) = 2 f sin^4(k y / 2). Slope, curvature and curvature rate all
      return to zero where the waves meet the level road, so the pitch acceleration theta1'' is
      continuous: the transitions are as gentle as the waves themselves.
    - ``"cosine"``: z'(y) = f (1 - cos k y). Its curvature rate jumps to f k^2 where the waves
      begin and end, so theta1'' steps by f k^2 v^2 (1 rad/s^2 with the defaults). An object H above
      the pitch axis then feels a step of H f k^2 v^2 in sideways force that no planner can cancel
      before it has seen it: a floor near 0.045 of mu for every causal planner (H = 0.45 m).
    """

    lead_in_s: float = 0.5
    v_m_s: float = 1.0
    omega_rad_s: float = math.pi
    f: float = 0.1
    n_waves: int = 5
    duration_s: float = 14.0
    profile: str = "smooth"

    def validate(self) -> None:
        if self.profile not in ("smooth", "cosine"):
            raise ScenarioError(f"scenario.wave.profile must be 'smooth' or 'cosine', got {self.profile!r}")
        if not (math.isfinite(self.lead_in_s) and self.lead_in_s >= 0):
            raise ScenarioError(f"scenario.wave.lead_in_s must be >= 0, got {self.lead_in_s!r}")
        _check_positive("wave", v_m_s=self.v_m_s, omega_rad_s=self.omega_rad_s, f=self.f,
                        duration_s=self.duration_s)
        if not (isinstance(self.n_waves, int) and self.n_waves >= 1):
            raise ScenarioError(f"scenario.wave.n_waves must be an integer >= 1, got {self.n_waves!r}")


# The generated families (hil/families.py) import VehicleTrajectory and ScenarioError from here, so
# they are imported after those are defined (either module may be imported first).
from hil.families import (FAMILY_NAMES, AccelParams, FamilyParams, RampParams,  # noqa: E402
                          RoughParams, SillParams, VibrationParams)


@dataclass(frozen=True)
class ScenarioParams:
    """The ``[scenario]`` section: parameters of the built-in scenarios and of the generated
    families (``[scenario.rough]``, ``[scenario.sill]``, ... : see hil/families.py)."""

    horizontal: HorizontalParams = field(default_factory=HorizontalParams)
    wave: WaveParams = field(default_factory=WaveParams)
    rough: RoughParams = field(default_factory=RoughParams)
    sill: SillParams = field(default_factory=SillParams)
    vibration: VibrationParams = field(default_factory=VibrationParams)
    accel: AccelParams = field(default_factory=AccelParams)
    ramp: RampParams = field(default_factory=RampParams)

    def families(self) -> FamilyParams:
        return FamilyParams(self.rough, self.sill, self.vibration, self.accel, self.ramp)


class HorizontalScenario(VehicleTrajectory):
    """Paper Fig. 7: accelerate from rest to v_final with a half-sine acceleration; theta1 = 0."""

    name = "horizontal"

    def __init__(self, p: HorizontalParams = HorizontalParams()):
        p.validate()
        self.p = p
        self.t_end_s = p.duration_s

    def params(self) -> dict:
        return {**asdict(self.p), "pulse_s": self.p.pulse_s}

    def sample(self, t_s) -> PlanarMotion:
        t = np.asarray(t_s, dtype=float)
        p, T = self.p, self.p.pulse_s
        tau = np.clip(t - p.t0_s, 0.0, T)
        w = math.pi / T
        during = (t >= p.t0_s) & (t <= p.t0_s + T)
        acc = np.where(during, p.a_peak_m_s2 * np.sin(w * tau), 0.0)
        vel = p.a_peak_m_s2 / w * (1.0 - np.cos(w * tau))
        pos_pulse = p.a_peak_m_s2 / w * (tau - np.sin(w * tau) / w)
        pos = pos_pulse + np.where(t > p.t0_s + T, p.v_final_m_s * (t - p.t0_s - T), 0.0)
        zero = np.zeros_like(t)
        return PlanarMotion(
            np.stack([pos, zero, zero], -1), np.stack([vel, zero, zero], -1), np.stack([acc, zero, zero], -1)
        )


class WaveScenario(VehicleTrajectory):
    """Paper Fig. 8: constant path speed over climbing waves, theta1 tangential to the path."""

    name = "wave"

    def __init__(self, p: WaveParams = WaveParams()):
        from scipy.integrate import solve_ivp

        p.validate()
        self.p = p
        self.t_end_s = p.duration_s
        self.k = p.omega_rad_s / p.v_m_s
        self.y_start = p.v_m_s * p.lead_in_s
        self.y_end = self.y_start + 2.0 * math.pi * p.n_waves / self.k
        sol = solve_ivp(
            lambda _t, y: [self._speed_y(y[0])], (0.0, p.duration_s + 1.0), [0.0],
            method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True, max_step=0.01,
        )
        self._y_of_t = sol.sol

    def params(self) -> dict:
        return {**asdict(self.p), "k_rad_m": self.k, "y_start_m": self.y_start, "y_end_m": self.y_end}

    def _slope(self, y):
        """z'(y), z''(y), z'''(y) of the road."""
        y = np.asarray(y, dtype=float)
        on = (y >= self.y_start) & (y <= self.y_end)
        ky = self.k * (y - self.y_start)
        f, k = self.p.f, self.k
        if self.p.profile == "cosine":
            return (
                np.where(on, f * (1.0 - np.cos(ky)), 0.0),
                np.where(on, f * k * np.sin(ky), 0.0),
                np.where(on, f * k * k * np.cos(ky), 0.0),
            )
        sn, cs = np.sin(0.5 * ky), np.cos(0.5 * ky)
        return (
            np.where(on, 2.0 * f * sn**4, 0.0),
            np.where(on, 4.0 * f * k * sn**3 * cs, 0.0),
            np.where(on, 2.0 * f * k * k * (3.0 * sn**2 * cs**2 - sn**4), 0.0),
        )

    def _height(self, y):
        y = np.asarray(y, dtype=float)
        yc = np.clip(y, self.y_start, self.y_end) - self.y_start
        f, k = self.p.f, self.k
        if self.p.profile == "cosine":
            return f * (yc - np.sin(k * yc) / k)
        u = 0.5 * k * yc  # integral of 2 f sin^4(u) dy with dy = 2 du / k
        return (4.0 * f / k) * (0.375 * u - 0.25 * np.sin(2.0 * u) + np.sin(4.0 * u) / 32.0)

    def _speed_y(self, y: float) -> float:
        """dy/dt [m/s] at road position y [m] (constant path speed): the ODE's right-hand side,
        z'(y) of :meth:`_slope` in scalar math (the solver calls it ~30 000 times per load; the
        array form took a tenth of a 20 s HIL run's CPU)."""
        y = float(y)
        if not self.y_start <= y <= self.y_end:
            return self.p.v_m_s
        f = self.p.f
        ky = self.k * (y - self.y_start)
        if self.p.profile == "cosine":
            slope = f * (1.0 - math.cos(ky))
        else:
            sn = math.sin(0.5 * ky)
            slope = 2.0 * f * sn**4
        return self.p.v_m_s / math.sqrt(1.0 + slope * slope)

    def sample(self, t_s) -> PlanarMotion:
        t = np.asarray(t_s, dtype=float)
        y = self._y_of_t(t.ravel())[0].reshape(t.shape)
        p1, p2, p3 = self._slope(y)
        v = self.p.v_m_s
        s = 1.0 + p1**2
        yd = v / np.sqrt(s)
        ydd = -v * p1 * p2 * yd / s**1.5
        zd = p1 * yd
        zdd = p2 * yd**2 + p1 * ydd
        theta = np.arctan(p1)
        thetad = p2 * yd / s
        thetadd = (p3 * yd**2 + p2 * ydd) / s - 2.0 * p1 * p2**2 * yd**2 / s**2
        return PlanarMotion(
            np.stack([y, self._height(y), theta], -1),
            np.stack([yd, zd, thetad], -1),
            np.stack([ydd, zdd, thetadd], -1),
        )


_CSV_REQUIRED = ("t", "y1", "z1", "theta1")
_CSV_VELOCITY = ("vy1", "vz1", "omega1")
_CSV_ACCELERATION = ("ay1", "az1", "alpha1")


class CsvTrajectory(VehicleTrajectory):
    """A trajectory file: columns t, y1, z1, theta1 (s, m, m, rad) and optionally the derivatives
    vy1, vz1, omega1, ay1, az1, alpha1. Missing derivatives come from a smoothing spline (scipy's
    ``make_smoothing_spline``, its smoothing chosen by generalised cross-validation) differentiated
    analytically; given ones are interpolated by cubic splines."""

    #: The file's columns: required ones, and (position, velocity, acceleration) triples in the
    #: order of ``sample``'s last axis (a subclass reads other columns, hil/scenarios3d.py).
    _REQUIRED = _CSV_REQUIRED
    _KNOWN = _CSV_REQUIRED + _CSV_VELOCITY + _CSV_ACCELERATION
    _TRIPLES = tuple(zip(_CSV_REQUIRED[1:], _CSV_VELOCITY, _CSV_ACCELERATION))

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.name = str(self.path)
        columns = self._read(self.path)
        self._build(columns)

    def params(self) -> dict:
        return {"file": str(self.path), "rows": int(self._t.size), "columns": sorted(self._given)}

    @classmethod
    def _read(cls, path: Path) -> dict[str, np.ndarray]:
        def fail(msg: str) -> ScenarioError:
            return ScenarioError(f"{path}: {msg}")

        try:
            handle = open(path, newline="", encoding="utf-8-sig")  # -sig: spreadsheets write a BOM
        except OSError as exc:
            raise fail(f"cannot read trajectory file: {exc.strerror or exc}") from exc
        with handle:
            try:
                # Keep each row's physical line number (1-based) so that errors point at the file's
                # real line even when comments and blank lines were skipped.
                kept = [(n, line) for n, line in enumerate(handle, 1)
                        if line.strip() and not line.lstrip().startswith("#")]
                rows = [next(csv.reader([line])) for _, line in kept]
                line_of = [n for n, _ in kept]
            except (csv.Error, UnicodeDecodeError) as exc:
                raise fail(f"not a readable CSV file: {exc}") from exc
        if not rows:
            raise fail("empty file: expected a header line with columns " + ", ".join(cls._REQUIRED))
        header = [h.strip() for h in rows[0]]
        known = set(cls._KNOWN)
        for name in header:
            if name not in known:
                raise fail(f"unknown column {name!r} (known: {', '.join(sorted(known))})")
        if len(set(header)) != len(header):
            raise fail("a column name appears twice in the header")
        for name in cls._REQUIRED:
            if name not in header:
                raise fail(f"missing required column {name!r}")
        data = rows[1:]
        if len(data) < 5:
            raise fail(f"needs at least 5 data rows, found {len(data)}")
        values = np.empty((len(data), len(header)))
        # Line numbers are the file's physical lines (comments and blank lines counted).
        for i, row in enumerate(data):
            line = line_of[i + 1]
            if len(row) != len(header):
                raise fail(f"line {line}: expected {len(header)} values, found {len(row)}")
            for j, cell in enumerate(row):
                try:
                    v = float(cell)
                except ValueError:
                    raise fail(f"line {line}, column {header[j]!r}: not a number: {cell.strip()!r}") from None
                if not math.isfinite(v):
                    raise fail(f"line {line}, column {header[j]!r}: value must be finite, got {cell.strip()!r}")
                values[i, j] = v
        t = values[:, header.index("t")]
        bad = np.nonzero(np.diff(t) <= 0.0)[0]
        if bad.size:
            i = int(bad[0]) + 1
            raise fail(f"line {line_of[i + 1]}, column 't': time must be strictly increasing ({float(t[i - 1]):.10g} then {float(t[i]):.10g})")
        return {name: values[:, j] for j, name in enumerate(header)}

    def _build(self, columns: dict[str, np.ndarray]) -> None:
        from scipy.interpolate import CubicSpline, make_smoothing_spline

        t = columns["t"]
        self._t = t
        self._given = set(columns)
        self.t_start_s = float(t[0])
        self.t_end_s = float(t[-1])
        self._splines = []
        for pos, vel, acc in self._TRIPLES:
            pos_spline = make_smoothing_spline(t, columns[pos]) if vel not in columns else CubicSpline(t, columns[pos])
            vel_spline = CubicSpline(t, columns[vel]) if vel in columns else pos_spline.derivative()
            acc_spline = CubicSpline(t, columns[acc]) if acc in columns else vel_spline.derivative()
            self._splines.append((pos_spline, vel_spline, acc_spline))

    def sample(self, t_s) -> PlanarMotion:
        t = np.clip(np.asarray(t_s, dtype=float), self.t_start_s, self.t_end_s)
        parts = [np.stack([s[k](t) for s in self._splines], -1) for k in range(3)]
        return PlanarMotion(*parts)


def load_scenario(spec: str, params: ScenarioParams = ScenarioParams()) -> VehicleTrajectory:
    """``horizontal``, ``wave``, a generated family ``FAMILY:SEED`` (``rough:7``, ``sill:3``,
    ``vibration:0``, ``accel:1``, ``ramp:2``; parameters from ``params``) or the path of a
    trajectory CSV file. A ScenarioError names what is wrong."""
    if spec == "horizontal":
        return HorizontalScenario(params.horizontal)
    if spec == "wave":
        return WaveScenario(params.wave)
    if spec.lower().endswith(".csv") or Path(spec).exists():
        return CsvTrajectory(spec)
    from hil.families import make_family, parse_family_spec

    family = parse_family_spec(spec)
    if family is not None:
        return make_family(family[0], family[1], params.families())
    raise ScenarioError(f"unknown scenario {spec!r}: use one of {', '.join(SCENARIO_NAMES)}, a family "
                        f"FAMILY:SEED ({', '.join(FAMILY_NAMES)}; e.g. rough:7) or a .csv file")
