"""The simulated PX4 against PX4's source (issue 18 items 2, 4, 5, 8), pure, on the simulation's
own clock: modes while disarmed and the arming refusal (UserModeIntention::change,
Commander::arm), the offboard-loss chain and its return (Failsafe::checkModeFallback,
FailsafeBase::getSelectedAction), the takeoff in OFFBOARD (TakeoffHandling, spool-up, ramp,
tilt limit), auto-disarm after landing in any mode (Commander::handleAutoDisarm), and BODY_NED
by firmware version (PR #17958)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavguide.config import Config
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide_sim.px4 import TakeoffState, offboard_loss_mode
from mavguide_sim.simulation import Simulation

GCS = MavlinkCodec(255, 190)
RX = MavlinkCodec(0, 0)
G = 9.80665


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


def texts(out) -> list[str]:
    """STATUSTEXTs, chunks joined by id (PX4 splits texts over 50 characters)."""
    joined: dict[int, str] = {}
    for o in out:
        if o.msg.get_type() == "STATUSTEXT":
            joined[o.msg.id] = joined.get(o.msg.id, "") + o.msg.text
    return list(joined.values())


def make(*, hover_z=None, truth_x0=None, **sim_kw) -> Simulation:
    cfg = Config()
    x0 = truth_x0 or (0.0, 0.0, hover_z or 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    sim_kw.setdefault("ekf_noise_pos_m", 0.0)
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, autopilot="px4", start_on_ground=hover_z is None, **sim_kw),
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


# --------------------------------------------------------------------------- 18.5 modes / arming


def test_px4_accepts_any_mode_while_disarmed_and_refuses_at_arming_with_a_statustext():
    sim = make()
    ap = sim.autopilot
    # UserModeIntention::change: always_allow = !isArmed() -- OFFBOARD without any setpoint
    assert result(ap.handle(cmd(176, 1, 6), 100.0), 176) == m.MAV_RESULT_ACCEPTED
    assert ap.mode == "OFFBOARD"
    assert ap.heartbeat().custom_mode == 6 << 16
    run(sim, 102.0)
    assert ap.mode == "OFFBOARD"  # no failsafe while disarmed (getSelectedAction)
    assert not ap.failsafe
    out = ap.handle(cmd(400, 1), 102.0)
    assert result(out, 400) == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert texts(out) == ["Arming denied: Resolve system health failures first"]
    assert not ap.armed
    # Land prevents arming (mode_req_prevent_arming) though accepted while disarmed
    assert result(ap.handle(cmd(176, 1, 4, 6), 102.1), 176) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(400, 1), 102.1), 400) == m.MAV_RESULT_TEMPORARILY_REJECTED
    # a setpoint stream, OFFBOARD again: arming works
    run(sim, 102.6, stream=sp())
    assert result(ap.handle(cmd(176, 1, 6), 102.6), 176) == m.MAV_RESULT_ACCEPTED
    out = ap.handle(cmd(400, 1), 102.6)
    assert result(out, 400) == m.MAV_RESULT_ACCEPTED
    assert ap.armed


def test_px4_armed_mode_change_needs_the_mode_to_run():
    sim = make(hover_z=2.0)
    ap = sim.autopilot
    assert ap.armed
    out = ap.handle(cmd(176, 1, 6), 100.0)  # armed, no offboard signal: canRun fails
    assert result(out, 176) == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Switching to OFFBOARD is currently not possible" in t for t in texts(out))


# --------------------------------------------------------------------------- 18.4 offboard loss


@pytest.mark.parametrize(("kw", "mode"), [
    ({}, "AUTO.RTL"),  # no RC: Position -> NAV_RCL_ACT Return
    ({"gps": False}, "AUTO.LAND"),  # ... RTL cannot run without a global position -> Land
    ({"rc_link": True}, "POSCTL"),
    ({"rc_link": True, "offboard_loss_action": "altitude"}, "ALTCTL"),
    ({"offboard_loss_action": "stabilized", "rc_loss_action": "land"}, "AUTO.LAND"),
    ({"offboard_loss_action": "hold"}, "AUTO.LOITER"),
    ({"offboard_loss_action": "hold", "gps": False}, "AUTO.LAND"),  # Hold -> RTL -> Land
    ({"offboard_loss_action": "return"}, "AUTO.RTL"),
    ({"rc_loss_action": "disabled"}, None),  # no action: the last setpoint flies on
])
def test_offboard_loss_chain(kw, mode):
    cfg = dataclasses.replace(Config().sim, **kw)
    assert offboard_loss_mode(cfg) == mode


def _offboard_in_the_air(**kw) -> Simulation:
    sim = make(hover_z=2.0, **kw)
    run(sim, 100.5, stream=sp())
    assert result(sim.autopilot.handle(cmd(176, 1, 6), 100.5), 176) == m.MAV_RESULT_ACCEPTED
    run(sim, 101.0, stream=sp(vx=0.5))
    return sim


def test_offboard_loss_falls_back_then_returns_to_offboard_by_itself_when_setpoints_return():
    sim = _offboard_in_the_air()
    ap = sim.autopilot
    run(sim, 101.9)
    assert ap.mode == "OFFBOARD"
    assert ap.heartbeat().system_status == m.MAV_STATE_ACTIVE
    out = run(sim, 102.5)  # COM_OF_LOSS_T (1 s) after the last setpoint
    assert ap.mode == "AUTO.RTL"
    assert ap.failsafe
    assert "Failsafe activated" in texts(out)
    hb = ap.heartbeat()
    assert hb.custom_mode == (4 << 16 | 5 << 24)  # AUTO.RTL
    assert hb.system_status == m.MAV_STATE_CRITICAL  # HEARTBEAT.hpp: armed with vehicle_status.failsafe
    assert ap.user_mode == "OFFBOARD"  # a failsafe never changes the intended mode
    # any setpoint again: the condition clears and PX4 is back in OFFBOARD, nobody asked for it
    run(sim, 102.6, stream=sp())
    assert ap.mode == "OFFBOARD"
    assert not ap.failsafe
    assert ap.heartbeat().system_status == m.MAV_STATE_ACTIVE


def test_offboard_loss_with_rc_flies_position_mode_and_a_mode_switch_ends_the_failsafe():
    sim = _offboard_in_the_air(rc_link=True)
    ap = sim.autopilot
    run(sim, 102.5)
    assert ap.mode == "POSCTL"
    assert ap.failsafe
    assert result(ap.handle(cmd(176, 1, 4, 3), 102.5), 176) == m.MAV_RESULT_ACCEPTED  # the pilot: Hold
    assert ap.mode == "AUTO.LOITER"
    assert not ap.failsafe
    assert ap.user_mode == "AUTO.LOITER"
    run(sim, 103.0, stream=sp())  # setpoints now do not bring OFFBOARD back: not the intended mode
    assert ap.mode == "AUTO.LOITER"


def test_no_failsafe_while_disarmed_and_onDisarm_restores_the_intended_mode():
    sim = make()
    ap = sim.autopilot
    run(sim, 100.5, stream=sp(vz=-1.0))
    assert result(ap.handle(cmd(176, 1, 6), 100.5), 176) == m.MAV_RESULT_ACCEPTED
    assert result(ap.handle(cmd(400, 1), 100.5), 400) == m.MAV_RESULT_ACCEPTED
    run(sim, 106.0, stream=sp(vz=-1.0))  # takes off (spool-up, ramp) and climbs
    assert not ap.on_ground()
    assert result(ap.handle(cmd(21), 106.0), 21) == m.MAV_RESULT_ACCEPTED  # NAV_LAND
    assert ap.mode == "AUTO.LAND"
    run(sim, 120.0)
    # landed and disarmed (COM_DISARM_LAND); the intended mode is back to OFFBOARD (the last one
    # that allows arming), and without setpoints nothing happens while disarmed
    assert not ap.armed
    assert ap.mode == "OFFBOARD"
    assert not ap.failsafe


# --------------------------------------------------------------------------- 18.2 takeoff


def _climb_rows(**kw):
    kw = {"spoolup_time_s": 1.0, "takeoff_ramp_s": 3.0, **kw}  # PX4's COM_SPOOLUP_TIME, MPC_TKO_RAMP_T
    cfg = Config()
    sim_cfg = dataclasses.replace(cfg.sim, autopilot="px4", ekf_noise_pos_m=0.0, **kw)
    cfg = dataclasses.replace(cfg, sim=sim_cfg)
    rows = []
    sim = Simulation(cfg, now=100.0, on_row=rows.append)
    run(sim, 100.5, stream=sp(vz=-1.0))
    assert result(sim.autopilot.handle(cmd(176, 1, 6), 100.5), 176) == m.MAV_RESULT_ACCEPTED
    assert result(sim.autopilot.handle(cmd(400, 1), 100.5), 400) == m.MAV_RESULT_ACCEPTED
    run(sim, 108.0, stream=sp(vx=1.0, vz=-1.0))  # 1 m/s forward and 1 m/s up from the start
    return sim, rows


def test_px4_offboard_takeoff_spools_up_then_ramps_the_climb_rate():
    # the ramp limits the velocity setpoint; the velocity integral (off here) adds to the command
    # on top of it (tests/unit/test_sim_px4_velocity.py)
    sim, rows = _climb_rows(px4_vel_i_xy=0.0, px4_vel_i_z=0.0)
    t = np.array([r.t_s for r in rows])
    z = np.array([r.state[2] for r in rows])
    uz = np.array([r.command[2] for r in rows])
    armed_t = 0.5
    # COM_SPOOLUP_TIME (1 s): no thrust whatever the setpoint says
    assert np.all(uz[(t > armed_t) & (t < armed_t + 0.99)] == 0.0)
    # the ramp: the climb limit starts at -g/MPC_Z_VEL_P_ACC (-2.45 m/s) and reaches 3 m/s after
    # MPC_TKO_RAMP_T (3 s); it passes zero 2.45/5.45 of the way: lift-off ~1.35 s into the ramp
    liftoff = t[np.argmax(z > 1e-3)]
    expected = armed_t + 1.0 + 3.0 * (G / 4.0) / (G / 4.0 + 3.0)
    assert np.all(z[t <= expected] == 0.0)  # not before the limit turns upward ...
    assert expected < liftoff < expected + 0.2  # ... and at once after it (the plant's τ)
    # during the ramp the climb command is the ramp's limit, below the 1 m/s asked for
    ramp = (t > expected + 0.1) & (t < armed_t + 1.0 + 3.0 * 0.62)
    assert np.all(uz[ramp] < 1.0 - 1e-6)
    assert np.all(uz[ramp] > 0.0)
    # after the ramp the setpoint flies as sent
    assert uz[t > armed_t + 4.2] == pytest.approx(1.0)
    assert sim.autopilot._takeoff.state == TakeoffState.FLIGHT


def test_px4_takeoff_tilt_limit_bounds_the_horizontal_acceleration():
    sim, rows = _climb_rows()
    k, tau = sim.plant.gain[0], sim.plant.tau_s[0]
    t = np.array([r.t_s for r in rows])
    acc = np.array([(k * r.command[0] - r.state[4]) / tau for r in rows])
    in_ramp = (t > 2.0) & (t < 4.45)  # lifted off, ramp not over
    a_max = G * math.tan(math.radians(12.0))  # MPC_TILTMAX_LND
    assert np.all(np.abs(acc[in_ramp]) <= a_max + 1e-6)
    assert np.max(np.abs(acc[in_ramp])) == pytest.approx(a_max, rel=0.02)  # it binds
    # without the limit (90°: none) the first forward step accelerates harder
    _, free = _climb_rows(takeoff_tilt_max_deg=89.0)
    acc_free = np.array([(k * r.command[0] - r.state[4]) / tau for r in free])
    assert np.max(np.abs(acc_free)) > a_max * 1.2


def test_px4_takeoff_handling_off_climbs_at_once():
    _, rows = _climb_rows(spoolup_time_s=0.0, takeoff_ramp_s=0.0)
    t = np.array([r.t_s for r in rows])
    z = np.array([r.state[2] for r in rows])
    assert t[np.argmax(z > 1e-3)] < 0.5 + 0.05


def test_px4_waits_on_the_ground_for_a_climb_setpoint_then_auto_disarms_preflight():
    sim = make(auto_disarm_s=10.0)
    ap = sim.autopilot
    run(sim, 100.5, stream=sp())
    ap.handle(cmd(176, 1, 6), 100.5)
    assert result(ap.handle(cmd(400, 1), 100.5), 400) == m.MAV_RESULT_ACCEPTED
    run(sim, 110.0, stream=sp(vx=1.0))  # level flight asked: no takeoff (want_takeoff needs vz up)
    assert ap.on_ground()
    assert ap.armed
    assert ap._takeoff.state == TakeoffState.READY_FOR_TAKEOFF
    out = run(sim, 111.0, stream=sp(vx=1.0))  # COM_DISARM_PRFLT after arming
    assert not ap.armed
    assert "Disarmed by auto preflight disarming" in texts(out)


def test_px4_auto_disarms_after_landing_in_offboard():
    cfg = Config()
    sim_cfg = dataclasses.replace(cfg.sim, autopilot="px4", ekf_noise_pos_m=0.0, auto_disarm_s=0.0,
                                  spoolup_time_s=0.0, takeoff_ramp_s=0.0)
    rows = []
    sim = Simulation(dataclasses.replace(cfg, sim=sim_cfg), now=100.0, on_row=rows.append)
    ap = sim.autopilot
    run(sim, 100.5, stream=sp(vz=-1.0))
    ap.handle(cmd(176, 1, 6), 100.5)
    ap.handle(cmd(400, 1), 100.5)
    run(sim, 103.0, stream=sp(vz=-1.0))
    assert not ap.on_ground()
    out = run(sim, 112.0, stream=sp(vz=1.0))  # descend in OFFBOARD, keep streaming
    assert ap.on_ground()
    assert not ap.armed  # though still in OFFBOARD and streaming
    assert ap.mode == "OFFBOARD"
    assert "Disarmed by landing" in texts(out)
    t = np.array([r.t_s for r in rows])
    z = np.array([r.state[2] for r in rows])
    armed = np.array([r.armed for r in rows])
    touchdown = t[(t > 3.0) & (z <= 0.0)][0]
    disarmed = t[(t > 3.0) & ~armed][0]
    assert disarmed - touchdown == pytest.approx(2.0, abs=0.05)  # COM_DISARM_LAND


# --------------------------------------------------------------------------- 18.8 BODY_NED


def _forward_on_a_pitched_vehicle(version):
    sim = make(hover_z=5.0, firmware_version=version)
    ap = sim.autopilot
    run(sim, 100.5, stream=sp())
    ap.handle(cmd(176, 1, 6), 100.5)
    run(sim, 101.0, stream=sp(vx=1.0))  # accelerating forward: pitched nose down
    _roll, pitch = ap.attitude_rp_rad
    assert pitch < -math.radians(3.0)
    out = ap.handle(cmd(512, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 101.0)
    (ver,) = [o.msg for o in out if o.msg.get_type() == "AUTOPILOT_VERSION"]
    sw = ver.flight_sw_version
    assert (sw >> 24, sw >> 16 & 0xFF, sw >> 8 & 0xFF) == version
    ap.handle(sp(vx=1.0), 101.0)
    return ap.target, pitch


def test_px4_1_12_0_rotates_body_ned_by_the_full_attitude():
    target, pitch = _forward_on_a_pitched_vehicle((1, 12, 0))
    # v_NED = R(roll, pitch, yaw)·(1, 0, 0): z_NED = -sin(pitch) > 0: it descends
    assert target.vel_enu_m_s[2] == pytest.approx(math.sin(pitch), abs=1e-3)
    assert target.vel_enu_m_s[2] < -0.05


@pytest.mark.parametrize("version", [(1, 11, 3), (1, 12, 1), (1, 15, 0)])
def test_px4_other_versions_rotate_body_ned_by_yaw_only(version):
    target, _ = _forward_on_a_pitched_vehicle(version)
    assert target.vel_enu_m_s == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)


def test_attitude_reports_the_tilt_of_the_acceleration():
    sim = make(hover_z=5.0)
    run(sim, 100.5, stream=sp())
    sim.autopilot.handle(cmd(176, 1, 6), 100.5)
    out = run(sim, 101.0, stream=sp(vy=1.0))  # right (FRD): roll right, positive
    att = [o.msg for o in out if o.msg.get_type() == "ATTITUDE"][-1]
    assert att.roll > math.radians(3.0)
    assert abs(att.pitch) < math.radians(0.5)
