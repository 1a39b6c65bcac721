"""The one closed loop: the daemon's own loop against the simulator's own vehicle, on a virtual clock.

:class:`VirtualFlight` is a discrete-event loop.  :class:`mavguide.link.loop.GuidanceLoop` (every
decision of the daemon) and :class:`mavguide_sim.simulation.Simulation` (every behaviour of the
simulated PX4 / ArduCopter) exchange **bytes**: the MAVLink 2 frames each side encodes and decodes,
as over UDP, through the simulator's link model (``[sim]`` ``uplink_*`` / ``downlink_*`` /
``burst_*``, :func:`mavguide_sim.link.links_from_config`, seeded by ``sim.seed``).  The events, in
time order (ties first come, first served):

- the simulation's deadlines (:meth:`Simulation.next_deadline` / :meth:`Simulation.advance`:
  physics steps and telemetry streams);
- link deliveries, each direction in order (:class:`mavguide_sim.link.LinkModel`);
- the control ticks and heartbeats of :mod:`mavguide.link.schedule` (the daemon's rules: deadlines
  every δ, skip-don't-bunch, 1 Hz heartbeats, the tick's wait ``start.wait_s``);
- a solve's completion.  The solve runs synchronously, in this thread, through the same
  :func:`mavguide.link.loop.run_job` the daemon's worker runs; its duration on the virtual clock
  is ``[virtual] solve_time`` (fixed, drawn or measured; :class:`SolveTimer`).  A result within
  the tick's wait ends the wait at once (``solve_finished``, then ``finish_tick``); a longer one
  is late exactly as in the daemon: ``finish_tick`` at the end of the wait flies h(x), the result
  comes after it (``solve_finished``: Algorithm 1 counts its t_p), and the ticks until then find
  the worker busy.

The solvers are built before the clock starts (:func:`mavguide.link.schedule.prebuild_solvers`),
as the daemon's ``--engage auto`` waits for them: on the virtual clock the build takes no time.
The engage is the loop's own ``--engage auto`` sequence against the simulated autopilot (PX4:
hold-stream, OFFBOARD, arm, take off on an upward command; ArduCopter: GUIDED, arm, NAV_TAKEOFF,
climb), and the flight ends as ``--exit-after-finish`` ends it.  Records go to the daemon's
recorder (:class:`mavguide.app.recorder.FlightRecorder`: ``flight.tlog``, ``guidance.csv``,
``summary.json``; ``flight.png`` when asked) plus the simulator's truth rows (``truth.csv``).

The tlog's timestamps are the virtual clock plus :data:`VIRTUAL_EPOCH_S` (fixed: a run's files do
not depend on when it ran).

Third parties, scheduled at virtual times before or during :meth:`VirtualFlight.run` (what the
integration tests' UDP relay and ground-station clients do over loopback, here on the one clock):

- :meth:`VirtualFlight.inject`: raw bytes (spoofed ids, forged timestamps, replays, garbage)
  reach the daemon from a named address, outside the link model, as a datagram from a bridge, a
  spoofer or a second vehicle would (the daemon's tlog records them as it records every datagram);
- :meth:`VirtualFlight.pilot`: a ground station's / pilot's message (mode change, arm, disarm,
  SET_MESSAGE_INTERVAL ...) reaches the simulated autopilot on its own channel and goes through
  the simulator's own command handling; its replies go back to that ground station
  (:attr:`VirtualFlight.pilot_replies`), its broadcasts to the daemon too;
- :meth:`VirtualFlight.readdress`: from then on the vehicle's datagrams reach the daemon from
  another address (a router restart); what the daemon sends elsewhere than the vehicle's current
  address is not delivered (:attr:`VirtualFlight.undelivered`);
- :meth:`VirtualFlight.blackout`: the vehicle -> daemon direction loses every datagram in a window;
- :meth:`VirtualFlight.at`: a callback at a virtual time (e.g. to forge from the last genuine sample
  seen through ``on_down``).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mavguide.app.recorder import FlightRecorder, TickSpool, summarize_ticks
from mavguide.config import Config, VirtualConfig
from mavguide.control.guidance import Guidance, StepResult
from mavguide.link.codec import MavlinkCodec
from mavguide.link.loop import (
    Address,
    Controller,
    GuidanceLoop,
    SolveJob,
    TickRecord,
    TickStart,
    Transmit,
    run_job,
)
from mavguide.link.schedule import HEARTBEAT_PERIOD_S, Deadlines, prebuild_solvers, tick_wait_until
from mavguide_sim.link import links_from_config
from mavguide_sim.server import TruthLog
from mavguide_sim.simulation import Simulation, TruthRow
from mavguide_sim.telemetry import Outgoing

__all__ = ["GCS_ADDR", "VEHICLE_ADDR", "VIRTUAL_EPOCH_S", "FlightResult", "SolveTimer", "VirtualFlight"]

log = logging.getLogger(__name__)

#: the simulated vehicle's "address" as the loop sees it (PX4 SITL's onboard port)
VEHICLE_ADDR: Address = ("sim", 14580)
#: a third party's address as the loop sees it (a ground station, a spoofer: not the vehicle's)
GCS_ADDR: Address = ("gcs", 14550)
#: Unix time of virtual t = 0 in the tlog (2026-01-01T00:00:00Z)
VIRTUAL_EPOCH_S = 1_767_225_600.0


class SolveTimer:
    """The duration (s) of a solve on the virtual clock, ``[virtual] solve_time``.

    ``"fixed"``: ``solve_time_s``; ``"drawn"``: ``solve_time_s · exp(σ·z)``, z standard normal
    from a generator seeded by ``seed`` (the median is ``solve_time_s``; one draw per solve, in
    order); ``"measured"``: the wall time of the solve (:func:`time.perf_counter`).
    """

    def __init__(self, cfg: VirtualConfig) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)

    def duration_s(self, wall_s: float) -> float:
        """The virtual duration of a solve that took ``wall_s`` (s) of wall time."""
        c = self.cfg
        if c.solve_time == "measured":
            return wall_s
        if c.solve_time == "drawn":
            return float(c.solve_time_s * math.exp(c.solve_time_sigma * self._rng.standard_normal()))
        return c.solve_time_s


@dataclass(slots=True)
class FlightResult:
    """What a virtual flight left: the tick records (``guidance.csv``'s rows), the truth rows
    (when kept), ``summary`` (the recorder's ``summary.json``: ``runs[0]`` the metrics over the
    guided ticks, plus the loop's counters), the virtual time flown and the CPU time it cost (s)."""

    records: list[TickRecord]
    truth: list[TruthRow]
    summary: dict[str, Any]
    virtual_s: float
    cpu_s: float
    exit_reason: str
    out_dir: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def run(self) -> dict[str, Any]:
        """The metrics of the guided ticks (``summary["runs"][0]``)."""
        return dict(self.summary["runs"][0])


_SIM, _UP, _DOWN, _SOLVED, _FINISH, _INJECT, _PILOT, _READDRESS, _CALL = range(9)


class VirtualFlight:
    """The daemon's :class:`GuidanceLoop` against the simulator's :class:`Simulation`, one virtual clock.

    Parameters
    ----------
    cfg
        The whole configuration: the daemon's sections and the simulator's (``[sim]``, ``[truth]``),
        ``[virtual]`` for the solve time.
    controller
        The worker's controller (the :class:`~mavguide.link.loop.Controller` contract); default
        ``Guidance(cfg, controller=cfg.controller.law)``.  Its solvers are built before the flight.
    fallback_controller
        The loop's h(x) law (as :func:`mavguide.app.service.serve`); default the loop's own.
    label
        The run's label in ``summary.json``.
    out_dir
        Write the daemon's logs there (``flight.tlog``, ``guidance.csv``, ``summary.json``) and
        ``truth.csv``; ``None``: keep them in memory only.
    engage
        ``"auto"`` (default; ``--engage auto``) or ``"pilot"`` (the simulator's scripted pilot,
        ``sim.pilot_mode_events``, engages).
    exit_after_finish_s
        End this long after the trajectory ended (``--exit-after-finish``).
    max_time_s
        End at this virtual time at the latest (s); default the reference's duration (or
        progress time limit) plus ``virtual.engage_timeout_s``.
    keep_truth
        Keep the truth rows in :attr:`FlightResult.truth` (an hour at 100 Hz is 360 000 rows).
    keep_records
        Keep the tick records in :attr:`records` and :attr:`FlightResult.records` (about 1.3 kB a
        tick); the summary never needs them (the recorder's, or without ``out_dir`` a
        :class:`~mavguide.app.recorder.TickSpool` in the temporary directory: the daemon's path).
    plot
        Render ``flight.png`` into ``out_dir``.
    keep_solves
        Keep every solve's (wall time s, solver iterations) in :attr:`solve_log` (the benchmark's).
    on_row
        Called with every truth row.
    on_tick
        Called with every tick record (kept or not).
    on_down
        Called with every datagram the daemon receives (the vehicle's and injected ones), its
        virtual arrival time (s) and the address it came from.
    on_up
        Called with every datagram the daemon sends, its virtual send time (s) and the address
        it goes to (delivered or not).
    """

    def __init__(self, cfg: Config, *, controller: Controller | None = None,
                 fallback_controller: Controller | None = None, label: str = "flight",
                 out_dir: str | Path | None = None, engage: Literal["pilot", "auto"] = "auto",
                 exit_after_finish_s: float = 0.0, max_time_s: float | None = None,
                 keep_truth: bool = True, keep_records: bool = True, plot: bool = False,
                 keep_solves: bool = False,
                 on_row: Callable[[TruthRow], None] | None = None,
                 on_tick: Callable[[TickRecord], None] | None = None,
                 on_down: Callable[[bytes, float, Address], None] | None = None,
                 on_up: Callable[[bytes, float, Address], None] | None = None) -> None:
        self.cfg = cfg
        self.now_s = 0.0
        self.truth: list[TruthRow] = []
        self.keep_truth = keep_truth
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.plot = plot
        self._truth_log = None
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self._truth_log = TruthLog(self.out_dir / "truth.csv")
        self._on_row = on_row
        self.sim = Simulation(cfg, now=0.0, on_row=self._row)
        self.sim_codec = MavlinkCodec(self.sim.system_id, 1)  # the vehicle's frames
        self._boot_seen = self.sim.boot_count
        self.uplink, self.downlink = links_from_config(cfg.sim)
        self.loop = GuidanceLoop(cfg, now_s=0.0, engage=engage, exit_after_finish_s=exit_after_finish_s,
                                 fallback_controller=fallback_controller, unix_offset_s=VIRTUAL_EPOCH_S)
        self.controller: Controller = controller or Guidance(cfg, controller=cfg.controller.law)
        self.timer = SolveTimer(cfg.virtual)
        self.recorder = (FlightRecorder(self.out_dir, label=label, obstacles=cfg.obstacles,
                                        reference=cfg.reference)
                         if self.out_dir is not None else None)
        self.label = label
        self.records: list[TickRecord] = []
        self.keep_records = keep_records
        self._on_tick = on_tick
        self._spool = TickSpool() if self.recorder is None else None
        ref = cfg.reference
        flight_s = ref.progress_time_limit_s if ref.timing == "progress" else ref.duration_s
        self.max_time_s = max_time_s if max_time_s is not None else flight_s + cfg.virtual.engage_timeout_s
        self._events: list[tuple[float, int, int, Any]] = []
        self._seq = itertools.count()
        self._ticks = Deadlines(cfg.controller.dt_s, start_s=0.0)
        self._beats = Deadlines(HEARTBEAT_PERIOD_S, start_s=0.0)
        self._tick_at, _ = self._ticks.next(0.0)
        self._beat_at = 0.0
        self._tick_busy = False  # a tick waits for its solve (no next tick until it finished)
        self.exit_reason = ""
        self.solves = 0
        self.solve_wall_s = 0.0
        self.keep_solves = keep_solves
        #: (wall time s, iterations) of every solve, in order (``keep_solves``)
        self.solve_log: list[tuple[float, int]] = []
        self._on_down = on_down
        self._on_up = on_up
        #: where the vehicle's datagrams come from, as the daemon sees it (:meth:`readdress`)
        self.vehicle_addr: Address = VEHICLE_ADDR
        #: (virtual time s, address, bytes) the daemon sent elsewhere than the vehicle's address
        self.undelivered: list[tuple[float, Address, bytes]] = []
        #: (virtual time s, message) the autopilot answered to :meth:`pilot` messages (``to="reply"``)
        self.pilot_replies: list[tuple[float, Any]] = []
        self._pilot_codecs: dict[tuple[int, int], MavlinkCodec] = {}
        self._pilot_rx = MavlinkCodec(self.sim.system_id, 1)  # the autopilot's parser of that channel
        self._blackouts: list[tuple[float, float]] = []
        self._rx = 0  # datagrams handed to the loop so far (loop_events.csv's rx)

    # ------------------------------------------------------------------ third parties

    def inject(self, t_s: float, data: bytes, addr: Address | None = None) -> None:
        """Raw bytes reach the daemon at virtual time ``t_s`` (s) from ``addr`` (default the
        vehicle's address at that time: a spoofer or bridge on its path), outside the link model."""
        self._push(t_s, _INJECT, (data, addr))

    def pilot(self, t_s: float, msg: Any, *, system_id: int = 255, component_id: int = 190) -> None:
        """A ground station's (pilot's) pymavlink message, encoded with its ids, reaches the simulated
        autopilot at ``t_s`` (s) on the ground station's own link (the simulator's command handling
        answers it: replies to :attr:`pilot_replies`, broadcasts onto the daemon's downlink)."""
        self._push(t_s, _PILOT, (msg, system_id, component_id))

    def readdress(self, t_s: float, addr: Address) -> None:
        """From ``t_s`` (s) on the vehicle's datagrams reach the daemon from ``addr`` (a router
        restart: the old port is closed, so what the daemon sends there is lost)."""
        self._push(t_s, _READDRESS, addr)

    def blackout(self, start_s: float, duration_s: float) -> None:
        """Lose every vehicle -> daemon datagram due in [start_s, start_s + duration_s) (s)."""
        self._blackouts.append((start_s, start_s + duration_s))

    def at(self, t_s: float, fn: Callable[[VirtualFlight, float], None]) -> None:
        """Call ``fn(self, now)`` at virtual time ``t_s`` (s), after that time's other events."""
        self._push(t_s, _CALL, fn)

    def _pilot_message(self, msg: Any, system_id: int, component_id: int, now: float) -> None:
        ids = (system_id, component_id)
        codec = self._pilot_codecs.setdefault(ids, MavlinkCodec(*ids))
        for m in self._pilot_rx.feed(codec.encode(msg)):
            out = self.sim.receive(m, now)
            self.pilot_replies += [(now, o.msg) for o in out if o.to == "reply"]
            self._to_daemon([o for o in out if o.to == "all"], now)

    def _to_daemon_from(self, data: bytes, addr: Address, now: float) -> None:
        if self.recorder is not None:  # flight.tlog, or a raw row for bytes a tlog cannot delimit
            self.recorder.received(data, int((VIRTUAL_EPOCH_S + now) * 1e6), round(now * 1e6), self._rx)
        self._rx += 1
        if self._on_down is not None:
            self._on_down(data, now, addr)
        self._to_vehicle(self.loop.datagram_received(data, addr, now), now)

    # ------------------------------------------------------------------ bytes

    def _row(self, row: TruthRow) -> None:
        if self.keep_truth:
            self.truth.append(row)
        if self._truth_log is not None:
            self._truth_log(row)
        if self._on_row is not None:
            self._on_row(row)

    def _push(self, t: float, kind: int, payload: Any) -> None:
        heapq.heappush(self._events, (t, next(self._seq), kind, payload))

    def _frame(self, data: bytes, t: float) -> None:
        if self.recorder is not None:
            self.recorder.frame(data, VIRTUAL_EPOCH_S + t)

    def _to_vehicle(self, transmits: list[Transmit] | tuple[Transmit, ...], now: float) -> None:
        """The loop's datagrams onto the uplink (sent now, delivered later or lost)."""
        for data, addr in transmits:
            self._frame(data, now)
            if self._on_up is not None:
                self._on_up(data, now, addr)
            if addr != self.vehicle_addr:
                self.undelivered.append((now, addr, data))
                continue
            t = self.uplink.schedule(now, len(data))  # with sim.baud: behind the bytes before it
            if t is not None:
                self._push(t, _UP, data)

    def _to_daemon(self, out: list[Outgoing], now: float) -> None:
        """The simulation's messages, encoded as the simulator's server does, onto the downlink
        (one peer: a reply and a broadcast go to the same place), each leaving the vehicle its
        ``delay_s`` later (the serial transmit queue, as ``SimServer._transmit``)."""
        if not out:
            return
        if self.sim.boot_count != self._boot_seen:  # a reboot restarts the MAVLink sequence
            self._boot_seen = self.sim.boot_count
            self.sim_codec.mav.seq = 0
        for o in out:
            data = self.sim_codec.encode(o.msg)
            t = self.downlink.schedule(now, extra_s=o.delay_s)
            if t is not None:
                self._push(t, _DOWN, data)

    def _deliver_up(self, data: bytes, now: float) -> None:
        for m in self.sim_codec.feed(data):
            self._to_daemon(self.sim.receive(m, now), now)

    def _deliver_down(self, data: bytes, now: float) -> None:
        if any(a <= now < b for a, b in self._blackouts):
            return
        self._to_daemon_from(data, self.vehicle_addr, now)

    # ------------------------------------------------------------------ the tick

    def _start_tick(self, now: float) -> None:
        start: TickStart = self.loop.tick(now)
        self._to_vehicle(start.transmits, now)
        job = start.job
        if job is None:
            self._finish_tick(now)
            return
        res, err, wall_s = self._solve(job)
        d = self.timer.duration_s(wall_s)
        done_at = now + d
        wait_until = tick_wait_until(now, start)
        self._tick_busy = True
        if done_at <= wait_until:  # in time: the result ends the wait
            self._push(done_at, _SOLVED, (job.job_id, res, d, err))
            self._push(done_at, _FINISH, None)
        else:  # late: the tick flies h(x) at the end of its wait; the result comes after
            self._push(wait_until, _FINISH, None)
            self._push(done_at, _SOLVED, (job.job_id, res, d, err))

    def _solve(self, job: SolveJob) -> tuple[StepResult | None, str, float]:
        """The worker's computation, here and now (as :meth:`mavguide.app.service._Service.work`)."""
        t0 = time.perf_counter()
        try:
            res: StepResult | None = run_job(job, self.controller)
            err = ""
        except Exception as exc:  # a solver bug must not stop the flight: h(x) flies
            log.debug("solve raised", exc_info=True)
            res, err = None, f"{type(exc).__name__}: {exc}"
        wall = time.perf_counter() - t0
        self.solves += 1
        self.solve_wall_s += wall
        if self.keep_solves:
            self.solve_log.append((wall, res.diag.iterations if res is not None else 0))
        return res, err, wall

    def _finish_tick(self, now: float) -> None:
        self._tick_busy = False
        end = self.loop.finish_tick(now)
        self._to_vehicle(end.transmits, now)
        if end.record is not None:
            if self.keep_records:
                self.records.append(end.record)
            if self._on_tick is not None:
                self._on_tick(end.record)
            if self.recorder is not None:
                self.recorder.tick(end.record)
            elif self._spool is not None:
                self._spool.append(end.record)
        if end.exit_reason is not None and not self.exit_reason:
            self.exit_reason = end.exit_reason
        self._tick_at, missed = self._ticks.next(now)
        if missed:
            self.loop.ticks_skipped(missed, now)

    # ------------------------------------------------------------------ run

    def _next_time(self) -> float:
        t = min(self.sim.next_deadline(), self._beat_at)
        if not self._tick_busy:
            t = min(t, self._tick_at)
        if self._events:
            t = min(t, self._events[0][0])
        return t

    def step(self) -> float:
        """Handle everything due at the next event time; returns that time (s)."""
        t = self._next_time()
        self.now_s = t
        if self.sim.next_deadline() <= t:
            self._to_daemon(self.sim.advance(t), t)
        while self._events and self._events[0][0] <= t:
            _, _, kind, payload = heapq.heappop(self._events)
            if kind == _UP:
                self._deliver_up(payload, t)
            elif kind == _DOWN:
                self._deliver_down(payload, t)
            elif kind == _SOLVED:
                job_id, res, d, err = payload
                self.loop.solve_finished(job_id, res, d, err, t)
            elif kind == _FINISH:
                self._finish_tick(t)
            elif kind == _INJECT:
                data, addr = payload
                self._to_daemon_from(data, self.vehicle_addr if addr is None else addr, t)
            elif kind == _PILOT:
                msg, sysid, compid = payload
                self._pilot_message(msg, sysid, compid, t)
            elif kind == _READDRESS:
                self.vehicle_addr = payload
            elif kind == _CALL:
                payload(self, t)
        if self._beat_at <= t:
            self._to_vehicle(self.loop.heartbeat(t), t)
            self._beat_at, _ = self._beats.next(t)
        if not self._tick_busy and self._tick_at <= t:
            self._start_tick(t)
        return t

    def run(self) -> FlightResult:
        """Prebuild the solvers, fly until the loop asks to exit (or :attr:`max_time_s`), stop as
        the daemon stops (the final zero-velocity setpoint delivered), write the logs."""
        cpu0 = time.process_time()
        prebuild_solvers(getattr(self.controller, "nmpc", None), self.cfg)
        self.loop.worker_ready(0.0)
        while not self.exit_reason and self._next_time() <= self.max_time_s:
            self.step()
        reason = self.exit_reason or "time limit"
        now = self.now_s
        self._to_vehicle(self.loop.stop(reason, now), now)
        # the final setpoint reaches the vehicle (what the daemon's last datagram does)
        while self._events and any(k == _UP for _, _, k, _ in self._events):
            t, _, kind, payload = heapq.heappop(self._events)
            self.now_s = t
            if kind == _UP:
                self._deliver_up(payload, t)
        if self._truth_log is not None:
            self._truth_log.close()
        extra = {**self.loop.summary_extra(), "virtual": self._virtual_extra()}
        if self.recorder is not None:
            summary = self.recorder.close(extra, plot="inline" if self.plot else "none")
        else:  # the recorder's path without its files
            assert self._spool is not None
            summary = {"runs": [summarize_ticks(
                self._spool.ticks(), self.label,
                theta_end=self.cfg.reference.speed * self.cfg.reference.duration_s)], **extra}
            self._spool.close()
        cpu = time.process_time() - cpu0
        return FlightResult(self.records, self.truth, summary, self.now_s, cpu, reason, self.out_dir, extra)

    def _virtual_extra(self) -> dict[str, Any]:
        v = self.cfg.virtual
        return {"solve_time": v.solve_time, "solve_time_s": v.solve_time_s, "solves": self.solves,
                "solve_wall_s": round(self.solve_wall_s, 6), "t_end_s": self.now_s,
                "uplink": {"sent": self.uplink.sent, "lost": self.uplink.lost},
                "downlink": {"sent": self.downlink.sent, "lost": self.downlink.lost}}
