"""A minimal in-process CAN bus for the lockstep HIL: python-can's BusABC, no threads, no deep copies.

python-can's ``virtual`` interface is made for threads: every send deep-copies the frame once per
receiver (``copy.deepcopy`` of a Message, ~50 us) and puts it into a thread-safe ``queue.Queue``.
In the lockstep HIL everything runs in one thread on a simulated clock, so a bus only has to hand
each receiver its own shallow copy (a new Message with the same fields and a fresh bytearray of
the data, so no receiver can change what another sees) in a deque. The firmware talks to it
through the same BusABC methods (``send``, ``recv``, filters, ``shutdown``) as to any python-can
bus, so its code path is the one that runs onboard.

Semantics as ``virtual`` with ``preserve_timestamps=True`` and ``receive_own_messages=False``:
frames arrive in send order, with the sender's timestamp, ``is_rx = True``. ``recv`` with a
timeout returns at once when nothing is queued: in one thread nothing can arrive while it waited.
"""
from __future__ import annotations

from collections import deque

import can

__all__ = ["LockstepChannel", "LockstepBus"]

_Message = can.Message


class LockstepChannel:
    """The buses that see each other's frames."""

    def __init__(self, name: str = "lockstep") -> None:
        self.name = name
        self.buses: list[LockstepBus] = []

    def bus(self) -> "LockstepBus":
        return LockstepBus(self)


class LockstepBus(can.BusABC):
    """One node's connection to a :class:`LockstepChannel`."""

    def __init__(self, link: LockstepChannel, can_filters=None, **kwargs) -> None:
        super().__init__(channel=link.name, can_filters=can_filters, **kwargs)
        self.channel_info = f"lockstep channel {link.name}"
        self._link = link
        self._queue: deque[can.Message] = deque()
        self._open = True
        link.buses.append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("the lockstep bus is shut down")
        for bus in self._link.buses:
            if bus is not self:
                # Message's parameters in their documented order (positional: half the cost of
                # keywords): timestamp, arbitration_id, is_extended_id, is_remote_frame,
                # is_error_frame, channel, dlc, data, is_fd, is_rx, bitrate_switch,
                # error_state_indicator
                bus._queue.append(_Message(
                    msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
                    msg.is_error_frame, self._link.name, msg.dlc, bytearray(msg.data), msg.is_fd,
                    True, msg.bitrate_switch, msg.error_state_indicator))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next queued frame that passes the filters, or None when the queue is empty: what
        ``BusABC.recv`` returns here, without its two clock reads and its log call per frame (in
        one thread nothing can arrive while it waits). As there, with ``timeout <= 0`` a frame
        the filters reject ends the call (None; the next call goes on with the queue)."""
        if not self._open:
            raise can.CanOperationError("the lockstep bus is shut down")
        queue = self._queue
        while queue:
            msg = queue.popleft()
            if self._filters is None or self._matches_filters(msg):
                return msg
            if timeout is not None and timeout <= 0:
                return None
        return None

    def _recv_internal(self, timeout: float | None):
        if not self._open:
            raise can.CanOperationError("the lockstep bus is shut down")
        if self._queue:
            return self._queue.popleft(), False
        return None, False

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            self._link.buses.remove(self)
            self._queue.clear()
