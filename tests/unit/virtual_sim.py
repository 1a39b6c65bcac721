"""The simulator's server on a virtual clock, with ground-station clients (test helper).

:class:`VirtualSim` is what ``python -m mavguide_sim --listen`` does (``sim/server.py``
``SimServer``: the [sim] link model each way, replies to the sender, broadcasts to every peer,
the autopilot's routing between its peers), minus the socket and the monotonic clock: the real
:class:`~mavguide_sim.simulation.Simulation` exchanging MAVLink 2 bytes with
:class:`VirtualClient` objects, which offer the calls of the integration tests' ``MavClient``
(``tests/integration/conftest.py``: ``command_long``, ``arm``, ``set_mode_px4``,
``stream_setpoints``, ``latest``, ``wait_for``, ``collect`` ...) with virtual time passing
instead of wall time.  A client's wait advances the one clock.  For tests of the simulator's
behaviour (signs, frames, modes, failsafes) where the socket is not the point; the real-UDP
smoke of the server stays in tests/integration.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from typing import Any

from gcs_streams import request_gcs_streams
from mav_calls import MavCalls

from mavguide.config import Config, from_dict
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide_sim.link import links_from_config
from mavguide_sim.routing import Router
from mavguide_sim.simulation import Simulation, TruthRow
from mavguide_sim.telemetry import Outgoing

Addr = tuple[str, int]
Msg = Any


class VirtualSim:
    """The simulated vehicle (``config``: a mavguide config dict, e.g. ``hover_config(...)``) and
    its clients on one virtual clock starting at ``t0`` (s).  ``client`` is a ground station
    (255/190) that has already spoken and seen the vehicle's heartbeat, and asked an ArduCopter
    for its streams unless ``gcs_streams`` is False (as the integration fixture's probe,
    ``start_sim``)."""

    def __init__(self, config: dict[str, Any] | None = None, *, autopilot: str = "px4",
                 system_id: int = 1, t0: float = 100.0, gcs_streams: bool = True) -> None:
        data = {k: dict(v) for k, v in (config or {}).items()}
        data.setdefault("sim", {})["autopilot"] = autopilot
        self.cfg: Config = from_dict(data)
        self.t = t0
        self.rows: list[TruthRow] = []
        self.sim = Simulation(self.cfg, system_id=system_id, now=t0, on_row=self.rows.append)
        self.system_id = system_id
        self.autopilot = autopilot
        self.codec = MavlinkCodec(system_id, 1)
        self.uplink, self.downlink = links_from_config(self.cfg.sim)
        self.router = Router(system_id)
        self.clients: dict[Addr, VirtualClient] = {}
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._boot_seen = self.sim.boot_count
        self.client = c = self.new_client()
        c.heartbeat()
        c.target_system = system_id
        c.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, 0)  # its ACK, then the heartbeat asked for
        c.wait_for("HEARTBEAT", lambda hb: (hb.get_srcSystem(), hb.get_srcComponent()) == (system_id, 1), 5.0)
        if autopilot == "ardupilot" and gcs_streams:
            request_gcs_streams(c, system_id, config or {})

    # ------------------------------------------------------------------ the server

    def new_client(self, *, system_id: int = 255, component_id: int = 190) -> VirtualClient:
        """Another client (e.g. a companion 1/191 or a second ground station)."""
        c = VirtualClient(self, ("client", len(self.clients) + 1), system_id, component_id)
        c.target_system = self.system_id
        self.clients[c.address] = c
        return c

    def _at(self, t: float, fn: Callable[[], None]) -> None:
        heapq.heappush(self._events, (t, next(self._seq), fn))

    def send_from(self, addr: Addr, data: bytes) -> None:
        """A client's datagram onto the uplink at the current time."""
        t = self.uplink.schedule(self.t, len(data))
        if t is not None:
            self._at(t, lambda: self._deliver(data, addr))

    def _deliver(self, data: bytes, addr: Addr) -> None:
        for m in self.codec.feed(data):
            for dest in self.router.forward(m, addr, list(self.clients)):
                self._transmit(bytes(m.get_msgbuf()), dest)
            self._send(self.sim.receive(m, self.t), addr)

    def _send(self, out: list[Outgoing], reply_to: Addr | None) -> None:
        if self.sim.boot_count != self._boot_seen:  # a reboot restarts the MAVLink sequence
            self._boot_seen = self.sim.boot_count
            self.codec.mav.seq = 0
        for o in out:
            data = self.codec.encode(o.msg)
            if o.to == "reply":
                dests = [reply_to] if reply_to is not None else []
            else:
                dests = list(self.clients)
            for addr in dests:
                self._transmit(data, addr, o.delay_s)

    def _transmit(self, data: bytes, addr: Addr, delay_s: float = 0.0) -> None:
        t = self.downlink.schedule(self.t, extra_s=delay_s)
        if t is not None:
            self._at(t, lambda: self.clients[addr].inbox.append((self.t, data)))

    def advance_to(self, until: float) -> None:
        """Run the simulation and the links up to ``until`` (s), event by event."""
        while True:
            t = min(self.sim.next_deadline(), self._events[0][0] if self._events else float("inf"))
            if t > until:
                self.t = until
                return
            self.t = t
            if self.sim.next_deadline() <= t:
                self._send(self.sim.advance(t), None)
            while self._events and self._events[0][0] <= t:
                _, _, fn = heapq.heappop(self._events)
                fn()

    def stop(self) -> None:
        """Nothing to stop (the integration fixture's ``sim.stop()`` ends the truth log)."""


