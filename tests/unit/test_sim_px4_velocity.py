"""The simulated PX4's velocity loop integrates, as ``PositionControl::_velocityControl`` does: a
steady wind and the truth's gain error leave the velocity over ground at the setpoint (not with
``sim.px4_vel_i_xy`` / ``_z`` = 0), the integral is reset where ``MulticopterPositionControl::Run``
resets it and limited as PX4 limits it; the signs are pinned at the MAVLink edge (NED).  Pure, on the
simulation's own clock (sim/px4.py ``VelocityIntegrator``)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from mavguide.config import Config, Gust, from_dict
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide_sim.px4 import GRAVITY_M_S2, MPC_Z_VEL_P_ACC
from mavguide_sim.simulation import Simulation, TruthRow

GCS = MavlinkCodec(255, 190)
RX = MavlinkCodec(0, 0)
I_XY, I_Z = 0.4 / 1.8, 2.0 / 4.0  # PX4's MPC_*_VEL_I_ACC / MPC_*_VEL_P_ACC
OFF = {"px4_vel_i_xy": 0.0, "px4_vel_i_z": 0.0}


def wire(msg):
    (out,) = RX.feed(GCS.encode(msg))
    return out


def set_mode(sim: Simulation, main_mode: int, now: float, sub_mode: int = 0) -> int:
    """DO_SET_MODE (PX4: param2 main mode, param3 sub mode); the ACK's result."""
    (ack,) = [o.msg for o in sim.autopilot.handle(wire(m.MAVLink_command_long_message(
        1, 1, 176, 0, 1, main_mode, sub_mode, 0, 0, 0, 0)), now) if o.msg.get_type() == "COMMAND_ACK"]
    return int(ack.result)


def ned_sp(vn=0.0, ve=0.0, vd=0.0):
    """SET_POSITION_TARGET_LOCAL_NED, frame 1 (LOCAL_NED), velocity + yaw rate (mask 1479)."""
    return wire(m.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 1479, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0.0))


def make(*, wind_enu=(0.0, 0.0, 0.0), z0=2.0, **sim_kw) -> Simulation:
    """A PX4 vehicle hovering at ``z0`` (m, ENU) in a steady wind (3,) ENU m/s, the truth's K the
    default 1.3 × the model's; ``sim_kw`` overrides ``[sim]``."""
    cfg = Config()
    sim_kw.setdefault("ekf_noise_pos_m", 0.0)
    # a steady wind: gusts of (30) so long (2000 s, centred on t = 0) that over the test's minute
    # they stay within 0.1 % of their peak
    gusts = tuple(Gust(axis=a, start_s=-1000.0, duration_s=2000.0, peak_m_s=w)
                  for a, w in zip("xyz", wind_enu, strict=True) if w)
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, autopilot="px4", start_on_ground=False, **sim_kw),
        truth=dataclasses.replace(cfg.truth, initial_state=(0.0, 0.0, z0, 0.0, 0.0, 0.0, 0.0, 0.0),
                                  gusts=gusts))
    sim = Simulation(cfg, now=100.0)
    sim.vehicle.gusts = gusts  # the loader refuses start_s < 0; the truth model takes it
    return sim


def fly(sim: Simulation, until: float, stream=None, rate_hz: float = 20.0) -> list[TruthRow]:
    rows: list[TruthRow] = []
    sim.on_row = rows.append
    t = sim.t0 + sim.sim_time_s
    while t < until - 1e-9:
        t = min(t + 1.0 / rate_hz, until)
        if stream is not None:
            sim.receive(stream, t)
        sim.advance(t)
    sim.on_row = None
    return rows


def ground_velocity(row: TruthRow) -> np.ndarray:
    """The true velocity over ground (3,) ENU m/s of a truth row: R(ψ)·v + the wind."""
    psi, x = float(row.state[3]), row.state
    c, s = math.cos(psi), math.sin(psi)
    return np.array([c * x[4] - s * x[5], s * x[4] + c * x[5], x[6]]) + row.wind_enu_m_s


def offboard(sim: Simulation, stream, until: float) -> list[TruthRow]:
    fly(sim, 100.5, stream)
    assert set_mode(sim, 6, 100.5) == m.MAV_RESULT_ACCEPTED
    rows = fly(sim, until, stream)
    assert sim.autopilot.mode == "OFFBOARD"
    return rows


# --------------------------------------------------------------------------- steady state


