"""Real CiA 402 drives: bring-up over SDO, drive profiles in the emulator, safe first motion.

The firmware runs in the lockstep HIL against emulated drives that are canopen slaves built
from the shipped EDS (``hil.drive_node``); each profile's outcome is read from the firmware
(state, fault code and reason), the drives (their dictionaries and counters) and the bus
capture (every RPDO1 target the firmware sent).
"""
from __future__ import annotations

import dataclasses
import math
import struct
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.codec import Codec
from bus.messages import (DriveState, FirmwareState, NmtState, StatuswordBit, build_table,
                          statusword_for_state)
from firmware_py.app import FaultCode, Firmware, FirmwareConfig, FirmwareParams
from firmware_py.first_motion import first_motion_problems
from firmware_py.kinematics import StewartGeometry, GeometryParams, inverse_kinematics, neutral_pose
from hal.actuators import ActuatorArray, ActuatorParams, DriveMode
from hal.clock import SimulatedClock
from hal.drive_bringup import (EDS_PATH, DriveBringup, DriveBringupError, DriveBringupParams,
                               abort_text)
from hil.drive_model import DriveModelParams
from hil import drive_node as dn
from hil.drive_node import DriveBank, DriveNodeParams, Outbox
from hil.harness import HilParams, default_firmware_factory, run_hil
from hil.vehicle import load_scenario
from tools.config import ConfigError, Config, config_from_dict

ROOT = Path(__file__).resolve().parents[1]
GEOMETRY = StewartGeometry.from_params(GeometryParams())
STROKE = (GEOMETRY.leg_min_m, GEOMETRY.leg_max_m)
NEUTRAL = inverse_kinematics(GEOMETRY, neutral_pose(GEOMETRY))


# ---------------------------------------------------------------------------------------------
# HIL runs against drive profiles
# ---------------------------------------------------------------------------------------------

class Run:
    """One HIL run: the firmware object, the drives, the RPDO1 targets on the bus."""

    def __init__(self, tmp_path: Path, *, drives: DriveNodeParams | None = None,
                 node_ids=(1, 2, 3, 4, 5, 6), configure: bool = True, duration_s: float = 0.3,
                 bringup_timeout_s: float = 10.0, drive: DriveModelParams | None = None,
                 on_step=None) -> None:
        base = Config()
        fw = dataclasses.replace(base.firmware, node_ids=tuple(node_ids), drives=dataclasses.replace(
            base.firmware.drives, configure=configure, bringup_timeout_s=bringup_timeout_s))
        hil = HilParams(duration_s=duration_s, bringup_s=0.6, shutdown_s=0.5,
                        drives=drives or DriveNodeParams(),
                        drive=drive or DriveModelParams())
        self.config = dataclasses.replace(base, firmware=fw, hil=hil)
        scenario = load_scenario("horizontal", self.config.scenario)
        box = {}

        def factory(*args):
            box["fw"] = default_firmware_factory(*args)
            return box["fw"]

        worlds = []

        def step(world, i, t):
            if not worlds:
                worlds.append(world)
            if on_step is not None:
                on_step(world, i, t)

        log = tmp_path / f"bus-{uuid.uuid4().hex[:8]}.log"
        self.result = run_hil(scenario, "fmpa3", self.config, bus_log=log, firmware_factory=factory,
                              on_step=step)
        self.fw: Firmware = box["fw"]
        self.world = worlds[0]
        self.bank: DriveBank = self.world.drives
        codec = Codec(build_table(drive_nodes=node_ids))
        self.targets: dict[int, list[float]] = {n: [] for n in node_ids}
        self.controlwords: dict[int, set] = {n: set() for n in node_ids}
        self.kinds: dict[str, int] = {}
        for msg in can.LogReader(str(log)):
            d = codec.try_decode(msg)
            if not d.ok:
                continue
            self.kinds[d.name] = self.kinds.get(d.name, 0) + 1
            if d.name == "RPDO1":
                self.targets[d.node].append(d.values["target_position"])
                self.controlwords[d.node].add(d.values["controlword"])

    @property
    def all_targets(self) -> np.ndarray:
        return np.array([x for xs in self.targets.values() for x in xs])

    def ever_enabled(self) -> bool:
        return any(0x0F in cws for cws in self.controlwords.values())

    def outcome(self) -> str:
        t = self.all_targets
        span = f"targets [{t.min():.4f}, {t.max():.4f}] m" if t.size else "no targets"
        return (f"state {self.fw.state.name}, fault {FaultCode.NAMES[int(self.fw.fault_code)]}: "
                f"{self.fw.fault_reason!r}; {span}")