class VirtualClient(MavCalls):
    """A MAVLink 2 client of a :class:`VirtualSim`: ``MavClient``'s calls
    (:class:`~mav_calls.MavCalls`) on the virtual clock."""

    def __init__(self, vs: VirtualSim, address: Addr, system_id: int, component_id: int) -> None:
        self.vs = vs
        self.address = address
        self.codec = MavlinkCodec(system_id, component_id)
        self.target_system = 1
        self.inbox: list[tuple[float, bytes]] = []

    def close(self) -> None:
        """Leave: no more datagrams to this client."""
        self.vs.clients.pop(self.address, None)

    def send(self, msg: Msg) -> None:
        self.vs.send_from(self.address, self.codec.encode(msg))

    def send_raw(self, data: bytes) -> None:
        self.vs.send_from(self.address, data)

    def recv(self, timeout_s: float) -> list[tuple[float, Msg]]:
        """Messages of the next datagram within ``timeout_s`` of virtual time (empty if none)."""
        end = self.vs.t + max(0.0, timeout_s)
        while not self.inbox:
            nxt = min(self.vs.sim.next_deadline(), self.vs._events[0][0] if self.vs._events else float("inf"))
            if nxt > end:
                self.vs.advance_to(end)
                return []
            self.vs.advance_to(nxt)
        t, data = self.inbox.pop(0)
        return [(t, m) for m in self.codec.feed(data)]

    def drain(self) -> None:
        """Drop whatever has arrived (no time passes)."""
        self.inbox.clear()

    def now(self) -> float:
        """The clock :meth:`recv` waits on: the simulation's virtual clock (s)."""
        return self.vs.t


def hover_config(z_m: float = 2.0, yaw_enu_rad: float = 0.0, **sim: Any) -> dict[str, Any]:
    """Config that starts the vehicle armed and hovering at (0, 0, z) ENU with heading ψ (rad)
    (the integration fixture's ``hover``)."""
    return {"sim": {"start_on_ground": False, **sim},
            "truth": {"initial_state": [0.0, 0.0, z_m, yaw_enu_rad, 0.0, 0.0, 0.0, 0.0]}}


def truth_rows(vs: VirtualSim) -> list[dict[str, Any]]:
    """The simulation's truth rows as the truth CSV (``--log``) gives them: ``TruthRow.HEADER``
    keys, floats except ``mode``."""
    return [{k: (v if k == "mode" else float(v)) for k, v in zip(TruthRow.HEADER, r.values(), strict=True)}
            for r in vs.rows]
