"""Vehicle-motion estimator: a small Kalman filter on the IMU's specific force and pitch rate.

Inputs (one IMU sample): the specific force at the IMU mount point in the vehicle frame {2},
`f_imu = (f_y, f_z)` [m/s^2] (about (0, +9.81) at rest on level ground), and the pitch rate
`omega1` = theta1' [rad/s] about x, both taken at the sample time `t_sample` [s].
Lever-arm correction from the IMU to the tray is not done here: the model does it from
`omega1`, `alpha1` and the IMU offset.

Model (one block filter, block-diagonal F, Q, R; seven states, column vector):

    x = (f_y, f_y', f_z, f_z', omega1, alpha1, alpha1')

- each force channel: value and rate, driven by white d2f/dt2 ("white jerk-rate") with spectral
  density `accel_process_noise_psd` [(m/s^4)^2/Hz]; a constant-jerk model.
- the rate channel: omega1, alpha1 = omega1', alpha1' driven by white alpha1'' (white snap of
  theta1) with density `gyro_process_noise_psd` [(rad/s^4)^2/Hz]; a constant-alpha1' model.

The discrete F(dt), Q(dt) are the exact discretisations, cached per dt (quantised to
`dt_resolution_s`), so at a steady sample rate they are computed once. Two forms of the one
filter: :class:`VehicleMotionEstimator` (the firmware's) runs the three independent channels as
2x2, 2x2 and 3x3 filters in plain floats (F, Q, R block-diagonal and each block measured in its
first state, so the joint filter is exactly the three small ones; about 5 us per update against
19 us for the 7x7 arrays on the dev machine). :class:`FilterpyVehicleMotionEstimator` is the
7x7 form on a filterpy ``KalmanFilter`` (``kf.x``, ``kf.P``): `kalman_predict` /
`kalman_update` are filterpy's predict / update without its per-call bookkeeping, bit for bit
the same products (checked against filterpy in the tests), and the scalar form is tested
against it to rounding (both share the gate, re-initialisation and API code). The 6-axis
:class:`VehicleMotionEstimator3D` runs the same scalar per-channel filter (``_ChannelFilter``)
on three force and three rate channels.

Robustness:
- time: the filter's own time only moves forward; a sample older than the filter's time
  raises ValueError (the caller sorts samples). `estimate_at(t)` extrapolates without touching
  the filter, so the loop can ask for the state at the time its command will act
  (t_now + sensor latency + actuation delay) without committing to it.
- coasting: with samples missing, `estimate_at` keeps extrapolating; the covariance grows
  with Q(t - t_filter) and `age_s` = t - time of the last accepted measurement tells the caller
  when to call the estimate stale.
- outliers: per-channel normalised innovation squared (NIS, chi-square with 1 DOF) gate;
  a gated channel is left out of the update and counted in `rejected_count`. The gate's
  variance adapts to a sustained excess of the innovations (`gate_adapt_s`: vibration is signal,
  not outliers). After
  `max_consecutive_rejections` in a row on one channel the measurement is taken as a real step
  (e.g. a bump, not a spike): the channel is re-initialised at the measurement, counted in
  `reinitialised_count`.
- model mismatch (opt-in `reopen_on_rejection`): a kink (a step of the jerk f' or of alpha)
  or a step gated short of that count keeps the channel's state and reopens its covariance
  (value variance + innovation^2, the first derivative's variance raised to its initial one),
  so the next sample that confirms it is taken with a large gain and the rates re-converge
  from where they were, instead of coasting blind to a hard re-initialisation (a late jump of
  the value, its rate reset to zero). A spike stays rejected.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

__all__ = ["EstimatorParams", "VehicleMotionEstimate", "VehicleMotionEstimator", "FilterpyVehicleMotionEstimator",
           "VehicleMotionEstimate3D",
           "VehicleMotionEstimator3D"]

STANDARD_GRAVITY_M_S2 = 9.80665

# state indices
_FY, _FY_RATE, _FZ, _FZ_RATE, _OMEGA, _ALPHA, _ALPHA_RATE = range(7)
_MEASURED_STATES = (_FY, _FZ, _OMEGA)
_DIM_X = 7


@dataclass(frozen=True)
class EstimatorParams:
    """Noise model and gate of `VehicleMotionEstimator`.

    Measurement noise defaults describe a datasheet-like MEMS IMU read at 200 Hz through the
    J1939 ACC/ARI frames: accelerometer 150 ug/sqrt(Hz) and 0.01 m/s^2 per bit, gyro
    0.01 deg/s/sqrt(Hz) and 1/128 deg/s per bit. The per-sample std is
    sqrt(density^2 * rate/2 + step^2/12 + extra^2) (noise bandwidth = Nyquist).
    """

    sample_rate_hz: float = 200.0
    """Nominal IMU sample rate [Hz]; sets the noise bandwidth of the measurement std (until the
    rate the samples arrive at is known, with ``track_sample_rate``)."""
    track_sample_rate: bool = True
    """The measurement noise follows the IMU where it runs faster than ``sample_rate_hz``: the
    mean interval between samples is tracked (the plain mean of the first 50, then an exponential
    mean over about 50; intervals longer than ten times it, a pause, are left out, so a unit
    slower than a tenth of ``sample_rate_hz`` is not measured at all) and, where it
    is the shorter, the per-sample variance is re-derived from the noise densities at that rate
    once it is 2 % off the one in use. A white-noise density sampled faster gives noisier samples
    (variance density^2 rate / 2): with the 200 Hz figure a 1 kHz IMU's samples were trusted five
    times too much, the filter's bandwidth grew and passed the noise to the planner (HIL, fmpa3,
    seeds 100-102, wave worst 0.221 against 0.035 at 200 Hz; 0.032 with the rate tracked). A
    slower IMU keeps the configured figure, which over-states its noise and keeps its estimate
    smoother: with its own, lower figure the 50 Hz horizontal worst was 0.103 against 0.036.
    False: ``sample_rate_hz`` throughout."""
    accel_noise_density_m_s2_rt_hz: float = 150e-6 * STANDARD_GRAVITY_M_S2
    """Accelerometer white-noise density [m/s^2/sqrt(Hz)] (150 ug/sqrt(Hz))."""
    accel_quantisation_m_s2: float = 0.01
    """Accelerometer output step [m/s^2] (J1939 ACC: 0.01 m/s^2 per bit)."""
    accel_extra_noise_std_m_s2: float = 0.0
    """Extra per-sample accel noise [m/s^2], e.g. floor vibration the model does not know."""
    gyro_noise_density_rad_s_rt_hz: float = math.radians(0.01)
    """Gyro white-noise density [rad/s/sqrt(Hz)] (0.01 deg/s/sqrt(Hz))."""
    gyro_quantisation_rad_s: float = math.radians(1.0 / 128.0)
    """Gyro output step [rad/s] (J1939 ARI: 1/128 deg/s per bit)."""
    accel_process_noise_psd: float = 30.0
    """Density of the white d2f/dt2 driving each force channel [(m/s^4)^2/Hz]. Sets the
    tracking bandwidth, (q / (r dt))^(1/4) ~ 72 rad/s (11 Hz) with the default noise. 100
    (15 Hz) tracks the 4 m/s^2 profile's kinks a sample sooner, but its noisier jerk estimate
    shakes the 3DOF-FMPA's tray: HIL horizontal mu_peak over seeds 1-3 was 0.044-0.050 with 100
    and 0.046 with 30 (raise it for rougher floors)."""
    gyro_process_noise_psd: float = 100.0
    """Density of the white alpha1'' driving the rate channel [(rad/s^4)^2/Hz]; bandwidth
    (q / (r dt))^(1/6) ~ 43 rad/s (7 Hz) with the default gyro noise. It was 500 (9 Hz): the
    gyro's noise then reached alpha1 at about 0.1 rad/s^2 rms, which the 3DOF-FMPA's 30-60 ms
    tilt search cancels one for one, so the tray's pitch acceleration chattered at 10-25 Hz by
    +-2 rad/s^2 and the lag inverse turned it into a 0.4 mm leg command ripple (HIL ramp:303,
    seed 0: the peak, mu 0.0175 against 0.0106 with the gyro noise switched off). With 100 the
    tuning runs (ramp:300-309, accel:300-306, seeds 0; horizontal, wave seeds 3-7) gave ramps
    0.205 / 0.220 -> 0.181 / 0.192 of the flat tray (means of two sets), braking 0.082 / 0.091 ->
    0.077 / 0.081, horizontal and wave within +-0.003, floors and sills within 0.005; 50 was
    about the same, 20 cost the rough floors (docs/IMU.md, "The gyro's noise in the tilt")."""
    gyro_process_noise_psd_3d: float | None = 20.0
    """The same density for the 3-D filter (:class:`VehicleMotionEstimator3D`; None: as the
    planar one). Lower (about 6 Hz): in 6-DOF the planner carries the force to the object's centre
    of mass with alpha1 about x and y through a 0.35 m lever, and that noise became tilt-rate
    jitter (HIL turn, fmpa3d, seed 5: 0.139 with 500, 0.096 with 20 and the 3-D gate,
    docs/HIL3D.md)."""
    initial_f_rate_std_m_s3: float = 5.0
    """Std of the force rate at initialisation [m/s^3]."""
    initial_alpha_std_rad_s2: float = 2.0
    """Std of alpha1 at initialisation [rad/s^2]."""
    initial_alpha_rate_std_rad_s3: float = 20.0
    """Std of alpha1' at initialisation [rad/s^3]."""
    gate_nis_threshold: float = 25.0
    """Per-channel NIS gate (chi-square, 1 DOF): 25 = a 5-sigma innovation."""
    gate_adapt_s: float = 0.5
    """Averaging time [s] of each channel's excess innovation variance (beyond the model's
    P + R), added to the gate's variance (0: a fixed gate). A spike adds at most its clipped
    share; a sustained band the constant-jerk model cannot follow (a floor vibrating at 8 Hz)
    widens the gate instead of being rejected sample after sample and re-initialised at its
    peaks, which biased f_y by +-0.3 m/s^2 for seconds and made 3DOF-FMPA tilt the tray 40 mrad
    on a vibrating floor (HIL vibration:100, seed 100: mu_peak 0.127 against 0.086 unactuated
    with the fixed gate, 0.086 with this one)."""
    max_consecutive_rejections: int = 4
    """After this many gated samples in a row a channel is re-initialised at the measurement
    (20 ms at 200 Hz: longer than a spike, shorter than the 3 Hz platform reacts to)."""
    reopen_on_rejection: bool = False
    """Model-mismatch recovery (a kink: a step of the jerk f' or of alpha; a step): on a gated
    sample short of ``max_consecutive_rejections`` the channel keeps its state and its covariance
    is reopened: the measured value's variance gains the innovation's square and its first
    derivative's (f' or alpha; a kink is a step of it) is raised to at least its initial one
    (``initial_f_rate_std_m_s3``, ``initial_alpha_std_rad_s2``). A step or kink confirmed by the
    next sample then passes the gate and is taken with a gain near 1 on the value while the
    rates re-converge from where they were (no hard re-initialisation: no jump of the value
    three samples late, no rate reset to zero); a spike is still rejected, and the sample after
    it (near the prediction) moves the value by its noise only. Off by default: a gain on the
    HIL turn, lane change and brake-in-turn, a loss on the slalom (docs/HIL3D.md)."""
    reopen_rate_ratio: float = 3.5
    """``reopen_on_rejection`` also holds while the IMU is measured (``track_sample_rate``) to run
    at least this many times faster than ``sample_rate_hz`` (0: only by the key itself). The hard
    re-initialisation counts samples (``max_consecutive_rejections``: 20 ms at 200 Hz, 4 ms at
    1 kHz): on a fast IMU a step at the IMU (a kink of the yaw rate through the lever arm) was
    taken within a few ms while alpha followed the kink through the filter, and the force carried
    to the base centre was off for a moment (HIL turn, fmpa3d, 1 kHz, seeds 5-7: 0.063-0.065
    against 0.025-0.030 at 200 Hz; reopened 0.024-0.027; docs/IMU.md). At 3.5x (700 Hz for the
    200 Hz default) a 600 Hz IMU (turn 0.019) and the campaigns' 400 Hz ones keep the hard
    re-initialisation."""
    dt_resolution_s: float = 1e-6
    """Quantum for the F(dt), Q(dt) cache [s]; the propagation error is <= dt_resolution/2."""

    def validate(self) -> "EstimatorParams":
        positive = (
            "sample_rate_hz", "accel_noise_density_m_s2_rt_hz", "gyro_noise_density_rad_s_rt_hz",
            "accel_process_noise_psd", "gyro_process_noise_psd", "initial_f_rate_std_m_s3",
            "initial_alpha_std_rad_s2", "initial_alpha_rate_std_rad_s3", "gate_nis_threshold",
            "dt_resolution_s",
        )
        non_negative = ("accel_quantisation_m_s2", "accel_extra_noise_std_m_s2", "gate_adapt_s",
                        "gyro_quantisation_rad_s", "reopen_rate_ratio")
        g3 = self.gyro_process_noise_psd_3d
        if g3 is not None and not (isinstance(g3, (int, float)) and math.isfinite(g3) and g3 > 0):
            raise ValueError(f"EstimatorParams.gyro_process_noise_psd_3d must be a finite number > 0 "
                             f"or None, got {g3!r}")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"EstimatorParams.{name} must be a finite number > 0, got {value!r}")
        for name in non_negative:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"EstimatorParams.{name} must be a finite number >= 0, got {value!r}")
        if not isinstance(self.reopen_on_rejection, bool):
            raise ValueError(f"EstimatorParams.reopen_on_rejection must be a bool, got {self.reopen_on_rejection!r}")
        if not isinstance(self.track_sample_rate, bool):
            raise ValueError(f"EstimatorParams.track_sample_rate must be a bool, got {self.track_sample_rate!r}")
        m = self.max_consecutive_rejections
        if not (isinstance(m, int) and not isinstance(m, bool) and m >= 1):
            raise ValueError(f"EstimatorParams.max_consecutive_rejections must be an int >= 1, got {m!r}")
        return self

    @property
    def accel_measurement_std_m_s2(self) -> float:
        """Per-sample accelerometer noise std [m/s^2] at ``sample_rate_hz``."""
        return self.accel_measurement_std_at(self.sample_rate_hz)

    @property
    def gyro_measurement_std_rad_s(self) -> float:
        """Per-sample gyro noise std [rad/s] at ``sample_rate_hz``."""
        return self.gyro_measurement_std_at(self.sample_rate_hz)

    def accel_measurement_std_at(self, rate_hz: float) -> float:
        """Per-sample accelerometer noise std [m/s^2] of samples taken at ``rate_hz`` [Hz]."""
        return math.sqrt(self.accel_noise_density_m_s2_rt_hz ** 2 * rate_hz / 2.0
                         + self.accel_quantisation_m_s2 ** 2 / 12.0
                         + self.accel_extra_noise_std_m_s2 ** 2)

    def gyro_measurement_std_at(self, rate_hz: float) -> float:
        """Per-sample gyro noise std [rad/s] of samples taken at ``rate_hz`` [Hz]."""
        return math.sqrt(self.gyro_noise_density_rad_s_rt_hz ** 2 * rate_hz / 2.0
                         + self.gyro_quantisation_rad_s ** 2 / 12.0)


