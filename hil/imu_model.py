"""Pure IMU model for the HIL: true motion along the sensor's axes in, what the IMU reports out.

Signals: the IMU's own three axes. :meth:`ImuModel.sample_3d` takes the specific force (3,)
[m/s^2] and the angular rate (3,) [rad/s] along the sensor's axes (the caller,
:mod:`hil.imu_node`, turns the vehicle's motion into them through the mount). The planar
:meth:`ImuModel.sample` is the same model on (0, f_y, f_z) and (omega1, 0, 0); it reports the
y, z force and the x rate (the vehicle frame {2} when the sensor's axes are the vehicle's).

Per sample k (the caller calls at the sample instants, see `sample_times`):

    measured = quantise(saturate(true + bias(t) + white noise)),  published at t + latency_s

- clock: the IMU's own oscillator; sample k is taken at t_k = clock_phase_s + k / (rate_hz
  (1 + clock_rate_offset)): a free-running IMU is neither at its nominal rate nor in phase
  with the controller (0 and 0: the nominal grid k / rate_hz);
- white noise: std = density * sqrt(rate_hz / 2) per sample (noise bandwidth = Nyquist);
- bias: a constant plus a random walk per axis, bias += rw * sqrt(dt) * N(0, 1) between samples;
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
    walks are small (a few 1e-4 m/s^2 and 1e-4 rad/s over a minute). The constant biases and
    the clock's offset default to 0 here (the model alone is ideal); the HIL draws a unit's
    variation on top (``hil.harness.ImuVariationParams``). Biases are per sensor axis: three
    values (x, y, z), or two (y, z) for the planar form (x = 0); a gyro bias is three values or
    one (the x rate).
    """

    rate_hz: float = 200.0
    clock_rate_offset: float = 0.0
    """The IMU clock's rate error (a fraction: 0.01 = 1 % fast), |.| < 0.1."""
    clock_phase_s: float = 0.0
    """Time of sample 0 [s] (the clock's phase), >= 0."""
    latency_s: float = 0.003
    accel_noise_density_m_s2_rt_hz: float = 150e-6 * STANDARD_GRAVITY_M_S2
    gyro_noise_density_rad_s_rt_hz: float = math.radians(0.01)
    accel_bias_m_s2: tuple[float, ...] = (0.0, 0.0, 0.0)
    gyro_bias_rad_s: float | tuple[float, float, float] = 0.0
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
                     "gyro_quantisation_rad_s", "clock_phase_s"):
            value = getattr(self, name)
            finite(name, value)
            if value < 0:
                raise ValueError(f"ImuModelParams.{name} must be >= 0, got {value!r}")
        finite("clock_rate_offset", self.clock_rate_offset)
        if abs(self.clock_rate_offset) >= 0.1:
            raise ValueError("ImuModelParams.clock_rate_offset must lie in (-0.1, 0.1), got "
                             f"{self.clock_rate_offset!r}")
        gb = self.gyro_bias_rad_s
        if isinstance(gb, (tuple, list)):
            if len(gb) != 3:
                raise ValueError("ImuModelParams.gyro_bias_rad_s must be one number or "
                                 f"(b_x, b_y, b_z), got {gb!r}")
            for b in gb:
                finite("gyro_bias_rad_s", b)
        else:
            finite("gyro_bias_rad_s", gb)
        if len(self.accel_bias_m_s2) not in (2, 3):
            raise ValueError("ImuModelParams.accel_bias_m_s2 must be (b_y, b_z) or (b_x, b_y, b_z), "
                             f"got {self.accel_bias_m_s2!r}")
        for b in self.accel_bias_m_s2:
            finite("accel_bias_m_s2", b)
        p = self.dropout_probability
        finite("dropout_probability", p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"ImuModelParams.dropout_probability must be in [0, 1], got {p!r}")
        return self

    @property
    def accel_bias_3d_m_s2(self) -> tuple[float, float, float]:
        """The constant accelerometer bias per sensor axis (x, y, z) [m/s^2]."""
        b = tuple(float(v) for v in self.accel_bias_m_s2)
        return b if len(b) == 3 else (0.0,) + b

    @property
    def gyro_bias_3d_rad_s(self) -> tuple[float, float, float]:
        """The constant gyro bias per sensor axis (x, y, z) [rad/s]."""
        gb = self.gyro_bias_rad_s
        if isinstance(gb, (tuple, list)):
            return tuple(float(v) for v in gb)
        return (float(gb), 0.0, 0.0)

    @property
    def effective_rate_hz(self) -> float:
        """The rate the IMU's clock actually runs at [Hz]."""
        return self.rate_hz * (1.0 + self.clock_rate_offset)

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
    """One IMU output. t_sample: when it was measured [s]; t_publish = t_sample + latency [s].

    f_measured / omega_measured: the planar part (y, z force [m/s^2]; x rate [rad/s]);
    f_measured_3d / omega_measured_3d: all three sensor axes. NaN when unavailable.
    """

    t_sample: float
    f_measured: np.ndarray
    omega_measured: float
    available: bool
    t_publish: float
    f_measured_3d: np.ndarray | None = None
    omega_measured_3d: np.ndarray | None = None


