"""The IMU as the firmware sees it: paired J1939 ACC + ARI frames -> checked, time-stamped readings.

Input: decoded ``ACC`` and ``ARI`` frames (:mod:`bus.codec`), handed over by the frame
dispatcher (:class:`hal.dispatch.FrameDispatcher`) with the time the firmware received them
(``t_received_s``, on the firmware's clock). The sample time of a frame is

    t_sample = t_received - measurement_latency        (the frame's byte 7, 0.5 ms per bit)

(``ImuParams.assumed_latency_s`` when the frame says "not available").

Pairing: ACC (specific force) and ARI (pitch rate) of the same sample are joined when their
sample times lie within ``pair_window_s`` of each other; either may come first. A frame whose
partner never comes is dropped when the next frame of its own kind arrives (``unpaired``).

Receive time: with ``ImuParams.receive_timestamp = "frame"`` (default) ``t_received`` is the
frame's own receive timestamp (python-can's ``msg.timestamp``, set by the kernel or the adapter;
by the emulated bus in the HIL) mapped onto the firmware's clock by the dispatcher's
:class:`hal.dispatch.FrameClock` (it falls back to the drain time until it has checked that the
bus's timestamps run at the firmware clock's rate); ``"drain"`` uses the drain time.

Mount (``ImuParams.axes``, ``mount_tilt_rad``): J1939 ACC gives the specific force along the
IMU's three signal axes (lateral, longitudinal, vertical = signal axes 1, 2, 3), ARI the rates
about the same axes (pitch about axis 1, roll about 2, yaw about 3; each positive by the right-hand
rule about its signed axis). ``axes`` names where each signal axis points on the vehicle, e.g.
``"x_right_y_forward_z_up"`` (the default: the J1939 axes are ours) or ``"x_forward_y_left_z_up"``
(signal 1 points forward, 2 left, 3 up); any of the 48 signed permutations. ``mount_tilt_rad`` is a
small extra rotation (rotation vector, vehicle axes) of the IMU on top of it. Vehicle-frame vectors
are ``v = R_mount @ v_signal`` with ``R_mount = Rot(mount_tilt_rad) @ A(axes)``
(:func:`mount_rotation`); the emulator (``hil.imu_node``) uses the same functions backwards.

Output: :class:`ImuReading` (vehicle frame {2}: ``f_imu_vehicle = (f_y, f_z)`` specific force at
the IMU in m/s^2, ``omega1_rad_s`` = pitch rate, and the 3-D vectors ``f_imu_vehicle_3d``,
``omega_vehicle_3d`` (x right, y forward, z up) after the mount mapping), wrapped in a
:class:`Stamped` that knows its age. A stamped value has no plain ``value`` attribute: the
caller gets it with ``value_if_fresh(now, max_age_s)`` (raises :class:`StaleValueError` when
stale) or says explicitly that it does not care (``value_ignoring_age()``), after ODrive's
"values that know their age".

Plausibility (a failing reading is counted in ``rejected`` / ``rejected_by_reason`` and treated
as lost, never passed on):

- ``not_available``: a used signal decoded to None (J1939 error / not available), or its
  figure of merit says error / not available. "Used" are the signals the mount maps onto the
  vehicle's y and z force and its x rate (the planar estimator's inputs); the other signals fill
  the 3-D vectors when valid and are NaN there otherwise (issue 11's 3-D estimator will need them);
- ``not_finite``: NaN or infinity;
- ``out_of_range``: |f| beyond ``f_abs_max_m_s2`` or |omega1| beyond ``omega_abs_max_rad_s``;
- ``stuck``: the triple (f_y, f_z, omega1) repeated exactly ``stuck_samples`` times in a row
  (a frozen sensor; 0 disables the check: a noise-free emulated IMU at rest would trip it);
- ``jump``: a change from the last plausible reading beyond ``jump_f_m_s2`` or
  ``jump_omega_rad_s`` in one sample; after ``jump_accept_after`` such readings in a row the
  new level is taken as real (a step, not a spike) and accepted.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Generic, NamedTuple, TypeVar

import numpy as np

from bus.messages import DEFAULT_IMU_SOURCE_ADDRESS, FigureOfMerit

__all__ = ["ImuParams", "ImuReading", "Stamped", "StaleValueError", "ImuSource",
           "IMU_REJECT_REASONS", "axes_matrix", "rotation_from_vector", "mount_rotation",
           "ACC_SIGNALS", "ARI_SIGNALS", "DEFAULT_IMU_AXES"]

T = TypeVar("T")

IMU_REJECT_REASONS = ("not_available", "not_finite", "out_of_range", "stuck", "jump")

_BAD_FOM = (int(FigureOfMerit.ERROR), int(FigureOfMerit.NOT_AVAILABLE))

ACC_SIGNALS = ("lateral_acceleration", "longitudinal_acceleration", "vertical_acceleration")
"""J1939 ACC signals of signal axes 1, 2, 3."""
ARI_SIGNALS = ("pitch_rate", "roll_rate", "yaw_rate")
"""J1939 ARI signals: rates about signal axes 1, 2, 3."""
DEFAULT_IMU_AXES = "x_right_y_forward_z_up"

_DIRECTIONS = {"right": (1, 0, 0), "left": (-1, 0, 0), "forward": (0, 1, 0),
               "back": (0, -1, 0), "backward": (0, -1, 0), "up": (0, 0, 1), "down": (0, 0, -1)}


def axes_matrix(axes: str) -> tuple[tuple[int, int, int], ...]:
    """The signed permutation A (rows = vehicle x, y, z) of a mount name ``x_<d>_y_<d>_z_<d>``.

    ``<d>`` in right, left, forward, back(ward), up, down says where signal axis 1 (x: J1939
    lateral / pitch rate), 2 (y: longitudinal / roll rate) and 3 (z: vertical / yaw rate) point
    on the vehicle; v_vehicle = A @ v_signal. The three must be distinct axes (a mirrored set,
    determinant -1, is allowed: some IMUs state ISO 8855 signs). ValueError names the problem.
    """
    parts = axes.split("_") if isinstance(axes, str) else []
    if len(parts) != 6 or parts[0::2] != ["x", "y", "z"] or any(d not in _DIRECTIONS for d in parts[1::2]):
        raise ValueError(f"IMU axes {axes!r}: expected 'x_<d>_y_<d>_z_<d>' with <d> one of "
                         f"{', '.join(sorted(_DIRECTIONS))} (e.g. 'x_forward_y_left_z_up')")
    cols = [_DIRECTIONS[d] for d in parts[1::2]]
    if len({tuple(abs(c) for c in col) for col in cols}) != 3:
        raise ValueError(f"IMU axes {axes!r}: two signal axes point along the same vehicle axis")
    return tuple(tuple(cols[j][i] for j in range(3)) for i in range(3))


def rotation_from_vector(r) -> np.ndarray:
    """Rotation matrix of the rotation vector ``r`` [rad] (axis * angle; Rodrigues)."""
    r = np.asarray(r, dtype=float).reshape(3)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def mount_rotation(axes: str = DEFAULT_IMU_AXES, tilt_rad=(0.0, 0.0, 0.0)) -> np.ndarray:
    """R_mount = Rot(tilt_rad) @ A(axes): v_vehicle = R_mount @ v_signal (see module doc)."""
    return rotation_from_vector(tilt_rad) @ np.array(axes_matrix(axes), dtype=float)


class StaleValueError(RuntimeError):
    """A stamped value was asked for although it is older than the allowed age."""


@dataclass(frozen=True)
class ImuParams:
    """Pairing and plausibility limits of :class:`ImuSource` (SI units).

    The range limits sit just inside the default IMU's full scale (4 g, 250 deg/s is far
    beyond any pitch rate of a vehicle: 3 rad/s is already a tumble); the jump limits are
    far beyond what a vehicle's rigid-body motion does in 5 ms, yet catch bit errors and
    glitches of several m/s^2.
    """

    pair_window_s: float = 0.0015
    """ACC and ARI are of the same sample when their sample times differ by at most this."""
    assumed_latency_s: float = 0.003
    """Latency used when a frame's measurement_latency is "not available" [s]."""
    f_abs_max_m_s2: float = 39.0
    """Plausible |f_y|, |f_z| [m/s^2]."""
    omega_abs_max_rad_s: float = 3.0
    """Plausible |pitch rate| [rad/s]."""
    stuck_samples: int = 40
    """Readings identical in all three channels this many times in a row are 'stuck' (0: off)."""
    jump_f_m_s2: float = 15.0
    """Largest plausible change of f_y or f_z between consecutive readings [m/s^2]."""
    jump_omega_rad_s: float = 1.0
    """Largest plausible change of the pitch rate between consecutive readings [rad/s]."""
    jump_accept_after: int = 3
    """After this many 'jump' rejections in a row the new level is accepted."""
    check_figure_of_merit: bool = True
    """Reject readings whose used axes report FOM error / not available."""
    queue_length: int = 16
    """New readings kept for the consumer between two `take_new` calls (oldest dropped)."""
    source_address: int = DEFAULT_IMU_SOURCE_ADDRESS
    """The IMU's J1939 source address (0..0xFD); frames of any priority are accepted."""
    axes: str = DEFAULT_IMU_AXES
    """Where the IMU's signal axes point on the vehicle (see the module doc)."""
    mount_tilt_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Known small extra rotation of the IMU (rotation vector, vehicle axes) [rad], |.| <= 0.2."""
    receive_timestamp: str = "frame"
    """"frame": the frame's receive timestamp (mapped onto the firmware clock); "drain": the
    time the firmware drained it."""

    def __post_init__(self) -> None:
        sa = self.source_address
        if isinstance(sa, bool) or not isinstance(sa, int) or not 0 <= sa <= 0xFD:
            raise ValueError(f"ImuParams.source_address must be an integer in 0..0xFD (253), got {sa!r}")
        axes_matrix(self.axes)
        tilt = self.mount_tilt_rad
        if len(tilt) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in tilt) \
                or math.sqrt(sum(v * v for v in tilt)) > 0.2:
            raise ValueError(f"ImuParams.mount_tilt_rad must be 3 finite numbers of norm <= 0.2 rad, "
                             f"got {tilt!r}")
        if self.receive_timestamp not in ("frame", "drain"):
            raise ValueError(f"ImuParams.receive_timestamp must be 'frame' or 'drain', got "
                             f"{self.receive_timestamp!r}")
        for name in ("pair_window_s", "f_abs_max_m_s2", "omega_abs_max_rad_s", "jump_f_m_s2",
                     "jump_omega_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ImuParams.{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.assumed_latency_s) and self.assumed_latency_s >= 0.0):
            raise ValueError(f"ImuParams.assumed_latency_s must be >= 0, got {self.assumed_latency_s!r}")
        for name, low in (("stuck_samples", 0), ("jump_accept_after", 1), ("queue_length", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"ImuParams.{name} must be an integer >= {low}, got {value!r}")


class ImuReading(NamedTuple):
    """One paired IMU sample in the vehicle frame {2}.

    t_sample_s: when it was measured [s] (firmware clock); f_imu_vehicle: (f_y, f_z) specific
    force at the IMU [m/s^2] (a tuple of floats); omega1_rad_s: pitch rate [rad/s];
    t_received_s: when the later of its two frames was received [s]; f_imu_vehicle_3d /
    omega_vehicle_3d: (x, y, z) specific force [m/s^2] and angular rate [rad/s] (NaN where a
    signal the planar path does not need was not available).
    """

    t_sample_s: float
    f_imu_vehicle: tuple[float, float]
    omega1_rad_s: float
    t_received_s: float
    f_imu_vehicle_3d: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    omega_vehicle_3d: tuple[float, float, float] = (math.nan, math.nan, math.nan)


class Stamped(Generic[T]):
    """A value with its sample time; it must be asked for with its age in mind."""

    __slots__ = ("_value", "t_sample_s", "t_received_s")

    def __init__(self, value: T, t_sample_s: float, t_received_s: float | None = None) -> None:
        self._value = value
        self.t_sample_s = float(t_sample_s)
        self.t_received_s = float(t_sample_s if t_received_s is None else t_received_s)

    def age_s(self, now: float) -> float:
        """now - sample time [s]."""
        return now - self.t_sample_s

    def is_stale(self, now: float, max_age_s: float) -> bool:
        """True when the value is older than ``max_age_s`` at ``now``."""
        return now - self.t_sample_s > max_age_s

    def value_if_fresh(self, now: float, max_age_s: float) -> T:
        """The value; StaleValueError when it is older than ``max_age_s``."""
        age = now - self.t_sample_s
        if age > max_age_s:
            raise StaleValueError(f"value sampled at {self.t_sample_s:.6f} s is {age * 1e3:.1f} ms "
                                  f"old at {now:.6f} s (allowed {max_age_s * 1e3:.1f} ms)")
        return self._value

    def value_ignoring_age(self) -> T:
        """The value whatever its age: the caller states that it knows it may be stale."""
        return self._value

    def __repr__(self) -> str:
        return f"Stamped({self._value!r}, t_sample_s={self.t_sample_s!r})"


def _dot(r0: float, r1: float, r2: float, v: list) -> float:
    """r . v, with 0 * NaN = 0 (an unavailable signal that the row does not use stays out)."""
    out = 0.0
    if r0:
        out += r0 * v[0]
    if r1:
        out += r1 * v[1]
    if r2:
        out += r2 * v[2]
    return out


class ImuSource:
    """Pairs ACC + ARI frames into checked :class:`ImuReading` values (see module doc).

    ``bus_reader``: a frame dispatcher with ``attach(sink)`` (or None: call :meth:`feed`
    yourself); ``clock``: the firmware clock (used only by :meth:`latest_age_s`).
    """

    handled_kinds = ("ACC", "ARI")

    def __init__(self, bus_reader: Any = None, clock: Any = None,
                 params: ImuParams | None = None) -> None:
        self.params = params or ImuParams()
        self.clock = clock
        self._new: deque[ImuReading] = deque(maxlen=self.params.queue_length)
        self._latest: Stamped[ImuReading] | None = None
        self._pending_acc: tuple | None = None  # (t_sample, t_received, values)
        self._pending_ari: tuple | None = None
        self._previous: tuple[float, float, float] | None = None  # last plausible triple
        self._last_raw: tuple[float, float, float] | None = None
        self._repeat_count = 0
        self._jump_count = 0
        self.frames = 0
        self.samples = 0          # paired readings (plausible or not)
        self.accepted = 0
        self.rejected = 0
        self.rejected_by_reason = dict.fromkeys(IMU_REJECT_REASONS, 0)
        self.unpaired = 0
        self.latency_not_available = 0
        self.queue_overflows = 0
        r = mount_rotation(self.params.axes, self.params.mount_tilt_rad)
        self.r_mount = r
        self._r = tuple(tuple(float(v) for v in row) for row in r)
        # the signals the planar path needs: those that reach the vehicle's f_y, f_z / omega_x
        self._used_acc = tuple(ACC_SIGNALS[j] for j in range(3) if abs(r[1, j]) > 1e-12 or abs(r[2, j]) > 1e-12)
        self._used_ari = tuple(ARI_SIGNALS[j] for j in range(3) if abs(r[0, j]) > 1e-12)
        self._frame_clock = None
        if bus_reader is not None:
            bus_reader.attach(self)
            if self.params.receive_timestamp == "frame":
                self._frame_clock = getattr(bus_reader, "frame_clock", None)

    # ---------------------------------------------------------------- output
    @property
    def latest(self) -> Stamped[ImuReading] | None:
        """The newest plausible reading (None before the first)."""
        return self._latest

    def latest_age_s(self, now: float | None = None) -> float:
        """Age of the newest plausible reading [s] (inf before the first)."""
        if self._latest is None:
            return math.inf
        return (self.clock.now() if now is None else now) - self._latest.t_sample_s

    def take_new(self) -> list[ImuReading]:
        """Plausible readings that arrived since the last call, oldest first."""
        if not self._new:
            return []
        out = list(self._new)
        self._new.clear()
        return out

    def has_new(self) -> bool:
        return bool(self._new)

    def counters(self) -> dict[str, int]:
        return {"imu_frames": self.frames, "imu_samples": self.samples,
                "imu_accepted": self.accepted, "imu_rejected": self.rejected,
                "imu_unpaired": self.unpaired,
                "imu_latency_not_available": self.latency_not_available,
                "imu_queue_overflows": self.queue_overflows,
                **{f"imu_rejected_{k}": v for k, v in self.rejected_by_reason.items()}}

    # ----------------------------------------------------------------- input
    def feed(self, decoded, t_received_s: float) -> None:
        """One decoded ACC or ARI frame, received at ``t_received_s`` (firmware clock)."""
        values = decoded.values
        self.frames += 1
        frame_clock = self._frame_clock
        if frame_clock is not None:
            t_received_s = frame_clock.local_time(getattr(decoded, "timestamp", 0.0), t_received_s)
        latency = values.get("measurement_latency")
        if latency is None:
            latency = self.params.assumed_latency_s
            self.latency_not_available += 1
        t_sample = t_received_s - latency
        window = self.params.pair_window_s
        if decoded.name == "ACC":
            other = self._pending_ari
            if other is not None and abs(other[0] - t_sample) <= window:
                self._pending_ari = None
                self._pair(values, other[2], t_sample, t_received_s)
                return
            if self._pending_acc is not None:
                self.unpaired += 1
            self._pending_acc = (t_sample, t_received_s, values)
        else:  # ARI
            other = self._pending_acc
            if other is not None and abs(other[0] - t_sample) <= window:
                self._pending_acc = None
                self._pair(other[2], values, other[0], t_received_s)
                return
            if self._pending_ari is not None:
                self.unpaired += 1
            self._pending_ari = (t_sample, t_received_s, values)

    def _pair(self, acc: dict, ari: dict, t_sample: float, t_received: float) -> None:
        self.samples += 1
        reason = self._check(acc, ari)
        if reason is not None:
            self.rejected += 1
            self.rejected_by_reason[reason] += 1
            return
        nan = math.nan
        a = [acc.get(name) for name in ACC_SIGNALS]
        w = [ari.get(name) for name in ARI_SIGNALS]
        a = [nan if v is None else v for v in a]
        w = [nan if v is None else v for v in w]
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._r
        f3 = (_dot(r00, r01, r02, a), _dot(r10, r11, r12, a), _dot(r20, r21, r22, a))
        w3 = (_dot(r00, r01, r02, w), _dot(r10, r11, r12, w), _dot(r20, r21, r22, w))
        reading = ImuReading(t_sample, (f3[1], f3[2]), w3[0], t_received, f3, w3)
        self.accepted += 1
        if len(self._new) == self._new.maxlen:
            self.queue_overflows += 1
        self._new.append(reading)
        self._latest = Stamped(reading, t_sample, t_received)

    def _check(self, acc: dict, ari: dict) -> str | None:
        p = self.params
        used_f = [acc.get(name) for name in self._used_acc]
        used_w = [ari.get(name) for name in self._used_ari]
        if None in used_f or None in used_w:
            return "not_available"
        if p.check_figure_of_merit and (
                any(acc.get(name + "_fom") in _BAD_FOM for name in self._used_acc)
                or any(ari.get(name + "_fom") in _BAD_FOM for name in self._used_ari)):
            return "not_available"
        if not all(math.isfinite(v) for v in used_f + used_w):
            return "not_finite"
        if any(abs(v) > p.f_abs_max_m_s2 for v in used_f) \
                or any(abs(v) > p.omega_abs_max_rad_s for v in used_w):
            return "out_of_range"
        # the stuck / jump checks on the raw signals (of the default mount: f_y, f_z, omega_x)
        triple = tuple(used_f + used_w)
        if triple == self._last_raw:
            self._repeat_count += 1
        else:
            self._repeat_count = 1
            self._last_raw = triple
        if p.stuck_samples and self._repeat_count >= p.stuck_samples:
            return "stuck"
        prev = self._previous
        n_f = len(used_f)
        if prev is not None and len(prev) == len(triple) and (
                any(abs(triple[i] - prev[i]) > p.jump_f_m_s2 for i in range(n_f))
                or any(abs(triple[i] - prev[i]) > p.jump_omega_rad_s for i in range(n_f, len(triple)))):
            self._jump_count += 1
            if self._jump_count < p.jump_accept_after:
                return "jump"
        self._jump_count = 0
        self._previous = triple
        return None
