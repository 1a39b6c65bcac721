"""ArduCopter GUIDED velocity control as the simulator flies it (sim/guided.py): jerk- and
acceleration-limited shaping, the integrated position held against the vehicle's gain error and
against wind (unless GUID_OPTIONS says otherwise), position held after GUID_TIMEOUT; against PX4 on the
plain first-order plant and with its velocity integral.  Pure: the simulation on a virtual clock,
``now`` passed in."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mavguide.config import Config, Gust
from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m
from mavguide_sim.guided import GuidedLimits, GuidedVelocityControl, sqrt_controller
from mavguide_sim.simulation import Simulation, TruthRow

GCS = MavlinkCodec(255, 190)
RX = MavlinkCodec(0, 0)
GUIDED, OFFBOARD = (176, 1, 4), (176, 1, 6)


def wire(msg):
    (out,) = RX.feed(GCS.encode(msg))
    return out


def cmd(command: int, *params: float):
    p = [*params, *[0.0] * (7 - len(params))]
    return wire(m.MAVLink_command_long_message(1, 1, command, 0, *p))


def sp(vn: float = 0.0, ve: float = 0.0, vd: float = 0.0):
    """A LOCAL_NED velocity setpoint (mask 1479: velocity + yaw rate 0)."""
    return wire(m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 1479, 0, 0, 0, vn, ve, vd,
                                                                0, 0, 0, 0, 0))


def hovering(flavour: str, *, gusts=(), gain_factor: float = 1.3,
             **sim_kw) -> tuple[Simulation, list[TruthRow]]:
    """Airborne at 2 m, no EKF error, in GUIDED / OFFBOARD (streamed zero velocity first)."""
    cfg = Config()
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, autopilot=flavour, start_on_ground=False, ekf_noise_pos_m=0.0,
                                **sim_kw),
        truth=dataclasses.replace(cfg.truth, initial_state=(0, 0, 2.0, 0, 0, 0, 0, 0), gusts=tuple(gusts),
                                  gain_factor=gain_factor),
    )
    sim = Simulation(cfg, now=0.0)
    rows: list[TruthRow] = []
    sim.on_row = rows.append
    fly(sim, 0.0, 0.5, sp())
    (ack, *_) = sim.autopilot.handle(cmd(*(GUIDED if flavour == "ardupilot" else OFFBOARD)), 0.5)
    assert ack.msg.result == m.MAV_RESULT_ACCEPTED
    return sim, rows


def fly(sim: Simulation, t0: float, t1: float, msg=None, rate_hz: float = 20.0) -> None:
    """Advance from t0 to t1, handing ``msg`` (a setpoint) over at ``rate_hz`` if given."""
    n = round((t1 - t0) * rate_hz)
    for k in range(1, n + 1):
        t = t0 + k / rate_hz
        if msg is not None:
            sim.receive(msg, t)
        sim.advance(t)


def arrays(rows: list[TruthRow]) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([r.t_s for r in rows])
    return t, np.array([r.state for r in rows])


def test_sqrt_controller_is_linear_near_zero_and_square_root_beyond() -> None:
    assert sqrt_controller(0.1, 2.0, 5.0, 0.0) == pytest.approx(0.2)
    lin = 5.0 / 4.0  # lim / p²
    assert sqrt_controller(3.0, 2.0, 5.0, 0.0) == pytest.approx(np.sqrt(2 * 5.0 * (3.0 - lin / 2)))
    assert sqrt_controller(-3.0, 2.0, 5.0, 0.0) == pytest.approx(-np.sqrt(2 * 5.0 * (3.0 - lin / 2)))
    # continuous at the switch, and never more than the error in one step
    assert sqrt_controller(lin + 1e-9, 2.0, 5.0, 0.0) == pytest.approx(2.0 * lin, rel=1e-6)
    assert sqrt_controller(0.01, 2.0, 5.0, 0.1) == pytest.approx(0.02)
    assert sqrt_controller(0.01, 50.0, 5.0, 0.1) == pytest.approx(0.1)


@pytest.mark.parametrize(("accel", "jerk"), [(2.5, 5.0), (1.0, 5.0), (2.5, 2.0)])
def test_shaped_velocity_respects_the_acceleration_and_jerk_limits(accel: float, jerk: float) -> None:
    """A 0 -> 8 m/s step of the target (400 Hz, as ArduCopter's loop), the vehicle following the
    desired state exactly."""
    ctl = GuidedVelocityControl(GuidedLimits(accel_xy_m_s2=accel, jerk_xy_m_s3=jerk))
    ctl.start(np.zeros(3), np.zeros(3), 0.0)
    dt, acc = 0.0025, []
    for _ in range(int(14.0 / dt)):
        ctl.step(np.array([8.0, 0.0, 0.0]), 0.0, ctl.pos_d, ctl.vel_d, dt)
        acc.append(ctl.acc_d[0])
    a = np.array(acc)
    assert a.max() <= accel + 1e-9
    assert a.max() > 0.99 * accel  # it does use the limit
    assert np.abs(np.diff(a)).max() <= jerk * dt + 1e-9
    assert ctl.vel_d[0] == pytest.approx(8.0, abs=0.02)
    t_up = accel / jerk  # the acceleration ramps up over accel / jerk, no step
    assert a[int(0.5 * t_up / dt)] == pytest.approx(0.5 * accel, rel=0.05)


def test_ardupilot_flies_the_integrated_velocity_despite_its_gain_error_px4_does_not() -> None:
    """Truth gain 1.3 × the model's (the paper's 30 % error): 1 m/s north for 4 s.  ArduCopter's
    position controller flies the shaped path's 4 m; PX4's first-order response (its velocity
    integral off) flies K·v·t.  With the integral (the default) the integral of the velocity error
    is the position error: the integral returns to zero only where the vehicle has flown the
    setpoint's 4 m, so PX4 gets there too, late (past it at first, then back over seconds)."""
    flown = {}
    for fl, kw, end_s in (("ardupilot", {}, 12.0), ("px4", {"px4_vel_i_xy": 0.0, "px4_vel_i_z": 0.0}, 12.0),
                          ("px4_i", {}, 20.0)):
        sim, rows = hovering(fl.removesuffix("_i"), **kw)
        fly(sim, 0.5, 4.5, sp(vn=1.0))
        fly(sim, 4.5, end_s, sp())
        t, x = arrays(rows)
        flown[fl] = x[-1, 1] - x[0, 1]  # north = ENU y
        if fl == "px4_i":
            # the 30 % gain error overshoots before the integral holds it off
            assert x[:, 1].max() - x[0, 1] > 4.5
        v = np.gradient(x[:, 1], t)
        a = np.gradient(v, t)
        if fl == "ardupilot":
            assert a.max() < 2.5  # WPNAV_ACCEL (the truth's lag adds none here: 1 m/s is small)
            assert np.abs(v[-50:]).max() < 0.01  # stopped
    assert flown["ardupilot"] == pytest.approx(4.0, abs=0.05)
    assert flown["px4"] == pytest.approx(5.2, abs=0.05)
    assert flown["px4_i"] == pytest.approx(4.0, abs=0.03)


