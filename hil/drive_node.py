"""Emulated CiA 402 drives on the bus: CANopen slaves with the shipped EDS's object dictionary.

Each node is a canopen :class:`~canopen.LocalNode` built from ``bus/eds/aac_drive.eds`` (its SDO
server answers reads and writes of the dictionary) around one leg of a vectorised
:class:`DriveModel`. What the node does follows its dictionary, as a real drive's does:

- NMT: boots into pre-operational (boot-up message 0x00 at power-on, ``boot_delay_s`` after the
  bank starts; ``absent_nodes`` never boot), ``start`` -> operational, ``enter pre-operational``
  / ``stop``; ``reset communication`` restores 0x1000-0x1FFF from the node's stored profile,
  ``reset node`` the whole dictionary (and the power state machine); both send a boot-up.
- Heartbeat every 0x1017 ms (0: none, only the boot-up message); the consumer entry 0x1016:1
  (node << 16 | ms) watches that node's heartbeat once it has been seen: on expiry an EMCY 0x8130
  and the action of 0x6007 (1 fault, 2 disable voltage, 3 quick stop).
- RPDO1 is decoded with the 0x1600 mapping and TPDO1 encoded with the 0x1A00 mapping (a wrong
  mapping written by a master shows as wrong behaviour, e.g. a controlword taken from the low
  bytes of a target); TPDO1 is sent after every n-th SYNC for transmission type n = 1..240, and
  on change (checked at each SYNC) for 254 / 255. SYNC is accepted with or without its counter.
- CiA 402 power state machine driven by the controlword (switch-on disabled -> 0x06 -> ready to
  switch on -> 0x07 -> switched on -> 0x0F -> operation enabled; quick stop 0x02; disable voltage
  0x00; fault reset on the rising edge of bit 7). Motion only in CSP (0x6061 == 8) and
  "operation enabled": the target taken at SYNC, clamped to the mechanical stroke and to the
  software limits 0x607D (statusword bit 11 then); otherwise the leg holds where it is. Bit 12
  ("target followed") is set in CSP + operation enabled, bit 13 on a following error.
- Position units: 0x6092 feed per shaft revolution over ``screw_lead_m``; a
  ``position_offset_m`` per node shifts what the drive reports and expects (an unhomed drive).

Profiles (``profile``, or ``node_profiles`` one per node) -- the dictionary at power-on:

- ``configured``: what the firmware's bring-up writes (hal.drive_bringup's DCF for the default
  ``[firmware.drives]``), heartbeat ``heartbeat_period_s``;
- ``factory``: the EDS defaults: heartbeat 0, RPDO1 -> controlword only, TPDO1 [statusword]
  event-driven, mode 0;
- ``refuses_csp``: configured, but in profile position mode (1), and a write of 8 to 0x6060 is
  aborted (0x06090030: the drive has no CSP);
- ``tpdo_swapped``: configured, but TPDO1 = [statusword, position] (the common order);
- ``wrong_units``: configured, but 0x6092 feed = 10000 per revolution (2e6 units per metre).

SDO: frames to 0x600 + node reach the node's SDO server; answers go out through the
:class:`Outbox` ``sdo_delay_s`` later (a firmware in another process), or straight back to a
master in the same process: :meth:`DriveBank.sdo_session` gives a canopen Network whose requests
are answered synchronously, for the lockstep HIL (no thread, no wall-clock wait). The cyclic
path (RPDO1, SYNC, TPDO1) never touches canopen: it runs on struct layouts compiled from the
dictionary when the mapping changes.

On-demand faults (:meth:`DriveBank.inject_fault`): ``"fault"`` (FAULT state, an EMCY),
``"heartbeat_loss"`` (no heartbeats; PDOs still flow), ``"silent"`` (nothing sent),
``"stuck"`` (the actual position freezes while the demand moves on: following error).

The emulator never reads a clock: the harness calls :meth:`DriveBank.advance` with the time and
hands it the frames the firmware sent (:meth:`DriveBank.handle`); frames to send go to the
outbox with their due time, and the harness sends them in time order, stamped with it.
"""
from __future__ import annotations

import contextlib
import heapq
import math
import struct
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import can
import numpy as np

from bus.codec import DEFAULT_CODEC, Codec
from bus.messages import (DEFAULT_DRIVE_NODES, DEFAULT_FIRMWARE_NODE_ID, Controlword, DriveState,
                          NmtCommand, NmtState, StatuswordBit, statusword_for_state)