@dataclass(frozen=True, eq=False)
class VehicleMotionEstimate:
    """The vehicle's motion at time `t_s` as seen at the IMU (vehicle frame {2}).

    Arrays are read-only (equality is identity: compare fields with numpy). `covariance_trace` is the trace over all seven states (mixed units:
    use it as a growth indicator, the stds for magnitudes).
    """

    t_s: float
    f_imu_vehicle: np.ndarray        # (2,) specific force (f_y, f_z) at the IMU [m/s^2]
    f_imu_rate_vehicle: np.ndarray   # (2,) its time derivative [m/s^3]
    omega1_rad_s: float              # pitch rate theta1' [rad/s]
    alpha1_rad_s2: float             # theta1'' [rad/s^2]
    alpha1_rate_rad_s3: float        # theta1''' [rad/s^3]
    age_s: float                     # t_s - time of the last accepted measurement [s]
    covariance_trace: float
    f_imu_std_vehicle: np.ndarray    # (2,) 1-sigma of f_imu_vehicle [m/s^2]
    omega1_std_rad_s: float          # 1-sigma of omega1 [rad/s]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _inverse_diagonal_first(s: np.ndarray) -> np.ndarray:
    """Inverse of the innovation covariance S for ``KalmanFilter.inv``: 1/diagonal when S is
    diagonal (always here, see VehicleMotionEstimator), else numpy.linalg.inv."""
    d = s.diagonal()
    if np.count_nonzero(s) == np.count_nonzero(d) == d.shape[0]:
        return np.diag(1.0 / d)
    return np.linalg.inv(s)


