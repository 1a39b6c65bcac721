"""The simulated autopilot's mission, fence and rally storage and its mission-protocol server.

The MAVLink mission microservice (https://mavlink.io/en/services/mission.html) as PX4's
``src/modules/mavlink/mavlink_mission.cpp`` (``MavlinkMissionManager``) serves it, which
ArduPilot's ``libraries/GCS_MAVLink/MissionItemProtocol.cpp`` matches in what a client sees:

- Upload: MISSION_COUNT(count, mission_type) starts it (a count above the store's capacity is
  answered MISSION_ACK NO_SPACE; 0 clears that plan, ACK ACCEPTED); the vehicle requests each
  item with MISSION_REQUEST_INT in order and re-requests one that does not come within
  :data:`RETRY_S` (``MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT``, 250 ms); a transfer silent for
  :data:`TIMEOUT_S` (``MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT``, 5 s) is abandoned with an
  "Operation timeout" STATUSTEXT and the stored plan is unchanged.  An item out of order is
  re-requested (an old one is ignored); the whole plan is checked when the last item is in, then
  stored at once and acknowledged ACCEPTED, or refused with the check's MAV_MISSION_RESULT (the
  old plan stays): frames other than global (relative or AMSL altitude) for position items
  UNSUPPORTED_FRAME, unknown commands UNSUPPORTED, a polygon whose vertices disagree with
  their count (param1) INVALID_PARAM1, fewer than 3 vertices INVALID.  While one peer uploads,
  another's MISSION_COUNT is answered ERROR (``_transfer_in_progress``).
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT,
  MISSION_REQUEST (float) -> MISSION_ITEM, in the order asked (a repeat of the last is served
  again, anything else aborts with MISSION_ACK ERROR); the client's MISSION_ACK ends it.
- ArduPilot's item 0 of the mission is home: whatever was uploaded there, a download returns the
  current home (``AP_Mission::read_cmd_from_storage`` index 0 -> ``AP::ahrs().get_home()``,
  frame GLOBAL, AMSL altitude); PX4's item 0 is an item like the others.
- MISSION_CLEAR_ALL(mission_type) empties a plan (ACK ACCEPTED).
- MISSION_CURRENT at 1 Hz (seq, total; PX4 sends total = UINT16_MAX without a mission) as
  ``MavlinkMissionManager::send_mission_current``; ``plan_id`` counts uploads of each type (PX4
  also sends its CRC32 in MISSION_CURRENT's mission_id / fence_id extension fields, which this
  pymavlink's dialect does not carry, so a client sees a change only as a new download).

Pure: ``now`` is an argument; replies go to the sender, timer traffic (re-requests) to all
peers, addressed to the transfer's partner (the others ignore it, as they would on a shared link).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mavguide.link.codec import mavlink2
from mavguide_sim.telemetry import Outgoing

__all__ = ["CAPACITY", "RETRY_S", "TIMEOUT_S", "MissionServer", "MissionStore"]

RETRY_S = 0.25
TIMEOUT_S = 5.0
CAPACITY = {mavlink2.MAV_MISSION_TYPE_MISSION: 500, mavlink2.MAV_MISSION_TYPE_FENCE: 64,
            mavlink2.MAV_MISSION_TYPE_RALLY: 8}
_TYPES = tuple(CAPACITY)
_GLOBAL_FRAMES = {mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                  mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                  mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
_POSITION_CMDS = {mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_CMD_NAV_LAND,
                  mavlink2.MAV_CMD_NAV_LOITER_UNLIM, mavlink2.MAV_CMD_NAV_LOITER_TIME,
                  mavlink2.MAV_CMD_NAV_LOITER_TURNS, mavlink2.MAV_CMD_NAV_LOITER_TO_ALT,
                  mavlink2.MAV_CMD_NAV_SPLINE_WAYPOINT}
_OTHER_CMDS = {mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink2.MAV_CMD_DO_CHANGE_SPEED,
               mavlink2.MAV_CMD_DO_JUMP, mavlink2.MAV_CMD_NAV_DELAY, mavlink2.MAV_CMD_CONDITION_DELAY,
               mavlink2.MAV_CMD_DO_SET_HOME, mavlink2.MAV_CMD_DO_LAND_START}
_POLY = {mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
         mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION}
_CIRCLE = {mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
_FENCE_CMDS = _POLY | _CIRCLE | {mavlink2.MAV_CMD_NAV_FENCE_RETURN_POINT}


@dataclass(frozen=True, slots=True)
class Item:
    """One stored item (MISSION_ITEM_INT's fields; x, y in degE7, z in m)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float

    @classmethod
    def of(cls, msg: Any) -> Item:
        """From a MISSION_ITEM_INT or a MISSION_ITEM (degrees, converted to degE7)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            x, y = round(float(x) * 1e7), round(float(y) * 1e7)
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                   (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)),
                   int(x), int(y), float(msg.z))


@dataclass(slots=True)
class MissionStore:
    """The vehicle's stored plans (one per mission type), kept across reboots (dataman, EEPROM)."""

    plans: dict[int, tuple[Item, ...]] = field(default_factory=lambda: {t: () for t in _TYPES})
    plan_id: dict[int, int] = field(default_factory=lambda: {t: 0 for t in _TYPES})
    current_seq: int = 0


@dataclass(slots=True)
class _Transfer:
    kind: str  # "up" (the peer uploads) or "down"
    partner: tuple[int, int]
    mission_type: int
    count: int
    next_seq: int = 0
    items: list[Item] = field(default_factory=list)
    last_sent_s: float = -math.inf
    last_recv_s: float = -math.inf


def check_plan(mission_type: int, items: list[Item]) -> int:
    """MAV_MISSION_RESULT of a complete upload (ACCEPTED or the first problem)."""
    if mission_type == mavlink2.MAV_MISSION_TYPE_FENCE:
        i = 0
        while i < len(items):
            it = items[i]
            if it.command not in _FENCE_CMDS:
                return int(mavlink2.MAV_MISSION_UNSUPPORTED)
            if it.frame not in _GLOBAL_FRAMES:
                return int(mavlink2.MAV_MISSION_UNSUPPORTED_FRAME)
            if it.command in _POLY:
                n = round(it.params[0])
                if n < 3:
                    return int(mavlink2.MAV_MISSION_INVALID)
                run = items[i: i + n]
                if len(run) < n or any(r.command != it.command or round(r.params[0]) != n for r in run):
                    return int(mavlink2.MAV_MISSION_INVALID_PARAM1)
                i += n
                continue
            if it.command in _CIRCLE and not it.params[0] > 0.0:
                return int(mavlink2.MAV_MISSION_INVALID_PARAM1)
            i += 1
        return int(mavlink2.MAV_MISSION_ACCEPTED)
    for it in items:
        if it.command in _POSITION_CMDS:
            if it.frame not in _GLOBAL_FRAMES:
                return int(mavlink2.MAV_MISSION_UNSUPPORTED_FRAME)
        elif it.command not in _OTHER_CMDS and mission_type == mavlink2.MAV_MISSION_TYPE_MISSION:
            return int(mavlink2.MAV_MISSION_UNSUPPORTED)
    return int(mavlink2.MAV_MISSION_ACCEPTED)


class MissionServer:
    """The mission protocol of the autopilot (system ``system_id``, component 1) over ``store``."""

    def __init__(self, store: MissionStore, system_id: int, now: float,
                 home: Callable[[], tuple[int, int, float]] | None = None) -> None:
        self.store = store
        self.system_id = system_id
        #: ArduPilot: home (lat degE7, lon degE7, alt m AMSL), returned as the mission's item 0
        self.home = home
        self._t: _Transfer | None = None
        self._next_current_s = float(now)
        self.texts: list[tuple[int, str]] = []  # STATUSTEXTs the autopilot should send
        self.counters = {"uploads": 0, "refused": 0, "timeouts": 0, "downloads": 0, "rerequests": 0}

    # ------------------------------------------------------------------ helpers

    def _for_us(self, msg: Any) -> bool:
        # PX4 CHECK_SYSID_COMPID_MISSION: our system, and our component, MISSIONPLANNER or all
        return int(msg.target_system) == self.system_id and int(msg.target_component) in (
            0, 1, mavlink2.MAV_COMP_ID_MISSIONPLANNER)

    def _ack(self, partner: tuple[int, int], result: int, mission_type: int) -> Outgoing:
        return Outgoing(mavlink2.MAVLink_mission_ack_message(partner[0], partner[1], result, mission_type),
                        "reply")

    def _request(self, t: _Transfer, now: float, to: str = "reply") -> Outgoing:
        t.last_sent_s = now
        return Outgoing(mavlink2.MAVLink_mission_request_int_message(
            t.partner[0], t.partner[1], t.next_seq, t.mission_type), "reply" if to == "reply" else "all")

    # ------------------------------------------------------------------ protocol

    def handle(self, msg: Any, now: float) -> list[Outgoing]:
        """One MISSION_* message from a peer; returns the replies."""
        mtype = msg.get_type()
        if not mtype.startswith("MISSION_") or not hasattr(msg, "target_system") or not self._for_us(msg):
            return []
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        mt = int(getattr(msg, "mission_type", 0))
        if mt not in _TYPES and mtype != "MISSION_SET_CURRENT":
            return [self._ack(partner, int(mavlink2.MAV_MISSION_UNSUPPORTED), mt)]
        t = self._t
        if mtype == "MISSION_COUNT":
            if t is not None and (t.partner != partner or t.kind != "up"):
                return [self._ack(partner, int(mavlink2.MAV_MISSION_ERROR), mt)]  # transfer in progress
            count = int(msg.count)
            if count > CAPACITY[mt]:
                self.counters["refused"] += 1
                return [self._ack(partner, int(mavlink2.MAV_MISSION_NO_SPACE), mt)]
            if count == 0:
                self._t = None
                self._commit(mt, [])
                return [self._ack(partner, int(mavlink2.MAV_MISSION_ACCEPTED), mt)]
            self._t = _Transfer("up", partner, mt, count, last_recv_s=now)
            return [self._request(self._t, now)]
        if mtype in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            if t is None or t.kind != "up" or t.partner != partner or mt != t.mission_type:
                return []
            t.last_recv_s = now
            seq = int(msg.seq)
            if seq < t.next_seq:
                return []  # a duplicate of one we have
            if seq > t.next_seq:
                return [self._request(t, now)]  # out of order: ask for the one we need
            t.items.append(Item.of(msg))
            t.next_seq += 1
            if t.next_seq < t.count:
                return [self._request(t, now)]
            self._t = None
            result = check_plan(mt, t.items)
            if result == mavlink2.MAV_MISSION_ACCEPTED:
                self._commit(mt, t.items)
            else:
                self.counters["refused"] += 1
            return [self._ack(partner, result, mt)]
        if mtype == "MISSION_REQUEST_LIST":
            if t is not None and t.kind == "up":
                self.texts.append((int(mavlink2.MAV_SEVERITY_INFO),
                                   "Mission download request ignored, already active"))
                return []
            items = self.store.plans[mt]
            self._t = _Transfer("down", partner, mt, len(items), last_recv_s=now) if items else None
            self.counters["downloads"] += 1
            return [Outgoing(mavlink2.MAVLink_mission_count_message(partner[0], partner[1], len(items), mt),
                             "reply")]
        if mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if t is None or t.kind != "down" or t.partner != partner or mt != t.mission_type:
                return []
            t.last_recv_s = now
            seq = int(msg.seq)
            if seq == t.next_seq and seq < t.count:
                t.next_seq += 1
            elif seq != t.next_seq - 1:
                self._t = None
                return [self._ack(partner, int(mavlink2.MAV_MISSION_ERROR), mt)]
            return [Outgoing(self._item_message(self.store.plans[mt][seq], partner, mt,
                                                int_mode=mtype == "MISSION_REQUEST_INT"), "reply")]
        if mtype == "MISSION_ACK":
            if t is not None and t.kind == "down" and t.partner == partner:
                self._t = None
            return []
        if mtype == "MISSION_CLEAR_ALL":
            if t is not None and t.kind == "up":
                return [self._ack(partner, int(mavlink2.MAV_MISSION_ERROR), mt)]
            self._commit(mt, [])
            return [self._ack(partner, int(mavlink2.MAV_MISSION_ACCEPTED), mt)]
        if mtype == "MISSION_SET_CURRENT":
            if int(msg.seq) < len(self.store.plans[mavlink2.MAV_MISSION_TYPE_MISSION]):
                self.store.current_seq = int(msg.seq)
                return [Outgoing(self._current(), "all")]
            return []
        return []

    def _commit(self, mission_type: int, items: list[Item]) -> None:
        self.store.plans[mission_type] = tuple(items)
        self.store.plan_id[mission_type] += 1
        if mission_type == mavlink2.MAV_MISSION_TYPE_MISSION:
            self.store.current_seq = 0
        self.counters["uploads"] += 1

    def _item_message(self, it: Item, partner: tuple[int, int], mt: int, *, int_mode: bool) -> Any:
        current = 1 if (mt == mavlink2.MAV_MISSION_TYPE_MISSION and it.seq == self.store.current_seq) else 0
        if self.home is not None and mt == mavlink2.MAV_MISSION_TYPE_MISSION and it.seq == 0:
            lat, lon, alt = self.home()
            it = Item(0, int(mavlink2.MAV_FRAME_GLOBAL), int(mavlink2.MAV_CMD_NAV_WAYPOINT), current, 1,
                      (0.0, 0.0, 0.0, 0.0), lat, lon, alt)
        if int_mode:
            return mavlink2.MAVLink_mission_item_int_message(
                partner[0], partner[1], it.seq, it.frame, it.command, current, it.autocontinue, *it.params,
                it.x, it.y, it.z, mt)
        return mavlink2.MAVLink_mission_item_message(
            partner[0], partner[1], it.seq, it.frame, it.command, current, it.autocontinue, *it.params,
            it.x * 1e-7, it.y * 1e-7, it.z, mt)

    def _current(self) -> Any:
        total = len(self.store.plans[mavlink2.MAV_MISSION_TYPE_MISSION])
        return mavlink2.MAVLink_mission_current_message(self.store.current_seq, total or 0xFFFF, 0, 0)

    # ------------------------------------------------------------------ timers

    def next_due(self) -> float:
        """When :meth:`poll` has work next (monotonic s)."""
        due = self._next_current_s
        t = self._t
        if t is not None:
            if t.kind == "up":
                due = min(due, t.last_sent_s + RETRY_S)
            due = min(due, t.last_recv_s + TIMEOUT_S)
        return due

    def poll(self, now: float) -> list[Outgoing]:
        """MISSION_CURRENT at 1 Hz; re-requests; the transfer timeout."""
        out: list[Outgoing] = []
        if now >= self._next_current_s:
            out.append(Outgoing(self._current(), "all"))
            self._next_current_s = now + 1.0
        t = self._t
        if t is not None:
            if now - t.last_recv_s >= TIMEOUT_S:
                self._t = None
                self.counters["timeouts"] += 1
                self.texts.append((int(mavlink2.MAV_SEVERITY_CRITICAL), "Operation timeout"))
            elif t.kind == "up" and now - t.last_sent_s >= RETRY_S:
                self.counters["rerequests"] += 1
                out.append(self._request(t, now, to="all"))
        return out