@pytest.mark.parametrize("on", [True, False])
def test_a_steady_wind_is_rejected_in_steady_state_only_with_the_integral(on):
    wind = (0.8, -0.5, 0.0)
    sim = make(wind_enu=wind, **({} if on else OFF))
    # NED setpoint north 0.3, east 0.2: ENU (0.2, 0.3, 0)
    rows = offboard(sim, ned_sp(vn=0.3, ve=0.2), 125.0)
    vg = ground_velocity(rows[-1])
    want = np.array([0.2, 0.3, 0.0])
    if on:
        assert vg == pytest.approx(want, abs=0.01)
        # the integral holds the wind (and the gain error) off: c = (v_sp - w)/K - v_sp
        k = sim.plant.gain[0]
        assert sim.autopilot.vel_integral.offset_enu_m_s[0:2] == pytest.approx(
            (want[0:2] - np.array(wind[0:2])) / k - want[0:2], abs=0.02)
    else:  # the first-order model: ground velocity = K·v_sp + wind
        assert vg[0:2] == pytest.approx(1.3 * want[0:2] + np.array(wind[0:2]), abs=0.01)


@pytest.mark.parametrize("on", [True, False])
def test_the_gain_error_is_rejected_horizontally_and_vertically(on):
    sim = make(**({} if on else OFF))
    rows = offboard(sim, ned_sp(vn=0.4, vd=-0.3), 125.0)  # north 0.4, climbing 0.3
    vg = ground_velocity(rows[-1])
    kz = sim.plant.gain[2]
    if on:
        assert vg == pytest.approx([0.0, 0.4, 0.3], abs=0.01)
    else:
        assert vg == pytest.approx([0.0, 1.3 * 0.4, kz * 0.3], abs=0.01)
    assert kz == pytest.approx(1.3 * 1.227)


def test_a_steady_wind_no_longer_moves_a_held_position():
    """Hold (AUTO.LOITER) runs the same velocity PID under its position P loop: the P loop alone
    sits off by w / (K·gain); with the integral the position error goes to zero."""
    wind = (0.0, 0.6, 0.0)
    off = make(wind_enu=wind, **OFF)
    on = make(wind_enu=wind)
    x_off = fly(off, 125.0)[-1].state
    x_on = fly(on, 125.0)[-1].state
    assert on.autopilot.mode == off.autopilot.mode == "AUTO.LOITER"
    assert x_off[1] == pytest.approx(0.6 / (1.3 * on.cfg.hold_gain), abs=0.01)
    assert abs(x_on[1]) < 0.01


# --------------------------------------------------------------------------- resets


def test_the_integral_is_kept_between_position_modes_and_reset_by_a_manual_mode():
    """MulticopterPositionControl::Run: one PositionControl, one _vel_int, kept across Hold <->
    OFFBOARD; reset while the position controller does not run (STABILIZED)."""
    sim = make(wind_enu=(1.0, 0.0, 0.0))
    ap = sim.autopilot
    offboard(sim, ned_sp(), 130.0)
    held = ap.vel_integral.offset_enu_m_s.copy()
    assert held[0] == pytest.approx(-1.0 / 1.3, abs=0.03)  # the wind, held off
    assert set_mode(sim, 4, 130.0, 3) == m.MAV_RESULT_ACCEPTED  # AUTO.LOITER
    fly(sim, 130.05, ned_sp())
    assert ap.mode == "AUTO.LOITER"
    assert np.linalg.norm(ap.vel_integral.offset_enu_m_s - held) < 0.01  # not reset
    assert set_mode(sim, 6, 130.05) == m.MAV_RESULT_ACCEPTED
    fly(sim, 130.1, ned_sp())
    assert set_mode(sim, 7, 130.1) == m.MAV_RESULT_ACCEPTED  # STABILIZED
    fly(sim, 131.6, ned_sp())  # the manual mode's zero command: the wind carries it away
    assert ap.mode == "STABILIZED"
    assert not ap.vel_integral.offset_enu_m_s.any()
    assert set_mode(sim, 6, 131.6) == m.MAV_RESULT_ACCEPTED
    rows = fly(sim, 131.7, ned_sp())
    assert ap.mode == "OFFBOARD"
    # entered afresh: the integral starts from zero and the wind pushes again
    assert abs(ap.vel_integral.offset_enu_m_s[0]) < 0.05
    assert ground_velocity(rows[-1])[0] > 0.5