def assert_targets_in_stroke(run: Run) -> None:
    t = run.all_targets
    assert t.size == 0 or (t.min() >= STROKE[0] - 1e-6 and t.max() <= STROKE[1] + 1e-6), run.outcome()


def assert_ran(run: Run) -> None:
    """Came up, tracked, stopped at neutral (the harness's request_stop) with every target inside."""
    fw = run.fw
    assert fw.fault_code == FaultCode.NONE, run.outcome()
    assert run.result.diagnostics["bringup_complete"], run.outcome()
    # the harness requested the stop 0.5 s before the end: on its ramp to neutral, or done
    assert fw.state is FirmwareState.CONFIGURED or (fw.state is FirmwareState.ACTIVE and fw.stopping)
    assert np.allclose(run.bank.position, NEUTRAL, atol=5e-3)
    assert_targets_in_stroke(run)
    assert run.result.metrics["mu_peak"] < 0.2


def test_factory_fresh_drives_are_configured_by_the_firmware_and_run(tmp_path):
    run = Run(tmp_path, drives=DriveNodeParams(profile="factory"))
    print("factory-fresh:", run.outcome())
    assert_ran(run)
    for node, report in run.fw.bringup.reports.items():
        assert [(e.index, e.subindex) for e in report.written] == \
            [(e.index, e.subindex) for e in run.fw.bringup.dcf(node)]
        st = run.bank.states[node]
        # the dictionary now holds what the firmware wrote (read independently of the firmware)
        assert run.bank._raw(st, 0x6061, 0) == 8 and run.bank._raw(st, 0x1017, 0) == 100
        assert run.bank._raw(st, 0x1A00, 1) == 0x60640020 and run.bank._raw(st, 0x1800, 2) == 1
        assert run.bank._raw(st, 0x1016, 1) == (127 << 16) | 300
        assert run.bank._raw(st, 0x607D, 1) == round(STROKE[0] * 1e6)
        assert st.counters["tpdo"] > 100 and st.counters["consumer_timeouts"] == 0
    assert run.kinds["FW_HEARTBEAT"] >= 10 and run.kinds["SYNC"] > 100


def test_preconfigured_drives_with_no_configure_run_without_a_single_write(tmp_path):
    run = Run(tmp_path, configure=False)
    print("pre-configured, --no-configure:", run.outcome())
    assert_ran(run)
    assert all(not r.written and r.sdo_requests > 10 for r in run.fw.bringup.reports.values())
    assert not run.fw.sequencer.warnings  # the configured profile is what the firmware would write


def test_factory_drives_with_no_configure_are_refused_naming_the_node_and_object(tmp_path):
    run = Run(tmp_path, drives=DriveNodeParams(profile="factory"), configure=False)
    print("factory-fresh, --no-configure:", run.outcome())
    assert run.fw.fault_code == FaultCode.DRIVES_REFUSED and run.fw.fault_node == 1
    assert "drive node 1 (leg 1): modes of operation display is 0, not 8" in run.fw.fault_reason
    assert "0x6061:00" in run.fw.fault_reason
    assert not run.ever_enabled() and run.all_targets.size == 0


