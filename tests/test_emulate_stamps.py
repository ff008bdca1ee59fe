"""``aac emulate``'s frames carry the instant the world put them on the wire (the sender's stamp),
not the instant a bus server in another process got round to them (docs/CONTRACTS.md)."""
from __future__ import annotations

import argparse
import time
import uuid

import can
import pytest

from tools.config import Config
from tools.emulate_cmd import _bus_keeps_sender_stamps, _StampingBus


class _FixedClock:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


@pytest.mark.parametrize("interface, keeps", [("virtual", True), ("remote", True),
                                              ("socketcan", False), ("slcan", False)])
def test_only_the_restamping_buses_are_asked_to_keep_the_sender_stamps(interface, keeps):
    args = argparse.Namespace(interface=interface, channel="x")
    assert _bus_keeps_sender_stamps(args, Config()) == ({"preserve_timestamps": True} if keeps else {})


def test_no_interface_anywhere_is_left_to_the_bus_opening_to_report(monkeypatch):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.setattr(can.util, "load_config", lambda **_: {"channel": None})
    assert _bus_keeps_sender_stamps(argparse.Namespace(), Config()) == {}


def test_a_frame_leaves_with_its_due_time_on_the_wall_clock_epoch():
    channel = f"stamps-{uuid.uuid4().hex[:8]}"
    with can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as tx, \
            can.Bus(interface="virtual", channel=channel) as rx:
        clock = _FixedClock(10.0)               # HIL time 10 s now
        before = time.time()
        bus = _StampingBus(tx, clock, None)
        after = time.time()
        bus.send(can.Message(timestamp=9.25, arbitration_id=0x123, data=b"\x01"))  # due 0.75 s ago
        got = rx.recv(1.0)
        assert got is not None and got.data == b"\x01"
        assert before - 0.75 - 1e-6 <= got.timestamp <= after - 0.75 + 1e-6
        t0 = time.time()
        bus.send(can.Message(timestamp=0.0, arbitration_id=0x124))   # no stamp: the sending time
        got = rx.recv(1.0)
        assert got is not None and t0 - 1e-6 <= got.timestamp <= time.time() + 1e-6
