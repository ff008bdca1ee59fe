"""The declarative CAN message table: the single source of truth for every frame on the bus.

Everything else (codecs in :mod:`bus.codec`, the DBC file in :mod:`bus.dbc`, bus-load budgets in
:mod:`bus.load`) is generated from the :class:`MessageDef` entries built here. All signals are
little-endian ("Intel"); ``start_bit`` counts from bit 0 of byte 0. Physical value =
``raw * scale + offset`` in the signal's SI ``unit``.

IMU (SAE J1939, 29-bit ids ``priority << 26 | PGN << 8 | source address``, broadcast PDU2):

- ``ACC`` (PGN 61485 = 0xF02D), bytes 0-5: lateral, longitudinal, vertical acceleration, uint16,
  0.01 m/s^2 per bit, offset -320 m/s^2. The values are specific force (what an accelerometer
  measures: at rest on level ground the vertical reads about +9.81 m/s^2).
- ``ARI`` (PGN 61482 = 0xF02A), bytes 0-5: pitch, roll, yaw rate, uint16, 1/128 deg/s per bit,
  offset -250 deg/s. The table states them in rad/s (scale = pi/180/128 rad/s, offset =
  -250 pi/180 rad/s), so our decoder, the DBC and ``cantools`` all yield rad/s.
- Bytes 6-7 of both (our choice, after J1939's ARI layout): byte 6 holds three 2-bit figures of
  merit, one per axis in the order of bytes 0-5 (0 fully functional, 1 degraded, 2 error,
  3 not available), bits 6-7 reserved and sent as 1; byte 7 is the measurement latency (the
  measurement's age when the frame was sent), 0.5 ms per bit, 0..125 ms, 0xFB-0xFF not
  available. The firmware stamps a sample as (frame receive time - latency): docs/IMU.md.
- The source address is configuration (``build_table(imu_source_address=...)``; the firmware's
  ``firmware.imu.source_address``); receivers match any priority (:mod:`bus.codec`).
- J1939 parameter ranges: a 16-bit raw value 0xFB00-0xFDFF is reserved, 0xFE00-0xFEFF means
  error and 0xFF00-0xFFFF not available; 8-bit likewise from 0xFB. Such values decode to
  ``None``; encoding ``None`` sends "not available" (all ones). Unused bits are sent as 1.

Axis mapping of the default mount (IMU axes along the vehicle's); another mount is
configuration (``firmware.imu.axes``, e.g. ``"x_forward_y_left_z_up"``) and mapped in
:mod:`hal.imu`, not here. Our frame: x right, y forward, z up, theta about x (the vehicle's pitch;
positive nose-up rotates +y toward +z):

====================================  ==========================================
J1939 signal                          ours
====================================  ==========================================
``ACC.lateral_acceleration``          f_x (positive to the right)
``ACC.longitudinal_acceleration``     f_y (positive forward)
``ACC.vertical_acceleration``         f_z (positive up)
``ARI.pitch_rate``                    omega about x (positive nose up)
``ARI.roll_rate``                     omega about y (positive: right side down)
``ARI.yaw_rate``                      omega about z (positive: turning left)
====================================  ==========================================

Drives (CANopen CiA 402, 11-bit ids, one template per message kind, instantiated per node):
``NMT`` 0x000, ``SYNC`` 0x080, ``EMCY_<n>`` 0x080+n, ``TPDO1_<n>`` 0x180+n, ``RPDO1_<n>``
0x200+n, ``HEARTBEAT_<n>`` 0x700+n. Positions are leg lengths, int32, 1e-6 m per bit.

SDO (CiA 301, expedited / segmented, bring-up only): ``SDO_RX_<n>`` 0x600+n (client request to
drive n), ``SDO_TX_<n>`` 0x580+n (its response); laid out as command byte, index, sub-index and
4 data bytes (the expedited form). The firmware's own heartbeat ``FW_HEARTBEAT`` at 0x700 + its
node id (``firmware_node_id``, default 127), which the drives consume (object 0x1016).

Firmware status ``FW_STATUS`` at 0x680: the range 0x680-0x6DF is the one 11-bit range that
CiA 301 neither restricts nor assigns in its predefined connection set, so the id collides with
no node's EMCY, PDO, SDO or heartbeat for any node id 1..127.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass

__all__ = [
    "Signal", "MessageDef", "NodeTemplate", "MessageTable", "build_table", "DEFAULT_TABLE",
    "j1939_frame_id", "j1939_split_id", "IMU_AXIS_MAP",
    "PGN_ACC", "PGN_ARI", "DEFAULT_IMU_SOURCE_ADDRESS", "DEFAULT_IMU_PRIORITY",
    "DEFAULT_DRIVE_NODES", "FW_STATUS_FRAME_ID", "CONTROL_PERIOD_MS", "DEFAULT_FIRMWARE_NODE_ID",
    "NmtCommand", "NmtState", "Controlword", "DriveState", "FigureOfMerit", "FirmwareState",
    "StatuswordBit", "drive_state_from_statusword", "statusword_following_error",
    "statusword_for_state", "controlword_toward_operation_enabled",
]

# --------------------------------------------------------------------------------------------
# Table entries
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Signal:
    """One little-endian bit field of a frame; physical = raw * scale + offset, in ``unit``.

    ``minimum`` / ``maximum`` are the physical limits that encoding accepts (a value is accepted
    when it rounds to a raw value inside them). ``invalid_raw`` is an inclusive raw range that
    means "error / not available": it decodes to ``None``, and encoding ``None`` sends its upper
    end. ``choices`` names raw values (for enumerations, sent as VAL_ in the DBC).
    """

    name: str
    start_bit: int
    length_bits: int
    signed: bool
    scale: float
    offset: float
    unit: str
    minimum: float
    maximum: float
    comment: str
    choices: Mapping[int, str] | None = None
    invalid_raw: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"signal name {self.name!r} is not an identifier")
        if self.length_bits < 1 or self.start_bit < 0 or self.start_bit + self.length_bits > 64:
            raise ValueError(f"signal {self.name}: bits {self.start_bit}+{self.length_bits} "
                             "outside a 64-bit payload")
        if not self.scale > 0 or not math.isfinite(self.offset):
            raise ValueError(f"signal {self.name}: scale must be > 0 and offset finite")
        lo, hi = self.raw_type_limits
        raw_min, raw_max = self.raw_limits
        if not lo <= raw_min <= raw_max <= hi:
            raise ValueError(f"signal {self.name}: [{self.minimum}, {self.maximum}] does not fit "
                             f"{self.length_bits}-bit {'signed' if self.signed else 'unsigned'}")
        if self.invalid_raw is not None:
            ilo, ihi = self.invalid_raw
            if not (lo <= ilo <= ihi <= hi) or ilo <= raw_max and ihi >= raw_min:
                raise ValueError(f"signal {self.name}: invalid_raw {self.invalid_raw} overlaps "
                                 "the valid range or leaves the raw type")

    @property
    def raw_type_limits(self) -> tuple[int, int]:
        """Smallest and largest raw value the bit field can hold."""
        if self.signed:
            return -(1 << (self.length_bits - 1)), (1 << (self.length_bits - 1)) - 1
        return 0, (1 << self.length_bits) - 1

    @property
    def raw_limits(self) -> tuple[int, int]:
        """Raw values of ``minimum`` and ``maximum``."""
        return (round((self.minimum - self.offset) / self.scale),
                round((self.maximum - self.offset) / self.scale))

    @property
    def is_integer(self) -> bool:
        """True when physical == raw (scale 1, offset 0): values are exact integers."""
        return self.scale == 1 and self.offset == 0


@dataclass(frozen=True)
class MessageDef:
    """One frame: id, DLC (bytes), signals, nominal cycle time (ms, None = event-driven).

    ``kind`` is the template name ("RPDO1") shared by the per-node entries ("RPDO1_3"), and
    ``node`` their node id (None for messages that belong to no node). ``unused_bits_ones``
    makes the encoder send bits no signal covers as 1 (J1939), else they are 0.
    """

    name: str
    frame_id: int
    is_extended: bool
    dlc: int
    signals: tuple[Signal, ...]
    cycle_time_ms: int | None
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    comment: str
    kind: str = ""
    node: int | None = None
    unused_bits_ones: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "signals", tuple(self.signals))
        object.__setattr__(self, "senders", tuple(self.senders))
        object.__setattr__(self, "receivers", tuple(self.receivers))
        if not self.kind:
            object.__setattr__(self, "kind", self.name)
        id_limit = 0x1FFFFFFF if self.is_extended else 0x7FF
        if not 0 <= self.frame_id <= id_limit:
            raise ValueError(f"message {self.name}: id {self.frame_id:#x} exceeds {id_limit:#x}")
        if not 0 <= self.dlc <= 8:
            raise ValueError(f"message {self.name}: DLC {self.dlc} not in 0..8")
        used = 0
        names = set()
        for sig in self.signals:
            if sig.name in names:
                raise ValueError(f"message {self.name}: duplicate signal {sig.name}")
            names.add(sig.name)
            if sig.start_bit + sig.length_bits > 8 * self.dlc:
                raise ValueError(f"message {self.name}: signal {sig.name} beyond DLC {self.dlc}")
            bits = ((1 << sig.length_bits) - 1) << sig.start_bit
            if used & bits:
                raise ValueError(f"message {self.name}: signal {sig.name} overlaps another")
            used |= bits

    def signal(self, name: str) -> Signal:
        """The signal called ``name`` (KeyError naming the message otherwise)."""
        for sig in self.signals:
            if sig.name == name:
                return sig
        raise KeyError(f"message {self.name} has no signal {name!r}")


@dataclass(frozen=True)
class NodeTemplate:
    """One per-node message kind: frame id = ``base_id + node``; "{drive}" in senders /
    receivers / comment becomes the node's bus-node name (``DRIVE<n>``)."""

    kind: str
    base_id: int
    dlc: int
    signals: tuple[Signal, ...]
    cycle_time_ms: int | None
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    comment: str

    def for_node(self, node: int) -> MessageDef:
        """The concrete message of drive ``node`` (1..127)."""
        if not 1 <= node <= 127:
            raise ValueError(f"CANopen node id {node} not in 1..127")
        drive = drive_bus_node_name(node)
        return MessageDef(
            name=f"{self.kind}_{node}", frame_id=self.base_id + node, is_extended=False,
            dlc=self.dlc, signals=self.signals, cycle_time_ms=self.cycle_time_ms,
            senders=tuple(s.format(drive=drive) for s in self.senders),
            receivers=tuple(r.format(drive=drive) for r in self.receivers),
            comment=self.comment.format(drive=drive, node=node), kind=self.kind, node=node)


