"""The daemon's GuidanceLoop and the simulator's Simulation on one virtual clock (test helpers).

Two ways to fly them: :class:`SimPair` (below, an ideal link, h(x) only, the test steps it) and
:func:`fly` (the one loop, :class:`mavguide_sim.flight.VirtualFlight`: the [sim] link model, the
NMPC worker on the virtual clock, third parties; what was sent and received read back from the
flight's tlog with :func:`tlog_messages`).  The configs both start from are here, once:
:data:`PAIR_BASE` / :func:`pair_config` and :data:`FLIGHT_BASE` / :func:`flight_config`.

Both real objects exchange encoded MAVLink 2 bytes (an ideal link: delivery at once, in order);
the test is the asyncio shell of both: it advances the simulation to each of its deadlines,
ticks the loop every δ and sends its heartbeat every second.  ``controller.law = "lbsc"`` only
(h(x) is computed by the loop itself; no worker thread to play), which is what decision tests
need: when to engage, arm, stop, which frame; the flight law itself is tested elsewhere.
Until the one-loop driver lands (``sim/flight.py``) this is the smallest faithful pairing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from flight_base import FLIGHT_BASE

from mavguide.app.replay import read_tlog
from mavguide.config import Config, from_dict
from mavguide.link.codec import MavlinkCodec
from mavguide.link.loop import GuidanceLoop, TickRecord
from mavguide_sim.flight import VIRTUAL_EPOCH_S, FlightResult, VirtualFlight
from mavguide_sim.simulation import Simulation, TruthRow

VEHICLE = ("127.0.0.1", 14580)

#: :class:`SimPair`'s flight: h(x) on a slow circle starting 1.5 m above the engage point, an
#: ideal link (no delay, no jitter) and no EKF error
PAIR_BASE: dict[str, Any] = {
    "controller": {"dt_s": 0.1, "law": "lbsc", "u_max": 1.0},
    "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                  "speed": 0.3, "origin": "engage", "duration_s": 8.0},
    "service": {"state_timeout_s": 0.3, "hold_s": 1.0},
    "compensation": {"filter": False, "predict": False},
    "sim": {"ekf_noise_pos_m": 0.0, "auto_disarm_s": 0.0, "uplink_delay_s": 0.0, "uplink_jitter_s": 0.0,
            "downlink_delay_s": 0.0, "downlink_jitter_s": 0.0},
}



#: a sweep's two compared variants, NMPC (the base config's law) and LBSC (h(x) alone), as TOML
#: ``[[sweep.variants]]`` tables (a sweep file appends its own after them)
NMPC_LBSC_VARIANTS = """[[sweep.variants]]
name = "NMPC"
[[sweep.variants]]
name = "LBSC"
run = { controller = "lbsc" }
"""


def merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Section-wise merge of two config dicts (``over`` wins)."""
    data = {k: dict(v) for k, v in base.items()}
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    return data


def pair_config(**over: dict[str, Any]) -> Config:
    """:data:`PAIR_BASE` with ``over``'s sections merged in."""
    return from_dict(merged(PAIR_BASE, over))


def flight_config(over: dict[str, Any], autopilot: str = "px4") -> Config:
    """:data:`FLIGHT_BASE` with ``over``'s sections merged in, for ``autopilot``."""
    data = merged(FLIGHT_BASE, over)
    data["sim"]["autopilot"] = autopilot
    return from_dict(data)


@dataclass(frozen=True, slots=True)
class Seen:
    """A message in a flight's tlog: virtual time (s), whether the daemon sent it, the message."""

    t: float
    sent: bool
    msg: Any


def tlog_messages(out_dir: Path) -> list[Seen]:
    """Every message of ``out_dir/flight.tlog`` (what the daemon sent and received), in order."""
    codec = MavlinkCodec(0, 0)
    return [Seen(f.t_unix_us / 1e6 - VIRTUAL_EPOCH_S, f.sent, m)
            for f in read_tlog(out_dir / "flight.tlog") for m in codec.feed(f.data)]


def of(seen: list[Seen], mtype: str, *, sent: bool) -> list[Seen]:
    """The messages of ``mtype`` the daemon sent (``sent``) or received."""
    return [s for s in seen if s.sent is sent and s.msg.get_type() == mtype]


def is_zero(sp: Any) -> bool:
    """A zero-velocity, zero-yaw-rate setpoint."""
    return bool(sp.vx == 0.0 and sp.vy == 0.0 and sp.vz == 0.0 and sp.yaw_rate == 0.0)


def flight(tmp_path: Path, over: dict[str, Any], autopilot: str = "px4", *,
           max_time_s: float | None = None, engage: str = "auto", **kw: Any) -> VirtualFlight:
    """A :class:`VirtualFlight` of :func:`flight_config` writing its logs to ``tmp_path``, as the
    daemon without ``--exit-after-finish`` (the integration tests' SIGINT): it keeps running after
    a failsafe ended the flight, until ``max_time_s``.  Schedule third parties on it, then run."""
    return VirtualFlight(flight_config(over, autopilot), out_dir=tmp_path, max_time_s=max_time_s,
                         engage=engage, exit_after_finish_s=math.inf, **kw)  # type: ignore[arg-type]


def fly(tmp_path: Path, over: dict[str, Any], autopilot: str = "px4", *,
        max_time_s: float | None = None, engage: str = "auto") -> tuple[FlightResult, list[Seen]]:
    """:func:`flight` run; its result and its tlog's messages."""
    res = flight(tmp_path, over, autopilot, max_time_s=max_time_s, engage=engage).run()
    return res, tlog_messages(tmp_path)


def assert_same_logs(a: Path, b: Path, names: tuple[str, ...] = ("guidance.csv",)) -> None:
    """The files ``names`` of two flights' log directories are identical, byte for byte."""
    for name in names:
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name}: {a} and {b} differ"


def max_speed(truth: list[TruthRow], t0: float, t1: float) -> float:
    """Largest true horizontal speed (m/s) in [t0, t1] of simulator time, over 0.1 s."""
    rows = [r for r in truth if t0 <= r.t_s <= t1]
    t = np.array([r.t_s for r in rows])
    x = np.array([r.state[0] for r in rows])
    y = np.array([r.state[1] for r in rows])
    k = round(0.1 / float(np.median(np.diff(t))))
    return float(np.max(np.hypot(x[k:] - x[:-k], y[k:] - y[:-k]) / (t[k:] - t[:-k])))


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

