"""Six emulated CiA 402 drives on the bus (CANopen node ids 1..6 by default).

Each node behaves like a linear-actuator drive in cyclic synchronous position mode (CSP):

- NMT: boots into pre-operational (a boot-up heartbeat 0x00 at power-on), ``start`` ->
  operational, ``enter pre-operational`` / ``stop`` / ``reset node`` as CiA 301 says. PDOs are
  only processed and sent while operational.
- Heartbeat every ``heartbeat_period_s`` (state byte: 0x05 operational, 0x7F pre-operational,
  0x04 stopped).
- CiA 402 power state machine driven by the controlword of RPDO1 (switch-on disabled -> ready to
  switch on (0x06) -> switched on (0x07) -> operation enabled (0x0F); quick stop 0x02; disable
  voltage 0x00; fault reset on the rising edge of bit 7).
- RPDO1's target position is latched at the next SYNC into the :class:`DriveModel` (CSP: the
  drive reaches it by linear interpolation within one SYNC period). Outside "operation enabled"
  the drive holds the position it has (a brake / position hold).
- TPDO1 (actual position + statusword) is sent after each SYNC, sampled at the SYNC.
- Statusword bit 13 (following error) from the model's following error; bit 11 (internal limit
  active) when the last latched target lay outside the stroke and was saturated (as a real drive's
  software position limits do). Saturated targets are also counted per node.
- On-demand faults (:meth:`DriveBank.inject_fault`): ``"fault"`` (FAULT state, statusword 0x08
  pattern, an EMCY frame), ``"heartbeat_loss"`` (the node stops sending heartbeats; PDOs still
  flow), ``"silent"`` (the node stops sending anything), ``"stuck"`` (the actuator seizes: the
  actual position freezes while the demand moves on, so the following-error bit rises).

The emulator never reads a clock: the harness calls :meth:`DriveBank.advance` with the time and
hands it the frames the firmware sent (:meth:`DriveBank.handle`); frames to send go to an
:class:`Outbox` with their due time, and the harness sends them in time order, each stamped with
its due time.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Iterable

import can
import numpy as np

from bus.codec import DEFAULT_CODEC, Codec
from bus.messages import (DEFAULT_DRIVE_NODES, Controlword, DriveState, NmtCommand, NmtState,
                          StatuswordBit, statusword_for_state)
from hil.drive_model import DriveModel, DriveModelParams

__all__ = ["Outbox", "DriveNodeParams", "DriveNodeState", "DriveBank", "FAULT_KINDS",
           "EMCY_GENERIC_ERROR", "EMCY_ERROR_RESET"]

FAULT_KINDS = ("fault", "heartbeat_loss", "silent", "stuck")
EMCY_GENERIC_ERROR = 0x1000
EMCY_ERROR_RESET = 0x0000
_ERROR_REGISTER_GENERIC = 0x01


class Outbox:
    """Frames waiting for their send time; popped in (time, arbitration id, sequence) order, so
    frames due at the same instant leave in CAN arbitration order (lower id first)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, int, can.Message]] = []
        self._seq = 0

    def put(self, t_due: float, msg: can.Message) -> None:
        msg.timestamp = float(t_due)
        heapq.heappush(self._heap, (float(t_due), msg.arbitration_id, self._seq, msg))
        self._seq += 1

    def pop_due(self, t: float) -> list[can.Message]:
        """Every frame due at or before ``t``, in send order."""
        out = []
        while self._heap and self._heap[0][0] <= t + 1e-12:
            out.append(heapq.heappop(self._heap)[3])
        return out

    def __len__(self) -> int:
        return len(self._heap)


