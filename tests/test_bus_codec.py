"""Codec generated from the message table: round trips, refusals, malformed frames, bus load."""

from __future__ import annotations

import dataclasses
import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_strategies import values_strategy
from bus import codec
from bus.codec import (Codec, DecodeError, Decoded, DecodeFailure, DecodeFailureReason,
                       EncodeError, decode, encode, try_decode)
from bus.load import bus_load, frame_bits_worst_case, frame_rates_from_cycle_times
from bus.messages import (DEFAULT_TABLE, Controlword, DriveState, MessageDef, Signal,
                          build_table, controlword_toward_operation_enabled,
                          drive_state_from_statusword, j1939_split_id, statusword_following_error,
                          statusword_for_state)

MESSAGES = list(DEFAULT_TABLE)
MESSAGE_IDS = [m.name for m in MESSAGES]
SIGNALS = [(m, s) for m in MESSAGES for s in m.signals]
SIGNAL_IDS = [f"{m.name}.{s.name}" for m, s in SIGNALS]
HYPOTHESIS = settings(derandomize=True, deadline=None, max_examples=60,
                      suppress_health_check=[HealthCheck.too_slow])


def some_valid_values(message: MessageDef) -> dict:
    """A fixed valid value for every signal (the middle of its range)."""
    values = {}
    for sig in message.signals:
        raw_min, raw_max = sig.raw_limits
        raw = (raw_min + raw_max) // 2
        values[sig.name] = raw if sig.is_integer else raw * sig.scale + sig.offset
    return values


def encode_def(message: MessageDef, values: dict) -> can.Message:
    return encode(message.kind, values, node=message.node) if message.node else \
        encode(message.name, values)


# ---- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("message", MESSAGES, ids=MESSAGE_IDS)
@HYPOTHESIS
@given(data=st.data())
def test_round_trip_within_half_lsb(message, data):
    values = data.draw(values_strategy(message))
    frame = encode_def(message, values)
    assert frame.arbitration_id == message.frame_id
    assert frame.is_extended_id == message.is_extended
    assert frame.dlc == len(frame.data) == message.dlc
    decoded = decode(frame)
    assert decoded is not None and decoded.ok
    assert (decoded.name, decoded.node) == (message.kind, message.node)
    assert decoded.message is message
    assert set(decoded.values) == set(values)
    for sig in message.signals:
        sent, got = values[sig.name], decoded.values[sig.name]
        if sent is None:
            assert got is None
        elif sig.is_integer:
            assert got == sent and isinstance(got, int)
        else:
            assert abs(got - sent) <= sig.scale / 2 + 1e-9 * max(1.0, abs(sent)), sig.name


def test_encode_by_name_kind_node_and_definition_agree():
    values = {"target_position": 0.4125, "controlword": int(Controlword.ENABLE_OPERATION)}
    by_kind = encode("RPDO1", values, node=4)
    by_name = encode("RPDO1_4", values)
    by_def = encode(DEFAULT_TABLE.get("RPDO1", 4), values)
    assert by_kind.arbitration_id == by_name.arbitration_id == by_def.arbitration_id == 0x204
    assert bytes(by_kind.data) == bytes(by_name.data) == bytes(by_def.data)
    assert bytes(by_kind.data) == (412500).to_bytes(4, "little", signed=True) + b"\x0f\x00"


def test_frame_ids_follow_the_conventions():
    assert codec.frame_id("ACC") == 2 << 26 | 0xF02D << 8 | 0x80 == 0x08F02D80
    assert codec.frame_id("ARI") == 0x08F02A80
    assert j1939_split_id(codec.frame_id("ARI")) == (2, 61482, 0x80)
    assert codec.frame_id("NMT") == 0x000 and codec.frame_id("SYNC") == 0x080
    for node in range(1, 7):
        assert codec.frame_id("EMCY", node) == 0x080 + node
        assert codec.frame_id("TPDO1", node) == 0x180 + node
        assert codec.frame_id("RPDO1", node) == 0x200 + node
        assert codec.frame_id("HEARTBEAT", node) == 0x700 + node
    assert codec.frame_id("FW_STATUS") == 0x680
    assert DEFAULT_TABLE.get("ACC").is_extended and not DEFAULT_TABLE.get("SYNC").is_extended


def test_configured_table_moves_ids():
    table = build_table(drive_nodes=(11, 12), imu_source_address=0x30, imu_priority=3)
    custom = Codec(table)
    assert custom.frame_id("RPDO1", 12) == 0x20C
    assert custom.frame_id("ACC") == 3 << 26 | 0xF02D << 8 | 0x30
    assert table.nodes == (11, 12)
    with pytest.raises(EncodeError, match="no node 1"):
        custom.encode("RPDO1", {"target_position": 0.3, "controlword": 6}, node=1)


