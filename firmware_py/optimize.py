"""Bounded scalar minimisation with a hard iteration cap (Brent: golden section + parabolic steps).

The online planners call this inside the fixed-rate loop, so the cost per call is bounded by
``max_iter`` evaluations of the objective (plus the three of the start). Pure Python: no allocation,
no scipy call overhead (scipy's ``fminbound`` is the same algorithm; the tests compare the two).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

__all__ = ["BrentResult", "brent_bounded"]

_GOLDEN = 0.5 * (3.0 - math.sqrt(5.0))


class BrentResult(NamedTuple):
    x: float
    fx: float
    evaluations: int
    converged: bool


def brent_bounded(f: Callable[[float], float], lo: float, hi: float, xtol: float = 1e-4,
                  max_iter: int = 20) -> BrentResult:
    """Minimise ``f`` on ``[lo, hi]``; at most ``max_iter`` evaluations after the first.

    Returns the best point seen; ``converged`` is False when the cap stopped it before ``xtol``.
    Raises ValueError for an empty or non-finite interval.
    """
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        raise ValueError(f"bad search interval [{lo!r}, {hi!r}]")
    if hi - lo <= xtol:
        x = 0.5 * (lo + hi)
        return BrentResult(x, f(x), 1, True)
    a, b = lo, hi
    x = w = v = a + _GOLDEN * (b - a)
    fx = fw = fv = f(x)
    d = e = 0.0
    evaluations = 1
    converged = False
    while evaluations <= max_iter:
        m = 0.5 * (a + b)
        tol1 = 1e-10 * abs(x) + xtol / 3.0
        tol2 = 2.0 * tol1
        if abs(x - m) <= tol2 - 0.5 * (b - a):
            converged = True
            break
        use_golden = True
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            if abs(p) < abs(0.5 * q * e) and q * (a - x) < p < q * (b - x):
                e, d = d, p / q
                u = x + d
                if (u - a) < tol2 or (b - u) < tol2:
                    d = tol1 if m >= x else -tol1
                use_golden = False
        if use_golden:
            e = (b - x) if x < m else (a - x)
            d = _GOLDEN * e
        u = x + (d if abs(d) >= tol1 else (tol1 if d > 0 else -tol1))
        fu = f(u)
        evaluations += 1
        if fu <= fx:
            if u < x:
                b = x
            else:
                a = x
            v, fv, w, fw, x, fx = w, fw, x, fx, u, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return BrentResult(x, fx, evaluations, converged)
