"""Opening buses by python-can's conventions (virtual in-process; vcan only where it exists)."""

from __future__ import annotations

import argparse
import socket
import uuid

import can
import can.util
import pytest

from bus.codec import decode, encode
from hal.canbus import (BusOpenError, BusParams, add_bus_arguments, open_bus, open_bus_from_args,
                        resolve_bus_config)


def _kernel_has_pf_can() -> bool:
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (AttributeError, OSError):
        return False
    sock.close()
    return True


def _vcan0_exists() -> bool:
    try:
        return _kernel_has_pf_can() and socket.if_nametoindex("vcan0") > 0
    except OSError:
        return False


@pytest.fixture(autouse=True)
def no_ambient_can_config(monkeypatch):
    """Tests see no CAN_* variables, no can.rc and no config files of the machine."""
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(can, "rc", {})
    monkeypatch.setattr(can.util, "load_file_config", lambda path=None, section="default": {})


@pytest.fixture
def channel() -> str:
    return f"test-{uuid.uuid4().hex}"


def test_virtual_buses_carry_encoded_frames(channel):
    with open_bus("virtual", channel) as sender, open_bus("virtual", channel) as receiver:
        sent = encode("TPDO1", {"actual_position": 0.3125, "statusword": 0x0237}, node=2)
        sender.send(sent)
        received = receiver.recv(timeout=1.0)
        assert received is not None
        decoded = decode(received)
        assert (decoded.name, decoded.node) == ("TPDO1", 2)
        assert decoded.values == {"actual_position": pytest.approx(0.3125), "statusword": 0x0237}
        assert decoded.timestamp == received.timestamp > 0


def test_unknown_interface_gives_bus_open_error():
    with pytest.raises(BusOpenError, match="interface='no_such_bus'.*unknown interface") as info:
        open_bus("no_such_bus", "can0")
    assert isinstance(info.value, RuntimeError)
    assert info.value.interface == "no_such_bus" and info.value.channel == "can0"


def test_nothing_configured_gives_bus_open_error():
    with pytest.raises(BusOpenError, match="no interface given"):
        open_bus()


def test_environment_chooses_the_bus(monkeypatch, channel):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    monkeypatch.setenv("CAN_BITRATE", "250000")
    assert resolve_bus_config() == {"interface": "virtual", "channel": channel,
                                    "bitrate": 250000}
    with open_bus() as bus:
        assert isinstance(bus, can.interfaces.virtual.VirtualBus)
        assert bus.channel_id == channel


def test_explicit_arguments_beat_config_beat_environment(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can0")
    monkeypatch.setenv("CAN_BITRATE", "125000")
    config = {"interface": "virtual", "channel": "from-config", "bitrate": None}
    resolved = resolve_bus_config(config=config)
    assert resolved["interface"] == "virtual" and resolved["channel"] == "from-config"
    assert resolved["bitrate"] == 125000
    resolved = resolve_bus_config(channel="from-args", bitrate=500000, config=config)
    assert (resolved["interface"], resolved["channel"], resolved["bitrate"]) == \
        ("virtual", "from-args", 500000)


def test_can_rc_is_honoured(monkeypatch, channel):
    monkeypatch.setattr(can, "rc", {"interface": "virtual", "channel": channel})
    with open_bus() as bus:
        assert bus.channel_id == channel


def test_bus_arguments_like_python_can_scripts(channel):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args(["-i", "virtual", "-c", channel, "-b", "500000"])
    assert (args.interface, args.channel, args.bitrate) == ("virtual", channel, 500000)
    assert vars(parser.parse_args([])) == {}  # unset: the configuration and can.conf apply
    with open_bus_from_args(args) as bus:
        assert bus.channel_id == channel
    for bad in (["-i", "no_such_bus"], ["-b", "-5"], ["-b", "0"], ["-b", "fast"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_bus_arguments_are_python_cans_own(channel):
    """--bus-kwargs, --filter, --fd, --timing come from can.cli; -i lists its choices once."""
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args(["-i", "virtual", "-c", channel, "--bus-kwargs",
                              "receive_own_messages=True", "--filter", "701:7FF"])
    assert args.can_filters == [{"can_id": 0x701, "can_mask": 0x7FF}]
    assert parser.parse_args(["--fd", "--data-bitrate", "2000000"]).fd is True
    with open_bus_from_args(args) as bus:
        assert bus.receive_own_messages is True  # --bus-kwargs reached the backend
        bus.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        got = [bus.recv(0.5), bus.recv(0.05)]
        assert got[0] is not None and got[0].arbitration_id == 0x701
        assert got[1] is None  # 0x181 did not pass the --filter
    text = parser.format_help()
    assert text.count("udp_multicast") == 1, text


def test_command_line_wins_over_bus_section_which_wins_over_can_conf(monkeypatch, channel):
    monkeypatch.setattr(can, "rc", {"interface": "virtual", "channel": "from-can-conf"})
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    section = BusParams(channel=channel + "-section")
    with open_bus_from_args(parser.parse_args([])) as bus:
        assert bus.channel_id == "from-can-conf"
    with open_bus_from_args(parser.parse_args([]), config=section) as bus:
        assert bus.channel_id == channel + "-section"
    with open_bus_from_args(parser.parse_args(["-c", channel]), config=section) as bus:
        assert bus.channel_id == channel
    with pytest.raises(BusOpenError, match=r"interface='remote' channel='ws://127.0.0.1:1/'"):
        open_bus_from_args(parser.parse_args(["-i", "remote", "-c", "ws://127.0.0.1:1/"]))


@pytest.mark.parametrize("table, key", [({"interface": "nope"}, "bus.interface"),
                                        ({"bitrate": -5}, "bus.bitrate"),
                                        ({"bitrate": 0}, "bus.bitrate")])
def test_bad_bus_section_is_refused_at_load(table, key):
    from tools.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=key) as info:
        config_from_dict({"bus": table})
    assert "bus: bus." not in str(info.value)  # the key named once, not twice


def test_remote_bus_server_address_is_passed_through():
    resolved = resolve_bus_config("remote", "ws://127.0.0.1:1/")
    assert (resolved["interface"], resolved["channel"]) == ("remote", "ws://127.0.0.1:1/")
    with pytest.raises(BusOpenError, match="ws://127.0.0.1:1/"):
        open_bus("remote", "ws://127.0.0.1:1/")  # nothing listens on port 1


@pytest.mark.skipif(_kernel_has_pf_can(), reason="kernel has SocketCAN; the error path is moot")
def test_socketcan_without_pf_can_names_the_problem():
    with pytest.raises(BusOpenError, match=r"interface='socketcan' channel='vcan0'.*PF_CAN"):
        open_bus("socketcan", "vcan0")


@pytest.mark.skipif(not _vcan0_exists(),
                    reason="needs SocketCAN with a vcan0 interface (this kernel lacks PF_CAN/vcan)")
def test_socketcan_vcan0_round_trip():
    with open_bus("socketcan", "vcan0", receive_own_messages=True) as bus:
        bus.send(encode("SYNC", {}))
        received = bus.recv(timeout=1.0)
        assert received is not None and decode(received).name == "SYNC"
