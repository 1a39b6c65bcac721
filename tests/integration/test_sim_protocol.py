"""mavguide-sim over real loopback UDP, seen by a pymavlink client: identity, rates, commands,
modes, setpoint handling and setpoint loss for both autopilot flavours."""

from __future__ import annotations

import math
import time

import pytest

from mavguide.link.codec import mavlink2 as m

PX4_HOLD = 4 << 16 | 3 << 24
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
ACCEPTED = m.MAV_RESULT_ACCEPTED
TEMP_REJECTED = m.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = m.MAV_RESULT_FAILED
UNSUPPORTED = m.MAV_RESULT_UNSUPPORTED
FRAME_LOCAL_NED, FRAME_BODY_NED = 1, 8


def rate_hz(stamped: list) -> float:
    """Mean rate of a list of (t, msg): (n − 1) / span."""
    assert len(stamped) >= 3, f"only {len(stamped)} messages"
    return (len(stamped) - 1) / (stamped[-1][0] - stamped[0][0])


def heartbeat_now(client) -> object:
    """Ask for a HEARTBEAT right now (REQUEST_MESSAGE 0) instead of waiting up to 1 s."""
    client.command_long(m.MAV_CMD_REQUEST_MESSAGE, 0)
    return client.wait_for("HEARTBEAT", lambda hb: hb.get_srcComponent() == 1, 1.0)


def speed_ned(lpn) -> float:
    return math.sqrt(lpn.vx**2 + lpn.vy**2 + lpn.vz**2)


@pytest.mark.parametrize(("autopilot", "mav_autopilot", "mode"), [
    ("px4", m.MAV_AUTOPILOT_PX4, PX4_HOLD),
    ("ardupilot", m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0),  # STABILIZE
])
def test_heartbeat_identifies_a_quadrotor_autopilot(sim_factory, autopilot, mav_autopilot, mode):
    sim = sim_factory(autopilot=autopilot, system_id=7)
    hb = sim.client.wait_for("HEARTBEAT", timeout_s=1.5)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (7, 1)
    assert hb.type == m.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mav_autopilot
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == mode
    assert hb.system_status == m.MAV_STATE_STANDBY
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 frame