def kalman_predict(x: np.ndarray, cov: np.ndarray, f: np.ndarray, q: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(F x, F P F^T + Q): filterpy's ``KalmanFilter.predict`` (no control input, fading
    memory alpha = 1) without its per-call bookkeeping (prior copies); the same numpy products
    in the same order, so the same bits (tests/test_estimator.py checks it against filterpy)."""
    return np.dot(f, x), np.dot(np.dot(f, cov), f.T) + q


def kalman_update(x: np.ndarray, cov: np.ndarray, z: np.ndarray, r: np.ndarray, h: np.ndarray,
                  inv=np.linalg.inv) -> tuple[np.ndarray, np.ndarray]:
    """(x, P) after fusing the column z with measurement matrix H and noise R: filterpy's
    ``KalmanFilter.update`` (Joseph form P = (I - KH) P (I - KH)^T + K R K^T, ``inv`` its
    inverse hook) without its per-call bookkeeping (``np.isscalar`` checks, deep copy of z,
    posterior copies, likelihood resets, ~20 us); the same numpy products in the same order,
    so the same bits (tests/test_estimator.py checks it against filterpy)."""
    y = z - np.dot(h, x)
    pht = np.dot(cov, h.T)
    k = np.dot(pht, inv(np.dot(h, pht) + r))
    i_kh = np.eye(x.shape[0]) - np.dot(k, h)
    return x + np.dot(k, y), np.dot(np.dot(i_kh, cov), i_kh.T) + np.dot(np.dot(k, r), k.T)



def adaptive_gate_variances(z, predicted, model_variances, excess: list, gate: float, share: float) -> tuple:
    """The NIS gate's variances per channel, model variance (P + R) plus the tracked excess of
    the innovations over it (``excess``, updated in place: a first-order average with weight
    ``share`` of each innovation's square, clipped at ``gate`` times the gate's variance, beyond
    the model variance). A spike moves ``excess`` by at most its clipped share; a sustained band
    the model cannot follow widens the gate instead of being rejected sample after sample."""
    variances = tuple(v + e for v, e in zip(model_variances, excess))
    for i, (zi, pi, vi) in enumerate(zip(z, predicted, variances)):
        innovation = zi - pi
        seen = min(innovation * innovation, gate * vi)
        excess[i] += share * (max(seen - model_variances[i], 0.0) - excess[i])
    return variances


# ---------------------------------------------------------------------------------------------
# The one scalar filter both estimators run, channel by channel
# ---------------------------------------------------------------------------------------------
# Each channel is an independent block of the joint filter, measured in its first state, kept as
# one list of floats and changed in place (the control loop's hot path: no arrays, no allocation):
# - a force channel: [f, f', P00, P01, P11] (specific force [m/s^2], its rate [m/s^3], covariance);
# - a rate channel: [omega, alpha, alpha', P00, P01, P02, P11, P12, P22] ([rad/s], [rad/s^2],
#   [rad/s^3], covariance).
# The F(h), Q(h) entries come from :meth:`_ChannelFilter._terms` (h the quantised dt [s]).

def _predict_force(channels: list, h: float, q00: float, q01: float, q11: float) -> None:
    """x = F x, P = F P F^T + Q with F = [[1, h], [0, 1]] on each force channel."""
    for ch in channels:
        f, fd, a, b, c = ch
        b_new = b + h * c
        ch[0] = f + h * fd
        ch[2] = (a + h * b) + h * b_new + q00
        ch[3] = b_new + q01
        ch[4] = c + q11


def _predict_rate(channels: list, h: float, hh: float, q00: float, q01: float, q02: float,
                  q11: float, q12: float, q22: float) -> None:
    """x = F x, P = F P F^T + Q with F = [[1, h, hh], [0, 1, h], [0, 0, 1]] (hh = h^2/2) on each
    rate channel."""
    for ch in channels:
        w, al, ad, p00, p01, p02, p11, p12, p22 = ch
        m00 = p00 + h * p01 + hh * p02
        m01 = p01 + h * p11 + hh * p12
        m02 = p02 + h * p12 + hh * p22
        m11 = p11 + h * p12
        m12 = p12 + h * p22
        ch[:] = (w + h * al + hh * ad, al + h * ad, ad,
                 m00 + h * m01 + hh * m02 + q00, m01 + h * m02 + q01, m02 + q02,
                 m11 + h * m12 + q11, m12 + q12, p22 + q22)


def _fuse_force(channels: list, z, first: int, mask: int, r: float) -> None:
    """Fuse z[first + i] into force channel i where bit first + i of ``mask`` is set (noise
    variance r): the scalar update P - P h h^T P / S, S = P00 + r (the measured state's row as
    P0j r / S, without the cancellation of P0j - P00 P0j / S)."""
    for i, ch in enumerate(channels, first):
        if mask >> i & 1:
            f, fd, a, b, c = ch
            s = a + r
            y = z[i] - f
            ch[0] = f + (a / s) * y
            ch[1] = fd + (b / s) * y
            ch[2] = a * r / s
            ch[3] = b * r / s
            ch[4] = c - b * b / s


def _fuse_rate(channels: list, z, first: int, mask: int, r: float) -> None:
    """:func:`_fuse_force` on the rate channels."""
    for i, ch in enumerate(channels, first):
        if mask >> i & 1:
            w, al, ad, p00, p01, p02, p11, p12, p22 = ch
            s = p00 + r
            y = z[i] - w
            ch[:] = (w + (p00 / s) * y, al + (p01 / s) * y, ad + (p02 / s) * y,
                     p00 * r / s, p01 * r / s, p02 * r / s,
                     p11 - p01 * p01 / s, p12 - p01 * p02 / s, p22 - p02 * p02 / s)


def _extrapolate_force(channels: list, terms: tuple | None) -> list[tuple[float, float, float, float]]:
    """Per force channel (f, f', var f, var f') after h (``terms``: :meth:`_ChannelFilter._terms`
    of h; None: h = 0), the channels untouched: F x and the diagonal of F P F^T + Q in closed form."""
    out = []
    if terms is None:
        for f, fd, a, _, c in channels:
            out.append((f, fd, a, c))
        return out
    h, q00, q11 = terms[0], terms[2], terms[4]
    for f, fd, a, b, c in channels:
        out.append((f + h * fd, fd, a + h * (b + b) + h * h * c + q00, c + q11))
    return out


def _extrapolate_rate(channels: list, terms: tuple | None) -> list[tuple[float, ...]]:
    """Per rate channel (omega, alpha, alpha', their variances): :func:`_extrapolate_force`'s
    rate-channel form."""
    out = []
    if terms is None:
        for w, al, ad, p00, _, _, p11, _, p22 in channels:
            out.append((w, al, ad, p00, p11, p22))
        return out
    h, hh, q00, q11, q22 = terms[0], terms[1], terms[5], terms[8], terms[10]
    h2 = h * h
    for w, al, ad, p00, p01, p02, p11, p12, p22 in channels:
        out.append((w + h * al + hh * ad, al + h * ad, ad,
                    (p00 + h * (p01 + p01) + 0.5 * h2 * (p02 + p02) + h2 * p11
                     + 0.5 * h2 * h * (p12 + p12) + 0.25 * h2 * h2 * p22 + q00),
                    p11 + h * (p12 + p12) + h2 * p22 + q11, p22 + q22))
    return out


class _ChannelFilter:
    """What both estimators share: the independent channels (``n_force`` force channels, then
    ``n_rate`` rate channels, in the order of the measurement z), the per-channel predict, NIS
    gate, update and re-initialisation, the filter's time and its counters. A subclass parses its
    own inputs and builds its own estimate."""

    _NAME = "the filter"   # in messages

    def __init__(self, params: EstimatorParams | None, n_force: int, n_rate: int) -> None:
        self.params = (params or EstimatorParams()).validate()
        p = self.params
        self._n_force, self._n_rate = n_force, n_rate
        self._r_f = p.accel_measurement_std_m_s2 ** 2
        self._r_w = p.gyro_measurement_std_rad_s ** 2
        # the mean sample interval [s] (track_sample_rate) and the one the variances are set for;
        # kept over reset(): the IMU's rate is the hardware's
        self._dt_mean = self._dt_noise = self._dt_nominal = 1.0 / float(p.sample_rate_hz)
        self._n_intervals = 0
        # reopen_rate_ratio: a mean interval below this [s] reopens instead of re-initialising
        self._dt_reopen = self._dt_nominal / p.reopen_rate_ratio if p.reopen_rate_ratio > 0.0 else 0.0
        self._gate = float(p.gate_nis_threshold)
        self._reopen_configured = p.reopen_on_rejection
        self._reopen = p.reopen_on_rejection   # and, by _track_interval, on a fast IMU
        # the initial variances of the first derivatives (f', alpha, alpha'): re-initialisation, and
        # reopen_on_rejection's floor
        self._v_f_rate = p.initial_f_rate_std_m_s3 ** 2
        self._v_alpha = p.initial_alpha_std_rad_s2 ** 2
        self._v_alpha_rate = p.initial_alpha_rate_std_rad_s3 ** 2
        # (h, h^2/2, Q's entries) per cache key: predict's, and estimate_at's (whose dt changes
        # every cycle: a cache of its own, so it does not evict the steady-rate entry)
        self._terms_cache: dict[int, tuple[float, ...]] = {}
        self._extrapolation_terms_cache: dict[int, tuple[float, ...]] = {}
        self.reset()

    # ----------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget everything; the next `update` initialises the filter."""
        n = self._n_force + self._n_rate
        self._initialised = False
        self._t_filter = math.nan
        self._t_last_accepted = math.nan
        self._excess_innovation_var = [0.0] * n
        self._consecutive_rejections = [0] * n
        self.rejected_count = 0
        self.reinitialised_count = 0
        self.update_count = 0

    @property
    def is_initialised(self) -> bool:
        return self._initialised

    @property
    def t_filter_s(self) -> float:
        """Time the filter state refers to [s] (nan before the first sample)."""
        return self._t_filter

    @property
    def sample_rate_hz(self) -> float:
        """The IMU sample rate the measurement noise is set for [Hz]: the configured one, or
        with ``track_sample_rate`` the rate the samples arrive at where that is faster."""
        return 1.0 / self._dt_noise

    @property
    def measured_sample_rate_hz(self) -> float:
        """The rate the samples arrive at [Hz] (``track_sample_rate``; else the configured one)."""
        return 1.0 / self._dt_mean

    def _track_interval(self, dt: float) -> None:
        """``track_sample_rate``: one more interval dt > 0 [s] between samples into the mean;
        the measurement variances are re-derived once the mean is 2 % off theirs."""
        mean = self._dt_mean
        if dt > 10.0 * mean:   # a pause, not the rate
            return
        n = self._n_intervals = self._n_intervals + 1
        mean += (1.0 / n if n < 50 else 0.02) * (dt - mean)   # a plain mean over the first 50
        self._dt_mean = mean
        self._reopen = self._reopen_configured or mean < self._dt_reopen
        dt_noise = mean if mean < self._dt_nominal else self._dt_nominal   # faster only (see params)
        ratio = dt_noise / self._dt_noise
        if ratio > 1.02 or ratio < 0.98:
            self._dt_noise = dt_noise
            p = self.params
            self._set_measurement_variances(p.accel_measurement_std_at(1.0 / dt_noise) ** 2,
                                            p.gyro_measurement_std_at(1.0 / dt_noise) ** 2)

    def _set_measurement_variances(self, r_f: float, r_w: float) -> None:
        """The per-sample variances of the force [(m/s^2)^2] and rate [(rad/s)^2] channels."""
        self._r_f, self._r_w = r_f, r_w

    @property
    def t_last_accepted_s(self) -> float:
        """Time of the last sample that updated at least one channel [s]."""
        return self._t_last_accepted

    # ------------------------------------------------------------ the model
    def _terms(self, dt: float, cache: dict) -> tuple[float, ...]:
        """(h, h^2/2, Qf00, Qf01, Qf11, Qw00, Qw01, Qw02, Qw11, Qw12, Qw22) for the quantised dt
        h: F's and Q's non-zero entries (f: each force channel, w: each rate channel; the same
        float products as the array form's :meth:`VehicleMotionEstimator._transition`), cached
        in `cache` per key."""
        key = round(dt / self.params.dt_resolution_s)
        cached = cache.get(key)
        if cached is not None:
            return cached
        cached = self._terms_at(key * self.params.dt_resolution_s)
        if len(cache) >= 64:
            cache.clear()
        cache[key] = cached
        return cached

    def _terms_at(self, h: float) -> tuple[float, ...]:
        """:meth:`_terms` of the step h [s] itself (not quantised, not cached): the exact
        discretisation of each force channel's and each rate channel's model."""
        qa, qg = self.params.accel_process_noise_psd, self.params.gyro_process_noise_psd
        h2, h3 = h * h, h * h * h
        h4, h5 = h3 * h, h3 * h * h
        return (h, h * h / 2.0, qa * (h3 / 3.0), qa * (h2 / 2.0), qa * h,
                qg * (h5 / 20.0), qg * (h4 / 8.0), qg * (h3 / 6.0), qg * (h3 / 3.0),
                qg * (h2 / 2.0), qg * h)

    # ------------------------------------------ the numerical core (scalar form)
    # An array form (FilterpyVehicleMotionEstimator) overrides these six (and the planar
    # _shift_state).
    def _init_state(self) -> None:
        """Set up the channels before the first sample initialises them (the lists stay: every
        later change is in place)."""
        self._force = [[0.0] * 5 for _ in range(self._n_force)]
        self._rate = [[0.0] * 9 for _ in range(self._n_rate)]

    def _predict(self, dt: float) -> None:
        h, hh, qf00, qf01, qf11, q00, q01, q02, q11, q12, q22 = self._terms(dt, self._terms_cache)
        _predict_force(self._force, h, qf00, qf01, qf11)
        _predict_rate(self._rate, h, hh, q00, q01, q02, q11, q12, q22)

    def _prior(self) -> tuple[list[float], list[float]]:
        """(predicted measurement, its variance P00 + R) per channel."""
        predicted, variances = [], []   # loops: cheaper than comprehensions here
        r = self._r_f
        for ch in self._force:
            predicted.append(ch[0])
            variances.append(ch[2] + r)
        r = self._r_w
        for ch in self._rate:
            predicted.append(ch[0])
            variances.append(ch[3] + r)
        return predicted, variances

    def _fuse(self, mask: int, z) -> None:
        """Kalman update of the channels in `mask` (bit i: channel i) with z[i]."""
        _fuse_force(self._force, z, 0, mask, self._r_f)
        _fuse_rate(self._rate, z, self._n_force, mask, self._r_w)

    def _initial_channel(self, channel: int, z: float) -> None:
        """(Re-)initialise one channel at measurement z."""
        if channel < self._n_force:
            self._force[channel][:] = (z, 0.0, self._r_f, 0.0, self._v_f_rate)
        else:
            self._rate[channel - self._n_force][:] = (
                z, 0.0, 0.0, self._r_w, 0.0, 0.0, self._v_alpha, 0.0, self._v_alpha_rate)

    def _reopen_channel(self, channel: int, innovation: float) -> None:
        """``reopen_on_rejection`` on one channel: the measured value's variance + innovation^2
        [(m/s^2)^2 or (rad/s)^2], its first derivative's (f' or alpha) raised to its initial
        one; the states and the other entries stay (P stays positive semi-definite: a diagonal
        >= 0 is added)."""
        if channel < self._n_force:
            ch = self._force[channel]
            ch[2] += innovation * innovation
            if ch[4] < self._v_f_rate:
                ch[4] = self._v_f_rate
        else:
            ch = self._rate[channel - self._n_force]
            ch[3] += innovation * innovation
            if ch[6] < self._v_alpha:
                ch[6] = self._v_alpha

    def _extrapolate_channels(self, dt: float) -> tuple[list[tuple], list[tuple]]:
        """Per force channel (f, f', var f, var f') and per rate channel (omega, alpha, alpha',
        their variances) extrapolated by dt >= 0, the filter untouched."""
        terms = self._terms(dt, self._extrapolation_terms_cache) if dt > 0.0 else None
        return _extrapolate_force(self._force, terms), _extrapolate_rate(self._rate, terms)

    # --------------------------------------------------------------- update
    def _step(self, t: float, z) -> bool:
        """Predict to t [s] and fuse the channels' measurements z (finite floats): the first
        sample initialises every channel; later ones pass the per-channel NIS gate, and a
        channel rejected ``max_consecutive_rejections`` times in a row is re-initialised at its
        measurement. True when every channel passed. ValueError for t before the filter time."""
        if not self._initialised:
            self._init_state()
            for channel, value in enumerate(z):
                self._initial_channel(channel, value)
            self._initialised = True
            self._t_filter = self._t_last_accepted = t
            self.update_count += 1
            return True
        dt = t - self._t_filter
        if dt < 0.0:
            raise ValueError(
                f"t_sample {t!r} is before the filter time {self._t_filter!r}: time went backwards")
        if dt > 0.0:
            if self.params.track_sample_rate:
                self._track_interval(dt)
            self._predict(dt)
            self._t_filter = t
        predicted, variances = self._prior()
        gate = self._gate
        if self.params.gate_adapt_s > 0.0:
            variances = adaptive_gate_variances(z, predicted, variances, self._excess_innovation_var,
                                                gate, min(1.0, dt / self.params.gate_adapt_s))
        mask = 0
        all_accepted = True
        rejections = self._consecutive_rejections
        reopen = self._reopen
        for i in range(len(z)):
            innovation = z[i] - predicted[i]
            if innovation * innovation <= gate * variances[i]:
                mask |= 1 << i
                rejections[i] = 0
                continue
            all_accepted = False
            self.rejected_count += 1
            rejections[i] += 1
            if rejections[i] >= self.params.max_consecutive_rejections:
                self._initial_channel(i, z[i])
                rejections[i] = 0
                self.reinitialised_count += 1
                self._t_last_accepted = t
            elif reopen:
                self._reopen_channel(i, innovation)
        if mask:
            self._fuse(mask, z)
            self._t_last_accepted = t
        self.update_count += 1
        return all_accepted

    def _lookahead_dt(self, t) -> tuple[float, float]:
        """(t, t - filter time) for estimate_at(t): ValueError for a non-finite t or one before
        the filter time, RuntimeError before the first sample."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        self._require_initialised()
        dt = t - self._t_filter
        if dt < 0.0:
            raise ValueError(f"estimate_at({t!r}) is before the filter time {self._t_filter!r}")
        return t, dt

    def _require_initialised(self) -> None:
        if not self._initialised:
            raise RuntimeError(f"{self._NAME} has no sample yet: call update() first")


class VehicleMotionEstimator(_ChannelFilter):
    """Kalman filter over (f_y, f_y', f_z, f_z', omega1, alpha1, alpha1'); see module doc.

    This is the firmware's form: the three independent channels (f_y: 2 states, f_z: 2,
    omega1/alpha1/alpha1': 3) run as 2x2, 2x2 and 3x3 filters in plain floats (F, Q, H, R and so
    P are block-diagonal, each block measured in its first state, so the joint filter is exactly
    the three small ones; the per-channel filter is :class:`_ChannelFilter`'s, shared with
    :class:`VehicleMotionEstimator3D`). :class:`FilterpyVehicleMotionEstimator` is the same filter
    on filterpy's 7x7 arrays (the reference the tests compare this one with, to rounding). The
    state is read as arrays through :attr:`x` (7, 1) and :attr:`P` (7, 7), copies assembled
    on read.
    """

    _NAME = "VehicleMotionEstimator"

    def __init__(self, params: EstimatorParams | None = None) -> None:
        super().__init__(params, n_force=2, n_rate=1)
        self._r_diag = np.array([self._r_f, self._r_f, self._r_w])
        self._transition_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # (F(h), h, diag(Q(h)) as floats) per cache key: the array form's estimate_at
        self._extrapolation_cache: dict[int, tuple[np.ndarray, float, tuple[float, ...]]] = {}

    def _set_measurement_variances(self, r_f: float, r_w: float) -> None:
        super()._set_measurement_variances(r_f, r_w)
        self._r_diag = np.array([r_f, r_f, r_w])

    # ----------------------------------------------------------------- state
    @property
    def x(self) -> np.ndarray:
        """The state (7, 1), order of the module doc (a copy; zeros before the first sample)."""
        if not self._initialised:
            return np.zeros((_DIM_X, 1))
        (fy, fyd, *_), (fz, fzd, *_) = self._force
        return np.array([[fy], [fyd], [fz], [fzd], *([v] for v in self._rate[0][:3])])

    @property
    def P(self) -> np.ndarray:  # noqa: N802 (the filter's conventional name)
        """The covariance (7, 7), block-diagonal (a copy; zeros before the first sample)."""
        cov = np.zeros((_DIM_X, _DIM_X))
        if not self._initialised:
            return cov
        for s, (_, _, a, b, c) in ((0, self._force[0]), (2, self._force[1])):
            cov[s:s + 2, s:s + 2] = ((a, b), (b, c))
        _, _, _, p00, p01, p02, p11, p12, p22 = self._rate[0]
        cov[4:7, 4:7] = ((p00, p01, p02), (p01, p11, p12), (p02, p12, p22))
        return cov

    # ------------------------------------------------- the model (array form)
    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(F(dt), Q(dt)) as 7x7 arrays of the scalar form's entries (:meth:`_terms_at`), cached
        per quantised dt (the array form's predict)."""
        key = round(dt / self.params.dt_resolution_s)
        cached = self._transition_cache.get(key)
        if cached is not None:
            return cached
        h, hh, qf00, qf01, qf11, q00, q01, q02, q11, q12, q22 = self._terms_at(key * self.params.dt_resolution_s)
        f = self._transition_matrix(h, hh)
        q = np.zeros((_DIM_X, _DIM_X))
        q[0:2, 0:2] = q[2:4, 2:4] = ((qf00, qf01), (qf01, qf11))
        q[4:7, 4:7] = ((q00, q01, q02), (q01, q11, q12), (q02, q12, q22))
        if len(self._transition_cache) >= 64:
            self._transition_cache.clear()
        self._transition_cache[key] = (f, q)
        return f, q

    @staticmethod
    def _transition_matrix(h: float, hh: float) -> np.ndarray:
        """F(h) (7, 7); hh = h^2 / 2."""
        f = np.eye(_DIM_X)
        f[_FY, _FY_RATE] = f[_FZ, _FZ_RATE] = f[_OMEGA, _ALPHA] = f[_ALPHA, _ALPHA_RATE] = h
        f[_OMEGA, _ALPHA_RATE] = hh
        return f

    def _extrapolation(self, dt: float) -> tuple[np.ndarray, float, tuple[float, ...]]:
        """(F(h), h, diag Q(h)) for the array form's `estimate_at`, h the quantised dt (the entries
        of :meth:`_terms_at`, as :meth:`_transition`'s), in a cache of their own. The look-ahead's dt changes every cycle, so this builds no full Q and does not evict
        the filter's steady-rate entry."""
        key = round(dt / self.params.dt_resolution_s)
        cached = self._extrapolation_cache.get(key)
        if cached is not None:
            return cached
        h, hh, qf00, _, qf11, q00, _, _, q11, _, q22 = self._terms_at(key * self.params.dt_resolution_s)
        cached = (self._transition_matrix(h, hh), h, (qf00, qf11, qf00, qf11, q00, q11, q22))
        if len(self._extrapolation_cache) >= 64:
            self._extrapolation_cache.clear()
        self._extrapolation_cache[key] = cached
        return cached

    # --------------------------------- the scalar form's planar-only pieces
    def _shift_state(self, d_f_y: float, d_f_z: float, d_omega1: float) -> None:
        self._force[0][0] += d_f_y
        self._force[1][0] += d_f_z
        self._rate[0][0] += d_omega1

    # ---------------------------------------------------------------- inputs
    @staticmethod
    def _check_time(name: str, t) -> float:
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"{name} must be finite, got {t!r}")
        return t

    def update(self, t_sample: float, f_imu, omega1: float) -> bool:
        """Predict to `t_sample` [s] and fuse one IMU sample.

        f_imu: (2,) specific force (f_y, f_z) at the IMU in the vehicle frame [m/s^2];
        omega1: pitch rate [rad/s]. Returns True when every channel passed the gate.
        Raises ValueError on non-finite input, a wrong shape or t_sample before the filter time.
        """
        t = float(t_sample)
        if not math.isfinite(t):
            raise ValueError(f"t_sample must be finite, got {t!r}")
        if f_imu.__class__ is tuple and len(f_imu) == 2:  # the hot path: ImuReading's tuple
            fy, fz = float(f_imu[0]), float(f_imu[1])
        else:
            f = np.asarray(f_imu, dtype=float)
            if f.shape != (2,):
                raise ValueError(f"f_imu must have shape (2,) (f_y, f_z), got shape {f.shape}")
            fy, fz = float(f[0]), float(f[1])
        w = float(omega1)
        if not (math.isfinite(fy) and math.isfinite(fz)):
            raise ValueError(f"f_imu must be finite, got {f_imu!r}")
        if not math.isfinite(w):
            raise ValueError(f"omega1 must be finite, got {omega1!r}")
        return self._step(t, (fy, fz, w))

    def shift(self, d_f_y: float, d_f_z: float, d_omega1: float) -> None:
        """Add constant offsets to the measured channels' states (f_y, f_z [m/s^2], omega1
        [rad/s]); rates, covariance and time stay. When a correction of the IMU's offsets
        starts (``firmware_py.imu_bias``), this keeps the filter consistent with the corrected
        readings that follow, instead of a step that the gate would reject. No-op before the
        first sample."""
        for name, v in (("d_f_y", d_f_y), ("d_f_z", d_f_z), ("d_omega1", d_omega1)):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
        if not self._initialised:
            return
        self._shift_state(d_f_y, d_f_z, d_omega1)

    def predict_to(self, t: float) -> None:
        """Commit a prediction of the filter to time `t` [s] (t >= filter time).

        Only for when no sample older than `t` can still arrive; for look-ahead use
        `estimate_at`, which leaves the filter untouched.
        """
        t = self._check_time("t", t)
        self._require_initialised()
        dt = t - self._t_filter
        if dt < 0.0:
            raise ValueError(f"predict_to({t!r}) is before the filter time {self._t_filter!r}")
        if dt > 0.0:
            self._predict(dt)
            self._t_filter = t

    def estimate_at(self, t: float) -> VehicleMotionEstimate:
        """The state extrapolated to time `t` [s] (>= filter time) without changing the filter.

        The state is F(dt) x; of the covariance only the diagonal of F(dt) P F(dt)^T + Q(dt) is
        reported, in closed form: F is block-diagonal with the blocks [[1, h], [0, 1]] (each
        force channel) and [[1, h, h^2/2], [0, 1, h], [0, 0, 1]] (the rate channel), so each
        diagonal entry takes only its own block of P.
        """
        t, dt = self._lookahead_dt(t)
        ((fy, fyd, d0, d1), (fz, fzd, d2, d3)), ((w, a, ad, d4, d5, d6),) = self._extrapolate_channels(dt)
        # one read-only array, three read-only views of it (one allocation instead of three)
        values = _readonly(np.array((fy, fz, fyd, fzd, math.sqrt(d0), math.sqrt(d2))))
        return VehicleMotionEstimate(
            t_s=t,
            f_imu_vehicle=values[0:2],
            f_imu_rate_vehicle=values[2:4],
            omega1_rad_s=w,
            alpha1_rad_s2=a,
            alpha1_rate_rad_s3=ad,
            age_s=t - self._t_last_accepted,
            covariance_trace=d0 + d1 + d2 + d3 + d4 + d5 + d6,
            f_imu_std_vehicle=values[4:6],
            omega1_std_rad_s=math.sqrt(d4),
        )