def test_unhomed_drive_is_refused_and_no_target_leaves_the_stroke(tmp_path):
    offsets = (0.0, 0.0, -0.39, 0.0, 0.0, 0.0)  # node 3 counts from 0 at its present length
    run = Run(tmp_path, drives=DriveNodeParams(position_offset_m=offsets))
    print("unhomed:", run.outcome())
    assert run.fw.fault_code == FaultCode.DRIVES_REFUSED and run.fw.fault_node == 3
    reason = run.fw.fault_reason
    assert "leg 3 (node 3) reports 0.000" in reason and "outside its stroke [0.270, 0.520] m" in reason
    assert not run.ever_enabled()
    assert_targets_in_stroke(run)
    assert not run.targets[3]  # no target at all for the leg that reports 0 (held by no one)
    assert np.allclose(run.bank.position, NEUTRAL, atol=1e-6)  # nothing moved


def test_pose_far_from_neutral_is_refused(tmp_path):
    offsets = (0.06, 0.06, 0.06, 0.06, 0.06, 0.06)  # every leg 6 cm long: the tray 6+ cm high
    run = Run(tmp_path, drives=DriveNodeParams(position_offset_m=offsets))
    print("far from neutral:", run.outcome())
    assert run.fw.fault_code == FaultCode.DRIVES_REFUSED
    assert "mm from neutral" in run.fw.fault_reason and not run.ever_enabled()


def test_a_drive_that_refuses_csp_is_refused_naming_the_node_and_the_abort(tmp_path):
    profiles = ("configured",) * 3 + ("refuses_csp",) + ("configured",) * 2
    run = Run(tmp_path, drives=DriveNodeParams(node_profiles=profiles))
    print("refuses CSP:", run.outcome())
    assert run.fw.fault_code == FaultCode.DRIVES_REFUSED and run.fw.fault_node == 4
    assert ("drive node 4 (leg 4): writing 8 (modes of operation: cyclic synchronous position) "
            "was refused at 0x6060:00: SDO abort 0x06090030") in run.fw.fault_reason
    assert not run.ever_enabled()
    # --no-configure: the read-back of the mode display refuses it as well
    run = Run(tmp_path, drives=DriveNodeParams(node_profiles=profiles), configure=False)
    assert run.fw.fault_node == 4 and "modes of operation display is 1, not 8" in run.fw.fault_reason


def test_tpdo1_in_the_other_order_is_read_back_and_decoded_as_mapped(tmp_path):
    run = Run(tmp_path, drives=DriveNodeParams(profile="tpdo_swapped"), configure=False)
    print("TPDO1 [statusword, position], --no-configure:", run.outcome())
    assert_ran(run)
    assert all(tuple(r.tpdo_layout) == (16, 0, 6) for r in run.fw.bringup.reports.values())
    assert np.allclose(run.fw.actuators.positions_m, run.bank.position, atol=5e-3)
    # configuring rewrites the mapping to the standard order instead
    run = Run(tmp_path, drives=DriveNodeParams(profile="tpdo_swapped"))
    assert_ran(run)
    assert all(tuple(r.tpdo_layout) == (0, 32, 6) for r in run.fw.bringup.reports.values())


def test_wrong_position_units_are_refused(tmp_path):
    run = Run(tmp_path, drives=DriveNodeParams(profile="wrong_units"))
    assert run.fw.fault_code == FaultCode.DRIVES_REFUSED and "2e+06 units per metre" in run.fw.fault_reason
    assert "0x6092:01" in run.fw.fault_reason and not run.ever_enabled()


def test_node_ids_11_to_16_in_firmware_and_emulator(tmp_path):
    nodes = (11, 12, 13, 14, 15, 16)
    run = Run(tmp_path, node_ids=nodes, drives=DriveNodeParams(profile="factory"))
    print("node ids 11..16:", run.outcome())
    assert_ran(run)
    assert run.bank.nodes == nodes and set(run.fw.bringup.reports) == set(nodes)
    assert all(len(run.targets[n]) > 100 for n in nodes)


