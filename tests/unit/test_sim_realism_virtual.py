"""The simulator's realism (issue 8) seen by a ground station through the simulator's bytes on
the virtual clock (tests/unit/virtual_sim.py): link latency in TIMESYNC, ArduPilot stream resets
and SRn_* = 0, PX4 and ArduCopter indoors, estimator resets, reboots, the hidden truth vehicle.
Moved from tests/integration/test_sim_realism.py with the same assertions; link loss (the
server's own count) and MAVLink 2 signing over real UDP stay there."""

from __future__ import annotations

import pytest
from virtual_sim import VirtualSim, hover_config, truth_rows

from mavguide.link.codec import mavlink2 as m

ACCEPTED = m.MAV_RESULT_ACCEPTED
PX4_OFFBOARD = 6 << 16


def rate_hz(stamped: list) -> float:
    assert len(stamped) >= 3, f"only {len(stamped)} messages"
    return (len(stamped) - 1) / (stamped[-1][0] - stamped[0][0])


def test_link_delay_shows_in_the_timesync_round_trip():
    sim = VirtualSim({"sim": {"uplink_delay_s": 0.06, "downlink_delay_s": 0.04,
                              "uplink_jitter_s": 0.0, "downlink_jitter_s": 0.0}}, autopilot="px4")
    c = sim.client
    att = c.latest("ATTITUDE")
    rtts = []
    for k in range(5):
        c.drain()
        t_send = c.vs.t
        c.send(m.MAVLink_timesync_message(0, 1000 + k))
        ts = c.wait_for("TIMESYNC", lambda x, k=k: x.ts1 == 1000 + k, 2.0)
        rtts.append(c.vs.t - t_send)
        # tc1 = the vehicle's time since boot (ns), the clock of time_boot_ms
        assert 0 < ts.tc1 < 60e9
        assert ts.tc1 / 1e6 >= att.time_boot_ms
    assert min(rtts) >= 0.1  # 60 ms up + 40 ms down, never less


def test_ardupilot_request_data_stream_resets_our_message_interval():
    ardupilot_sim = VirtualSim(autopilot="ardupilot")
    c = ardupilot_sim.client
    ack = c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
    assert ack.result == ACCEPTED
    c.collect(0.3)
    assert rate_hz(c.collect(1.5, ["LOCAL_POSITION_NED"])) == pytest.approx(50.0, rel=0.2)
    # what MAVProxy sends on connect: every stream group to 4 Hz
    c.send(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_ALL, 4, 1))
    c.collect(0.5)
    assert rate_hz(c.collect(2.5, ["LOCAL_POSITION_NED"])) == pytest.approx(4.0, rel=0.25)
    assert rate_hz(c.collect(2.5, ["ATTITUDE"])) == pytest.approx(4.0, rel=0.25)


def test_arducopter_streams_nothing_unasked_then_what_is_asked_for():
    """SRn_* = 0, ArduCopter's default: only the heartbeat of what the daemon uses comes unasked;
    EXTENDED_SYS_STATE only through SET_MESSAGE_INTERVAL (in no stream group, so no "default"
    rate either); REQUEST_DATA_STREAM EXTRA3 turns on EKF_STATUS_REPORT and nothing else."""
    sim = VirtualSim(autopilot="ardupilot", gcs_streams=False)
    c = sim.client
    used = {"LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "EKF_STATUS_REPORT"}
    types = {msg.get_type() for _t, msg in c.collect(2.0)}
    assert "HEARTBEAT" in types
    assert types.isdisjoint(used | {"GLOBAL_POSITION_INT", "SYS_STATUS", "GPS_RAW_INT"})
    ess = m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
    assert c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, ess, 0).result == m.MAV_RESULT_FAILED
    assert c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, ess, 200000).result == ACCEPTED
    c.send(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_EXTRA3, 2, 1))
    c.collect(0.3)
    got = c.collect(3.0)
    by_type: dict[str, list] = {}
    for t, msg in got:
        by_type.setdefault(msg.get_type(), []).append((t, msg))
    assert rate_hz(by_type["EXTENDED_SYS_STATE"]) == pytest.approx(5.0, rel=0.25)
    assert rate_hz(by_type["EKF_STATUS_REPORT"]) == pytest.approx(2.0, rel=0.35)
    assert by_type["EXTENDED_SYS_STATE"][-1][1].landed_state == m.MAV_LANDED_STATE_ON_GROUND
    assert set(by_type).isdisjoint({"LOCAL_POSITION_NED", "ATTITUDE"})


