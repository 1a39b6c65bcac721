"""The mission-protocol client: download the vehicle's mission and fence plans.  Pure, sans-I/O.

The MAVLink mission microservice (https://mavlink.io/en/services/mission.html), download side:
MISSION_REQUEST_LIST(mission_type) -> MISSION_COUNT; MISSION_REQUEST_INT(seq) for every item
in order -> MISSION_ITEM_INT; MISSION_ACK(ACCEPTED) when all are in.  Timeouts and retries as
the protocol's defaults: a request that gets no answer within ``timeout_s`` (1.5 s, the
service's ``TIMEOUT_DEFAULT``) is sent again, at most ``retries`` (5) times, then the download
fails (logged, tried again after ``check_s``).  One transfer at a time (the autopilot serves one).

A *round* downloads the mission, then the fence; only a round whose every plan arrived whole
becomes a :class:`PlanSet` (never a half-downloaded one).  Rounds start when the vehicle is
first known, every ``check_s`` after the last one (a changed plan: the protocol's MISSION_CURRENT
carries no plan id in this dialect, so the content is compared: :attr:`PlanSet.digest`), and
at once when MISSION_CURRENT's ``total`` changes.  :meth:`MissionClient.take_new` returns a
round's plans when they differ from the last ones returned.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

from mavguide.link.codec import mavlink2

__all__ = ["MissionClient", "MissionItem", "PlanSet"]

MISSION = int(mavlink2.MAV_MISSION_TYPE_MISSION)
FENCE = int(mavlink2.MAV_MISSION_TYPE_FENCE)


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One downloaded item: MISSION_ITEM_INT's fields, x/y as degrees (lat, lon), z in m."""

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float]
    lat_deg: float
    lon_deg: float
    alt_m: float

    @classmethod
    def of(cls, msg: Any) -> MissionItem:
        x, y = float(msg.x), float(msg.y)
        if msg.get_type() == "MISSION_ITEM_INT":
            x, y = x * 1e-7, y * 1e-7
        return cls(int(msg.seq), int(msg.frame), int(msg.command),
                   (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)),
                   x, y, float(msg.z))


@dataclass(frozen=True, slots=True)
class PlanSet:
    """The vehicle's plans from one complete round: ``mission`` and ``fence`` items."""

    mission: tuple[MissionItem, ...]
    fence: tuple[MissionItem, ...]

    @property
    def digest(self) -> str:
        """A hash of both plans' contents (what identifies a plan here)."""
        h = hashlib.sha256()
        for kind, items in (("m", self.mission), ("f", self.fence)):
            for it in items:
                h.update(f"{kind}{it}".encode())
        return h.hexdigest()[:16]


@dataclass(slots=True)
class _Download:
    mission_type: int
    count: int = -1  # -1: waiting for MISSION_COUNT
    items: list[MissionItem] = field(default_factory=list)
    sent_s: float = -math.inf
    tries: int = 0