def test_one_drive_missing_is_named_and_nothing_is_enabled(tmp_path):
    run = Run(tmp_path, drives=DriveNodeParams(absent_nodes=(5,)), bringup_timeout_s=0.4)
    print("one drive missing:", run.outcome())
    assert run.fw.fault_code == FaultCode.DRIVES_MISSING and run.fw.fault_node == 5
    assert "drives [5] sent no boot-up or heartbeat" in run.fw.fault_reason
    assert not run.ever_enabled()  # the others were disabled (shutdown) where they stand:
    assert np.allclose(run.all_targets, run.bank.position[0], atol=1e-5)
    assert run.kinds["NMT"] >= 1


def test_one_drive_booting_late_is_brought_up_when_it_appears(tmp_path):
    run = Run(tmp_path, drives=DriveNodeParams(profile="factory",
                                               boot_delay_s=(0.0, 0.0, 0.3, 0.0, 0.0, 0.0)))
    print("one drive booting late:", run.outcome())
    assert_ran(run)
    assert run.result.diagnostics["firmware_active_at_s"] > 0.3 - 0.6  # active after the late boot
    assert run.fw.bringup.reports[3].written  # configured when it appeared


def test_a_drive_leaving_csp_while_active_is_a_fault_not_neutral(tmp_path):
    def leave_csp(world, i, t):
        if i == 150:  # 0.15 s into the scenario: node 2 drops to profile position mode
            world.drives.states[2].mode = 1

    run = Run(tmp_path, duration_s=0.4, on_step=leave_csp)
    print("drive leaves CSP while active:", run.outcome())
    assert run.fw.fault_code == FaultCode.TARGET_IGNORED and run.fw.fault_node == 2
    assert_targets_in_stroke(run)


def test_actual_not_following_within_the_window_is_a_fault(tmp_path):
    def slip(world, i, t):
        if i == 150:  # node 3 reports 8 cm more than its loop acts on (a broken encoder read-out)
            bank = world.drives
            honest = bank._slot_value
            position_slot = dn._TPDO_KIND_OF[0x6064]

            def report(st_, kind, position, demand):
                value = honest(st_, kind, position, demand)
                return value + 80000 if st_.node == 3 and kind == position_slot else value
            bank._slot_value = report

    # the drive's own following-error bit does not rise (its loop follows its own count):
    # the firmware sees actual - commanded outside its window for longer than the time-out
    run = Run(tmp_path, duration_s=0.5, on_step=slip,
              drive=DriveModelParams(following_error_limit_m=1.0))
    print("position read-out off by 8 cm:", run.outcome())
    assert run.fw.fault_code == FaultCode.FOLLOWING_WINDOW and run.fw.fault_node == 3
    assert_targets_in_stroke(run)


# ---------------------------------------------------------------------------------------------
# the emulated drive as a CANopen slave, read by canopen as an independent master
# ---------------------------------------------------------------------------------------------

class _BankServer:
    """The drive bank on a virtual bus, served by a thread (as ``aac emulate`` does)."""

    def __init__(self, profile: str = "factory") -> None:
        self.channel = f"drives-{uuid.uuid4().hex}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.outbox = Outbox()
        self.bank = DriveBank(self.outbox, np.full(6, 0.39), node_params=DriveNodeParams(profile=profile))
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic() - self.t0
            self.bank.advance(t)
            for msg in self.outbox.pop_due(t):
                self.bus.send(msg)
            msg = self.bus.recv(0.002)
            if msg is not None:
                self.bank.handle(msg, max(t, self.bank.t))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.bus.shutdown()