def test_px4_indoors_refuses_arming_in_hold_and_takes_offboard_first():
    sim = VirtualSim({"sim": {"gps": False}}, autopilot="px4")
    c = sim.client
    assert c.arm().result == m.MAV_RESULT_TEMPORARILY_REJECTED  # Commander::arm: canArm(Hold) fails
    status = c.latest("SYS_STATUS", 0.8)
    assert not status.onboard_control_sensors_health & m.MAV_SYS_STATUS_SENSOR_GPS
    assert c.collect(0.5, ["GLOBAL_POSITION_INT"]) == []
    c.stream_setpoints(0.3)  # zero velocity: the offboard signal
    assert c.set_mode_px4(6).result == ACCEPTED  # while disarmed
    c.setpoint()
    assert c.arm().result == ACCEPTED
    c.stream_setpoints(0.3)
    c.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0))
    hb = c.wait_for("HEARTBEAT", lambda h: h.get_srcComponent() == 1, 1.0)
    assert hb.custom_mode == PX4_OFFBOARD
    assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED


def test_px4_estimator_reset_jumps_the_estimate_not_the_vehicle():
    cfg = hover_config(z_m=2.0, auto_disarm_s=0.0, estimator_events=[[2.5, "reset", 3.0, -1.0, 0.0]],
                ekf_noise_pos_m=0.0)
    sim = VirtualSim(cfg, autopilot="px4")
    c = sim.client
    assert c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ODOMETRY, 50000).result == ACCEPTED
    odo0 = c.wait_for("ODOMETRY", timeout_s=1.0)
    assert odo0.reset_counter == 0
    odo1 = c.wait_for("ODOMETRY", lambda o: o.reset_counter == 1, 4.0)
    lpn = c.wait_for("LOCAL_POSITION_NED", timeout_s=1.0)
    assert (odo1.x - odo0.x, odo1.y - odo0.y) == pytest.approx((3.0, -1.0), abs=0.05)
    assert (lpn.x, lpn.y) == pytest.approx((odo1.x, odo1.y), abs=0.05)
    c.collect(1.0)
    sim.stop()
    rows = truth_rows(sim)
    xs = [float(r["x_m"]) for r in rows]
    ys = [float(r["y_m"]) for r in rows]
    assert max(xs) - min(xs) < 0.02  # the vehicle held still through the reset
    assert max(ys) - min(ys) < 0.02


def test_reboot_restarts_boot_time_sequence_and_stream_rates():
    sim = VirtualSim({"sim": {"reboot_at_s": 2.5, "reboot_duration_s": 1.0}}, autopilot="px4")
    c = sim.client
    ack = c.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 10000)  # 100 Hz
    assert ack.result == ACCEPTED
    before = c.wait_for("ATTITUDE", lambda a: a.time_boot_ms > 2000, 3.0)
    gap_start = c.vs.t
    hb = c.wait_for("HEARTBEAT", lambda h: h.get_srcComponent() == 1 and h.get_seq() < 5, 6.0)
    assert c.vs.t - gap_start > 0.5  # silent while rebooting
    att = c.wait_for("ATTITUDE", timeout_s=1.0)
    assert att.time_boot_ms < before.time_boot_ms  # time_boot_ms started again
    assert hb.custom_mode == 4 << 16 | 3 << 24  # back in Hold, disarmed
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert rate_hz(c.collect(1.5, ["ATTITUDE"])) == pytest.approx(50.0, rel=0.2)  # default, not 100


def test_hidden_truth_vehicle_flies_its_own_gains():
    # the identification flight's vehicle: K, τ per axis and a 40 ms link delay (20 + 20)
    # on the plain first-order model: PX4's velocity integral (on by default) would bring the ground
    # velocity to the setpoint in steady state, hiding K (tests/unit/test_sim_px4_velocity.py)
    cfg = hover_config(z_m=2.0, auto_disarm_s=0.0, uplink_delay_s=0.02, downlink_delay_s=0.02,
                       ekf_noise_pos_m=0.0, px4_vel_i_xy=0.0, px4_vel_i_z=0.0)
    cfg["truth"] |= {"gain": [1.25, 0.8, 1.4, 0.9], "tau_s": [0.65, 0.4, 0.3, 0.25]}
    sim = VirtualSim(cfg, autopilot="px4")
    c = sim.client
    c.stream_setpoints(0.3, 0.0, 0.0, 0.0, 0.0, frame=1)
    assert c.set_mode_px4(6).result == ACCEPTED
    c.stream_setpoints(4.0, 1.0, 1.0, 0.0, 0.0, frame=1)  # 1 m/s north and east: > 6 τ
    lpn = c.latest("LOCAL_POSITION_NED", 0.1)
    # facing east (ψ = 0): north is body y (K_y = 0.8), east is body x (K_x = 1.25)
    assert (lpn.vx, lpn.vy) == pytest.approx((0.8, 1.25), abs=0.03)


def test_ardupilot_indoors_sends_local_position_only_after_set_gps_global_origin():
    sim = VirtualSim({"sim": {"gps": False}}, autopilot="ardupilot")
    c = sim.client
    assert c.collect(0.6, ["LOCAL_POSITION_NED"]) == []
    assert c.set_mode_ardupilot(4).result == m.MAV_RESULT_FAILED  # GUIDED: no position estimate
    c.send(m.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000))
    c.wait_for("LOCAL_POSITION_NED", timeout_s=1.0)
    assert c.set_mode_ardupilot(4).result == ACCEPTED
