"""The firmware's lifecycle (after ros2_control's managed nodes) and the leg-space safe stop.

States (:class:`bus.messages.FirmwareState`, reported in FW_STATUS):

    UNCONFIGURED --configure--> CONFIGURED --activate--> ACTIVE
         ^                        |   ^                    |
         +------cleanup-----------+   +----deactivate------+
    any state but FINALIZED --error--> FAULT --recover--> CONFIGURED
    any state --shutdown--> FINALIZED (terminal)

- CONFIGURED: sensors are read (IMU, drive feedback), no motion commands;
- ACTIVE: commands flow;
- FAULT: safe: every leg decelerates within its jerk limit, then holds or ramps to neutral.

:class:`Lifecycle` validates every transition (an invalid one raises
:class:`LifecycleError`) and keeps a short history. :class:`LegSafeStop` is the pure
motion of the FAULT state: brake every leg to rest with the setpoint generator's jerk-limited
brake, then hold there or ramp to the neutral leg lengths with gentler limits.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from bus.messages import FirmwareState

from .trajectory import LegLimits, LegSetpoint, SetpointGenerator

__all__ = ["FirmwareState", "LifecycleError", "Lifecycle", "LegSafeStop", "ALLOWED_TRANSITIONS"]

S = FirmwareState

ALLOWED_TRANSITIONS: dict[FirmwareState, frozenset[FirmwareState]] = {
    S.UNCONFIGURED: frozenset({S.CONFIGURED, S.FAULT, S.FINALIZED}),
    S.CONFIGURED: frozenset({S.ACTIVE, S.UNCONFIGURED, S.FAULT, S.FINALIZED}),
    S.ACTIVE: frozenset({S.CONFIGURED, S.FAULT, S.FINALIZED}),
    S.FAULT: frozenset({S.CONFIGURED, S.UNCONFIGURED, S.FINALIZED}),
    S.FINALIZED: frozenset(),
}


class LifecycleError(RuntimeError):
    """A transition that the lifecycle does not allow from the current state."""


class Lifecycle:
    """The current state and its validated transitions."""

    def __init__(self, history_length: int = 32) -> None:
        self._state = S.UNCONFIGURED
        self.history: deque[tuple[float, FirmwareState, FirmwareState, str]] = \
            deque(maxlen=history_length)

    @property
    def state(self) -> FirmwareState:
        return self._state

    def can(self, target: FirmwareState) -> bool:
        return target in ALLOWED_TRANSITIONS[self._state]

    def transition(self, target: FirmwareState, t_s: float = math.nan, reason: str = "") -> None:
        """Move to ``target``; LifecycleError when not allowed from the current state."""
        target = FirmwareState(target)
        if target not in ALLOWED_TRANSITIONS[self._state]:
            raise LifecycleError(f"transition {self._state.name} -> {target.name} is not allowed"
                                 + (f" ({reason})" if reason else ""))
        self.history.append((t_s, self._state, target, reason))
        self._state = target


class LegSafeStop:
    """Brake every leg to rest within the jerk limit, then hold or ramp to neutral.

    ``generator`` is the firmware's setpoint generator (its state is the legs' current
    setpoint); ``ramp_limits`` are the gentler limits of the ramp to neutral.
    ``phase`` is "braking", then "holding" or "ramping", then "done" (at neutral, at rest).
    """

    def __init__(self, generator: SetpointGenerator, neutral_lengths_m, safe_state: str = "neutral",
                 ramp_limits: LegLimits | None = None, rest_tolerance_m_s: float = 1e-6) -> None:
        if safe_state not in ("neutral", "hold"):
            raise ValueError(f"safe_state must be 'neutral' or 'hold', got {safe_state!r}")
        self.generator = generator
        self.neutral = np.array(neutral_lengths_m, dtype=float)
        self.safe_state = safe_state
        lim = generator.limits
        self.ramp_limits = ramp_limits or LegLimits(
            v_max_m_s=lim.v_max_m_s * 0.1, a_max_m_s2=lim.a_max_m_s2 * 0.1,
            j_max_m_s3=lim.j_max_m_s3 * 0.1, length_min_m=lim.length_min_m,
            length_max_m=lim.length_max_m)
        self._ramp = SetpointGenerator(self.ramp_limits, generator.dt_s, generator.n_legs)
        self.rest_tolerance = rest_tolerance_m_s
        self.phase = "braking"
        self._hold: np.ndarray | None = None

    def start(self) -> None:
        self.phase = "braking"
        self._hold = None

    def _at_rest(self, sp: LegSetpoint) -> bool:
        tol = self.rest_tolerance
        return bool(np.all(np.abs(sp.velocity) <= tol) and np.all(np.abs(sp.acceleration) <= 1e3 * tol))

    def step(self) -> LegSetpoint:
        """The setpoint of this cycle."""
        gen = self.generator
        if self.phase == "braking":
            sp = gen.brake_step()
            if self._at_rest(sp):
                self._hold = sp.position.copy()
                if self.safe_state == "hold":
                    self.phase = "holding"
                else:
                    self.phase = "ramping"
                    self._ramp.reset(sp.position)
            return sp
        if self.phase == "holding":
            return gen.ramp_to(self._hold)
        if self.phase == "ramping":
            sp = self._ramp.ramp_to(self.neutral)
            gen.reset(sp.position, sp.velocity, sp.acceleration)  # keep the main state in step
            if self._at_rest(sp) and np.allclose(sp.position, self.neutral, atol=1e-7, rtol=0.0):
                self.phase = "done"
            return sp
        return gen.ramp_to(self.neutral)