def drive_bus_node_name(node: int) -> str:
    """DBC node name of drive ``node``: ``DRIVE<n>``."""
    return f"DRIVE{node}"


# --------------------------------------------------------------------------------------------
# J1939 identifiers
# --------------------------------------------------------------------------------------------

PGN_ACC = 0xF02D  # 61485, Acceleration Sensor
PGN_ARI = 0xF02A  # 61482, Angular Rate Information
DEFAULT_IMU_SOURCE_ADDRESS = 0x80
DEFAULT_IMU_PRIORITY = 2


def j1939_frame_id(priority: int, pgn: int, source_address: int) -> int:
    """29-bit J1939 id = priority << 26 | PGN << 8 | source address (PDU2 PGNs)."""
    if not 0 <= priority <= 7:
        raise ValueError(f"J1939 priority {priority} not in 0..7")
    if not 0 <= pgn <= 0x3FFFF:
        raise ValueError(f"J1939 PGN {pgn:#x} not in 0..0x3FFFF")
    if not 0 <= source_address <= 0xFD:
        raise ValueError(f"J1939 source address {source_address:#x} not in 0..0xFD")
    return priority << 26 | pgn << 8 | source_address


def j1939_split_id(frame_id: int) -> tuple[int, int, int]:
    """(priority, PGN, source address) of a 29-bit id; PDU1 PGNs drop the destination byte."""
    pgn = (frame_id >> 8) & 0x3FFFF
    if ((pgn >> 8) & 0xFF) < 240:
        pgn &= 0x3FF00
    return (frame_id >> 26) & 0x7, pgn, frame_id & 0xFF


