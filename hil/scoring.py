"""Scoring a run by the forces on the object (docs/CONTRACTS.md: summary.json ``metrics``)."""
from __future__ import annotations

import math

import numpy as np

from firmware_py.model import ContactForces, ObjectParams, PlanarMotion
from firmware_py.model3d import Contact3D, Motion6, Object3DParams, planar_contact

__all__ = ["score", "score3d", "trajectory_columns", "trajectory_columns3d"]


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def score(contact: ContactForces, theta2_rad: np.ndarray, p: ObjectParams) -> dict:
    """The run's metrics.

    mu_peak / mu_rms: peak and RMS of the required friction (``None`` if the object lifted off, where
    mu is infinite); f_n_min, n_min_min [m/s^2]; theta2_peak [rad] (largest |theta2|); slid (mu ever
    above mu_s), tipped (n_min ever below 0), lifted (f_n ever <= 0).
    """
    mu = np.asarray(contact.mu, dtype=float)
    finite = np.isfinite(mu)
    lifted = bool(np.any(np.asarray(contact.f_n) <= 0.0))
    mu_peak = float(np.max(mu)) if mu.size else 0.0
    mu_rms = float(np.sqrt(np.mean(mu**2))) if mu.size else 0.0
    return {
        "mu_peak": _finite_or_none(mu_peak),
        "mu_rms": _finite_or_none(mu_rms),
        "mu_peak_finite": float(np.max(mu[finite])) if finite.any() else None,
        "f_n_min": float(np.min(contact.f_n)),
        "n_min_min": float(np.min(contact.n_min)),
        "theta2_peak": float(np.max(np.abs(theta2_rad))) if np.size(theta2_rad) else 0.0,
        "slid": bool(np.any(mu > p.mu_s)),
        "tipped": bool(np.any(np.asarray(contact.n_min) < 0.0)),
        "lifted": lifted,
    }


def trajectory_columns(t_s, vehicle, platform, contact: ContactForces, cost, legs_m) -> dict[str, np.ndarray]:
    """The trajectory.csv columns of a run (docs/CONTRACTS.md), SI units and radians: the
    required ones first, then the six leg lengths and a few extras for plots."""
    v, p, c = vehicle, platform, contact
    cols = {
        "t": t_s, "y1": v.q[:, 0], "z1": v.q[:, 1], "theta1": v.q[:, 2],
        "y2": p.q[:, 0], "z2": p.q[:, 1], "theta2": p.q[:, 2],
        "f_t": c.f_t, "f_n": c.f_n, "m_r": c.m_r, "mu": c.mu, "n_min": c.n_min, "L": cost,
    }
    cols.update({f"leg{i + 1}": legs_m[:, i] for i in range(legs_m.shape[1])})
    cols.update({"theta2_d": p.qd[:, 2], "theta2_dd": p.qdd[:, 2], "ay1": v.qdd[:, 0], "az1": v.qdd[:, 1]})
    return cols


def score3d(contact: Contact3D, platform: Motion6, p: Object3DParams) -> dict:
    """The metrics of a 3-D run: :func:`score` on the planar columns (mu, f_n, n_min in their
    3-D meaning; theta2_peak = the largest |rx2|), plus spin_margin_min, spun (the base's
    friction could not hold the yaw moment) and the peaks of |f_tx| / f_n and |f_ty| / f_n."""
    metrics = score(planar_contact(contact), np.asarray(platform.q)[:, 3], p.planar())
    f_n = np.where(contact.f_n > 0, contact.f_n, np.nan)
    with np.errstate(invalid="ignore"):
        mu_tx, mu_ty = np.abs(contact.f_tx / f_n), np.abs(contact.f_ty / f_n)
    metrics.update({"spin_margin_min": float(np.min(contact.spin_margin)),
                    "spun": bool(np.any(contact.spin_margin < 0.0)),
                    "mu_tx_peak": float(np.nanmax(mu_tx)) if np.isfinite(mu_tx).any() else None,
                    "mu_ty_peak": float(np.nanmax(mu_ty)) if np.isfinite(mu_ty).any() else None})
    return metrics


def trajectory_columns3d(t_s, vehicle: Motion6, platform: Motion6, contact: Contact3D, cost,
                         legs_m) -> dict[str, np.ndarray]:
    """The trajectory.csv columns of a 3-D run: the planar ones (:func:`trajectory_columns`:
    y, z and theta = rx of vehicle and platform; f_t = f_ty, m_r = m_x; mu and n_min in their 3-D
    meaning), then x1, rx1, ry1, rz1, x2, rx2, ry2, rz2, f_tx, f_ty, m_y, m_z, spin_margin, ax1."""
    v, q = vehicle, platform
    planar = [1, 2, 3]
    cols = trajectory_columns(t_s, PlanarMotion(v.q[:, planar], v.qd[:, planar], v.qdd[:, planar]),
                              PlanarMotion(q.q[:, planar], q.qd[:, planar], q.qdd[:, planar]),
                              planar_contact(contact), cost, legs_m)
    cols.update({"x1": v.q[:, 0], "rx1": v.q[:, 3], "ry1": v.q[:, 4], "rz1": v.q[:, 5],
                 "x2": q.q[:, 0], "rx2": q.q[:, 3], "ry2": q.q[:, 4], "rz2": q.q[:, 5],
                 "f_tx": contact.f_tx, "f_ty": contact.f_ty, "m_y": contact.m_y, "m_z": contact.m_z,
                 "spin_margin": contact.spin_margin, "ax1": v.qdd[:, 0]})
    return cols
