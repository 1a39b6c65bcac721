"""The streams the daemon relies on, decided on a virtual clock: the real GuidanceLoop against the
real Simulation, bytes between them (tests/unit/sim_pair.py).  One SET_MESSAGE_INTERVAL in flight
at a time, each acknowledged by its own COMMAND_ACK; every stream watched; ArduCopter's streams
off until asked for (SRn_* = 0) and EXTENDED_SYS_STATE in no stream group."""

from __future__ import annotations

import logging
from typing import Any

import pytest
from sim_pair import SimPair, pair_config

from mavguide.link.codec import mavlink2 as m
from mavguide_sim.flight import VirtualFlight

config = pair_config
ODOMETRY = m.MAVLINK_MSG_ID_ODOMETRY


def _interval_of(msg: Any, message_id: int) -> bool:
    return (msg.get_type() == "COMMAND_LONG" and int(msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL
            and int(msg.param1) == message_id)


def test_a_lost_odometry_request_is_sent_again_and_the_reset_is_still_flagged() -> None:
    """The first ODOMETRY SET_MESSAGE_INTERVAL is lost on the way.  On main the ACK of the
    position request marked all three done, ODOMETRY (off by default on this link) never came,
    and a flagged estimator reset read as a glitch: zero velocity, then 'no fresh state', stop."""
    # the reset while guiding: the PX4 takeoff climb ends at ~6.4 s here
    pair = SimPair(config(sim={"estimator_events": [[9.0, "reset", 1.0, -0.5, 0.0]]}))
    lost: list[Any] = []

    def drop(msg: Any) -> bool:
        if not lost and _interval_of(msg, ODOMETRY):
            lost.append(msg)
            return True
        return False

    pair.drop_up = drop
    pair.run(16.0)
    comp = pair.loop.companion
    assert len(pair.dropped_up) == 1
    again = [s for s in pair.sent("COMMAND_LONG", up=False) if _interval_of(s.msg, ODOMETRY)]
    assert again, "the lost ODOMETRY request was never sent again"
    acks = [s for s in pair.sent("COMMAND_ACK", up=True) if s.msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert acks[0].t < again[0].t  # another stream's ACK came first: it did not count for ODOMETRY
    assert pair.sent("ODOMETRY", up=True), "ODOMETRY never streamed"
    # the reset arrived flagged (ODOMETRY at 10 Hz comes up to 0.1 s after the 30 Hz position
    # that jumped): re-anchored, trusted, and guidance went on to the end
    assert comp.stats.estimator_resets == 1
    assert comp.trusted
    assert str(comp.phase) == "finished"
    guided = [r for r in pair.records if r.action == "guide"]
    assert guided
    assert max(r.t_ref_s for r in guided) > 7.0


def test_every_stream_the_daemon_relies_on_is_requested_and_watched_px4() -> None:
    pair = SimPair(config())
    pair.run(4.0)
    asked = [int(s.msg.param1) for s in pair.sent("COMMAND_LONG", up=False)
             if int(s.msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert asked == [m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE, ODOMETRY,
                     m.MAVLINK_MSG_ID_ESTIMATOR_STATUS, m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]
    # one in flight at a time: each sent after the previous one's ACK
    sent_t = [s.t for s in pair.sent("COMMAND_LONG", up=False)
              if int(s.msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert sent_t == sorted(sent_t)
    assert len(set(sent_t)) == len(sent_t)
    comp = pair.loop.companion
    assert comp.streams.missing(pair.t) == []
    assert comp.stats.rate_reasserts == 0
    assert comp.retry.unmatched_acks == 0


@pytest.mark.parametrize("stopped", [ODOMETRY, m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE])
def test_a_stream_stopped_by_someone_else_is_requested_again(stopped: int) -> None:
    """Another program turns one of the daemon's streams off mid-flight (SET_MESSAGE_INTERVAL -1):
    the watch asks for it again (main watched LOCAL_POSITION_NED and ATTITUDE only)."""
    pair = SimPair(config())
    pair.run(3.0)
    pair.sim.autopilot.schedule.set_interval(float(stopped), -1.0, pair.t)
    t_off = pair.t
    pair.run(8.0)
    comp = pair.loop.companion
    again = [s for s in pair.sent("COMMAND_LONG", up=False) if _interval_of(s.msg, stopped) and s.t > t_off]
    assert again
    assert comp.stats.rate_reasserts >= 1
    assert any(s.t > again[0].t for s in pair.sent(m.mavlink_map[stopped].msgname, up=True))


# --------------------------------------------------------------------------- ArduCopter (18.1)

ESS = m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
ARDU_STREAMS = [m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE, ESS,
                m.MAVLINK_MSG_ID_EKF_STATUS_REPORT]


def test_arducopter_streams_nothing_unasked_and_the_daemon_asks_for_all_it_needs() -> None:
    """SRn_* = 0: the vehicle sends its heartbeat and nothing of the stream groups until the
    daemon asks; it asks for each message it relies on, they arrive, and auto engage flies."""
    pair = SimPair(config(sim={"autopilot": "ardupilot"}))
    pair.run(12.0)
    asked = [(s.t, int(s.msg.param1)) for s in pair.sent("COMMAND_LONG", up=False)
             if int(s.msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [mid for _t, mid in asked] == ARDU_STREAMS
    first_lpn = pair.sent("LOCAL_POSITION_NED", up=True)[0].t
    assert first_lpn >= asked[0][0]  # nothing before the request
    assert pair.sent("EXTENDED_SYS_STATE", up=True)[0].t >= asked[2][0]
    assert pair.sent("EKF_STATUS_REPORT", up=True)
    comp = pair.loop.companion
    assert comp.streams.missing(pair.t) == []
    assert [r for r in pair.records if r.action == "guide"]
    assert comp.stats.rate_reasserts == 0


def test_arducopter_over_a_delayed_lossy_link_gets_every_stream_and_flies() -> None:
    """The one loop (VirtualFlight) over the simulator's link model: 40 ms + U(0, 10 ms) each way,
    20 % of the datagrams to the vehicle lost (seeded).  Lost requests are sent again, each
    stream's ACK acknowledges that stream (none unmatched), all four arrive, the flight finishes."""
    cfg = config(sim={"autopilot": "ardupilot", "uplink_delay_s": 0.04, "downlink_delay_s": 0.04,
                      "uplink_jitter_s": 0.01, "downlink_jitter_s": 0.01, "uplink_loss": 0.2, "seed": 0})
    fl = VirtualFlight(cfg, exit_after_finish_s=0.5)
    r = fl.run()
    comp = fl.loop.companion
    assert r.exit_reason == "flight finished"
    tries = [comp.retry.tries(f"interval:{mid}") for mid in ARDU_STREAMS]
    assert sum(tries) > len(ARDU_STREAMS)  # this seed loses some requests: they went again
    assert all(comp.streams.is_acknowledged(mid) for mid in ARDU_STREAMS)
    assert comp.retry.unmatched_acks == 0
    assert r.summary["companion"]["unmatched_acks"] == 0  # counted in summary.json
    assert comp.streams.missing(fl.now_s) == []
    assert [x for x in r.records if x.action == "guide"]


def test_arducopter_pilot_engage_without_the_landed_state_is_refused_naming_it(
        caplog: pytest.LogCaptureFixture) -> None:
    """Every EXTENDED_SYS_STATE request is lost: the landed state stays unknown.  The pilot
    selects GUIDED: guidance waits while the request is pending, then refuses naming the
    message (main took the unknown landed state for airborne and guided)."""
    caplog.set_level(logging.INFO)
    pair = SimPair(config(sim={"autopilot": "ardupilot", "start_on_ground": False,
                               "pilot_mode_events": [[2.0, "GUIDED"]]},
                          truth={"initial_state": [0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0]}),
                   engage="pilot")
    pair.drop_up = lambda msg: _interval_of(msg, ESS)
    pair.run(12.0)
    comp = pair.loop.companion
    assert len(pair.dropped_up) == 5  # INTERVAL_TRIES, then the daemon stops asking
    assert str(comp.phase) == "refused"
    assert "EXTENDED_SYS_STATE" in comp.reason
    assert "never answered" in comp.reason
    assert "not taken for airborne" in comp.reason
    assert not [r for r in pair.records if r.action == "guide"]
    moving = [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False)
              if any(abs(getattr(s.msg, f)) > 0 for f in ("vx", "vy", "vz", "yaw_rate"))]
    assert moving == []
    assert any("engage waits for EXTENDED_SYS_STATE" in r.message for r in caplog.records)


def test_arducopter_auto_engage_refuses_before_arming_when_the_landed_state_is_refused() -> None:
    """An autopilot that refuses EXTENDED_SYS_STATE's interval (an old firmware): refused in
    standby, before anything is armed, the refusal quoted."""
    pair = SimPair(config(sim={"autopilot": "ardupilot"}))
    sched = pair.sim.autopilot.schedule
    del sched.streams[ESS]  # this firmware never sends it: SET_MESSAGE_INTERVAL is UNSUPPORTED
    pair.run(6.0)
    comp = pair.loop.companion
    assert str(comp.phase) == "refused"
    assert "MAV_RESULT_UNSUPPORTED" in comp.reason
    assert not pair.sim.autopilot.armed
    assert not pair.commands(m.MAV_CMD_COMPONENT_ARM_DISARM)


def test_px4_without_odometry_engages_saying_what_it_costs(caplog: pytest.LogCaptureFixture) -> None:
    """A PX4 that does not send ODOMETRY (SET_MESSAGE_INTERVAL unsupported): not required for
    guidance, so it engages, and says at the engage that resets will read as glitches."""
    pair = SimPair(config())
    del pair.sim.autopilot.schedule.streams[ODOMETRY]
    pair.run(9.0)
    assert [r for r in pair.records if r.action == "guide"]
    said = [r.message for r in caplog.records if r.message.startswith("engaging without ODOMETRY")]
    assert len(said) == 1
    assert "refused (MAV_RESULT_UNSUPPORTED)" in said[0]
    assert "an estimator reset reads as a glitch" in said[0]
