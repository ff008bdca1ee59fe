"""The emulated IMU on the bus: J1939 ACC and ARI frames from the true vehicle motion.

At each sample instant k / rate_hz (HIL time) the node takes the true vehicle motion, forms what an
ideal IMU at the configured lever arm would read (``model.specific_force_vehicle``: specific force
in the vehicle frame, and the pitch rate), passes it through :class:`ImuModel` (noise, bias,
quantisation, dropouts, fault hooks) and queues an ACC and an ARI frame for the sample's publish
time t_sample + latency. Each frame carries that latency in ``measurement_latency``, so the
firmware can recover the sample time as (frame time - latency). Lateral acceleration, roll and yaw
rate are 0 (planar motion). An unavailable sample (dropout) sends no frames.

``motion_at(t_hil)`` supplies the vehicle motion (a :class:`PlanarMotion` of scalars); the harness
maps HIL time to scenario time and holds the vehicle still during the bring-up.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from bus.codec import DEFAULT_CODEC, Codec
from bus.messages import FigureOfMerit
from firmware_py.model import ObjectParams, PlanarMotion, specific_force_vehicle
from hil.drive_node import Outbox
from hil.imu_model import ImuModel, ImuModelParams, ImuSample

__all__ = ["ImuNode"]

_FOM_OK = int(FigureOfMerit.FULLY_FUNCTIONAL)


class ImuNode:
    """Samples the vehicle, emulates the sensor, queues ACC / ARI frames in an :class:`Outbox`."""

    def __init__(self, outbox: Outbox, motion_at: Callable[[float], PlanarMotion],
                 model_params: ObjectParams, *, imu_params: ImuModelParams | None = None,
                 rng: np.random.Generator | None = None,
                 lever_arm_m: tuple[float, float] = (0.0, 0.0), codec: Codec = DEFAULT_CODEC,
                 t0: float = 0.0) -> None:
        self.outbox = outbox
        self.motion_at = motion_at
        self.object_params = model_params
        self.model = ImuModel(imu_params, rng)
        self.params = self.model.params
        self.lever_arm_m = np.asarray(lever_arm_m, dtype=float)
        self.codec = codec
        self._k_next = math.ceil(t0 * self.params.rate_hz - 1e-9)
        latency = self.params.latency_s
        if latency > 0.125:
            raise ValueError(f"IMU latency {latency} s exceeds what the J1939 frame can state (0.125 s)")
        self._latency_signal = round(latency / 0.0005) * 0.0005
        self.samples: list[ImuSample] = []
        self.frames_sent = 0
        self.samples_dropped = 0

    def ideal_reading(self, t: float) -> tuple[np.ndarray, float]:
        """(f_vehicle (f_y, f_z) [m/s^2] at the lever arm, pitch rate [rad/s]) at HIL time t."""
        motion = self.motion_at(t)
        f = specific_force_vehicle(motion, self.lever_arm_m, self.object_params)
        return np.asarray(f, dtype=float).reshape(2), float(motion.qd[..., 2])

    def advance(self, t: float) -> None:
        """Take every sample whose publish time is <= t and queue its frames."""
        rate = self.params.rate_hz
        latency = self.params.latency_s
        while True:
            t_sample = self._k_next / rate
            if t_sample + latency > t + 1e-12:
                return
            self._k_next += 1
            f_true, omega = self.ideal_reading(t_sample)
            sample = self.model.sample(t_sample, f_true, omega)
            self.samples.append(sample)
            if not sample.available:
                self.samples_dropped += 1
                continue
            self._queue(sample)

    def _queue(self, s: ImuSample) -> None:
        lat = self._latency_signal
        acc = self.codec.encode("ACC", {
            "lateral_acceleration": 0.0,
            "longitudinal_acceleration": float(s.f_measured[0]),
            "vertical_acceleration": float(s.f_measured[1]),
            "lateral_acceleration_fom": _FOM_OK, "longitudinal_acceleration_fom": _FOM_OK,
            "vertical_acceleration_fom": _FOM_OK, "measurement_latency": lat})
        ari = self.codec.encode("ARI", {
            "pitch_rate": float(s.omega_measured), "roll_rate": 0.0, "yaw_rate": 0.0,
            "pitch_rate_fom": _FOM_OK, "roll_rate_fom": _FOM_OK, "yaw_rate_fom": _FOM_OK,
            "measurement_latency": lat})
        self.outbox.put(s.t_publish, acc)
        self.outbox.put(s.t_publish, ari)
        self.frames_sent += 2