def test_canopen_as_an_independent_master_reads_and_writes_the_dictionaries():
    import canopen

    server = _BankServer("factory")
    network = canopen.Network()
    try:
        network.connect(interface="virtual", channel=server.channel)
        node = network.add_node(3, str(EDS_PATH))
        node.sdo.RESPONSE_TIMEOUT = 2.0
        assert node.sdo[0x1000].raw & 0xFFFF == 0x0192
        assert node.sdo[0x1018][1].raw == 0xAAC
        assert node.sdo[0x1017].raw == 0 and node.sdo[0x6060].raw == 0  # factory-fresh
        assert node.sdo[0x6041].raw & 0x4F == 0x40                      # switch on disabled
        assert node.sdo[0x6064].raw == 390000                           # 1e-6 m units
        node.tpdo.read(from_od=False)
        assert [(v.index, v.subindex) for v in node.tpdo[1].map] == [(0x6041, 0)]
        assert node.tpdo[1].trans_type == 255                           # event-driven
        node.sdo[0x6060].raw = 8
        assert node.sdo[0x6061].raw == 8                                # the mode took effect
        with pytest.raises(canopen.SdoAbortedError) as exc:
            node.sdo[0x1A00][1].raw = 0x60640020                        # mapped while enabled
        assert exc.value.code == 0x08000022
        with pytest.raises(canopen.SdoAbortedError) as exc:
            node.sdo[0x6041].raw = 1
        assert exc.value.code == 0x06010002                             # read-only
        with pytest.raises(canopen.SdoAbortedError) as exc:
            node.sdo.upload(0x2000, 0)
        assert exc.value.code == 0x06020000 and "does not exist" in abort_text(exc.value.code)
    finally:
        network.disconnect()
        server.close()


def test_rpdo_is_decoded_by_the_drive_mapping_and_sync_with_counter_is_accepted():
    out = Outbox()
    bank = DriveBank(out, np.full(6, 0.39), node_params=DriveNodeParams(profile="factory"))
    bank.handle(can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False), 0.0)
    st = bank.states[1]
    # factory RPDO1 maps the controlword only: the firmware's [target, controlword] frame puts the
    # target's low bytes into the controlword (wrong mapping -> wrong behaviour)
    frame = struct.pack("<iH", 390006, 0x0F)
    bank.handle(can.Message(arbitration_id=0x201, data=frame, is_extended_id=False), 0.0)
    assert st.controlword == 390006 & 0xFFFF and st.pending_target_m is None
    # a SYNC with a counter (DLC 1) is a SYNC
    bank.handle(can.Message(arbitration_id=0x080, data=[7], is_extended_id=False), 0.005)
    assert bank.sync_times == [0.005] and st.counters["sync"] == 1


def test_mode_other_than_csp_never_moves_and_clears_bit_12():
    out = Outbox()
    profiles = ("refuses_csp",) + ("configured",) * 5
    bank = DriveBank(out, np.full(6, 0.39), node_params=DriveNodeParams(node_profiles=profiles))
    bank.handle(can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False), 0.0)
    t = 0.0
    for k in range(200):
        cw = (0x06, 0x07, 0x0F)[min(k, 2)]
        for n in range(1, 7):
            bank.handle(can.Message(arbitration_id=0x200 + n, data=struct.pack("<iH", 420000, cw),
                                    is_extended_id=False), t)
        bank.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t)
        t += 0.005
        bank.advance(t)
    assert bank.states[1].state is DriveState.OPERATION_ENABLED
    assert bank.position[0] == pytest.approx(0.39, abs=1e-9)             # no motion outside CSP
    assert not bank.statusword(1) & StatuswordBit.TARGET_FOLLOWED
    assert bank.position[1] == pytest.approx(0.42, abs=1e-3)             # CSP drives followed
    assert bank.statusword(2) & StatuswordBit.TARGET_FOLLOWED


def test_the_drive_consumes_the_firmware_heartbeat_and_quick_stops_on_its_loss():
    out = Outbox()
    bank = DriveBank(out, np.full(6, 0.39))
    bank.handle(can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False), 0.0)
    t = 0.0
    for k in range(40):  # enable, with the firmware's heartbeat every 100 ms
        if k % 20 == 0:
            bank.handle(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False), t)
        for n in range(1, 7):
            bank.handle(can.Message(arbitration_id=0x200 + n,
                                    data=struct.pack("<iH", 390000, (0x06, 0x07, 0x0F)[min(k, 2)]),
                                    is_extended_id=False), t)
        bank.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t)
        t += 0.005
        bank.advance(t)
    assert all(s.state is DriveState.OPERATION_ENABLED for s in bank.states.values())
    bank.advance(0.1 + 0.31)  # 300 ms after the last heartbeat (t = 0.1)
    assert all(s.state is DriveState.QUICK_STOP_ACTIVE for s in bank.states.values())
    emcy = [m for m in out.pop_due(1.0) if 0x81 <= m.arbitration_id <= 0x86]
    assert len(emcy) == 6 and all(struct.unpack_from("<H", m.data)[0] == 0x8130 for m in emcy)


