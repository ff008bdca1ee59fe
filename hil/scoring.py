"""Scoring a run by the forces on the object (DESIGN.md section 6: summary.json ``metrics``)."""
from __future__ import annotations

import math

import numpy as np

from firmware_py.model import ContactForces, ObjectParams

__all__ = ["score"]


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
