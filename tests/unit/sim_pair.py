"""The daemon's GuidanceLoop and the simulator's Simulation on one virtual clock (test helper).

Both real objects exchange encoded MAVLink 2 bytes (an ideal link: delivery at once, in order);
the test is the asyncio shell of both: it advances the simulation to each of its deadlines,
ticks the loop every δ and sends its heartbeat every second.  ``controller.law = "lbsc"`` only
(h(x) is computed by the loop itself; no worker thread to play), which is what decision tests
need: when to engage, arm, stop, which frame; the flight law itself is tested elsewhere.
Until the one-loop driver lands (``sim/flight.py``) this is the smallest faithful pairing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mavguide.config import Config
from mavguide.link.codec import MavlinkCodec
from mavguide.link.loop import GuidanceLoop, TickRecord
from mavguide_sim.simulation import Simulation, TruthRow

VEHICLE = ("127.0.0.1", 14580)


@dataclass(slots=True)
class Sent:
    """A message one side sent: virtual time (s), direction, decoded message."""

    t: float
    up: bool  # vehicle -> daemon
    msg: Any


class SimPair:
    """Simulation + GuidanceLoop on a virtual clock starting at ``t0`` (s)."""

    def __init__(self, cfg: Config, *, engage: str = "auto", t0: float = 100.0) -> None:
        assert cfg.controller.law == "lbsc", "SimPair plays no worker: controller.law = 'lbsc'"
        self.cfg, self.t0, self.t = cfg, t0, t0
        self.log: list[Sent] = []
        self.records: list[TickRecord] = []
        self.rows: list[TruthRow] = []
        self.sim = Simulation(cfg, now=t0, on_row=self.rows.append)
        self.loop = GuidanceLoop(cfg, now_s=t0, engage=engage)  # type: ignore[arg-type]
        self.loop.worker_ready(t0)
        self._down = MavlinkCodec(self.sim.system_id, 1)  # the vehicle's frames
        self._up_rx = MavlinkCodec(0, 0)
        self._down_rx = MavlinkCodec(0, 0)
        self._next_tick = t0 + cfg.controller.dt_s
        self._next_hb = t0 + 0.5
        #: (start, end) windows (s since t0) in which datagrams daemon -> vehicle / vehicle -> daemon are lost
        self.up_blackouts: list[tuple[float, float]] = []
        self.down_blackouts: list[tuple[float, float]] = []
        #: a message daemon -> vehicle for which this returns True is lost (one lost datagram)
        self.drop_up: Callable[[Any], bool] | None = None
        #: what ``drop_up`` dropped
        self.dropped_up: list[Sent] = []

    def _lost(self, windows: list[tuple[float, float]], now: float) -> bool:
        return any(self.t0 + a <= now < self.t0 + b for a, b in windows)

    def _to_daemon(self, out: list[Any], now: float) -> None:
        for o in out:
            data = self._down.encode(o.msg)
            if self._lost(self.down_blackouts, now):
                continue
            self.log += [Sent(now, True, m) for m in self._down_rx.feed(data)]
            self._to_vehicle(self.loop.datagram_received(data, VEHICLE, now), now)

    def _to_vehicle(self, transmits: Any, now: float) -> None:
        for data, _addr in transmits:
            if self._lost(self.up_blackouts, now):
                continue
            for m in self._up_rx.feed(data):
                if self.drop_up is not None and self.drop_up(m):
                    self.dropped_up.append(Sent(now, False, m))
                    continue
                self.log.append(Sent(now, False, m))
                self._to_daemon(self.sim.receive(m, now), now)

    def run(self, until_s: float, stop: Callable[[SimPair], bool] | None = None) -> None:
        """Run to ``t0 + until_s`` (s), or until ``stop(self)`` after an event."""
        end = self.t0 + until_s
        while self.t < end:
            t = min(self.sim.next_deadline(), self._next_tick, self._next_hb, end)
            self.t = t
            self._to_daemon(self.sim.advance(t), t)
            if t >= self._next_hb:
                self._next_hb += 1.0
                self._to_vehicle(self.loop.heartbeat(t), t)
            if t >= self._next_tick:
                self._next_tick += self.cfg.controller.dt_s
                start = self.loop.tick(t)
                self._to_vehicle(start.transmits, t)
                tick_end = self.loop.finish_tick(t)
                self._to_vehicle(tick_end.transmits, t)
                if tick_end.record is not None:
                    self.records.append(tick_end.record)
            if stop is not None and stop(self):
                return

    # ------------------------------------------------------------------ views

    def sent(self, mtype: str, *, up: bool | None = None) -> list[Sent]:
        """Messages of ``mtype`` that went by (``up``: from the vehicle)."""
        return [s for s in self.log if s.msg.get_type() == mtype and (up is None or s.up == up)]

    def commands(self, command: int) -> list[Sent]:
        """COMMAND_LONGs of MAV_CMD ``command`` the daemon sent."""
        return [s for s in self.sent("COMMAND_LONG", up=False) if int(s.msg.command) == command]

    def since(self, t_rel_s: float) -> float:
        """Absolute virtual time of ``t0 + t_rel_s``."""
        return self.t0 + t_rel_s


def first(items: list[Any], pred: Callable[[Any], bool], default: Any = None) -> Any:
    """The first item satisfying ``pred`` (``default`` if none)."""
    return next((x for x in items if pred(x)), default)

