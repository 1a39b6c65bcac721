"""The serial write queue's rules (mavguide.link.write_queue), with real MAVLink frames."""

from __future__ import annotations

from mavguide.link.codec import MavlinkCodec
from mavguide.link.messages import heartbeat_message, hold_setpoint, setpoint_message
from mavguide.link.write_queue import SETPOINT_MSG_ID, WriteQueue, message_id

TX = MavlinkCodec(1, 191)


def _sp() -> bytes:
    return TX.encode(setpoint_message(hold_setpoint("body_ned"), target_system=1, time_boot_ms=0))


def _hb() -> bytes:
    return TX.encode(heartbeat_message())


def test_short_writes_complete_frames_in_order_and_nothing_is_lost() -> None:
    q = WriteQueue(4096)
    frames = [_hb(), _sp(), _hb()]
    for f in frames:
        q.push(f)
    out = bytearray()
    done: list[bytes] = []
    while len(q):  # a device that takes 7 bytes at a time
        chunk = q.head()
        n = min(7, len(chunk))
        out += chunk[:n]
        done += q.wrote(n, len(chunk))
    assert bytes(out) == b"".join(frames)
    assert done == frames
    msgs = MavlinkCodec(1, 1).feed(bytes(out), stream=True)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT"]
    assert q.stats.short_writes > 0


def test_a_new_setpoint_supersedes_queued_ones_but_not_the_one_being_written() -> None:
    q = WriteQueue(4096)
    first = _sp()
    q.push(first)
    q.wrote(5, len(q.head()))  # the device took 5 bytes of it: it must go out whole
    for _ in range(4):
        q.push(_sp())
    hb = _hb()
    q.push(hb)
    last = _sp()
    q.push(last)
    rest = q.head()
    assert rest == first[5:] + hb + last  # the begun one, the heartbeat, the newest setpoint
    assert q.stats.superseded_setpoints == 4
    assert message_id(last) == SETPOINT_MSG_ID


def test_a_full_queue_drops_the_oldest_unbegun_frames_and_counts_them() -> None:
    hb = _hb()
    q = WriteQueue(256)
    q.push(hb)
    q.wrote(3, len(q.head()))  # begun
    for _ in range(40):
        q.push(_hb())
    assert q.queued_bytes <= 256 + len(hb)
    assert q.stats.dropped_frames > 0
    assert q.head().startswith(hb[3:])  # the begun frame survived
    n_frames = len(MavlinkCodec(1, 1).feed(hb[:3] + q.head(), stream=True))
    assert n_frames == len(q)  # whole frames only
    q.clear()
    assert len(q) == 0
    assert q.head() == b""
