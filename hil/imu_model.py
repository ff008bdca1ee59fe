"""Pure IMU model for the HIL: true vehicle motion in, what the IMU would report out.

Frame and signals: the vehicle frame {2}; specific force (f_y, f_z) [m/s^2] at the IMU's
mount point (about (0, +9.81) at rest on level ground) and the pitch rate omega1 [rad/s].

Per sample at time t (the caller calls at the sample instants, see `sample_times`):

    measured = quantise(saturate(true + bias(t) + white noise)),  published at t + latency_s

- white noise: std = density * sqrt(rate_hz / 2) per sample (noise bandwidth = Nyquist);
- bias: a constant plus a random walk, bias += rw * sqrt(dt) * N(0, 1) between samples;
- saturation at +-full scale, then rounding to the output step (0.01 m/s^2, 1/128 deg/s: the
  J1939 ACC / ARI resolutions, so the values encode exactly);
- a sample is unavailable (`available=False`, values NaN so misuse is loud) with
  `dropout_probability`, or inside a `drop_between` window.

Fault injection (simple, for tests and HIL scenarios): `drop_between(t0, t1)` no samples;
`stuck_between(t0, t1)` repeats the last good output; `spike_at(t, ...)` adds an offset to the
first sample at or after t, once. Windows are half-open [t0, t1).

Determinism: one numpy Generator supplies everything, and every sample draws the same
numbers in the same order whatever the faults, so a fault never shifts the noise of the
samples after it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ImuModelParams", "ImuSample", "ImuModel"]

STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class ImuModelParams:
    """A datasheet-like MEMS IMU read over J1939 at 200 Hz. Units in the names.

    Noise densities: accelerometer 150 ug/sqrt(Hz), gyro 0.01 deg/s/sqrt(Hz). Bias random
    walks are small (a few 1e-4 m/s^2 and 1e-4 rad/s over a minute); constant biases default
    to 0 so runs score the planner, not the sensor; set them to test bias handling.
    """

    rate_hz: float = 200.0
    latency_s: float = 0.003
    accel_noise_density_m_s2_rt_hz: float = 150e-6 * STANDARD_GRAVITY_M_S2
    gyro_noise_density_rad_s_rt_hz: float = math.radians(0.01)
    accel_bias_m_s2: tuple[float, float] = (0.0, 0.0)
    gyro_bias_rad_s: float = 0.0
    accel_bias_random_walk_m_s2_rt_s: float = 5e-5
    gyro_bias_random_walk_rad_s_rt_s: float = 1e-5
    accel_quantisation_m_s2: float = 0.01
    gyro_quantisation_rad_s: float = math.radians(1.0 / 128.0)
    accel_full_scale_m_s2: float = 4.0 * STANDARD_GRAVITY_M_S2
    gyro_full_scale_rad_s: float = math.radians(250.0)
    dropout_probability: float = 0.0

    def validate(self) -> "ImuModelParams":
        def finite(name, value):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value)):
                raise ValueError(f"ImuModelParams.{name} must be a finite number, got {value!r}")

        for name in ("rate_hz", "accel_full_scale_m_s2", "gyro_full_scale_rad_s"):
            value = getattr(self, name)
            finite(name, value)
            if value <= 0:
                raise ValueError(f"ImuModelParams.{name} must be > 0, got {value!r}")
        for name in ("latency_s", "accel_noise_density_m_s2_rt_hz",
                     "gyro_noise_density_rad_s_rt_hz", "accel_bias_random_walk_m_s2_rt_s",
                     "gyro_bias_random_walk_rad_s_rt_s", "accel_quantisation_m_s2",
                     "gyro_quantisation_rad_s"):
            value = getattr(self, name)
            finite(name, value)
            if value < 0:
                raise ValueError(f"ImuModelParams.{name} must be >= 0, got {value!r}")
        finite("gyro_bias_rad_s", self.gyro_bias_rad_s)
        if len(self.accel_bias_m_s2) != 2:
            raise ValueError(f"ImuModelParams.accel_bias_m_s2 must be (b_y, b_z), got {self.accel_bias_m_s2!r}")
        for b in self.accel_bias_m_s2:
            finite("accel_bias_m_s2", b)
        p = self.dropout_probability
        finite("dropout_probability", p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"ImuModelParams.dropout_probability must be in [0, 1], got {p!r}")
        return self

    @property
    def accel_noise_std_m_s2(self) -> float:
        """Per-sample white-noise std of each accel axis [m/s^2] (before quantisation)."""
        return self.accel_noise_density_m_s2_rt_hz * math.sqrt(self.rate_hz / 2.0)

    @property
    def gyro_noise_std_rad_s(self) -> float:
        """Per-sample white-noise std of the gyro [rad/s] (before quantisation)."""
        return self.gyro_noise_density_rad_s_rt_hz * math.sqrt(self.rate_hz / 2.0)


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One IMU output. t_sample: when it was measured [s]; t_publish = t_sample + latency [s]."""

    t_sample: float
    f_measured: np.ndarray      # (2,) (f_y, f_z) in the vehicle frame [m/s^2]; NaN if unavailable
    omega_measured: float       # pitch rate [rad/s]; NaN if unavailable
    available: bool
    t_publish: float


@dataclass
class _Spike:
    t: float
    f_offset: np.ndarray
    omega_offset: float
    fired: bool = False


@dataclass
class _Faults:
    drops: list = field(default_factory=list)
    stucks: list = field(default_factory=list)
    spikes: list = field(default_factory=list)


