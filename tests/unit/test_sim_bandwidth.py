"""The simulated serial link's byte budget (issue 18 item 6, the vehicle's side): a serial line
carries baud/10 bytes/s; PX4 scales every stream down to baud/20 (``Mavlink::update_rate_mult``),
ArduPilot defers a message until the port has room (``HAVE_PAYLOAD_SPACE``).  The real
Simulation, driven on a virtual clock; the requests are real MAVLink COMMAND_LONGs."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest

from mavguide.config import from_dict
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide_sim.bandwidth import SerialTx, frame_bytes, frame_bytes_of, px4_rate_mult
from mavguide_sim.simulation import Simulation

LPN, ATT, ODO = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE, m.MAVLINK_MSG_ID_ODOMETRY


def _request(sim: Simulation, mid: int, hz: float, now: float) -> int:
    """SET_MESSAGE_INTERVAL from a companion (191) as bytes, decoded as the vehicle would; its ACK."""
    cmd = m.MAVLink_command_long_message(sim.system_id, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                         mid, 1e6 / hz, 0, 0, 0, 0, 0)
    (msg,) = MavlinkCodec(0, 0).feed(MavlinkCodec(sim.system_id, 191).encode(cmd))
    acks = [o.msg for o in sim.receive(msg, now) if o.msg.get_type() == "COMMAND_ACK"]
    return int(acks[0].result)


def _fly(autopilot: str, baud: int, wanted: list[tuple[int, float]], seconds: float = 6.0,
         **sim: Any) -> tuple[Counter[int], int, list[float], Simulation]:
    """Request ``wanted`` at t = 0, run ``seconds``; (messages per id in the last 4 s, bytes in
    them, the delays they carried, the simulation)."""
    cfg = from_dict({"sim": {"autopilot": autopilot, "baud": baud, "ekf_noise_pos_m": 0.0, **sim}})
    s = Simulation(cfg, now=0.0)
    for mid, hz in wanted:
        assert _request(s, mid, hz, 0.0) == m.MAV_RESULT_ACCEPTED  # accepted, whatever comes of it
    count: Counter[int] = Counter()
    nbytes = 0
    delays: list[float] = []
    t = 0.0
    while t < seconds:
        t = round(t + 0.001, 6)
        for o in s.advance(t):
            if t > seconds - 4.0:
                count[o.msg.get_msgId()] += 1
                nbytes += frame_bytes_of(o.msg)
                delays.append(o.delay_s)
    return count, nbytes, delays, s


WANTED = [(LPN, 50.0), (ATT, 50.0), (ODO, 10.0)]  # the daemon's default request on PX4


def test_frame_sizes_are_mavlink2_payload_plus_12() -> None:
    assert frame_bytes(ATT) == 28 + 12
    assert frame_bytes(LPN) == 28 + 12
    assert frame_bytes(ODO) == 233 + 12


def test_px4_rate_mult_is_update_rate_mult() -> None:
    # 50 Hz ATTITUDE = 2000 B/s; HEARTBEAT (const rate) 21 B/s comes off the data rate first
    streams = [(ATT, 0.02), (m.MAVLINK_MSG_ID_HEARTBEAT, 1.0)]
    assert px4_rate_mult(streams, 4000.0) == 1.0  # fits: never scaled up
    assert px4_rate_mult(streams, 1021.0) == pytest.approx(0.5)
    assert px4_rate_mult(streams, 10.0) == 0.05  # never below 5 %


def test_serial_tx_drains_at_baud_over_ten_and_refuses_what_does_not_fit() -> None:
    tx = SerialTx(57600, 256)
    assert tx.push(40, 0.0) == pytest.approx(40 / 5760)
    assert tx.push(200, 0.0) == pytest.approx(240 / 5760)
    assert tx.push(40, 0.0) is None  # 280 > 256
    assert tx.free_bytes(240 / 5760) == pytest.approx(256)
    assert tx.dropped == 1


def test_px4_at_57600_baud_scales_every_stream_to_baud_over_20() -> None:
    count, nbytes, delays, s = _fly("px4", 57600, WANTED)
    b_s = nbytes / 4.0
    assert b_s == pytest.approx(57600 / 20, rel=0.08)  # its data rate, half the line
    mult = s.autopilot.schedule.rate_mult
    assert 0.05 < mult < 0.5
    # every stream scaled by the one multiplier: the requested 50 Hz arrive at ~50·mult Hz
    assert count[LPN] / 4.0 == pytest.approx(50.0 * mult, rel=0.1)
    assert count[ATT] / 4.0 == pytest.approx(50.0 * mult, rel=0.1)
    assert count[ODO] / 4.0 == pytest.approx(10.0 * mult, rel=0.15)
    assert count[m.MAVLINK_MSG_ID_HEARTBEAT] == 4  # a constant-rate stream is never scaled
    assert max(delays) < 0.2  # half the line: the queue stays short
    assert s.tx is not None
    assert s.tx.dropped == 0


def test_px4_streams_unscaled_when_they_fit_or_without_a_serial_link() -> None:
    for baud in (921600, 0):
        count, _b, delays, s = _fly("px4", baud, WANTED)
        assert s.autopilot.schedule.rate_mult == 1.0
        assert count[LPN] / 4.0 == pytest.approx(50.0, rel=0.03)
        assert count[ODO] / 4.0 == pytest.approx(10.0, rel=0.05)
        assert (max(delays) > 0) == (baud > 0)


def test_px4_without_scaling_overflows_its_buffer_and_drops() -> None:
    _count, nbytes, _d, s = _fly("px4", 57600, WANTED, stream_scaling=False)
    assert s.tx is not None
    assert s.tx.dropped > 30  # ~10 % more than the line carries, dropped
    assert nbytes / 4.0 == pytest.approx(5760, rel=0.05)  # the whole line, full


def test_ardupilot_at_57600_defers_to_the_free_space_and_fills_the_line() -> None:
    # 100 Hz position and attitude: 8000 B/s for a line of 5760
    count, nbytes, delays, s = _fly("ardupilot", 57600, [(LPN, 100.0), (ATT, 100.0)])
    assert nbytes / 4.0 == pytest.approx(5760, rel=0.05)  # the whole line (no baud/20 budget)
    assert s.autopilot.deferred > 100
    assert s.tx is not None
    # the streams wait for room, never written into a full buffer (the mission protocol's
    # MISSION_CURRENT is not a deferred stream here)
    assert set(s.tx_dropped) <= {"MISSION_CURRENT"}
    assert s.autopilot.schedule.rate_mult == 1.0  # no scaling
    assert count[LPN] + count[ATT] < 0.8 * 2 * 400  # slower than asked
    assert max(delays) <= 256 / 5760 + 1e-9  # never more than the buffer ahead
