"""Seeded floor cases for the planners' do-no-harm checks: rough floor, sill, floor vibration.

Small ad-hoc generators for tuning and for the tests (the campaign's generated families live in
``tools/campaign*``; these are independent and analytic). The vehicle drives at constant speed
``v`` over a floor profile h(s); its two axles ``wheelbase_m`` apart ride on it, so

    z1 = (h(s + L/2) + h(s - L/2)) / 2,   theta1 = atan((h(s + L/2) - h(s - L/2)) / L)

with s = v t (the pitch changes the path speed negligibly and is ignored). Derivatives are
analytic (the profiles are sums of sines or smoothed steps). Pure: no I/O, no clock.

- ``rough``: a random floor, a sum of ``n_waves`` sines with wavelengths log-uniform in
  0.2 .. 3 m, random phases, scaled to ``rms_m``;
- ``sill``: a smoothed step (a raised-cosine ramp of length ``ramp_m``) up ``height_m`` and
  down again ``length_m`` later;
- ``vibration``: the paper's horizontal start with a pitch vibration theta1 = A sin(2 pi f t)
  added (default 9 Hz, above what 3 Hz drives follow).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model import PlanarMotion

__all__ = ["FloorCase", "rough_floor", "sill", "vibration", "make_case"]


@dataclass
class FloorCase:
    """A vehicle trajectory with the interface of ``hil.vehicle.VehicleTrajectory``."""

    name: str
    t_end_s: float
    _sample: object
    _params: dict
    t_start_s: float = 0.0

    def sample(self, t_s) -> PlanarMotion:
        return self._sample(np.asarray(t_s, dtype=float))

    def params(self) -> dict:
        return dict(self._params)

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


def _axles(h, v, wheelbase, t, t0):
    """Vehicle motion from a profile h(s) -> (h, h', h'') over s = v (t - t0) (before t0: rest)."""
    s = v * np.maximum(t - t0, 0.0)
    moving = (t > t0).astype(float)
    half = 0.5 * wheelbase
    hf, hfd, hfdd = h(s + half)
    hr, hrd, hrdd = h(s - half)
    z, zd, zdd = 0.5 * (hf + hr), 0.5 * (hfd + hrd) * v * moving, 0.5 * (hfdd + hrdd) * v * v * moving
    r = (hf - hr) / wheelbase
    rd = (hfd - hrd) / wheelbase * v * moving
    rdd = (hfdd - hrdd) / wheelbase * v * v * moving
    th = np.arctan(r)
    thd = rd / (1.0 + r * r)
    thdd = rdd / (1.0 + r * r) - 2.0 * r * rd * rd / (1.0 + r * r) ** 2
    y = s
    zero = np.zeros_like(t)
    return PlanarMotion(np.stack([y, z, th], -1), np.stack([v * moving, zd, thd], -1),
                        np.stack([zero, zdd, thdd], -1))


def rough_floor(seed: int, v_m_s: float = 1.5, rms_m: float = 0.002, n_waves: int = 12,
                duration_s: float = 8.0, wheelbase_m: float = 0.6, t0_s: float = 0.5) -> FloorCase:
    rng = np.random.default_rng(seed)
    lam = np.exp(rng.uniform(math.log(0.2), math.log(3.0), n_waves))
    k = 2.0 * math.pi / lam
    phase = rng.uniform(0.0, 2.0 * math.pi, n_waves)
    amp = rng.rayleigh(1.0, n_waves) * lam ** 0.5           # rougher at long wavelengths
    amp *= rms_m / math.sqrt(0.5 * np.sum(amp ** 2))

    def h(s):
        arg = k * s[..., None] + phase
        return ((amp * np.sin(arg)).sum(-1) - (amp * np.sin(phase)).sum(),
                (amp * k * np.cos(arg)).sum(-1), -(amp * k * k * np.sin(arg)).sum(-1))

    return FloorCase("rough", duration_s, lambda t: _axles(h, v_m_s, wheelbase_m, t, t0_s),
                     {"seed": seed, "v_m_s": v_m_s, "rms_m": rms_m, "n_waves": n_waves})


def sill(seed: int = 0, v_m_s: float = 0.8, height_m: float = 0.008, ramp_m: float = 0.02,
         length_m: float = 0.3, duration_s: float = 5.0, wheelbase_m: float = 0.6, t0_s: float = 0.5) -> FloorCase:
    """A door sill (``seed`` jitters its height and speed by +-20 %, 0: nominal)."""
    if seed:
        rng = np.random.default_rng(seed)
        height_m *= rng.uniform(0.8, 1.2)
        v_m_s *= rng.uniform(0.8, 1.2)
    s_up = 1.0

    def ramp(x):
        u = np.clip(x / ramp_m, 0.0, 1.0)
        inside = ((x > 0) & (x < ramp_m)).astype(float)
        w = math.pi / ramp_m
        return (0.5 * (1 - np.cos(math.pi * u)), 0.5 * w * np.sin(math.pi * u) * inside,
                0.5 * w * w * np.cos(math.pi * u) * inside)

    def h(s):
        a, ad, add = ramp(s - s_up)
        b, bd, bdd = ramp(s - s_up - length_m)
        return height_m * (a - b), height_m * (ad - bd), height_m * (add - bdd)

    return FloorCase("sill", duration_s, lambda t: _axles(h, v_m_s, wheelbase_m, t, t0_s),
                     {"seed": seed, "v_m_s": v_m_s, "height_m": height_m})


def vibration(seed: int = 0, amplitude_rad: float = 0.004, frequency_hz: float = 9.0,
              duration_s: float = 6.0) -> FloorCase:
    """The horizontal start (4 m/s^2 half-sine from t = 1 s) with a pitch vibration (``seed``
    picks its phase, and jitters amplitude and frequency by +-20 % / +-10 %; 0: nominal)."""
    phase = 0.0
    if seed:
        rng = np.random.default_rng(seed)
        amplitude_rad *= rng.uniform(0.8, 1.2)
        frequency_hz *= rng.uniform(0.9, 1.1)
        phase = rng.uniform(0, 2 * math.pi)
    T, a_peak, t0 = 6.0 * math.pi / 8.0, 4.0, 1.0
    w = 2.0 * math.pi * frequency_hz

    def sample(t):
        tau = np.clip(t - t0, 0.0, T)
        wp = math.pi / T
        during = (t >= t0) & (t <= t0 + T)
        acc = np.where(during, a_peak * np.sin(wp * tau), 0.0)
        vel = a_peak / wp * (1.0 - np.cos(wp * tau))
        pos = a_peak / wp * (tau - np.sin(wp * tau) / wp) + np.where(t > t0 + T, 6.0 * (t - t0 - T), 0.0)
        th = amplitude_rad * np.sin(w * t + phase)
        thd = amplitude_rad * w * np.cos(w * t + phase)
        thdd = -amplitude_rad * w * w * np.sin(w * t + phase)
        zero = np.zeros_like(t)
        return PlanarMotion(np.stack([pos, zero, th], -1), np.stack([vel, zero, thd], -1),
                            np.stack([acc, zero, thdd], -1))

    return FloorCase("vibration", duration_s, sample,
                     {"seed": seed, "amplitude_rad": amplitude_rad, "frequency_hz": frequency_hz})


def make_case(spec: str) -> FloorCase:
    """``rough:SEED``, ``sill:SEED``, ``vibration:SEED`` (SEED an integer)."""
    kind, _, seed = spec.partition(":")
    makers = {"rough": rough_floor, "sill": sill, "vibration": vibration}
    if kind not in makers or not seed.lstrip("-").isdigit():
        raise ValueError(f"floor case {spec!r}: expected rough:SEED, sill:SEED or vibration:SEED")
    return makers[kind](int(seed))
