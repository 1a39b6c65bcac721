"""mavguide-sim over real loopback UDP, seen by a pymavlink client: identity, stream rates,
SET_MESSAGE_INTERVAL and every command acknowledged, for both autopilot flavours.

The modes, setpoint handling and setpoint loss (commands for other systems, OFFBOARD's setpoint
stream, COM_OF_LOSS_T, unsupported frames, ArduCopter's GUIDED takeoff and GUID_TIMEOUT, a GCS
mode switch over a companion, a scripted pilot, a forced disarm) fly on the virtual clock through
the same server logic: tests/unit/test_sim_modes.py."""

from __future__ import annotations

import math

import pytest

from mavguide.link.codec import mavlink2 as m

PX4_HOLD = 4 << 16 | 3 << 24
ACCEPTED = m.MAV_RESULT_ACCEPTED
TEMP_REJECTED = m.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = m.MAV_RESULT_FAILED
UNSUPPORTED = m.MAV_RESULT_UNSUPPORTED


def rate_hz(stamped: list) -> float:
    """Mean rate of a list of (t, msg): (n − 1) / span."""
    assert len(stamped) >= 3, f"only {len(stamped)} messages"
    return (len(stamped) - 1) / (stamped[-1][0] - stamped[0][0])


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
