"""Sans-I/O MAVLink 2 codec over pymavlink's generated ``ardupilotmega`` dialect (``common``
plus ArduPilot's messages).

``feed(datagram)`` -> decoded messages (bad frames dropped and counted);
``encode(msg)`` -> bytes to hand to a transport (advances the sequence number).
No sockets, no clocks: the asyncio layers (``mavguide.app.service``, ``sim.server``) move bytes.

One UDP datagram carries whole frames; a trailing partial frame is dropped and the parser
reset, so a truncated datagram can never corrupt the next one.  A serial link is a byte stream
(``feed(chunk, stream=True)``): a frame split across reads is completed by the next chunk.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass

# ardupilotmega: the common dialect plus ArduPilot's messages (EKF_STATUS_REPORT, ...)
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.dialects.v20.ardupilotmega import MAVLink_message as MAVLinkMessage
from pymavlink.generator import mavcrc

__all__ = ["CodecStats", "MavlinkCodec", "all_finite", "mavlink2"]


class _Sink:
    """File-like object pymavlink writes packed frames into."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.chunks.append(bytes(data))


@dataclass(slots=True)
class CodecStats:
    """Counters: datagrams fed, messages decoded, frames or bytes dropped as bad."""

    datagrams: int = 0
    messages: int = 0
    bad: int = 0


class MavlinkCodec:
    """MAVLink 2 encoder and decoder for one local identity, without I/O.

    Parameters
    ----------
    system_id : int
        Our system id in the header of what we send (the daemon: the vehicle's id).
    component_id : int
        Our component id (the daemon: 191, ONBOARD_COMPUTER; the simulator: 1).

    Examples
    --------
    A heartbeat encoded by one codec is decoded by another:

    >>> from mavguide.link.codec import mavlink2
    >>> a, b = MavlinkCodec(1, 1), MavlinkCodec(1, 191)
    >>> hb = mavlink2.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)
    >>> [m.get_type() for m in b.feed(a.encode(hb))], b.stats.bad
    (['HEARTBEAT'], 0)
    >>> b.feed(bytes([0xFD, 9]) + b"garbage"), b.stats.bad > 0
    ([], True)
    """

    def __init__(self, system_id: int, component_id: int) -> None:
        self._sink = _Sink()
        self.mav = mavlink2.MAVLink(self._sink, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.stats = CodecStats()

    @property
    def system_id(self) -> int:
        """Our system id (MAVLink header)."""
        return int(self.mav.srcSystem)

    @system_id.setter
    def system_id(self, value: int) -> None:
        self.mav.srcSystem = int(value)

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False

    def feed(self, data: bytes, *, stream: bool = False) -> list[MAVLinkMessage]:
        """Decode one datagram (or one chunk of a byte stream).

        Bad frames are dropped and counted in ``stats.bad``; nothing raises, whatever the bytes.

        Parameters
        ----------
        data : bytes
            One UDP datagram, or the next chunk read from a serial port.
        stream : bool, optional
            ``data`` is the next chunk of a byte stream: a frame cut at its end is kept for the next
            chunk instead of dropped (a datagram always carries whole frames).

        Returns
        -------
        list of pymavlink MAVLink_message
            The good messages, in order.
        """
        self.stats.datagrams += 1
        msgs = []
        chunk = data
        while True:  # parse_buffer, frame by frame, keeping what was decoded before a failure
            try:
                m = self.mav.parse_char(chunk)
            except Exception:  # a hostile datagram must never crash the caller
                self.stats.bad += 1
                break
            chunk = b""
            if m is None:
                break
            msgs.append(m)
            if self.mav.buf_len() == 0:  # the datagram is used up: no second parse (half its cost)
                break
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.bad += 1
            else:
                good.append(m)
        if stream:
            self.stats.messages += len(good)
            return good
        if self.mav.buf_len() > 0:  # a truncated trailing frame
            self.stats.bad += 1
        self._reset_parser()
        self.stats.messages += len(good)
        return good

    def encode(self, msg: MAVLinkMessage) -> bytes:
        """Pack a message with our ids and the next sequence number (and a signature when signing).

        Parameters
        ----------
        msg : pymavlink MAVLink_message
            A message of the ``ardupilotmega`` dialect.

        Returns
        -------
        bytes
            The frame to hand to a transport.
        """
        self.mav.send(msg)
        out = b"".join(self._sink.chunks)
        self._sink.chunks.clear()
        return out


def frame_v2(msg_id: int, payload: bytes, *, system_id: int, component_id: int, seq: int) -> bytes:
    """A MAVLink 2 frame (unsigned) of message ``msg_id`` carrying ``payload`` as it is, with the
    valid CRC (the dialect's CRC extra for ``msg_id``): what a sender of arbitrary, even nonsense,
    field values puts on the wire.  ``payload`` may be shorter than the message (MAVLink 2 drops
    trailing zeros; the receiver pads).  Raises KeyError for an id not in the dialect."""
    cls = mavlink2.mavlink_map[msg_id]
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, system_id, component_id,
                         msg_id & 0xFFFF, msg_id >> 16)
    crc = mavcrc.x25crc(header[1:] + payload)
    crc.accumulate(struct.pack("B", cls.crc_extra))
    return header + payload + struct.pack("<H", crc.crc)


def all_finite(msg: MAVLinkMessage, fields: Iterable[str]) -> bool:
    """True when every named float field of ``msg`` is finite (NaN/inf rejected)."""
    try:
        return all(math.isfinite(float(getattr(msg, f))) for f in fields)
    except (TypeError, ValueError, AttributeError):
        return False