def _in_any(windows, t):
    return any(t0 <= t < t1 for t0, t1 in windows)


class ImuModel:
    """Stateful IMU emulator (bias walk, held outputs); call `sample` at increasing times."""

    def __init__(self, params: ImuModelParams | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.params = (params or ImuModelParams()).validate()
        if rng is None:
            rng = np.random.default_rng(0)
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self._rng = rng
        p = self.params
        self._accel_bias = np.array(p.accel_bias_m_s2, dtype=float)
        self._gyro_bias = float(p.gyro_bias_rad_s)
        self._t_last = math.nan
        self._last_good: tuple[np.ndarray, float] | None = None
        self._faults = _Faults()
        self.sample_count = 0
        self.unavailable_count = 0

    # ---------------------------------------------------------- schedule
    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def sample_times(self, t_start: float, t_end: float) -> np.ndarray:
        """Sample instants k / rate_hz in [t_start, t_end) [s]."""
        rate = self.params.rate_hz
        k0, k1 = math.ceil(t_start * rate - 1e-9), math.ceil(t_end * rate - 1e-9)
        return np.arange(k0, k1) / rate

    # ---------------------------------------------------- fault injection
    @staticmethod
    def _window(t0: float, t1: float) -> tuple[float, float]:
        t0, t1 = float(t0), float(t1)
        if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
            raise ValueError(f"fault window needs finite t0 < t1, got ({t0!r}, {t1!r})")
        return t0, t1

    def drop_between(self, t0: float, t1: float) -> None:
        """No sample is available for t_sample in [t0, t1)."""
        self._faults.drops.append(self._window(t0, t1))

    def stuck_between(self, t0: float, t1: float) -> None:
        """Samples in [t0, t1) repeat the last good output (a frozen sensor)."""
        self._faults.stucks.append(self._window(t0, t1))

    def spike_at(self, t: float, f_offset=(0.0, 0.0), omega_offset: float = 0.0) -> None:
        """Add (f_offset [m/s^2], omega_offset [rad/s]) to the first sample at or after t."""
        off = np.asarray(f_offset, dtype=float)
        if off.shape != (2,) or not np.all(np.isfinite(off)) or not math.isfinite(omega_offset):
            raise ValueError("spike_at needs a finite f_offset of shape (2,) and omega_offset")
        self._faults.spikes.append(_Spike(float(t), off, float(omega_offset)))

    def clear_faults(self) -> None:
        self._faults = _Faults()

    # ------------------------------------------------------------ sample
    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        return self._accel_bias.copy()

    @property
    def gyro_bias_rad_s(self) -> float:
        return self._gyro_bias

    def sample(self, t: float, f_true_vehicle, omega_true: float) -> ImuSample:
        """The IMU's output for the true specific force (2,) [m/s^2] and pitch rate [rad/s] at t."""
        p = self.params
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if t < self._t_last:
            raise ValueError(f"sample time {t!r} is before the previous {self._t_last!r}")
        f_true = np.asarray(f_true_vehicle, dtype=float)
        if f_true.shape != (2,) or not np.all(np.isfinite(f_true)):
            raise ValueError(f"f_true_vehicle must be finite with shape (2,), got {f_true_vehicle!r}")
        omega_true = float(omega_true)
        if not math.isfinite(omega_true):
            raise ValueError(f"omega_true must be finite, got {omega_true!r}")

        # the same draws every sample, in a fixed order (see module doc)
        white = self._rng.standard_normal(3)
        walk = self._rng.standard_normal(3)
        u_dropout = self._rng.random()

        dt = 0.0 if math.isnan(self._t_last) else t - self._t_last
        self._t_last = t
        if dt > 0.0:
            root_dt = math.sqrt(dt)
            self._accel_bias = self._accel_bias + p.accel_bias_random_walk_m_s2_rt_s * root_dt * walk[:2]
            self._gyro_bias += p.gyro_bias_random_walk_rad_s_rt_s * root_dt * walk[2]
        f = f_true + self._accel_bias + p.accel_noise_std_m_s2 * white[:2]
        w = omega_true + self._gyro_bias + p.gyro_noise_std_rad_s * white[2]
        for spike in self._faults.spikes:
            if not spike.fired and t >= spike.t:
                spike.fired = True
                f = f + spike.f_offset
                w += spike.omega_offset
        f = np.clip(f, -p.accel_full_scale_m_s2, p.accel_full_scale_m_s2)
        w = min(max(w, -p.gyro_full_scale_rad_s), p.gyro_full_scale_rad_s)
        if p.accel_quantisation_m_s2 > 0:
            f = np.round(f / p.accel_quantisation_m_s2) * p.accel_quantisation_m_s2
        if p.gyro_quantisation_rad_s > 0:
            w = round(w / p.gyro_quantisation_rad_s) * p.gyro_quantisation_rad_s

        self.sample_count += 1
        t_publish = t + p.latency_s
        if u_dropout < p.dropout_probability or _in_any(self._faults.drops, t):
            self.unavailable_count += 1
            return ImuSample(t, np.full(2, np.nan), math.nan, False, t_publish)
        if self._last_good is not None and _in_any(self._faults.stucks, t):
            f, w = self._last_good[0].copy(), self._last_good[1]
        else:
            self._last_good = (f.copy(), w)
        f.flags.writeable = False
        return ImuSample(t, f, float(w), True, t_publish)
