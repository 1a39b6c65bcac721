"""``reference.source = "mission"`` through the daemon's real loop on a virtual clock: the loop
downloads the plans from the simulator's real mission server (its frames through the codec),
never flies before a whole plan is built and swapped in, and never swaps or flies a plan that
changes during the flight."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from mavguide.control.guidance import Guidance
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.geo import to_global
from mavguide.link.mission_plan import MissionPlan
from mavguide_sim.mission import MissionServer, MissionStore
from tests.unit.test_loop import ARMED, PX4_OFFBOARD, Bench, config

m = mavlink2
ORIGIN = (47.397742, 8.545594, 488.0)
HOME_NED = (0.5, -0.2, 0.0)  # the bench's vehicle hovers 1 m above home (its pos_ned z = -1)
GCS = MavlinkCodec(255, 190)


def _ll(de: float, dn: float) -> tuple[float, float]:
    return to_global(ORIGIN[:2], HOME_NED[0] + dn, HOME_NED[1] + de, "px4")


def _mission(offset_e: float = 0.0, slow_from: int | None = None) -> list[Any]:
    """Takeoff, three waypoints; ``slow_from``: a DO_CHANGE_SPEED to 0.2 m/s after that waypoint."""
    pts = [(3.0 + offset_e, 0.0), (3.0 + offset_e, 3.0), (0.0, 3.0)]
    items = [m.MAVLink_mission_item_int_message(1, 1, 0, 6, 22, 0, 1, 0, 0, 0, 0, 0, 0, 1.0, 0)]
    for i, (de, dn) in enumerate(pts):
        lat, lon = _ll(de, dn)
        items.append(m.MAVLink_mission_item_int_message(1, 1, len(items), 6, 16, 0, 1, 0, 0, 0, 0,
                                                        round(lat * 1e7), round(lon * 1e7), 1.0, 0))
        if slow_from == i + 1:
            items.append(m.MAVLink_mission_item_int_message(1, 1, len(items), 2, 178, 0, 1, 1, 0.2, -1, 0,
                                                            0, 0, 0.0, 0))
    return items


def _upload(server: MissionServer, items: list[Any], mt: int, t: float) -> None:
    rx = MavlinkCodec(9, 9)

    def wire(msg: Any) -> Any:
        (out,) = rx.feed(GCS.encode(msg))
        return out

    out = server.handle(wire(m.MAVLink_mission_count_message(1, 1, len(items), mt)), t)
    while not any(o.msg.get_type() == "MISSION_ACK" for o in out):
        (req,) = [o.msg for o in out if o.msg.get_type() == "MISSION_REQUEST_INT"]
        out = server.handle(wire(items[req.seq]), t)
    assert [o.msg.type for o in out] == [m.MAV_MISSION_ACCEPTED]


class MissionBench(Bench):
    """The loop's bench with the simulator's mission server answering for the vehicle."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(config(reference={"source": "mission", "max_start_distance_m": 2.0},
                                horizon={"adaptive": False}), **kw)
        self.store = MissionStore()
        self.server = MissionServer(self.store, 1, self.t)
        self.drop: Any = None  # drop(msg) -> True: the vehicle's answer is lost
        self.announced: list[str] = []

    def take(self, transmits: Any) -> list[Any]:
        msgs = super().take(transmits)
        rx = MavlinkCodec(9, 9)
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "STATUSTEXT":
                self.announced.append(msg.text)
            if mtype.startswith("MISSION_"):
                (wire,) = rx.feed(MavlinkCodec(1, 191).encode(msg))
                for o in self.server.handle(wire, self.t):
                    if self.drop is None or not self.drop(o.msg):
                        self.send(o.msg)
            elif mtype == "COMMAND_LONG" and msg.command == m.MAV_CMD_REQUEST_MESSAGE:
                if msg.param1 == m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                    self.send(m.MAVLink_gps_global_origin_message(
                        round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7), round(ORIGIN[2] * 1e3), 0))
                elif msg.param1 == m.MAVLINK_MSG_ID_HOME_POSITION:
                    self.send(m.MAVLink_home_position_message(
                        round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7), round(ORIGIN[2] * 1e3), *HOME_NED,
                        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0))
        return msgs

    def send(self, msg: Any, addr: tuple[str, int] = ("127.0.0.1", 14580), codec: MavlinkCodec | None = None
             ) -> None:
        """The vehicle's frame to the loop, and the loop's immediate answers back to the vehicle."""
        self.take(self.loop.datagram_received((codec or self.tx).encode(msg), addr, self.t))

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / 0.1)):
            if round(self.t * 10) % 10 == 0:
                self.heartbeat()
            self.step()

    def build(self, plan: MissionPlan) -> None:
        """What the shell does: the worker's and the loop's controllers of the plan, then plan_ready."""
        self.worker = Guidance(plan.cfg)
        self.loop.plan_ready(plan, Guidance(plan.cfg, controller="lbsc"), self.t)


