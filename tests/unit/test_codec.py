"""The hand decoder of LOCAL_POSITION_NED / ATTITUDE gives what pymavlink's parser gives, byte for byte.

Every datagram is fed to two codecs: the daemon's (:class:`MavlinkCodec`, which decodes a single
LOCAL_POSITION_NED or ATTITUDE frame by hand) and one whose hand decoder never applies (the
pymavlink path every other message takes).  After each datagram both return the same messages
(class, every attribute, the header, the raw buffers) and hold the same counters and signing state.
"""

from __future__ import annotations

import random
import struct
from typing import Any

import pytest

from mavguide.link.codec import FAST_MESSAGE_IDS, MavlinkCodec, frame_v2, mavlink2
from mavguide.link.signing import enable_signing

KEY = bytes(range(32))
T_UNIX_S = 1_780_000_000.0


class PymavlinkCodec(MavlinkCodec):
    """The reference: every datagram through pymavlink's own parser."""

    def _fast_decode(self, data: bytes) -> list[Any] | None:
        return None


def _snapshot(m: Any) -> str:
    d = dict(vars(m))
    d["_header"] = vars(m._header)
    d["__class__"] = type(m).__name__
    return repr(sorted(d.items()))  # repr: NaN fields compare equal, bytes vs bytearray do not


def _state(c: MavlinkCodec) -> tuple[Any, ...]:
    mav, sig = c.mav, c.mav.signing
    return (c.stats.datagrams, c.stats.messages, c.stats.bad, mav.total_bytes_received,
            mav.total_packets_received, mav.total_receive_errors, sig.sig_count, sig.goodsig_count,
            sig.badsig_count, sig.unsigned_count, sig.reject_count, sig.timestamp,
            sorted(sig.stream_timestamps.items()), mav.buf_len())


def _same(fast: MavlinkCodec, ref: MavlinkCodec, data: bytes) -> list[Any]:
    got, want = fast.feed(data), ref.feed(data)
    assert [_snapshot(m) for m in got] == [_snapshot(m) for m in want], data.hex()
    assert _state(fast) == _state(ref), data.hex()
    return got


def _telemetry(rng: random.Random, sender: MavlinkCodec) -> bytes:
    """A LOCAL_POSITION_NED or ATTITUDE frame; often with trailing zero fields (MAVLink 2 trims
    the payload's trailing zero bytes)."""
    vals = [rng.uniform(-50.0, 50.0) for _ in range(6)]
    for k in range(rng.choice([0, 0, 1, 3, 6])):
        vals[-1 - k] = 0.0
    t_ms = rng.choice([0, rng.randrange(1 << 32)])
    if rng.random() < 0.5:
        return sender.encode(mavlink2.MAVLink_local_position_ned_message(t_ms, *vals))
    return sender.encode(mavlink2.MAVLink_attitude_message(t_ms, *vals))


def _pair(signing: bool) -> tuple[MavlinkCodec, MavlinkCodec]:
    fast, ref = MavlinkCodec(1, 191), PymavlinkCodec(1, 191)
    if signing:
        for c in (fast, ref):
            enable_signing(c.mav, KEY, unix_time_s=T_UNIX_S)
    return fast, ref


def test_telemetry_is_decoded_by_hand_as_pymavlink_decodes_it() -> None:
    rng = random.Random(1)
    sender = MavlinkCodec(1, 1)
    fast, ref = _pair(signing=False)
    trimmed = 0
    for _ in range(400):
        data = _telemetry(rng, sender)
        trimmed += data[1] < 28
        assert MavlinkCodec(1, 191)._fast_decode(data) is not None  # the hand decoder took it
        (m,) = _same(fast, ref, data)
        assert m.get_msgId() in FAST_MESSAGE_IDS
    assert trimmed > 50  # zero-trimmed payloads were among them
    # an all-zero payload is trimmed to nothing: padded back to zeros
    (m,) = _same(fast, ref, frame_v2(32, b"", system_id=1, component_id=1, seq=7))
    assert (m.time_boot_ms, m.x, m.vz) == (0, 0.0, 0.0)
    # a payload longer than the message (fields of a newer dialect): the known part is read
    (m,) = _same(fast, ref, frame_v2(30, bytes(range(1, 33)), system_id=1, component_id=1, seq=8))
    assert m.time_boot_ms == struct.unpack("<I", bytes(range(1, 5)))[0]


