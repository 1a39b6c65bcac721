"""A serial telemetry link's byte budget, and what each stack does when its streams exceed it (pure).

A serial line (a TELEM port, a SiK radio) at ``baud`` carries ``baud / 10`` bytes/s each way (8N1:
a start bit, 8 data bits, a stop bit per byte).  ``sim.baud`` = 0 is not a serial link (UDP,
Ethernet): no limit.

- **Both stacks** write their frames into the UART's transmit buffer, which drains at
  ``baud / 10``: :class:`SerialTx`.  A frame waits behind the bytes before it (its delivery is
  later by that queue plus its own length), and one that does not fit is not written.
  ArduPilot's buffer is what ``AP_SerialManager`` asks for a MAVLink port
  (``AP_SERIALMANAGER_MAVLINK_BUFSIZE_TX``, 256 bytes; ``AP_SerialManager.cpp`` ``init``).
- **PX4** scales every stream down once their sum exceeds its data rate:
  ``src/modules/mavlink/mavlink_main.cpp`` ``Mavlink::update_rate_mult``: the data rate is
  MAV_x_RATE, 0 by default meaning ``_datarate = _baudrate / 20`` ("use 1/2 of bandwidth by
  default"); ``bandwidth_mult = (_datarate - const_rate) / rate`` over the streams' frame sizes
  times their rates (HEARTBEAT is a constant-rate stream, ``const_rate()``, never scaled), at
  most 1 without flow control, at least 0.05; ``MavlinkStream::update`` then sends every
  non-constant stream at ``interval / rate_mult``.  A SET_MESSAGE_INTERVAL is accepted (ACK
  ACCEPTED) and the stream still comes at the scaled rate: :func:`px4_rate_mult`.
- **ArduPilot** does not scale: it sends a due message only when the port has room for it
  (``GCS_MAVLINK::try_send_message`` ``CHECK_PAYLOAD_SIZE`` / ``HAVE_PAYLOAD_SPACE``:
  ``comm_get_txspace(chan) >= packet_overhead + payload``, ``libraries/GCS_MAVLink/GCS.h``);
  a message that does not fit stays due and is tried again at the next ``update_send`` (the
  400 Hz main loop, ``ArduCopter/Copter.cpp`` ``scheduler_tasks``): the streams get what the
  line carries, in the scheduler's order.

Frame sizes are MAVLink 2's: the payload with its extensions plus 12 bytes (10 header, 2 CRC;
PX4 budgets ``MAVLINK_MSG_ID_x_LEN + MAVLINK_NUM_NON_PAYLOAD_BYTES``, the untruncated size).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from mavguide.link.codec import mavlink2

__all__ = ["ARDUPILOT_RETRY_S", "ARDUPILOT_TX_BUFFER_BYTES", "FRAME_OVERHEAD_BYTES", "PX4_MIN_RATE_MULT",
           "PX4_TX_BUFFER_BYTES", "SerialTx", "frame_bytes", "frame_bytes_of", "px4_rate_mult"]

#: MAVLink 2 header (10) + CRC (2), unsigned
FRAME_OVERHEAD_BYTES = 12
#: AP_SERIALMANAGER_MAVLINK_BUFSIZE_TX (bytes)
ARDUPILOT_TX_BUFFER_BYTES = 256
#: PX4's transmit buffer here (bytes; an assumption: the serial driver's buffer is board-dependent).
#: PX4 keeps its streams at half the line (baud / 20), so the buffer rarely fills
PX4_TX_BUFFER_BYTES = 1024
#: ArduPilot tries a deferred message again after this (s): GCS update_send at 400 Hz
ARDUPILOT_RETRY_S = 0.0025
#: PX4 never scales below 5 % ("so that something is always sent")
PX4_MIN_RATE_MULT = 0.05
#: PX4 streams whose rate is never scaled (``const_rate()``)
PX4_CONST_RATE_IDS = frozenset({mavlink2.MAVLINK_MSG_ID_HEARTBEAT})


def frame_bytes(message_id: int) -> int:
    """MAVLink 2 frame length (bytes) of message ``message_id``: payload with extensions + 12."""
    cls = mavlink2.mavlink_map.get(int(message_id))
    if cls is None:
        raise KeyError(f"unknown MAVLink message id {message_id}")
    return int(cls.unpacker.size) + FRAME_OVERHEAD_BYTES


def frame_bytes_of(msg: Any) -> int:
    """:func:`frame_bytes` of a pymavlink message object."""
    return int(type(msg).unpacker.size) + FRAME_OVERHEAD_BYTES


def px4_rate_mult(streams: Iterable[tuple[int, float]], datarate_b_s: float) -> float:
    """``Mavlink::update_rate_mult``: the factor (0.05 to 1) PX4 multiplies every non-constant
    stream's rate by, given (message id, interval s; <= 0 off) of its streams and its data rate
    (bytes/s; ``baud / 20`` by default)."""
    const_rate = rate = 0.0
    for mid, interval_s in streams:
        if interval_s <= 0:
            continue
        b_s = frame_bytes(mid) / interval_s
        if mid in PX4_CONST_RATE_IDS:
            const_rate += b_s
        else:
            rate += b_s
    if rate <= 0.0:
        return 1.0
    mult = min(1.0, (datarate_b_s - const_rate) / rate)  # no flow control: never above 1
    return min(max(mult, PX4_MIN_RATE_MULT), 1.0)


class SerialTx:
    """The vehicle's UART transmit side: a buffer of ``buffer_bytes`` draining at ``baud / 10``
    bytes/s (pure; ``now`` in s is an argument, non-decreasing).

    Parameters
    ----------
    baud
        Line rate (bit/s, 8N1), > 0.
    buffer_bytes
        Transmit buffer size (bytes), > 0.
    """

    def __init__(self, baud: int, buffer_bytes: int) -> None:
        if baud <= 0 or buffer_bytes <= 0:
            raise ValueError("serial link: baud and buffer_bytes must be > 0")
        self.bytes_per_s = baud / 10.0
        self.buffer_bytes = int(buffer_bytes)
        self._queued = 0.0  # bytes in the buffer at _t_s
        self._t_s = -math.inf
        self.sent_bytes = 0
        self.dropped = 0

    def _drain(self, now: float) -> None:
        if math.isfinite(self._t_s) and now > self._t_s:
            self._queued = max(0.0, self._queued - (now - self._t_s) * self.bytes_per_s)
        self._t_s = max(self._t_s, now)

    def free_bytes(self, now: float) -> float:
        """Room in the buffer at ``now`` (bytes)."""
        self._drain(now)
        return self.buffer_bytes - self._queued

    def push(self, n_bytes: int, now: float) -> float | None:
        """Write a frame of ``n_bytes`` at ``now``: the delay (s) until its last byte has left,
        or None when it does not fit (not written, counted in :attr:`dropped`)."""
        self._drain(now)
        if self._queued + n_bytes > self.buffer_bytes:
            self.dropped += 1
            return None
        self._queued += n_bytes
        self.sent_bytes += n_bytes
        return self._queued / self.bytes_per_s
