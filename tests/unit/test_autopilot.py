"""mavguide_sim.autopilot without sockets or clocks: modes, ACK results, setpoint frames and masks,
timeouts, telemetry schedule, and determinism of the fixed-step simulation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavguide.config import Config, Gust, NoiseSpec, SimConfig
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide.link.modes import ARDUCOPTER_MODES, PX4_MODES
from mavguide_sim.autopilot import Autopilot
from mavguide_sim.setpoints import parse_setpoint
from mavguide_sim.simulation import Simulation
from mavguide_sim.telemetry import build

GCS = MavlinkCodec(255, 190)
RX = MavlinkCodec(0, 0)


def wire(msg, codec: MavlinkCodec = GCS):
    """Round-trip ``msg`` through real MAVLink 2 bytes, so it carries a header (src ids)."""
    (out,) = RX.feed(codec.encode(msg))
    return out


def cmd(command: int, *params: float, target: int = 1):
    p = [*params, *[0.0] * (7 - len(params))]
    return wire(m.MAVLink_command_long_message(target, 1, command, 0, *p))


def sp(vx=0.0, vy=0.0, vz=0.0, yaw_rate=0.0, *, frame=8, mask=1479, target=1, x=0.0, y=0.0, z=0.0, yaw=0.0):
    return wire(m.MAVLink_set_position_target_local_ned_message(
        0, target, 1, frame, mask, x, y, z, vx, vy, vz, 0, 0, 0, yaw, yaw_rate))


def acks(out):
    return [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]


def ack_result(ap: Autopilot, msg, now: float) -> int:
    (a,) = acks(ap.handle(msg, now))
    assert a.command == msg.command
    assert (a.target_system, a.target_component) == (255, 190)
    return int(a.result)


def make_sim(flavour="px4", *, hover_z=None, yaw=0.0, seed=0, **sim_kw) -> Simulation:
    x0 = [0.0, 0.0, hover_z or 0.0, yaw, 0.0, 0.0, 0.0, 0.0]
    cfg = Config()
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, autopilot=flavour, start_on_ground=hover_z is None, **sim_kw),
        truth=dataclasses.replace(cfg.truth, initial_state=tuple(x0), seed=seed),
    )
    return Simulation(cfg, now=100.0)


def run(sim: Simulation, until: float, *, stream=None, rate_hz=20.0):
    """Advance to ``until``, feeding ``stream`` (a message) at ``rate_hz`` if given."""
    t = sim.t0 + sim.sim_time_s
    out = []
    while t < until:
        t = min(t + 1.0 / rate_hz, until)
        if stream is not None:
            out += sim.receive(stream, t)
        out += sim.advance(t)
    return out


# --------------------------------------------------------------------------- encodings


def test_mode_encodings():
    assert PX4_MODES["OFFBOARD"] == 393216  # 6 << 16 (MAVLINK.md)
    assert PX4_MODES["AUTO.LOITER"] == 4 << 16 | 3 << 24
    assert PX4_MODES["POSCTL"] == 3 << 16
    assert ARDUCOPTER_MODES["GUIDED"] == 4
    assert ARDUCOPTER_MODES["LOITER"] == 5


@pytest.mark.parametrize(("flavour", "autopilot", "mode"), [
    ("px4", m.MAV_AUTOPILOT_PX4, PX4_MODES["AUTO.LOITER"]),
    ("ardupilot", m.MAV_AUTOPILOT_ARDUPILOTMEGA, ARDUCOPTER_MODES["STABILIZE"]),
])
def test_heartbeat_fields(flavour, autopilot, mode):
    ap = Autopilot(SimConfig(autopilot=flavour), system_id=3, state0=np.zeros(8), now=0.0)
    hb = ap.heartbeat()
    assert (hb.type, hb.autopilot, hb.custom_mode) == (m.MAV_TYPE_QUADROTOR, autopilot, mode)
    assert hb.base_mode == m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == m.MAV_STATE_STANDBY
    assert ack_result(ap, cmd(400, 1, target=3), 0.1) == m.MAV_RESULT_ACCEPTED
    hb = ap.heartbeat()
    assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == m.MAV_STATE_ACTIVE


# --------------------------------------------------------------------------- commands


def test_px4_offboard_needs_recent_setpoint():
    # armed (in Hold, with GPS): OFFBOARD needs the offboard signal (UserModeIntention::change ->
    # canRun); disarmed any mode is accepted (test_px4_accepts_any_mode_while_disarmed)
    ap = Autopilot(SimConfig(rc_link=True), system_id=1, state0=np.zeros(8), now=0.0)
    assert ack_result(ap, cmd(400, 1), 0.5) == m.MAV_RESULT_ACCEPTED
    set_offboard = cmd(176, 1, 6, 0)
    assert ack_result(ap, set_offboard, 1.0) == m.MAV_RESULT_TEMPORARILY_REJECTED
    ap.handle(sp(1.0), 1.0)
    assert ack_result(ap, set_offboard, 1.5) == m.MAV_RESULT_ACCEPTED
    assert ap.mode == "OFFBOARD"
    # COM_OF_LOSS_T after the last setpoint: COM_OBL_RC_ACT 0 = Position mode (with RC)
    ap.update(1.9, np.zeros(8))
    assert ap.mode == "OFFBOARD"
    ap.update(2.01, np.zeros(8))
    assert ap.mode == "POSCTL"
    assert ap.failsafe
    assert ap.user_mode == "OFFBOARD"
    # the pilot takes POSCTL (a mode change ends the failsafe); a stale stream does not count
    assert ack_result(ap, cmd(176, 1, 3), 2.1) == m.MAV_RESULT_ACCEPTED
    assert not ap.failsafe
    assert ack_result(ap, set_offboard, 2.2) == m.MAV_RESULT_TEMPORARILY_REJECTED
    # an unsupported setpoint (frame 7 on PX4) is not an offboard signal either
    ap.handle(sp(1.0, frame=7), 2.3)
    assert ack_result(ap, set_offboard, 2.31) == m.MAV_RESULT_TEMPORARILY_REJECTED


def test_unknown_and_misaddressed_commands():
    ap = Autopilot(SimConfig(), system_id=1, state0=np.zeros(8), now=0.0)
    assert ack_result(ap, cmd(31000), 0.0) == m.MAV_RESULT_UNSUPPORTED
    assert ap.handle(cmd(400, 1, target=9), 0.0) == []
    assert not ap.armed
    own = MavlinkCodec(1, 1)  # our own ids: dropped, as PX4 does
    assert ap.handle(wire(m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), own), 0.0) == []
    assert not ap.armed


def test_request_message_replies_after_the_ack():
    ap = Autopilot(SimConfig(), system_id=1, state0=np.zeros(8), now=0.0)
    out = ap.handle(cmd(512, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0.0)
    assert [o.msg.get_type() for o in out] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert all(o.to == "reply" for o in out)
    out = ap.handle(cmd(512, m.MAVLINK_MSG_ID_HOME_POSITION), 0.0)
    assert out[1].msg.get_type() == "HOME_POSITION"


def test_ardupilot_arming_and_takeoff_rules():
    ap = Autopilot(SimConfig(autopilot="ardupilot"), system_id=1, state0=np.zeros(8), now=0.0)
    assert ack_result(ap, cmd(176, 1, 9), 0.0) == m.MAV_RESULT_ACCEPTED  # LAND
    assert ack_result(ap, cmd(400, 1), 0.0) == m.MAV_RESULT_FAILED  # LAND is not armable
    assert ack_result(ap, cmd(176, 1, 4), 0.0) == m.MAV_RESULT_ACCEPTED  # GUIDED
    assert ack_result(ap, cmd(22, 0, 0, 0, 0, 0, 0, 2.0), 0.0) == m.MAV_RESULT_FAILED  # disarmed
    assert ack_result(ap, cmd(400, 1), 0.0) == m.MAV_RESULT_ACCEPTED
    assert ack_result(ap, cmd(22, 0, 0, 0, 0, 0, 0, 2.0), 0.0) == m.MAV_RESULT_ACCEPTED
    u = ap.command(0.1, np.zeros(8))
    assert u[2] > 0.0  # climbing
    assert ack_result(ap, cmd(176, 1, 3), 0.0) == m.MAV_RESULT_FAILED  # AUTO: not simulated


def test_auto_disarm_on_the_ground():
    ap = Autopilot(SimConfig(auto_disarm_s=10.0), system_id=1, state0=np.zeros(8), now=0.0)
    ack_result(ap, cmd(400, 1), 0.0)
    ap.update(9.9, np.zeros(8))
    assert ap.armed
    ap.update(10.1, np.zeros(8))
    assert not ap.armed


# --------------------------------------------------------------------------- setpoints


def test_body_frame_velocity_rotated_by_own_yaw():
    # facing north (ψ_ENU = π/2): body forward 1 m/s = +north = ENU +y; body right = east
    x = np.array([0, 0, 2, math.pi / 2, 0, 0, 0, 0], dtype=float)
    t = parse_setpoint(sp(1.0, 0.5, -0.2, 0.3), "px4", x)
    assert t is not None
    assert t.vel_enu_m_s == pytest.approx([0.5, 1.0, 0.2])
    assert t.yaw_rate_enu_rad_s == pytest.approx(-0.3)  # NED CW+ -> ENU CCW+
    t = parse_setpoint(sp(1.0, 0.0, 0.0, frame=1), "px4", x)  # LOCAL_NED north
    assert t.vel_enu_m_s == pytest.approx([0.0, 1.0, 0.0])


@pytest.mark.parametrize(("flavour", "frame", "ok"), [
    ("px4", 1, True), ("px4", 8, True), ("px4", 7, False), ("px4", 9, False), ("px4", 0, False),
    ("ardupilot", 1, True), ("ardupilot", 7, True), ("ardupilot", 8, True), ("ardupilot", 9, True),
    ("ardupilot", 0, False), ("ardupilot", 12, False),
])
def test_frames_per_flavour(flavour, frame, ok):
    assert (parse_setpoint(sp(1.0, frame=frame), flavour, np.zeros(8)) is not None) == ok


@pytest.mark.parametrize(("mask", "ok"), [
    (1479, True),           # velocity + yaw rate (MAVSDK)
    (3527, True),           # velocity only
    (1479 | 8, False),      # vx ignored alone: partial vector
    (0b110111111000, True),  # position only, yaw and yaw rate ignored
    (0b110000111111, False),  # acceleration
    (0b110111111111, False),  # nothing usable
])
def test_type_masks(mask, ok):
    assert (parse_setpoint(sp(1.0, frame=1, mask=mask), "px4", np.zeros(8)) is not None) == ok


def test_non_finite_setpoint_rejected():
    assert parse_setpoint(sp(float("nan")), "px4", np.zeros(8)) is None
    assert parse_setpoint(sp(1.0, yaw_rate=float("inf")), "ardupilot", np.zeros(8)) is None


def test_ardupilot_unsupported_setpoint_stops_the_vehicle():
    sim = make_sim("ardupilot", hover_z=2.0)
    ap = sim.autopilot
    assert ack_result(ap, cmd(176, 1, 4), 100.0) == m.MAV_RESULT_ACCEPTED
    run(sim, 102.0, stream=sp(1.0, frame=1))
    assert sim.vehicle.state[1] > 1.0  # north
    sim.receive(sp(1.0, frame=0), 102.0)  # MAV_FRAME_GLOBAL: not for this message -> stop
    run(sim, 105.0)
    assert np.linalg.norm(sim.vehicle.state[4:7]) < 0.05


def test_ardupilot_guid_timeout_zeroes_velocity():
    # the first-order plant (sim.guided_shaping = false): the zeroed target is the command itself;
    # the shaped plant brakes to the zeroed target and holds (test_guided_shaping.py)
    sim = make_sim("ardupilot", hover_z=2.0, guided_shaping=False)
    ack_result(sim.autopilot, cmd(176, 1, 4), 100.0)
    run(sim, 101.0, stream=sp(1.0, frame=1))
    run(sim, 103.9)  # < 3 s after the last setpoint at 101.0
    assert sim.u[0:3] == pytest.approx(sim.autopilot.command(103.9, sim.vehicle.state)[0:3])
    assert np.linalg.norm(sim.u[0:3]) > 0.9
    run(sim, 104.1)
    assert sim.u == pytest.approx(np.zeros(4))


@pytest.mark.parametrize(("flavour", "mode"), [("px4", 6), ("ardupilot", 4)])
def test_setpoint_acts_from_the_first_step_boundary_after_its_arrival(flavour, mode):
    # PX4 MulticopterPositionControl::Run / ArduCopter ModeGuided::run take the newest setpoint
    # at their next cycle: a command never acts on a physics step begun before it arrived, even
    # when the simulation is late to integrate (receive runs the boundaries already due first);
    # on the first-order plant, where the command is the setpoint (the shaped ArduCopter plant:
    # test_guided_shaping.py, same timing)
    # (PX4 with its velocity integral off: the plain plant; the integral adds to the command)
    sim = make_sim(flavour, hover_z=2.0, guided_shaping=False, px4_vel_i_xy=0.0, px4_vel_i_z=0.0)
    rows = []
    sim.on_row = rows.append
    run(sim, 100.3, stream=sp(frame=1))  # zero velocity, yaw rate 0
    assert ack_result(sim.autopilot, cmd(176, 1, mode), 100.3) == m.MAV_RESULT_ACCEPTED
    run(sim, 102.0, stream=sp(frame=1))
    north, south = sp(1.0, frame=1), sp(-1.0, frame=1)
    sim.receive(north, 102.004)   # mid-step of [2.00, 2.01] s
    sim.advance(102.03)
    sim.receive(south, 102.047)   # steps after 2.03 s not integrated yet: [2.04, 2.05] began before it
    sim.advance(102.08)
    u_y = {round(r.t_s, 2): float(r.command[1]) for r in rows if r.t_s > 1.995}  # body left = north
    assert u_y[2.01] == pytest.approx(0.0, abs=1e-9)            # the step it arrived in: the old command
    assert u_y[2.02] == u_y[2.03] == u_y[2.04] == u_y[2.05] == pytest.approx(1.0)
    assert [u_y[t] for t in (2.06, 2.07, 2.08)] == pytest.approx([-1.0] * 3)


# --------------------------------------------------------------------------- telemetry


def test_streams_follow_their_intervals():
    ap = Autopilot(SimConfig(local_position_rate_hz=30.0, attitude_rate_hz=50.0),
                   system_id=1, state0=np.zeros(8), now=0.0)
    counts: dict[str, int] = {}
    t = 0.0
    while t < 10.0:  # a 1 ms clock
        for o in ap.telemetry(t, np.zeros(8), np.zeros(8)):
            counts[o.msg.get_type()] = counts.get(o.msg.get_type(), 0) + 1
        t += 0.001
    assert counts["LOCAL_POSITION_NED"] == pytest.approx(300, abs=2)
    assert counts["ATTITUDE"] == pytest.approx(500, abs=2)
    assert counts["HEARTBEAT"] == pytest.approx(10, abs=1)
    ack_result(ap, cmd(511, m.MAVLINK_MSG_ID_ATTITUDE, 5000), t)  # 200 Hz
    n = 0
    for k in range(1000):
        out = ap.telemetry(t + k * 0.001, np.zeros(8), np.zeros(8))
        n += sum(o.msg.get_type() == "ATTITUDE" for o in out)
    assert n == pytest.approx(200, abs=2)


def test_telemetry_frames():
    # facing east (ψ_ENU = 0), moving east at 1 m/s, turning CCW (ENU) at 0.2 rad/s, at 3 m
    x = np.array([1.0, 2.0, 3.0, 0.0, 1.0, 0.0, 0.0, 0.2])
    ap = Autopilot(SimConfig(), system_id=1, state0=x, now=0.0)
    lpn = build(m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, ap, 1.0, x)
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (lpn.vx, lpn.vy, lpn.vz) == pytest.approx((0.0, 1.0, 0.0))
    att = build(m.MAVLINK_MSG_ID_ATTITUDE, ap, 1.0, x)
    assert att.yaw == pytest.approx(math.pi / 2)  # east, NED
    assert att.yawspeed == pytest.approx(-0.2)  # CCW from above = negative FRD yaw rate
    gpi = build(m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, ap, 1.0, x)
    assert gpi.hdg == 9000
    assert gpi.vy == 100
    assert gpi.relative_alt == 3000


def test_reported_velocity_is_over_ground_in_a_steady_gust():
    # a gust east (ENU x, +0.4 m/s) and south (ENU y, -0.3 m/s) at its peak (t = start + duration/2,
    # where it is steady): every reported velocity is R(ψ)·v + wind, NED (vx north, vy east)
    gusts = (Gust(axis="x", start_s=0.0, duration_s=6.0, peak_m_s=0.4),
             Gust(axis="y", start_s=0.0, duration_s=6.0, peak_m_s=-0.3))
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, autopilot="px4", start_on_ground=False),
        truth=dataclasses.replace(cfg.truth, initial_state=(0, 0, 2, 0.3, 0, 0, 0, 0), gusts=gusts),
    )
    sim = Simulation(cfg, now=100.0)
    run(sim, 100.5, stream=sp(0.5))
    assert ack_result(sim.autopilot, cmd(176, 1, 6), 100.5) == m.MAV_RESULT_ACCEPTED
    odometry_50_hz = cmd(511, m.MAVLINK_MSG_ID_ODOMETRY, 20000)
    assert ack_result(sim.autopilot, odometry_50_hz, 100.5) == m.MAV_RESULT_ACCEPTED
    run(sim, 102.98, stream=sp(0.5))
    out = run(sim, 103.0, stream=sp(0.5), rate_hz=1000.0)
    got = {o.msg.get_type(): o.msg for o in out}
    x, wind = sim.vehicle.state, sim.vehicle.wind()
    assert wind == pytest.approx((0.4, -0.3, 0.0), abs=1e-3)
    c, s = math.cos(x[3]), math.sin(x[3])
    air_e, air_n = c * x[4] - s * x[5], s * x[4] + c * x[5]  # R(ψ)·v, ENU
    assert math.hypot(air_e, air_n) > 0.4  # flying forward
    ground_ned = (air_n - 0.3, air_e + 0.4, -x[6])
    lpn = got["LOCAL_POSITION_NED"]
    assert (lpn.vx, lpn.vy, lpn.vz) == pytest.approx(ground_ned, abs=5e-3)
    assert lpn.vy - air_e == pytest.approx(0.4, abs=5e-3)  # east wind: NED vy grows
    assert lpn.vx - air_n == pytest.approx(-0.3, abs=5e-3)  # south wind: NED vx shrinks
    gpi = got["GLOBAL_POSITION_INT"]
    assert (gpi.vx, gpi.vy) == pytest.approx((100 * ground_ned[0], 100 * ground_ned[1]), abs=1.5)
    odo = got["ODOMETRY"]  # body FRD: the velocity over ground rotated by the yaw
    yaw = math.pi / 2 - x[3]
    fwd = math.cos(yaw) * ground_ned[0] + math.sin(yaw) * ground_ned[1]
    right = -math.sin(yaw) * ground_ned[0] + math.cos(yaw) * ground_ned[1]
    assert (odo.vx, odo.vy) == pytest.approx((fwd, right), abs=5e-3)
    assert fwd - x[4] == pytest.approx(0.4 * math.cos(x[3]) - 0.3 * math.sin(x[3]), abs=5e-3)
    # no wind: ODOMETRY's FRD velocity is the state's FLU velocity with y and z flipped
    calm = Autopilot(SimConfig(), system_id=1, state0=x, now=0.0)
    o2 = build(m.MAVLINK_MSG_ID_ODOMETRY, calm, 1.0, x)
    assert (o2.vx, o2.vy, o2.vz) == pytest.approx((x[4], -x[5], -x[6]), abs=1e-9)


# --------------------------------------------------------------------------- closed loop


def test_forward_facing_east_moves_east():
    sim = make_sim("px4", hover_z=2.0, yaw=0.0)
    run(sim, 100.5, stream=sp(1.0))
    assert ack_result(sim.autopilot, cmd(176, 1, 6), 100.5) == m.MAV_RESULT_ACCEPTED
    run(sim, 102.5, stream=sp(1.0))
    x = sim.vehicle.state
    assert x[0] > 1.5  # east
    assert abs(x[1]) < 0.05


def test_positive_ned_yaw_rate_turns_clockwise():
    sim = make_sim("px4", hover_z=2.0, yaw=0.0)
    run(sim, 100.5, stream=sp(yaw_rate=0.5))
    ack_result(sim.autopilot, cmd(176, 1, 6), 100.5)
    run(sim, 102.5, stream=sp(yaw_rate=0.5))
    assert sim.vehicle.state[3] < -0.5  # ψ_ENU decreasing = clockwise seen from above


def test_takeoff_then_land_px4():
    sim = make_sim("px4", auto_disarm_s=0.0)
    ap = sim.autopilot
    assert ack_result(ap, cmd(400, 1), 100.0) == m.MAV_RESULT_ACCEPTED
    assert ack_result(ap, cmd(22, 0, 0, 0, 0, 0, 0, float("nan")), 100.0) == m.MAV_RESULT_ACCEPTED
    # Hold from 5.0 s: the climb's vertical integral (the truth's gain error held off at 1 m/s)
    # unwinds over ~2 s, the vehicle dipping 0.3 m below the takeoff altitude on the way
    run(sim, 110.0)
    assert ap.mode == "AUTO.LOITER"
    assert sim.vehicle.state[2] == pytest.approx(2.5, abs=0.15)  # MIS_TAKEOFF_ALT
    assert ack_result(ap, cmd(21), 110.0) == m.MAV_RESULT_ACCEPTED
    run(sim, 117.0)
    assert sim.vehicle.state[2] == 0.0
    assert not ap.armed


def test_same_seed_same_commands_same_trajectory():
    gusts = (Gust(axis="x", start_s=0.5, duration_s=1.0, peak_m_s=0.5),)

    def fly(seed: int) -> np.ndarray:
        rows = []
        cfg = Config()
        cfg = dataclasses.replace(
            cfg, sim=dataclasses.replace(cfg.sim, start_on_ground=False),
            truth=dataclasses.replace(cfg.truth, initial_state=(0, 0, 2, 0.3, 0, 0, 0, 0), gusts=gusts,
                                      noise=NoiseSpec(pos_m=0.05), seed=seed),
        )
        sim = Simulation(cfg, now=0.0, on_row=lambda r: rows.append(np.r_[r.t_s, r.state, r.command]))
        meas = []
        run(sim, 0.3, stream=sp(0.5, 0.2, -0.3, 0.4))
        sim.receive(cmd(176, 1, 6), 0.3)
        run(sim, 2.0, stream=sp(0.5, 0.2, -0.3, 0.4))
        run(sim, 3.0, stream=sp(frame=1, vx=-0.4))
        for _ in range(5):
            meas.append(sim.vehicle.measure())
        return np.array(rows), np.array(meas)

    a, ma = fly(1)
    b, mb = fly(1)
    c, mc = fly(2)
    assert a.shape == (300, 13)
    assert np.array_equal(a, b)
    assert np.array_equal(ma, mb)
    assert np.array_equal(a, c)  # the seed only drives measurement noise ...
    assert not np.array_equal(ma, mc)  # ... which differs