def test_the_integral_is_reset_on_the_ground_and_starts_at_the_takeoff():
    """Not taken off (spool-up, waiting for a climb setpoint) and ground contact: resetIntegral."""
    sim = make(z0=0.0, wind_enu=(0.5, 0.0, 0.0))
    sim = Simulation(dataclasses.replace(
        Config(), sim=dataclasses.replace(sim.cfg, start_on_ground=True)), now=100.0)
    sim.vehicle.gusts = (Gust(axis="x", start_s=-1000.0, duration_s=2000.0, peak_m_s=0.5),)
    ap = sim.autopilot
    fly(sim, 100.5, ned_sp(vn=0.2))  # a setpoint that does not climb
    assert set_mode(sim, 6, 100.5) == m.MAV_RESULT_ACCEPTED
    (ack,) = [o.msg for o in ap.handle(wire(m.MAVLink_command_long_message(
        1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), 100.5) if o.msg.get_type() == "COMMAND_ACK"]
    assert ack.result == m.MAV_RESULT_ACCEPTED
    assert ap.armed
    fly(sim, 105.0, ned_sp(vn=0.2))  # armed, on the ground, no climb asked: no windup
    assert ap.on_ground()
    assert not ap.vel_integral.offset_enu_m_s.any()
    rows = fly(sim, 115.0, ned_sp(vn=0.2, vd=-0.5))
    assert not ap.on_ground()
    assert np.any(ap.vel_integral.offset_enu_m_s != 0.0)
    assert ground_velocity(rows[-1])[0:2] == pytest.approx([0.0, 0.2], abs=0.05)


# --------------------------------------------------------------------------- limits


def test_the_vertical_integral_stops_at_g_over_the_p_gain():
    """_vel_int(2) is clamped to ±g: on the command ±g / MPC_Z_VEL_P_ACC.  A downdraft the clamp
    cannot hold sinks the vehicle at the rest."""
    sim = make(wind_enu=(0.0, 0.0, -5.0), z0=50.0)
    rows = offboard(sim, ned_sp(), 115.0)
    c_max = GRAVITY_M_S2 / MPC_Z_VEL_P_ACC
    cz = sim.autopilot.vel_integral.offset_enu_m_s[2]
    assert cz == pytest.approx(c_max, abs=1e-9)
    kz = sim.plant.gain[2]
    assert ground_velocity(rows[-1])[2] == pytest.approx(kz * c_max - 5.0, abs=0.01)


def test_the_horizontal_integral_does_not_wind_up_against_the_tilt_limit():
    """Tracking anti-windup: while MPC_TILTMAX_AIR cuts the acceleration, the error integrated is
    vel_error − (2/P)·(acc_sp − acc limited): on a 10 m/s step, deep in the limit, the integral
    moves to unsaturate the command although the velocity error stays positive; without the limit
    (89°) the same error winds it up."""
    for kw, limited in (({}, True), ({"tilt_max_deg": 89.0}, False)):
        sim = make(**kw)
        offboard(sim, ned_sp(), 110.0)
        rows = fly(sim, 110.3, ned_sp(vn=10.0))
        k, tau = sim.plant.gain[0], sim.plant.tau_s[0]
        # ψ = 0 (ENU, facing east): north is the heading frame's left, FLU y; a row's command acted
        # from the state of the row before
        acc = np.array([(k * r.command[1] - p.state[5]) / tau for p, r in itertools.pairwise(rows)])
        c_n = sim.autopilot.vel_integral.offset_enu_m_s[1]
        assert ground_velocity(rows[-1])[1] < 9.0  # the error stayed positive throughout
        a_max = GRAVITY_M_S2 * math.tan(math.radians(45.0))
        if limited:
            assert np.max(np.abs(acc)) == pytest.approx(a_max, rel=0.01)  # the limit binds
            assert c_n < -0.05  # unwinding: the integral works against the cut
        else:
            assert np.max(np.abs(acc)) > 2.0 * a_max
            assert c_n > 0.05  # the plain integral of a positive error


# --------------------------------------------------------------------------- the edge, and the paper


def test_local_position_ned_reports_the_ned_setpoint_in_a_wind():
    """Sign pinning at the MAVLink edge: LOCAL_NED setpoint (vn, ve, vd) -> LOCAL_POSITION_NED
    (vx, vy, vz) over ground equal to it, in a wind from the south-west and an updraft."""
    sim = make(wind_enu=(0.4, 0.3, 0.2), z0=20.0)  # descending 0.15 m/s for 25 s
    offboard(sim, ned_sp(vn=-0.25, ve=0.35, vd=0.15), 125.0)
    lp = [o.msg for o in sim.advance(125.2) if o.msg.get_type() == "LOCAL_POSITION_NED"]
    for t in np.arange(125.2, 125.6, 0.02):
        sim.receive(ned_sp(vn=-0.25, ve=0.35, vd=0.15), t)
        lp += [o.msg for o in sim.advance(t) if o.msg.get_type() == "LOCAL_POSITION_NED"]
    assert lp
    assert (lp[-1].vx, lp[-1].vy, lp[-1].vz) == pytest.approx((-0.25, 0.35, 0.15), abs=0.01)


def test_the_paper_profile_flies_the_plain_first_order_model():
    assert Config().sim.px4_vel_i_xy == pytest.approx(I_XY, abs=1e-4)
    assert Config().sim.px4_vel_i_z == pytest.approx(I_Z)
    paper = from_dict({"profile": "paper"}).sim
    assert (paper.px4_vel_i_xy, paper.px4_vel_i_z) == (0.0, 0.0)