def test_telemetry_streams_at_their_rates(px4_sim):
    got = px4_sim.client.collect(3.0)
    by_type: dict[str, list] = {}
    for t, msg in got:
        by_type.setdefault(msg.get_type(), []).append((t, msg))
    assert rate_hz(by_type["LOCAL_POSITION_NED"]) == pytest.approx(30.0, rel=0.2)
    assert rate_hz(by_type["ATTITUDE"]) == pytest.approx(50.0, rel=0.2)
    assert rate_hz(by_type["GLOBAL_POSITION_INT"]) == pytest.approx(10.0, rel=0.2)
    assert len(by_type["HEARTBEAT"]) in (2, 3, 4)  # 1 Hz (+ at most one requested at start)
    for name in ("SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "GPS_RAW_INT"):
        assert name in by_type, name
    ess = by_type["EXTENDED_SYS_STATE"][-1][1]
    assert ess.landed_state == m.MAV_LANDED_STATE_ON_GROUND
    sys_status = by_type["SYS_STATUS"][-1][1]
    for bit in (m.MAV_SYS_STATUS_SENSOR_3D_GYRO, m.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                m.MAV_SYS_STATUS_SENSOR_3D_MAG, m.MAV_SYS_STATUS_SENSOR_GPS, m.MAV_SYS_STATUS_PREARM_CHECK):
        assert sys_status.onboard_control_sensors_present & bit
        assert sys_status.onboard_control_sensors_health & bit
    # the start point is not the estimator's origin: (north, east) = sim.origin_offset_m = (4, -3),
    # on the ground at z = sim.ground_z_m = 0.6 (defaults); the EKF's correlated error is ~1 cm
    home = by_type["HOME_POSITION"][-1][1]
    assert home.latitude == pytest.approx((47.397742 + math.degrees(4.0 / 6_378_137.0)) * 1e7, abs=2)
    assert (home.x, home.y, home.z) == pytest.approx((4.0, -3.0, 0.6), abs=0.1)
    assert home.altitude == pytest.approx((488.0 - 0.6) * 1e3, abs=100)
    lpn = by_type["LOCAL_POSITION_NED"][-1][1]
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((4.0, -3.0, 0.6), abs=0.1)
    # time_boot_ms advances with real time
    t0, first = by_type["ATTITUDE"][0]
    t1, last = by_type["ATTITUDE"][-1]
    assert (last.time_boot_ms - first.time_boot_ms) / 1000.0 == pytest.approx(t1 - t0, abs=0.1)


def test_set_message_interval_changes_rates(px4_sim):
    c = px4_sim.client
    ack = c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / 80.0)
    assert ack.result == ACCEPTED
    ack = c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert ack.result == ACCEPTED
    ack = c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_HIGHRES_IMU, 1e4)
    assert ack.result == UNSUPPORTED
    c.collect(0.2)
    got = c.collect(2.0, ["LOCAL_POSITION_NED", "ATTITUDE"])
    lpn = [x for x in got if x[1].get_type() == "LOCAL_POSITION_NED"]
    assert rate_hz(lpn) == pytest.approx(80.0, rel=0.2)
    assert not [x for x in got if x[1].get_type() == "ATTITUDE"]
    # 0 = back to the default rate
    assert c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 0).result == ACCEPTED
    assert rate_hz(c.collect(1.5, ["ATTITUDE"])) == pytest.approx(50.0, rel=0.2)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_every_command_is_acknowledged(sim_factory, autopilot):
    c = sim_factory(autopilot=autopilot).client
    ack = c.command_long(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACCEPTED
    ver = c.wait_for("AUTOPILOT_VERSION", timeout_s=1.0)
    assert ver.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command_long(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION).result == ACCEPTED
    c.wait_for("HOME_POSITION", timeout_s=1.0)
    assert c.command_long(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == ACCEPTED
    assert c.command_long(m.MAV_CMD_REQUEST_MESSAGE, 12345).result == UNSUPPORTED
    assert c.command_long(31000, 1, 2, 3).result == UNSUPPORTED  # MAV_CMD_USER_1
    assert c.arm().result == ACCEPTED
    assert c.arm(False).result == ACCEPTED
    if autopilot == "px4":
        assert c.set_mode_px4(3).result == ACCEPTED  # POSCTL
        assert c.set_mode_px4(4, 9).result == TEMP_REJECTED  # AUTO.PRECLAND: not simulated
    else:
        assert c.set_mode_ardupilot(5).result == ACCEPTED  # LOITER
        assert c.set_mode_ardupilot(3).result == FAILED  # AUTO without a mission: refused
    # COMMAND_INT gets the same treatment
    c.send(m.MAVLink_command_int_message(1, 1, 0, m.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                         m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    assert c.wait_for("COMMAND_ACK", lambda a: a.command == m.MAV_CMD_REQUEST_MESSAGE).result == ACCEPTED


def test_commands_for_other_systems_are_ignored(px4_sim):
    c = px4_sim.client
    c.target_system = 42
    c.send(m.MAVLink_command_long_message(42, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert not c.collect(0.6, ["COMMAND_ACK"])
    c.target_system = 1
    assert not heartbeat_now(c).base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED


def test_px4_offboard_needs_a_setpoint_stream(px4_sim):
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


def test_px4_setpoint_loss_leaves_offboard_for_position_mode(sim_factory, hover):
    # with an RC link: COM_OBL_RC_ACT 0 = Position (without, NAV_RCL_ACT's: tests/unit/test_sim_px4.py)
    sim = sim_factory(autopilot="px4", config=hover(z_m=2.0, auto_disarm_s=0.0, rc_link=True))
    c = sim.client
    z0 = c.latest("LOCAL_POSITION_NED").z  # the local frame's z of 2 m above ground (not -2)
    c.stream_setpoints(0.3, 0.0, 1.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)  # 1 m/s east
    assert c.set_mode_px4(6).result == ACCEPTED
    c.stream_setpoints(1.5, 0.0, 1.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    t_last = time.monotonic()
    moving = c.latest("LOCAL_POSITION_NED")
    assert moving.vy > 0.8  # flying east
    # PX4 keeps flying the last setpoint until COM_OF_LOSS_T (1 s) has passed ...
    time.sleep(max(0.0, t_last + 0.6 - time.monotonic()))
    assert heartbeat_now(c).custom_mode == PX4_OFFBOARD
    assert c.latest("LOCAL_POSITION_NED", 0.1).vy > 0.8
    # ... then says so (STATUSTEXT), leaves OFFBOARD for Position mode (COM_OBL_RC_ACT = 0) and stops
    c.wait_for("STATUSTEXT", lambda m: m.text == "Failsafe activated", timeout_s=2.0)
    assert heartbeat_now(c).custom_mode == PX4_POSCTL
    c.collect(2.5)
    settled = c.latest("LOCAL_POSITION_NED")
    assert speed_ned(settled) < 0.15
    assert settled.z == pytest.approx(z0, abs=0.2)


def test_px4_ignores_unsupported_frames(sim_factory, hover):
    sim = sim_factory(autopilot="px4", config=hover(z_m=2.0, auto_disarm_s=0.0, rc_link=True))
    c = sim.client
    c.stream_setpoints(0.3, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)  # north
    assert c.set_mode_px4(6).result == ACCEPTED
    c.stream_setpoints(1.0, 1.0, 0.0, 0.0, 0.0, frame=FRAME_LOCAL_NED)
    # LOCAL_OFFSET_NED (7) and a position+velocity-partial mask: PX4 drops them, so they
    # neither change the motion nor keep the offboard signal alive
    t0 = time.monotonic()
    c.stream_setpoints(0.5, -1.0, 0.0, 0.0, 0.0, frame=7)
    assert c.latest("LOCAL_POSITION_NED", 0.1).vx > 0.8
    c.stream_setpoints(1.2 - (time.monotonic() - t0), -1.0, 0.0, 0.0, 0.0, mask=1479 | 8)  # vx ignored only
    assert heartbeat_now(c).custom_mode == PX4_POSCTL  # offboard lost (COM_OBL_RC_ACT 0)


def test_ardupilot_guided_takeoff_velocity_and_guid_timeout(ardupilot_sim):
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
    t_last = time.monotonic()
    assert c.latest("LOCAL_POSITION_NED").vx > 0.8
    time.sleep(max(0.0, t_last + 2.5 - time.monotonic()))
    assert c.latest("LOCAL_POSITION_NED", 0.1).vx > 0.8  # still flying the target within GUID_TIMEOUT
    time.sleep(max(0.0, t_last + 4.4 - time.monotonic()))
    assert speed_ned(c.latest("LOCAL_POSITION_NED", 0.2)) < 0.15  # target expired: velocity -> 0
    assert heartbeat_now(c).custom_mode == 4  # still GUIDED


def test_ardupilot_only_guided_takes_setpoints_and_bad_ones_stop_it(sim_factory, hover):
    sim = sim_factory(autopilot="ardupilot", config=hover(z_m=2.0, auto_disarm_s=0.0))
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


def test_pilot_mode_switch_from_a_gcs_overrides_the_companion(sim_factory, hover):
    sim = sim_factory(autopilot="px4", config=hover(z_m=2.0, auto_disarm_s=0.0))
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


def test_scripted_pilot_event(sim_factory, hover):
    sim = sim_factory(autopilot="px4", config=hover(z_m=1.0, pilot_mode_events=[[1.0, "AUTO.LAND"]]))
    c = sim.client
    c.wait_for("EXTENDED_SYS_STATE", lambda e: e.landed_state == m.MAV_LANDED_STATE_LANDING, 3.0)
    c.wait_for("EXTENDED_SYS_STATE", lambda e: e.landed_state == m.MAV_LANDED_STATE_ON_GROUND, 4.0)
    # PX4 disarms after landing
    c.wait_for("HEARTBEAT", lambda hb: not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED, 4.0)


def test_disarm_in_flight_refused_unless_forced(sim_factory, hover):
    c = sim_factory(autopilot="px4", config=hover(z_m=2.0)).client
    assert c.arm(False).result == TEMP_REJECTED
    ack = c.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    assert ack.result == ACCEPTED
    c.wait_for("LOCAL_POSITION_NED", lambda p: p.vz > 1.0, 2.0)  # it falls