def test_nothing_flies_before_a_whole_plan_is_built_and_then_its_path_does() -> None:
    b = MissionBench()
    b.loop.worker_ready(b.t)
    b.heartbeat()
    b.run(2.0)
    assert "no mission" in b.loop.companion.plan_pending
    _upload(b.server, _mission(), 0, b.t)
    b.run(6.0)  # the next check finds it
    plan = b.loop.take_plan_request()
    assert plan is not None
    assert b.loop.take_plan_request() is None  # handed out once
    assert "being built" in b.loop.companion.plan_pending
    assert "4 points" in "".join(b.announced)
    # the pilot selects OFFBOARD before the solvers are there: refused, never a command
    early = MissionBench()
    early.loop.worker_ready(early.t)
    early.heartbeat()
    _upload(early.server, _mission(), 0, early.t)
    early.run(1.0)
    assert early.loop.take_plan_request() is not None
    early.mode, early.base = PX4_OFFBOARD, ARMED
    early.heartbeat()
    _msgs, _end, job = early.step()
    assert job is None
    assert str(early.loop.companion.phase) == "refused"
    assert "still being built" in early.loop.companion.reason
    # the real one: built, swapped in, then the pilot engages and the path is the mission's
    b.build(plan)
    assert b.loop.companion.plan_pending == ""
    b.mode, b.base = PX4_OFFBOARD, ARMED
    b.heartbeat()
    jobs = []
    for _ in range(5):
        _msgs, _end, job = b.step()
        assert job is not None
        jobs.append(job)
    ref = b.loop.lbsc.reference
    home_enu = np.array([HOME_NED[1], HOME_NED[0], -HOME_NED[2]])
    np.testing.assert_allclose(ref.position(0.0), home_enu + np.array([0.0, 0.0, 1.0]), atol=1e-3)
    np.testing.assert_allclose(plan.cfg.reference.waypoints_m[1], home_enu + np.array([3.0, 0.0, 1.0]),
                               atol=2e-3)
    assert jobs[0].x[0:3] == pytest.approx((-0.2, 0.5, 1.0), abs=1e-6)  # absolute: no translation


def test_a_half_downloaded_plan_is_never_used() -> None:
    b = MissionBench()
    b.loop.worker_ready(b.t)
    b.heartbeat()
    _upload(b.server, _mission(), 0, b.t)
    n = {"items": 0}

    def cut(msg: Any) -> bool:  # the link drops every item after the second
        if msg.get_type() == "MISSION_ITEM_INT":
            n["items"] += 1
            return n["items"] > 2
        return False

    b.drop = cut
    b.run(15.0)
    assert b.loop.take_plan_request() is None
    assert b.loop.mission is not None
    assert b.loop.mission.client is not None
    assert b.loop.mission.client.failures >= 1
    assert "not downloaded" in b.loop.companion.plan_pending
    assert "mission download failed" in "".join(b.announced)


def test_a_plan_changed_in_flight_is_announced_and_not_flown() -> None:
    b = MissionBench()
    b.loop.worker_ready(b.t)
    b.heartbeat()
    _upload(b.server, _mission(), 0, b.t)
    b.run(1.0)
    plan = b.loop.take_plan_request()
    assert plan is not None
    b.build(plan)
    b.mode, b.base = PX4_OFFBOARD, ARMED
    b.heartbeat()
    b.run(2.0)
    waypoints = b.loop.cfg.reference.waypoints_m
    _upload(b.server, _mission(offset_e=2.0), 0, b.t)  # moved in flight
    b.run(7.0)
    assert b.loop.take_plan_request() is None
    assert b.loop.cfg.reference.waypoints_m == waypoints
    assert "changed in flight: not flown" in "".join(b.announced)  # the chunks of one text
    assert str(b.loop.companion.phase) == "guiding"


def test_do_change_speed_slows_the_reference_where_the_mission_says() -> None:
    """The mission's speed is 0.5 m/s (mission.speed_m_s) until waypoint 1 (3 m along the path),
    then DO_CHANGE_SPEED 0.2 m/s: the loop's timing law changes there (θ continuous), not before."""
    b = MissionBench()
    b.loop.worker_ready(b.t)
    b.heartbeat()
    _upload(b.server, _mission(slow_from=1), 0, b.t)
    b.run(1.0)
    plan = b.loop.take_plan_request()
    assert plan is not None
    assert plan.cfg.reference.speed == pytest.approx(0.5)
    assert [v for _th, v in plan.speeds] == pytest.approx([0.5, 0.2])
    theta_slow = plan.speeds[1][0]
    assert theta_slow == pytest.approx(3.0, abs=0.01)
    b.build(plan)
    b.mode, b.base = PX4_OFFBOARD, ARMED
    b.heartbeat()
    speeds = []
    for _ in range(120):
        if round(b.t * 10) % 10 == 0:
            b.heartbeat()
        b.step()
        t_ref = b.loop.reference_time_s(b.t)
        speeds.append((b.loop.params.theta(t_ref), b.loop.params.speed))
    before = [v for th, v in speeds if th < theta_slow - 0.1]
    after = [v for th, v in speeds if th > theta_slow + 0.1]
    assert before
    assert after
    assert set(before) == {0.5}
    assert all(v == pytest.approx(0.2) for v in after)
    thetas = [th for th, _v in speeds]
    assert max(np.diff(thetas)) < 0.5 * 0.1 + 1e-9  # θ never jumps at the change
