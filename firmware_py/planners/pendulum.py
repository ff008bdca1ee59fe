"""The Pendulum Algorithm (paper section 4.2, Fig. 6): translation from a virtual pendulum.

A virtual pendulum of length l hangs from a pivot that moves with the vehicle; the pivot is driven by
the vehicle's low- and mid-frequency specific force (gravity included, so a slope deflects it too).
A free pendulum's bob feels force only along its rod, so the bob's motion relative to its rest
position, l (sin beta, 1 - cos beta), is the platform's translation (y2, z2): at an onset of
acceleration the bob first stays behind (counter-acceleration), then swings out and holds the
deflection of the sustained acceleration.

Rod dynamics in the vehicle frame (beta measured like theta, from the vehicle's -z axis), with
(f_y, f_z) the specific force at the pivot (carried up from the base centre by the lever arm):

    l beta'' = -(f_y cos beta + f_z sin beta) - l alpha1 - 2 zeta w_p l beta',  w_p = sqrt(g / l)

The platform follows the bob with a PD law around the bob's own acceleration (so that limiter
clamping does not accumulate). The stroke needed for a sustained specific force at angle beta is
l |sin beta|: the default l = 0.06 m keeps the 22 deg of a 4 m/s^2 acceleration within 2.3 cm,
leaving room for the 3DOF-FMPA's turn about the object (dz sin theta2). The drive low-pass at
20 Hz only removes what no actuator follows; a 3 Hz drive filter's lag (about 75 ms) made the
3DOF-FMPA's horizontal peak worse (0.044 vs 0.037 measured) while a lower corner for the band split
is kept in the 3DOF-FMPA's own mid-band channels.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..filters import lowpass2
from ..model import ObjectParams, PlanarMotion
from .base import Planner, VehicleInput

__all__ = ["PendulumParams", "VirtualPendulum", "PendulumPlanner"]


@dataclass(frozen=True)
class PendulumParams:
    """Attributes: length_m (rod), damping (zeta of the swing), drive_hz (low-pass of the input
    that drives the pivot: low + mid band), tracking_hz (PD that keeps the platform on the bob)."""

    length_m: float = 0.06
    damping: float = 0.7
    drive_hz: float = 20.0
    tracking_hz: float = 6.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.pendulum.{name} must be a positive number, got {value!r}")


class VirtualPendulum:
    """The rod's state and the bob's displacement with its derivatives (pure, per step)."""

    def __init__(self, params: PendulumParams, g: float):
        self.p = params
        self.omega_p = math.sqrt(g / params.length_m)
        self.beta = 0.0
        self.beta_d = 0.0
        self.beta_dd = 0.0

    def reset(self, beta: float = 0.0) -> None:
        self.beta, self.beta_d, self.beta_dd = beta, 0.0, 0.0

    def step(self, f_y: float, f_z: float, alpha1: float, dt: float) -> None:
        """Advance by dt under the pivot's specific force (f_y, f_z) and the vehicle's alpha1."""
        p = self.p
        # Semi-implicit (symplectic) Euler: stable for the undamped swing at any dt << 1 / w_p.
        self.beta_dd = (-(f_y * math.cos(self.beta) + f_z * math.sin(self.beta)) / p.length_m
                        - alpha1 - 2.0 * p.damping * self.omega_p * self.beta_d)
        self.beta_d += self.beta_dd * dt
        self.beta += self.beta_d * dt

    def bob(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bob displacement from rest (y, z) [m], its velocity and acceleration, vehicle frame."""
        return tuple(np.array(pair) for pair in self.bob_floats())

    def bob_floats(self) -> tuple[tuple[float, float], ...]:
        """:meth:`bob` as ((y, z), (y', z'), (y'', z'')) plain floats (the control loop's form)."""
        l, b, bd, bdd = self.p.length_m, self.beta, self.beta_d, self.beta_dd
        c, s = math.cos(b), math.sin(b)
        return ((l * s, l * (1.0 - c)), (l * c * bd, l * s * bd),
                (l * (c * bdd - s * bd * bd), l * (s * bdd + c * bd * bd)))


class PendulumPlanner(Planner):
    """Translation only (y2, z2) from the virtual pendulum; the tray does not tilt."""

    name = "pendulum"
    translates = True

    def __init__(self, params: PendulumParams = PendulumParams(), model: ObjectParams = ObjectParams()):
        self.params = params
        self.model = model

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        fs = 1.0 / dt_s
        corner = min(self.params.drive_hz, 0.45 * fs)
        self.drive = [lowpass2(corner, fs) for _ in range(3)]
        self.pendulum = VirtualPendulum(self.params, self.model.g)
        self._first = True

    def drive_pendulum(self, u: VehicleInput) -> None:
        # The pivot hangs l above the object's centre of mass: carry the specific force there
        # (lever arm r = (0, h), f_pivot = f_base + alpha1 J r - omega1^2 r).
        h = self.model.h0 + self.model.dz + self.params.length_m
        w1, a1 = float(u.omega1_rad_s), float(u.alpha1_rad_s2)
        x = (float(u.f_vehicle[0]) - a1 * h, float(u.f_vehicle[1]) - w1 * w1 * h, a1)
        if self._first:
            for filt, x0 in zip(self.drive, x):
                filt.reset(x0)
            self.pendulum.reset(-math.atan2(x[0], x[1]))
            self._first = False
        f_y, f_z, alpha1 = (filt(v) for filt, v in zip(self.drive, x))
        self.pendulum.step(f_y, f_z, alpha1, self.dt_s)

    def translation_command(self, state: PlanarMotion, extra_acc=(0.0, 0.0), extra_pos=(0.0, 0.0),
                            extra_vel=(0.0, 0.0)) -> np.ndarray:
        """(y2'', z2'') that keeps the platform on the bob's path (plus any extra reference)."""
        pos, vel, acc = self.pendulum.bob_floats()
        w = 2.0 * math.pi * self.params.tracking_hz
        k_p, k_d = w * w, 2.0 * w
        q, qd = np.asarray(state.q, dtype=float).tolist(), np.asarray(state.qd, dtype=float).tolist()
        # per axis in plain floats: the operations (and bits) of the two-element array form
        return np.array([acc[i] + float(extra_acc[i]) + k_p * (pos[i] + float(extra_pos[i]) - q[i])
                         + k_d * (vel[i] + float(extra_vel[i]) - qd[i]) for i in (0, 1)])

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        self.drive_pendulum(u)
        a = self.translation_command(state)
        return np.array([a[0], a[1], 0.0])
