"""The simulator's modes, commands and setpoint handling for both autopilot flavours, seen by a
ground station through the simulator's bytes on the virtual clock (tests/unit/virtual_sim.py).
Moved from tests/integration/test_sim_protocol.py with the same assertions; the simulator over
real UDP keeps its protocol smoke there (identity, stream rates, SET_MESSAGE_INTERVAL, every
command acknowledged)."""

from __future__ import annotations

import math

import pytest
from virtual_sim import VirtualSim, hover_config

from mavguide.link.codec import mavlink2 as m

PX4_HOLD = 4 << 16 | 3 << 24
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
ACCEPTED = m.MAV_RESULT_ACCEPTED
TEMP_REJECTED = m.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = m.MAV_RESULT_FAILED
FRAME_LOCAL_NED, FRAME_BODY_NED = 1, 8


def heartbeat_now(client) -> object:
    """Ask for a HEARTBEAT right now (REQUEST_MESSAGE 0) instead of waiting up to 1 s."""
    client.command_long(m.MAV_CMD_REQUEST_MESSAGE, 0)
    return client.wait_for("HEARTBEAT", lambda hb: hb.get_srcComponent() == 1, 1.0)


def speed_ned(lpn) -> float:
    return math.sqrt(lpn.vx**2 + lpn.vy**2 + lpn.vz**2)


