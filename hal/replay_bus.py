"""Record what the firmware receives from a bus, and replay it: compute alone (``aac timing``).

The firmware's behaviour depends only on the frames ``bus.recv(timeout=0)`` hands it (in
:meth:`hal.dispatch.FrameDispatcher.poll`) and on its clock. :class:`RecordingBus` is a thin
proxy around the real bus that remembers, per *step* (the recorder calls :meth:`RecordingBus.begin`
before each firmware call), exactly which frames ``recv`` returned (the very ``can.Message``
objects, timestamps included) and what was sent (arbitration id and a copy of the data bytes:
the firmware refills its RPDO1 messages in place, so the object alone would not do).

:class:`ReplayBus` plays one such recording back to a fresh firmware: :meth:`ReplayBus.load`
sets the frames of the current step, ``recv`` returns them in order and then None; ``send``
accepts a frame and counts it without copying it (a kernel socket's send minus the syscall;
``keep_sent=True`` keeps (id, bytes) copies for a test that compares them with the recording).
Neither class blocks, neither emulates anything: between the firmware's steps nothing else runs.
"""
from __future__ import annotations

from typing import Sequence

import can

__all__ = ["RecordingBus", "ReplayBus"]


class RecordingBus(can.BusABC):
    """Proxy of ``inner`` that records the frames received and sent per step (see module doc).

    ``steps[k]`` is ``(received, sent)`` of the k-th :meth:`begin`: ``received`` the messages
    ``recv`` returned (None results are not stored), ``sent`` ``(arbitration_id, bytes(data))``
    of every frame given to ``send`` (also when the inner send raised: the firmware tried).
    Frames before the first :meth:`begin` go to a step of their own.
    """

    def __init__(self, inner: can.BusABC, channel: str = "recording") -> None:
        self.inner = inner
        self.steps: list[tuple[list[can.Message], list[tuple[int, bytes]]]] = []
        self._received: list[can.Message] | None = None
        self._sent: list[tuple[int, bytes]] | None = None
        super().__init__(channel=channel)

    def begin(self) -> int:
        """Start a new step; returns its index."""
        self._received, self._sent = [], []
        self.steps.append((self._received, self._sent))
        return len(self.steps) - 1

    def _ensure_step(self) -> None:
        if self._received is None:
            self.begin()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.inner.recv(timeout)
        if msg is not None:
            self._ensure_step()
            self._received.append(msg)
        return msg

    def _recv_internal(self, timeout):  # pragma: no cover - recv() is overridden
        return self.inner.recv(timeout), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._ensure_step()
        self._sent.append((msg.arbitration_id, bytes(msg.data)))
        self.inner.send(msg, timeout)

    def shutdown(self) -> None:  # the inner bus belongs to its owner (the harness)
        super().shutdown()


class ReplayBus(can.BusABC):
    """A bus that returns pre-recorded frames (see module doc).

    ``recv`` overrides python-can's BusABC.recv (no software filtering, no clock reads): the
    firmware sets no filters; with filters set the frames are matched as BusABC would.
    """

    def __init__(self, *, keep_sent: bool = False, channel: str = "replay") -> None:
        self._frames: Sequence[can.Message] = ()
        self._i = 0
        self._n = 0
        self.frames_sent = 0
        self.frames_received = 0
        self.sent: list[tuple[int, bytes]] | None = [] if keep_sent else None
        super().__init__(channel=channel)

    def load(self, frames: Sequence[can.Message]) -> None:
        """The frames ``recv`` returns from now on (in order, then None)."""
        self._frames = frames
        self._i = 0
        self._n = len(frames)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        i = self._i
        if i < self._n:
            self._i = i + 1
            self.frames_received += 1
            msg = self._frames[i]
            if self._filters is None or self._matches_filters(msg):
                return msg
            return self.recv(timeout)
        return None

    def _recv_internal(self, timeout):  # pragma: no cover - recv() is overridden
        i = self._i
        if i < self._n:
            self._i = i + 1
            return self._frames[i], False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.frames_sent += 1
        if self.sent is not None:
            self.sent.append((msg.arbitration_id, bytes(msg.data)))