def test_colliding_ids_are_refused():
    with pytest.raises(ValueError, match="share id"):
        build_table(firmware_status_id=0x181)
    with pytest.raises(ValueError, match="1..127"):
        build_table(drive_nodes=(0,))


def test_wire_units_of_the_imu():
    """ACC 0.01 m/s^2 per bit, offset -320; ARI 1/128 deg/s per bit, offset -250 deg/s."""
    acc = DEFAULT_TABLE.get("ACC")
    values = {**some_valid_values(acc), "longitudinal_acceleration": 1.5,
              "vertical_acceleration": 9.81, "lateral_acceleration": -0.25}
    data = bytes(encode("ACC", values).data)
    assert int.from_bytes(data[0:2], "little") == 32000 - 25
    assert int.from_bytes(data[2:4], "little") == 32150
    assert int.from_bytes(data[4:6], "little") == 32981
    ari = DEFAULT_TABLE.get("ARI")
    values = {**some_valid_values(ari), "pitch_rate": math.radians(1.0),
              "yaw_rate": math.radians(-250.0)}
    data = bytes(encode("ARI", values).data)
    assert int.from_bytes(data[0:2], "little") == 250 * 128 + 128
    assert int.from_bytes(data[4:6], "little") == 0
    decoded = decode(encode("ARI", values))
    assert decoded.values["pitch_rate"] == pytest.approx(math.radians(1.0), abs=1e-12)


def test_j1939_not_available_and_error_ranges_decode_to_none():
    acc = DEFAULT_TABLE.get("ACC")
    values = {**some_valid_values(acc), "vertical_acceleration": None,
              "measurement_latency": None}
    frame = encode("ACC", values)
    assert bytes(frame.data)[4:6] == b"\xff\xff" and frame.data[7] == 0xFF
    assert frame.data[6] >> 6 == 0b11, "reserved bits of J1939 frames are sent as 1"
    for raw in (0xFB00, 0xFDFF, 0xFE00, 0xFEFF, 0xFF00, 0xFFFF):
        data = bytearray(frame.data)
        data[0:2] = raw.to_bytes(2, "little")
        got = decode(can.Message(arbitration_id=frame.arbitration_id, data=data))
        assert got.values["lateral_acceleration"] is None
    data[0:2] = (0xFAFF).to_bytes(2, "little")
    got = decode(can.Message(arbitration_id=frame.arbitration_id, data=data))
    assert got.values["lateral_acceleration"] == pytest.approx(322.55)


def test_j1939_priority_is_ignored_on_receive():
    ari = DEFAULT_TABLE.get("ARI")
    frame = encode("ARI", some_valid_values(ari))
    other_priority = (frame.arbitration_id & 0x03FFFFFF) | 6 << 26
    got = decode(can.Message(arbitration_id=other_priority, data=frame.data))
    assert got is not None and got.name == "ARI"
    other_source = frame.arbitration_id ^ 0x01
    assert decode(can.Message(arbitration_id=other_source, data=frame.data)) is None


def test_choice_names_encode_to_their_values():
    nmt = encode("NMT", {"command": "reset_node", "target_node": 0})
    assert bytes(nmt.data) == b"\x81\x00"
    with pytest.raises(EncodeError, match="choices"):
        encode("NMT", {"command": "reboot", "target_node": 0})


def test_decoded_is_frozen():
    got = decode(encode("SYNC", {}))
    with pytest.raises(AttributeError):
        got.name = "x"  # type: ignore[misc]
    assert got.values == {} and got.timestamp == 0.0


# ---- refusals: never wrap, never clip ------------------------------------------------------


def _check_refused(message: MessageDef, sig: Signal, value) -> None:
    values = {**some_valid_values(message), sig.name: value}
    with pytest.raises(EncodeError) as info:
        encode_def(message, values)
    assert info.value.message_name == message.name
    assert info.value.signal_name == sig.name
    assert message.name in str(info.value) and sig.name in str(info.value)


@pytest.mark.parametrize(("message", "sig"), SIGNALS, ids=SIGNAL_IDS)
def test_non_finite_and_boundary_values_are_refused(message, sig):
    raw_min, raw_max = sig.raw_limits
    lsb = sig.scale
    for bad in (math.nan, math.inf, -math.inf,
                sig.maximum + lsb, sig.minimum - lsb, "fast", [1]):
        _check_refused(message, sig, bad)
    if sig.is_integer:
        _check_refused(message, sig, raw_min + 0.5)
    if sig.invalid_raw is None:
        _check_refused(message, sig, None)


