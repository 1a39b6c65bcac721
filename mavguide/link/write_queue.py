"""The bytes waiting for a serial link, sans I/O: whole frames, bounded, newest setpoint first.

A UART at 57600 baud carries about 5.7 kB/s; when the flight controller's side stops reading
(a busy autopilot, a full USB buffer) the daemon's writes fill the kernel's buffer and then
return short counts or EAGAIN.  :class:`WriteQueue` holds the frames not yet written, and the
decision when it is full:

- a frame is written whole or not at all: the frame being written is never dropped, whatever
  the pressure (a lost tail would corrupt the next frame too);
- a new velocity setpoint supersedes every queued setpoint not yet begun (only the newest
  matters to the autopilot; an old one would fly a stale command late): counted in
  ``superseded_setpoints``;
- beyond ``max_bytes`` the oldest frames not yet begun are dropped (heartbeats, TIMESYNC,
  commands, which the daemon repeats; a setpoint there is already the newest), never the frame
  just pushed: counted in ``dropped_frames``.

The service writes :meth:`WriteQueue.head` to the device when it is writable and reports how
many bytes went with :meth:`WriteQueue.wrote`, which returns the frames completed.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["SETPOINT_MSG_ID", "WriteQueue", "WriteQueueStats", "message_id"]

#: SET_POSITION_TARGET_LOCAL_NED: the frames a newer one supersedes.
SETPOINT_MSG_ID = 84


def message_id(frame: bytes) -> int:
    """The message id of a MAVLink 1 or 2 frame (−1 when ``frame`` is not one)."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return -1


@dataclass(slots=True)
class WriteQueueStats:
    """Counters of the serial write path (summary.json ``serial``)."""

    frames_written: int = 0
    bytes_written: int = 0
    short_writes: int = 0           # writes that took only part of what was offered
    would_block: int = 0            # writes refused (EAGAIN): the device's buffer was full
    superseded_setpoints: int = 0   # queued setpoints replaced by a newer one before being begun
    dropped_frames: int = 0         # frames dropped because the queue was full
    max_queued_bytes: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict."""
        return {k: int(getattr(self, k)) for k in self.__slots__}  # type: ignore[attr-defined]


class WriteQueue:
    """Frames waiting to be written, the first possibly begun.

    Parameters
    ----------
    max_bytes
        The most bytes queued (the frame being written included); beyond, frames not yet begun
        are dropped (setpoints first).
    """

    def __init__(self, max_bytes: int = 4096) -> None:
        self.max_bytes = int(max_bytes)
        self._frames: collections.deque[bytes] = collections.deque()
        self._offset = 0  # bytes of the first frame already written
        self._bytes = 0   # bytes queued, the written part of the first frame excluded
        self.stats = WriteQueueStats()

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def queued_bytes(self) -> int:
        """Bytes still to write."""
        return self._bytes

    def push(self, frame: bytes) -> None:
        """Queue one whole frame (applying the rules of the module docstring).  The queue holds at
        most ``max_bytes`` plus the frame just pushed (when nothing older can go)."""
        if not frame:
            return
        self._frames.append(frame)
        self._bytes += len(frame)
        if message_id(frame) == SETPOINT_MSG_ID:
            self.stats.superseded_setpoints += self._drop(lambda f: message_id(f) == SETPOINT_MSG_ID)
        if self._bytes > self.max_bytes:  # full: the oldest not yet begun go, the new frame stays
            self.stats.dropped_frames += self._drop(lambda f: True, until_fits=True)
        self.stats.max_queued_bytes = max(self.stats.max_queued_bytes, self._bytes)

    def _drop(self, which: Callable[[bytes], bool], *, until_fits: bool = False) -> int:
        """Drop the frames not yet begun (never the last one pushed) that ``which`` selects,
        oldest first (with ``until_fits`` only until the queue fits); returns how many."""
        frames = list(self._frames)
        begun = 1 if self._offset > 0 else 0
        kept: list[bytes] = []
        dropped = 0
        for k, f in enumerate(frames):
            if (begun <= k < len(frames) - 1 and which(f)
                    and not (until_fits and self._bytes <= self.max_bytes)):
                self._bytes -= len(f)
                dropped += 1
                continue
            kept.append(f)
        self._frames = collections.deque(kept)
        return dropped

    def head(self) -> bytes:
        """The bytes to offer the device now: the rest of the first frame and the whole frames
        after it (b"" when empty)."""
        if not self._frames:
            return b""
        return self._frames[0][self._offset:] + b"".join(list(self._frames)[1:])

    def wrote(self, n: int, offered: int) -> list[bytes]:
        """``n`` bytes of the ``offered`` went to the device; returns the frames now complete."""
        done: list[bytes] = []
        if n < offered:
            self.stats.short_writes += 1
        self.stats.bytes_written += n
        self._bytes -= n
        while n > 0 and self._frames:
            rest = len(self._frames[0]) - self._offset
            if n >= rest:
                n -= rest
                done.append(self._frames.popleft())
                self._offset = 0
            else:
                self._offset += n
                n = 0
        self.stats.frames_written += len(done)
        return done

    def clear(self) -> None:
        """The device failed: every queued frame is dropped (counted)."""
        self.stats.dropped_frames += len(self._frames)
        self._frames.clear()
        self._offset = self._bytes = 0

    def blocked(self) -> None:
        """The device refused the write (EAGAIN)."""
        self.stats.would_block += 1
