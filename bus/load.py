"""Bus-load budget from worst-case frame lengths (docs/BUS.md, frame lengths).

Worst-case bits on the wire, bit stuffing included, for n data bytes:

- standard (11-bit id): ``8n + 47 + floor((34 + 8n - 1) / 4)``
- extended (29-bit id): ``8n + 67 + floor((54 + 8n - 1) / 4)``

(e.g. 135 bits for a standard 8-byte frame, 160 for an extended one).
"""

from __future__ import annotations

from collections.abc import Mapping

from bus.messages import DEFAULT_TABLE, MessageDef, MessageTable

__all__ = ["frame_bits_worst_case", "bus_load", "frame_rates_from_cycle_times"]


def frame_bits_worst_case(dlc: int, extended: bool) -> int:
    """Longest possible frame on the wire (bits, stuff bits and 3-bit interframe space incl.)
    for ``dlc`` data bytes (0..8)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc} not in 0..8")
    data_bits = 8 * dlc
    if extended:
        return data_bits + 67 + (54 + data_bits - 1) // 4
    return data_bits + 47 + (34 + data_bits - 1) // 4


def _messages_of(table: MessageTable, name: str) -> list[MessageDef]:
    """A full name ("TPDO1_3") is one message; a per-node kind ("TPDO1") is all its nodes."""
    try:
        return [table.get(name)]
    except KeyError:
        per_node = table.per_node(name)
        if not per_node:
            raise KeyError(f"unknown message {name!r}") from None
        return list(per_node.values())


def bus_load(frames_per_second: Mapping[str, float], bitrate: float,
             table: MessageTable = DEFAULT_TABLE) -> float:
    """Worst-case fraction of the bus's bit time in use (0..1; above 1 the bus is overloaded).

    ``frames_per_second`` maps a message name to its rate (1/s); a per-node kind ("RPDO1")
    stands for every node's message at that rate each.
    """
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate}")
    bits_per_second = 0.0
    for name, rate in frames_per_second.items():
        if not rate >= 0:
            raise ValueError(f"{name}: rate must be >= 0 frames/s, got {rate}")
        for message in _messages_of(table, name):
            bits_per_second += rate * frame_bits_worst_case(message.dlc, message.is_extended)
    return bits_per_second / bitrate


def frame_rates_from_cycle_times(table: MessageTable = DEFAULT_TABLE) -> dict[str, float]:
    """{message name: frames/s} of every cyclic message, from its nominal cycle time."""
    return {m.name: 1000.0 / m.cycle_time_ms for m in table if m.cycle_time_ms}
