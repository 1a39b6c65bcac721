"""How the daemon answers a slow serial link (issue 18 item 6), decided on a virtual clock: the
real GuidanceLoop against the real Simulation with ``sim.baud`` (tests/unit/sim_pair.py).  It
asks for rates that fit ``service.link_baud`` and says so once; a vehicle that keeps a stream
slower than an accepted request (PX4's rate multiplier) is not asked again and again."""

from __future__ import annotations

from typing import Any

import pytest
from sim_pair import PAIR_BASE, SimPair, merged

from mavguide.config import Config, from_dict
from mavguide.link.bandwidth import STREAM_SHARE, frame_bytes
from mavguide.link.codec import mavlink2 as m
from mavguide.link.stream_watch import FUTILE_REASSERTS

#: SimPair's flight, 30 s over a 57600 baud serial link
BASE: dict[str, Any] = merged(PAIR_BASE, {"reference": {"duration_s": 30.0}, "sim": {"baud": 57600}})
LPN, ATT, ODO = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE, m.MAVLINK_MSG_ID_ODOMETRY


def config(**over: dict[str, Any]) -> Config:
    data = {k: dict(v) for k, v in BASE.items()}
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    return from_dict(data)


def _asked_hz(pair: SimPair) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for s in pair.sent("COMMAND_LONG", up=False):
        if int(s.msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            out.setdefault(int(s.msg.param1), []).append(1e6 / float(s.msg.param2))
    return out


def _received_hz(pair: SimPair, mid: int, t0: float, t1: float) -> float:
    n = sum(1 for s in pair.sent(m.mavlink_map[mid].msgname, up=True) if pair.t0 + t0 <= s.t < pair.t0 + t1)
    return n / (t1 - t0)


def test_px4_57600_rates_fitted_to_the_link_said_once(caplog: pytest.LogCaptureFixture) -> None:
    pair = SimPair(config(service={**BASE["service"], "link_baud": 57600}))
    pair.run(16.0)
    asked = _asked_hz(pair)
    # LOCAL_POSITION_NED, ATTITUDE and ODOMETRY scaled by one factor, the 2 Hz status ones not
    lpn, att, odo = asked[LPN][0], asked[ATT][0], asked[ODO][0]
    assert 5.0 < lpn < 50.0
    assert att == pytest.approx(lpn)
    assert odo == pytest.approx(lpn / 5.0)
    assert asked[m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE][0] == pytest.approx(2.0)
    fitted = sum(frame_bytes(mid) * hz[0] for mid, hz in asked.items())
    assert fitted == pytest.approx(STREAM_SHARE * 57600 / 20, rel=0.01)
    # one warning naming the messages and the bytes/s
    warned = [r.message for r in caplog.records if "serial link at 57600 baud" in r.message]
    assert len(warned) == 1
    assert all(name in warned[0] for name in ("LOCAL_POSITION_NED 50 Hz", "ATTITUDE 50 Hz", "ODOMETRY 10 Hz"))
    assert "B/s" in warned[0]
    # they fit: PX4 does not scale, the streams come at the rates asked and are never re-asked
    assert pair.sim.autopilot.schedule.rate_mult == 1.0
    assert _received_hz(pair, LPN, 10.0, 16.0) == pytest.approx(lpn, rel=0.1)
    assert pair.loop.companion.stats.rate_reasserts == 0
    assert pair.sim.tx is not None
    assert pair.sim.tx.dropped == 0
    # and the flight goes on: engaged after the takeoff, guiding
    assert str(pair.loop.companion.phase) == "guiding"


def test_px4_scaling_a_stream_is_not_reasserted_for_ever(caplog: pytest.LogCaptureFixture) -> None:
    """The daemon does not know the link (no service.link_baud): it asks for 50 Hz, PX4 accepts
    and scales every stream to baud/20.  The rate watch asks again FUTILE_REASSERTS times, then
    takes the rate as it comes, with one warning."""
    pair = SimPair(config())
    pair.run(30.0)
    assert pair.sim.autopilot.schedule.rate_mult < 0.5  # PX4 scaled
    comp = pair.loop.companion
    asked = _asked_hz(pair)
    assert asked[LPN][0] == pytest.approx(50.0)
    assert len(asked[LPN]) == 1 + FUTILE_REASSERTS  # the first request and the futile ones
    assert set(comp.streams.limited) >= {LPN, ATT}
    late = [s for s in pair.sent("COMMAND_LONG", up=False) if s.t > pair.t0 + 20.0
            and int(s.msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert late == []  # nothing asked in the last 10 s
    stays = [r.message for r in caplog.records if "stays at" in r.message]
    assert len([t for t in stays if t.startswith("LOCAL_POSITION_NED")]) == 1
    assert "the vehicle limits it" in stays[0]