# ---------------------------------------------------------------------------------------------
# bring-up errors, checks and configuration
# ---------------------------------------------------------------------------------------------

def _bank_and_bringup(profile="configured", **params):
    bank = DriveBank(Outbox(), np.full(6, 0.39), node_params=DriveNodeParams(profile=profile))
    return bank, DriveBringup(DriveBringupParams(**params), bank.nodes, STROKE, 0.005)


def test_a_missing_required_object_is_an_error_an_optional_one_a_warning():
    bank, bringup = _bank_and_bringup("factory")
    od = bank.states[2].local.object_dictionary
    del od[0x60C2]  # optional: the firmware supervises the timing itself
    with bank.sdo_session() as network:
        report = bringup.bring_up(network, 2)
    assert any("0x60C2:01" in w and "object does not exist" in w for w in report.warnings)
    del od[0x6092]  # required for the units check
    with bank.sdo_session() as network, pytest.raises(DriveBringupError) as exc:
        bringup.bring_up(network, 2)
    assert exc.value.kind == "missing" and exc.value.node == 2
    assert "0x6092:01: SDO abort 0x06020000 (object does not exist" in str(exc.value)
    _, unchecked = _bank_and_bringup(units_check="none")
    with bank.sdo_session() as network:
        unchecked.bring_up(network, 2)  # the integrator verified the units by other means


def test_identity_is_checked_when_configured():
    bank, bringup = _bank_and_bringup(vendor_id=0x1234)
    with bank.sdo_session() as network, pytest.raises(DriveBringupError) as exc:
        bringup.bring_up(network, 1)
    assert "vendor id 0x00000AAC, expected 0x00001234" in str(exc.value) and "0x1018:01" in str(exc.value)
    _, ok = _bank_and_bringup(vendor_id=0xAAC, product_code=0x402)
    with bank.sdo_session() as network:
        ok.bring_up(network, 1)


def test_a_silent_drive_is_an_sdo_timeout_naming_the_object():
    bank, bringup = _bank_and_bringup(sdo_timeout_s=0.01, sdo_retries=2)
    bank.inject_fault(1, "silent")
    with bank.sdo_session() as network, pytest.raises(DriveBringupError) as exc:
        bringup.bring_up(network, 1)
    assert exc.value.kind == "timeout" and "0x1000:00" in str(exc.value)


def test_the_dcf_table_of_the_docs_lists_every_write():
    text = (ROOT / "docs" / "DRIVES.md").read_text()
    for entry in DriveBringup(DriveBringupParams(), range(1, 7), STROKE, 0.005).dcf(1):
        assert f"0x{entry.index:04X}:{entry.subindex:02X}" in text, entry


def test_drives_configuration_errors_name_the_key():
    with pytest.raises(ConfigError, match="firmware.drives.heartbeat_consumer_ms"):
        config_from_dict({"firmware": {"drives": {"heartbeat_consumer_ms": 50}}})
    with pytest.raises(ConfigError, match="unknown key 'firmware.drives.bogus'"):
        config_from_dict({"firmware": {"drives": {"bogus": 1}}})
    with pytest.raises(ConfigError, match="firmware_node_id 3 is also a drive's node id"):
        config_from_dict({"firmware": {"drives": {"firmware_node_id": 3}}})
    with pytest.raises(ConfigError, match="unknown drive profile"):
        config_from_dict({"hil": {"drives": {"profile": "fresh"}}})
    cfg = config_from_dict({"firmware": {"node_ids": [11, 12, 13, 14, 15, 16],
                                         "drives": {"configure": False, "firmware_node_id": 100}}})
    assert cfg.firmware.drives.firmware_node_id == 100 and not cfg.firmware.drives.configure


