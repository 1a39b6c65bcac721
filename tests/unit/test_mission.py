"""The mission protocol: the simulator's server (PX4's MavlinkMissionManager rules), the daemon's
client (timeouts, retries, never a half-downloaded plan) and the plan built from a mission
(projection through the EKF origin, altitudes, speeds, fence obstacles).  Frames are real MAVLink
2 through the codec; time is virtual."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from mavguide.config import from_dict
from mavguide.control.obstacles import clearance
from mavguide.control.reference import build_reference
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.geo import to_global, to_local_ned
from mavguide.link.mission import MissionClient, MissionItem, PlanSet
from mavguide.link.mission_plan import GlobalOrigin, PlanRefused, plan_from_mission
from mavguide_sim.mission import RETRY_S, TIMEOUT_S, MissionServer, MissionStore

m = mavlink2
GCS = MavlinkCodec(255, 190)
COMP = MavlinkCodec(1, 191)
VEH = MavlinkCodec(1, 1)
ORIGIN = (47.397742, 8.545594)


def _wire(codec: MavlinkCodec, msg: Any) -> Any:
    (out,) = MavlinkCodec(9, 9).feed(codec.encode(msg))
    return out


def _item(seq: int, cmd: int, lat: float, lon: float, alt: float, *, frame: int = 6, p1: float = 0.0,
          p2: float = 0.0, mt: int = 0) -> Any:
    return m.MAVLink_mission_item_int_message(1, 1, seq, frame, cmd, 0, 1, p1, p2, 0, 0,
                                              round(lat * 1e7), round(lon * 1e7), alt, mt)


def _upload(server: MissionServer, items: list[Any], mt: int, t: float = 0.0) -> tuple[int, float]:
    """A ground station uploads ``items``: (the final MISSION_ACK's result, time)."""
    out = server.handle(_wire(GCS, m.MAVLink_mission_count_message(1, 1, len(items), mt)), t)
    while True:
        reqs = [o.msg for o in out if o.msg.get_type() == "MISSION_REQUEST_INT"]
        acks = [o.msg for o in out if o.msg.get_type() == "MISSION_ACK"]
        if acks:
            return int(acks[0].type), t
        assert len(reqs) == 1
        t += 0.01
        out = server.handle(_wire(GCS, items[reqs[0].seq]), t)


def _fly_client(client: MissionClient, server: MissionServer, t: float, until: float,
                drop: Any = None) -> float:
    """Run client and server against each other on a virtual clock (``drop(msg)``: lose it)."""
    pending: list[Any] = []
    while t < until:
        pending += client.poll(t)
        replies = []
        for msg in pending:
            if drop is not None and drop(msg):
                continue
            replies += [o.msg for o in server.handle(_wire(COMP, msg), t)]
        pending = []
        for r in replies:
            if drop is not None and drop(r):
                continue
            pending += client.handle(_wire(VEH, r), t)
        server.poll(t)
        t += 0.05
    return t


def test_upload_is_requested_in_order_checked_and_stored_at_once() -> None:
    store = MissionStore()
    s = MissionServer(store, 1, 0.0)
    items = [_item(i, 16, 47.39 + i * 1e-4, 8.54, 5.0) for i in range(4)]
    result, _t = _upload(s, items, 0)
    assert result == m.MAV_MISSION_ACCEPTED
    assert [it.seq for it in store.plans[0]] == [0, 1, 2, 3]
    assert store.plan_id[0] == 1
    # a refused plan leaves the old one: a local frame for a waypoint
    bad = [_item(0, 16, 47.39, 8.54, 5.0), _item(1, 16, 47.39, 8.54, 5.0, frame=1)]
    assert _upload(s, bad, 0)[0] == m.MAV_MISSION_UNSUPPORTED_FRAME
    assert len(store.plans[0]) == 4
    # fence: a polygon whose vertex count disagrees, then a good one
    poly = [_item(i, 5002, 47.39, 8.54 + i * 1e-4, 0.0, p1=4, mt=1) for i in range(3)]
    assert _upload(s, poly, 1)[0] == m.MAV_MISSION_INVALID_PARAM1
    poly = [_item(i, 5002, 47.39 + (i // 2) * 1e-4, 8.54 + (i % 2) * 1e-4, 0.0, p1=4, mt=1) for i in range(4)]
    assert _upload(s, poly, 1)[0] == m.MAV_MISSION_ACCEPTED
    assert len(store.plans[1]) == 4
    assert len(store.plans[0]) == 4  # the mission untouched


def test_upload_rerequests_a_lost_item_and_times_out_a_silent_partner() -> None:
    s = MissionServer(MissionStore(), 1, 0.0)
    out = s.handle(_wire(GCS, m.MAVLink_mission_count_message(1, 1, 2, 0)), 0.0)
    assert [o.msg.seq for o in out] == [0]
    early = [o.msg for o in s.poll(RETRY_S / 2) if o.msg.get_type() == "MISSION_REQUEST_INT"]
    assert early == []  # not yet: the retry timeout has not passed
    again = [o.msg for o in s.poll(RETRY_S + 0.01) if o.msg.get_type() == "MISSION_REQUEST_INT"]
    assert [r.seq for r in again] == [0]  # the item did not come: asked again
    # another peer may not upload meanwhile
    other = MavlinkCodec(254, 190)
    busy = s.handle(_wire(other, m.MAVLink_mission_count_message(1, 1, 1, 0)), 0.5)
    assert [o.msg.type for o in busy] == [m.MAV_MISSION_ERROR]
    s.poll(TIMEOUT_S + 0.1)
    assert s.counters["timeouts"] == 1
    assert s.store.plans[0] == ()  # nothing stored from the abandoned upload


def test_client_downloads_both_plans_whole_and_survives_loss() -> None:
    store = MissionStore()
    s = MissionServer(store, 1, 0.0)
    _upload(s, [_item(i, 16, 47.39 + i * 1e-4, 8.54, 5.0) for i in range(5)], 0)
    _upload(s, [_item(0, 5004, 47.3901, 8.5401, 0.0, p1=3.0, mt=1)], 1)
    c = MissionClient(1, 191, timeout_s=0.5, retries=5, check_s=100.0)
    lost = {"n": 0}

    def drop(msg: Any) -> bool:  # lose every third mission message
        if msg.get_type().startswith("MISSION_") and msg.get_type() != "MISSION_CURRENT":
            lost["n"] += 1
            return lost["n"] % 3 == 0
        return False

    _fly_client(c, s, 1.0, 30.0, drop)
    plans = c.take_new()
    assert plans is not None
    assert [it.seq for it in plans.mission] == [0, 1, 2, 3, 4]
    assert plans.fence[0].command == 5004
    assert c.retried > 0
    assert c.take_new() is None  # once
    # the vehicle goes silent mid-download: the round fails, nothing half is handed out
    c2 = MissionClient(1, 191, timeout_s=0.5, retries=2, check_s=100.0)
    seen = {"items": 0}

    def cut(msg: Any) -> bool:
        if msg.get_type() == "MISSION_ITEM_INT":
            seen["items"] += 1
            return seen["items"] > 2
        return False

    _fly_client(c2, s, 1.0, 10.0, cut)
    assert c2.take_new() is None
    assert c2.failures == 1
    assert any("mission download failed: no item 2 of 5" in t for _lvl, t in c2.events)


def test_client_notices_a_changed_plan() -> None:
    store = MissionStore()
    s = MissionServer(store, 1, 0.0)
    _upload(s, [_item(i, 16, 47.39 + i * 1e-4, 8.54, 5.0) for i in range(3)], 0)
    c = MissionClient(1, 191, timeout_s=0.5, check_s=3.0, fence=False)
    t = _fly_client(c, s, 0.0, 2.0)
    first = c.take_new()
    assert first is not None
    _upload(s, [_item(i, 16, 47.39 + i * 1e-4, 8.541, 5.0) for i in range(3)], 0, t)  # same count, moved
    _fly_client(c, s, t, t + 4.0)
    second = c.take_new()
    assert second is not None
    assert second.digest != first.digest


# --------------------------------------------------------------------------- the plan

HOME_NED = (4.0, -3.0, 0.6)  # the simulator's defaults: home is not the EKF origin, ground z not 0


def _origin(flavour: str) -> GlobalOrigin:
    return GlobalOrigin(ORIGIN[0], ORIGIN[1], 488.0, 488.0 - 0.6, HOME_NED)


def _mi(seq: int, cmd: int, de: float = 0.0, dn: float = 0.0, alt: float = 0.0, *, frame: int = 6,
        p1: float = 0.0, p2: float = 0.0, flavour: str = "px4", zero: bool = False) -> MissionItem:
    """An item at (de, dn) m east/north of home, projected as the flavour does."""
    if zero:
        lat, lon = 0.0, 0.0
    else:
        lat, lon = to_global(ORIGIN, HOME_NED[0] + dn, HOME_NED[1] + de, flavour)  # type: ignore[arg-type]
    return MissionItem(seq, frame, cmd, (p1, p2, 0.0, 0.0), lat, lon, alt)


CFG = from_dict({"controller": {"u_max": 1.0}})


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_mission_becomes_a_spline_in_the_local_frame_through_the_origin(flavour: str) -> None:
    items = [_mi(0, 22, alt=2.0, zero=True, flavour=flavour), _mi(1, 178, p1=1, p2=0.6, frame=2, zero=True),
             _mi(2, 16, 5.0, 0.0, 2.0, flavour=flavour), _mi(3, 16, 5.0, 5.0, 3.0, flavour=flavour),
             _mi(4, 16, 0.0, 5.0, 494.0, frame=5, flavour=flavour)]  # AMSL: 494 − 488 = 6 m up
    if flavour == "ardupilot":
        items = [_mi(0, 16, flavour=flavour), *[dataclasses.replace(it, seq=it.seq + 1) for it in items]]
    plan = plan_from_mission(CFG, PlanSet(tuple(items), ()), _origin(flavour), flavour)  # type: ignore[arg-type]
    wp = np.asarray(plan.cfg.reference.waypoints_m)
    home_enu = np.array([HOME_NED[1], HOME_NED[0], -HOME_NED[2]])
    expected = home_enu + np.array([[0, 0, 2.0], [5, 0, 2.0], [5, 5, 3.0], [0, 5, 6.6]])
    np.testing.assert_allclose(wp, expected, atol=2e-3)
    assert plan.cfg.reference.path == "spline"
    assert plan.cfg.reference.origin == "absolute"
    assert plan.cfg.reference.speed == pytest.approx(0.6)
    length = float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
    assert plan.cfg.reference.duration_s == pytest.approx(length / 0.6)
    assert plan.cfg.service.takeoff_alt_m == pytest.approx(2.0)
    ref = build_reference(plan.cfg.reference)
    np.testing.assert_allclose(ref.position(0.0), expected[0], atol=2e-3)  # S(0): the takeoff point


def test_projection_matches_the_stacks_and_differs_between_them() -> None:
    for fl in ("px4", "ardupilot"):
        lat, lon = to_global(ORIGIN, 800.0, -600.0, fl)  # type: ignore[arg-type]
        n, e = to_local_ned(ORIGIN, lat, lon, fl)  # type: ignore[arg-type]
        assert (n, e) == pytest.approx((800.0, -600.0), abs=1e-6)
    lat, lon = to_global(ORIGIN, 800.0, -600.0, "px4")
    n, e = to_local_ned(ORIGIN, lat, lon, "ardupilot")
    assert 0.5 < math.hypot(n - 800.0, e + 600.0) < 5.0  # 1 km: the flavour matters by metres


def test_speed_schedule_landing_and_refusals() -> None:
    items = (_mi(0, 16, 2.0, 0.0, 2.0), _mi(1, 178, p1=1, p2=0.3, frame=2, zero=True),
             _mi(2, 16, 6.0, 0.0, 2.0), _mi(3, 178, p1=1, p2=5.0, frame=2, zero=True),
             _mi(4, 16, 6.0, 4.0, 2.0), _mi(5, 21, 6.0, 8.0, 0.0))
    plan = plan_from_mission(CFG, PlanSet(items, ()), _origin("px4"), "px4")
    # start: home at the first waypoint's altitude; v_t = the largest speed, capped at 0.8·u_max
    assert plan.cfg.reference.speed == pytest.approx(0.8)
    assert plan.speeds[0] == (0.0, pytest.approx(0.5))  # mission.speed_m_s until the first change
    assert [v for _th, v in plan.speeds[1:]] == pytest.approx([0.3, 0.8])
    assert plan.cfg.service.on_finish == "land"
    assert plan.cfg.reference.waypoints_m[-1][2] == pytest.approx(plan.cfg.reference.waypoints_m[-2][2])
    for bad, why in [
        ((_mi(0, 16, 2, 0, 2), _mi(1, 177, zero=True, frame=2)), "not flown"),  # DO_JUMP
        ((_mi(0, 16, 2, 0, 2, frame=10),), "terrain"),
        ((_mi(0, 16, 2, 0, 2, frame=1),), "not a global frame"),
        ((), "no mission"),
    ]:
        with pytest.raises(PlanRefused, match=why):
            plan_from_mission(CFG, PlanSet(bad, ()), _origin("px4"), "px4")


def test_fence_zones_become_obstacles_with_the_margin() -> None:
    mission = (_mi(0, 16, 0.0, 0.0, 2.0), _mi(1, 16, 10.0, 0.0, 2.0))
    square = [(4.0, -1.0), (6.0, -1.0), (6.0, 1.0), (4.0, 1.0)]
    ell = [(0.0, 3.0), (4.0, 3.0), (4.0, 4.0), (1.0, 4.0), (1.0, 7.0), (0.0, 7.0)]  # non-convex
    fence = [_mi(0, 5004, 8.0, 0.0, p1=0.7)]
    fence += [_mi(1 + i, 5002, de, dn, p1=4) for i, (de, dn) in enumerate(square)]
    fence += [_mi(5 + i, 5002, de, dn, p1=6) for i, (de, dn) in enumerate(ell)]
    fence += [_mi(11, 5003, 0.0, 0.0, p1=30.0)]
    plan = plan_from_mission(CFG, PlanSet(mission, tuple(fence)), _origin("px4"), "px4")
    obs = plan.cfg.obstacles
    margin = CFG.mission.fence_margin_m
    circle, sq = obs[0], obs[1]
    assert circle.shape == "cylinder"
    assert circle.safe_radius_m == pytest.approx(0.7 + margin)
    assert sq.shape == "polygon"
    assert sq.safe_radius_m == pytest.approx(margin)
    assert sq.sharpness == pytest.approx(CFG.mission.fence_steepness_per_m / (2 * margin))
    triangles = [o for o in obs[2:] if o.shape == "polygon"]
    assert len(triangles) == 4  # the L's six vertices: four ears
    inc = obs[-1]
    assert inc.inclusion
    assert inc.radius_m == pytest.approx(30.0)
    home_enu = np.array([HOME_NED[1], HOME_NED[0], 0.0])
    # points inside each zone are inside its obstacle's safety region, points well outside are clear
    assert clearance(home_enu + np.array([5.0, 0.0, 0.0]), [sq]) < -margin
    assert clearance(home_enu + np.array([8.0, 0.0, 0.0]), [circle]) < 0
    inside_l = home_enu + np.array([0.5, 6.0, 0.0])  # in the L's long arm
    assert min(clearance(inside_l, [t]) for t in triangles) < -margin + 0.1
    outside_l = home_enu + np.array([3.0, 6.0, 0.0])  # in the L's notch
    assert all(clearance(outside_l, [t]) > 0.5 for t in triangles)
    assert clearance(home_enu, [inc]) == pytest.approx(30.0 - margin, abs=0.05)
    bad = tuple(_mi(i, 5001, de, dn, p1=6) for i, (de, dn) in enumerate(ell))
    with pytest.raises(PlanRefused, match="non-convex inclusion"):
        plan_from_mission(CFG, PlanSet(mission, bad), _origin("px4"), "px4")


def test_ardupilot_item_0_reads_back_as_home() -> None:
    """ArduPilot keeps home in the mission's slot 0: whatever was uploaded there comes back as the
    current home (GLOBAL frame, AMSL); the plan builder skips it (PX4's item 0 is flown)."""
    home = (473977420, 85455940, 487.4)
    s = MissionServer(MissionStore(), 1, 0.0, home=lambda: home)
    _upload(s, [_item(i, 22 if i == 0 else 16, 47.39 + i * 1e-4, 8.54, 5.0) for i in range(3)], 0)
    c = MissionClient(1, 191, timeout_s=0.5, check_s=100.0, fence=False)
    _fly_client(c, s, 0.0, 2.0)
    plans = c.take_new()
    assert plans is not None
    first = plans.mission[0]
    assert (first.command, first.frame) == (m.MAV_CMD_NAV_WAYPOINT, m.MAV_FRAME_GLOBAL)
    assert (first.lat_deg, first.lon_deg, first.alt_m) == pytest.approx((47.397742, 8.545594, 487.4))
    assert plans.mission[1].command == 16  # the rest as uploaded
