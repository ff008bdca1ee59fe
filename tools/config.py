"""One TOML file configures everything (docs/CONTRACTS.md); every key has a default.

The sections map 1:1 onto the frozen parameter dataclasses that the algorithms own (each documents
its keys, units and why its defaults are what they are). The loader is generic over dataclasses:
an unknown key, a value of the wrong type or a value that the dataclass's own validation refuses is
a :class:`ConfigError` that names the file and the dotted key.

    [object]            dz, b, mu_s, k2; 3-D: b_x, k_yy, k_zz (firmware_py.model.ObjectParams,
                                                 firmware_py.model3d.Object3DParams, less g, h0)
    [world]             g
    [platform.geometry] Stewart geometry, h0_m   (firmware_py.kinematics.GeometryParams)
    [platform.limits]   tilt, rate, stroke       (firmware_py.platform.PlatformLimits)
    [cost]              c1..c14 and limits       (firmware_py.cost.CostParams)
    [planner.NAME]      per-planner parameters   (firmware_py.planners.PlannerParams; 3-D:
                        [planner.fmpa3d], [planner.mpc3d] (firmware_py.planners3d); the 3-D washout
                        reads [planner.washout])
    [scenario.NAME]     horizontal, wave, and the families rough, sill, vibration, accel, ramp
                                                 (hil.vehicle.ScenarioParams, hil/families.py);
                        3-D: turn, lane-change, slalom, side-sill, brake-in-turn and the turn
                        family's turn-family (hil.scenarios3d; a key's '-' may be written '_':
                        [scenario.lane_change] is the same table)
    [simulation]        dt_s, imu lever arm
    [firmware]          rate, planner, timeouts, look-ahead (firmware_py.app.FirmwareParams)
    [firmware.imu]      IMU plausibility limits  (hal.imu.ImuParams)
    [firmware.drives]   CiA 402 bring-up, DCF values (hal.drive_bringup.DriveBringupParams)
    [estimator]         Kalman filter noise/gate (firmware_py.estimator.EstimatorParams)
    [actuator]          leg v/a/j limits, stroke (firmware_py.trajectory.LegLimits)
    [bus]               interface, channel, bitrate (hal.canbus.BusParams; unset: can.conf)
    [hil]               seed, rates, bring-up, imu, drive, drives (hil.harness.HilParams)
"""
from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from firmware_py.app import FirmwareParams
from firmware_py.cost import CostParams
from firmware_py.estimator import EstimatorParams
from firmware_py.kinematics import GeometryParams, StewartGeometry
from firmware_py.model import ObjectParams
from firmware_py.model3d import Object3DParams
from firmware_py.planners import PlannerParams
from firmware_py.planners3d import Fmpa3DParams, Mpc3DParams
from firmware_py.platform import PlatformLimits
from firmware_py.platform3d import Platform3DLimits
from firmware_py.trajectory import LegLimits
from hal.canbus import BusParams
from hil.harness import HilParams
from hil.scenarios3d import (BrakeInTurnParams, LaneChangeParams, Scenario3DParams, SideSillParams,
                             SlalomParams, TurnFamilyParams, TurnParams)
from hil.vehicle import ScenarioParams

__all__ = ["ConfigError", "Config", "load_config", "config_from_dict", "config_to_dict"]


class ConfigError(ValueError):
    """A configuration file or value is bad; the message names the file and the key."""


@dataclass(frozen=True)
class ObjectSection:
    """The ``[object]`` section: the object on the tray (defaults: a 10 cm cube, docs/PHYSICS.md).

    dz [m] centre of mass above the tray; b [m] base width along the direction of travel (the
    3-D model's b_y); mu_s [-] static friction; k2 [m^2] I_xx / m (omit for a solid cube:
    (b^2 + (2 dz)^2) / 12). 3-D runs only (docs/PHYSICS3D.md): b_x [m] the base's side across
    (omit: b), k_yy, k_zz [m^2] I_yy / m and I_zz / m (omit: the solid box b_x by b by 2 dz).
    """

    dz: float = 0.05
    b: float = 0.10
    mu_s: float = 0.3
    k2: float | None = None
    b_x: float | None = None
    k_yy: float | None = None
    k_zz: float | None = None

    def __post_init__(self) -> None:
        planar = ObjectParams(dz=self.dz, b=self.b, mu_s=self.mu_s, k2=self.k2)  # validates
        Object3DParams.from_planar(planar, b_x=self.b_x, k_yy=self.k_yy, k_zz=self.k_zz)  # validates


