"""The six leg drives as the firmware sees them: CiA 402 drives in CSP mode over any python-can bus.

Outgoing (:class:`ActuatorArray`): NMT start (:meth:`start`), per cycle one RPDO1 per node
(target position [m] + controlword) followed by one SYNC (:meth:`write`), or a SYNC alone
(:meth:`sync`, to read the drives without commanding them). The controlword of each node
follows the array's mode:

- ``enable()``: step each drive along the CiA 402 handshake from its last statusword
  (switch on disabled -> shutdown 0x06 -> ready to switch on -> switch on 0x07 -> switched on
  -> enable operation 0x0F -> operation enabled; a drive in FAULT gets a fault-reset edge);
- ``disable()``: shutdown 0x06 (power stage off, ready to switch on again);
- ``quick_stop()``: quick stop 0x02.

``disable()`` and ``quick_stop()`` also send one round at once (holding the last targets).

No target outside the stroke is ever sent: with ``stroke_m`` every commanded target is clamped
into [min, max] on the way out, whatever the drives report (counted in ``clamped_targets``); a
drive that has no commanded target yet is held where it reports to be, and gets no RPDO1 at all
while that lies outside the stroke.

Incoming (fed by :class:`hal.dispatch.FrameDispatcher`): TPDO1 (actual position and
statusword after each SYNC), HEARTBEAT (NMT state) and EMCY. Health per node: heartbeat age
(lost beyond the node's time-out, ``heartbeat_timeout_s`` or what :meth:`set_heartbeat_timeout`
derived from the drive's producer time; before the first heartbeat the age counts from
:meth:`start`), feedback age (TPDO1), EMCY latched (error code != 0; cleared by
:meth:`clear_faults`), fault statusword, following-error bit (13); when asked
(``check_target``, in ACTIVE): statusword bit 12 clear in "operation enabled" (CSP: the drive
ignores the target) and the actual position outside ``following_window_m`` of the last target
for longer than ``following_window_timeout_s``.

The firmware's own heartbeat (``FW_HEARTBEAT``, the drives consume it) leaves from
:meth:`produce_heartbeat` every ``firmware_heartbeat_period_s``.

Send failures (``can.CanError``, e.g. a full transmit queue; ``OSError``) are counted in
``send_failures`` and never raise.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import can
import numpy as np

from bus.codec import DEFAULT_CODEC, Codec
from bus.messages import (Controlword, DriveState, NmtCommand, NmtState, StatuswordBit,
                          controlword_toward_operation_enabled, drive_state_from_statusword)

__all__ = ["ActuatorParams", "ActuatorFeedback", "ActuatorArray", "DriveMode", "HealthCode"]


@dataclass(frozen=True)
class ActuatorParams:
    """Timeouts of the drive supervision (SI units)."""

    heartbeat_timeout_s: float = 0.35
    """A drive whose last heartbeat is older than this is lost (3.5 x the 100 ms period)."""
    feedback_timeout_s: float = 0.05
    """A drive whose last TPDO1 is older than this (10 cycles) has lost its feedback."""
    send_timeout_s: float = 0.0
    """Timeout given to ``bus.send`` (0: never block; a full queue is a counted failure)."""
    nmt_broadcast: bool = False
    """NMT start as one broadcast (node 0) instead of one frame per node."""
    following_window_m: float = 0.05
    """|last target - actual| beyond this ... [m]"""
    following_window_timeout_s: float = 0.1
    """... for longer than this is a following-window fault (in ACTIVE) [s]."""
    firmware_heartbeat_period_s: float = 0.1
    """Period of the firmware's own heartbeat [s]."""

    def __post_init__(self) -> None:
        for name in ("heartbeat_timeout_s", "feedback_timeout_s", "following_window_m",
                     "following_window_timeout_s", "firmware_heartbeat_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ActuatorParams.{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.send_timeout_s) and self.send_timeout_s >= 0.0):
            raise ValueError(f"ActuatorParams.send_timeout_s must be >= 0, got {self.send_timeout_s!r}")


class DriveMode:
    """What the controlwords of :meth:`ActuatorArray.write` ask for."""

    IDLE = "idle"            # disable voltage (0x00): the state before enable()
    ENABLE = "enable"        # step toward / stay in operation enabled
    DISABLE = "disable"      # shutdown (0x06)
    QUICK_STOP = "quick_stop"  # quick stop (0x02)
    KEEP = "keep"            # enabled drives stay enabled (0x0F), others shutdown: no new
                             # enables and no fault resets (the FAULT state of the firmware)


class HealthCode:
    """First problem found by :meth:`ActuatorArray.health_code` (0 = healthy)."""

    OK = 0
    FAULT_STATUSWORD = 1
    EMCY = 2
    HEARTBEAT_LOST = 3
    FEEDBACK_LOST = 4
    FOLLOWING_ERROR = 5
    TARGET_IGNORED = 6
    FOLLOWING_WINDOW = 7
    NAMES = {0: "ok", 1: "fault statusword", 2: "emergency", 3: "heartbeat lost",
             4: "feedback lost", 5: "following error",
             6: "target ignored (statusword bit 12 clear in CSP)",
             7: "actual position outside the following window"}


class ActuatorFeedback(NamedTuple):
    """Snapshot of the drives (arrays over the nodes in ``node_ids`` order)."""

    t_s: float
    positions_m: np.ndarray          # actual leg lengths [m] (nan before the first TPDO1)
    statuswords: np.ndarray          # int, last statusword (0 before the first TPDO1)
    states: tuple[DriveState, ...]
    feedback_age_s: np.ndarray       # now - last TPDO1 [s] (inf before the first)
    heartbeat_age_s: np.ndarray      # now - last heartbeat (or start()) [s]
    heartbeat_lost: np.ndarray       # bool
    nmt_states: tuple[int | None, ...]
    emcy: np.ndarray                 # bool, latched EMCY with error code != 0
    emcy_codes: np.ndarray           # int, last EMCY error code
    fault: np.ndarray                # bool, statusword in FAULT / FAULT REACTION ACTIVE
    following_error: np.ndarray      # bool, statusword bit 13
    operation_enabled: np.ndarray    # bool


_FAULT_STATES = (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)
_ENABLE_OPERATION = int(Controlword.ENABLE_OPERATION)
_FOLLOWING_ERROR = int(StatuswordBit.FOLLOWING_ERROR)
_TARGET_FOLLOWED = int(StatuswordBit.TARGET_FOLLOWED)


class ActuatorArray:
    """The leg drives on ``bus`` (CANopen node ids ``node_ids``, in leg order)."""

    handled_kinds = ("TPDO1", "HEARTBEAT", "EMCY")

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int] = (1, 2, 3, 4, 5, 6),
                 clock: Any = None, params: ActuatorParams | None = None,
                 codec: Codec = DEFAULT_CODEC, stroke_m: tuple[float, float] | None = None) -> None:
        self.bus = bus
        self.node_ids = tuple(int(n) for n in node_ids)
        if len(set(self.node_ids)) != len(self.node_ids) or not self.node_ids:
            raise ValueError(f"node_ids must be distinct and non-empty, got {node_ids!r}")
        self.clock = clock
        self.params = params or ActuatorParams()
        self.codec = codec
        n = len(self.node_ids)
        self.n = n
        self._index = {node: i for i, node in enumerate(self.node_ids)}
        for node in self.node_ids:  # fail now, not in the loop, when a node is not in the table
            codec.frame_id("RPDO1", node)
        self._sync = codec.encode("SYNC", {})
        self._rpdo_ids = tuple(codec.frame_id("RPDO1", node) for node in self.node_ids)
        self._fast_rpdo = _rpdo_layout_is_int32_uint16(codec, self.node_ids[0])
        self._mode = DriveMode.IDLE
        self._controlwords = [int(Controlword.DISABLE_VOLTAGE)] * n
        self._targets = [math.nan] * n
        self._rpdo_values = [{"target_position": 0.0, "controlword": 0} for _ in range(n)]
        # one RPDO1 message per node, refilled in place each round (python-can's send does not
        # keep the object: SocketCAN packs it at once, the virtual bus sends deep copies)
        self._rpdo_msgs = [can.Message(arbitration_id=fid, is_extended_id=False, dlc=6,
                                       data=bytearray(6), check=False) for fid in self._rpdo_ids]
        self.positions_m = np.full(n, math.nan)
        self.t_sync_s = math.nan
        """When the last SYNC was sent (clock time [s]; nan before the first, or without a
        clock): the instant the drives' next TPDO1 positions describe."""
        self.statuswords = np.zeros(n, dtype=np.int64)
        self._states = [DriveState.UNKNOWN] * n
        # per-node supervision state as plain lists (read every cycle by health_code)
        self._t_feedback = [-math.inf] * n
        self._t_heartbeat = [-math.inf] * n
        self._following_error = [False] * n
        self._nmt_states: list[int | None] = [None] * n
        self._emcy = [False] * n
        self._emcy_codes = [0] * n
        self._t_start = -math.inf
        self._hb_timeouts = [self.params.heartbeat_timeout_s] * n
        self._words = [0] * n
        self._outside_since: list[float | None] = [None] * n
        lo, hi = stroke_m if stroke_m is not None else (-math.inf, math.inf)
        if not lo < hi:
            raise ValueError(f"stroke_m must be (min, max) with min < max, got {stroke_m!r}")
        self.stroke_m = (float(lo), float(hi))
        self._t_next_heartbeat = -math.inf
        self._heartbeat_msg = (codec.encode("FW_HEARTBEAT", {"state": int(NmtState.OPERATIONAL)})
                               if "FW_HEARTBEAT" in codec.table else None)
        self.clamped_targets = 0
        self.heartbeats_sent = 0
        self.frames_sent = 0
        self.send_failures = 0
        self.encode_failures = 0
        self.tpdo_received = 0
        self.heartbeats_received = 0
        self.emcy_received = 0
        self.last_send_error: str | None = None

    # ------------------------------------------------------------------ commands
    @property
    def mode(self) -> str:
        return self._mode

    def start(self, nodes: Sequence[int] | None = None) -> None:
        """NMT start (operational) for every node (or ``nodes``); starts the heartbeat grace
        period (every node's, when all are started)."""
        if nodes is None:
            self._t_start = self.clock.now()
        if self.params.nmt_broadcast and nodes is None:
            self._send(self.codec.encode("NMT", {"command": int(NmtCommand.START), "target_node": 0}))
        else:
            for node in self.node_ids if nodes is None else nodes:
                self._send(self.codec.encode("NMT", {"command": int(NmtCommand.START),
                                                     "target_node": node}))

    def start_supervision(self, now: float) -> None:
        """Heartbeat ages count from ``now`` at the latest (the drives were started one by one)."""
        self._t_start = now

    def reset_communication(self, nodes: Sequence[int] | None = None) -> None:
        """NMT reset communication (every node, one broadcast; or ``nodes``): each drive answers
        with its boot-up message, so a drive that sends no heartbeat (factory-fresh) is seen."""
        for node in (0,) if nodes is None else nodes:
            self._send(self.codec.encode("NMT", {"command": int(NmtCommand.RESET_COMMUNICATION),
                                                 "target_node": node}))

    def heard_from(self, node: int, since: float = -math.inf) -> bool:
        """A boot-up message or a pre-operational heartbeat of ``node`` arrived after ``since``
        (a drive that answers SDO: not operational, not stopped)."""
        i = self._index[node]
        return self._t_heartbeat[i] > since and self._nmt_states[i] in (
            int(NmtState.BOOT_UP), int(NmtState.PRE_OPERATIONAL))

    def set_heartbeat_timeout(self, node: int, timeout_s: float) -> None:
        """The heartbeat time-out of ``node`` [s] (from its producer time read at bring-up)."""
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"heartbeat time-out of node {node} must be > 0, got {timeout_s!r}")
        self._hb_timeouts[self._index[node]] = float(timeout_s)

    def produce_heartbeat(self, now: float) -> None:
        """The firmware's heartbeat when due (cheap when not)."""
        if now < self._t_next_heartbeat or self._heartbeat_msg is None:
            return
        period = self.params.firmware_heartbeat_period_s
        self._t_next_heartbeat = now + period if now - self._t_next_heartbeat > period \
            else self._t_next_heartbeat + period
        if self._send(self._heartbeat_msg):
            self.heartbeats_sent += 1

    def enable(self) -> None:
        """Begin (or keep) the enable handshake; progress is made by each :meth:`write`."""
        self._mode = DriveMode.ENABLE

    def keep_enabled(self) -> None:
        """Keep enabled drives enabled, enable no other and reset no fault (safe motion)."""
        self._mode = DriveMode.KEEP

    def disable(self) -> None:
        """Shutdown (0x06) every drive; sends one round now."""
        self._mode = DriveMode.DISABLE
        self._send_round()

    def quick_stop(self) -> None:
        """Quick stop (0x02) every drive; sends one round now."""
        self._mode = DriveMode.QUICK_STOP
        self._send_round()

    def clear_faults(self) -> None:
        """Forget latched EMCYs (a fault statusword clears only by the drive's fault reset)."""
        self._emcy = [False] * self.n
        self._emcy_codes = [0] * self.n

    def hold_targets(self, default_m: float | Sequence[float]) -> np.ndarray:
        """Targets that hold each drive where it is: the actual position, else ``default_m``
        (clamped into the stroke on the way out, like every target)."""
        default = np.broadcast_to(np.asarray(default_m, dtype=float), (self.n,))
        return np.where(np.isfinite(self.positions_m), self.positions_m, default)

    def write(self, positions_m) -> None:
        """One RPDO1 (target position [m], controlword) per node, then one SYNC."""
        targets = self._targets
        for i in range(self.n):
            targets[i] = float(positions_m[i])
        self._send_round()

    def sync(self) -> None:
        """A SYNC alone (the drives answer with TPDO1; no command is sent)."""
        self._send_sync()

    def _send_sync(self) -> None:
        if self.clock is not None:
            self.t_sync_s = self.clock.now()
        self._send(self._sync)

    def _next_controlwords(self) -> None:
        mode = self._mode
        cws = self._controlwords
        if mode == DriveMode.ENABLE:
            states = self._states
            enabled = DriveState.OPERATION_ENABLED
            for i in range(self.n):
                state = states[i]
                cws[i] = _ENABLE_OPERATION if state is enabled else \
                    controlword_toward_operation_enabled(state, cws[i])
        elif mode == DriveMode.KEEP:
            states = self._states
            for i in range(self.n):
                cws[i] = int(Controlword.ENABLE_OPERATION
                             if states[i] is DriveState.OPERATION_ENABLED else Controlword.SHUTDOWN)
        else:
            word = int(Controlword.DISABLE_VOLTAGE if mode == DriveMode.IDLE else
                       Controlword.SHUTDOWN if mode == DriveMode.DISABLE else Controlword.QUICK_STOP)
            for i in range(self.n):
                cws[i] = word

    def _send_round(self) -> None:
        self._next_controlwords()
        cws = self._controlwords
        targets = self._targets
        fast = self._fast_rpdo
        send = self.bus.send
        timeout = self.params.send_timeout_s
        lo, hi = self.stroke_m
        for i in range(self.n):
            target = targets[i]
            if target != target:  # nan: no target known yet, hold where the drive is ...
                target = float(self.positions_m[i])
                if target != target or target < lo or target > hi:
                    continue  # ... unless it reports nothing, or a place outside the stroke
            if target < lo or target > hi:  # whatever was asked or reported: never beyond
                target = lo if target < lo else hi
                self.clamped_targets += 1
            if fast:
                raw = round(target * 1e6) if target == target else None
                if raw is None or not -2147483648 <= raw <= 2147483647:
                    self.encode_failures += 1
                    self.last_send_error = f"RPDO1_{self.node_ids[i]}: target {target!r} not encodable"
                    continue
                msg = self._rpdo_msgs[i]
                _PACK_RPDO_INTO(msg.data, 0, raw, cws[i])
            else:
                values = self._rpdo_values[i]
                values["target_position"] = target
                values["controlword"] = cws[i]
                try:
                    msg = self.codec.encode("RPDO1", values, node=self.node_ids[i])
                except ValueError as exc:  # EncodeError: a target beyond the int32 range
                    self.encode_failures += 1
                    self.last_send_error = str(exc)
                    continue
            try:  # _send, inlined
                send(msg, timeout)
            except (can.CanError, OSError) as exc:
                self.send_failures += 1
                self.last_send_error = f"{type(exc).__name__}: {exc}"
            else:
                self.frames_sent += 1
        self._send_sync()

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, self.params.send_timeout_s)
        except (can.CanError, OSError) as exc:
            self.send_failures += 1
            self.last_send_error = f"{type(exc).__name__}: {exc}"
            return False
        self.frames_sent += 1
        return True

    # ------------------------------------------------------------------ feedback in
    def feed(self, decoded, t_received_s: float) -> None:
        """One decoded TPDO1 / HEARTBEAT / EMCY frame (other nodes are ignored)."""
        i = self._index.get(decoded.node)
        if i is None:
            return
        values = decoded.values
        name = decoded.name
        if name == "TPDO1":
            self.positions_m[i] = values["actual_position"]
            word = values["statusword"]
            self.statuswords[i] = word
            self._words[i] = word
            state = _STATE_OF_WORD.get(word)
            if state is None:
                state = drive_state_from_statusword(word)
                if len(_STATE_OF_WORD) < 65536:
                    _STATE_OF_WORD[word] = state
            self._states[i] = state
            self._following_error[i] = bool(word & _FOLLOWING_ERROR)
            self._t_feedback[i] = t_received_s
            target = self._targets[i]
            if state is DriveState.OPERATION_ENABLED and target == target \
                    and abs(target - values["actual_position"]) > self.params.following_window_m:
                if self._outside_since[i] is None:
                    self._outside_since[i] = t_received_s
            else:
                self._outside_since[i] = None
            self.tpdo_received += 1
        elif name == "HEARTBEAT":
            self._t_heartbeat[i] = t_received_s
            self._nmt_states[i] = values["state"]
            self.heartbeats_received += 1
        elif name == "EMCY":
            self.emcy_received += 1
            code = values["error_code"]
            self._emcy_codes[i] = code
            if code != 0:
                self._emcy[i] = True

    # ------------------------------------------------------------------ health
    @property
    def states(self) -> tuple[DriveState, ...]:
        return tuple(self._states)

    def all_operation_enabled(self) -> bool:
        return all(s is DriveState.OPERATION_ENABLED for s in self._states)

    def has_feedback(self) -> bool:
        """Every node has sent at least one TPDO1."""
        return bool(np.all(np.isfinite(self.positions_m)))

    def heartbeat_age_s(self, now: float) -> np.ndarray:
        return now - np.maximum(np.array(self._t_heartbeat), self._t_start)

    def health_code(self, now: float, check_feedback: bool = True,
                    check_following_error: bool = True,
                    check_target: bool = False) -> tuple[int, int | None]:
        """(HealthCode, node) of the first problem found, (0, None) when healthy. Cheap."""
        states, emcy, t_hb, t_fb = self._states, self._emcy, self._t_heartbeat, self._t_feedback
        following = self._following_error
        t_start = self._t_start
        hb_timeouts = self._hb_timeouts
        fb_timeout = self.params.feedback_timeout_s
        fault, reaction = DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE
        enabled = DriveState.OPERATION_ENABLED
        words, outside = self._words, self._outside_since
        window_s = self.params.following_window_timeout_s
        for i in range(self.n):
            hb_timeout = hb_timeouts[i]
            state = states[i]
            if state is fault or state is reaction:
                return HealthCode.FAULT_STATUSWORD, self.node_ids[i]
            if emcy[i]:
                return HealthCode.EMCY, self.node_ids[i]
            t = t_hb[i]
            if now - (t if t > t_start else t_start) > hb_timeout:
                return HealthCode.HEARTBEAT_LOST, self.node_ids[i]
            if check_feedback and now - t_fb[i] > fb_timeout:
                return HealthCode.FEEDBACK_LOST, self.node_ids[i]
            if check_following_error and following[i]:
                return HealthCode.FOLLOWING_ERROR, self.node_ids[i]
            if check_target:
                if state is enabled and not words[i] & _TARGET_FOLLOWED:
                    return HealthCode.TARGET_IGNORED, self.node_ids[i]
                since = outside[i]
                if since is not None and now - since > window_s:
                    return HealthCode.FOLLOWING_WINDOW, self.node_ids[i]
        return HealthCode.OK, None

    def feedback(self, now: float | None = None) -> ActuatorFeedback:
        """A snapshot of positions, statuswords, states and health at ``now``."""
        now = self.clock.now() if now is None else now
        hb_age = self.heartbeat_age_s(now)
        words = self.statuswords.copy()
        return ActuatorFeedback(
            t_s=now, positions_m=self.positions_m.copy(), statuswords=words,
            states=tuple(self._states), feedback_age_s=now - np.array(self._t_feedback),
            heartbeat_age_s=hb_age, heartbeat_lost=hb_age > np.array(self._hb_timeouts),
            nmt_states=tuple(self._nmt_states), emcy=np.array(self._emcy, dtype=bool),
            emcy_codes=np.array(self._emcy_codes, dtype=np.int64),
            fault=np.array([s in _FAULT_STATES for s in self._states]),
            following_error=(words & _FOLLOWING_ERROR) != 0,
            operation_enabled=np.array([s is DriveState.OPERATION_ENABLED for s in self._states]))

    def counters(self) -> dict[str, int]:
        return {"frames_sent": self.frames_sent, "send_failures": self.send_failures,
                "encode_failures": self.encode_failures, "tpdo_received": self.tpdo_received,
                "heartbeats_received": self.heartbeats_received,
                "emcy_received": self.emcy_received, "clamped_targets": self.clamped_targets,
                "firmware_heartbeats_sent": self.heartbeats_sent}


_PACK_RPDO = struct.Struct("<iH").pack
_PACK_RPDO_INTO = struct.Struct("<iH").pack_into
_STATE_OF_WORD: dict[int, DriveState] = {}
"""Memo of drive_state_from_statusword (a pure function of the 16-bit word)."""


def _rpdo_layout_is_int32_uint16(codec: Codec, node: int) -> bool:
    """True when the table's RPDO1 is (int32 target_position at 1e-6 m, uint16 controlword),
    checked by encoding probes with the codec: then :meth:`ActuatorArray.write` packs the six
    frames with one struct call each (a few us per cycle less than the generic encoder)."""
    try:
        for target, word in ((0.391234, 0x0F), (-0.000001, 0x06), (2147.483647, 0xFFFF)):
            msg = codec.encode("RPDO1", {"target_position": target, "controlword": word}, node=node)
            if bytes(msg.data) != _PACK_RPDO(round(target * 1e6), word) or msg.is_extended_id:
                return False
    except (ValueError, KeyError):
        return False
    return True


def nmt_state_name(state: int | None) -> str:
    """Readable NMT heartbeat state."""
    if state is None:
        return "none"
    try:
        return NmtState(state).name.lower()
    except ValueError:
        return f"{state:#x}"
