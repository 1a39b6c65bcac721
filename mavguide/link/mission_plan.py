"""The vehicle's mission and fence as the daemon's path and obstacles (``reference.source = "mission"``).

:func:`plan_from_mission` turns a downloaded :class:`~mavguide.link.mission.PlanSet` into a
configuration to fly (the base configuration with its ``[reference]`` and obstacles replaced),
or says why it cannot be flown.  Pure.

Geometry.  Every item's latitude/longitude is projected into the estimator's local frame through
the EKF origin as the autopilot projects (:mod:`mavguide.link.geo`); altitudes are AMSL for the
global frames and above home for the relative ones (home's AMSL altitude from HOME_POSITION);
ENU from NED with :mod:`mavguide.link.frames`.  Frames with terrain altitude are refused (no
terrain data here).

Mission.  ArduPilot's item 0 is home (not flown); PX4's item 0 is the first item.  The path
starts at the takeoff point: NAV_TAKEOFF's position (home when it has none) at its altitude, else
home at the first waypoint's altitude; then every position item (NAV_WAYPOINT, NAV_SPLINE_WAYPOINT,
NAV_LOITER_*, NAV_LAND's position, home for NAV_RETURN_TO_LAUNCH), consecutive duplicates dropped.
DO_CHANGE_SPEED (param2 m/s, -1 = unchanged) sets the speed from the last point before it: the
configured path speed v_t is the largest (capped by ``mission.max_speed_m_s``), slower stretches
are :attr:`MissionPlan.speeds`, applied by the loop when the reference reaches them (a run-time
speed change, θ continuous).  DO_JUMP, delays and other commands that would change what the path
is are refused; NAV_LAND / RTL at the end make ``service.on_finish = "land"``.

Fence.  Exclusion circles (MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION) become vertical cylinders of
radius R + margin, exclusion polygons polygonal prisms (a non-convex one as the triangles of its
ear-clipping, each a convex prism: the union keeps the whole polygon out), inclusion circles and
convex inclusion polygons soft boundaries (non-convex inclusions are refused); every fence
obstacle has r_s = ``mission.fence_margin_m``, λ = ``mission.fence_weight`` and
k = ``mission.fence_steepness_per_m`` / (2 r_s).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from mavguide.config import Config, ObstacleConfig, polygon_problem
from mavguide.link.codec import mavlink2
from mavguide.link.frames import ned_to_enu
from mavguide.link.geo import Flavour, to_local_ned
from mavguide.link.mission import MissionItem, PlanSet

__all__ = ["GlobalOrigin", "MissionPlan", "PlanRefused", "fence_obstacles", "plan_from_mission"]

_REL = {mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_AMSL = {mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT}
_TERRAIN = {mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
_NAV_POS = {mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_CMD_NAV_SPLINE_WAYPOINT,
            mavlink2.MAV_CMD_NAV_LOITER_UNLIM, mavlink2.MAV_CMD_NAV_LOITER_TIME,
            mavlink2.MAV_CMD_NAV_LOITER_TURNS, mavlink2.MAV_CMD_NAV_LOITER_TO_ALT}
_IGNORED = {mavlink2.MAV_CMD_DO_SET_HOME, mavlink2.MAV_CMD_DO_LAND_START}


class PlanRefused(ValueError):
    """The mission or fence cannot be flown; the message says why (for the ground station)."""


@dataclass(frozen=True, slots=True)
class GlobalOrigin:
    """The EKF origin (degrees, m AMSL) and home: its AMSL altitude and its local NED position (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    home_alt_m: float
    home_ned_m: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class MissionPlan:
    """What a mission flies: the configuration (path, speed, duration, obstacles), the speed
    schedule ``speeds`` = ((θ (m along the path), v_t (m/s)), …) from the start on, a one-line
    summary, and the digest of the plans it came from."""

    cfg: Config
    speeds: tuple[tuple[float, float], ...]
    summary: str
    digest: str
    n_fence_obstacles: int


def _enu(origin: GlobalOrigin, it: MissionItem, flavour: Flavour, *, home_if_zero: bool = True
         ) -> tuple[float, float, float]:
    """The local ENU position (m) of item ``it``."""
    if it.frame in _TERRAIN:
        raise PlanRefused(f"item {it.seq}: terrain-relative altitude is not supported")
    if it.frame not in _REL | _AMSL:
        raise PlanRefused(f"item {it.seq}: frame {it.frame} is not a global frame")
    alt_amsl = it.alt_m + (origin.home_alt_m if it.frame in _REL else 0.0)
    if home_if_zero and it.lat_deg == 0.0 and it.lon_deg == 0.0:
        n, e = origin.home_ned_m[0], origin.home_ned_m[1]
    else:
        n, e = to_local_ned((origin.lat_deg, origin.lon_deg), it.lat_deg, it.lon_deg, flavour)
    enu = ned_to_enu(np.array([n, e, -(alt_amsl - origin.alt_m)]))
    return float(enu[0]), float(enu[1]), float(enu[2])


def _path(plans: PlanSet, origin: GlobalOrigin, flavour: Flavour, cfg: Config
          ) -> tuple[list[tuple[float, float, float]], list[tuple[int, float]], bool, float | None]:
    """(points, speed changes (index of the point they apply from, m/s), ends with a landing,
    takeoff altitude above home)."""
    items = list(plans.mission)
    if flavour == "ardupilot" and items and items[0].seq == 0:
        items = items[1:]  # ArduPilot: item 0 is home
    if not items:
        raise PlanRefused("the vehicle has no mission")
    home_enu = ned_to_enu(np.asarray(origin.home_ned_m, float))
    points: list[tuple[float, float, float]] = []
    speeds: list[tuple[int, float]] = []
    takeoff_alt: float | None = None
    lands = False
    start_alt: float | None = None
    for it in items:
        cmd = it.command
        if lands:
            raise PlanRefused(f"item {it.seq} ({cmd}) after the mission's landing")
        if cmd == mavlink2.MAV_CMD_NAV_TAKEOFF:
            if points:
                raise PlanRefused(f"item {it.seq}: NAV_TAKEOFF after the first waypoint")
            p = _enu(origin, it, flavour)
            takeoff_alt = p[2] - float(home_enu[2])
            points.append(p)
        elif cmd in _NAV_POS or cmd == mavlink2.MAV_CMD_NAV_LAND:
            if it.lat_deg == 0.0 and it.lon_deg == 0.0 and cmd != mavlink2.MAV_CMD_NAV_LAND:
                raise PlanRefused(f"item {it.seq}: a waypoint without a position")
            p = _enu(origin, it, flavour, home_if_zero=cmd == mavlink2.MAV_CMD_NAV_LAND)
            if cmd == mavlink2.MAV_CMD_NAV_LAND:
                # the path ends above the landing point at the last altitude; the autopilot lands
                last_z = points[-1][2] if points else p[2]
                p = (p[0], p[1], last_z)
                lands = True
            if not points:
                start_alt = p[2]
            points.append(p)
        elif cmd == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            last_z = points[-1][2] if points else float(home_enu[2])
            points.append((float(home_enu[0]), float(home_enu[1]), last_z))
            lands = True
        elif cmd == mavlink2.MAV_CMD_DO_CHANGE_SPEED:
            v = it.params[1]
            if v > 0.0:
                speeds.append((max(len(points) - 1, 0), float(v)))
        elif cmd in _IGNORED:
            continue
        else:
            raise PlanRefused(f"item {it.seq}: command {cmd} is not flown by mavguide (waypoints, "
                              "takeoff, land, RTL and DO_CHANGE_SPEED are)")
    if takeoff_alt is None:
        # no takeoff item: the path starts above home at the first waypoint's altitude
        z0 = start_alt if start_alt is not None else float(home_enu[2])
        points.insert(0, (float(home_enu[0]), float(home_enu[1]), z0))
        speeds = [(i + 1, v) for i, v in speeds]
        takeoff_alt = z0 - float(home_enu[2])
    dedup = [points[0]]
    index = {0: 0}
    for i, p in enumerate(points[1:], start=1):
        if math.dist(p, dedup[-1]) > 1e-3:
            dedup.append(p)
        index[i] = len(dedup) - 1
    if len(dedup) < 2:
        raise PlanRefused("the mission has fewer than two distinct points")
    return dedup, [(index[i], v) for i, v in speeds], lands, takeoff_alt


def _ear_clip(poly: list[tuple[float, float]]) -> list[list[tuple[float, float]]]:
    """Triangles of a simple polygon (ear clipping; either orientation)."""
    pts = list(poly)
    area2 = sum(pts[i][0] * pts[(i + 1) % len(pts)][1] - pts[(i + 1) % len(pts)][0] * pts[i][1]
                for i in range(len(pts)))
    if area2 < 0:
        pts.reverse()
    tris: list[list[tuple[float, float]]] = []
    guard = 0
    while len(pts) > 3 and guard < 10000:
        guard += 1
        n = len(pts)
        for i in range(n):
            a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
            cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
            if cross <= 1e-12:
                continue  # reflex (or flat) vertex: not an ear
            if any(_in_triangle(q, a, b, c) for q in pts if q not in (a, b, c)):
                continue
            tris.append([a, b, c])
            del pts[i]
            break
        else:
            raise PlanRefused("a fence polygon is not simple (its sides cross)")
    tris.append(pts)
    return tris


def _in_triangle(q: tuple[float, float], a: tuple[float, float], b: tuple[float, float],
                 c: tuple[float, float]) -> bool:
    def side(p1: tuple[float, float], p2: tuple[float, float]) -> float:
        return (p2[0] - p1[0]) * (q[1] - p1[1]) - (p2[1] - p1[1]) * (q[0] - p1[0])
    return side(a, b) >= 0 and side(b, c) >= 0 and side(c, a) >= 0


def fence_obstacles(plans: PlanSet, origin: GlobalOrigin, flavour: Flavour, cfg: Config
                    ) -> tuple[ObstacleConfig, ...]:
    """The fence's zones as obstacles (module docstring); raises :class:`PlanRefused`."""
    m = cfg.mission
    margin = m.fence_margin_m

    def xy(it: MissionItem) -> tuple[float, float]:
        n, e = to_local_ned((origin.lat_deg, origin.lon_deg), it.lat_deg, it.lon_deg, flavour)
        return e, n

    def obstacle(shape: str, center: tuple[float, float], r_s: float, **kw: object) -> ObstacleConfig:
        return ObstacleConfig(shape=shape, center_m=(center[0], center[1], 0.0),  # type: ignore[arg-type]
                              safe_radius_m=r_s, weight=m.fence_weight,
                              sharpness=m.fence_steepness_per_m / (2.0 * r_s), **kw)  # type: ignore[arg-type]

    out: list[ObstacleConfig] = []
    items = list(plans.fence)
    i = 0
    while i < len(items):
        it = items[i]
        cmd = it.command
        if cmd == mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION:
            out.append(obstacle("cylinder", xy(it), it.params[0] + margin))
        elif cmd == mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION:
            if it.params[0] <= margin:
                raise PlanRefused(f"fence item {it.seq}: an inclusion circle of {it.params[0]:g} m is "
                                  f"no larger than the margin {margin:g} m")
            out.append(obstacle("cylinder", xy(it), margin, inclusion=True, radius_m=it.params[0]))
        elif cmd in (mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                     mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION):
            n = round(it.params[0])
            run = items[i: i + n]
            if n < 3 or len(run) < n:
                raise PlanRefused(f"fence item {it.seq}: a polygon of {n} vertices")
            poly = [xy(r) for r in run]
            inclusion = cmd == mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
            pieces = [poly] if not polygon_problem(tuple(poly)) else (
                [] if inclusion else _ear_clip(poly))
            if not pieces:
                raise PlanRefused(f"fence item {it.seq}: a non-convex inclusion polygon (not supported: "
                                  "the soft boundary needs a convex zone)")
            for piece in pieces:
                cx = sum(p[0] for p in piece) / len(piece)
                cy = sum(p[1] for p in piece) / len(piece)
                rel = tuple((p[0] - cx, p[1] - cy) for p in piece)
                out.append(obstacle("polygon", (cx, cy), margin, vertices_m=rel, inclusion=inclusion))
            i += n
            continue
        elif cmd != mavlink2.MAV_CMD_NAV_FENCE_RETURN_POINT:
            raise PlanRefused(f"fence item {it.seq}: command {cmd} is not a fence item")
        i += 1
    return tuple(out)


def plan_from_mission(cfg: Config, plans: PlanSet, origin: GlobalOrigin, flavour: Flavour) -> MissionPlan:
    """The configuration that flies ``plans`` (module docstring); raises :class:`PlanRefused`."""
    m = cfg.mission
    points, changes, lands, takeoff_alt = _path(plans, origin, flavour, cfg)
    cap = m.max_speed_m_s if m.max_speed_m_s is not None else 0.8 * cfg.controller.u_max
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.asarray(points), axis=0), axis=1))])
    schedule: list[tuple[float, float]] = []
    v0 = min(m.speed_m_s, cap)
    for idx, v in changes:
        theta = float(chord[idx])
        v = min(v, cap)
        if schedule and abs(schedule[-1][0] - theta) < 1e-9:
            schedule[-1] = (theta, v)
        elif not schedule and theta <= 1e-9:
            v0 = v
        else:
            schedule.append((theta, v))
    v_max = max([v0, *[v for _t, v in schedule]])
    length = float(chord[-1])
    fence = fence_obstacles(plans, origin, flavour, cfg) if m.fence else ()
    ref = dataclasses.replace(cfg.reference, path="spline", waypoints_m=tuple(points), speed=v_max,
                              origin="absolute", duration_s=length / v_max, source="mission")
    svc = cfg.service
    if takeoff_alt is not None and takeoff_alt > 0.1:
        svc = dataclasses.replace(svc, takeoff_alt_m=takeoff_alt)
    if lands:
        svc = dataclasses.replace(svc, on_finish="land")
    out = dataclasses.replace(cfg, reference=ref, service=svc, obstacles=(*cfg.obstacles, *fence),
                              source=f"{cfg.source} + the vehicle's mission")
    speeds = ((0.0, v0), *schedule) if v0 != v_max or schedule else ()
    summary = (f"mission: {len(points)} points, {length:.1f} m, {v_max:g} m/s"
               + (f" ({len(schedule)} speed change(s))" if schedule else "")
               + (f", fence: {len(fence)} obstacle(s)" if fence else ""))
    return MissionPlan(out, tuple(speeds), summary, plans.digest, len(fence))