@dataclass(frozen=True)
class ScenarioSection(ScenarioParams):
    """The ``[scenario]`` section: the planar scenarios' and families' tables
    (:class:`hil.vehicle.ScenarioParams`) and the 3-D scenarios' (:mod:`hil.scenarios3d`):
    ``[scenario.turn]``, ``[scenario.lane-change]``, ``[scenario.slalom]``,
    ``[scenario.side-sill]``, ``[scenario.brake-in-turn]`` (``[scenario.brake-in-turn.turn]``
    its turn), and the 3-D turn family's ``[scenario.turn-family]``."""

    turn: TurnParams = field(default_factory=TurnParams)
    lane_change: LaneChangeParams = field(default_factory=LaneChangeParams)
    slalom: SlalomParams = field(default_factory=SlalomParams)
    side_sill: SideSillParams = field(default_factory=SideSillParams)
    brake_in_turn: BrakeInTurnParams = field(default_factory=BrakeInTurnParams)
    turn_family: TurnFamilyParams = field(default_factory=TurnFamilyParams)

    def scenarios3d(self) -> Scenario3DParams:
        return Scenario3DParams(self.turn, self.lane_change, self.slalom, self.side_sill, self.brake_in_turn,
                                self.turn_family)


@dataclass(frozen=True)
class PlannerSection(PlannerParams):
    """The ``[planner]`` section: the planar planners' tables (:class:`firmware_py.planners.
    PlannerParams`) and ``[planner.fmpa3d]`` (``[planner.fmpa3d.pendulum]`` its pendulum) of the
    6-DOF FMPA (:class:`firmware_py.planners3d.Fmpa3DParams`), ``[planner.mpc3d]`` of the 6-DOF
    MPC (:class:`firmware_py.planners3d.Mpc3DParams`)."""

    fmpa3d: Fmpa3DParams = field(default_factory=Fmpa3DParams)
    mpc3d: Mpc3DParams = field(default_factory=Mpc3DParams)


@dataclass(frozen=True)
class WorldSection:
    """The ``[world]`` section: g [m/s^2]."""

    g: float = 9.81

    def __post_init__(self) -> None:
        if not (math.isfinite(self.g) and self.g > 0.0):
            raise ValueError(f"world.g must be a positive number, got {self.g!r}")


@dataclass(frozen=True)
class PlatformSection:
    """The ``[platform]`` section: geometry and motion limits."""

    geometry: GeometryParams = field(default_factory=GeometryParams)
    limits: PlatformLimits = field(default_factory=PlatformLimits)
    leg_rate_max_m_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.leg_rate_max_m_s) and self.leg_rate_max_m_s > 0.0):
            raise ValueError(f"platform.leg_rate_max_m_s must be a positive number, got {self.leg_rate_max_m_s!r}")


@dataclass(frozen=True)
class SimulationSection:
    """The ``[simulation]`` section of ``aac simulate`` (ideal sensing and actuation).

    dt_s: control step [s] (200 Hz as in the paper).
    """

    dt_s: float = 0.005

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and 1e-4 <= self.dt_s <= 0.1):
            raise ValueError(f"simulation.dt_s must lie in [1e-4, 0.1] s, got {self.dt_s!r}")