def test_ardupilot_holds_its_position_against_wind_unless_guid_options_say_not() -> None:
    """A 1 m/s gust east (eq. (30), 10 s) while GUIDED holds zero velocity: the position controller
    keeps the copter within 0.4 m and brings it back; GUID_OPTIONS bit 4 (DoNotStabilizePositionXY)
    lets the wind push it > 1 m; PX4 OFFBOARD at zero velocity on the plain first-order vehicle
    drifts the whole gust (5 m); with PX4's velocity integral (the default) it drifts less than
    half of it and, the integral of the velocity error being the position error, comes back."""
    gust = [Gust(axis="x", start_s=1.0, duration_s=10.0, peak_m_s=1.0)]
    drift = {}
    plain = {"px4_vel_i_xy": 0.0, "px4_vel_i_z": 0.0}
    for key, fl, kw, end_s in (("ardu", "ardupilot", {}, 14.0),
                               ("ardu_16", "ardupilot", {"guided_options": 16}, 14.0),
                               ("px4", "px4", plain, 14.0), ("px4_i", "px4", {}, 24.0)):
        sim, rows = hovering(fl, gusts=gust, **kw)
        fly(sim, 0.5, end_s, sp())
        _, x = arrays(rows)
        drift[key] = (float(np.abs(x[:, 0]).max()), float(x[-1, 0]))
    assert drift["ardu"][0] < 0.4
    assert abs(drift["ardu"][1]) < 0.1
    assert drift["ardu_16"][0] > 1.0
    assert drift["px4"][0] == pytest.approx(5.0, abs=0.05)
    assert drift["px4"][1] == pytest.approx(5.0, abs=0.05)
    assert drift["px4_i"][0] < 0.5 * 5.0
    assert abs(drift["px4_i"][1]) < 0.05


