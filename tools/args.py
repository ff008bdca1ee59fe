"""Small helpers shared by the ``aac`` subcommands' argument handling."""
from __future__ import annotations

import math

__all__ = ["bad_seconds_option"]


def bad_seconds_option(args, names) -> str | None:
    """The error message for the first of ``names`` (argparse dests) that is set but is not a
    number of seconds > 0, else None."""
    for name in names:
        value = getattr(args, name, None)
        if value is not None and not (math.isfinite(value) and value > 0):
            return f"--{name.replace('_', '-')} must be a number of seconds > 0, got {value!r}"
    return None
