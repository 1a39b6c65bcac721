"""``reference.source = "mission"`` in the loop: download, origin, plan, speed schedule.  Pure.

:class:`MissionSource` is what :class:`~mavguide.link.loop.GuidanceLoop` composes for a mission
flight: the :class:`~mavguide.link.mission.MissionClient` (downloads), the EKF origin and home
(GPS_GLOBAL_ORIGIN and HOME_POSITION, requested with MAV_CMD_REQUEST_MESSAGE until they come),
the plan built from a complete download (:func:`~mavguide.link.mission_plan.plan_from_mission`)
and the speed schedule of the plan being flown.

Safety: a plan is only ever built from a complete download, and only handed over (to be built
into solvers off the event loop, then swapped in by the loop) while the companion is not
guiding.  A plan that changes during a flight is downloaded and announced (STATUSTEXT WARNING)
but not flown: the plan in use stays until the flight is over (no jump of the reference).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from mavguide.config import Config
from mavguide.link.codec import mavlink2
from mavguide.link.mission import MissionClient, PlanSet
from mavguide.link.mission_plan import GlobalOrigin, MissionPlan, PlanRefused, plan_from_mission

__all__ = ["MissionSource"]

REQUEST_PERIOD_S = 2.0


class MissionSource:
    """The vehicle's plans as the daemon's path (see the module docstring)."""

    def __init__(self, cfg: Config, component_id: int) -> None:
        self.cfg = cfg  # the configuration the plans are built on (the user's)
        self.component_id = component_id
        self.client: MissionClient | None = None
        self.flavour: Literal["px4", "ardupilot"] = "px4"
        self.system_id = 0
        self._origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN (deg, deg, m AMSL)
        self._home: tuple[float, float, float, tuple[float, float, float]] | None = None
        self._asked_s = -math.inf
        self._plans: PlanSet | None = None  # the latest complete download not yet built
        self.request: MissionPlan | None = None  # built config waiting for the shell
        self.building: MissionPlan | None = None  # handed to the shell, its solvers being built
        self.flying: MissionPlan | None = None  # the plan the loop flies (swapped in)
        self.refused = ""
        self._empty = False  # the last download had no mission items
        self.events: list[tuple[str, str]] = []  # (level, text) to log and announce

    # ------------------------------------------------------------------ state

    @property
    def pending(self) -> str:
        """Why nothing can be flown yet ("" when a plan is in use)."""
        if self.flying is not None:
            return ""
        if self.refused:
            return self.refused if self._empty else f"the vehicle's mission cannot be flown: {self.refused}"
        if self.request is not None or self.building is not None:
            return "the mission's solvers are still being built"
        if self.client is None or self.client.latest is None:
            return "the vehicle's mission is not downloaded yet"
        return "waiting for the vehicle's EKF origin and home to place the mission"

    def origin(self) -> GlobalOrigin | None:
        """The EKF origin and home, once both are known (the origin from HOME_POSITION's local
        position when the vehicle sends no GPS_GLOBAL_ORIGIN)."""
        if self._home is None:
            return None
        lat_h, lon_h, alt_h, ned = self._home
        if self._origin is not None:
            lat0, lon0, alt0 = self._origin
        else:
            from mavguide.link.geo import to_global

            lat0, lon0 = to_global((lat_h, lon_h), -ned[0], -ned[1], self.flavour)
            alt0 = alt_h + ned[2]
        return GlobalOrigin(lat0, lon0, alt0, alt_h, ned)

    # ------------------------------------------------------------------ events

    def vehicle(self, system_id: int, flavour: Literal["px4", "ardupilot"]) -> None:
        """The vehicle is known: downloads can start."""
        if self.client is None:
            m = self.cfg.mission
            self.system_id = system_id
            self.flavour = flavour
            self.client = MissionClient(system_id, self.component_id, timeout_s=m.timeout_s,
                                        retries=m.retries, check_s=m.check_s, fence=m.fence)

    def handle(self, msg: Any, now_s: float) -> list[Any]:
        """A message from the vehicle's autopilot; returns what to send."""
        mtype = msg.get_type()
        if mtype == "GPS_GLOBAL_ORIGIN":
            self._origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            return []
        if mtype == "HOME_POSITION":
            self._home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3,
                          (float(msg.x), float(msg.y), float(msg.z)))
            return []
        return self.client.handle(msg, now_s) if self.client is not None else []

    def poll(self, now_s: float, guiding: bool) -> list[Any]:
        """Timers: the downloads, the origin/home requests, a new plan when one is complete."""
        if self.client is None:
            return []
        out = self.client.poll(now_s)
        self.events += self.client.events
        self.client.events.clear()
        if (self._origin is None or self._home is None) and now_s - self._asked_s >= REQUEST_PERIOD_S:
            self._asked_s = now_s
            for mid, have in ((mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, self._origin),
                              (mavlink2.MAVLINK_MSG_ID_HOME_POSITION, self._home)):
                if have is None:
                    out.append(mavlink2.MAVLink_command_long_message(
                        self.system_id, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mid, 0, 0, 0, 0, 0, 0))
        new = self.client.take_new()
        if new is not None:
            self._plans = new
        origin = self.origin()
        if self._plans is None or origin is None or self.request is not None or self.building is not None:
            return out
        plans, self._plans = self._plans, None
        if guiding:
            self.events.append(("warning", "the vehicle's mission or fence changed in flight: not flown "
                                           "(the plan in use stays; restart the daemon to fly the new one)"))
            return out
        self._empty = not plans.mission
        if self._empty:
            if not self.refused:
                self.events.append(("info", "the vehicle has no mission: waiting for one"))
            self.refused = "the vehicle has no mission yet (upload one)"
            return out
        try:
            plan = plan_from_mission(self.cfg, plans, origin, self.flavour)
        except PlanRefused as exc:
            self.refused = str(exc)
            self.events.append(("warning", f"the vehicle's mission cannot be flown: {exc}"))
            return out
        self.refused = ""
        if self.flying is not None and plan.digest == self.flying.digest:
            return out
        self.request = plan
        self.events.append(("info", f"{plan.summary}: building its solvers"))
        return out

    def take_request(self) -> MissionPlan | None:
        """The plan to build into solvers, once; :meth:`built` when they are."""
        req, self.request = self.request, None
        if req is not None:
            self.building = req
        return req

    def built(self, plan: MissionPlan) -> None:
        """The shell built ``plan``'s solvers: it is the plan flown from now on."""
        if self.building is plan:
            self.building = None
        self.flying = plan
        self.events.append(("info", f"{plan.summary}: ready"))

    def speed_at(self, theta: float) -> float | None:
        """The schedule's path speed (m/s) at θ (m along the path); None without a schedule."""
        plan = self.flying
        if plan is None or not plan.speeds:
            return None
        v = plan.speeds[0][1]
        for th, vv in plan.speeds:
            if theta >= th - 1e-9:
                v = vv
        return v