def test_ardupilot_brakes_and_holds_position_after_guid_timeout_even_in_wind() -> None:
    """1 m/s east for 2 s, then silence: after GUID_TIMEOUT (3 s) the target is zeroed, the shaping
    brakes (WPNAV_ACCEL, jerk-limited) and the copter settles on the point where the shaped path
    stopped and holds it, also through a gust that comes later (GUIDED, armed: no failsafe of its own)."""
    gust = [Gust(axis="y", start_s=16.0, duration_s=6.0, peak_m_s=0.8)]
    sim, rows = hovering("ardupilot", gusts=gust)
    fly(sim, 0.5, 2.5, sp(ve=1.0))
    fly(sim, 2.5, 26.0)  # no setpoint
    t, x = arrays(rows)
    v = np.gradient(x[:, 0], t)
    assert v[(t > 2.0) & (t < 5.45)].min() > 0.9  # still flying the last target until the timeout
    assert v[(t > 5.5) & (t < 7.0)].max() < 0.999  # braking starts at the timeout ...
    assert np.abs(v[t > 7.0]).max() < 0.2  # ... and is over ~1.5 s later
    shaped = sim.autopilot.guided.pos_d  # where the shaped path stopped (the EKF's local frame)
    # 1 m/s from the first setpoint to the timeout (5 s): the ramp up and the braking cancel
    assert shaped[0] - sim.estimator.local(np.zeros(8))[0] == pytest.approx(5.0, abs=0.1)
    settled = x[(t > 15.0) & (t < 16.0), 0:3]
    local = np.array([sim.estimator.local(np.r_[p, np.zeros(5)])[0:3] for p in settled])
    assert np.linalg.norm(local - shaped, axis=1).max() < 0.05
    dev = np.linalg.norm(x[t > 16.0, 0:2] - settled[-1, 0:2], axis=1)
    assert 0.05 < dev.max() < 0.4  # the gust pushes, the position controller holds
    assert dev[-1] < 0.05
    assert sim.autopilot.mode == "GUIDED"
    assert sim.autopilot.armed


def test_shaping_off_is_the_first_order_plant_again() -> None:
    sim, rows = hovering("ardupilot", guided_shaping=False)
    fly(sim, 0.5, 4.5, sp(vn=1.0))
    fly(sim, 4.5, 12.0, sp())
    _, x = arrays(rows)
    assert x[-1, 1] - x[0, 1] == pytest.approx(5.2, abs=0.05)


def test_an_estimator_reset_moves_the_desired_position_with_the_frame() -> None:
    """A flagged EKF reset of 2 m north while holding: the desired position is shifted with it
    (AC_PosControl::handle_ekf_xy_reset), so the copter does not fly 2 m to chase the old point."""
    sim, rows = hovering("ardupilot", estimator_events=((3.0, "reset", 2.0, 0.0, 0.0),))
    fly(sim, 0.5, 8.0, sp())
    _, x = arrays(rows)
    assert np.abs(x[:, 0:2]).max() < 0.05


def test_a_setpoint_acts_on_the_shaped_plant_from_the_first_step_boundary_after_its_arrival() -> None:
    """The cycle timing of test_autopilot.py on the shaped plant: the step in which a north setpoint
    arrives flies the old command; the commands from the next boundary on differ from a twin run
    without it (ModeGuided::run takes the newest target at its next cycle)."""
    runs = []
    for north in (False, True):
        sim, rows = hovering("ardupilot")
        fly(sim, 0.5, 2.0, sp())
        sim.receive(sp(vn=1.0) if north else sp(), 2.004)  # mid-step of [2.00, 2.01] s
        sim.advance(2.035)
        runs.append({round(r.t_s, 2): r.command.copy() for r in rows if r.t_s > 1.995})
    base, moved = runs
    assert moved[2.01] == pytest.approx(base[2.01], abs=1e-12)
    for t in (2.02, 2.03):
        assert moved[t][1] > base[t][1] + 1e-4  # body left = north (yaw 0)