def test_commands_for_other_systems_are_ignored():
    px4_sim = VirtualSim(autopilot="px4")
    c = px4_sim.client
    c.target_system = 42
    c.send(m.MAVLink_command_long_message(42, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert not c.collect(0.6, ["COMMAND_ACK"])
    c.target_system = 1
    assert not heartbeat_now(c).base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED


def test_px4_offboard_needs_a_setpoint_stream():
    px4_sim = VirtualSim(autopilot="px4")
    c = px4_sim.client
    assert c.arm().result == ACCEPTED
    ack = c.set_mode_px4(6)
    assert ack.result == TEMP_REJECTED  # no setpoint yet: PX4 refuses OFFBOARD
    assert heartbeat_now(c).custom_mode == PX4_HOLD
    c.stream_setpoints(0.5, 0.0, 0.0, 0.0, 0.0)
    c.setpoint()
    assert c.set_mode_px4(6).result == ACCEPTED
    hb = heartbeat_now(c)
    assert hb.custom_mode == PX4_OFFBOARD
    assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED


def test_px4_setpoint_loss_leaves_offboard_for_position_mode():
    # with an RC link: COM_OBL_RC_ACT 0 = Position (without, NAV_RCL_ACT's: tests/unit/test_sim_px4.py)
    sim = VirtualSim(hover_config(z_m=2.0, auto_disarm_s=0.0, rc_link=True), autopilot="px4")
    c = sim.client
    z0 = c.latest("LOCAL_POSITION_NED").z  # the local frame's z of 2 m above ground (not -2)
    c.stream_setpoints(0.3, 0.0, 1.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)  # 1 m/s east
    assert c.set_mode_px4(6).result == ACCEPTED
    c.stream_setpoints(1.5, 0.0, 1.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    t_last = c.vs.t
    moving = c.latest("LOCAL_POSITION_NED")
    assert moving.vy > 0.8  # flying east
    # PX4 keeps flying the last setpoint until COM_OF_LOSS_T (1 s) has passed ...
    c.collect(max(0.0, t_last + 0.6 - c.vs.t))
    assert heartbeat_now(c).custom_mode == PX4_OFFBOARD
    assert c.latest("LOCAL_POSITION_NED", 0.1).vy > 0.8
    # ... then says so (STATUSTEXT), leaves OFFBOARD for Position mode (COM_OBL_RC_ACT = 0) and stops
    c.wait_for("STATUSTEXT", lambda m: m.text == "Failsafe activated", timeout_s=2.0)
    assert heartbeat_now(c).custom_mode == PX4_POSCTL
    c.collect(2.5)
    settled = c.latest("LOCAL_POSITION_NED")
    assert speed_ned(settled) < 0.15
    assert settled.z == pytest.approx(z0, abs=0.2)


def test_px4_ignores_unsupported_frames():
    sim = VirtualSim(hover_config(z_m=2.0, auto_disarm_s=0.0, rc_link=True), autopilot="px4")
    c = sim.client
    c.stream_setpoints(0.3, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)  # north
    assert c.set_mode_px4(6).result == ACCEPTED
    c.stream_setpoints(1.0, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    # LOCAL_OFFSET_NED (7) and a position+velocity-partial mask: PX4 drops them, so they
    # neither change the motion nor keep the offboard signal alive
    t0 = c.vs.t
    c.stream_setpoints(0.5, -1.0, 0.0, 0.0, 0.0, frame=7)
    assert c.latest("LOCAL_POSITION_NED", 0.1).vx > 0.8
    c.stream_setpoints(1.2 - (c.vs.t - t0), -1.0, 0.0, 0.0, 0.0, mask=1479 | 8)  # vx ignored only
    assert heartbeat_now(c).custom_mode == PX4_POSCTL  # offboard lost (COM_OBL_RC_ACT 0)


def test_ardupilot_guided_takeoff_velocity_and_guid_timeout():
    ardupilot_sim = VirtualSim(autopilot="ardupilot")
    c = ardupilot_sim.client
    c.setpoint(0.0, 0.0, -1.0)  # not in GUIDED: ignored
    assert c.set_mode_ardupilot(4).result == ACCEPTED  # GUIDED
    assert c.command_long(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5).result == FAILED  # disarmed
    assert c.arm().result == ACCEPTED
    ground_z = c.latest("LOCAL_POSITION_NED").z  # sim.ground_z_m (0.6 by default), not 0
    c.stream_setpoints(0.3, 0.0, 0.0, -1.0)  # climb target on the ground: ArduCopter waits for takeoff
    assert c.latest("LOCAL_POSITION_NED").z == pytest.approx(ground_z, abs=0.05)  # EKF error only
    assert c.command_long(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5).result == ACCEPTED
    c.wait_for("EXTENDED_SYS_STATE", lambda e: e.landed_state == m.MAV_LANDED_STATE_TAKEOFF, 1.0)
    c.wait_for("LOCAL_POSITION_NED", lambda p: p.z < ground_z - 1.4, 5.0)
    c.wait_for("EXTENDED_SYS_STATE", lambda e: e.landed_state == m.MAV_LANDED_STATE_IN_AIR, 1.0)
    c.stream_setpoints(1.0, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)  # 1 m/s north
    t_last = c.vs.t
    assert c.latest("LOCAL_POSITION_NED").vx > 0.8
    c.collect(max(0.0, t_last + 2.5 - c.vs.t))
    assert c.latest("LOCAL_POSITION_NED", 0.1).vx > 0.8  # still flying the target within GUID_TIMEOUT
    c.collect(max(0.0, t_last + 4.4 - c.vs.t))
    assert speed_ned(c.latest("LOCAL_POSITION_NED", 0.2)) < 0.15  # target expired: velocity -> 0
    assert heartbeat_now(c).custom_mode == 4  # still GUIDED


def test_ardupilot_only_guided_takes_setpoints_and_bad_ones_stop_it():
    sim = VirtualSim(hover_config(z_m=2.0, auto_disarm_s=0.0), autopilot="ardupilot")
    c = sim.client
    assert heartbeat_now(c).custom_mode == 5  # airborne start: LOITER
    c.stream_setpoints(1.0, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    assert speed_ned(c.latest("LOCAL_POSITION_NED")) < 0.05  # LOITER ignores setpoints
    assert c.set_mode_ardupilot(4).result == ACCEPTED
    c.stream_setpoints(1.0, 1.0, 0.0, 0.0, 0.0, frame=9)  # BODY_OFFSET_NED: accepted like 8
    lpn = c.latest("LOCAL_POSITION_NED")
    assert lpn.vy > 0.8  # facing east (ψ_ENU = 0): body forward = east
    c.stream_setpoints(0.2, 1.0, 0.0, 0.0, 0.0, frame=m.MAV_FRAME_GLOBAL)  # unsupported -> stop
    c.collect(2.0)
    assert speed_ned(c.latest("LOCAL_POSITION_NED")) < 0.15


def test_pilot_mode_switch_from_a_gcs_overrides_the_companion():
    sim = VirtualSim(hover_config(z_m=2.0, auto_disarm_s=0.0), autopilot="px4")
    companion = sim.new_client(system_id=1, component_id=191)
    gcs = sim.client  # 255/190
    companion.stream_setpoints(0.3, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    assert companion.set_mode_px4(6).result == ACCEPTED
    companion.stream_setpoints(0.7, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    ack = gcs.set_mode_px4(3)  # the pilot takes over in Position mode
    assert ack.result == ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    got = companion.stream_setpoints(2.5, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    assert not [x for x in got if x.get_type() == "COMMAND_ACK"]  # the ACK went to the GCS only
    hb = [x for x in got if x.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == PX4_POSCTL
    lpn = [x for x in got if x.get_type() == "LOCAL_POSITION_NED"][-1]
    assert speed_ned(lpn) < 0.2  # holding, setpoints notwithstanding
    companion.close()


def test_scripted_pilot_event():
    sim = VirtualSim(hover_config(z_m=1.0, pilot_mode_events=[[1.0, "AUTO.LAND"]]), autopilot="px4")
    c = sim.client
    c.wait_for("EXTENDED_SYS_STATE", lambda e: e.landed_state == m.MAV_LANDED_STATE_LANDING, 3.0)
    c.wait_for("EXTENDED_SYS_STATE", lambda e: e.landed_state == m.MAV_LANDED_STATE_ON_GROUND, 4.0)
    # PX4 disarms after landing
    c.wait_for("HEARTBEAT", lambda hb: not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED, 4.0)


def test_disarm_in_flight_refused_unless_forced():
    c = VirtualSim(hover_config(z_m=2.0), autopilot="px4").client
    assert c.arm(False).result == TEMP_REJECTED
    ack = c.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    assert ack.result == ACCEPTED
    c.wait_for("LOCAL_POSITION_NED", lambda p: p.vz > 1.0, 2.0)  # it falls