@dataclass
class _Spike:
    t: float
    f_offset: np.ndarray
    omega_offset: np.ndarray
    fired: bool = False


@dataclass
class _Faults:
    drops: list = field(default_factory=list)
    stucks: list = field(default_factory=list)
    spikes: list = field(default_factory=list)


_FLOAT64 = np.dtype(np.float64)


def _clip_float(x: float, lo: float, hi: float) -> float:
    """np.minimum(np.maximum(x, lo), hi) for one float (NaN stays NaN)."""
    if x != x:
        return x
    return hi if x > hi else (lo if x < lo else x)


def _in_any(windows, t):
    return bool(windows) and any(t0 <= t < t1 for t0, t1 in windows)


def _vector3(value, name: str, planar_index) -> np.ndarray:
    """(3,) from a (3,) vector or from its planar part (shape (2,) -> y, z; scalar -> x)."""
    if value.__class__ is np.ndarray and value.dtype == _FLOAT64 and value.shape == (3,):
        # the per-sample case: three plain-float finiteness checks instead of numpy reductions
        x, y, z = value.tolist()
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            return value
    a = np.asarray(value, dtype=float)
    if planar_index == "yz" and a.shape == (2,):
        a = np.array([0.0, a[0], a[1]])
    elif planar_index == "x" and a.shape == ():
        a = np.array([float(a), 0.0, 0.0])
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite with shape (3,), got {value!r}")
    return a


