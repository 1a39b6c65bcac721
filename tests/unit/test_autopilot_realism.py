"""The simulator's realism (issue 8), pure parts, no sockets: estimator origin, resets, glitches
and correlated error; link delay/jitter/loss; TIMESYNC; ArduPilot REQUEST_DATA_STREAM; PX4
without GPS and offboard loss; reboots; signing keys; per-axis true gains."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from mavguide.config import Config, ModelParams, SimConfig, TruthConfig
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide.link.signing import enable_signing, key_from_text, signing_timestamp
from mavguide_sim.autopilot import Autopilot
from mavguide_sim.estimator import Estimator, parse_events
from mavguide_sim.link import LinkModel
from mavguide_sim.simulation import Simulation
from mavguide_sim.telemetry import ID, build

GCS = MavlinkCodec(255, 190)
RX = MavlinkCodec(0, 0)


def wire(msg):
    (out,) = RX.feed(GCS.encode(msg))
    return out


def cmd(command: int, *params: float):
    p = [*params, *[0.0] * (7 - len(params))]
    return wire(m.MAVLink_command_long_message(1, 1, command, 0, *p))


def sp(vx=0.0, vy=0.0, vz=0.0, yaw_rate=0.0, *, frame=8, mask=1479):
    return wire(m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, yaw_rate))


def result(out, command: int) -> int:
    (a,) = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK" and o.msg.command == command]
    return int(a.result)


def make(flavour="px4", *, hover_z=None, **sim_kw) -> Simulation:
    cfg = Config()
    x0 = (0.0, 0.0, hover_z or 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, autopilot=flavour, start_on_ground=hover_z is None, **sim_kw),
        truth=dataclasses.replace(cfg.truth, initial_state=x0),
    )
    return Simulation(cfg, now=100.0)


def run(sim: Simulation, until: float, *, stream=None, rate_hz=20.0) -> list:
    t = sim.t0 + sim.sim_time_s
    out = []
    while t < until - 1e-9:
        t = min(t + 1.0 / rate_hz, until)
        if stream is not None:
            out += sim.receive(stream, t)
        out += sim.advance(t)
    return out


def msgs(out, mtype: str) -> list:
    return [o.msg for o in out if o.msg.get_type() == mtype]


# --------------------------------------------------------------------------- (a) origin


def test_default_local_frame_is_not_takeoff_centred():
    sim = make("px4")
    out = run(sim, 101.0)
    lpn = msgs(out, "LOCAL_POSITION_NED")[-1]
    # (north, east) = origin_offset_m, ground at z = ground_z_m (defaults), ~1 cm EKF error
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((4.0, -3.0, 0.6), abs=0.05)
    home = build(ID["HOME_POSITION"], sim.autopilot, 101.0, sim.estimator.local(sim.vehicle.state))
    assert (home.x, home.y, home.z) == pytest.approx((4.0, -3.0, 0.6), abs=0.05)
    assert sim.vehicle.state[2] == 0.0  # the truth sits on its ground plane
    assert sim.autopilot.on_ground()


def test_takeoff_altitude_is_relative_to_home_on_offset_ground():
    sim = make("px4", auto_disarm_s=0.0, ekf_noise_pos_m=0.0)
    ap = sim.autopilot
    assert result(ap.handle(cmd(400, 1), 100.0), 400) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(22, 0, 0, 0, 0, 0, 0, float("nan")), 100.0), 22) == m.MAV_RESULT_ACCEPTED
    out = run(sim, 110.0)  # the takeoff's vertical integral unwound in Hold (test_takeoff_then_land_px4)
    assert ap.mode == "AUTO.LOITER"
    assert sim.vehicle.state[2] == pytest.approx(2.5, abs=0.15)  # MIS_TAKEOFF_ALT above ground
    lpn = msgs(out, "LOCAL_POSITION_NED")[-1]
    assert lpn.z == pytest.approx(0.6 - 2.5, abs=0.15)
    gpi = msgs(out, "GLOBAL_POSITION_INT")[-1]
    assert gpi.relative_alt == pytest.approx(2500, abs=150)


def test_zero_offset_keeps_the_old_frame_bit_for_bit():
    a = make("px4", origin_offset_m=(0.0, 0.0), ground_z_m=0.0, ekf_noise_pos_m=0.0)
    run(a, 100.5)
    assert np.array_equal(a.estimator.local(a.vehicle.state), a.vehicle.state)


# --------------------------------------------------------------------------- (e) estimator


def test_estimator_reset_shifts_counter_and_setpoints_so_the_vehicle_stays():
    ev = ((1.0, "reset", 3.0, 0.0, 0.0),)
    sim = make("px4", hover_z=2.0, estimator_events=ev, ekf_noise_pos_m=0.0)
    sim.autopilot.streams[ID["ODOMETRY"]].interval_s = 0.1
    before = run(sim, 100.9)
    p0 = sim.vehicle.state[0:3].copy()
    out = run(sim, 103.0)
    assert np.linalg.norm(sim.vehicle.state[0:3] - p0) < 0.02  # the vehicle did not move
    lpn0 = msgs(before, "LOCAL_POSITION_NED")[-1]
    lpn1 = msgs(out, "LOCAL_POSITION_NED")[-1]
    assert lpn1.x - lpn0.x == pytest.approx(3.0, abs=0.02)  # the estimate jumped 3 m north
    odo = msgs(out, "ODOMETRY")
    assert msgs(before, "ODOMETRY")[-1].reset_counter == 0
    assert odo[-1].reset_counter == 1
    assert odo[-1].x == pytest.approx(lpn1.x, abs=0.01)


def test_glitch_is_unflagged_moves_the_vehicle_and_marks_the_estimate_bad():
    ev = ((1.0, "glitch", 0.0, 2.0, 0.0),)
    sim = make("px4", hover_z=2.0, estimator_events=ev, glitch_duration_s=3.0, ekf_noise_pos_m=0.0)
    run(sim, 100.9)
    p0 = sim.vehicle.state[0:3].copy()
    out = run(sim, 103.9)
    # Hold keeps the *estimate* in place: the truth goes 2 m west (−Δ east)
    assert sim.vehicle.state[0] - p0[0] == pytest.approx(-2.0, abs=0.2)
    est = msgs(out, "ESTIMATOR_STATUS")
    assert est
    assert est[-1].flags & m.ESTIMATOR_GPS_GLITCH
    assert not est[-1].flags & m.ESTIMATOR_POS_HORIZ_ABS
    assert sim.estimator.reset_counter == 0
    out = run(sim, 105.0)  # the glitch ends: the estimate snaps back, healthy again
    assert not msgs(out, "ESTIMATOR_STATUS")[-1].flags & m.ESTIMATOR_GPS_GLITCH


def test_truth_log_rows_carry_the_estimate_error_glitch_plus_correlated_error():
    # truth.csv's est_err_* columns: the estimate minus the truth beyond the origin offset (what
    # benchmarks/identify_done_when.py separates from the tracking error)
    ev = ((0.5, "glitch", 0.0, 2.0, 0.0),)  # 2 m east, unflagged
    sim = make("px4", hover_z=2.0, estimator_events=ev, glitch_duration_s=3.0, ekf_noise_pos_m=0.05)
    rows = []
    sim.on_row = rows.append
    run(sim, 101.0)
    est = sim.estimator
    local = est.local(sim.vehicle.state)
    assert np.allclose(rows[-1].est_error_enu_m, local[0:3] - sim.vehicle.state[0:3] - est.offset_enu_m)
    assert rows[-1].est_error_enu_m[0] == pytest.approx(2.0, abs=0.25)  # the glitch, east = +x ENU
    assert rows[0].est_error_enu_m[0] == pytest.approx(0.0, abs=0.25)  # before it: the 5 cm error only
    assert rows[-1].values()[-3:] == [float(v) for v in rows[-1].est_error_enu_m]
    assert len(rows[-1].values()) == len(rows[-1].HEADER)


def test_ardupilot_reports_ekf_status():
    # SRn_EXTRA3 = 2 on this link (0, ArduCopter's default, would send none)
    sim = make("ardupilot", estimator_events=((0.5, "glitch", 1.0, 0.0, 0.0),),
               sr_rates_hz=(0.0, 0.0, 0.0, 2.0))
    out = run(sim, 101.0)
    rep = [o.msg for o in out if o.msg.get_msgId() == ID["EKF_STATUS_REPORT"]]
    assert rep
    assert rep[-1].flags & 32768  # EKF_GPS_GLITCHING
    assert rep[-1].pos_horiz_variance > 1.0


def test_correlated_error_has_its_sigma_and_correlation_time():
    cfg = SimConfig(ekf_noise_pos_m=0.05, ekf_noise_tau_s=0.5)
    est = Estimator(cfg, np.zeros(3), seed=3)
    dt, xs = 0.01, []
    for k in range(1, 40001):
        est.update(k * dt)
        xs.append(est.local(np.zeros(8))[0] - est.offset_enu_m[0])
    e = np.array(xs)
    assert e.std() == pytest.approx(0.05, rel=0.15)
    lag = int(0.5 / dt)  # one τ: autocorrelation e^-1
    rho = float(np.corrcoef(e[:-lag], e[lag:])[0, 1])
    assert rho == pytest.approx(math.exp(-1.0), abs=0.1)


def test_estimator_events_validate_kind():
    with pytest.raises(ValueError, match="kind 'jump'"):
        parse_events(SimConfig(estimator_events=((1.0, "jump", 0.0, 0.0, 0.0),)))


# --------------------------------------------------------------------------- (b) link, TIMESYNC


def test_link_delay_jitter_order_and_loss():
    link = LinkModel(0.04, 0.01, 0.2, np.random.default_rng(1))
    times = [link.schedule(k * 0.001) for k in range(5000)]
    kept = [t for t in times if t is not None]
    assert link.lost == 5000 - len(kept)
    assert link.lost / 5000 == pytest.approx(0.2, abs=0.03)
    assert all(b > a for a, b in itertools.pairwise(kept))  # in order, never at the same instant
    delays = [t - k * 0.001 for k, t in enumerate(times) if t is not None]
    assert min(delays) >= 0.04
    assert max(delays) <= 0.05 + 1e-3
    assert LinkModel(0.0, 0.0, 0.0, np.random.default_rng(0)).immediate


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_timesync_answers_with_time_since_boot(flavour):
    ap = Autopilot(SimConfig(autopilot=flavour), system_id=1, state0=np.zeros(8), now=50.0)
    (o,) = ap.handle(wire(m.MAVLink_timesync_message(0, 123456789)), 52.25)
    assert o.to == "reply"
    assert (o.msg.tc1, o.msg.ts1) == (2_250_000_000, 123456789)  # ns since boot, µs resolution
    assert ap.handle(wire(m.MAVLink_timesync_message(5, 1)), 52.3) == []  # a response: ignored


@pytest.mark.parametrize(("flavour", "hz"), [("px4", 10.0), ("ardupilot", 0.1)])
def test_vehicle_sends_its_own_timesync_requests_and_times_the_answers(flavour, hz):
    """PX4 streams TIMESYNC requests at 10 Hz on an onboard link, ArduPilot every 10 s: tc1 = 0,
    ts1 = its boot time (ns); an answer echoing one gives the round trip, anything else is ignored."""
    ap = Autopilot(SimConfig(autopilot=flavour), system_id=1, state0=np.zeros(8), now=50.0)
    assert ap.schedule.streams[ID["TIMESYNC"]].interval_s == pytest.approx(1.0 / hz)
    req = build(ID["TIMESYNC"], ap, 51.5, np.zeros(8))
    assert (req.tc1, req.ts1) == (0, 1_500_000_000)
    assert ap.handle(wire(m.MAVLink_timesync_message(7_000_000, req.ts1)), 51.54) == []  # the answer
    assert ap.counters["timesync_answers"] == 1
    assert ap.timesync_rtt_s == [pytest.approx(0.04)]
    ap.handle(wire(m.MAVLink_timesync_message(7_000_000, 9_000_000_000)), 51.6)  # echo from the future
    assert ap.counters["timesync_answers_ignored"] == 1
    off = Autopilot(SimConfig(autopilot=flavour, timesync_rate_hz=0.0), system_id=1, state0=np.zeros(8),
                    now=0.0)
    assert off.schedule.streams[ID["TIMESYNC"]].interval_s == 0.0


# --------------------------------------------------------------------------- (c) ArduPilot


def test_ardupilot_request_data_stream_overrides_set_message_interval():
    ap = Autopilot(SimConfig(autopilot="ardupilot"), system_id=1, state0=np.zeros(8), now=0.0)
    lpn, att = ap.streams[ID["LOCAL_POSITION_NED"]], ap.streams[ID["ATTITUDE"]]
    assert result(ap.handle(cmd(511, ID["LOCAL_POSITION_NED"], 20000), 0.1), 511) == m.MAV_RESULT_ACCEPTED
    assert lpn.interval_s == pytest.approx(0.02)
    # MAVProxy on connect: REQUEST_DATA_STREAM(ALL, 4 Hz, start)
    ap.handle(wire(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_ALL, 4, 1)), 0.2)
    assert lpn.interval_s == pytest.approx(0.25)
    assert att.interval_s == pytest.approx(0.25)
    ap.handle(wire(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_EXTRA1, 0, 0)), 0.3)
    assert att.interval_s == 0.0  # stopped
    assert lpn.interval_s == pytest.approx(0.25)
    ap.handle(wire(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_POSITION, 10, 2)), 0.4)
    assert lpn.interval_s == pytest.approx(0.25)  # start_stop 2: ignored


def test_arducopter_streams_only_its_heartbeat_until_asked():
    """ArduCopter's SRn_* are 0 by default (GCS_MAVLink_Parameters.cpp): nothing of the stream
    groups goes out unasked; EXTENDED_SYS_STATE is in no group."""
    sim = make("ardupilot")
    types = {o.msg.get_type() for o in run(sim, 103.0)}
    assert "HEARTBEAT" in types
    assert types.isdisjoint({"LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS",
                             "GPS_RAW_INT", "EKF_STATUS_REPORT", "EXTENDED_SYS_STATE"})
    px4 = {o.msg.get_type() for o in run(make("px4"), 103.0)}  # PX4 streams its defaults
    assert {"LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "ESTIMATOR_STATUS"} <= px4


def _rate(out: list, mtype: str, seconds: float) -> float:
    return len(msgs(out, mtype)) / seconds


def test_arducopter_srn_rates_stream_their_groups_and_set_message_interval_the_rest():
    sim = make("ardupilot", sr_rates_hz=(2.0, 10.0, 20.0, 1.0))
    ap = sim.autopilot
    out = run(sim, 102.0, rate_hz=100.0)
    assert _rate(out, "SYS_STATUS", 2.0) == pytest.approx(2.0, abs=0.5)         # SRn_EXT_STAT
    assert _rate(out, "GPS_RAW_INT", 2.0) == pytest.approx(2.0, abs=0.5)
    assert _rate(out, "LOCAL_POSITION_NED", 2.0) == pytest.approx(10.0, abs=1.0)  # SRn_POSITION
    assert _rate(out, "GLOBAL_POSITION_INT", 2.0) == pytest.approx(10.0, abs=1.0)
    assert _rate(out, "ATTITUDE", 2.0) == pytest.approx(20.0, abs=1.0)            # SRn_EXTRA1
    assert _rate(out, "EKF_STATUS_REPORT", 2.0) == pytest.approx(1.0, abs=0.5)    # SRn_EXTRA3
    assert msgs(out, "EXTENDED_SYS_STATE") == []
    ess = ID["EXTENDED_SYS_STATE"]
    # interval 0 ("default") for a message in no stream group: no default to go back to
    assert result(ap.handle(cmd(511, ess, 0), 102.0), 511) == m.MAV_RESULT_FAILED
    assert result(ap.handle(cmd(511, ess, 2e5), 102.0), 511) == m.MAV_RESULT_ACCEPTED
    out = run(sim, 104.0, rate_hz=100.0)
    assert _rate(out, "EXTENDED_SYS_STATE", 2.0) == pytest.approx(5.0, abs=1.0)
    # interval 0 for a group's message: its group's SRn rate; REQUEST_DATA_STREAM sets that rate
    lpn = ID["LOCAL_POSITION_NED"]
    assert result(ap.handle(cmd(511, lpn, 20000), 104.0), 511) == m.MAV_RESULT_ACCEPTED
    assert ap.streams[lpn].interval_s == pytest.approx(0.02)
    assert result(ap.handle(cmd(511, lpn, 0), 104.0), 511) == m.MAV_RESULT_ACCEPTED
    assert ap.streams[lpn].interval_s == pytest.approx(0.1)
    ap.handle(wire(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_POSITION, 4, 1)), 104.0)
    assert result(ap.handle(cmd(511, lpn, 20000), 104.0), 511) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(511, lpn, 0), 104.0), 511) == m.MAV_RESULT_ACCEPTED
    assert ap.streams[lpn].interval_s == pytest.approx(0.25)


def test_px4_ignores_request_data_stream():
    ap = Autopilot(SimConfig(), system_id=1, state0=np.zeros(8), now=0.0)
    before = ap.streams[ID["LOCAL_POSITION_NED"]].interval_s
    ap.handle(wire(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_ALL, 2, 1)), 0.2)
    assert ap.streams[ID["LOCAL_POSITION_NED"]].interval_s == before


def test_ardupilot_guided_hovers_forever_after_guid_timeout_and_ignores_velocity_on_the_ground():
    # the first-order plant; the shaped one brakes and holds the shaped path's end point, which it
    # settles on over a few seconds (test_guided_shaping.py)
    sim = make("ardupilot", ekf_noise_pos_m=0.0, auto_disarm_s=0.0, guided_shaping=False)
    ap = sim.autopilot
    # the landed state streams only when asked for (in no stream group)
    assert result(ap.handle(cmd(511, ID["EXTENDED_SYS_STATE"], 2e5), 100.0), 511) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(176, 1, 4), 100.0), 176) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(400, 1), 100.0), 400) == m.MAV_RESULT_ACCEPTED
    run(sim, 102.0, stream=sp(1.0, 0.0, -1.0))  # climb + forward, but landed: ignored
    assert np.allclose(sim.vehicle.state[0:3], 0.0)
    out = run(sim, 103.0)
    assert msgs(out, "EXTENDED_SYS_STATE")[-1].landed_state == m.MAV_LANDED_STATE_ON_GROUND
    assert result(ap.handle(cmd(22, 0, 0, 0, 0, 0, 0, 2.0), 103.0), 22) == m.MAV_RESULT_ACCEPTED
    out = run(sim, 106.0)
    assert msgs(out, "EXTENDED_SYS_STATE")[-1].landed_state == m.MAV_LANDED_STATE_IN_AIR
    run(sim, 107.0, stream=sp(1.0))
    run(sim, 115.0)  # no setpoint: GUID_TIMEOUT (3 s) -> velocity target zero, the motion decays
    p = sim.vehicle.state[0:3].copy()
    run(sim, 125.0)  # ... and it hovers there in GUIDED, armed: no failsafe of its own
    assert ap.mode == "GUIDED"
    assert ap.armed
    assert float(np.linalg.norm(sim.vehicle.state[0:3] - p)) < 0.02
    assert float(np.linalg.norm(sim.vehicle.state[4:7])) < 0.01


# --------------------------------------------------------------------------- (d) PX4


def test_px4_without_gps_refuses_hold_and_arming_in_it_but_offboard_first_works():
    sim = make("px4", gps=False)
    ap = sim.autopilot
    out = ap.handle(cmd(400, 1), 100.0)
    # Commander::arm: canArm(Hold) fails (no global position, modeCheck.cpp); PX4 says only this
    assert result(out, 400) == m.MAV_RESULT_TEMPORARILY_REJECTED
    # 51 characters: two STATUSTEXT chunks of one id (PX4 streams/STATUSTEXT.hpp)
    texts = msgs(out, "STATUSTEXT")
    assert [(t.id, t.chunk_seq) for t in texts] == [(texts[0].id, 0), (texts[0].id, 1)]
    assert "".join(t.text for t in texts) == "Arming denied: Resolve system health failures first"
    assert not ap.armed
    # the documented order: stream, OFFBOARD while disarmed (UserModeIntention), then arm
    run(sim, 100.5, stream=sp())
    assert result(ap.handle(cmd(176, 1, 6), 100.5), 176) == m.MAV_RESULT_ACCEPTED
    assert not ap.armed
    assert result(ap.handle(cmd(400, 1), 100.5), 400) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(176, 1, 4, 3), 100.6), 176) == m.MAV_RESULT_TEMPORARILY_REJECTED  # Hold
    out = run(sim, 101.5)
    assert msgs(out, "GLOBAL_POSITION_INT") == []
    assert all(g.fix_type == m.GPS_FIX_TYPE_NO_FIX for g in msgs(out, "GPS_RAW_INT"))


@pytest.mark.parametrize(("action", "rc", "mode"), [
    ("position", True, "POSCTL"), ("hold", False, "AUTO.LOITER"), ("land", False, "AUTO.LAND"),
    ("position", False, "AUTO.RTL"),  # no RC: Position becomes NAV_RCL_ACT (Return)
])
def test_px4_offboard_loss_action(action, rc, mode):
    sim = make("px4", hover_z=2.0, offboard_loss_action=action, rc_link=rc)
    run(sim, 100.5, stream=sp())
    assert result(sim.autopilot.handle(cmd(176, 1, 6), 100.5), 176) == m.MAV_RESULT_ACCEPTED
    run(sim, 101.0, stream=sp())
    run(sim, 101.9)
    assert sim.autopilot.mode == "OFFBOARD"
    out = run(sim, 102.2)  # COM_OF_LOSS_T = 1 s after the last setpoint
    assert sim.autopilot.mode == mode
    assert "Failsafe activated" in [t.text for t in msgs(out, "STATUSTEXT")]


# --------------------------------------------------------------------------- (f) reboot


def test_reboot_restarts_time_modes_and_streams_and_moves_the_origin():
    sim = make("px4", reboot_at_s=2.0, reboot_duration_s=1.5, ekf_noise_pos_m=0.0, auto_disarm_s=0.0)
    ap0 = sim.autopilot
    assert result(ap0.handle(cmd(511, ID["ATTITUDE"], 5000), 100.0), 511) == m.MAV_RESULT_ACCEPTED
    out = run(sim, 102.0)
    assert msgs(out, "ATTITUDE")[-1].time_boot_ms > 1900
    out = run(sim, 103.4)  # rebooting from 102.0 to 103.5: silent, commands ignored
    assert out == []
    assert sim.rebooting
    assert sim.receive(cmd(400, 1), 103.0) == []
    out = run(sim, 104.5)
    assert sim.boot_count == 2
    assert sim.autopilot is not ap0
    att = msgs(out, "ATTITUDE")
    assert att[0].time_boot_ms < 100  # time_boot_ms restarted
    assert len(att) < 70  # back at the default 50 Hz, not the 200 Hz asked before
    assert sim.autopilot.mode == "AUTO.LOITER"
    assert not sim.autopilot.armed


def test_arducopter_reboot_banner_and_what_survives_it():
    """ArduCopter after a reboot: "ArduPilot Ready" (AP_Vehicle::setup); a REQUEST_DATA_STREAM rate
    was saved to its SRn_* parameter (set_and_save_ifchanged) and streams again, a
    SET_MESSAGE_INTERVAL rate lived in RAM and is gone."""
    sim = make("ardupilot", reboot_at_s=2.0, reboot_duration_s=1.5, ekf_noise_pos_m=0.0, auto_disarm_s=0.0)
    ap0 = sim.autopilot
    pos = m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_POSITION, 10, 1)
    sim.receive(pos, 100.0)
    assert result(ap0.handle(cmd(511, ID["ATTITUDE"], 20000), 100.0), 511) == m.MAV_RESULT_ACCEPTED
    out = run(sim, 102.0, rate_hz=100.0)
    assert [t.text for t in msgs(out, "STATUSTEXT")] == ["ArduPilot Ready"]  # the first boot's, once
    assert len(msgs(out, "ATTITUDE")) > 90
    assert len(msgs(out, "LOCAL_POSITION_NED")) > 10
    out = run(sim, 105.5, rate_hz=100.0)  # booted at 103.5: two seconds of the new boot
    assert sim.boot_count == 2
    assert [t.text for t in msgs(out, "STATUSTEXT")] == ["ArduPilot Ready"]
    assert msgs(out, "ATTITUDE") == []  # SET_MESSAGE_INTERVAL: not kept
    lpn = msgs(out, "LOCAL_POSITION_NED")
    assert 15 <= len(lpn) <= 25  # SRn_POSITION = 10 Hz: kept
    assert lpn[0].time_boot_ms < 200
    assert sim.autopilot.mode == "STABILIZE"
    assert not sim.autopilot.armed


def test_arducopter_home_position_only_when_home_is_set():
    """ArduPilot's HOME_POSITION is in no stream group: AP_AHRS::set_home sends it (and
    GPS_GLOBAL_ORIGIN) when home is set (at boot with GPS, once SET_GPS_GLOBAL_ORIGIN gives the
    EKF an origin indoors, at arming: AP_Arming_Copter::arm moves home there), or on request."""
    sim = make("ardupilot", ekf_noise_pos_m=0.0, auto_disarm_s=0.0)
    out = run(sim, 104.0)
    assert len(msgs(out, "HOME_POSITION")) == 1  # at boot, then nothing for 4 s
    assert len(msgs(out, "GPS_GLOBAL_ORIGIN")) == 1
    out = sim.receive(cmd(176, 1, 4), 104.0)  # GUIDED
    out += sim.receive(cmd(400, 1), 104.1) + run(sim, 106.0)
    assert sim.autopilot.armed
    assert len(msgs(out, "HOME_POSITION")) == 1  # the arming set it again
    indoors = make("ardupilot", gps=False, ekf_noise_pos_m=0.0)
    out = run(indoors, 103.0)
    assert msgs(out, "HOME_POSITION") == []
    origin = m.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000)
    out = indoors.receive(origin, 103.0) + run(indoors, 104.0)
    assert len(msgs(out, "HOME_POSITION")) == 1


def test_reboot_in_the_air_stops_the_motors():
    sim = make("px4", hover_z=3.0, reboot_at_s=1.0, reboot_duration_s=5.0)
    run(sim, 102.5)
    assert sim.vehicle.state[2] == 0.0  # it fell
    run(sim, 107.0)
    assert not sim.autopilot.armed


# --------------------------------------------------------------------------- (g) signing, (h) truth


def test_signing_key_file_formats_and_refusal_counts():
    assert key_from_text("00" * 32) == bytes(32)
    assert len(key_from_text("a passphrase")) == 32
    with pytest.raises(ValueError, match="empty"):
        key_from_text(" \n")
    assert signing_timestamp(1_420_070_400 + 1.0) == 100_000
    key = key_from_text("k")
    tx, rx, plain = MavlinkCodec(1, 1), MavlinkCodec(2, 1), MavlinkCodec(3, 1)
    enable_signing(tx.mav, key, unix_time_s=1.8e9)
    enable_signing(rx.mav, key, unix_time_s=1.8e9)
    hb = m.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    assert [x.get_type() for x in rx.feed(tx.encode(hb))] == ["HEARTBEAT"]
    assert rx.feed(plain.encode(hb)) == []  # unsigned: refused
    wrong = MavlinkCodec(4, 1)
    enable_signing(wrong.mav, key_from_text("other"), unix_time_s=1.8e9)
    assert rx.feed(wrong.encode(hb)) == []  # wrongly signed: refused
    radio = m.MAVLink_radio_status_message(100, 90, 50, 10, 5, 0, 0)
    assert [x.get_type() for x in rx.feed(plain.encode(radio))] == ["RADIO_STATUS"]  # SiK radios
    assert (rx.mav.signing.reject_count, rx.mav.signing.badsig_count) == (2, 1)


def test_truth_gain_per_axis_overrides_the_factor():
    model = ModelParams()
    t = TruthConfig(gain=(1.25, 0.8, 1.4, 0.9), tau_s=(0.65, 0.4, 0.3, 0.25))
    p = t.params(model)
    assert p.gain == (1.25, 0.8, 1.4, 0.9)
    assert p.tau_s == (0.65, 0.4, 0.3, 0.25)
    assert TruthConfig().params(model).gain == model.scaled_gain(1.3).gain


def test_ardupilot_without_gps_has_no_local_position_until_an_origin_is_set():
    sim = make("ardupilot", gps=False, sr_rates_hz=(0.0, 10.0, 10.0, 0.0))  # SRn_POSITION, SRn_EXTRA1
    ap = sim.autopilot
    out = run(sim, 101.0)
    assert msgs(out, "LOCAL_POSITION_NED") == []
    assert msgs(out, "ATTITUDE")
    assert result(ap.handle(cmd(176, 1, 4), 101.0), 176) == m.MAV_RESULT_FAILED  # GUIDED needs position
    assert result(ap.handle(cmd(400, 1), 101.0), 400) == m.MAV_RESULT_ACCEPTED  # STABILIZE: fine
    assert result(ap.handle(cmd(400, 0), 101.0), 400) == m.MAV_RESULT_ACCEPTED
    origin = wire(m.MAVLink_set_gps_global_origin_message(1, 473977420, 85455940, 488000))
    texts = msgs(ap.handle(origin, 101.0), "STATUSTEXT")
    assert any("origin set" in t.text for t in texts)
    out = run(sim, 101.5)
    assert msgs(out, "LOCAL_POSITION_NED")
    assert result(ap.handle(cmd(176, 1, 4), 101.5), 176) == m.MAV_RESULT_ACCEPTED


def test_odometry_pose_local_ned_velocity_body_frd():
    # facing north-east-ish (ψ_ENU = 0.7), forward 1, left 0.5, up 0.2 m/s
    x = np.array([1.0, 2.0, 3.0, 0.7, 1.0, 0.5, 0.2, 0.1])
    ap = Autopilot(SimConfig(), system_id=1, state0=x, now=0.0)
    o = build(ID["ODOMETRY"], ap, 1.0, x)
    assert (o.frame_id, o.child_frame_id) == (m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD)
    assert (o.x, o.y, o.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (o.vx, o.vy, o.vz) == pytest.approx((1.0, -0.5, -0.2))
    yaw_ned = math.pi / 2 - 0.7
    assert o.q == pytest.approx([math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2)])
    assert o.yawspeed == pytest.approx(-0.1)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_heading_reset_jumps_the_reported_yaw_not_the_vehicle(flavour):
    """``sim.yaw_resets``: the EKF's heading starts 30° west of the truth (a ground magnetic
    anomaly) and its in-flight re-alignment at t = 2 s jumps it 30° east onto the truth (PX4
    ``Ekf::magReset`` -> ``resetQuatStateYaw``, counted in ODOMETRY.reset_counter; ArduPilot EKF3
    ``controlMagYawReset``, said in a STATUSTEXT).  The vehicle does not turn, and a BODY_NED
    forward command flies along the heading the autopilot believes (its velocity loop closes on
    the GPS-aided NED velocity): bearing 60° before the reset, 90° (east, the true nose) after."""
    sim = make(flavour, hover_z=2.0, yaw_resets=((2.0, 30.0),), ekf_noise_pos_m=0.0)
    fwd = sp(vx=0.5)
    run(sim, 100.5, stream=fwd)  # PX4: the setpoint stream before OFFBOARD
    if flavour == "px4":
        sim.autopilot.streams[ID["ODOMETRY"]].interval_s = 0.1
        assert result(sim.receive(cmd(176, 1, 6), 100.5), 176) == m.MAV_RESULT_ACCEPTED  # OFFBOARD
    else:
        for name in ("ATTITUDE", "LOCAL_POSITION_NED"):  # ArduCopter streams nothing unasked
            sim.autopilot.streams[ID[name]].interval_s = 0.05
        assert result(sim.receive(cmd(176, 1, 4), 100.5), 176) == m.MAV_RESULT_ACCEPTED  # GUIDED
    before = run(sim, 101.9, stream=fwd)
    psi0 = float(sim.vehicle.state[3])
    mid = run(sim, 101.99, stream=fwd)
    out = run(sim, 103.5, stream=fwd)
    assert float(sim.vehicle.state[3]) == pytest.approx(psi0, abs=1e-6)  # the true heading did not move
    yaw = [math.degrees(a.yaw) for a in msgs(before + mid, "ATTITUDE")]
    assert yaw[-1] == pytest.approx(60.0, abs=0.5)  # NED: the truth is 90° (ψ_ENU = 0), the EKF 30° off
    after = [math.degrees(a.yaw) for a in msgs(out, "ATTITUDE")]
    assert after[-1] == pytest.approx(90.0, abs=0.5)  # one step of 30° onto the truth
    steps = np.diff(np.array(yaw[-1:] + after))
    assert np.count_nonzero(np.abs(steps) > 1.0) == 1
    # flown along the believed heading: 60° before the reset, 90° after
    lpn = msgs(before, "LOCAL_POSITION_NED")
    v_before = np.array([lpn[-1].vx, lpn[-1].vy])
    v_after = np.array([msgs(out, "LOCAL_POSITION_NED")[-1].vx, msgs(out, "LOCAL_POSITION_NED")[-1].vy])
    assert math.degrees(math.atan2(v_before[1], v_before[0])) == pytest.approx(60.0, abs=3.0)
    assert math.degrees(math.atan2(v_after[1], v_after[0])) == pytest.approx(90.0, abs=3.0)
    if flavour == "px4":
        assert msgs(before, "ODOMETRY")[-1].reset_counter == 0
        assert msgs(out, "ODOMETRY")[-1].reset_counter == 1
    else:
        texts = [t.text for t in msgs(mid + out, "STATUSTEXT")]
        assert "EKF3 IMU0 in-flight yaw alignment complete" in texts
