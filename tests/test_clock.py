import math
import time

import pytest

from hal.clock import Clock, MonotonicClock, SimulatedClock


def test_simulated_clock_starts_and_jumps():
    clock = SimulatedClock(start=2.5)
    assert clock.now() == 2.5
    clock.sleep_until(3.0)
    assert clock.now() == 3.0
    clock.sleep_until(3.0)  # same deadline: no-op
    assert clock.now() == 3.0
    clock.advance(0.25)
    assert clock.now() == 3.25
    clock.advance(0.0)
    assert clock.now() == 3.25


def test_simulated_clock_default_start_is_zero():
    assert SimulatedClock().now() == 0.0


def test_simulated_clock_never_goes_backwards():
    clock = SimulatedClock(start=1.0)
    with pytest.raises(ValueError, match="backwards"):
        clock.sleep_until(0.5)
    with pytest.raises(ValueError, match="backwards"):
        clock.advance(-1e-9)
    assert clock.now() == 1.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_simulated_clock_rejects_non_finite(bad):
    with pytest.raises(ValueError, match="finite"):
        SimulatedClock(start=bad)
    clock = SimulatedClock()
    with pytest.raises(ValueError, match="finite"):
        clock.sleep_until(bad)
    with pytest.raises(ValueError, match="finite"):
        clock.advance(bad)


def test_simulated_fixed_rate_loop_has_no_drift():
    clock = SimulatedClock()
    period = 0.005
    for k in range(1, 2001):
        clock.sleep_until(k * period)
    assert clock.now() == pytest.approx(10.0, abs=1e-12)


def test_both_clocks_satisfy_protocol():
    assert isinstance(SimulatedClock(), Clock)
    assert isinstance(MonotonicClock(), Clock)


def test_monotonic_clock_is_monotonic_and_sleeps_at_least_until_deadline():
    clock = MonotonicClock(spin_s=0.0002)
    t0 = clock.now()
    deadline = t0 + 0.002
    clock.sleep_until(deadline)
    # Only the lower bound is asserted; lateness (jitter) is not (docs/CONTRACTS.md).
    assert clock.now() >= deadline
    assert clock.now() >= t0
    assert abs(clock.now() - time.monotonic()) < 1.0


def test_monotonic_clock_past_deadline_returns_immediately():
    clock = MonotonicClock()
    clock.sleep_until(clock.now() - 1.0)  # must not raise or block


def test_monotonic_clock_rejects_bad_arguments():
    with pytest.raises(ValueError, match="spin_s"):
        MonotonicClock(spin_s=-1.0)
    with pytest.raises(ValueError, match="finite"):
        MonotonicClock().sleep_until(math.nan)