@dataclass(frozen=True)
class Config:
    """The whole configuration; build it with :func:`load_config` or :func:`config_from_dict`."""

    world: WorldSection = field(default_factory=WorldSection)
    object: ObjectSection = field(default_factory=ObjectSection)
    platform: PlatformSection = field(default_factory=PlatformSection)
    cost: CostParams = field(default_factory=CostParams)
    planner: PlannerSection = field(default_factory=PlannerSection)
    scenario: ScenarioSection = field(default_factory=ScenarioSection)
    simulation: SimulationSection = field(default_factory=SimulationSection)
    hil: HilParams = field(default_factory=HilParams)
    firmware: FirmwareParams = field(default_factory=FirmwareParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    actuator: LegLimits = field(default_factory=LegLimits)
    bus: BusParams = field(default_factory=BusParams)

    def model_params(self) -> ObjectParams:
        """The model's parameters; h0 is the platform's neutral height."""
        o = self.object
        return ObjectParams(g=self.world.g, h0=self.platform.geometry.h0_m, dz=o.dz, b=o.b, mu_s=o.mu_s, k2=o.k2)

    def model3d_params(self) -> Object3DParams:
        """The 3-D model's parameters: the planar ones (b = b_y, k2 = k_xx) and b_x, k_yy, k_zz."""
        o = self.object
        return Object3DParams.from_planar(self.model_params(), b_x=o.b_x, k_yy=o.k_yy, k_zz=o.k_zz)

    def limits3d(self) -> Platform3DLimits:
        """The 6-DOF limits: tilt cone and translation box from ``[platform.limits]`` (the yaw
        limits keep their defaults, docs/PHYSICS3D.md)."""
        return Platform3DLimits.from_planar(self.platform.limits)

    def geometry(self) -> StewartGeometry:
        return StewartGeometry.from_params(self.platform.geometry)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp, key: str, base: Any = None):
    """Check/convert one TOML value against a dataclass field type; a table for a dataclass
    field overrides ``base`` (the field's default), so the keys it does not give keep it."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key, base)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table [{key}], got {type(value).__name__}")
        return _build(tp, value, key, base if isinstance(base, tp) else None)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    raise ConfigError(f"{key}: unsupported type {_type_name(tp)}")  # pragma: no cover


def _field_default(f: dataclasses.Field) -> Any:
    """A dataclass field's default value (a fresh one from its factory), None without one."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _build(cls, table: dict, prefix: str, base: Any = None):
    """``cls`` from a TOML table. The keys not given take ``base``'s values where there is one
    (a nested section's default as its parent declares it: ``[planner.fmpa3.fmpa]`` keeps the
    3DOF-FMPA's own look-ahead, not FmpaParams' class default), else the class defaults."""
    hints = typing.get_type_hints(cls)
    init_fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    names = set(init_fields)
    if any("-" in key for key in table):  # 'lane-change' is the field lane_change (scenario names)
        spelled = {}
        for key in table:
            name = key.replace("-", "_") if key.replace("-", "_") in names else key
            if name in spelled:
                raise ConfigError(f"{prefix + '.' if prefix else ''}{key}: given twice "
                                  f"(as {spelled[name]!r} and {key!r})")
            spelled[name] = key
        table = {name: table[key] for name, key in spelled.items()}
    for key in table:
        if key not in names:
            dotted = f"{prefix}.{key}" if prefix else key
            raise ConfigError(f"unknown key {dotted!r} (known here: {', '.join(sorted(names))})")
    kwargs = {}
    for name in names:
        if name in table:
            dotted = f"{prefix}.{name}" if prefix else name
            nested = table[name]
            default = (getattr(base, name) if base is not None else _field_default(init_fields[name])
                       ) if isinstance(nested, dict) else None
            kwargs[name] = _convert(nested, hints[name], dotted, default)
    try:
        obj = dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
        validate = getattr(obj, "validate", None)
        if callable(validate):  # dataclasses that validate on demand, not in __post_init__
            validate()
        return obj
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        where = prefix or "config"
        text = str(exc)  # the dataclasses' own messages usually name the dotted key already
        named = text.startswith((f"{where}.", f"{where.replace('_', '-')}."))
        raise ConfigError(text if named else f"{where}: {text}") from exc


def config_from_dict(table: dict) -> Config:
    """Build a :class:`Config` from a parsed TOML table (keys not given take their defaults)."""
    return _build(Config, table, "")


def read_toml(path: Path, what: str) -> dict:
    """Parse a TOML file; a ConfigError names the file when it cannot be read or parsed."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {what}: {exc.strerror or exc}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # TOML is UTF-8 only
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def load_config(path: str | Path | None = None) -> Config:
    """Read a TOML file (``None``: all defaults). Errors name the file and the key."""
    if path is None:
        return Config()
    path = Path(path)
    table = read_toml(path, "configuration")
    try:
        return config_from_dict(table)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def config_to_dict(value) -> Any:
    """The configuration as plain data (for summary.json and ``aac config``)."""
    if dataclasses.is_dataclass(value):
        return {f.name: config_to_dict(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [config_to_dict(v) for v in value]
    return value