# --------------------------------------------------------------------------------------------
# Enumerations and CiA 402 helpers
# --------------------------------------------------------------------------------------------


class FigureOfMerit(enum.IntEnum):
    """J1939 2-bit figure of merit of one IMU axis."""

    FULLY_FUNCTIONAL = 0
    DEGRADED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class NmtCommand(enum.IntEnum):
    """CANopen NMT command specifier (byte 0 of the NMT frame)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """CANopen heartbeat state byte."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class Controlword(enum.IntEnum):
    """CiA 402 controlword commands (fault reset acts on the rising edge of bit 7)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


class StatuswordBit(enum.IntFlag):
    """CiA 402 statusword bits."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # 0 = quick stop active
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    TARGET_FOLLOWED = 1 << 12  # in CSP: 1 = the drive follows the target position
    FOLLOWING_ERROR = 1 << 13  # in CSP


class DriveState(enum.Enum):
    """CiA 402 power state machine state, from the statusword."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"
    UNKNOWN = "unknown"


# (mask, value, state), CiA 402 table of statusword patterns.
_STATUSWORD_PATTERNS: tuple[tuple[int, int, DriveState], ...] = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

_CANONICAL_STATUSWORD = {state: value for _, value, state in _STATUSWORD_PATTERNS}


def drive_state_from_statusword(statusword: int) -> DriveState:
    """CiA 402 state of a statusword (``DriveState.UNKNOWN`` for patterns outside the table)."""
    for mask, value, state in _STATUSWORD_PATTERNS:
        if statusword & mask == value:
            return state
    return DriveState.UNKNOWN


def statusword_following_error(statusword: int) -> bool:
    """Bit 13: following error (CSP mode)."""
    return bool(statusword & StatuswordBit.FOLLOWING_ERROR)


def statusword_for_state(state: DriveState, *, voltage_enabled: bool = True,
                         target_reached: bool = False, following_error: bool = False,
                         target_followed: bool = True) -> int:
    """A statusword that a drive in ``state`` sends (for emulators and tests).

    ``target_followed``: bit 12 in "operation enabled" (CSP: the drive follows the target
    position; a drive in another mode or ignoring the target clears it)."""
    if state is DriveState.UNKNOWN:
        raise ValueError("no statusword encodes DriveState.UNKNOWN")
    word = _CANONICAL_STATUSWORD[state]
    if voltage_enabled and state not in (DriveState.NOT_READY_TO_SWITCH_ON,
                                         DriveState.SWITCH_ON_DISABLED):
        word |= StatuswordBit.VOLTAGE_ENABLED
    if target_reached:
        word |= StatuswordBit.TARGET_REACHED
    if target_followed and state is DriveState.OPERATION_ENABLED:
        word |= StatuswordBit.TARGET_FOLLOWED
    if following_error:
        word |= StatuswordBit.FOLLOWING_ERROR
    return int(word)


def controlword_toward_operation_enabled(state: DriveState, previous_controlword: int = 0) -> int:
    """Next controlword on the way to "operation enabled" from ``state``.

    A fault is reset by a rising edge of bit 7, so in FAULT this alternates between
    FAULT_RESET and DISABLE_VOLTAGE depending on ``previous_controlword``.
    """
    if state is DriveState.FAULT:
        if previous_controlword & Controlword.FAULT_RESET:
            return int(Controlword.DISABLE_VOLTAGE)
        return int(Controlword.FAULT_RESET)
    return int({
        DriveState.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
        DriveState.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
        DriveState.SWITCHED_ON: Controlword.ENABLE_OPERATION,
        DriveState.OPERATION_ENABLED: Controlword.ENABLE_OPERATION,
        DriveState.QUICK_STOP_ACTIVE: Controlword.DISABLE_VOLTAGE,
    }.get(state, Controlword.DISABLE_VOLTAGE))


class FirmwareState(enum.IntEnum):
    """Lifecycle state reported in FW_STATUS (after ros2_control's lifecycle)."""

    UNCONFIGURED = 0
    CONFIGURED = 1  # states readable, no commands
    ACTIVE = 2  # commands flow
    FAULT = 3  # safe: drives held / disabled
    FINALIZED = 4


def _choices(enum_type: type[enum.IntEnum]) -> dict[int, str]:
    return {int(member): member.name.lower() for member in enum_type}


# --------------------------------------------------------------------------------------------
# Signal builders
# --------------------------------------------------------------------------------------------

_DEG = math.pi / 180.0
CONTROL_PERIOD_MS = 5  # the firmware's control step (200 Hz): SYNC, RPDO1, TPDO1, IMU frames
FW_STATUS_FRAME_ID = 0x680
DEFAULT_DRIVE_NODES: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
DEFAULT_FIRMWARE_NODE_ID = 127
"""CANopen node id of the firmware's heartbeat (0x700 + id); must differ from every drive's."""

IMU_AXIS_MAP: Mapping[str, str] = {
    "lateral_acceleration": "f_x",
    "longitudinal_acceleration": "f_y",
    "vertical_acceleration": "f_z",
    "pitch_rate": "omega_x",
    "roll_rate": "omega_y",
    "yaw_rate": "omega_z",
}
"""J1939 IMU signal -> our vehicle-frame quantity (x right, y forward, z up); same signs."""


def _j1939_u16(name: str, start_bit: int, scale: float, offset: float, unit: str,
               comment: str) -> Signal:
    """J1939 16-bit measurement: valid raw 0..0xFAFF, 0xFB00..0xFFFF reserved/error/n.a."""
    return Signal(name, start_bit, 16, False, scale, offset, unit,
                  minimum=offset, maximum=round(offset + 0xFAFF * scale, 9), comment=comment,
                  invalid_raw=(0xFB00, 0xFFFF))


def _j1939_fom(axis: str, start_bit: int) -> Signal:
    return Signal(f"{axis}_fom", start_bit, 2, False, 1, 0, "", 0, 3,
                  f"figure of merit of {axis}", choices=_choices(FigureOfMerit))


def _j1939_latency(start_bit: int) -> Signal:
    return Signal("measurement_latency", start_bit, 8, False, 0.0005, 0, "s", 0, 0.125,
                  "age of the measurement when sent, 0.5 ms per bit; 0xFB..0xFF: n.a.",
                  invalid_raw=(0xFB, 0xFF))


def _uint(name: str, start_bit: int, length_bits: int, comment: str,
          choices: Mapping[int, str] | None = None, maximum: int | None = None) -> Signal:
    top = (1 << length_bits) - 1 if maximum is None else maximum
    return Signal(name, start_bit, length_bits, False, 1, 0, "", 0, top, comment, choices)


_POSITION_LSB_M = 1e-6


def _position(name: str, comment: str) -> Signal:
    return Signal(name, 0, 32, True, _POSITION_LSB_M, 0, "m",
                  -(2 ** 31) * _POSITION_LSB_M, (2 ** 31 - 1) * _POSITION_LSB_M, comment)


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------

FIRMWARE = "AAC"
IMU = "IMU"
_DRIVE = "{drive}"


def _imu_messages(source_address: int, priority: int) -> list[MessageDef]:
    acc_scale, acc_offset = 0.01, -320.0
    acc = MessageDef(
        name="ACC", frame_id=j1939_frame_id(priority, PGN_ACC, source_address), is_extended=True,
        dlc=8, cycle_time_ms=CONTROL_PERIOD_MS, senders=(IMU,), receivers=(FIRMWARE,),
        unused_bits_ones=True,
        comment="J1939 Acceleration Sensor (PGN 61485): specific force in the vehicle frame",
        signals=(
            _j1939_u16("lateral_acceleration", 0, acc_scale, acc_offset, "m/s^2",
                       "our f_x, positive to the right"),
            _j1939_u16("longitudinal_acceleration", 16, acc_scale, acc_offset, "m/s^2",
                       "our f_y, positive forward"),
            _j1939_u16("vertical_acceleration", 32, acc_scale, acc_offset, "m/s^2",
                       "our f_z, positive up (+9.81 at rest)"),
            _j1939_fom("lateral_acceleration", 48),
            _j1939_fom("longitudinal_acceleration", 50),
            _j1939_fom("vertical_acceleration", 52),
            _j1939_latency(56),
        ))
    rate_scale, rate_offset = _DEG / 128.0, -250.0 * _DEG
    wire = " (wire: 1/128 deg/s per bit, offset -250 deg/s)"
    ari = MessageDef(
        name="ARI", frame_id=j1939_frame_id(priority, PGN_ARI, source_address), is_extended=True,
        dlc=8, cycle_time_ms=CONTROL_PERIOD_MS, senders=(IMU,), receivers=(FIRMWARE,),
        unused_bits_ones=True,
        comment="J1939 Angular Rate Information (PGN 61482), in rad/s",
        signals=(
            _j1939_u16("pitch_rate", 0, rate_scale, rate_offset, "rad/s",
                       "our omega about x, positive nose up" + wire),
            _j1939_u16("roll_rate", 16, rate_scale, rate_offset, "rad/s",
                       "our omega about y, positive right side down" + wire),
            _j1939_u16("yaw_rate", 32, rate_scale, rate_offset, "rad/s",
                       "our omega about z, positive turning left" + wire),
            _j1939_fom("pitch_rate", 48),
            _j1939_fom("roll_rate", 50),
            _j1939_fom("yaw_rate", 52),
            _j1939_latency(56),
        ))
    return [acc, ari]


def _nmt(receivers: tuple[str, ...]) -> MessageDef:
    return MessageDef(
        name="NMT", frame_id=0x000, is_extended=False, dlc=2, cycle_time_ms=None,
        senders=(FIRMWARE,), receivers=receivers, comment="CANopen NMT node control",
        signals=(
            _uint("command", 0, 8, "NMT command specifier", _choices(NmtCommand)),
            _uint("target_node", 8, 8, "node id addressed, 0 = all nodes", maximum=127),
        ))


def _sync(receivers: tuple[str, ...]) -> MessageDef:
    return MessageDef(
        name="SYNC", frame_id=0x080, is_extended=False, dlc=0, cycle_time_ms=CONTROL_PERIOD_MS,
        senders=(FIRMWARE,), receivers=receivers, signals=(),
        comment="CANopen SYNC: drives latch RPDO1 targets and send TPDO1")


RPDO1 = NodeTemplate(
    kind="RPDO1", base_id=0x200, dlc=6, cycle_time_ms=CONTROL_PERIOD_MS,
    senders=(FIRMWARE,), receivers=(_DRIVE,),
    comment="CiA 402 CSP command to {drive}: target leg length and controlword",
    signals=(
        _position("target_position", "target leg length, 1e-6 m per bit"),
        _uint("controlword", 32, 16, "CiA 402 controlword"),
    ))

TPDO1 = NodeTemplate(
    kind="TPDO1", base_id=0x180, dlc=6, cycle_time_ms=CONTROL_PERIOD_MS,
    senders=(_DRIVE,), receivers=(FIRMWARE,),
    comment="CiA 402 feedback of {drive} after each SYNC: actual leg length and statusword",
    signals=(
        _position("actual_position", "actual leg length, 1e-6 m per bit"),
        _uint("statusword", 32, 16, "CiA 402 statusword"),
    ))

HEARTBEAT = NodeTemplate(
    kind="HEARTBEAT", base_id=0x700, dlc=1, cycle_time_ms=100,
    senders=(_DRIVE,), receivers=(FIRMWARE,), comment="CANopen heartbeat of {drive}",
    signals=(_uint("state", 0, 8, "NMT state", _choices(NmtState)),))

EMCY = NodeTemplate(
    kind="EMCY", base_id=0x080, dlc=8, cycle_time_ms=None,
    senders=(_DRIVE,), receivers=(FIRMWARE,), comment="CANopen emergency of {drive}",
    signals=(
        _uint("error_code", 0, 16, "CiA 301 emergency error code, 0 = error reset"),
        _uint("error_register", 16, 8, "object 0x1001 error register"),
        _uint("manufacturer_specific", 24, 40, "manufacturer-specific error field"),
    ))

def _sdo_signals() -> tuple[Signal, ...]:
    return (_uint("command", 0, 8, "SDO command specifier (CiA 301)"),
            _uint("index", 8, 16, "object index (initiate / abort frames)"),
            _uint("subindex", 24, 8, "object sub-index (initiate / abort frames)"),
            _uint("data", 32, 32, "expedited data or abort code (little-endian)"))


SDO_RX = NodeTemplate(
    kind="SDO_RX", base_id=0x600, dlc=8, cycle_time_ms=None,
    senders=(FIRMWARE,), receivers=(_DRIVE,),
    comment="CANopen SDO request to {drive} (bring-up only)", signals=_sdo_signals())

SDO_TX = NodeTemplate(
    kind="SDO_TX", base_id=0x580, dlc=8, cycle_time_ms=None,
    senders=(_DRIVE,), receivers=(FIRMWARE,),
    comment="CANopen SDO response of {drive} (bring-up only)", signals=_sdo_signals())

NODE_TEMPLATES: tuple[NodeTemplate, ...] = (EMCY, TPDO1, SDO_TX, RPDO1, SDO_RX, HEARTBEAT)


def tpdo1_with_layout(node: int, position_bit: int, statusword_bit: int, dlc: int) -> MessageDef:
    """TPDO1 of ``node`` with its two signals where the drive's mapping puts them (other mapped
    bytes carry no signal); overlaps or a signal beyond ``dlc`` raise ValueError."""
    base = TPDO1.for_node(node)
    position, statusword = base.signal("actual_position"), base.signal("statusword")
    return dataclasses.replace(
        base, dlc=dlc, signals=(dataclasses.replace(position, start_bit=position_bit),
                                dataclasses.replace(statusword, start_bit=statusword_bit)))


def _firmware_heartbeat(node: int, receivers: tuple[str, ...]) -> MessageDef:
    if not 1 <= node <= 127:
        raise ValueError(f"firmware node id {node} not in 1..127")
    return MessageDef(
        name="FW_HEARTBEAT", frame_id=0x700 + node, is_extended=False, dlc=1, cycle_time_ms=100,
        senders=(FIRMWARE,), receivers=receivers,
        comment=f"CANopen heartbeat of the firmware (node {node}); the drives consume it (0x1016)",
        signals=(_uint("state", 0, 8, "NMT state", _choices(NmtState)),))

MU_ESTIMATE_LSB = 0.001


def _firmware_status(frame_id: int) -> MessageDef:
    return MessageDef(
        name="FW_STATUS", frame_id=frame_id, is_extended=False, dlc=8, cycle_time_ms=100,
        senders=(FIRMWARE,), receivers=(), comment="state of the compensation firmware",
        signals=(
            _uint("lifecycle_state", 0, 8, "firmware lifecycle state", _choices(FirmwareState)),
            _uint("fault_code", 8, 8, "latest fault, 0 = none"),
            _uint("cycle_counter", 16, 16,
                  "control cycles modulo 65536 (send count % 65536; unwrap by difference)"),
            _uint("overrun_count", 32, 16,
                  "control cycles that missed their deadline, saturating at 65535"),
            Signal("mu_estimate", 48, 16, False, MU_ESTIMATE_LSB, 0, "", 0,
                   0xFFFE * MU_ESTIMATE_LSB,
                   "required friction |f_t|/f_n, 0.001 per bit; 0xFFFF = not available",
                   invalid_raw=(0xFFFF, 0xFFFF)),
        ))


class MessageTable:
    """The messages of one bus, looked up by name, by kind + node or by frame id."""

    def __init__(self, messages: Iterable[MessageDef]):
        self.messages: tuple[MessageDef, ...] = tuple(messages)
        self._by_name: dict[str, MessageDef] = {}
        self._by_frame: dict[tuple[int, bool], MessageDef] = {}
        self._by_kind: dict[str, dict[int | None, MessageDef]] = {}
        for message in self.messages:
            if message.name in self._by_name:
                raise ValueError(f"duplicate message name {message.name}")
            key = (message.frame_id, message.is_extended)
            if key in self._by_frame:
                raise ValueError(f"messages {self._by_frame[key].name} and {message.name} "
                                 f"share id {message.frame_id:#x}")
            self._by_name[message.name] = message
            self._by_frame[key] = message
            self._by_kind.setdefault(message.kind, {})[message.node] = message

    def __iter__(self) -> Iterator[MessageDef]:
        return iter(self.messages)

    def __len__(self) -> int:
        return len(self.messages)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name or name in self._by_kind

    @property
    def nodes(self) -> tuple[int, ...]:
        """Drive node ids present in the table, sorted."""
        return tuple(sorted({m.node for m in self.messages if m.node is not None}))

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(self._by_kind)

    def get(self, name: str, node: int | None = None) -> MessageDef:
        """Message by full name ("RPDO1_3") or by kind and node ("RPDO1", node=3)."""
        if node is None:
            message = self._by_name.get(name)
            if message is not None:
                return message
            per_node = self._by_kind.get(name)
            if per_node is not None:
                raise KeyError(f"message {name} exists per node {sorted(per_node)}: give node=")
            raise KeyError(f"unknown message {name!r}")
        per_node = self._by_kind.get(name)
        if per_node is None:
            raise KeyError(f"unknown message kind {name!r}")
        message = per_node.get(node)
        if message is None:
            if None in per_node:
                raise KeyError(f"message {name} belongs to no node (got node={node})")
            raise KeyError(f"message {name} has no node {node} (nodes {sorted(per_node)})")
        return message

    def per_node(self, kind: str) -> dict[int, MessageDef]:
        """{node: message} of one per-node kind."""
        return {n: m for n, m in self._by_kind.get(kind, {}).items() if n is not None}

    def lookup(self, frame_id: int, is_extended: bool) -> MessageDef | None:
        """Message with this exact id, or None."""
        return self._by_frame.get((frame_id, is_extended))

    def frame_id(self, name: str, node: int | None = None) -> int:
        """Arbitration id of a message (``frame_id("RPDO1", 3) == 0x203``)."""
        return self.get(name, node).frame_id


def build_table(*, drive_nodes: Iterable[int] = DEFAULT_DRIVE_NODES,
                imu_source_address: int = DEFAULT_IMU_SOURCE_ADDRESS,
                imu_priority: int = DEFAULT_IMU_PRIORITY,
                firmware_status_id: int = FW_STATUS_FRAME_ID,
                firmware_node_id: int = DEFAULT_FIRMWARE_NODE_ID,
                tpdo1_layouts: Mapping[int, tuple[int, int, int]] | None = None) -> MessageTable:
    """The project's message table for the given drive node ids, IMU J1939 address and the
    firmware's own CANopen node id (its heartbeat; must not be a drive's id).

    ``tpdo1_layouts``: {node: (position bit, statusword bit, DLC)} for drives whose TPDO1
    mapping (read back at bring-up) differs from the template's [position, statusword]."""
    nodes = tuple(drive_nodes)
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"duplicate drive node ids in {nodes}")
    if firmware_node_id in nodes:
        raise ValueError(f"firmware node id {firmware_node_id} is also a drive's node id")
    messages = _imu_messages(imu_source_address, imu_priority)
    drives = tuple(drive_bus_node_name(node) for node in nodes)
    messages += [_nmt(drives), _sync(drives)]
    layouts = dict(tpdo1_layouts or {})
    for template in NODE_TEMPLATES:
        for node in nodes:
            if template is TPDO1 and node in layouts:
                messages.append(tpdo1_with_layout(node, *layouts[node]))
            else:
                messages.append(template.for_node(node))
    messages.append(_firmware_status(firmware_status_id))
    messages.append(_firmware_heartbeat(firmware_node_id, drives))
    return MessageTable(messages)


DEFAULT_TABLE: MessageTable = build_table()
"""Drives 1..6, IMU at J1939 source address 0x80, priority 2, FW_STATUS at 0x680."""
