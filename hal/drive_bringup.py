"""Bring-up of the CiA 402 leg drives over SDO, before the cyclic loop (canopen package).

Outside the cyclic path: the firmware's lean SYNC / RPDO1 / TPDO1 path (:mod:`hal.actuators`)
never waits for anything; everything that does wait (SDO request -> response) happens here,
once per drive, while the drives are pre-operational. The object dictionary comes from the EDS
shipped with the project (``bus/eds/aac_drive.eds``, or ``eds`` in the configuration for a
vendor's own file); transport is canopen's SDO client (timeout ``sdo_timeout_s``, ``sdo_retries``
attempts) on a :class:`canopen.Network` that a *session* provides:

- onboard / across processes: :func:`notifier_session` -- a canopen Network on the firmware's
  own python-can bus, with a python-can Notifier that runs only while the SDO exchange does (the
  cyclic loop's ``bus.recv(0)`` then has the bus to itself again);
- in the lockstep HIL: ``hil.drive_node.DriveBank.sdo_session`` -- the emulated drives' SDO servers
  answer synchronously (no thread, no wall-clock wait: the HIL stays deterministic).

Per drive (:meth:`DriveBringup.bring_up`, the table :data:`DCF_STEPS` in docs/DRIVES.md):

1. identity: 0x1000 device type, profile 402 (low 16 bits 0x0192); 0x1018:1 vendor and :2
   product when configured (non-zero), so that a swapped or foreign node is caught;
2. unless ``configure = false`` (``aac firmware --no-configure``): write and read back every
   entry of the drive's DCF (:meth:`DriveBringup.dcf`): 0x6060 = 8 (CSP), RPDO1 / TPDO1 mapping
   (disable the PDO through its COB-ID bit 31, count 0, entries, count, synchronous transmission
   type 1, enable), 0x1017 producer heartbeat, 0x1016:1 consumer of the firmware's heartbeat,
   0x607D software limits = the leg stroke (drive units), 0x6065 / 0x6066 following error window /
   time-out, 0x60C2 interpolation period = the control period, 0x6007 abort connection option;
3. checks, always (configured or not): 0x6061 == 8; RPDO1 maps exactly [0x607A target, 0x6040
   controlword] (what the firmware sends), synchronous; TPDO1 maps 0x6064 (32 bit) and 0x6041
   (16 bit) at byte boundaries in any order (the firmware decodes the order read back, see
   :class:`TpdoLayout`), transmission type 1; 0x1017 > 0 (the firmware derives its heartbeat
   time-out from it); the position units: 0x6092 feed constant / the screw lead = the bus's
   1e6 units per metre (``units_check = "feed_constant"``).

Every failure raises :class:`DriveBringupError` naming the node, its leg, the object
(index:sub), what was expected, and for an SDO abort the code and its CiA 301 meaning; an
object the drive lacks (abort 0x06020000 / 0x06090011) is reported as such, never skipped.
Non-critical differences found without configuring (limits, following error, consumer
heartbeat, interpolation period, abort option) are ``warnings`` of the :class:`DriveReport`.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterator, NamedTuple, Sequence

import can

import bus as _bus_package
from bus.messages import DEFAULT_FIRMWARE_NODE_ID

__all__ = ["DriveBringupParams", "DriveBringupError", "DriveReport", "DriveBringup", "TpdoLayout",
           "DcfEntry", "EDS_PATH", "POSITION_UNITS_PER_M", "abort_text", "notifier_session",
           "SdoSession", "MODE_CSP", "OPTIONAL_OBJECTS", "load_object_dictionary",
           "BringupSequencer", "DrivesMissing"]

EDS_PATH = Path(_bus_package.__file__).with_name("eds") / "aac_drive.eds"
"""The EDS of the emulated drive (CiA 402 objects the firmware uses, factory-fresh defaults)."""

POSITION_UNITS_PER_M = 1_000_000
"""Position units the bus carries (bus.messages: int32, 1e-6 m per unit)."""

MODE_CSP = 8
_PROFILE_402 = 0x0192
_OBJ_TARGET, _OBJ_CONTROLWORD = 0x607A, 0x6040
_OBJ_POSITION, _OBJ_STATUSWORD = 0x6064, 0x6041
_PDO_DISABLED = 0x80000000
_SYNCHRONOUS = 1

# CiA 301 SDO abort codes (canopen's table, completed: 0x0800002x are common on drives)
_ABORT_TEXT = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "client/server command specifier not valid or unknown",
    0x05040005: "out of memory",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed the PDO length",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility in the device",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06070012: "data type does not match, length of service parameter too high",
    0x06070013: "data type does not match, length of service parameter too low",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter (download only)",
    0x06090031: "value of parameter written too high",
    0x06090032: "value of parameter written too low",
    0x06090036: "maximum value is less than minimum value",
    0x060A0023: "resource not available: SDO connection",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred or stored because of local control",
    0x08000022: "data cannot be transferred or stored because of the present device state",
    0x08000023: "object dictionary dynamic generation fails or no object dictionary is present",
    0x08000024: "no data available",
}
_MISSING_OBJECT_CODES = (0x06020000, 0x06090011)
OPTIONAL_OBJECTS = (0x1016, 0x6007, 0x6065, 0x6066, 0x60C2)
"""Objects a drive may lack: reported as a warning (the firmware's own supervision covers
them: heartbeat time-out, following window); every other object missing is an error."""


def abort_text(code: int) -> str:
    """CiA 301 meaning of an SDO abort code ("unknown abort code" for codes outside the table)."""
    return _ABORT_TEXT.get(int(code), "unknown abort code")


@dataclass(frozen=True)
class DriveBringupParams:
    """The ``[firmware.drives]`` section: what the firmware writes into and checks on each drive.

    Units: times in ms where the CANopen object holds ms, lengths in m (converted to the drive's
    units, 1e6 per metre). See docs/DRIVES.md for the full table of writes.
    """

    configure: bool = True
    """Write the DCF entries (False, or ``aac firmware --no-configure``: drives configured by
    other means; the read-back checks still run)."""
    firmware_node_id: int = DEFAULT_FIRMWARE_NODE_ID
    """The firmware's own node id: its heartbeat is 0x700 + this (must not be a drive's id)."""
    firmware_heartbeat_ms: int = 100
    """Period of the firmware's heartbeat [ms]."""
    heartbeat_producer_ms: int = 100
    """0x1017 written into each drive [ms]."""
    heartbeat_consumer_ms: int = 300
    """0x1016:1 written into each drive: the drive's time-out on the firmware's heartbeat [ms]
    (3 x its period); on expiry the drive does what 0x6007 says."""
    heartbeat_timeout_factor: float = 3.5
    """The firmware's time-out on a drive's heartbeat = this x the drive's 0x1017 read back."""
    vendor_id: int = 0
    """0x1018:1 expected (0: not checked)."""
    product_code: int = 0
    """0x1018:2 expected (0: not checked)."""
    units_check: str = "feed_constant"
    """"feed_constant": 0x6092 feed / shaft revolutions divided by ``screw_lead_m`` must give
    1e6 units per metre; "none": the integrator has verified the units by other means."""
    screw_lead_m: float = 0.005
    """Travel of the leg per revolution of the drive's shaft [m] (the actuator's data sheet)."""
    following_error_window_m: float = 0.05
    """0x6065 [m]; also the firmware's own window on |commanded - actual|."""
    following_error_timeout_ms: int = 100
    """0x6066 [ms]; also the time the firmware allows outside its window."""
    abort_connection_option: int = 3
    """0x6007 when the firmware's heartbeat is lost: 0 none, 1 fault, 2 disable voltage,
    3 quick stop (default: the legs stop under control rather than sag unpowered)."""
    sdo_timeout_s: float = 0.3
    """Time-out of one SDO response [s]."""
    sdo_retries: int = 3
    """Attempts per SDO request before it is an error."""
    boot_retry_s: float = 1.0
    """Re-send NMT reset communication this often to drives not seen yet [s]."""
    bringup_timeout_s: float = 10.0
    """All drives must have booted and been configured within this [s] (else: drives missing)."""
    max_start_distance_m: float = 0.05
    """Refuse to enable when the pose of the measured legs lies farther than this from neutral
    (position; forward kinematics) [m]."""
    max_start_tilt_rad: float = 0.2
    """... or is tilted more than this from neutral [rad]."""
    eds: str = ""
    """Path of the drives' EDS ("" = the shipped bus/eds/aac_drive.eds)."""

    def __post_init__(self) -> None:
        ints = {"firmware_node_id": (1, 127), "firmware_heartbeat_ms": (1, 65535),
                "heartbeat_producer_ms": (1, 65535), "heartbeat_consumer_ms": (1, 65535),
                "vendor_id": (0, 0xFFFFFFFF), "product_code": (0, 0xFFFFFFFF),
                "following_error_timeout_ms": (0, 65535), "abort_connection_option": (0, 3),
                "sdo_retries": (1, 10)}
        for name, (lo, hi) in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise ValueError(f"firmware.drives.{name} must be an integer in [{lo}, {hi}], "
                                 f"got {value!r}")
        for name in ("heartbeat_timeout_factor", "screw_lead_m", "following_error_window_m",
                     "sdo_timeout_s", "boot_retry_s", "bringup_timeout_s", "max_start_distance_m",
                     "max_start_tilt_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (math.isfinite(value) and value > 0):
                raise ValueError(f"firmware.drives.{name} must be a finite number > 0, got {value!r}")
        if self.heartbeat_timeout_factor < 1.5:
            raise ValueError("firmware.drives.heartbeat_timeout_factor must be >= 1.5 "
                             f"(one late heartbeat is no loss), got {self.heartbeat_timeout_factor!r}")
        if self.heartbeat_consumer_ms <= self.firmware_heartbeat_ms:
            raise ValueError("firmware.drives.heartbeat_consumer_ms must exceed "
                             "firmware_heartbeat_ms (the drives would time out between beats)")
        if self.units_check not in ("feed_constant", "none"):
            raise ValueError(f"firmware.drives.units_check must be 'feed_constant' or 'none', "
                             f"got {self.units_check!r}")
        if self.eds and not Path(self.eds).is_file():
            raise ValueError(f"firmware.drives.eds: no such file {self.eds!r}")

    @property
    def eds_path(self) -> Path:
        return Path(self.eds) if self.eds else EDS_PATH


class DriveBringupError(Exception):
    """A drive failed its bring-up: names the node, its leg, the object and why.

    ``kind``: "abort" (SDO abort; ``abort_code``), "missing" (the drive lacks the object),
    "timeout" (no SDO response), "mismatch" (a read-back or a check failed).
    """

    def __init__(self, node: int, leg: int, kind: str, what: str, index: int | None = None,
                 subindex: int | None = None, abort_code: int | None = None) -> None:
        self.node, self.leg, self.kind = node, leg, kind
        self.index, self.subindex, self.abort_code = index, subindex, abort_code
        where = f" at 0x{index:04X}:{subindex:02X}" if index is not None else ""
        abort = (f": SDO abort 0x{abort_code:08X} ({abort_text(abort_code)})"
                 if abort_code is not None else "")
        self.what = what
        super().__init__(f"drive node {node} (leg {leg}): {what}{where}{abort}")


class TpdoLayout(NamedTuple):
    """Where TPDO1 carries the actual position (int32) and the statusword (uint16): bit offsets
    in the frame and its length in bytes, as the drive's 0x1A00 mapping says."""

    position_bit: int
    statusword_bit: int
    dlc: int

    @classmethod
    def standard(cls) -> "TpdoLayout":
        """The message table's TPDO1: [position, statusword], 6 bytes."""
        return cls(0, 32, 6)


class DcfEntry(NamedTuple):
    """One write of a drive's configuration (a DCF line): object, value, why."""

    index: int
    subindex: int
    value: int
    comment: str


@dataclass
class DriveReport:
    """What the bring-up of one drive wrote, read and found."""

    node: int
    leg: int
    written: list[DcfEntry] = field(default_factory=list)
    read: dict[tuple[int, int], int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    tpdo_layout: TpdoLayout = TpdoLayout.standard()
    heartbeat_producer_ms: int = 0
    sdo_requests: int = 0


SdoSession = Callable[[], ContextManager[Any]]
"""A callable returning a context manager that yields a connected :class:`canopen.Network`."""


@contextlib.contextmanager
def notifier_session(bus: can.BusABC, poll_s: float = 0.01) -> Iterator[Any]:
    """A canopen Network on ``bus`` with a Notifier that lives only inside the ``with``.

    The frames the Notifier takes meanwhile are lost to the cyclic loop's receiver; the
    bring-up runs before the loop commands anything, and drives whose boot-up was missed are
    asked again (NMT reset communication) by the firmware.
    """
    import canopen

    network = canopen.Network(bus)
    notifier = can.Notifier(bus, [canopen.network.MessageListener(network)], timeout=poll_s)
    try:
        yield network
    finally:
        notifier.stop(timeout=1.0)


_OD_CACHE: dict[tuple[str, int], Any] = {}


def load_object_dictionary(path: str | Path, node: int, private: bool = False):
    """The object dictionary of the EDS at ``path`` for ``node`` (canopen.import_od, parsed once
    per file and node; ``private``: a copy the caller may change, e.g. an emulated drive's)."""
    import copy

    import canopen

    key = (str(path), int(node))
    od = _OD_CACHE.get(key)
    if od is None:
        od = _OD_CACHE[key] = canopen.import_od(str(path), node)
    return copy.deepcopy(od) if private else od


def _interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 (value, index): period = value x 10^index s, value in 1..255."""
    for index in (-3, -4, -5, -6):
        value = period_s / 10.0 ** index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return int(round(value)), index
    raise ValueError(f"control period {period_s!r} s cannot be written to 0x60C2 "
                     "(value 1..255 x 10^-3..-6 s)")


class DriveBringup:
    """Configures and checks the drives ``node_ids`` (leg order) for a stroke and control period.

    ``stroke_m`` = (leg_min, leg_max) [m]; ``period_s`` the control period (0x60C2).
    """

    def __init__(self, params: DriveBringupParams, node_ids: Sequence[int],
                 stroke_m: tuple[float, float], period_s: float) -> None:
        self.params = params
        self.node_ids = tuple(node_ids)
        if params.firmware_node_id in self.node_ids:
            raise ValueError(f"firmware.drives.firmware_node_id {params.firmware_node_id} is "
                             f"also a drive's node id ({list(self.node_ids)})")
        self.stroke_m = (float(stroke_m[0]), float(stroke_m[1]))
        self.period_s = float(period_s)
        self.interpolation = _interpolation_period(period_s)
        self._between: Callable[[], None] | None = None
        self.reports: dict[int, DriveReport] = {}

    # ------------------------------------------------------------------ the DCF
    def dcf(self, node: int) -> list[DcfEntry]:
        """The writes of drive ``node``'s configuration, in order (docs/DRIVES.md's table)."""
        p = self.params
        lo, hi = (round(v * POSITION_UNITS_PER_M) for v in self.stroke_m)
        value, index = self.interpolation
        rpdo_cob, tpdo_cob = 0x200 + node, 0x180 + node
        return [
            DcfEntry(0x6060, 0, MODE_CSP, "modes of operation: cyclic synchronous position"),
            DcfEntry(0x1400, 1, _PDO_DISABLED | rpdo_cob, "RPDO1 off while it is mapped"),
            DcfEntry(0x1600, 0, 0, "RPDO1 mapping: clear"),
            DcfEntry(0x1600, 1, _OBJ_TARGET << 16 | 0x20, "RPDO1 bytes 0-3: target position"),
            DcfEntry(0x1600, 2, _OBJ_CONTROLWORD << 16 | 0x10, "RPDO1 bytes 4-5: controlword"),
            DcfEntry(0x1600, 0, 2, "RPDO1 mapping: two objects"),
            DcfEntry(0x1400, 2, _SYNCHRONOUS, "RPDO1 synchronous: acted on at the next SYNC"),
            DcfEntry(0x1400, 1, rpdo_cob, "RPDO1 on"),
            DcfEntry(0x1800, 1, _PDO_DISABLED | tpdo_cob, "TPDO1 off while it is mapped"),
            DcfEntry(0x1A00, 0, 0, "TPDO1 mapping: clear"),
            DcfEntry(0x1A00, 1, _OBJ_POSITION << 16 | 0x20, "TPDO1 bytes 0-3: position actual"),
            DcfEntry(0x1A00, 2, _OBJ_STATUSWORD << 16 | 0x10, "TPDO1 bytes 4-5: statusword"),
            DcfEntry(0x1A00, 0, 2, "TPDO1 mapping: two objects"),
            DcfEntry(0x1800, 2, _SYNCHRONOUS, "TPDO1 synchronous: sent after every SYNC"),
            DcfEntry(0x1800, 1, tpdo_cob, "TPDO1 on"),
            DcfEntry(0x1017, 0, p.heartbeat_producer_ms, "producer heartbeat time [ms]"),
            DcfEntry(0x1016, 1, p.firmware_node_id << 16 | p.heartbeat_consumer_ms,
                     "consumer heartbeat: the firmware's node id << 16 | time-out [ms]"),
            DcfEntry(0x607D, 1, lo, "software position limit min = leg stroke min [1e-6 m]"),
            DcfEntry(0x607D, 2, hi, "software position limit max = leg stroke max [1e-6 m]"),
            DcfEntry(0x6065, 0, round(p.following_error_window_m * POSITION_UNITS_PER_M),
                     "following error window [1e-6 m]"),
            DcfEntry(0x6066, 0, p.following_error_timeout_ms, "following error time-out [ms]"),
            DcfEntry(0x60C2, 1, value, "interpolation time period value"),
            DcfEntry(0x60C2, 2, index, "interpolation time index (10^index s)"),
            DcfEntry(0x6007, 0, p.abort_connection_option,
                     "abort connection option (firmware heartbeat lost)"),
        ]

    # ------------------------------------------------------------------ SDO primitives
    def _od(self, node: int):
        return load_object_dictionary(self.params.eds_path, node)

    def _variable(self, remote, index: int, sub: int, report: DriveReport):
        var = remote.object_dictionary.get_variable(index, sub)
        if var is None:
            raise DriveBringupError(report.node, report.leg, "missing",
                                    "object not in the EDS the firmware uses", index, sub)
        return var

    def _transfer(self, request):
        """``request()`` again when it failed without an answer from the drive (canopen's own
        retries cover a lost request; this covers a late answer to an earlier attempt that
        arrives as an "unexpected response"): at most ``sdo_retries`` transfers. Reads and these
        writes are idempotent."""
        from canopen.sdo.exceptions import SdoCommunicationError

        for attempt in range(self.params.sdo_retries):
            try:
                return request()
            except SdoCommunicationError:
                if attempt + 1 == self.params.sdo_retries:
                    raise

    def _read(self, remote, index: int, sub: int, report: DriveReport, what: str) -> int:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        var = self._variable(remote, index, sub, report)
        report.sdo_requests += 1
        if self._between is not None:
            self._between()
        try:
            raw = self._transfer(lambda: remote.sdo.upload(index, sub))
            value = var.decode_raw(raw)
        except SdoAbortedError as exc:
            kind = "missing" if exc.code in _MISSING_OBJECT_CODES else "abort"
            raise DriveBringupError(report.node, report.leg, kind, f"reading {what} failed",
                                    index, sub, exc.code) from None
        except SdoCommunicationError as exc:
            raise DriveBringupError(report.node, report.leg, "timeout",
                                    f"reading {what}: {exc} after {self.params.sdo_retries} "
                                    f"attempts of {self.params.sdo_timeout_s} s", index, sub) from None
        except (ValueError, TypeError, IndexError) as exc:  # a malformed answer (struct.error too)
            raise DriveBringupError(report.node, report.leg, "mismatch",
                                    f"reading {what}: bad answer ({exc})", index, sub) from None
        report.read[(index, sub)] = int(value)
        return int(value)

    def _write(self, remote, entry: DcfEntry, report: DriveReport) -> None:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        var = self._variable(remote, entry.index, entry.subindex, report)
        report.sdo_requests += 1
        if self._between is not None:
            self._between()
        try:
            self._transfer(lambda: remote.sdo.download(entry.index, entry.subindex,
                                                       var.encode_raw(entry.value)))
        except SdoAbortedError as exc:
            kind = "missing" if exc.code in _MISSING_OBJECT_CODES else "abort"
            if kind == "missing" and entry.index in OPTIONAL_OBJECTS:
                report.warnings.append(str(DriveBringupError(
                    report.node, report.leg, kind, f"the drive lacks {entry.comment} "
                    "(not configured)", entry.index, entry.subindex, exc.code)))
                return
            raise DriveBringupError(report.node, report.leg, kind,
                                    f"writing {entry.value} ({entry.comment}) was refused",
                                    entry.index, entry.subindex, exc.code) from None
        except SdoCommunicationError as exc:
            raise DriveBringupError(report.node, report.leg, "timeout",
                                    f"writing {entry.comment}: {exc}", entry.index,
                                    entry.subindex) from None
        report.written.append(entry)
        back = self._read(remote, entry.index, entry.subindex, report, entry.comment)
        if back != entry.value:
            raise DriveBringupError(report.node, report.leg, "mismatch",
                                    f"wrote {entry.value}, read back {back} ({entry.comment})",
                                    entry.index, entry.subindex)

    # ------------------------------------------------------------------ one drive
    def bring_up(self, network, node: int, between: Callable[[], None] | None = None) -> DriveReport:
        """Identity, configuration (unless ``configure`` is off) and checks of drive ``node`` on
        a connected canopen ``network``; raises :class:`DriveBringupError`. ``between()`` is
        called before every SDO request (the firmware keeps its heartbeat going with it, so
        the drives already configured to watch it do not time out meanwhile)."""
        import canopen

        leg = self.node_ids.index(node) + 1
        report = DriveReport(node, leg)
        self._between = between
        if node in network:
            del network[node]
        remote = canopen.RemoteNode(node, self._od(node))
        network.add_node(remote)
        remote.sdo.RESPONSE_TIMEOUT = self.params.sdo_timeout_s
        remote.sdo.MAX_RETRIES = self.params.sdo_retries
        try:
            self._identity(remote, report)
            if self.params.configure:
                for entry in self.dcf(node):
                    self._write(remote, entry, report)
            self._check(remote, report)
        finally:
            del network[node]
        self.reports[node] = report
        return report

    def _identity(self, remote, report: DriveReport) -> None:
        p = self.params
        device_type = self._read(remote, 0x1000, 0, report, "device type")
        if device_type & 0xFFFF != _PROFILE_402:
            raise DriveBringupError(report.node, report.leg, "mismatch",
                                    f"device type 0x{device_type:08X} is not a CiA 402 drive "
                                    "(low 16 bits must be 0x0192)", 0x1000, 0)
        for sub, expected, name in ((1, p.vendor_id, "vendor id"), (2, p.product_code, "product code")):
            if expected:
                value = self._read(remote, 0x1018, sub, report, name)
                if value != expected:
                    raise DriveBringupError(report.node, report.leg, "mismatch",
                                            f"{name} 0x{value:08X}, expected 0x{expected:08X} "
                                            "(a swapped or foreign node?)", 0x1018, sub)

    def _mapping(self, remote, index: int, report: DriveReport, name: str) -> list[tuple[int, int, int]]:
        count = self._read(remote, index, 0, report, f"{name} mapping count")
        if not 0 <= count <= 8:
            raise DriveBringupError(report.node, report.leg, "mismatch",
                                    f"{name} maps {count} objects (0..8 allowed)", index, 0)
        out = []
        for sub in range(1, count + 1):
            raw = self._read(remote, index, sub, report, f"{name} mapping entry {sub}")
            out.append((raw >> 16, (raw >> 8) & 0xFF, raw & 0xFF))
        return out

    def _check(self, remote, report: DriveReport) -> None:
        p = self.params
        node, leg = report.node, report.leg

        def refuse(what: str, index: int, sub: int) -> DriveBringupError:
            return DriveBringupError(node, leg, "mismatch", what, index, sub)

        mode = self._read(remote, 0x6061, 0, report, "modes of operation display")
        if mode != MODE_CSP:
            raise refuse(f"modes of operation display is {mode}, not 8 (cyclic synchronous "
                         "position): the drive does not run CSP", 0x6061, 0)
        # RPDO1: exactly what the firmware sends
        rpdo = self._mapping(remote, 0x1600, report, "RPDO1")
        if rpdo != [(_OBJ_TARGET, 0, 32), (_OBJ_CONTROLWORD, 0, 16)]:
            raise refuse(f"RPDO1 maps {_mapping_text(rpdo)}; the firmware sends "
                         "[0x607A:00 target position 32 bit, 0x6040:00 controlword 16 bit]", 0x1600, 0)
        self._check_pdo_comm(remote, report, 0x1400, 0x200 + node, "RPDO1", range(0, 241))
        # TPDO1: position and statusword at byte boundaries, in any order
        tpdo = self._mapping(remote, 0x1A00, report, "TPDO1")
        report.tpdo_layout = _tpdo_layout(tpdo, lambda what: refuse(what, 0x1A00, 0))
        self._check_pdo_comm(remote, report, 0x1800, 0x180 + node, "TPDO1", (_SYNCHRONOUS,))
        producer = self._read(remote, 0x1017, 0, report, "producer heartbeat time")
        if producer <= 0:
            raise refuse("producer heartbeat time is 0: the drive sends no heartbeat and cannot be "
                         "supervised", 0x1017, 0)
        report.heartbeat_producer_ms = producer
        if p.units_check == "feed_constant":
            feed = self._read(remote, 0x6092, 1, report, "feed constant (feed)")
            revs = self._read(remote, 0x6092, 2, report, "feed constant (shaft revolutions)")
            units_per_m = (feed / revs) / p.screw_lead_m if revs else math.inf
            if not math.isclose(units_per_m, POSITION_UNITS_PER_M, rel_tol=1e-6):
                raise refuse(f"position units: feed constant {feed}/{revs} per revolution over a "
                             f"{p.screw_lead_m * 1e3:g} mm lead gives {units_per_m:.6g} units per "
                             f"metre; the bus carries {POSITION_UNITS_PER_M} (1e-6 m)", 0x6092, 1)
        if not p.configure:  # advisory read-backs of what configuring would have written
            for entry in self.dcf(node):
                if entry.index in (0x6060, 0x1400, 0x1600, 0x1800, 0x1A00, 0x1017):
                    continue  # checked above (mode display, mapping, transmission, heartbeat)
                try:
                    value = self._read(remote, entry.index, entry.subindex, report, entry.comment)
                except DriveBringupError as exc:
                    if exc.kind != "missing":
                        raise
                    report.warnings.append(str(exc))
                    continue
                if value != entry.value:
                    report.warnings.append(
                        f"drive node {node} (leg {leg}): 0x{entry.index:04X}:{entry.subindex:02X} "
                        f"is {value}, the firmware would write {entry.value} ({entry.comment})")

    def _check_pdo_comm(self, remote, report: DriveReport, index: int, cob_id: int, name: str,
                        allowed_types) -> None:
        cob = self._read(remote, index, 1, report, f"{name} COB-ID")
        if cob & _PDO_DISABLED or cob & 0x7FF != cob_id:
            raise DriveBringupError(report.node, report.leg, "mismatch",
                                    f"{name} COB-ID 0x{cob:08X}: must be enabled on 0x{cob_id:03X}",
                                    index, 1)
        kind = self._read(remote, index, 2, report, f"{name} transmission type")
        if kind not in allowed_types:
            raise DriveBringupError(report.node, report.leg, "mismatch",
                                    f"{name} transmission type {kind}: the firmware needs "
                                    f"{'1 (every SYNC)' if len(allowed_types) == 1 else 'synchronous (0..240)'}",
                                    index, 2)


def _mapping_text(entries) -> str:
    return "[" + ", ".join(f"0x{i:04X}:{s:02X} {b} bit" for i, s, b in entries) + "]"


def _tpdo_layout(entries, refuse) -> TpdoLayout:
    """Bit offsets of 0x6064 (32 bit) and 0x6041 (16 bit) in a TPDO mapping; other objects are
    skipped over; refuses what the firmware cannot decode."""
    bit = 0
    position = statusword = None
    for index, sub, bits in entries:
        if index == _OBJ_POSITION and sub == 0:
            if bits != 32:
                raise refuse(f"TPDO1 maps 0x6064 with {bits} bits, the firmware needs 32")
            position = bit
        elif index == _OBJ_STATUSWORD and sub == 0:
            if bits != 16:
                raise refuse(f"TPDO1 maps 0x6041 with {bits} bits, the firmware needs 16")
            statusword = bit
        bit += bits
    if position is None or statusword is None:
        raise refuse(f"TPDO1 maps {_mapping_text(entries)}: it must carry 0x6064 position actual "
                     "and 0x6041 statusword")
    if bit > 64 or bit % 8 or position % 8 or statusword % 8:
        raise refuse(f"TPDO1 mapping {_mapping_text(entries)} is not byte-aligned within 8 bytes")
    return TpdoLayout(position, statusword, bit // 8)


class DrivesMissing(Exception):
    """Drives that sent no boot-up or heartbeat within ``bringup_timeout_s`` (``nodes``)."""

    def __init__(self, nodes: list[int], timeout_s: float, retry_s: float) -> None:
        self.nodes = nodes
        super().__init__(f"drives {nodes} sent no boot-up or heartbeat within {timeout_s:g} s "
                         f"(NMT reset communication every {retry_s:g} s)")


class BringupSequencer:
    """When each drive is brought up (in the firmware's CONFIGURED cycles, before any command).

    :meth:`start`: NMT reset communication to every drive (each answers with its boot-up
    message, even a factory-fresh one that sends no heartbeat). :meth:`step`: every drive heard
    from since (boot-up or pre-operational heartbeat) is brought up in one SDO session
    (:meth:`DriveBringup.bring_up`, the firmware's heartbeat kept going between requests) and
    started (canopen's NMT master); the others are asked again every ``boot_retry_s``; after
    ``bringup_timeout_s`` :class:`DrivesMissing` names them. ``actuators`` is the
    :class:`hal.actuators.ActuatorArray` (heartbeats in, NMT and the firmware heartbeat out).
    """

    def __init__(self, bringup: DriveBringup, actuators, session: SdoSession, clock) -> None:
        self.bringup, self.actuators, self.session, self.clock = bringup, actuators, session, clock
        self.pending: list[int] = []
        self.warnings: list[str] = []
        self._t_start = math.nan
        self._t_next_reset = math.inf

    @property
    def complete(self) -> bool:
        return not self.pending

    def not_heard(self) -> list[int]:
        """Drives still pending that have sent no boot-up / heartbeat since :meth:`start`."""
        return [n for n in self.pending if not self.actuators.heard_from(n, self._t_start)]

    def start(self, now: float) -> None:
        self.pending = list(self.bringup.node_ids)
        self._t_start = now
        self._t_next_reset = now + self.bringup.params.boot_retry_s
        self.actuators.reset_communication()

    def step(self, now: float) -> list[DriveReport]:
        """Bring up the drives heard from; returns their reports (raises DriveBringupError for
        the first that fails, DrivesMissing after the time-out)."""
        import canopen

        p = self.bringup.params
        heard = [n for n in self.pending if self.actuators.heard_from(n, self._t_start)]
        if heard:
            reports = []
            act = self.actuators
            with self.session() as network:
                for node in heard:
                    report = self.bringup.bring_up(
                        network, node, between=lambda: act.produce_heartbeat(self.clock.now()))
                    self.warnings += report.warnings
                    nmt = canopen.nmt.NmtMaster(node)
                    nmt.network = network
                    nmt.send_command(0x01)  # start: operational, PDOs flow
                    self.pending.remove(node)
                    reports.append(report)
            if not self.pending:
                act.start_supervision(now)
            return reports
        if now - self._t_start > p.bringup_timeout_s:
            raise DrivesMissing(self.not_heard(), p.bringup_timeout_s, p.boot_retry_s)
        if now >= self._t_next_reset:
            self.actuators.reset_communication(self.not_heard())
            self._t_next_reset = now + p.boot_retry_s
        return []