@pytest.mark.parametrize(("message", "sig"), SIGNALS, ids=SIGNAL_IDS)
@settings(derandomize=True, deadline=None, max_examples=25)
@given(data=st.data())
def test_out_of_range_values_raise_instead_of_wrapping(message, sig, data):
    margin = sig.scale  # more than half an LSB beyond the limit
    above = st.floats(min_value=sig.maximum + margin, allow_nan=False)
    below = st.floats(max_value=sig.minimum - margin, allow_nan=False)
    if sig.is_integer:
        raw_min, raw_max = sig.raw_limits
        above = st.integers(min_value=raw_max + 1)
        below = st.integers(max_value=raw_min - 1)
    _check_refused(message, sig, data.draw(st.one_of(above, below)))


def test_missing_and_unknown_signals_are_named():
    with pytest.raises(EncodeError, match=r"RPDO1_2: missing controlword"):
        encode("RPDO1", {"target_position": 0.3}, node=2)
    with pytest.raises(EncodeError, match=r"unknown speed"):
        encode("RPDO1", {"target_position": 0.3, "controlword": 6, "speed": 1}, node=2)
    with pytest.raises(EncodeError, match=r"missing controlword; unknown speed"):
        encode("RPDO1", {"target_position": 0.3, "speed": 1}, node=2)
    with pytest.raises(EncodeError, match="unknown message"):
        encode("NOPE", {})
    with pytest.raises(EncodeError, match="give node"):
        encode("TPDO1", {"actual_position": 0.3, "statusword": 0})
    with pytest.raises(EncodeError, match="belongs to no node"):
        encode("SYNC", {}, node=1)


def test_error_classes_are_value_errors():
    assert issubclass(EncodeError, ValueError) and issubclass(DecodeError, ValueError)


# ---- malformed and foreign frames ----------------------------------------------------------


@pytest.mark.parametrize("message", MESSAGES, ids=MESSAGE_IDS)
def test_wrong_dlc_is_reported(message):
    for length in range(0, 9):
        if length == message.dlc:
            continue
        frame = can.Message(arbitration_id=message.frame_id, is_extended_id=message.is_extended,
                            data=bytes(length))
        result = try_decode(frame)
        assert not result.ok and isinstance(result, DecodeFailure)
        assert result.reason is DecodeFailureReason.WRONG_DLC
        assert result.message is message and result.dlc == length
        with pytest.raises(DecodeError, match=rf"{message.name}: DLC {length}, expected"):
            decode(frame)


def test_unknown_remote_and_error_frames():
    unknown = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x00")
    assert decode(unknown) is None
    assert try_decode(unknown).reason is DecodeFailureReason.UNKNOWN_ID
    standard_id_as_extended = can.Message(arbitration_id=0x181, is_extended_id=True,
                                          data=bytes(6))
    assert try_decode(standard_id_as_extended).reason is DecodeFailureReason.UNKNOWN_ID
    guarding = can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True,
                           dlc=1)
    assert decode(guarding) is None
    assert try_decode(guarding).reason is DecodeFailureReason.REMOTE_FRAME
    error = can.Message(arbitration_id=0x181, is_extended_id=False, is_error_frame=True)
    assert decode(error) is None
    assert try_decode(error).reason is DecodeFailureReason.ERROR_FRAME


frames = st.builds(
    lambda extended, ident, data, remote, error: can.Message(
        arbitration_id=ident & (0x1FFFFFFF if extended else 0x7FF), is_extended_id=extended,
        data=None if remote else data, dlc=len(data), is_remote_frame=remote,
        is_error_frame=error),
    st.booleans(),
    st.one_of(st.integers(0, 0x1FFFFFFF), st.sampled_from([m.frame_id for m in MESSAGES])),
    st.binary(max_size=8), st.booleans(), st.booleans())


@settings(derandomize=True, deadline=None, max_examples=2000)
@given(frame=frames)
def test_fuzz_decoding_raises_only_documented_errors(frame):
    result = try_decode(frame)
    assert isinstance(result, (Decoded, DecodeFailure))
    try:
        decoded = decode(frame)
    except DecodeError:
        assert result.reason is DecodeFailureReason.WRONG_DLC
    else:
        assert (decoded is None) == (not result.ok)
        if decoded is not None:
            assert decoded.values == result.values