@dataclass(frozen=True)
class DriveNodeParams:
    """Bus behaviour of the emulated drives (the mechanics are :class:`DriveModelParams`).

    heartbeat_period_s: CANopen producer heartbeat time (object 0x1017) [s].
    tpdo_delay_s: TPDO1 leaves this long after the SYNC (plus ``tpdo_stagger_s`` per node index,
        as six drives cannot send at once) [s]; must stay below the control period.
    """

    heartbeat_period_s: float = 0.1
    tpdo_delay_s: float = 0.0002
    tpdo_stagger_s: float = 0.00002

    def validate(self) -> "DriveNodeParams":
        for name in ("heartbeat_period_s", "tpdo_delay_s", "tpdo_stagger_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"DriveNodeParams.{name} must be a finite number >= 0, got {value!r}")
        if self.heartbeat_period_s <= 0:
            raise ValueError("DriveNodeParams.heartbeat_period_s must be > 0")
        return self


@dataclass
class DriveNodeState:
    """Bus-visible state of one node (read by tests and the harness)."""

    node: int
    index: int
    nmt: NmtState = NmtState.PRE_OPERATIONAL
    state: DriveState = DriveState.SWITCH_ON_DISABLED
    controlword: int = 0
    pending_target_m: float | None = None   # from the latest RPDO1, latched at the next SYNC
    latched_target_m: float | None = None   # the target taken at the last SYNC (after saturation)
    target_saturated: bool = False
    faults: set = field(default_factory=set)
    stuck_position_m: float | None = None
    next_heartbeat_s: float = 0.0
    counters: dict = field(default_factory=lambda: {
        "rpdo": 0, "sync": 0, "tpdo": 0, "heartbeat": 0, "emcy": 0, "nmt": 0,
        "saturated_targets": 0, "ignored_pdo": 0, "state_changes": 0})


class DriveBank:
    """The emulated drives: one vectorised :class:`DriveModel` for the legs, one CANopen node each."""

    def __init__(self, outbox: Outbox, initial_lengths_m, *, nodes: Iterable[int] = DEFAULT_DRIVE_NODES,
                 model_params: DriveModelParams | None = None,
                 node_params: DriveNodeParams | None = None, codec: Codec = DEFAULT_CODEC,
                 t0: float = 0.0) -> None:
        self.nodes = tuple(nodes)
        self.outbox = outbox
        self.codec = codec
        self.params = (node_params or DriveNodeParams()).validate()
        self.model = DriveModel(model_params, n_legs=len(self.nodes))
        self.model.reset(np.asarray(initial_lengths_m, dtype=float), t0)
        self.states = {n: DriveNodeState(n, i) for i, n in enumerate(self.nodes)}
        self._t = float(t0)
        self._hold = self.model.position  # target used while a node is not enabled
        self.sync_times: list[float] = []
        for st in self.states.values():  # power-on: boot-up message, then heartbeats
            self._send_heartbeat(st, self._t, NmtState.BOOT_UP)
            st.next_heartbeat_s = self._t + self.params.heartbeat_period_s

    # ------------------------------------------------------------------ outputs
    @property
    def t(self) -> float:
        return self._t

    @property
    def position(self) -> np.ndarray:
        """Actual leg lengths [m] (stuck legs report their seized length)."""
        x = self.model.position
        for st in self.states.values():
            if st.stuck_position_m is not None:
                x[st.index] = st.stuck_position_m
        return x

    @property
    def velocity(self) -> np.ndarray:
        v = self.model.velocity
        for st in self.states.values():
            if st.stuck_position_m is not None:
                v[st.index] = 0.0
        return v

    @property
    def acceleration(self) -> np.ndarray:
        a = self.model.acceleration
        for st in self.states.values():
            if st.stuck_position_m is not None:
                a[st.index] = 0.0
        return a

    def latched_targets(self) -> np.ndarray:
        """The targets taken at the last SYNC [m] (NaN for a node that has none)."""
        return np.array([np.nan if st.latched_target_m is None else st.latched_target_m
                         for st in self.states.values()])

    def statusword(self, node: int) -> int:
        st = self.states[node]
        word = statusword_for_state(st.state)
        if st.state is DriveState.OPERATION_ENABLED:
            demand = self.model.demand_position[st.index]
            if st.stuck_position_m is not None and st.latched_target_m is not None:
                demand = st.latched_target_m  # the model holds the seized leg; the firmware does not
            err = abs(demand - self.position[st.index])
            if err > self.model.params.following_error_limit_m:
                word |= StatuswordBit.FOLLOWING_ERROR
            if st.latched_target_m is not None and abs(st.latched_target_m - self.position[st.index]) < 1e-4:
                word |= StatuswordBit.TARGET_REACHED
        if st.target_saturated:
            word |= StatuswordBit.INTERNAL_LIMIT_ACTIVE
        if st.nmt is NmtState.OPERATIONAL:
            word |= StatuswordBit.REMOTE
        return int(word)

    def counters(self) -> dict:
        return {n: dict(st.counters) for n, st in self.states.items()}

    # -------------------------------------------------------------------- time
    def advance(self, t: float) -> None:
        """Move the mechanics to ``t`` and queue the heartbeats due up to ``t``."""
        if t < self._t:
            raise ValueError(f"DriveBank.advance({t!r}) before {self._t!r}")
        self.model.advance(t)
        self._t = t
        period = self.params.heartbeat_period_s
        for st in self.states.values():
            while st.next_heartbeat_s <= t + 1e-12:
                if st.nmt is not NmtState.BOOT_UP:
                    self._send_heartbeat(st, st.next_heartbeat_s, st.nmt)
                st.next_heartbeat_s += period

    # ----------------------------------------------------------------- frames in
    def handle(self, msg: can.Message, t: float) -> bool:
        """Process one frame the firmware sent at time ``t``; True when it was for the drives."""
        decoded = self.codec.try_decode(msg)
        if not decoded.ok:
            return False
        name = decoded.name
        if name == "NMT":
            self._on_nmt(decoded.values, t)
        elif name == "SYNC":
            self.on_sync(t)
        elif name == "RPDO1" and decoded.node in self.states:
            self._on_rpdo(self.states[decoded.node], decoded.values, t)
        else:
            return False
        return True

    def _on_nmt(self, values: dict, t: float) -> None:
        command, target = values["command"], values["target_node"]
        for st in self.states.values():
            if target not in (0, st.node):
                continue
            st.counters["nmt"] += 1
            if command == NmtCommand.START:
                st.nmt = NmtState.OPERATIONAL
            elif command == NmtCommand.STOP:
                st.nmt = NmtState.STOPPED
            elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
                st.nmt = NmtState.PRE_OPERATIONAL
            elif command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
                if command == NmtCommand.RESET_NODE:
                    self._set_state(st, DriveState.SWITCH_ON_DISABLED)
                    st.faults.discard("fault")
                    st.controlword = 0
                    st.pending_target_m = None
                st.nmt = NmtState.PRE_OPERATIONAL
                self._send_heartbeat(st, t, NmtState.BOOT_UP)
                st.next_heartbeat_s = t + self.params.heartbeat_period_s

    def _set_state(self, st: DriveNodeState, state: DriveState) -> None:
        if state is not st.state:
            st.counters["state_changes"] += 1
            if state is DriveState.OPERATION_ENABLED or st.state is DriveState.OPERATION_ENABLED:
                # entering or leaving: start from / hold where the leg is
                self._hold[st.index] = self.position[st.index]
            st.state = state

    def _on_rpdo(self, st: DriveNodeState, values: dict, t: float) -> None:
        if st.nmt is not NmtState.OPERATIONAL or "silent" in st.faults:
            st.counters["ignored_pdo"] += 1
            return
        st.counters["rpdo"] += 1
        cw = int(values["controlword"])
        previous = st.controlword
        st.controlword = cw
        self._apply_controlword(st, cw, previous)
        st.pending_target_m = float(values["target_position"])

    def _apply_controlword(self, st: DriveNodeState, cw: int, previous: int) -> None:
        s = st.state
        if s is DriveState.FAULT:
            if cw & Controlword.FAULT_RESET and not previous & Controlword.FAULT_RESET \
                    and "fault" not in st.faults:
                self._set_state(st, DriveState.SWITCH_ON_DISABLED)
                self._send_emcy(st, self._t, EMCY_ERROR_RESET, 0)
            return
        if cw & Controlword.FAULT_RESET:
            return  # bit 7 outside FAULT: no transition
        if cw & 0x02 == 0:  # disable voltage (bit 1 clear)
            self._set_state(st, DriveState.SWITCH_ON_DISABLED)
            return
        if cw & 0x06 == 0x02:  # quick stop (bit 2 clear, bit 1 set)
            if s is DriveState.OPERATION_ENABLED:
                self._set_state(st, DriveState.QUICK_STOP_ACTIVE)
            elif s in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                self._set_state(st, DriveState.SWITCH_ON_DISABLED)
            return
        if cw & 0x87 == 0x06:  # shutdown
            if s in (DriveState.SWITCH_ON_DISABLED, DriveState.SWITCHED_ON,
                     DriveState.OPERATION_ENABLED):
                self._set_state(st, DriveState.READY_TO_SWITCH_ON)
            return
        if cw & 0x8F == 0x07:  # switch on / disable operation
            if s in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
                self._set_state(st, DriveState.SWITCHED_ON)
            return
        if cw & 0x8F == 0x0F:  # enable operation (one step per frame from ready to switch on)
            if s is DriveState.READY_TO_SWITCH_ON:
                self._set_state(st, DriveState.SWITCHED_ON)
            elif s in (DriveState.SWITCHED_ON, DriveState.QUICK_STOP_ACTIVE):
                self._set_state(st, DriveState.OPERATION_ENABLED)

    def on_sync(self, t: float) -> None:
        """SYNC at ``t``: latch the pending targets into the model, queue TPDO1s."""
        if self.sync_times and t < self.sync_times[-1]:
            raise ValueError(f"SYNC at {t!r} before the previous one at {self.sync_times[-1]!r}")
        self.advance(t)
        self.sync_times.append(t)
        p = self.model.params
        targets = self._hold.copy()
        position = self.position
        for st in self.states.values():
            if st.nmt is not NmtState.OPERATIONAL or "silent" in st.faults:
                continue
            st.counters["sync"] += 1
            if st.state is DriveState.OPERATION_ENABLED and st.pending_target_m is not None:
                raw = st.pending_target_m
                clamped = min(max(raw, p.length_min_m), p.length_max_m)
                st.target_saturated = clamped != raw
                if st.target_saturated:
                    st.counters["saturated_targets"] += 1
                st.latched_target_m = clamped
                targets[st.index] = clamped
            elif st.state is DriveState.QUICK_STOP_ACTIVE:
                targets[st.index] = self._hold[st.index]
            if st.stuck_position_m is not None:
                targets[st.index] = st.stuck_position_m
        self.model.set_target(t, targets)
        for st in self.states.values():
            if st.nmt is not NmtState.OPERATIONAL or "silent" in st.faults:
                continue
            due = t + self.params.tpdo_delay_s + self.params.tpdo_stagger_s * st.index
            msg = self.codec.encode("TPDO1", {"actual_position": round(float(position[st.index]), 6),
                                              "statusword": self.statusword(st.node)}, node=st.node)
            self.outbox.put(due, msg)
            st.counters["tpdo"] += 1

    # ------------------------------------------------------------------- faults
    def inject_fault(self, node: int, kind: str, t: float | None = None,
                     persistent: bool = False) -> None:
        """Make ``node`` fail now (``t``: the EMCY's stamp): see the module doc for the kinds.

        A ``"fault"`` is cleared by the firmware's fault reset unless ``persistent`` (then it
        needs :meth:`clear_fault` first, like a fault whose cause is still present).
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown drive fault {kind!r}: one of {', '.join(FAULT_KINDS)}")
        st = self.states[node]
        t = self._t if t is None else float(t)
        if kind != "fault" or persistent:
            st.faults.add(kind)
        if kind == "fault":
            self._set_state(st, DriveState.FAULT)
            self._send_emcy(st, t, EMCY_GENERIC_ERROR, _ERROR_REGISTER_GENERIC)
        elif kind == "stuck":
            st.stuck_position_m = float(self.position[st.index])

    def clear_fault(self, node: int, kind: str) -> None:
        """End a fault condition (a "fault" still needs the firmware's fault reset)."""
        st = self.states[node]
        st.faults.discard(kind)
        if kind == "stuck":
            st.stuck_position_m = None  # the model held the leg at its seized length meanwhile

    def _send_heartbeat(self, st: DriveNodeState, t: float, state: NmtState) -> None:
        if "heartbeat_loss" in st.faults or "silent" in st.faults:
            return
        self.outbox.put(t, self.codec.encode("HEARTBEAT", {"state": int(state)}, node=st.node))
        st.counters["heartbeat"] += 1

    def _send_emcy(self, st: DriveNodeState, t: float, code: int, register: int) -> None:
        if "silent" in st.faults:
            return
        self.outbox.put(t, self.codec.encode("EMCY", {"error_code": code, "error_register": register,
                                                      "manufacturer_specific": 0}, node=st.node))
        st.counters["emcy"] += 1
