"""The DBC generated from the table: cantools loads it, agrees with our codec, is up to date."""

from __future__ import annotations

import argparse

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_strategies import value_strategy
from bus.codec import Codec, decode, encode
from bus.dbc import (DEFAULT_DBC_PATH, add_dbc_arguments, generate_dbc, main, run_dbc,
                     write_dbc)
from bus.messages import DEFAULT_TABLE, MessageDef, build_table

MESSAGES = list(DEFAULT_TABLE)
MESSAGE_IDS = [m.name for m in MESSAGES]


@pytest.fixture(scope="module")
def database() -> cantools.database.can.Database:
    return cantools.database.load_string(generate_dbc(), database_format="dbc", strict=True)


def encode_def(message: MessageDef, values: dict):
    return encode(message.kind, values, node=message.node) if message.node else \
        encode(message.name, values)


def test_dbc_on_disk_is_up_to_date():
    assert DEFAULT_DBC_PATH.exists(), "bus/aac.dbc missing: run `python -m bus.dbc`"
    assert DEFAULT_DBC_PATH.read_text(encoding="utf-8") == generate_dbc(), \
        "bus/aac.dbc is out of date with bus/messages.py: run `python -m bus.dbc`"


def test_generation_is_deterministic():
    assert generate_dbc() == generate_dbc(build_table())


@pytest.mark.parametrize("message", MESSAGES, ids=MESSAGE_IDS)
def test_cantools_sees_the_table(database, message):
    loaded = database.get_message_by_name(message.name)
    assert loaded.frame_id == message.frame_id
    assert loaded.is_extended_frame == message.is_extended
    assert loaded.length == message.dlc
    assert loaded.cycle_time == message.cycle_time_ms
    assert loaded.senders == list(message.senders)
    assert loaded.protocol == ("j1939" if message.is_extended else None)
    assert loaded.comment == message.comment
    assert [s.name for s in loaded.signals] == [s.name for s in message.signals]
    for sig in message.signals:
        got = loaded.get_signal_by_name(sig.name)
        assert (got.start, got.length, got.byte_order, got.is_signed) == \
            (sig.start_bit, sig.length_bits, "little_endian", sig.signed)
        assert got.scale == sig.scale and got.offset == sig.offset
        assert got.minimum == sig.minimum and got.maximum == sig.maximum
        assert (got.unit or "") == sig.unit
        assert got.comment == sig.comment
        assert got.receivers == list(message.receivers)
        if sig.choices:
            assert {int(k): str(v) for k, v in got.choices.items()} == dict(sig.choices)
        else:
            assert not got.choices


@pytest.mark.parametrize("message", MESSAGES, ids=MESSAGE_IDS)
@settings(derandomize=True, deadline=None, max_examples=40,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_cantools_decoding_agrees_with_ours(database, message, data):
    values = data.draw(st.fixed_dictionaries({s.name: value_strategy(s)
                                              for s in message.signals}))
    frame = encode_def(message, values)
    ours = decode(frame).values
    loaded = database.get_message_by_frame_id(frame.arbitration_id)
    theirs = loaded.decode(bytes(frame.data), decode_choices=False)
    theirs_raw = loaded.decode(bytes(frame.data), decode_choices=False, scaling=False)
    assert set(theirs) == set(ours)
    for sig in message.signals:
        if ours[sig.name] is None:
            low, high = sig.invalid_raw
            assert low <= theirs_raw[sig.name] <= high
        else:
            assert theirs[sig.name] == pytest.approx(ours[sig.name], rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("message", MESSAGES, ids=MESSAGE_IDS)
@settings(derandomize=True, deadline=None, max_examples=40,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_cantools_encoding_agrees_with_ours(database, message, data):
    values = data.draw(st.fixed_dictionaries(
        {s.name: (st.integers(*s.raw_limits) if s.is_integer else
                  st.floats(s.minimum, s.maximum, allow_nan=False)) for s in message.signals}))
    ours = bytes(encode_def(message, values).data)
    theirs = database.get_message_by_name(message.name).encode(values, strict=True)
    used = 0
    for sig in message.signals:
        used |= ((1 << sig.length_bits) - 1) << sig.start_bit
    as_int = lambda data: int.from_bytes(data, "little")  # noqa: E731
    assert as_int(ours) & used == as_int(theirs) & used


def test_dbc_of_a_configured_table_loads():
    table = build_table(drive_nodes=(7, 8, 9), imu_source_address=0x21)
    text = generate_dbc(table)
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert db.get_message_by_name("TPDO1_9").frame_id == 0x189
    assert db.get_message_by_name("ACC").frame_id & 0xFF == 0x21
    frame = Codec(table).encode("TPDO1", {"actual_position": 0.5, "statusword": 0x27}, node=9)
    assert db.decode_message(frame.arbitration_id, bytes(frame.data))["actual_position"] == \
        pytest.approx(0.5)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_dbc_arguments(parser)
    return parser.parse_args(list(argv))


def test_check_fails_when_out_of_date(tmp_path, capsys):
    path = tmp_path / "aac.dbc"
    assert run_dbc(_args("--out", str(path), "--check")) == 1  # missing
    path.write_text(generate_dbc().replace("ACC", "ACX", 1), encoding="utf-8")
    assert run_dbc(_args("--out", str(path), "--check")) == 1  # stale
    assert "out of date" in capsys.readouterr().err
    assert run_dbc(_args("--out", str(path))) == 0
    assert run_dbc(_args("--out", str(path), "--check")) == 0
    assert path.read_text(encoding="utf-8") == generate_dbc()


def test_main_writes_the_file(tmp_path):
    path = tmp_path / "out.dbc"
    assert main(["--out", str(path)]) == 0
    assert path.read_text(encoding="utf-8") == generate_dbc()
    write_dbc(path, build_table(drive_nodes=(1,)))
    assert main(["--out", str(path), "--check"]) == 1
