"""One non-blocking drain of the bus per control cycle, routing decoded frames to their sinks.

:meth:`FrameDispatcher.poll` calls ``bus.recv(timeout=0)`` until the receive queue is empty or
``max_frames`` frames were taken (a flood of unrelated frames cannot stall the loop: the rest
waits for the next cycle, counted in ``drain_limit_hits``). Every frame goes through
:func:`bus.codec.Codec.try_decode`, which never raises; frames are counted, never raised:

- ``unknown_frames``: an id that is not in the message table;
- ``malformed_frames``: a known id with the wrong DLC (or a remote frame of a known id);
- ``error_frames``: CAN error frames;
- ``ignored_frames``: valid frames of the table that no sink takes (our own RPDO / SYNC /
  FW_STATUS echoed back, or drives that are not ours);
- ``recv_errors``: the backend raised from ``recv`` (the drain stops for this cycle);
- ``sink_errors``: a sink raised (a bug; the frame is dropped, the loop goes on).

A sink has ``handled_kinds`` (message kinds such as "ACC", "TPDO1") and
``feed(decoded, t_received_s)``; the receive time is the dispatcher's clock at the drain.
"""
from __future__ import annotations

from typing import Any

import can

from bus.codec import DEFAULT_CODEC, Codec, DecodeFailureReason

__all__ = ["FrameDispatcher"]

_UNKNOWN = DecodeFailureReason.UNKNOWN_ID
_ERROR = DecodeFailureReason.ERROR_FRAME


class FrameDispatcher:
    """Drains ``bus`` once per cycle and feeds the attached sinks (see module doc)."""

    def __init__(self, bus: can.BusABC, clock: Any, codec: Codec = DEFAULT_CODEC,
                 max_frames: int = 32) -> None:
        if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
            raise ValueError(f"max_frames must be an integer >= 1, got {max_frames!r}")
        self.bus = bus
        self.clock = clock
        self.codec = codec
        self.max_frames = max_frames
        self._routes: dict[str, Any] = {}
        self.frames = 0
        self.unknown_frames = 0
        self.malformed_frames = 0
        self.error_frames = 0
        self.ignored_frames = 0
        self.recv_errors = 0
        self.sink_errors = 0
        self.drain_limit_hits = 0
        self.last_frames_drained = 0

    def attach(self, sink: Any) -> None:
        """Route every kind in ``sink.handled_kinds`` to ``sink.feed``."""
        for kind in sink.handled_kinds:
            if kind in self._routes and self._routes[kind] != sink.feed:
                raise ValueError(f"message kind {kind!r} already has a sink")
            self._routes[kind] = sink.feed

    def poll(self) -> int:
        """Drain up to ``max_frames`` frames without blocking; returns how many were taken."""
        recv = self.bus.recv
        decode = self.codec.try_decode
        routes = self._routes
        now = self.clock.now()
        n = 0
        while n < self.max_frames:
            try:
                msg = recv(0.0)
            except (can.CanError, OSError, ValueError):
                self.recv_errors += 1
                break
            if msg is None:
                break
            n += 1
            result = decode(msg)
            if not result.ok:
                reason = result.reason
                if reason is _UNKNOWN:
                    self.unknown_frames += 1
                elif reason is _ERROR:
                    self.error_frames += 1
                else:
                    self.malformed_frames += 1
                continue
            feed = routes.get(result.name)
            if feed is None:
                self.ignored_frames += 1
                continue
            try:
                feed(result, now)
            except Exception:  # noqa: BLE001 - a sink bug must not stop the control loop
                self.sink_errors += 1
        else:
            self.drain_limit_hits += 1
        self.frames += n
        self.last_frames_drained = n
        return n

    def counters(self) -> dict[str, int]:
        return {"frames_received": self.frames, "unknown_frames": self.unknown_frames,
                "malformed_frames": self.malformed_frames, "error_frames": self.error_frames,
                "ignored_frames": self.ignored_frames, "recv_errors": self.recv_errors,
                "sink_errors": self.sink_errors, "drain_limit_hits": self.drain_limit_hits}
