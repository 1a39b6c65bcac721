"""MAVLink routing between the simulator's peers, as a flight controller routes between its links.

A ground station and a companion computer on two links of one autopilot reach each other through
it: the autopilot learns which (system, component) talks on which link and forwards what is
addressed to them.  The rules are ArduPilot's ``libraries/GCS_MAVLink/MAVLink_routing.cpp``
(``MAVLink_routing::check_and_forward``, ``learn_route``, ``handle_heartbeat``); PX4 forwards
between links that have ``MAV_x_FORWARD`` set (``mavlink_main.cpp`` ``Mavlink::forward_message``),
which for a ground station and a companion gives the same deliveries.  Each peer address of the
simulator's socket is one link.

- Every frame teaches the route (its source system/component -> the peer it came from), except
  our own ids and system 0.
- A HEARTBEAT is forwarded to every other peer except those its sender is known on.
- A message with no target, or target system 0, goes to every other peer with a learned route
  (broadcast); one addressed to another system to the peers where that system was seen; one
  addressed to our system and a component other than ours to the peers where that component was
  seen (a PARAM_SET from the ground station to the companion's component 191).
- RADIO / RADIO_STATUS and ADSB_VEHICLE are never forwarded.

Pure: no sockets; the server forwards the raw frames to the addresses returned.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from mavguide.link.codec import mavlink2

__all__ = ["MAX_ROUTES", "Router"]

MAX_ROUTES = 20  # MAVLINK_MAX_ROUTES
_NEVER = {mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, 166, mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE}  # 166: RADIO

Addr = tuple[str, int]


@dataclass(frozen=True, slots=True)
class _Route:
    sysid: int
    compid: int
    peer: Addr


class Router:
    """Routing table and forwarding decision of one autopilot (system ``system_id``, component 1)."""

    def __init__(self, system_id: int, component_id: int = 1) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.routes: list[_Route] = []
        self.forwarded = 0

    def learn(self, msg: Any, peer: Addr) -> None:
        """Remember that ``msg``'s source talks on ``peer``."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if sysid == 0 or (sysid == self.system_id and compid == self.component_id):
            return
        if any(r.sysid == sysid and r.compid == compid and r.peer == peer for r in self.routes):
            return
        if len(self.routes) < MAX_ROUTES:
            self.routes.append(_Route(sysid, compid, peer))

    def forget(self, peer: Addr) -> None:
        """A peer went away (silent): its routes go with it."""
        self.routes = [r for r in self.routes if r.peer != peer]

    def forward(self, msg: Any, peer: Addr, peers: Iterable[Addr]) -> list[Addr]:
        """The peers to forward ``msg`` (received from ``peer``) to; ``peers`` are all current ones."""
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.component_id:
            return []  # our own frame looped back
        self.learn(msg, peer)
        mid = msg.get_msgId()
        if mid in _NEVER:
            return []
        if mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            sources = {r.peer for r in self.routes
                       if r.sysid == msg.get_srcSystem() and r.compid == msg.get_srcComponent()}
            hb = [p for p in peers if p != peer and p not in sources]
            self.forwarded += len(hb)
            return hb
        tsys = int(getattr(msg, "target_system", -1))
        tcomp = int(getattr(msg, "target_component", -1))
        bcast_sys = tsys in (0, -1)
        bcast_comp = tcomp in (0, -1)
        match_sys = bcast_sys or tsys == self.system_id
        if tsys == self.system_id and tcomp == self.component_id:
            return []  # for us only
        out: list[Addr] = []
        for r in self.routes:
            if r.peer == peer or r.peer in out:
                continue
            if bcast_sys or (tsys == r.sysid and (bcast_comp or tcomp == r.compid or not match_sys)):
                out.append(r.peer)
        self.forwarded += len(out)
        return out