def test_guided_takeoff_climbs_shaped_and_arrives_slowing_down() -> None:
    """NAV_TAKEOFF in GUIDED (AC_AutoTakeoff through the same shaping): the desired climb rate stays
    within the climb speed (1 m/s) and its acceleration within WPNAV_ACCEL_Z, and the copter reaches
    the altitude slowing down (the first-order sim arrived at full climb rate)."""
    speeds = {}
    for shaping in (True, False):
        cfg = Config()
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(
            cfg.sim, autopilot="ardupilot", ekf_noise_pos_m=0.0, auto_disarm_s=0.0, guided_shaping=shaping))
        sim = Simulation(cfg, now=0.0)
        rows: list[TruthRow] = []
        sim.on_row = rows.append
        ap = sim.autopilot
        for c in (cmd(176, 1, 4), cmd(400, 1), cmd(22, 0, 0, 0, 0, 0, 0, 2.0)):
            (ack, *_) = ap.handle(c, 0.0)
            assert ack.msg.result == m.MAV_RESULT_ACCEPTED
        done_at = None
        desired = []
        for k in range(1, 201):
            sim.advance(k * 0.05)
            desired.append((ap.guided.vel_d[2], ap.guided.acc_d[2]))
            if done_at is None and ap.landed_state() == m.MAV_LANDED_STATE_IN_AIR:
                done_at = k * 0.05
        assert done_at is not None
        t, x = arrays(rows)
        w = np.gradient(x[:, 2], t)
        speeds[shaping] = (float(w[np.searchsorted(t, done_at)]), float(x[:, 2].max()), float(x[-1, 2]))
        if shaping:
            vd, ad = np.array(desired).T
            assert vd.max() <= cfg.sim.takeoff_speed_m_s + 1e-9
            assert vd.max() > 0.99 * cfg.sim.takeoff_speed_m_s
            assert np.abs(ad).max() <= cfg.sim.guided_accel_z_m_s2 + 1e-9
    assert speeds[True][0] < 0.35  # slowing down at completion
    assert speeds[False][0] > 1.0  # the first-order takeoff: full climb rate
    # the truth's vertical gain is 1.6 × (1.227 · 1.3) what the shaping assumes; the position
    # controller (P only vertically) keeps the overshoot under 10 cm (first order: 1.6 m/s at 2 m)
    assert speeds[True][1] == pytest.approx(2.0, abs=0.1)
    assert speeds[True][2] == pytest.approx(2.0, abs=0.02)  # ... and it holds the altitude


def test_the_position_error_is_limited_and_the_target_moved_to_within_it() -> None:
    """AC_P_2D::update_all limits the error to inv_sqrt_controller(WPNAV_SPEED, kP, WPNAV_ACCEL)
    (21.25 m at the defaults) and moves the target there; vertically AC_P_1D: 3.625 m up, 1.625 m
    down (WPNAV_SPEED_UP 2.5, WPNAV_SPEED_DN 1.5 m/s, WPNAV_ACCEL_Z 1 m/s²).  A vehicle that lagged
    its targets by more flies back by the limit, not by the whole lag."""
    lim = GuidedLimits()
    assert lim.error_max_xy_m() == pytest.approx(21.25)
    assert lim.error_max_z_m() == pytest.approx((1.625, 3.625))
    g = GuidedVelocityControl(lim)
    g.start(np.zeros(3), np.zeros(3), 0.0)
    g.pos_d = np.array([30.0, 40.0, 10.0])  # 50 m ahead, 10 m above: e.g. held back by a wall of wind
    cmd, _ = g.step(np.zeros(3), 0.0, np.zeros(3), np.zeros(3), 0.0025)
    assert float(np.hypot(g.pos_d[0], g.pos_d[1])) == pytest.approx(21.25)
    assert g.pos_d[0] / g.pos_d[1] == pytest.approx(0.75)  # along the error
    assert g.pos_d[2] == pytest.approx(3.625)
    g.pos_d = np.array([0.0, 0.5, -4.0])  # within the limit across, below it down
    g.step(np.zeros(3), 0.0, np.zeros(3), np.zeros(3), 0.0025)
    assert g.pos_d[1] == pytest.approx(0.5)
    assert g.pos_d[2] == pytest.approx(-1.625)
    assert np.all(np.isfinite(cmd))


def test_a_simulator_stall_does_not_run_the_shaped_path_on_without_the_vehicle() -> None:
    """A loaded machine stalls the real-time simulator; it skips the lost time (Simulation._run_steps),
    in which the truth does not move.  The shaped path must not move either: integrated over the
    whole gap at 1 m/s it ran 2 m ahead of the vehicle, which then flew back to it on the next zero
    velocity (the stale-hold drift of up to 6.3 m in the ArduCopter demo on a loaded machine; a
    real autopilot's 400 Hz loop never skips)."""
    sim, _rows = hovering("ardupilot")
    fly(sim, 0.5, 4.5, sp(vn=1.0))
    y_before = sim.vehicle.state[1]
    pos_d_before = sim.autopilot.guided.pos_d.copy()
    sim.receive(sp(vn=1.0), 6.5)  # 2 s nothing (> Simulation.MAX_CATCH_UP_S): skipped
    sim.advance(6.5)
    assert sim.skipped_s > 1.5
    assert sim.autopilot.guided.pos_d[1] - pos_d_before[1] < 0.1  # not 2 m on
    fly(sim, 6.5, 14.0, sp())  # then zero velocity: it brakes where it is
    flown_after = sim.vehicle.state[1] - y_before
    assert flown_after < 1.0  # braking from 1 m/s at WPNAV_ACCEL: ~0.5 m, not 2.5 m