def test_damaged_truncated_and_foreign_datagrams_are_what_pymavlink_makes_of_them() -> None:
    rng = random.Random(2)
    sender = MavlinkCodec(1, 1)
    fast, ref = _pair(signing=False)
    other = sender.encode(mavlink2.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
    for _ in range(150):
        data = _telemetry(rng, sender)
        _same(fast, ref, data[:rng.randrange(len(data))])  # truncated
        flipped = bytearray(data)
        k = rng.randrange(len(data))
        flipped[k] ^= 1 << rng.randrange(8)  # one bit: a bad CRC, or another length / id / flag
        _same(fast, ref, bytes(flipped))
        _same(fast, ref, data + _telemetry(rng, sender))  # two frames in one datagram
        _same(fast, ref, data + other)
        _same(fast, ref, data + bytes(rng.randrange(1, 5)))  # trailing bytes
        _same(fast, ref, bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))))  # garbage
        _same(fast, ref, b"\xfd" + bytes(rng.randrange(256) for _ in range(rng.randrange(11, 50))))
        _same(fast, ref, other)
    # unknown incompatibility flags: pymavlink refuses the frame
    bad_flags = bytearray(frame_v2(32, bytes(28), system_id=1, component_id=1, seq=1))
    bad_flags[2] = 0x02
    _same(fast, ref, bytes(bad_flags))
    assert fast.stats.bad > 0
    assert fast.stats.messages == ref.stats.messages > 300


def test_signing_is_still_verified_by_the_hand_decoder() -> None:
    rng = random.Random(3)
    good = MavlinkCodec(1, 1)
    enable_signing(good.mav, KEY, unix_time_s=T_UNIX_S + 1.0)
    wrong = MavlinkCodec(1, 1)
    enable_signing(wrong.mav, bytes(32), unix_time_s=T_UNIX_S + 1.0)
    stale = MavlinkCodec(1, 1)  # a signed stream whose timestamps are far in the past
    enable_signing(stale.mav, KEY, unix_time_s=T_UNIX_S - 3600.0)
    unsigned = MavlinkCodec(1, 1)
    fast, ref = _pair(signing=True)
    replay = b""
    for i in range(200):
        sender = rng.choice([good, good, wrong, stale, unsigned])
        data = _telemetry(rng, sender)
        if sender is good and i % 7 == 0:
            replay = data
        if i % 11 == 10 and replay:
            data = replay  # a replayed signed frame: its timestamp is not newer
        _same(fast, ref, data)
        good.mav.signing.timestamp += 1
    sig = fast.mav.signing
    assert sig.goodsig_count > 20
    assert sig.badsig_count > 20
    assert sig.reject_count > 40
    # a signed frame pymavlink accepts: the hand decoder takes it
    data = _telemetry(rng, good)
    probe, _ = _pair(signing=True)
    assert probe._fast_decode(data)
    probe_fast, probe_ref = _pair(signing=True)
    (m,) = _same(probe_fast, probe_ref, data)
    assert m.get_signed()
    assert m.get_link_id() == 0


@pytest.mark.parametrize("signing", [False, True])
def test_a_byte_stream_and_other_messages_take_pymavlink_s_path(signing: bool) -> None:
    rng = random.Random(4)
    sender = MavlinkCodec(1, 1)
    if signing:
        enable_signing(sender.mav, KEY, unix_time_s=T_UNIX_S)
    fast, ref = _pair(signing)
    blob = b"".join(_telemetry(rng, sender) for _ in range(20))
    cuts = sorted(rng.sample(range(1, len(blob)), 15))
    got: list[Any] = []
    for a, b in zip([0, *cuts], [*cuts, len(blob)], strict=True):
        g, w = fast.feed(blob[a:b], stream=True), ref.feed(blob[a:b], stream=True)
        assert [_snapshot(m) for m in g] == [_snapshot(m) for m in w]
        assert _state(fast) == _state(ref)
        got += g
    assert len(got) == 20
    hb = sender.encode(mavlink2.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
    assert fast._fast_decode(hb) is None
    _same(fast, ref, hb)
