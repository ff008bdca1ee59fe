"""Clocks the firmware loop runs on.

All times are seconds on a monotonic time base (not wall-clock time of day). The loop only ever
asks two things: what time is it (`now`) and wait until a deadline (`sleep_until`). Tests and
`aac simulate` use `SimulatedClock`, where waiting is instantaneous, so no test ever depends on
the scheduling jitter of the machine (docs/CONTRACTS.md, machines here).
"""
from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "MonotonicClock", "SimulatedClock"]


@runtime_checkable
class Clock(Protocol):
    """A monotonic time source with an absolute-deadline sleep."""

    def now(self) -> float:
        """Current time [s], monotonic non-decreasing."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once `now() >= t`; return at once if `t` has already passed."""
        ...


def _require_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number of seconds, got {value!r}")
    return value


class MonotonicClock:
    """The machine's monotonic clock (`time.monotonic`).

    `sleep_until` sleeps with `time.sleep` until `spin_s` before the deadline and then polls
    (busy-waits) the remainder. Jitter: with `spin_s=0` the wake-up lateness is the OS timer
    slack plus scheduling delay — typically 0.05-0.2 ms on an idle Linux box, but on the shared
    2-core machines here tens of ms at p99 (docs/CONTRACTS.md). A spin of ~0.3 ms removes the
    timer slack at the cost of CPU; it cannot remove preemption. Lateness is therefore measured
    and reported by the loop, never asserted. An overrun deadline (t in the past) returns
    immediately; this is not an error on a real clock.
    """

    def __init__(self, spin_s: float = 0.0) -> None:
        spin_s = _require_finite("spin_s", spin_s)
        if spin_s < 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self._spin_s = spin_s

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        t = _require_finite("t", t)
        while True:
            remaining = t - time.monotonic()
            if remaining <= 0.0:
                return
            if remaining > self._spin_s:
                time.sleep(remaining - self._spin_s)
            # else: busy-wait the last spin_s


class SimulatedClock:
    """A clock that only moves when told to; `sleep_until` jumps to the deadline instantly.

    Time never goes backwards: `sleep_until(t)` with `t < now()` and `advance(dt)` with
    `dt < 0` raise ValueError (on a simulated clock a past deadline means a logic error in the
    caller, since no compute time elapses). `sleep_until(now())` is a no-op.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._t = _require_finite("start", start)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        t = _require_finite("t", t)
        if t < self._t:
            raise ValueError(
                f"SimulatedClock cannot go backwards: sleep_until({t!r}) while now() = {self._t!r}"
            )
        self._t = t

    def advance(self, dt: float) -> None:
        """Move time forward by `dt` [s] (dt >= 0)."""
        dt = _require_finite("dt", dt)
        if dt < 0.0:
            raise ValueError(f"SimulatedClock cannot go backwards: advance({dt!r})")
        self._t += dt


class ZeroedMonotonicClock:
    """A :class:`MonotonicClock` whose time reads 0 when it is built (HIL time and bus stamps then
    start at 0, as on the simulated clock)."""

    def __init__(self, spin_s: float = 0.0) -> None:
        self._clock = MonotonicClock(spin_s)
        self._t0 = self._clock.now()

    def now(self) -> float:
        return self._clock.now() - self._t0

    def sleep_until(self, t: float) -> None:
        self._clock.sleep_until(t + self._t0)
