"""How the daemon answers what a real PX4 does (issue 18 items 2, 4, 5, 6, 8), decided on a
virtual clock: the real GuidanceLoop against the real Simulation, bytes between them
(tests/unit/sim_pair.py).  Arm retries bounded with the vehicle's STATUSTEXT quoted; the
setpoint frame by firmware version."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from sim_pair import PAIR_BASE, SimPair, pair_config

from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide.link.engage import EngageSequence
from mavguide.link.vehicle_texts import StatusTexts

BASE = PAIR_BASE
config = pair_config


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
    pair.run(8.0)
    assert len(pair.commands(m.MAV_CMD_COMPONENT_ARM_DISARM)) == 1
    assert str(pair.loop.companion.phase) in ("guiding", "finished")


# --------------------------------------------------------------------------- 18.2 takeoff


@pytest.mark.parametrize("engage", ["auto", "pilot"])
def test_px4_takeoff_path_starts_once_airborne_and_following(engage: str) -> None:
    """PX4 spools up (COM_SPOOLUP_TIME 1 s) and ramps its climb rate (MPC_TKO_RAMP_T 3 s) before
    it follows a setpoint: the daemon climbs first and starts the reference only after PX4's
    takeoff has ended (TakeoffState FLIGHT), in the air, hovering at the takeoff altitude."""
    from mavguide_sim.px4 import TakeoffState

    over = {"sim": {"spoolup_time_s": 1.0, "takeoff_ramp_s": 3.0}}
    if engage == "pilot":  # the pilot arms and selects OFFBOARD on the ground
        over["sim"]["pilot_mode_events"] = [[1.5, "OFFBOARD"]]
    pair = SimPair(config(**over), engage=engage)
    if engage == "pilot":  # a ground station arms (in Hold); the pilot then switches to OFFBOARD
        pair.run(1.0)
        gcs = MavlinkCodec(255, 190)
        arm = m.MAVLink_command_long_message(pair.sim.system_id, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                             1, 0, 0, 0, 0, 0, 0)
        for msg in MavlinkCodec(0, 0).feed(gcs.encode(arm)):
            pair.sim.receive(msg, pair.t)
        assert pair.sim.autopilot.armed
    seen: list[tuple[float, int, float]] = []  # (t, sim TakeoffState, sim height) at each climb tick

    def engaged(p: SimPair) -> bool:
        if p.records and p.records[-1].action == "climb" and (not seen or seen[-1][0] != p.t):
            seen.append((p.t, int(p.sim.autopilot._takeoff.state), p.sim.autopilot.height_m()))
        return p.loop.companion.engaged_at_s is not None

    pair.run(20.0, stop=engaged)
    comp = pair.loop.companion
    ap = pair.sim.autopilot
    assert comp.engaged_at_s is not None, comp.reason
    assert ap._takeoff.state == TakeoffState.FLIGHT  # PX4's ramp is over: it follows setpoints
    assert ap.landed_state() == m.MAV_LANDED_STATE_IN_AIR
    assert ap.height_m() >= 0.9 * pair.cfg.service.takeoff_alt_m
    assert float(np.max(np.abs(pair.rows[-1].state[4:7]))) < 0.2  # hovering: nothing to catch up
    # the climb went through spool-up and the ramp: the companion's setpoints were replaced first
    assert seen[0][1] <= TakeoffState.READY_FOR_TAKEOFF
    assert seen[0][2] < 0.05
    assert any(st == TakeoffState.RAMPUP for _t, st, _h in seen)
    climb_sp = [s.msg for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False)
                if s.t >= seen[0][0] and s.t < comp.engaged_at_s]
    # vertical only, at most takeoff_speed_m_s, upward (NED vz < 0) until the climb was nearly done
    assert climb_sp
    assert all(abs(sp.vx) < 1e-9 and abs(sp.vy) < 1e-9 for sp in climb_sp)
    assert max(abs(sp.vz) for sp in climb_sp) <= pair.cfg.service.takeoff_speed_m_s + 1e-6
    assert all(sp.vz < 0.0 for sp in climb_sp[:len(climb_sp) // 2])
    assert ap.height_m() <= 1.15 * pair.cfg.service.takeoff_alt_m
    assert all(abs(sp.yaw_rate) <= 0.5 + 1e-6 for sp in climb_sp)  # the turn to the path's heading
    pair.run(pair.t - pair.t0 + 1.0)
    first = [r for r in pair.records if r.action == "guide"]
    assert first[0].t_ref_s == 0.0
    # the path starts on its own heading (ψ_r(0) = π/2 here: the circle's tangent), not 90° off
    assert abs(math.remainder(first[0].x[3] - first[0].x_ref[3], 2 * math.pi)) < 0.15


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


#: the daemon guides by then (the takeoff climb of service.takeoff_alt_m ends at ~6 s)
GUIDED_BY_S = 9.0


def _guided_then_uplink_lost(over: dict[str, Any], start_s: float, length_s: float,
                             until_s: float = GUIDED_BY_S + 9.0, duration_s: float = 30.0) -> SimPair:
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
    pair = _guided_then_uplink_lost({"sim": {**BASE["sim"], **over.get("sim", {})}}, GUIDED_BY_S, 2.5)
    comp = pair.loop.companion
    assert str(comp.phase) == "failsafe"
    assert "vehicle failsafe (" in comp.reason
    assert "STATUSTEXT 'Failsafe activated'" in comp.reason
    assert "restart the daemon" in comp.reason
    assert "pilot takeover" not in comp.reason
    t_fs = pair.t0 + GUIDED_BY_S + 1.0  # COM_OF_LOSS_T after the last setpoint that arrived
    # nothing sent after the failsafe was seen: the uplink came back 2.5 s later, yet PX4 never
    # returns to OFFBOARD (the intended mode still is OFFBOARD: one setpoint would do it)
    late = [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False) if s.t > t_fs + 0.2]
    assert late == []
    assert _modes(pair, GUIDED_BY_S + 3.0) == [fallback]
    assert pair.sim.autopilot.user_mode == "OFFBOARD"
    # and at shutdown no final setpoint either (it would pull the vehicle back into OFFBOARD)
    assert not comp.stop()


def test_a_short_loss_seen_only_in_its_statustext_stops_the_daemon_too() -> None:
    # 1.3 s without our setpoints: PX4 is in RTL for ~0.3 s, likely between two 1 Hz heartbeats
    pair = _guided_then_uplink_lost({}, GUIDED_BY_S, 1.3)
    comp = pair.loop.companion
    assert str(comp.phase) == "failsafe"
    assert "Failsafe activated" in comp.reason
    assert _modes(pair, GUIDED_BY_S + 4.0) == ["AUTO.RTL"]  # it fell back again 1 s after our silence


def test_back_in_offboard_by_itself_is_reported_not_followed(caplog) -> None:
    pair = _guided_then_uplink_lost({}, GUIDED_BY_S, 2.5, until_s=GUIDED_BY_S + 4.0)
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
    late = pair.t0 + GUIDED_BY_S + 1.3
    assert not [s for s in pair.sent("SET_POSITION_TARGET_LOCAL_NED", up=False) if s.t > late]
