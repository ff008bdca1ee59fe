"""The IMU as the firmware sees it: paired J1939 ACC + ARI frames -> checked, time-stamped readings.

Input: decoded ``ACC`` and ``ARI`` frames (:mod:`bus.codec`), handed over by the frame
dispatcher (:class:`hal.dispatch.FrameDispatcher`) with the time the firmware received them
(``t_received_s``, on the firmware's clock). The sample time of a frame is

    t_sample = t_received - measurement_latency        (the frame's byte 7, 0.5 ms per bit)

(``ImuParams.assumed_latency_s`` when the frame says "not available").

Pairing: ACC (specific force) and ARI (pitch rate) of the same sample are joined when their
sample times lie within ``pair_window_s`` of each other; either may come first. A frame whose
partner never comes is dropped when the next frame of its own kind arrives (``unpaired``).

Output: :class:`ImuReading` (vehicle frame {2}: ``f_imu_vehicle = (f_y, f_z)`` = (longitudinal,
vertical) specific force at the IMU in m/s^2, ``omega1_rad_s`` = pitch rate), wrapped in a
:class:`Stamped` that knows its age. A stamped value has no plain ``value`` attribute: the
caller gets it with ``value_if_fresh(now, max_age_s)`` (raises :class:`StaleValueError` when
stale) or says explicitly that it does not care (``value_ignoring_age()``), after ODrive's
"values that know their age".

Plausibility (a failing reading is counted in ``rejected`` / ``rejected_by_reason`` and treated
as lost, never passed on):

- ``not_available``: a used signal decoded to None (J1939 error / not available), or its
  figure of merit says error / not available;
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

from bus.messages import FigureOfMerit

__all__ = ["ImuParams", "ImuReading", "Stamped", "StaleValueError", "ImuSource",
           "IMU_REJECT_REASONS"]

T = TypeVar("T")

IMU_REJECT_REASONS = ("not_available", "not_finite", "out_of_range", "stuck", "jump")

_BAD_FOM = (int(FigureOfMerit.ERROR), int(FigureOfMerit.NOT_AVAILABLE))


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

    def __post_init__(self) -> None:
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
    t_received_s: when the later of its two frames was received [s].
    """

    t_sample_s: float
    f_imu_vehicle: tuple[float, float]
    omega1_rad_s: float
    t_received_s: float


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
        if bus_reader is not None:
            bus_reader.attach(self)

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
        f_y = acc["longitudinal_acceleration"]
        f_z = acc["vertical_acceleration"]
        omega = ari["pitch_rate"]
        reading = ImuReading(t_sample, (f_y, f_z), omega, t_received)
        self.accepted += 1
        if len(self._new) == self._new.maxlen:
            self.queue_overflows += 1
        self._new.append(reading)
        self._latest = Stamped(reading, t_sample, t_received)

    def _check(self, acc: dict, ari: dict) -> str | None:
        p = self.params
        f_y = acc.get("longitudinal_acceleration")
        f_z = acc.get("vertical_acceleration")
        omega = ari.get("pitch_rate")
        if f_y is None or f_z is None or omega is None:
            return "not_available"
        if p.check_figure_of_merit and (
                acc.get("longitudinal_acceleration_fom") in _BAD_FOM
                or acc.get("vertical_acceleration_fom") in _BAD_FOM
                or ari.get("pitch_rate_fom") in _BAD_FOM):
            return "not_available"
        if not (math.isfinite(f_y) and math.isfinite(f_z) and math.isfinite(omega)):
            return "not_finite"
        if abs(f_y) > p.f_abs_max_m_s2 or abs(f_z) > p.f_abs_max_m_s2 \
                or abs(omega) > p.omega_abs_max_rad_s:
            return "out_of_range"
        triple = (f_y, f_z, omega)
        if triple == self._last_raw:
            self._repeat_count += 1
        else:
            self._repeat_count = 1
            self._last_raw = triple
        if p.stuck_samples and self._repeat_count >= p.stuck_samples:
            return "stuck"
        prev = self._previous
        if prev is not None and (abs(f_y - prev[0]) > p.jump_f_m_s2
                                 or abs(f_z - prev[1]) > p.jump_f_m_s2
                                 or abs(omega - prev[2]) > p.jump_omega_rad_s):
            self._jump_count += 1
            if self._jump_count < p.jump_accept_after:
                return "jump"
        self._jump_count = 0
        self._previous = triple
        return None