class ImuModel:
    """Stateful IMU emulator (clock, bias walk, held outputs); call `sample` / `sample_3d` at
    increasing times (the instants of `sample_time(k)`)."""

    def __init__(self, params: ImuModelParams | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.params = (params or ImuModelParams()).validate()
        if rng is None:
            rng = np.random.default_rng(0)
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self._rng = rng
        p = self.params
        # the biases now per sensor axis, plain floats (the per-sample maths runs on floats)
        self._accel_bias = np.array(p.accel_bias_3d_m_s2, dtype=float).tolist()
        self._gyro_bias = np.array(p.gyro_bias_3d_rad_s, dtype=float).tolist()
        self._t_last = math.nan
        self._last_good: tuple[np.ndarray, np.ndarray] | None = None
        self._faults = _Faults()
        self.sample_count = 0
        self.unavailable_count = 0

    # ---------------------------------------------------------- schedule
    @property
    def sample_period_s(self) -> float:
        """The true sample period of the IMU's clock [s]."""
        return 1.0 / self.params.effective_rate_hz

    def sample_time(self, k: int) -> float:
        """Instant of sample k [s]: clock_phase_s + k / effective rate."""
        return self.params.clock_phase_s + k / self.params.effective_rate_hz

    def first_index_at_or_after(self, t: float) -> int:
        """The smallest k with sample_time(k) >= t (less 1 ns)."""
        rate = self.params.effective_rate_hz
        return max(0, math.ceil((t - self.params.clock_phase_s) * rate - 1e-9))

    def sample_times(self, t_start: float, t_end: float) -> np.ndarray:
        """Sample instants in [t_start, t_end) [s]."""
        k0, k1 = self.first_index_at_or_after(t_start), self.first_index_at_or_after(t_end)
        return self.params.clock_phase_s + np.arange(k0, k1) / self.params.effective_rate_hz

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

    def spike_at(self, t: float, f_offset=(0.0, 0.0), omega_offset=0.0) -> None:
        """Add (f_offset [m/s^2], omega_offset [rad/s]) to the first sample at or after t
        (planar (y, z) and x rate, or (3,) vectors)."""
        try:
            off = _vector3(f_offset, "f_offset", "yz")
            w_off = _vector3(omega_offset, "omega_offset", "x")
        except ValueError:
            raise ValueError("spike_at needs a finite f_offset of shape (2,) or (3,) and "
                             "omega_offset") from None
        self._faults.spikes.append(_Spike(float(t), off, w_off))

    def clear_faults(self) -> None:
        self._faults = _Faults()

    # ------------------------------------------------------------ sample
    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        """The accelerometer bias now, planar part (y, z) [m/s^2]."""
        return np.array(self._accel_bias[1:])

    @property
    def gyro_bias_rad_s(self) -> float:
        """The gyro bias now, x rate [rad/s]."""
        return float(self._gyro_bias[0])

    @property
    def accel_bias_3d_m_s2(self) -> np.ndarray:
        """The accelerometer bias now per sensor axis (3,) [m/s^2]."""
        return np.array(self._accel_bias)

    @property
    def gyro_bias_3d_rad_s(self) -> np.ndarray:
        """The gyro bias now per sensor axis (3,) [rad/s]."""
        return np.array(self._gyro_bias)

    def sample(self, t: float, f_true_vehicle, omega_true: float) -> ImuSample:
        """The planar form: true (f_y, f_z) [m/s^2] and x rate [rad/s] at t (see module doc)."""
        f = np.asarray(f_true_vehicle, dtype=float)
        if f.shape != (2,) or not np.all(np.isfinite(f)):
            raise ValueError(f"f_true_vehicle must be finite with shape (2,), got {f_true_vehicle!r}")
        w = float(omega_true)
        if not math.isfinite(w):
            raise ValueError(f"omega_true must be finite, got {omega_true!r}")
        return self.sample_3d(t, np.array([0.0, f[0], f[1]]), np.array([w, 0.0, 0.0]))

    def sample_3d(self, t: float, f_true_sensor, omega_true_sensor) -> ImuSample:
        """The IMU's output for the true specific force (3,) [m/s^2] and angular rate (3,)
        [rad/s] along the sensor's axes at t."""
        p = self.params
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if t < self._t_last:
            raise ValueError(f"sample time {t!r} is before the previous {self._t_last!r}")
        f_true = _vector3(f_true_sensor, "f_true_sensor", None).tolist()
        w_true = _vector3(omega_true_sensor, "omega_true_sensor", None).tolist()

        # the same draws every sample, in a fixed order (see module doc)
        rng = self._rng
        draws = rng.standard_normal(12).tolist()  # the stream of two draws of six: white, walk
        white, walk = draws[:6], draws[6:]
        u_dropout = rng.random()

        # Per axis in plain floats: the operations (and their order) of the array form, so the
        # same bits (IEEE sums and products; round() and np.round both round half to even;
        # min/max clip like np.minimum/np.maximum for the finite values met here).
        dt = 0.0 if math.isnan(self._t_last) else t - self._t_last
        self._t_last = t
        if dt > 0.0:
            root_dt = math.sqrt(dt)
            ka = p.accel_bias_random_walk_m_s2_rt_s * root_dt
            kg = p.gyro_bias_random_walk_rad_s_rt_s * root_dt
            self._accel_bias = [b + ka * n for b, n in zip(self._accel_bias, walk[:3])]
            self._gyro_bias = [b + kg * n for b, n in zip(self._gyro_bias, walk[3:])]
        na, ng = p.accel_noise_std_m_s2, p.gyro_noise_std_rad_s
        f = [x + b + na * n for x, b, n in zip(f_true, self._accel_bias, white[:3])]
        w = [x + b + ng * n for x, b, n in zip(w_true, self._gyro_bias, white[3:])]
        for spike in self._faults.spikes:
            if not spike.fired and t >= spike.t:
                spike.fired = True
                f = [x + o for x, o in zip(f, spike.f_offset.tolist())]
                w = [x + o for x, o in zip(w, spike.omega_offset.tolist())]
        fs, gs = p.accel_full_scale_m_s2, p.gyro_full_scale_rad_s
        f = [_clip_float(x, -fs, fs) for x in f]
        w = [_clip_float(x, -gs, gs) for x in w]
        qa, qg = p.accel_quantisation_m_s2, p.gyro_quantisation_rad_s
        if qa > 0:
            f = [round(x / qa) * qa for x in f]
        if qg > 0:
            w = [round(x / qg) * qg for x in w]
        f, w = np.array(f), np.array(w)

        self.sample_count += 1
        t_publish = t + p.latency_s
        if u_dropout < p.dropout_probability or _in_any(self._faults.drops, t):
            self.unavailable_count += 1
            nan3 = np.full(3, np.nan)
            return ImuSample(t, np.full(2, np.nan), math.nan, False, t_publish, nan3, nan3.copy())
        if self._last_good is not None and _in_any(self._faults.stucks, t):
            f, w = self._last_good[0].copy(), self._last_good[1].copy()
        else:
            self._last_good = (f.copy(), w.copy())
        f.flags.writeable = False
        w.flags.writeable = False
        planar = f[1:]
        return ImuSample(t, planar, float(w[0]), True, t_publish, f, w)