def test_first_motion_problems_name_leg_node_value_and_stroke():
    assert first_motion_problems(GEOMETRY, NEUTRAL, range(1, 7), 0.05, 0.2) == []
    legs = NEUTRAL.copy()
    legs[4] = 0.0
    (problem,) = first_motion_problems(GEOMETRY, legs, (11, 12, 13, 14, 15, 16), 0.05, 0.2)
    assert problem.startswith("leg 5 (node 15) reports 0.000000 m, outside its stroke [0.270, 0.520]")
    legs = NEUTRAL.copy()
    legs[0] = STROKE[0] + 0.001  # in the stroke, but with the others at neutral: no rigid plate
    problems = first_motion_problems(GEOMETRY, legs, range(1, 7), 0.05, 0.2)
    assert problems and ("form no pose" in problems[0] or "from neutral" in problems[0])
    legs = NEUTRAL.copy()
    legs[2] = math.nan
    assert "leg 3 (node 3) has reported no position" in first_motion_problems(
        GEOMETRY, legs, range(1, 7), 0.05, 0.2)[0]


# ---------------------------------------------------------------------------------------------
# no target outside the stroke, whatever the drives report
# ---------------------------------------------------------------------------------------------

_REPORTS = st.lists(st.tuples(
    st.integers(1, 6),
    st.one_of(st.floats(-2147.0, 2147.0), st.sampled_from([0.0, 0.27, 0.52, -0.1, 1.0])),
    st.integers(0, 0xFFFF)), min_size=1, max_size=40)


@settings(max_examples=60, deadline=None)
@given(reports=_REPORTS, commands=st.lists(st.one_of(st.floats(-5.0, 5.0), st.just(math.nan)),
                                           min_size=6, max_size=6),
       mode=st.sampled_from([DriveMode.IDLE, DriveMode.ENABLE, DriveMode.KEEP, DriveMode.DISABLE,
                             DriveMode.QUICK_STOP]))
def test_no_target_outside_the_stroke_whatever_the_feedback(reports, commands, mode):
    """Random TPDO1 feedback (positions anywhere in the int32 range, any statusword) and random
    commands: every RPDO1 the array puts on the bus carries a target inside the stroke."""
    from bus.codec import DEFAULT_CODEC, encode

    channel = f"stroke-{uuid.uuid4().hex}"
    bus, sniffer = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        clock = SimulatedClock(0.0)
        act = ActuatorArray(bus, range(1, 7), clock, ActuatorParams(), stroke_m=STROKE)
        act._mode = mode
        for node, position, word in reports:
            act.feed(DEFAULT_CODEC.decode(encode("TPDO1", {"actual_position": position,
                                                           "statusword": word}, node=node)), 0.0)
            act.write(commands)
            act.write(act.hold_targets(NEUTRAL))
        act.disable()
        act.quick_stop()
        sent = []
        while (msg := sniffer.recv(0)) is not None:
            d = DEFAULT_CODEC.decode(msg)
            if d is not None and d.name == "RPDO1":
                sent.append(d.values["target_position"])
        # every commanded (finite) target went out, clamped: at least one per command round
        assert len(sent) >= sum(c == c for c in commands) * len(reports)
        # (1e-12: the 1e-6 m LSB of 0.27 decodes to 0.26999999999999996)
        assert min(sent) >= STROKE[0] - 1e-12 and max(sent) <= STROKE[1] + 1e-12
    finally:
        bus.shutdown()
        sniffer.shutdown()


@settings(max_examples=15, deadline=None)
@given(positions=st.lists(st.floats(-1.0, 2.0), min_size=6, max_size=6),
       words=st.lists(st.sampled_from([0x0237, 0x1237, 0x0240, 0x0221, 0x0208, 0x3237]),
                      min_size=6, max_size=6))