class FilterpyVehicleMotionEstimator(VehicleMotionEstimator):
    """The same filter on filterpy's 7x7 arrays (``kf.x``, ``kf.P`` of a ``KalmanFilter``):
    :func:`kalman_predict` / :func:`kalman_update` (filterpy's own products, Joseph form) with
    a 3-row H over the accepted channels. The reference form: :class:`VehicleMotionEstimator`
    is tested against it (agreement to rounding); the gate, re-initialisation and the public
    API are the base class's."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        super().__init__(params)
        self._build_h_r()
        self._rows_by_mask = {m: [i for i in range(3) if m >> i & 1] for m in range(1, 8)}
        self._z_column = np.zeros((3, 1))
        self.kf = KalmanFilter(dim_x=_DIM_X, dim_z=3)
        self.kf.H, self.kf.R = self._h_r_by_mask[7]
        # filterpy's documented hook for the inverse of S (default numpy.linalg.inv): S is
        # diagonal here (H picks one state of each independent block, R is diagonal), so its
        # inverse is the reciprocal of the diagonal; anything else goes to numpy.linalg.inv
        self.kf.inv = _inverse_diagonal_first

    def _build_h_r(self) -> None:
        """H and R for each non-empty subset of accepted channels (bit i = channel i accepted)."""
        self._h_r_by_mask: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for mask in range(1, 8):
            rows = [i for i in range(3) if mask >> i & 1]
            h = np.zeros((len(rows), _DIM_X))
            for k, i in enumerate(rows):
                h[k, _MEASURED_STATES[i]] = 1.0
            self._h_r_by_mask[mask] = (h, np.diag(self._r_diag[rows]))

    def _set_measurement_variances(self, r_f: float, r_w: float) -> None:
        super()._set_measurement_variances(r_f, r_w)
        self._build_h_r()
        self.kf.H, self.kf.R = self._h_r_by_mask[7]

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.copy() if self._initialised else np.zeros((_DIM_X, 1))

    @property
    def P(self) -> np.ndarray:  # noqa: N802
        return self.kf.P.copy() if self._initialised else np.zeros((_DIM_X, _DIM_X))

    def _init_state(self) -> None:
        self.kf.x = np.zeros((_DIM_X, 1))
        self.kf.P = np.zeros((_DIM_X, _DIM_X))

    def _predict(self, dt: float) -> None:
        f_dt, q_dt = self._transition(dt)
        self.kf.x, self.kf.P = kalman_predict(self.kf.x, self.kf.P, f_dt, q_dt)

    def _prior(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        x, cov, r_f = self.kf.x, self.kf.P, self._r_f
        return ((float(x[_FY, 0]), float(x[_FZ, 0]), float(x[_OMEGA, 0])),
                (float(cov[_FY, _FY]) + r_f, float(cov[_FZ, _FZ]) + r_f, float(cov[_OMEGA, _OMEGA]) + self._r_w))

    def _fuse(self, mask: int, z: tuple[float, float, float]) -> None:
        kf = self.kf
        h, r = self._h_r_by_mask[mask]
        if mask == 7:
            z_column = self._z_column  # only read by kalman_update, never kept
            z_column[0, 0], z_column[1, 0], z_column[2, 0] = z
        else:
            z_column = np.array([[z[i]] for i in self._rows_by_mask[mask]])
        kf.x, kf.P = kalman_update(kf.x, kf.P, z_column, r, h, kf.inv)

    def _initial_channel(self, channel: int, z: float) -> None:
        x, cov = self.kf.x, self.kf.P
        if channel < 2:
            s = 2 * channel
            idx, values = (s, s + 1), (z, 0.0)
            variances = (self._r_f, self._v_f_rate)
        else:
            idx, values = (_OMEGA, _ALPHA, _ALPHA_RATE), (z, 0.0, 0.0)
            variances = (self._r_w, self._v_alpha, self._v_alpha_rate)
        cov[list(idx), :] = 0.0
        cov[:, list(idx)] = 0.0
        for i, value, var in zip(idx, values, variances):
            x[i, 0] = value
            cov[i, i] = var

    def _reopen_channel(self, channel: int, innovation: float) -> None:
        cov = self.kf.P
        i = _MEASURED_STATES[channel]
        cov[i, i] += innovation * innovation
        j, v = (i + 1, self._v_f_rate) if channel < 2 else (_ALPHA, self._v_alpha)
        if cov[j, j] < v:
            cov[j, j] = v

    def _shift_state(self, d_f_y: float, d_f_z: float, d_omega1: float) -> None:
        x = self.kf.x
        x[_FY, 0] += d_f_y
        x[_FZ, 0] += d_f_z
        x[_OMEGA, 0] += d_omega1

    def _extrapolate_channels(self, dt: float) -> tuple[list[tuple], list[tuple]]:
        kf = self.kf
        cov = kf.P
        d0, d1, d2, d3, d4, d5, d6 = cov.diagonal().tolist()
        if not dt > 0.0:
            fy, fyd, fz, fzd, w, al, ad = kf.x.ravel().tolist()
            return [(fy, fyd, d0, d1), (fz, fzd, d2, d3)], [(w, al, ad, d4, d5, d6)]
        f_dt, h, q = self._extrapolation(dt)
        # bit-identical to the filter's own predict
        fy, fyd, fz, fzd, w, al, ad = (f_dt @ kf.x).ravel().tolist()
        h2 = h * h
        p01 = float(cov[0, 1]) + float(cov[1, 0])
        p23 = float(cov[2, 3]) + float(cov[3, 2])
        p45 = float(cov[4, 5]) + float(cov[5, 4])
        p46 = float(cov[4, 6]) + float(cov[6, 4])
        p56 = float(cov[5, 6]) + float(cov[6, 5])
        return ([(fy, fyd, d0 + h * p01 + h2 * d1 + q[0], d1 + q[1]),
                 (fz, fzd, d2 + h * p23 + h2 * d3 + q[2], d3 + q[3])],
                [(w, al, ad,
                  (d4 + h * p45 + 0.5 * h2 * p46 + h2 * d5 + 0.5 * h2 * h * p56
                   + 0.25 * h2 * h2 * d6 + q[4]),
                  d5 + h * p56 + h2 * d6 + q[5], d6 + q[6])])


# ---------------------------------------------------------------------------------------------
# The 3-D estimator: all three axes of the accelerometer and the gyro
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class VehicleMotionEstimate3D:
    """The vehicle's motion at time `t_s` as seen at the IMU, vehicle axes {2} (x right,
    y forward, z up; rates: x pitch, y roll, z yaw). Arrays (3,) are read-only."""

    t_s: float
    f_imu_vehicle: np.ndarray        # specific force at the IMU [m/s^2]
    f_imu_rate_vehicle: np.ndarray   # its time derivative [m/s^3]
    omega1_rad_s: np.ndarray         # angular velocity (body axes) [rad/s]
    alpha1_rad_s2: np.ndarray        # its derivative [rad/s^2]
    alpha1_rate_rad_s3: np.ndarray   # the second derivative [rad/s^3]
    age_s: float                     # t_s - time of the last accepted measurement [s]
    f_imu_std_vehicle: np.ndarray    # 1-sigma of f_imu_vehicle [m/s^2]
    omega1_std_rad_s: np.ndarray     # 1-sigma of omega1_rad_s [rad/s]


class VehicleMotionEstimator3D(_ChannelFilter):
    """The planar filter's model on all six IMU channels: per force axis (value, rate) driven by
    white d2f/dt2, per gyro axis (omega, alpha, alpha') driven by white alpha''; 15 states.

    The blocks are independent and each is measured in its first state, so the joint Kalman
    filter is exactly six small filters; they run in plain floats (the control loop's budget,
    benchmarks/bench_firmware3d.py). The per-channel filter is the planar
    :class:`VehicleMotionEstimator`'s own (:class:`_ChannelFilter`: the same F(dt), Q(dt),
    measurement noise, NIS gate, re-initialisation after ``max_consecutive_rejections`` or the
    opt-in ``reopen_on_rejection`` and extrapolation; one model), with three force and three
    rate channels (the rate channels' process noise is ``gyro_process_noise_psd_3d``; the gate
    adapts as the planar one does, :func:`adaptive_gate_variances`: HIL seed 100, turn,
    side-sill, lane-change, brake-in-turn, sill-left:102 the same to 1e-4 with and without,
    turn:102 0.026 against 0.031). For motion in the vehicle's y-z plane and the same process
    noise the (f_y, f_z, omega_x) channels are the planar filter's (tested)."""

    _NAME = "VehicleMotionEstimator3D"

    def __init__(self, params: EstimatorParams | None = None) -> None:
        params = (params or EstimatorParams()).validate()
        if params.gyro_process_noise_psd_3d is not None:
            params = dataclasses.replace(params, gyro_process_noise_psd=params.gyro_process_noise_psd_3d)
        super().__init__(params, n_force=3, n_rate=3)

    @staticmethod
    def _vector(name: str, v) -> tuple[float, float, float]:
        if v.__class__ in (tuple, list) and len(v) == 3:
            x, y, z = float(v[0]), float(v[1]), float(v[2])
        else:
            a = np.asarray(v, dtype=float)
            if a.shape != (3,):
                raise ValueError(f"{name} must have shape (3,) (x, y, z), got shape {a.shape}")
            x, y, z = (float(c) for c in a)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"{name} must be finite, got {v!r}")
        return x, y, z

    def update(self, t_sample: float, f_imu, omega1) -> bool:
        """Predict to `t_sample` [s] and fuse one sample: f_imu (3,) [m/s^2] and omega1 (3,)
        [rad/s], vehicle axes. True when every channel passed the gate. ValueError on
        non-finite input, a wrong shape or a time before the filter's."""
        t = float(t_sample)
        if not math.isfinite(t):
            raise ValueError(f"t_sample must be finite, got {t!r}")
        return self._step(t, self._vector("f_imu", f_imu) + self._vector("omega1", omega1))

    def shift(self, d_f, d_omega) -> None:
        """Add constant offsets (3,) to the measured force [m/s^2] and rate [rad/s] states (see
        :meth:`VehicleMotionEstimator.shift`). No-op before the first sample."""
        d_f, d_omega = self._vector("d_f", d_f), self._vector("d_omega", d_omega)
        if self._initialised:
            for i in range(3):
                self._force[i][0] += d_f[i]
                self._rate[i][0] += d_omega[i]

    def estimate_at(self, t: float) -> VehicleMotionEstimate3D:
        """The state extrapolated to `t` [s] (>= filter time), the filter untouched."""
        t, dt = self._lookahead_dt(t)
        ((f0, r0, v0, _), (f1, r1, v1, _), (f2, r2, v2, _)), \
            ((w0, a0, j0, u0, _, _), (w1, a1, j1, u1, _, _), (w2, a2, j2, u2, _, _)) = self._extrapolate_channels(dt)
        values = _readonly(np.array((
            f0, f1, f2, r0, r1, r2, w0, w1, w2, a0, a1, a2, j0, j1, j2,
            math.sqrt(v0), math.sqrt(v1), math.sqrt(v2), math.sqrt(u0), math.sqrt(u1), math.sqrt(u2))))
        return VehicleMotionEstimate3D(
            t_s=t, f_imu_vehicle=values[0:3], f_imu_rate_vehicle=values[3:6],
            omega1_rad_s=values[6:9], alpha1_rad_s2=values[9:12], alpha1_rate_rad_s3=values[12:15],
            age_s=t - self._t_last_accepted, f_imu_std_vehicle=values[15:18],
            omega1_std_rad_s=values[18:21])
