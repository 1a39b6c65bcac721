"""Signs and frames end to end through the simulator's bytes: what a setpoint makes the simulated
vehicle do, seen both on the wire (LOCAL_POSITION_NED, ATTITUDE; NED/FRD, as a ground station
decodes them) and in the truth rows (ENU/FLU).  Moved from tests/integration/test_sim_frames.py
onto the virtual clock (tests/unit/virtual_sim.py: the server's link model and routing, no
socket): the same assertions; the simulator over real UDP keeps its smoke in
tests/integration/test_sim_protocol.py."""

from __future__ import annotations

import math

import pytest
from virtual_sim import VirtualSim, hover_config, truth_rows

from mavguide.link.codec import mavlink2 as m


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_body_forward_facing_east_moves_east(autopilot: str) -> None:
    sim = VirtualSim(hover_config(z_m=2.0, yaw_enu_rad=0.0), autopilot=autopilot)
    c = sim.client
    att = c.latest("ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2, abs=1e-6)  # facing east, NED yaw
    before = c.latest("LOCAL_POSITION_NED", 0.1)
    if autopilot == "px4":
        c.stream_setpoints(0.2, 1.0, 0.0, 0.0, 0.0)
        assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
    else:
        assert c.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED
    c.stream_setpoints(2.0, 1.0, 0.0, 0.0, 0.0)  # BODY_NED forward 1 m/s, mask 1479
    after = c.latest("LOCAL_POSITION_NED", 0.1)
    assert after.y - before.y > 1.5  # +E
    assert abs(after.x - before.x) < 0.1
    assert after.z == pytest.approx(before.z, abs=0.05)
    sim.stop()
    rows = truth_rows(sim)
    assert rows[-1]["x_m"] - rows[0]["x_m"] > 1.5  # ENU x = east
    assert abs(rows[-1]["y_m"]) < 0.1
    assert max(r["u_m_s"] for r in rows) > 0.9  # body forward velocity


def test_body_frame_follows_the_vehicle_heading() -> None:
    # facing north-west (ψ_ENU = 3π/4): body forward goes north-west, body right goes north-east
    sim = VirtualSim(hover_config(z_m=2.0, yaw_enu_rad=3 * math.pi / 4), autopilot="px4")
    c = sim.client
    c.stream_setpoints(0.2, 0.0, 1.0, 0.0, 0.0)
    assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
    before = c.latest("LOCAL_POSITION_NED", 0.1)
    c.stream_setpoints(1.5, 0.0, 1.0, 0.0, 0.0)  # body right
    after = c.latest("LOCAL_POSITION_NED", 0.1)
    dn, de = after.x - before.x, after.y - before.y
    assert dn > 0.7
    assert de > 0.7
    assert dn == pytest.approx(de, rel=0.1)


def test_positive_ned_yaw_rate_turns_clockwise() -> None:
    sim = VirtualSim(hover_config(z_m=2.0, yaw_enu_rad=0.0), autopilot="px4")
    c = sim.client
    c.stream_setpoints(0.2, 0.0, 0.0, 0.0, 0.5)
    assert c.set_mode_px4(6).result == m.MAV_RESULT_ACCEPTED
    yaw0 = c.latest("ATTITUDE", 0.1).yaw
    got = c.stream_setpoints(1.5, 0.0, 0.0, 0.0, 0.5)  # +0.5 rad/s NED = clockwise from above
    att = [x for x in got if x.get_type() == "ATTITUDE"][-1]
    assert att.yaw - yaw0 > 0.4  # yaw (0 = north, + toward east) grows
    assert att.yawspeed > 0.4  # FRD body rate, same sign
    sim.stop()
    rows = truth_rows(sim)
    assert rows[-1]["psi_rad"] < -0.4  # ENU ψ (counter-clockwise) falls
    assert min(r["r_rad_s"] for r in rows) < -0.4


def test_local_ned_velocity_is_inertial() -> None:
    # facing east; LOCAL_NED north 1 m/s must go north regardless of heading
    sim = VirtualSim(hover_config(z_m=2.0, yaw_enu_rad=0.0), autopilot="ardupilot")
    c = sim.client
    assert c.set_mode_ardupilot(4).result == m.MAV_RESULT_ACCEPTED
    before = c.latest("LOCAL_POSITION_NED", 0.1)
    c.stream_setpoints(1.5, 1.0, 0.0, -0.5, 0.0, frame=1)  # north, and up 0.5 m/s
    after = c.latest("LOCAL_POSITION_NED", 0.1)
    assert after.x - before.x > 1.0
    assert abs(after.y - before.y) < 0.1
    assert after.z - before.z < -0.4  # NED z down: climbing makes it more negative
    gpi = c.latest("GLOBAL_POSITION_INT", 0.2)
    assert gpi.vx > 80  # cm/s north
    assert gpi.relative_alt > 2300  # mm above home