def test_the_firmware_sends_no_target_outside_the_stroke_on_random_feedback(positions, words):
    """The whole firmware, active on scripted drives, then fed random TPDO1s for 20 cycles."""
    from bus.codec import DEFAULT_CODEC, encode
    from test_hal import FakeDrives, ImuScript, bus_pair

    clock = SimulatedClock(0.0)
    fw_bus, peer, sniffer = bus_pair(3)
    try:
        fw = Firmware(FirmwareConfig(firmware=FirmwareParams()), fw_bus, clock)
        drives = FakeDrives(peer, clock, initial_m=fw.neutral_legs)
        imu = ImuScript(peer)
        fw.configure()
        for k in range(40):
            if k == 3:
                fw.activate()
            fw.cycle()
            drives.step()
            clock.advance(0.005)
            imu.send(f_y=0.0, f_z=9.81, omega=0.0)
        assert fw.state is FirmwareState.ACTIVE
        for k in range(20):
            for i, node in enumerate(range(1, 7)):
                peer.send(encode("TPDO1", {"actual_position": positions[i] + 0.01 * k,
                                           "statusword": words[i]}, node=node))
            fw.cycle()
            clock.advance(0.005)
            imu.send(f_y=0.0, f_z=9.81, omega=0.0)
        sent = []
        while (msg := sniffer.recv(0)) is not None:
            d = DEFAULT_CODEC.try_decode(msg)
            if d.ok and d.name == "RPDO1":
                sent.append(d.values["target_position"])
        assert min(sent) >= STROKE[0] - 1e-12 and max(sent) <= STROKE[1] + 1e-12
    finally:
        for b in (fw_bus, peer, sniffer):
            b.shutdown()


def test_statusword_helper_sets_bit_12_only_in_operation_enabled():
    assert statusword_for_state(DriveState.OPERATION_ENABLED) & StatuswordBit.TARGET_FOLLOWED
    assert not statusword_for_state(DriveState.OPERATION_ENABLED, target_followed=False) & 0x1000
    assert not statusword_for_state(DriveState.SWITCHED_ON) & StatuswordBit.TARGET_FOLLOWED
    assert NmtState.PRE_OPERATIONAL == 0x7F


# ---------------------------------------------------------------------------------------------
# aac firmware + aac emulate in separate processes: configure over the bus, then refuse (exit 7)
# ---------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_firmware_configures_factory_drives_over_the_bus_and_refuses_an_unhomed_one_exit_7(
        tmp_path, processes):
    from test_cross_process import AAC, TOLERANT_CONFIG, _start_server

    bus_args = _start_server(processes)
    config = tmp_path / "aac.toml"
    config.write_text(TOLERANT_CONFIG + '\n[hil.drives]\nprofile = "factory"\n'
                      'position_offset_m = [0.0, -0.39, 0.0, 0.0, 0.0, 0.0]\n')
    processes.start("firmware", [*AAC, "firmware", *bus_args, "--config", str(config),
                                 "--bringup-timeout", "30"])
    processes.wait_for_text("firmware", "waiting up to", 30)
    processes.start("emulate", [*AAC, "emulate", "--scenario", "horizontal", "--duration", "1",
                                *bus_args, "--config", str(config), "--wait-enable", "60"])
    status = processes.wait_exit("firmware", 60)
    text = processes.text("firmware")
    print("\n".join(line for line in text.splitlines()
                    if any(k in line for k in ("brought up", "refused", "exit", "overrun"))))
    assert status == 7, text[-4000:]
    assert text.count("objects written and read back") == 6, text[-4000:]  # all six configured
    assert "drives refused to enable" in text
    assert "leg 2 (node 2) reports 0.000" in text and "outside its stroke [0.270, 0.520] m" in text
    assert "legs at neutral" not in text and "Traceback" not in text
    assert "exit 7: drives refused to enable" in text


@pytest.fixture
def processes(tmp_path, request):
    from test_cross_process import Processes

    group = Processes(tmp_path)
    request.addfinalizer(group.kill_all)
    return group
