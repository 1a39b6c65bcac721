"""Sans-I/O MAVLink 2 codec over pymavlink's generated ``ardupilotmega`` dialect (``common``
plus ArduPilot's messages).

``feed(datagram)`` -> decoded messages (bad frames dropped and counted);
``encode(msg)`` -> bytes to hand to a transport (advances the sequence number).
No sockets, no clocks: the asyncio layers (``mavguide.app.service``, ``sim.server``) move bytes.

One UDP datagram carries whole frames; a trailing partial frame is dropped and the parser
reset, so a truncated datagram can never corrupt the next one.

The telemetry the daemon lives on (LOCAL_POSITION_NED and ATTITUDE, 100 Hz each) is decoded by
hand when a datagram is exactly one MAVLink 2 frame of one of them (:data:`FAST_MESSAGE_IDS`): the
header and the payload with ``struct.unpack_from``, the CRC with the message's CRC_EXTRA, the
signature checked with pymavlink's own ``check_signature`` and counted as pymavlink counts it, a
short (zero-trimmed) payload zero-padded.  The result is the message pymavlink makes of those bytes
(its class, fields, header, buffers and counters; ``tests/unit/test_codec.py``), at about a third of
its cost.  Anything else (other messages, several frames in a datagram, a bad CRC, MAVLink 1,
garbage, a byte stream) goes through pymavlink's parser.  A serial link is a byte stream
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

__all__ = ["FAST_MESSAGE_IDS", "CodecStats", "MavlinkCodec", "all_finite", "mavlink2"]

#: message ids decoded by hand (:meth:`MavlinkCodec._fast_decode`): ATTITUDE, LOCAL_POSITION_NED
FAST_MESSAGE_IDS = (mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
_FAST = {i: mavlink2.mavlink_map[i] for i in FAST_MESSAGE_IDS}
_CRC_EXTRA = {i: bytes((c.crc_extra,)) for i, c in _FAST.items()}
for _cls in _FAST.values():  # no arrays, no strings, wire order = field order: the tuple is the fields
    assert list(_cls.orders) == list(range(len(_cls.fieldnames))), _cls
    assert set(_cls.lengths) == {1}, _cls
_HEADER_V2 = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id low, id high
_CRC = struct.Struct("<H")
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN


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
        if not stream:
            fast = self._fast_decode(data)
            if fast is not None:
                self.stats.messages += len(fast)
                return fast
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

    def _fast_decode(self, data: bytes) -> list[MAVLinkMessage] | None:
        """``data`` decoded by hand when it is exactly one MAVLink 2 frame of a
        :data:`FAST_MESSAGE_IDS` message with a good CRC (the message, or ``[]`` when signing
        refused it), with pymavlink's side effects (its counters, the signing state); ``None``
        (nothing changed) for anything else, which pymavlink's parser then decodes."""
        n = len(data)
        if n < 12 or data[0] != 0xFD:
            return None
        if type(data) is not bytes:
            data = bytes(data)
        mav = self.mav
        _, mlen, incompat, compat, seq, src_sys, src_comp, id_lo, id_hi = _HEADER_V2.unpack_from(data)
        msg_id = id_lo | (id_hi << 16)
        cls = _FAST.get(msg_id)
        if (cls is None or incompat & ~_SIGNED or mav.buf_len() or mav.callback is not None
                or mavlink2.MAVLINK_IGNORE_CRC):
            return None
        sig_len = _SIG_LEN if incompat & _SIGNED else 0
        end = 10 + mlen
        if n != end + 2 + sig_len:  # truncated, or more than one frame
            return None
        crc = mavlink2.x25crc(data[1:end])
        crc.accumulate(_CRC_EXTRA[msg_id])
        (got,) = _CRC.unpack_from(data, end)
        if got != crc.crc:
            return None
        msgbuf = bytearray(data)
        mav.total_bytes_received += n
        mav.total_packets_received += 1  # pymavlink counts a refused frame (its BAD_DATA) too
        sig_ok = False
        signing = mav.signing
        if sig_len:
            signing.sig_count += 1
        if signing.secret_key is not None:  # MAVLink.decode's signing rules, in its order
            accept = False
            if sig_len:
                sig_ok = accept = mav.check_signature(msgbuf, src_sys, src_comp)
                if sig_ok:
                    signing.goodsig_count += 1
                else:
                    signing.badsig_count += 1
            if not accept and signing.allow_unsigned_callback is not None:
                accept = signing.allow_unsigned_callback(mav, cls.id)
                if accept:
                    signing.unsigned_count += 1
                else:
                    signing.reject_count += 1
            if not accept:
                mav.total_receive_errors += 1
                self.stats.bad += 1
                return []
        size = cls.unpacker.size
        payload = data[10:end]
        if mlen < size:  # MAVLink 2 trims trailing zero bytes: the receiver pads them back
            payload += bytes(size - mlen)
        m = cls(*cls.unpacker.unpack_from(payload))
        m._signed = sig_ok
        if sig_ok:
            m._link_id = msgbuf[-13]
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:end]
        m._crc = got
        m._header = mavlink2.MAVLink_header(cls.id, incompat, compat, mlen, seq, src_sys, src_comp)
        return [m]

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