from hil.drive_model import DriveModel, DriveModelParams

__all__ = ["Outbox", "DriveNodeParams", "DriveNodeState", "DriveBank", "FAULT_KINDS", "PROFILES",
           "EMCY_GENERIC_ERROR", "EMCY_ERROR_RESET", "EMCY_HEARTBEAT_ERROR"]

FAULT_KINDS = ("fault", "heartbeat_loss", "silent", "stuck")
PROFILES = ("configured", "factory", "refuses_csp", "tpdo_swapped", "wrong_units")
EMCY_GENERIC_ERROR = 0x1000
EMCY_ERROR_RESET = 0x0000
EMCY_HEARTBEAT_ERROR = 0x8130
EMCY_PDO_LENGTH = 0x8210
_ERROR_REGISTER_GENERIC = 0x01
_ERROR_REGISTER_COMMUNICATION = 0x11
_SYNC_ID = 0x080
_MODE_CSP = 8
_ABORT_VALUE = 0x06090030
_ABORT_STATE = 0x08000022
_ABORT_NOT_MAPPABLE = 0x06040041
_ABORT_PDO_LENGTH = 0x06040042
_STATUSWORD_OF: dict[tuple[DriveState, bool], int] = {}
"""Memo of statusword_for_state by (state, in CSP)."""
_SW_FOLLOWING_ERROR = int(StatuswordBit.FOLLOWING_ERROR)  # plain ints: no IntFlag arithmetic
_SW_TARGET_REACHED = int(StatuswordBit.TARGET_REACHED)      # in the SYNC path
_SW_INTERNAL_LIMIT_ACTIVE = int(StatuswordBit.INTERNAL_LIMIT_ACTIVE)
_SW_REMOTE = int(StatuswordBit.REMOTE)
_STRUCT = {(0x4, 32): "i", (0x7, 32): "I", (0x3, 16): "h", (0x6, 16): "H", (0x2, 8): "b",
           (0x5, 8): "B"}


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

    heartbeat_period_s: 0x1017 of the ``configured`` profile [s].
    tpdo_delay_s: TPDO1 leaves this long after the SYNC (plus ``tpdo_stagger_s`` per node index,
        as six drives cannot send at once) [s]; must stay below the control period.
    sdo_delay_s: an SDO answer leaves this long after the request (outbox path) [s].
    profile / node_profiles: the dictionary at power-on (see the module doc); ``node_profiles``
        one per node in node order (empty: ``profile`` for all).
    position_offset_m: per node, reported = true leg length + offset (empty: 0) [m].
    boot_delay_s: per node, boot-up this long after the bank starts (empty: 0) [s].
    absent_nodes: node ids that never boot (a drive missing from the bus).
    screw_lead_m: travel per shaft revolution, with 0x6092 the drive's units [m].
    firmware_node_id / heartbeat_consumer_ms: 0x1016:1 of the ``configured`` profile.
    """

    heartbeat_period_s: float = 0.1
    tpdo_delay_s: float = 0.0002
    tpdo_stagger_s: float = 0.00002
    sdo_delay_s: float = 0.0005
    profile: str = "configured"
    node_profiles: tuple[str, ...] = ()
    position_offset_m: tuple[float, ...] = ()
    boot_delay_s: tuple[float, ...] = ()
    absent_nodes: tuple[int, ...] = ()
    screw_lead_m: float = 0.005
    firmware_node_id: int = DEFAULT_FIRMWARE_NODE_ID
    heartbeat_consumer_ms: int = 300

    def validate(self) -> "DriveNodeParams":
        for name in ("heartbeat_period_s", "tpdo_delay_s", "tpdo_stagger_s", "sdo_delay_s",
                     "screw_lead_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"DriveNodeParams.{name} must be a finite number >= 0, got {value!r}")
        if self.heartbeat_period_s <= 0 or self.screw_lead_m <= 0:
            raise ValueError("DriveNodeParams.heartbeat_period_s and screw_lead_m must be > 0")
        for name in ("profile",) + tuple(f"node_profiles[{i}]" for i in range(len(self.node_profiles))):
            value = self.profile if name == "profile" else self.node_profiles[int(name[14:-1])]
            if value not in PROFILES:
                raise ValueError(f"DriveNodeParams.{name}: unknown drive profile {value!r} "
                                 f"(one of {', '.join(PROFILES)})")
        for name in ("position_offset_m", "boot_delay_s"):
            values = getattr(self, name)
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                raise ValueError(f"DriveNodeParams.{name} must hold finite numbers, got {values!r}")
        if any(v < 0 for v in self.boot_delay_s):
            raise ValueError(f"DriveNodeParams.boot_delay_s must be >= 0, got {self.boot_delay_s!r}")
        if not 1 <= self.firmware_node_id <= 127 or not 1 <= self.heartbeat_consumer_ms <= 65535:
            raise ValueError("DriveNodeParams.firmware_node_id must be in 1..127 and "
                             "heartbeat_consumer_ms in 1..65535")
        return self

    def per_node(self, name: str, n: int, default):
        values = getattr(self, name)
        if not values:
            return [default] * n
        if len(values) != n:
            raise ValueError(f"DriveNodeParams.{name} has {len(values)} values for {n} drives")
        return list(values)


class _RpdoLayout:
    """RPDO1 decoding compiled from 0x1600: struct, its length, and the slots of the target
    and the controlword (None when not mapped)."""

    __slots__ = ("unpack", "length", "target", "controlword")

    def __init__(self, entries: list[tuple[int, int, int, str]]) -> None:
        fmt = "<" + "".join(code for *_, code in entries)
        self.unpack = struct.Struct(fmt).unpack_from
        self.length = struct.calcsize(fmt)
        slots = {(index, sub): k for k, (index, sub, _, _) in enumerate(entries)}
        self.target = slots.get((0x607A, 0))
        self.controlword = slots.get((0x6040, 0))


_TPDO_POSITION, _TPDO_STATUSWORD, _TPDO_MODE, _TPDO_ZERO = range(4)
_TPDO_KIND_OF = {0x6064: _TPDO_POSITION, 0x6041: _TPDO_STATUSWORD, 0x6061: _TPDO_MODE}


class _TpdoLayout:
    """TPDO1 encoding compiled from 0x1A00: struct, the object of each slot and what the slot
    sends (``kinds``: one of the ``_TPDO_*`` codes, so the SYNC path does no object lookup)."""

    __slots__ = ("pack", "objects", "kinds")

    def __init__(self, entries: list[tuple[int, int, int, str]]) -> None:
        self.pack = struct.Struct("<" + "".join(code for *_, code in entries)).pack
        self.objects = tuple((index, sub) for index, sub, _, _ in entries)
        self.kinds = tuple(_TPDO_KIND_OF.get(index, _TPDO_ZERO) for index, _ in self.objects)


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
    profile: str = "configured"
    booted: bool = False
    boot_at_s: float = 0.0
    offset_m: float = 0.0
    units_per_m: float = 1e6
    mode: int = _MODE_CSP
    heartbeat_period_s: float = 0.1
    consumer_node: int | None = None
    consumer_timeout_s: float = 0.0
    t_consumer_heartbeat: float | None = None
    limits_m: tuple[float, float] = (-math.inf, math.inf)
    rpdo: _RpdoLayout | None = None
    tpdo: _TpdoLayout | None = None
    tpdo_type: int = 1
    tpdo_sync_count: int = 0
    last_tpdo: bytes | None = None
    pdo_dirty: bool = True
    local: object = None
    stored: dict = field(default_factory=dict)
    counters: dict = field(default_factory=lambda: {
        "rpdo": 0, "sync": 0, "tpdo": 0, "heartbeat": 0, "emcy": 0, "nmt": 0,
        "saturated_targets": 0, "ignored_pdo": 0, "state_changes": 0, "sdo": 0,
        "rpdo_length_errors": 0, "consumer_timeouts": 0})


class _SdoResponder(can.BusABC):
    """The bus of the slaves' canopen Network: answers go to the outbox (``sdo_delay_s`` after
    the request) or, inside :meth:`DriveBank.sdo_session`, to a list the master reads at once."""

    def __init__(self, bank: "DriveBank") -> None:
        self.bank = bank
        self.direct: list[can.Message] | None = None
        self.channel_info = "emulated drives (SDO servers)"
        self._is_shutdown = True  # nothing to release

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.direct is not None:
            msg.timestamp = self.bank.t
            self.direct.append(msg)
        else:
            self.bank.outbox.put(self.bank.t + self.bank.params.sdo_delay_s, msg)

    def _recv_internal(self, timeout):
        return None, False

    def shutdown(self) -> None:
        self._is_shutdown = True


class _LoopbackMasterBus(can.BusABC):
    """The bus of a master's canopen Network in the same process: every frame it sends is
    handled by the bank at once and the SDO answers are fed straight back to the master."""

    def __init__(self, bank: "DriveBank", network) -> None:
        self.bank = bank
        self.network = network
        self.frames = 0
        self.channel_info = "loopback to the emulated drives"
        self._is_shutdown = True  # nothing to release

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.frames += 1
        bank = self.bank
        answers: list[can.Message] = []
        bank._sdo_bus.direct = answers
        try:
            bank.handle(msg, bank.t)
        finally:
            bank._sdo_bus.direct = None
        for answer in answers:
            self.frames += 1
            self.network.notify(answer.arbitration_id, answer.data, answer.timestamp)

    def _recv_internal(self, timeout):
        return None, False

    def shutdown(self) -> None:
        self._is_shutdown = True


class DriveBank:
    """The emulated drives: one vectorised :class:`DriveModel` for the legs, one CANopen slave each."""

    def __init__(self, outbox: Outbox, initial_lengths_m, *, nodes: Iterable[int] = DEFAULT_DRIVE_NODES,
                 model_params: DriveModelParams | None = None,
                 node_params: DriveNodeParams | None = None, codec: Codec | None = None,
                 t0: float = 0.0, control_period_s: float = 0.005) -> None:
        import canopen

        from bus.messages import build_table
        from hal.drive_bringup import EDS_PATH, load_object_dictionary

        self.nodes = tuple(nodes)
        self.outbox = outbox
        self.params = (node_params or DriveNodeParams()).validate()
        p = self.params
        if codec is None:
            codec = DEFAULT_CODEC if self.nodes == DEFAULT_DRIVE_NODES else Codec(build_table(
                drive_nodes=self.nodes, firmware_node_id=_free_node_id(self.nodes, p.firmware_node_id)))
        self.codec = codec
        self.model = DriveModel(model_params, n_legs=len(self.nodes))
        self.model.reset(np.asarray(initial_lengths_m, dtype=float), t0)
        self.control_period_s = float(control_period_s)
        self.states = {n: DriveNodeState(n, i) for i, n in enumerate(self.nodes)}
        self._t = float(t0)
        self._hold = self.model.position  # target used while a node is not enabled
        self.sync_times: list[float] = []
        self._rpdo_ids = {0x200 + n: st for n, st in self.states.items()}
        self._sdo_ids = {0x600 + n: st for n, st in self.states.items()}
        self._consumed: dict[int, list[DriveNodeState]] = {}
        self._reading: int | None = None
        self._after_write: list[int] = []
        self._sdo_bus = _SdoResponder(self)
        self.sdo_network = canopen.Network(self._sdo_bus)
        self._od = {}
        n = len(self.nodes)
        profiles = list(p.node_profiles) if p.node_profiles else [p.profile] * n
        if len(profiles) != n:
            raise ValueError(f"DriveNodeParams.node_profiles has {len(profiles)} values for {n} drives")
        offsets = p.per_node("position_offset_m", n, 0.0)
        delays = p.per_node("boot_delay_s", n, 0.0)
        for (node, st), profile, offset, delay in zip(self.states.items(), profiles, offsets, delays):
            st.profile, st.offset_m = profile, float(offset)
            st.next_heartbeat_s = math.inf  # until it boots
            st.boot_at_s = math.inf if node in p.absent_nodes else self._t + float(delay)
            od = load_object_dictionary(EDS_PATH, node, private=True)
            local = canopen.LocalNode(node, od)
            local._write_callbacks.clear()  # canopen's NmtSlave would start a heartbeat thread
            local.add_write_callback(self._on_write)
            local.add_read_callback(self._on_read)
            self.sdo_network[node] = local
            st.local = local
            st.stored = self._profile_store(node, profile, od)
            self._restore(st, communication_only=False)
        self._next_boot_s = min(st.boot_at_s for st in self.states.values())
        self._boot_due(self._t)

    # ------------------------------------------------------------------ dictionary
    def _profile_store(self, node: int, profile: str, od) -> dict:
        """The dictionary content (index -> sub -> bytes) of ``profile`` at power-on."""
        from hal.drive_bringup import DriveBringup, DriveBringupParams

        store: dict[int, dict[int, bytes]] = {}

        def put(index: int, sub: int, value: int) -> None:
            var = od.get_variable(index, sub)
            store.setdefault(index, {})[sub] = var.encode_raw(value)

        for obj in od.values():  # the EDS defaults (the factory-fresh drive)
            subs = [obj] if not hasattr(obj, "subindices") else list(obj.subindices.values())
            for var in subs:
                if var.default is not None:
                    store.setdefault(var.index, {})[var.subindex] = var.encode_raw(var.default)
        if profile == "factory":
            return store
        lo, hi = self.model.params.length_min_m, self.model.params.length_max_m
        bringup = DriveBringup(DriveBringupParams(firmware_node_id=self.params.firmware_node_id,
                                                  heartbeat_consumer_ms=self.params.heartbeat_consumer_ms),
                               self.nodes, (lo, hi), self.control_period_s)
        for entry in bringup.dcf(node):
            put(entry.index, entry.subindex, entry.value)
        put(0x1017, 0, round(self.params.heartbeat_period_s * 1000))
        put(0x6061, 0, _MODE_CSP)
        if profile == "refuses_csp":
            put(0x6060, 0, 1)
            put(0x6061, 0, 1)
            put(0x6502, 0, 0x1)
        elif profile == "tpdo_swapped":
            put(0x1A00, 1, 0x60410010)
            put(0x1A00, 2, 0x60640020)
        elif profile == "wrong_units":
            put(0x6092, 1, 10000)
        return store

    def _restore(self, st: DriveNodeState, communication_only: bool) -> None:
        data = st.local.data_store
        for index, subs in st.stored.items():
            if communication_only and not 0x1000 <= index <= 0x1FFF:
                continue
            data[index] = dict(subs)
        self._apply_dictionary(st)

    def _raw(self, st: DriveNodeState, index: int, sub: int, default: int = 0) -> int:
        """The value of index:sub in the node's dictionary (``default`` if it lacks it)."""
        var = st.local.object_dictionary.get_variable(index, sub)
        if var is None:
            return default
        return int(var.decode_raw(st.local.data_store[index][sub]))

    def _apply_dictionary(self, st: DriveNodeState) -> None:
        """Everything the cyclic path uses, from the dictionary (after a write or a reset)."""
        raw = self._raw
        st.mode = raw(st, 0x6061, 0)
        st.heartbeat_period_s = raw(st, 0x1017, 0) / 1000.0
        feed, revs = raw(st, 0x6092, 1, 5000), raw(st, 0x6092, 2, 1)
        st.units_per_m = (feed / revs) / self.params.screw_lead_m if revs else 1e6
        st.limits_m = (raw(st, 0x607D, 1, -2 ** 31) / st.units_per_m - st.offset_m,
                       raw(st, 0x607D, 2, 2 ** 31 - 1) / st.units_per_m - st.offset_m)
        consumer = raw(st, 0x1016, 1)
        for watchers in self._consumed.values():
            if st in watchers:
                watchers.remove(st)
        if consumer & 0xFFFF and 1 <= consumer >> 16 <= 127:
            st.consumer_node, st.consumer_timeout_s = consumer >> 16, (consumer & 0xFFFF) / 1000.0
            self._consumed.setdefault(0x700 + st.consumer_node, []).append(st)
        else:
            st.consumer_node, st.consumer_timeout_s = None, 0.0
        st.t_consumer_heartbeat = None
        st.pdo_dirty = True

    def _mapping(self, st: DriveNodeState, index: int) -> list[tuple[int, int, int, str]]:
        od = st.local.object_dictionary
        out = []
        for sub in range(1, self._raw(st, index, 0) + 1):
            entry = self._raw(st, index, sub)
            obj, osub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            var = od.get_variable(obj, osub)
            out.append((obj, osub, bits, _STRUCT.get((var.data_type, bits), f"{bits // 8}x")))
        return out

    def _compile_pdos(self, st: DriveNodeState) -> None:
        rpdo_cob = self._raw(st, 0x1400, 1)
        st.rpdo = None if rpdo_cob & 0x80000000 else _RpdoLayout(self._mapping(st, 0x1600))
        tpdo_cob = self._raw(st, 0x1800, 1)
        st.tpdo = None if tpdo_cob & 0x80000000 else _TpdoLayout(self._mapping(st, 0x1A00))
        st.tpdo_type = self._raw(st, 0x1800, 2)
        st.tpdo_sync_count = 0
        st.last_tpdo = None
        st.pdo_dirty = False

    def _on_read(self, index: int, subindex: int, od):
        st = self.states.get(self._reading)  # the node whose SDO request is being served
        if st is None:
            return None
        if index == 0x6041:
            return self.statusword(st.node)
        if index == 0x6064:
            return self._position_units(st)
        if index == 0x1001:
            return 1 if st.state is DriveState.FAULT else 0
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        from canopen.sdo.exceptions import SdoAbortedError

        st = self.states[self._reading]
        value = int(od.decode_raw(data))
        if index == 0x6060:
            if value != _MODE_CSP and value != 1 and value != 0 or \
                    value == _MODE_CSP and st.profile == "refuses_csp":
                raise SdoAbortedError(_ABORT_VALUE)
        elif index in (0x1600, 0x1A00):
            comm = 0x1400 if index == 0x1600 else 0x1800
            count = self._raw(st, index, 0)
            if subindex >= 1 and count != 0:
                raise SdoAbortedError(_ABORT_STATE)  # CiA 301: clear the count first
            if subindex == 0 and value:
                if not self._raw(st, comm, 1) & 0x80000000:
                    raise SdoAbortedError(_ABORT_STATE)  # CiA 301: disable the PDO first
                bits = 0
                for sub in range(1, value + 1):
                    entry = self._raw(st, index, sub)
                    var = st.local.object_dictionary.get_variable(entry >> 16, (entry >> 8) & 0xFF)
                    if var is None or not var.pdo_mappable or len(var) != entry & 0xFF:
                        raise SdoAbortedError(_ABORT_NOT_MAPPABLE)
                    bits += entry & 0xFF
                if bits > 64:
                    raise SdoAbortedError(_ABORT_PDO_LENGTH)
        self._after_write.append(index)

    def _position_units(self, st: DriveNodeState) -> int:
        x = float(self.position[st.index])
        return max(-2 ** 31, min(2 ** 31 - 1, round((x + st.offset_m) * st.units_per_m)))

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
        return self._statusword(self.states[node], None, None)

    def _statusword(self, st: DriveNodeState, position, demand) -> int:
        """Statusword of ``st``; ``position`` / ``demand``: the bank's arrays when the caller
        has them (one SYNC computes them once for all nodes)."""
        state = st.state
        key = (state, st.mode == _MODE_CSP)
        word = _STATUSWORD_OF.get(key)
        if word is None:
            word = _STATUSWORD_OF[key] = int(statusword_for_state(state, target_followed=key[1]))
        if state is DriveState.OPERATION_ENABLED:
            if position is None:
                position, demand = self.position, self.model.demand_position
            demand = float(demand[st.index])
            if st.stuck_position_m is not None and st.latched_target_m is not None:
                demand = st.latched_target_m  # the model holds the seized leg; the firmware does not
            x = float(position[st.index])
            if abs(demand - x) > self.model.params.following_error_limit_m:
                word |= _SW_FOLLOWING_ERROR
            latched = st.latched_target_m
            if latched is not None and abs(latched - x) < 1e-4:
                word |= _SW_TARGET_REACHED
        if st.target_saturated:
            word |= _SW_INTERNAL_LIMIT_ACTIVE
        if st.nmt is NmtState.OPERATIONAL:
            word |= _SW_REMOTE
        return word

    def counters(self) -> dict:
        return {n: dict(st.counters) for n, st in self.states.items()}

    # -------------------------------------------------------------------- time
    def _boot_due(self, t: float) -> None:
        if self._next_boot_s > t + 1e-12:
            return
        for st in self.states.values():
            if not st.booted and st.boot_at_s <= t + 1e-12:
                st.booted = True
                self._boot(st, st.boot_at_s)
        self._next_boot_s = min((st.boot_at_s for st in self.states.values() if not st.booted),
                                default=math.inf)

    def _boot(self, st: DriveNodeState, t: float) -> None:
        st.nmt = NmtState.PRE_OPERATIONAL
        self._send_heartbeat(st, t, NmtState.BOOT_UP)
        period = st.heartbeat_period_s
        st.next_heartbeat_s = t + period if period > 0 else math.inf

    def advance(self, t: float) -> None:
        """Move the mechanics to ``t``; queue the heartbeats (and boot-ups) due up to ``t``;
        check the consumed heartbeats."""
        if t < self._t:
            raise ValueError(f"DriveBank.advance({t!r}) before {self._t!r}")
        self.model.advance(t)
        self._t = t
        self._boot_due(t)
        for st in self.states.values():
            while st.next_heartbeat_s <= t + 1e-12:
                self._send_heartbeat(st, st.next_heartbeat_s, st.nmt)
                st.next_heartbeat_s += st.heartbeat_period_s
            seen = st.t_consumer_heartbeat
            if seen is not None and t - seen > st.consumer_timeout_s:
                self._consumer_timeout(st, t)

    def next_heartbeat_s(self) -> float:
        """The time of the next heartbeat or boot-up any node sends by itself."""
        return min(self._next_boot_s, min((st.next_heartbeat_s for st in self.states.values()),
                                          default=math.inf))

    def _consumer_timeout(self, st: DriveNodeState, t: float) -> None:
        """0x1016 expired: EMCY heartbeat error, then what 0x6007 says."""
        st.t_consumer_heartbeat = None  # armed again by the next heartbeat
        st.counters["consumer_timeouts"] += 1
        self._send_emcy(st, t, EMCY_HEARTBEAT_ERROR, _ERROR_REGISTER_COMMUNICATION)
        option = self._raw(st, 0x6007, 0)
        if option == 1:
            self._set_state(st, DriveState.FAULT)
        elif option == 2:
            self._set_state(st, DriveState.SWITCH_ON_DISABLED)
        elif option == 3 and st.state is DriveState.OPERATION_ENABLED:
            self._set_state(st, DriveState.QUICK_STOP_ACTIVE)

    # ----------------------------------------------------------------- frames in
    def handle(self, msg: can.Message, t: float) -> bool:
        """Process one frame the firmware sent at time ``t``; True when it was for the drives."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return False
        fid = msg.arbitration_id
        st = self._rpdo_ids.get(fid)
        if st is not None:
            self._on_rpdo(st, msg.data)
            return True
        if fid == _SYNC_ID:
            if len(msg.data) > 1:
                return False
            self.on_sync(t)
            return True
        watchers = self._consumed.get(fid)
        if watchers is not None:
            for st in watchers:
                st.t_consumer_heartbeat = t
            return True
        if fid == 0:
            if len(msg.data) != 2:
                return False
            self._on_nmt(msg.data[0], msg.data[1], t)
            return True
        st = self._sdo_ids.get(fid)
        if st is not None:
            if st.booted and "silent" not in st.faults and len(msg.data) == 8:
                self._on_sdo(st, msg, t)
            return True
        return False

    def _on_sdo(self, st: DriveNodeState, msg: can.Message, t: float) -> None:
        st.counters["sdo"] += 1
        self._reading = st.node
        self._after_write = []
        period = st.heartbeat_period_s
        try:
            self.sdo_network.notify(msg.arbitration_id, bytes(msg.data), t)
        finally:
            self._reading = None
        if self._after_write:
            if 0x6060 in self._after_write:  # the mode takes effect at once (0x6061 shows it)
                st.local.data_store.setdefault(0x6061, {})[0] = st.local.data_store[0x6060][0]
            self._apply_dictionary(st)
            self._after_write = []
            if st.heartbeat_period_s != period:  # a new 0x1017 takes effect from now
                st.next_heartbeat_s = t + st.heartbeat_period_s if st.heartbeat_period_s > 0 \
                    else math.inf

    @contextlib.contextmanager
    def sdo_session(self) -> Iterator[object]:
        """A canopen Network for a master in this process: its frames are handled at once at
        the bank's time and the SDO answers come back before ``send`` returns (lockstep HIL)."""
        import canopen

        network = canopen.Network()
        network.bus = _LoopbackMasterBus(self, network)
        try:
            yield network
        finally:
            network.bus = None

    def _on_nmt(self, command: int, target: int, t: float) -> None:
        for st in self.states.values():
            if target not in (0, st.node) or not st.booted:
                continue
            st.counters["nmt"] += 1
            if command == NmtCommand.START:
                st.nmt = NmtState.OPERATIONAL
                if st.pdo_dirty:
                    self._compile_pdos(st)
                st.last_tpdo = None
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
                self._restore(st, communication_only=command == NmtCommand.RESET_COMMUNICATION)
                self._boot(st, t)

    def _set_state(self, st: DriveNodeState, state: DriveState) -> None:
        if state is not st.state:
            st.counters["state_changes"] += 1
            if state is DriveState.OPERATION_ENABLED or st.state is DriveState.OPERATION_ENABLED:
                # entering or leaving: start from / hold where the leg is
                self._hold[st.index] = self.position[st.index]
            st.state = state

    def _on_rpdo(self, st: DriveNodeState, data) -> None:
        if st.nmt is not NmtState.OPERATIONAL or "silent" in st.faults:
            st.counters["ignored_pdo"] += 1
            return
        if st.pdo_dirty:
            self._compile_pdos(st)
        layout = st.rpdo
        if layout is None:
            st.counters["ignored_pdo"] += 1
            return
        if len(data) < layout.length:  # CiA 301: too short is not processed
            st.counters["rpdo_length_errors"] += 1
            self._send_emcy(st, self._t, EMCY_PDO_LENGTH, _ERROR_REGISTER_COMMUNICATION)
            return
        st.counters["rpdo"] += 1
        values = layout.unpack(data)
        if layout.controlword is not None:
            cw = values[layout.controlword]
            previous = st.controlword
            st.controlword = cw
            self._apply_controlword(st, cw, previous)
        if layout.target is not None:
            st.pending_target_m = values[layout.target] / st.units_per_m - st.offset_m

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
        targets = self._hold.tolist()  # plain floats: the model takes a list as it takes an array
        position = self.position
        enabled = DriveState.OPERATION_ENABLED
        for st in self.states.values():
            if st.nmt is not NmtState.OPERATIONAL or "silent" in st.faults:
                continue
            st.counters["sync"] += 1
            if st.state is enabled and st.mode == _MODE_CSP and st.pending_target_m is not None:
                raw = st.pending_target_m
                lo, hi = st.limits_m
                clamped = min(max(raw, p.length_min_m, lo), p.length_max_m, hi)
                st.target_saturated = clamped != raw
                if st.target_saturated:
                    st.counters["saturated_targets"] += 1
                st.latched_target_m = clamped
                targets[st.index] = clamped
            elif st.state is DriveState.QUICK_STOP_ACTIVE:
                targets[st.index] = float(self._hold[st.index])
            if st.stuck_position_m is not None:
                targets[st.index] = st.stuck_position_m
        self.model.set_target(t, targets)
        # plain floats: the same values as the arrays' elements, without numpy scalar indexing
        demand = self.model.demand_position.tolist()
        position = position.tolist()
        params = self.params
        for st in self.states.values():
            if st.nmt is not NmtState.OPERATIONAL or "silent" in st.faults:
                continue
            if st.pdo_dirty:
                self._compile_pdos(st)
            layout = st.tpdo
            if layout is None:
                continue
            kind = st.tpdo_type
            if 1 <= kind <= 240:
                st.tpdo_sync_count += 1
                if st.tpdo_sync_count < kind:
                    continue
                st.tpdo_sync_count = 0
            elif kind < 254:
                continue  # 0 (acyclic synchronous) and reserved types: not emulated
            data = layout.pack(*[self._slot_value(st, slot, position, demand)
                                 for slot in layout.kinds])
            if kind >= 254 and data == st.last_tpdo:
                continue  # event-driven: only on change
            st.last_tpdo = data
            due = t + params.tpdo_delay_s + params.tpdo_stagger_s * st.index
            # positional (timestamp, arbitration_id, is_extended_id): cheaper than keywords
            self.outbox.put(due, can.Message(0.0, 0x180 + st.node, False, data=data))
            st.counters["tpdo"] += 1

    def _slot_value(self, st: DriveNodeState, kind: int, position, demand) -> int:
        """The value of one TPDO slot (``kind``: a ``_TPDO_*`` code); ``position`` / ``demand``
        per leg [m] (lists or arrays)."""
        if kind == _TPDO_POSITION:
            x = float(position[st.index]) + st.offset_m
            return max(-2147483648, min(2147483647, round(x * st.units_per_m)))
        if kind == _TPDO_STATUSWORD:
            return self._statusword(st, position, demand)
        if kind == _TPDO_MODE:
            return st.mode
        return 0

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
        self.outbox.put(t, can.Message(arbitration_id=0x700 + st.node, is_extended_id=False,
                                       data=bytes((int(state),)), check=False))
        st.counters["heartbeat"] += 1

    def _send_emcy(self, st: DriveNodeState, t: float, code: int, register: int) -> None:
        if "silent" in st.faults:
            return
        self.outbox.put(t, can.Message(arbitration_id=0x080 + st.node, is_extended_id=False,
                                       data=struct.pack("<HB5x", code, register), check=False))
        st.counters["emcy"] += 1


def _free_node_id(nodes: tuple[int, ...], preferred: int) -> int:
    """``preferred`` unless a drive has it (then the highest id no drive has)."""
    if preferred not in nodes:
        return preferred
    return max(n for n in range(1, 128) if n not in nodes)
