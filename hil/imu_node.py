"""The emulated IMU on the bus: J1939 ACC and ARI frames from the true vehicle motion.

At each sample instant of the IMU's own clock (``ImuModel.sample_time(k)``: free-running, its
rate and phase configurable) the node takes the true vehicle motion, forms what an ideal IMU at
the configured lever arm would read in the vehicle frame ({2}: specific force
``model.specific_force_vehicle`` as (0, f_y, f_z) and the rate (omega1, 0, 0): planar motion),
turns it into the IMU's signal axes through the TRUE mount (``v_signal = R_mount^T v_vehicle``,
:func:`hal.imu.mount_rotation` of ``axes`` and ``mount_tilt_rad``: the same mapping the firmware
is configured with, plus any tilt the firmware does not know), passes it through
:class:`ImuModel` (noise, bias, quantisation, dropouts, fault hooks) and queues an ACC and an ARI
frame for the sample's publish time t_sample + latency, with the J1939 id of ``source_address``
and ``priority``. The frames are stamped with that time (``msg.timestamp``: the receive time on
the lockstep HIL's simulated clock), and carry the latency in ``measurement_latency`` (byte 7,
0.5 ms per bit), so the firmware can recover the sample time as (receive time - latency). An
unavailable sample (dropout) sends no frames.

``motion_at(t_hil)`` supplies the vehicle motion (a :class:`PlanarMotion` of scalars); the harness
maps HIL time to scenario time and holds the vehicle still during the bring-up. In 3-D the
harness gives ``reading_at(t_hil) -> (f (3,), omega (3,))`` instead: the 3-D model's ideal
reading at the 3-D lever arm in vehicle axes (``model3d.specific_force_vehicle3`` and the body
rates); the mount, the sensor model and the frames are the same.
"""
from __future__ import annotations

import functools
import math
from typing import Callable

import numpy as np

from bus.codec import DEFAULT_CODEC, Codec
from bus.messages import (DEFAULT_IMU_PRIORITY, DEFAULT_IMU_SOURCE_ADDRESS, FigureOfMerit,
                          build_table)
from firmware_py.model import ObjectParams, PlanarMotion, specific_force_vehicle_scalar
from hal.imu import ACC_SIGNALS, ARI_SIGNALS, DEFAULT_IMU_AXES, mount_rotation
from hil.drive_node import Outbox
from hil.imu_model import ImuModel, ImuModelParams, ImuSample

__all__ = ["ImuNode", "imu_codec"]

_FOM_OK = int(FigureOfMerit.FULLY_FUNCTIONAL)


@functools.lru_cache(maxsize=16)
def imu_codec(source_address: int = DEFAULT_IMU_SOURCE_ADDRESS,
              priority: int = DEFAULT_IMU_PRIORITY) -> Codec:
    """A codec whose ACC / ARI carry this J1939 source address and priority."""
    if source_address == DEFAULT_IMU_SOURCE_ADDRESS and priority == DEFAULT_IMU_PRIORITY:
        return DEFAULT_CODEC
    return Codec(build_table(imu_source_address=source_address, imu_priority=priority))


class ImuNode:
    """Samples the vehicle, emulates the sensor, queues ACC / ARI frames in an :class:`Outbox`."""

    def __init__(self, outbox: Outbox, motion_at: Callable[[float], PlanarMotion],
                 model_params: ObjectParams, *, imu_params: ImuModelParams | None = None,
                 rng: np.random.Generator | None = None,
                 lever_arm_m: tuple[float, float] = (0.0, 0.0), codec: Codec | None = None,
                 t0: float = 0.0, axes: str = DEFAULT_IMU_AXES,
                 mount_tilt_rad=(0.0, 0.0, 0.0), source_address: int = DEFAULT_IMU_SOURCE_ADDRESS,
                 priority: int = DEFAULT_IMU_PRIORITY,
                 reading_at: Callable[[float], tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        self.outbox = outbox
        self.motion_at = motion_at
        self.reading_at = reading_at
        self.object_params = model_params
        self.model = ImuModel(imu_params, rng)
        self.params = self.model.params
        self.lever_arm_m = np.asarray(lever_arm_m, dtype=float)
        self._lever_arm = tuple(self.lever_arm_m.reshape(-1)[-2:].tolist())   # the planar (y, z)
        self._g = float(model_params.g)
        self.codec = codec if codec is not None else imu_codec(source_address, priority)
        self.r_mount = mount_rotation(axes, mount_tilt_rad)
        self._r_vehicle_to_signal = self.r_mount.T.copy()
        self._k_next = self.model.first_index_at_or_after(t0)
        latency = self.params.latency_s
        if latency > 0.125:
            raise ValueError(f"IMU latency {latency} s exceeds what the J1939 frame can state (0.125 s)")
        self._latency_signal = round(latency / 0.0005) * 0.0005
        self.samples: list[ImuSample] = []
        self.frames_sent = 0
        self.samples_dropped = 0

    @property
    def next_publish_s(self) -> float:
        """Publish time of the next sample [s]."""
        return self.model.sample_time(self._k_next) + self.params.latency_s

    def ideal_reading(self, t: float) -> tuple[np.ndarray, float]:
        """(f_vehicle (f_y, f_z) [m/s^2] at the lever arm, pitch rate [rad/s]) at HIL time t."""
        motion = self.motion_at(t)
        q, qd, qdd = (np.asarray(a, dtype=float).reshape(3).tolist()
                      for a in (motion.q, motion.qd, motion.qdd))
        r_y, r_z = self._lever_arm
        # the scalar twin of specific_force_vehicle (one instant; tested bit for bit against it)
        f_y, f_z = specific_force_vehicle_scalar(q[2], qd[2], qdd[2], qdd[0], qdd[1], r_y, r_z,
                                                 self._g)
        return np.array([f_y, f_z]), qd[2]

    def ideal_signal_reading(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(f (3,) [m/s^2], omega (3,) [rad/s]) along the IMU's signal axes at HIL time t."""
        r = self._r_vehicle_to_signal
        if self.reading_at is not None:
            f3, w3 = self.reading_at(t)
            return r @ f3, r @ w3
        f2, omega = self.ideal_reading(t)
        return r @ np.array([0.0, f2[0], f2[1]]), r @ np.array([omega, 0.0, 0.0])

    def advance(self, t: float) -> None:
        """Take every sample whose publish time is <= t and queue its frames."""
        latency = self.params.latency_s
        model = self.model
        while True:
            t_sample = model.sample_time(self._k_next)
            if t_sample + latency > t + 1e-12:
                return
            self._k_next += 1
            f_sig, w_sig = self.ideal_signal_reading(t_sample)
            sample = model.sample_3d(t_sample, f_sig, w_sig)
            self.samples.append(sample)
            if not sample.available:
                self.samples_dropped += 1
                continue
            self._queue(sample)

    def _queue(self, s: ImuSample) -> None:
        lat = self._latency_signal
        # the readings, then the fixed part (figures of merit, latency)
        acc = dict(zip(ACC_SIGNALS, s.f_measured_3d.tolist()))
        acc.update({name + "_fom": _FOM_OK for name in ACC_SIGNALS})
        acc["measurement_latency"] = lat
        ari = dict(zip(ARI_SIGNALS, s.omega_measured_3d.tolist()))
        ari.update({name + "_fom": _FOM_OK for name in ARI_SIGNALS})
        ari["measurement_latency"] = lat
        self.outbox.put(s.t_publish, self.codec.encode("ACC", acc))
        self.outbox.put(s.t_publish, self.codec.encode("ARI", ari))
        self.frames_sent += 2