class MissionClient:
    """Downloads of the vehicle's (``system_id``, component 1) mission and fence plans.

    Parameters
    ----------
    system_id
        The vehicle's system id (also ours: the companion shares it).
    component_id
        Ours (191): answers addressed elsewhere (a ground station's own download) are not ours.
    timeout_s, retries, check_s
        Per-request timeout (s), re-sends before a download fails, and the period of the check
        for a changed plan (s).
    """

    def __init__(self, system_id: int, component_id: int, *, timeout_s: float = 1.5, retries: int = 5,
                 check_s: float = 5.0, fence: bool = True) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.timeout_s = timeout_s
        self.retries = retries
        self.check_s = check_s
        self.types = (MISSION, FENCE) if fence else (MISSION,)
        self._round: list[_Download] = []  # the downloads of the current round, in order
        self._done: dict[int, tuple[MissionItem, ...]] = {}
        self._next_round_s = -math.inf  # first round as soon as someone calls poll
        self._total: int | None = None
        self._latest: PlanSet | None = None
        self._returned: str | None = None
        self.events: list[tuple[str, str]] = []  # (log level, text) for the loop to log / announce
        self.rounds = 0
        self.failures = 0
        self.retried = 0

    @property
    def latest(self) -> PlanSet | None:
        """The plans of the last complete round (None before one completed)."""
        return self._latest

    @property
    def busy(self) -> bool:
        """A round is in progress."""
        return bool(self._round)

    # ------------------------------------------------------------------ messages out

    def _list(self, d: _Download) -> Any:
        return mavlink2.MAVLink_mission_request_list_message(self.system_id, 1, d.mission_type)

    def _item_request(self, d: _Download) -> Any:
        return mavlink2.MAVLink_mission_request_int_message(self.system_id, 1, len(d.items), d.mission_type)

    def _send(self, d: _Download, now_s: float, retry: bool = False) -> list[Any]:
        d.sent_s = now_s
        d.tries = d.tries + 1 if retry else 0
        return [self._list(d) if d.count < 0 else self._item_request(d)]

    # ------------------------------------------------------------------ input

    def handle(self, msg: Any, now_s: float) -> list[Any]:
        """A message from the vehicle; returns what to send now."""
        if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != 1:
            return []
        mtype = msg.get_type()
        if mtype == "MISSION_CURRENT":
            total = int(msg.total)
            if self._total is not None and total != self._total and not self.busy:
                self._next_round_s = now_s  # the mission changed: look now
            self._total = total
            return []
        if mtype not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"):
            return []
        if int(msg.target_system) != self.system_id or int(msg.target_component) != self.component_id:
            return []
        if not self._round:
            return []
        d = self._round[0]
        if int(getattr(msg, "mission_type", 0)) != d.mission_type:
            return []
        if mtype == "MISSION_ACK":  # the vehicle aborted the transfer (busy, error)
            self._fail(f"the vehicle refused the {_name(d.mission_type)} download (MISSION_ACK "
                       f"{int(msg.type)})", now_s)
            return []
        if mtype == "MISSION_COUNT":
            if d.count >= 0:
                return []  # a duplicate answer to a re-sent list request
            d.count = int(msg.count)
            return self._next(d, now_s)
        seq = int(msg.seq)
        if d.count < 0 or seq != len(d.items):
            return []  # not the one asked for (a late duplicate): the timeout re-asks
        d.items.append(MissionItem.of(msg))
        return self._next(d, now_s)

    def _next(self, d: _Download, now_s: float) -> list[Any]:
        if len(d.items) < d.count:
            return self._send(d, now_s)
        out = [mavlink2.MAVLink_mission_ack_message(self.system_id, 1, mavlink2.MAV_MISSION_ACCEPTED,
                                                    d.mission_type)] if d.count > 0 else []
        self._done[d.mission_type] = tuple(d.items)
        self._round.pop(0)
        if self._round:
            return out + self._send(self._round[0], now_s)
        self._complete(now_s)
        return out

    def _complete(self, now_s: float) -> None:
        self.rounds += 1
        self._latest = PlanSet(self._done.get(MISSION, ()), self._done.get(FENCE, ()))
        self._next_round_s = now_s + self.check_s

    def _fail(self, why: str, now_s: float) -> None:
        self.failures += 1
        self._round = []
        self._next_round_s = now_s + self.check_s
        self.events.append(("warning", f"mission download failed: {why}; trying again in {self.check_s:g} s"))

    # ------------------------------------------------------------------ timers

    def poll(self, now_s: float) -> list[Any]:
        """Timeouts and re-sends of the transfer in progress, or the next round when due."""
        if self._round:
            d = self._round[0]
            if now_s - d.sent_s < self.timeout_s:
                return []
            if d.tries >= self.retries:
                what = "MISSION_COUNT" if d.count < 0 else f"item {len(d.items)} of {d.count}"
                self._fail(f"no {what} of the {_name(d.mission_type)} after {self.retries + 1} requests "
                           f"{self.timeout_s:g} s apart", now_s)
                return []
            self.retried += 1
            return self._send(d, now_s, retry=True)
        if now_s < self._next_round_s:
            return []
        self._round = [_Download(t) for t in self.types]
        self._done = {}
        return self._send(self._round[0], now_s)

    def take_new(self) -> PlanSet | None:
        """The latest complete plans, once, when they differ from the last ones taken."""
        p = self._latest
        if p is None or p.digest == self._returned:
            return None
        self._returned = p.digest
        return p


def _name(mission_type: int) -> str:
    return {MISSION: "mission", FENCE: "fence"}.get(mission_type, f"plan type {mission_type}")