# ---- CiA 402 helpers -----------------------------------------------------------------------


def test_controlword_constants():
    assert (Controlword.SHUTDOWN, Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION,
            Controlword.QUICK_STOP, Controlword.DISABLE_VOLTAGE, Controlword.FAULT_RESET) == \
        (0x06, 0x07, 0x0F, 0x02, 0x00, 0x80)


@pytest.mark.parametrize(("statusword", "state"), [
    (0x0021, DriveState.READY_TO_SWITCH_ON), (0x0031, DriveState.READY_TO_SWITCH_ON),
    (0x0023, DriveState.SWITCHED_ON), (0x0233, DriveState.SWITCHED_ON),
    (0x0027, DriveState.OPERATION_ENABLED), (0x1637, DriveState.OPERATION_ENABLED),
    (0x0008, DriveState.FAULT), (0x0218, DriveState.FAULT), (0x00A8, DriveState.FAULT),
    (0x0040, DriveState.SWITCH_ON_DISABLED), (0x0250, DriveState.SWITCH_ON_DISABLED),
    (0x0000, DriveState.NOT_READY_TO_SWITCH_ON), (0x0007, DriveState.QUICK_STOP_ACTIVE),
    (0x000F, DriveState.FAULT_REACTION_ACTIVE), (0x0001, DriveState.UNKNOWN),
])
def test_drive_state_from_statusword(statusword, state):
    assert drive_state_from_statusword(statusword) is state


def test_statusword_helpers_round_trip():
    for state in DriveState:
        if state is DriveState.UNKNOWN:
            continue
        word = statusword_for_state(state, following_error=True)
        assert drive_state_from_statusword(word) is state
        assert statusword_following_error(word)
        assert not statusword_following_error(statusword_for_state(state))
    assert statusword_following_error(0x2027) and not statusword_following_error(0x0027)


def test_enable_sequence_reaches_operation_enabled():
    state, previous = DriveState.FAULT, 0
    transitions = {(DriveState.FAULT, 0x80): DriveState.SWITCH_ON_DISABLED,
                   (DriveState.SWITCH_ON_DISABLED, 0x06): DriveState.READY_TO_SWITCH_ON,
                   (DriveState.READY_TO_SWITCH_ON, 0x07): DriveState.SWITCHED_ON,
                   (DriveState.SWITCHED_ON, 0x0F): DriveState.OPERATION_ENABLED}
    for _ in range(4):
        previous = controlword_toward_operation_enabled(state, previous)
        state = transitions[(state, previous)]
    assert state is DriveState.OPERATION_ENABLED


# ---- bus load ------------------------------------------------------------------------------


def test_frame_bits_formula_against_hand_computed_examples():
    # standard, 8 bytes: 64 + 47 + floor((34 + 64 - 1) / 4) = 111 + 24 = 135
    assert frame_bits_worst_case(8, extended=False) == 135
    # extended, 8 bytes: 64 + 67 + floor((54 + 64 - 1) / 4) = 131 + 29 = 160
    assert frame_bits_worst_case(8, extended=True) == 160
    # standard, 0 bytes (SYNC): 47 + floor(33 / 4) = 55; 6 bytes (PDO): 48 + 47 + 20 = 115
    assert frame_bits_worst_case(0, extended=False) == 55
    assert frame_bits_worst_case(6, extended=False) == 115
    with pytest.raises(ValueError):
        frame_bits_worst_case(9, extended=False)


def test_bus_load_of_the_control_cycle():
    rates = {"SYNC": 200, "RPDO1": 200, "TPDO1": 200, "ACC": 200, "ARI": 200}
    expected_bits = 200 * (55 + 6 * 115 + 6 * 115 + 2 * 160)
    assert bus_load(rates, 1_000_000) == pytest.approx(expected_bits / 1e6)
    assert bus_load({"RPDO1_1": 100}, 500_000) == pytest.approx(100 * 115 / 500_000)
    cyclic = bus_load(frame_rates_from_cycle_times(), 500_000)
    assert 0 < cyclic < 1
    with pytest.raises(KeyError):
        bus_load({"NOPE": 1}, 500_000)


def test_message_definitions_are_checked():
    sig = DEFAULT_TABLE.get("TPDO1", 1).signals[0]
    with pytest.raises(ValueError, match="beyond DLC"):
        dataclasses.replace(DEFAULT_TABLE.get("TPDO1", 1), dlc=3)
    with pytest.raises(ValueError, match="does not fit"):
        dataclasses.replace(sig, maximum=1e9)
