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
``feed(decoded, t_received_s)``; the receive time is the dispatcher's clock at the drain. Every
frame's own timestamp (``msg.timestamp``) also goes to :class:`FrameClock` (``frame_clock``),
which maps bus timestamps onto the firmware's clock for sinks that want the frame's receive
time rather than the drain time (the IMU source).
"""
from __future__ import annotations

import math
from typing import Any

import can

from bus.codec import DEFAULT_CODEC, Codec, DecodeFailureReason
from hal.clock import SimulatedClock

__all__ = ["FrameDispatcher", "FrameClock"]

_UNKNOWN = DecodeFailureReason.UNKNOWN_ID
_ERROR = DecodeFailureReason.ERROR_FRAME


class FrameClock:
    """Maps frame receive timestamps (the bus's clock) onto the firmware's clock.

    A timestamp that already lies on the firmware clock (within [t_drain - max_wait_s, t_drain]:
    the HIL, where the emulated bus stamps frames with the simulated time, or a firmware clock on
    the bus's time base) is used as it is. Otherwise, and only when ``allow_offset`` (a real-time
    firmware clock; never a simulated one, whose rate has nothing to do with the bus's), an
    offset is estimated: ``o`` (local = frame timestamp + o) is the running minimum of the lag
    ``t_drain - timestamp`` over all frames (the frame drained soonest after it arrived),
    allowed to rise by ``slew`` s/s so it follows a bus clock that runs slower; if the lags of
    a whole ``window_s`` stay more than ``max_wait_s`` above it (the bus clock stepped), it is
    re-seeded. The timestamps are trusted only once a window has shown that they advance at the
    firmware clock's rate within ``rate_tolerance`` (a bus that stamps wall-clock time against a
    simulated firmware clock never is); until then, and for frames without a timestamp (0),
    :meth:`local_time` returns the drain time. A mapped time is clamped to
    [t_drain - max_wait_s, t_drain]: never later than the drain, never older than a frame can
    plausibly have waited.
    """

    def __init__(self, max_wait_s: float = 0.05, slew: float = 1e-4, window_s: float = 0.5,
                 rate_tolerance: float = 0.05, allow_offset: bool = True) -> None:
        self.allow_offset = bool(allow_offset)
        self.direct = 0
        self.max_wait_s = float(max_wait_s)
        self.slew = float(slew)
        self.window_s = float(window_s)
        self.rate_tolerance = float(rate_tolerance)
        self.offset_s = math.nan
        self.trusted = False
        self.reseeds = 0
        self.clamped = 0
        self._t_obs = math.nan
        self._win_t0 = math.nan      # (local, timestamp) at the window's start
        self._win_ts0 = math.nan
        self._win_min_lag = math.inf

    def observe(self, timestamp: float, now: float) -> None:
        """One frame stamped ``timestamp`` (bus clock) drained at ``now`` (firmware clock)."""
        if not timestamp > 0.0 or timestamp == math.inf:
            return
        lag = now - timestamp
        o = self.offset_s
        if o != o:
            self.offset_s = lag
            self._t_obs = self._win_t0 = now
            self._win_ts0 = timestamp
            self._win_min_lag = lag
            return
        if now > self._t_obs:
            o += self.slew * (now - self._t_obs)
            self._t_obs = now
        if lag < o:
            o = lag
        if lag < self._win_min_lag:
            self._win_min_lag = lag
        span = now - self._win_t0
        if span >= self.window_s:
            rate = (timestamp - self._win_ts0) / span
            self.trusted = abs(rate - 1.0) <= self.rate_tolerance
            if self._win_min_lag > o + self.max_wait_s:
                o = self._win_min_lag
                self.reseeds += 1
            self._win_t0, self._win_ts0, self._win_min_lag = now, timestamp, lag
        self.offset_s = o

    def local_time(self, timestamp: float, now: float) -> float:
        """The frame's receive time on the firmware clock (``now``: its drain time)."""
        if not timestamp > 0.0:
            return now
        if now - self.max_wait_s <= timestamp <= now:
            self.direct += 1
            return timestamp
        if not (self.allow_offset and self.trusted):
            return now
        t = timestamp + self.offset_s
        if t >= now:
            return now
        if t < now - self.max_wait_s:
            self.clamped += 1
            return now - self.max_wait_s
        return t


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
        self.frame_clock = FrameClock(allow_offset=not isinstance(clock, SimulatedClock))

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
        observe = self.frame_clock.observe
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
            observe(msg.timestamp, now)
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
