"""How the daemon answers what a real PX4 does (issue 18 items 2, 4, 5, 6, 8), decided on a
virtual clock: the real GuidanceLoop against the real Simulation, bytes between them
(tests/unit/sim_pair.py).  Arm retries bounded with the vehicle's STATUSTEXT quoted; the
setpoint frame by firmware version."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
from sim_pair import SimPair

from mavguide.config import Config, from_dict
from mavguide.link.codec import mavlink2 as m
from mavguide.link.engage import EngageSequence
from mavguide.link.vehicle_texts import StatusTexts

BASE: dict[str, Any] = {
    "controller": {"dt_s": 0.1, "law": "lbsc", "u_max": 1.0},
    "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                  "speed": 0.3, "origin": "engage", "duration_s": 8.0},
    "service": {"state_timeout_s": 0.3, "hold_s": 1.0},
    "compensation": {"filter": False, "predict": False},
    "sim": {"ekf_noise_pos_m": 0.0, "auto_disarm_s": 0.0, "uplink_delay_s": 0.0, "uplink_jitter_s": 0.0,
            "downlink_delay_s": 0.0, "downlink_jitter_s": 0.0},
}


def config(**over: dict[str, Any]) -> Config:
    data = {k: dict(v) for k, v in BASE.items()}
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    return from_dict(data)


# --------------------------------------------------------------------------- 18.5 arming


def test_arm_refusal_is_bounded_and_quotes_the_vehicle(caplog: pytest.LogCaptureFixture) -> None:
    pair = SimPair(config(sim={"preflight_failure": "Accel #0 uncalibrated"}))
    pair.run(12.0)
    comp = pair.loop.companion
    arms = pair.commands(m.MAV_CMD_COMPONENT_ARM_DISARM)
    assert len(arms) == 3  # service.engage_attempts, then no more
    assert [int(a.msg.confirmation) for a in arms] == [0, 1, 2]
    acks = [s.msg for s in pair.sent("COMMAND_ACK", up=True)
            if s.msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    assert {a.result for a in acks} == {m.MAV_RESULT_TEMPORARILY_REJECTED}
    assert str(comp.phase) == "refused"
    assert "'arm' sent 3 times (refused 3 time(s), last MAV_RESULT_TEMPORARILY_REJECTED)" in comp.reason
    assert "'Preflight Fail: Accel #0 uncalibrated'" in comp.reason
    assert "'Arming denied: Resolve system health failures first'" in comp.reason  # chunks joined
    assert not pair.sim.autopilot.armed
    # the mode was accepted while disarmed (UserModeIntention::change): the refusal came at arming
    assert pair.sim.autopilot.mode == "OFFBOARD"
    # nothing guided, and silence after the refusal (PX4 holds in its own failsafe logic)
    assert not [r for r in pair.records if r.action == "guide"]
    t_refused = max(a.t for a in arms) + 1.0
    assert not [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False) if s.t > t_refused + 0.2]
    assert any("refused to engage" in r.message for r in caplog.records)


def test_ardupilot_arm_refusal_is_bounded_too() -> None:
    pair = SimPair(config(sim={"autopilot": "ardupilot", "preflight_failure": "Battery below minimum"}))
    pair.run(12.0)
    comp = pair.loop.companion
    assert len(pair.commands(m.MAV_CMD_COMPONENT_ARM_DISARM)) == 3
    assert str(comp.phase) == "refused"
    assert "MAV_RESULT_FAILED" in comp.reason
    assert "'PreArm: Battery below minimum'" in comp.reason


def test_arm_request_never_answered_is_bounded() -> None:
    retry_sent: list[Any] = []
    seq = EngageSequence(lambda level, text: None, prestream_s=0.0, takeoff_alt_m=1.0, origin="engage",
                         start_m=None, max_start_distance_m=2.0, attempts=3, texts=StatusTexts())
    from mavguide.link.command_retry import CommandRetry
    from mavguide.link.messages import arm_request

    retry = CommandRetry(lambda level, text: None)
    reasons = []
    for k in range(60):  # 6 s of ticks, no ACK ever
        out: list[Any] = []
        reasons.append(seq._want("arm", arm_request(True), 0.1 * k, retry, out))
        retry_sent += out
    assert len(retry_sent) == 3
    first = next(i for i, r in enumerate(reasons) if r)
    assert first == 30  # the 3rd try had its retry interval (1 s) to be answered
    assert "never answered" in reasons[first]
    assert "sent no STATUSTEXT" in reasons[first]


def test_arm_accepted_engages_normally() -> None:
    pair = SimPair(config())
    pair.run(4.0)
    assert len(pair.commands(m.MAV_CMD_COMPONENT_ARM_DISARM)) == 1
    assert str(pair.loop.companion.phase) in ("guiding", "finished")


# --------------------------------------------------------------------------- 18.8 BODY_NED


@pytest.mark.parametrize(("version", "frame"), [((1, 12, 0), 1), ((1, 15, 0), 8), ((1, 11, 3), 8)])
def test_setpoint_frame_follows_the_firmware_version(version, frame, caplog) -> None:
    pair = SimPair(config(sim={"firmware_version": list(version)}))
    pair.run(5.0)
    comp = pair.loop.companion
    assert comp.firmware_version == version
    guided = [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False)
              if any(abs(getattr(s.msg, f)) > 0 for f in ("vx", "vy", "vz"))]
    assert guided
    assert {int(s.msg.coordinate_frame) for s in guided} == {frame}
    warned = [r.message for r in caplog.records if "sending LOCAL_NED" in r.message]
    assert bool(warned) == (frame == 1)
    if warned:
        assert "PX4 1.12.0 rotates BODY_NED velocity by the full attitude" in warned[0]


def test_setpoint_frame_without_a_version_answer_is_local_ned() -> None:
    cfg = config()
    pair = SimPair(cfg)
    pair.loop.companion.retry.tries = lambda key: 99 if key == "version" else 0  # type: ignore[method-assign]
    comp = pair.loop.companion
    pair.run(0.5)
    assert comp.firmware_version is None
    assert comp.setpoint_frame == "local_ned"
    cfg_local = dataclasses.replace(cfg, service=dataclasses.replace(cfg.service, setpoint_frame="local_ned"))
    assert SimPair(cfg_local).loop.companion.setpoint_frame == "local_ned"


# --------------------------------------------------------------------------- 18.4 offboard loss


def _guided_then_uplink_lost(over: dict[str, Any], start_s: float, length_s: float,
                             until_s: float = 14.0, duration_s: float = 30.0) -> SimPair:
    pair = SimPair(config(reference={"duration_s": duration_s}, **over))
    pair.up_blackouts.append((start_s, start_s + length_s))  # our setpoints do not reach PX4
    pair.run(until_s)
    return pair


def _modes(pair: SimPair, t_from: float) -> list[str]:
    """Modes flown (armed) from ``t_from`` (s) on; disarmed after its failsafe landed it, PX4's
    intended mode shows OFFBOARD again (UserModeIntention::onDisarm), flying nothing."""
    return sorted({r.mode for r in pair.rows if r.t_s >= t_from and r.armed})


@pytest.mark.parametrize(("over", "fallback"), [({}, "AUTO.RTL"), ({"sim": {"rc_link": True}}, "POSCTL")])
def test_offboard_loss_failsafe_stops_the_daemon_and_px4_stays_out_of_offboard(over, fallback) -> None:
    pair = _guided_then_uplink_lost({"sim": {**BASE["sim"], **over.get("sim", {})}}, 5.0, 2.5)
    comp = pair.loop.companion
    assert str(comp.phase) == "failsafe"
    assert "vehicle failsafe (" in comp.reason
    assert "STATUSTEXT 'Failsafe activated'" in comp.reason
    assert "restart the daemon" in comp.reason
    assert "pilot takeover" not in comp.reason
    t_fs = pair.t0 + 5.0 + 1.0  # COM_OF_LOSS_T after the last setpoint that arrived
    # nothing sent after the failsafe was seen: the uplink came back at 7.5 s, yet PX4 never
    # returns to OFFBOARD (the intended mode still is OFFBOARD: one setpoint would do it)
    late = [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False) if s.t > t_fs + 0.2]
    assert late == []
    assert _modes(pair, 8.0) == [fallback]
    assert pair.sim.autopilot.user_mode == "OFFBOARD"
    # and at shutdown no final setpoint either (it would pull the vehicle back into OFFBOARD)
    assert not comp.stop()


def test_a_short_loss_seen_only_in_its_statustext_stops_the_daemon_too() -> None:
    # 1.3 s without our setpoints: PX4 is in RTL for ~0.3 s, likely between two 1 Hz heartbeats
    pair = _guided_then_uplink_lost({}, 5.0, 1.3)
    comp = pair.loop.companion
    assert str(comp.phase) == "failsafe"
    assert "Failsafe activated" in comp.reason
    assert _modes(pair, 9.0) == ["AUTO.RTL"]  # it fell back again 1 s after our silence: for good


def test_back_in_offboard_by_itself_is_reported_not_followed(caplog) -> None:
    pair = _guided_then_uplink_lost({}, 5.0, 2.5, until_s=9.0)
    comp = pair.loop.companion
    assert str(comp.phase) == "failsafe"
    # another companion's (or a stale) setpoint stream reaches PX4: it is back in OFFBOARD by itself
    sp = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 8, 1479, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    for _ in range(25):
        pair.sim.receive(sp, pair.t)
        pair.run(pair.t - pair.t0 + 0.1)
    assert pair.sim.autopilot.mode == "OFFBOARD"
    assert any("back in OFFBOARD by itself" in r.message and "does not resume" in r.message
               for r in caplog.records)
    assert str(comp.phase) == "failsafe"
    assert not [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False) if s.t > pair.t0 + 6.3]
