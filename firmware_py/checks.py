"""The input check the firmware's parameter classes share (pure, no I/O)."""
from __future__ import annotations

import math


def is_finite_real(value) -> bool:
    """True for an int or float that is finite; False for a bool (a TOML ``true`` is no number),
    nan, inf, None, a string or anything else."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
