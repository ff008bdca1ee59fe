"""IMU offsets at standstill: bring-up calibration and zero-velocity updates (ZUPT). Pure: no I/O.

Inputs: IMU readings already in the vehicle frame {2} (x right, y forward, z up) after the
configured mount mapping: specific force ``f`` (3,) [m/s^2] and angular rate ``w`` (3,) [rad/s]
at their sample times [s]. Output: the corrections, applied as ``f_c = R_c f - c_a`` and
``w_c = w - b_g`` (:meth:`ImuBiasEstimator.correct`).

The physics, plainly. At standstill the IMU measures only gravity and its own errors:

    f = R_mount_err^T R_floor^T (0, 0, g) + b_a,     w = b_g      (+ noise)

- the gyro bias b_g is observable: the true rate is 0 (Earth's rate, 7e-5 rad/s, is ignored);
- in the horizontal channels an accelerometer bias, a mount tilt and a floor slope all look
  alike (a rotated gravity vector): g * tilt + b_a,h, with ~0.17 m/s^2 per degree. They can only
  be told apart by turning the vehicle on the spot (a slope and a mount tilt turn with the
  vehicle relative to gravity, a bias does not), which bring-up does not do. So the estimator
  assumes the floor at bring-up has the configured slope (``floor_pitch_rad``, ``floor_roll_rad``;
  default level) and estimates the COMBINED horizontal offset. ``horizontal_offset_as`` says how
  it is removed: "bias" (default) subtracts it; "tilt" rotates gravity back onto the expected
  direction (a mount tilt). Each is exact when its assumption holds; when the other one holds
  the error is the same size either way: about f_y * offset / g on the vertical channel while the
  vehicle accelerates (0.12 m/s^2 at 4 m/s^2 with a 0.3 m/s^2 offset: 1 % of f_n), and nothing
  on the horizontal channels;
- in the vertical channel a bias b_a,z shifts |f| (a tilt does not, to first order): the
  magnitude |f| - g is the vertical bias (assuming the configured g is the local g; 0.03 m/s^2
  is the spread of g over the Earth);
- an unconfigured floor slope s at bring-up is taken for an offset g * s: the compensation is
  then referenced to that floor (it tilts the tray by s too little on level ground); this cannot
  be detected from the IMU alone.

Bring-up calibration: readings are collected in blocks of ``block_s``; a block is still when
every force and rate channel's std is small, the rate is near zero and |f| is near g. The first
``calibration_s`` of consecutive still blocks give the offsets. Before the caller ends the
bring-up (:meth:`end_bring_up`, when the firmware is activated) a mount mapping that is
plainly wrong is caught: the mean force must lie within ``gravity_check_m_s2`` of the expected
gravity vector (a wrong vertical axis or sign is caught; a swap or sign flip of the two
horizontal axes is not: gravity has no horizontal component to tell).

Zero-velocity updates (after a successful calibration): consecutive still blocks form an
episode (at most ``zupt_episode_max_s``); at its end one scalar Kalman update per channel, the
offsets modelled as random walks (``zupt_*_random_walk``). The measurement noise is the
episode's mean noise plus, for the horizontal force channels, the unknown floor slope
(``zupt_floor_slope_std_rad`` * g: the floor where the vehicle stops is assumed level to that
accuracy). Hence the gyro bias and the vertical offset are tracked closely and the horizontal
offsets barely (a drift of the bias and a slope of the floor cannot be told apart; with the
datasheet's random walk, standing for an hour on a 2-degree ramp moves them by about a tenth of
the ramp). An innovation beyond ``zupt_gate_sigma`` is rejected (a ramp, a steady acceleration
that looked still). Constant-velocity driving on a level floor reads like standstill and is
correctly used: it has no acceleration either.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .checks import is_finite_real

__all__ = ["ImuBiasParams", "ImuBiasEstimator", "CalibrationStatus", "gravity_in_vehicle"]


class CalibrationStatus:
    """ImuBiasEstimator.status values."""

    DISABLED = "disabled"              # no corrections (ImuBiasParams.enabled = False)
    CALIBRATING = "calibrating"        # bring-up, no still window complete yet
    CALIBRATED = "calibrated"          # offsets known; ZUPT tracks them
    INCOMPLETE = "incomplete"          # bring-up ended before a still window completed
    GRAVITY_MISMATCH = "gravity_mismatch"  # the standstill force is not gravity: wrong mount


@dataclass(frozen=True)
class ImuBiasParams:
    """The ``[firmware.imu_bias]`` section (SI units; defaults for a datasheet-like MEMS IMU)."""

    enabled: bool = True
    """Estimate and remove the offsets (False: raw readings, as before)."""
    calibration_s: float = 0.5
    """Standstill averaged at bring-up [s] (a multiple of block_s; 0.5 s: 100 samples, the
    mean's noise ~0.002 m/s^2 and 2e-4 rad/s)."""
    block_s: float = 0.25
    """Length of a standstill-detection block [s]."""
    floor_pitch_rad: float = 0.0
    """Floor slope at bring-up: the vehicle's pitch there (nose up > 0) [rad]."""
    floor_roll_rad: float = 0.0
    """Floor slope at bring-up: the vehicle's roll there (right side down > 0) [rad]."""
    horizontal_offset_as: str = "bias"
    """How the horizontal offset is removed: "bias" (subtracted) or "tilt" (rotated away)."""
    still_accel_std_m_s2: float = 0.06
    """A block is still when each force channel's std is at most this [m/s^2] (noise 0.018)."""
    still_gyro_std_rad_s: float = 0.01
    """... and each rate channel's std at most this [rad/s] (noise 0.002) ..."""
    still_gyro_mean_rad_s: float = 0.05
    """... and each rate channel's mean (less the known bias) at most this [rad/s] ..."""
    still_gravity_m_s2: float = 0.5
    """... and | |mean f| - g | at most this [m/s^2] (a vertical bias up to it is allowed)."""
    gravity_check_m_s2: float = 1.5
    """Bring-up: |mean f - expected gravity| beyond this is a wrong mount (8.8 deg of g)."""
    zupt: bool = True
    """Track the offsets while the vehicle stands still (zero-velocity updates)."""
    zupt_episode_max_s: float = 5.0
    """A standstill longer than this gives one update per this much [s]."""
    zupt_floor_slope_std_rad: float = 0.005
    """How level a floor where the vehicle stops is assumed to be (1 sigma) [rad]."""
    zupt_accel_random_walk_m_s2_rt_s: float = 5e-5
    """Random walk of the force offsets [m/s^2/sqrt(s)] (the datasheet's bias instability)."""
    zupt_gyro_random_walk_rad_s_rt_s: float = 1e-5
    """Random walk of the gyro bias [rad/s/sqrt(s)]."""
    zupt_gate_sigma: float = 4.0
    """Innovations beyond this many sigma are rejected (not a level standstill)."""

    def __post_init__(self) -> None:
        for name in ("calibration_s", "block_s", "still_accel_std_m_s2", "still_gyro_std_rad_s",
                     "still_gyro_mean_rad_s", "still_gravity_m_s2", "gravity_check_m_s2",
                     "zupt_episode_max_s", "zupt_floor_slope_std_rad", "zupt_gate_sigma"):
            v = getattr(self, name)
            if not (is_finite_real(v) and v > 0):
                raise ValueError(f"firmware.imu_bias.{name} must be a finite number > 0, got {v!r}")
        for name in ("zupt_accel_random_walk_m_s2_rt_s", "zupt_gyro_random_walk_rad_s_rt_s"):
            v = getattr(self, name)
            if not (is_finite_real(v) and v >= 0):
                raise ValueError(f"firmware.imu_bias.{name} must be a finite number >= 0, got {v!r}")
        for name in ("floor_pitch_rad", "floor_roll_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 0.35):
                raise ValueError(f"firmware.imu_bias.{name} must lie in [-0.35, 0.35] rad, got {v!r}")
        if self.horizontal_offset_as not in ("bias", "tilt"):
            raise ValueError("firmware.imu_bias.horizontal_offset_as must be 'bias' or 'tilt', "
                             f"got {self.horizontal_offset_as!r}")
        if self.calibration_s < self.block_s - 1e-9:
            raise ValueError("firmware.imu_bias.calibration_s must be >= block_s "
                             f"({self.calibration_s!r} < {self.block_s!r})")


def gravity_in_vehicle(g: float, pitch_rad: float = 0.0, roll_rad: float = 0.0) -> np.ndarray:
    """Specific force at rest (3,) [m/s^2] in the vehicle frame of a vehicle pitched / rolled on
    its floor: R_1^T (0, 0, g) with R_1 = Ry(roll) Rx(pitch) (DESIGN.md 10)."""
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    # R_1^T e_z = Rx(p)^T Ry(r)^T e_z;  Ry(r)^T e_z = (-sin r, 0, cos r)
    return g * np.array([-sr, cr * sp, cr * cp])


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation R with R a parallel to b (a, b not antiparallel)."""
    ua, ub = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v = np.cross(ua, ub)
    c = float(ua @ ub)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


class _Block:
    """Sums over readings: n, sum and sum of squares of f (3) and w (3)."""

    __slots__ = ("n", "t0", "t1", "s", "ss")

    def __init__(self) -> None:
        self.n = 0
        self.t0 = self.t1 = math.nan
        self.s = [0.0] * 6
        self.ss = [0.0] * 6

    def add(self, t: float, v) -> None:
        if self.n == 0:
            self.t0 = t
        self.t1 = t
        self.n += 1
        s, ss = self.s, self.ss
        for i in range(6):
            x = v[i]
            s[i] += x
            ss[i] += x * x

    def merge(self, other: "_Block") -> None:
        if other.n == 0:
            return
        if self.n == 0:
            self.t0 = other.t0
        self.t1 = other.t1
        self.n += other.n
        for i in range(6):
            self.s[i] += other.s[i]
            self.ss[i] += other.ss[i]

    def mean(self) -> np.ndarray:
        return np.array(self.s) / self.n

    def var(self) -> np.ndarray:
        m = np.array(self.s) / self.n
        return np.maximum(np.array(self.ss) / self.n - m * m, 0.0)

    @property
    def span_s(self) -> float:
        return self.t1 - self.t0 if self.n else 0.0


class ImuBiasEstimator:
    """Bring-up calibration and ZUPT of the IMU's offsets (see the module doc).

    Feed every reading with :meth:`update` (vehicle frame, after the mount mapping), call
    :meth:`end_bring_up` when the bring-up ends (the firmware's activation), and correct every
    reading with :meth:`correct`. ``g``: the configured gravity [m/s^2].
    """

    def __init__(self, params: ImuBiasParams | None = None, g: float = 9.81,
                 sample_rate_hz: float = 200.0) -> None:
        self.params = params or ImuBiasParams()
        self.g = float(g)
        self._period_s = 1.0 / sample_rate_hz
        self._dt_gap_s = 10.0 * self._period_s   # a gap of 10 samples ends a block
        p = self.params
        self.status = CalibrationStatus.CALIBRATING if p.enabled else CalibrationStatus.DISABLED
        self.accel_offset_m_s2 = np.zeros(3)     # c_a, vehicle frame
        self.gyro_bias_rad_s = np.zeros(3)       # b_g, vehicle frame
        self.rotation = np.eye(3)                # R_c ("tilt" mode)
        self.accel_offset_var = np.full(3, np.inf)
        self.gyro_bias_var = np.full(3, np.inf)
        self.gravity_error_m_s2 = math.nan       # |mean f - expected| at calibration
        self.mean_force_at_calibration = np.full(3, np.nan)
        self.t_calibrated_s = math.nan
        self.still_blocks = 0
        self.moving_blocks = 0
        self.zupt_updates = 0
        self.zupt_rejected = 0
        self._block = _Block()
        self._collect = _Block()          # calibration window / ZUPT episode
        self._t_last = math.nan
        self._t_update = math.nan
        self._g_expected = gravity_in_vehicle(self.g, p.floor_pitch_rad, p.floor_roll_rad)
        self._g_level = gravity_in_vehicle(self.g)
        self._refresh_fast_path()

    # ------------------------------------------------------------------ outputs
    @property
    def calibrated(self) -> bool:
        return self.status == CalibrationStatus.CALIBRATED

    @property
    def usable(self) -> bool:
        """False when the readings must not be used (a wrong mount was detected)."""
        return self.status != CalibrationStatus.GRAVITY_MISMATCH

    @property
    def equivalent_tilt_rad(self) -> tuple[float, float]:
        """The horizontal offset read as a mount tilt (about x, about y) [rad] (diagnostic)."""
        m = self.mean_force_at_calibration
        if not np.all(np.isfinite(m)):
            return (math.nan, math.nan)
        e = self._g_expected
        return (math.atan2(m[1], m[2]) - math.atan2(e[1], e[2]),
                -(math.atan2(m[0], m[2]) - math.atan2(e[0], e[2])))

    def correct(self, f, w) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(f_c, w_c) = (R_c f - c_a, w - b_g), as float tuples (NaN stays NaN)."""
        c, b = self._c, self._b
        if self._identity:
            return ((f[0] - c[0], f[1] - c[1], f[2] - c[2]), (w[0] - b[0], w[1] - b[1], w[2] - b[2]))
        r = self._r
        fc = tuple(r[i][0] * f[0] + r[i][1] * f[1] + r[i][2] * f[2] - c[i] for i in range(3))
        return fc, (w[0] - b[0], w[1] - b[1], w[2] - b[2])

    def summary(self) -> dict:
        """Status and estimates (for logs and summary.json)."""
        return {"status": self.status,
                "accel_offset_m_s2": [float(v) for v in self.accel_offset_m_s2],
                "gyro_bias_rad_s": [float(v) for v in self.gyro_bias_rad_s],
                "accel_offset_std_m_s2": [float(math.sqrt(v)) for v in self.accel_offset_var],
                "gyro_bias_std_rad_s": [float(math.sqrt(v)) for v in self.gyro_bias_var],
                "equivalent_tilt_rad": list(self.equivalent_tilt_rad),
                "gravity_error_m_s2": self.gravity_error_m_s2,
                "t_calibrated_s": self.t_calibrated_s,
                "still_blocks": self.still_blocks, "moving_blocks": self.moving_blocks,
                "zupt_updates": self.zupt_updates, "zupt_rejected": self.zupt_rejected}

    # ------------------------------------------------------------------- inputs
    def update(self, t: float, f, w) -> None:
        """One reading at sample time t [s]: f (3,) [m/s^2], w (3,) [rad/s], vehicle frame.
        Readings with a NaN component are skipped."""
        status = self.status
        if status != CalibrationStatus.CALIBRATING and not (
                status == CalibrationStatus.CALIBRATED and self.params.zupt):
            return
        v = (f[0], f[1], f[2], w[0], w[1], w[2])
        for x in v:
            if x != x:
                return
        block = self._block
        if block.n and (t - self._t_last > self._dt_gap_s or t < self._t_last):
            self._close_block(still=False)
            block = self._block
        self._t_last = t
        block.add(t, v)
        if block.span_s >= self.params.block_s - 0.5 * self._period_s:
            self._close_block(still=self._is_still(block))

    def end_bring_up(self) -> str:
        """The bring-up is over (the firmware activates): a calibration not complete by now is
        INCOMPLETE (no corrections). Returns the status."""
        if self.status == CalibrationStatus.CALIBRATING:
            self.status = CalibrationStatus.INCOMPLETE
        return self.status

    # ----------------------------------------------------------------- internals
    def _refresh_fast_path(self) -> None:
        self._c = tuple(float(v) for v in self.accel_offset_m_s2)
        self._b = tuple(float(v) for v in self.gyro_bias_rad_s)
        self._r = tuple(tuple(float(v) for v in row) for row in self.rotation)
        self._identity = bool(np.array_equal(self.rotation, np.eye(3)))

    def _is_still(self, block: _Block) -> bool:
        p = self.params
        m, var = block.mean(), block.var()
        if np.any(var[:3] > p.still_accel_std_m_s2 ** 2) or np.any(var[3:] > p.still_gyro_std_rad_s ** 2):
            return False
        if np.any(np.abs(m[3:] - self.gyro_bias_rad_s) > p.still_gyro_mean_rad_s):
            return False
        f = self.rotation @ m[:3] - self.accel_offset_m_s2 if self.calibrated else m[:3]
        return abs(float(np.linalg.norm(f)) - self.g) <= p.still_gravity_m_s2

    def _close_block(self, still: bool) -> None:
        block, self._block = self._block, _Block()
        if still:
            self.still_blocks += 1
            self._collect.merge(block)
            if self.status == CalibrationStatus.CALIBRATING:
                if self._collect.span_s >= self.params.calibration_s - 1.5 * self._period_s:
                    self._calibrate(self._collect)
                    self._collect = _Block()
            elif self._collect.span_s >= self.params.zupt_episode_max_s:
                self._zupt(self._collect)
                self._collect = _Block()
            return
        self.moving_blocks += block.n > 0
        if self.status == CalibrationStatus.CALIBRATED and self._collect.n:
            self._zupt(self._collect)
        self._collect = _Block()

    def _calibrate(self, c: _Block) -> None:
        p = self.params
        m, var = c.mean(), c.var()
        f = m[:3]
        self.mean_force_at_calibration = f.copy()
        err = f - self._g_expected
        self.gravity_error_m_s2 = float(np.linalg.norm(err))
        self.t_calibrated_s = c.t1
        if self.gravity_error_m_s2 > p.gravity_check_m_s2:
            self.status = CalibrationStatus.GRAVITY_MISMATCH
            return
        n = c.n
        if p.horizontal_offset_as == "tilt":
            self.rotation = _rotation_onto(f, self._g_expected)
            self.accel_offset_m_s2 = (float(np.linalg.norm(f)) - self.g) * self._g_expected / self.g
        else:
            self.accel_offset_m_s2 = err
        self.gyro_bias_rad_s = m[3:].copy()
        self.accel_offset_var = var[:3] / n
        self.gyro_bias_var = var[3:] / n
        self._t_update = c.t1
        self.status = CalibrationStatus.CALIBRATED
        self._refresh_fast_path()

    def _zupt(self, c: _Block) -> None:
        """One scalar Kalman update per channel from a still episode (level floor assumed)."""
        p = self.params
        m, var = c.mean(), c.var()
        n = c.n
        dt = max(c.t1 - self._t_update, 0.0)
        self._t_update = c.t1
        pa = self.accel_offset_var + p.zupt_accel_random_walk_m_s2_rt_s ** 2 * dt
        pg = self.gyro_bias_var + p.zupt_gyro_random_walk_rad_s_rt_s ** 2 * dt
        slope_var = (self.g * p.zupt_floor_slope_std_rad) ** 2
        # the measured offsets: force less gravity on a level floor; rate less zero
        z_a = self.rotation @ m[:3] - self._g_level
        r_a = var[:3] / n + np.array([slope_var, slope_var, (0.5 * self.g * p.zupt_floor_slope_std_rad ** 2) ** 2])
        z_g = m[3:]
        r_g = var[3:] / n
        track_a = np.ones(3, dtype=bool)
        if p.horizontal_offset_as == "tilt":
            track_a[:2] = False    # the rotation stays; only the vertical (magnitude) offset moves
            z_a = np.array([0.0, 0.0, float(np.linalg.norm(self.rotation @ m[:3])) - self.g])
        gate = p.zupt_gate_sigma ** 2
        nu_a = z_a - self.accel_offset_m_s2
        nu_g = z_g - self.gyro_bias_rad_s
        if np.any(nu_a[track_a] ** 2 > gate * (pa + r_a)[track_a]) or np.any(nu_g ** 2 > gate * (pg + r_g)):
            self.zupt_rejected += 1
            self.accel_offset_var, self.gyro_bias_var = pa, pg
            return
        k_a = np.where(track_a, pa / (pa + r_a), 0.0)
        k_g = pg / (pg + r_g)
        self.accel_offset_m_s2 = self.accel_offset_m_s2 + k_a * nu_a
        self.gyro_bias_rad_s = self.gyro_bias_rad_s + k_g * nu_g
        self.accel_offset_var = (1.0 - k_a) * pa
        self.gyro_bias_var = (1.0 - k_g) * pg
        self.zupt_updates += 1
        self._refresh_fast_path()
