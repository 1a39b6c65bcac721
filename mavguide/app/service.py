"""The daemon: the only asyncio module of the package.

It moves bytes and schedules calls; every decision is made by the pure parts:
:class:`mavguide.link.codec.MavlinkCodec` (bytes <-> messages), :class:`mavguide.link.companion.Companion`
(vehicle, modes, failsafes), :class:`mavguide.control.guidance.Guidance` (the command) and
:class:`mavguide.control.horizon.HorizonPolicy` (Algorithm 1).

Tasks, in one :class:`asyncio.TaskGroup` (one failing cancels the rest):

- the UDP endpoint's ``datagram_received`` feeds the codec and the companion (no maths, no awaits);
- ``heartbeat``: HEARTBEAT at 1 Hz on deadlines of the monotonic clock;
- ``control``: a tick every δ on deadlines (``next += δ``; late ticks are skipped, never
  bunched); a guided tick submits the NMPC solve to the one dedicated worker thread and waits at
  most ``solve_wait_s`` (< δ) for it; a late, failed, raising or non-finite solve sends h(x)
  saturated to u_max in the same tick; the wall time t_p of every finished solve (measured in
  the worker around the whole solve) feeds Algorithm 1 for the next horizon;
- ``stop``: SIGINT/SIGTERM end the group; ``finally`` sends one zero-velocity setpoint.

CasADi releases the GIL while it solves, so the event loop (heartbeat, reads) never waits for
the solver.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mavguide.app.recorder import FlightRecorder, TickRecord
from mavguide.config import Config
from mavguide.control.guidance import Guidance, StepResult
from mavguide.control.horizon import HorizonPolicy
from mavguide.control.nmpc import Plan
from mavguide.errors import LinkError
from mavguide.link.codec import MavlinkCodec
from mavguide.link.companion import (
    COMPANION_COMPONENT_ID,
    Action,
    Companion,
    Phase,
    TickPlan,
    command_long_message,
    heartbeat_message,
    hold_setpoint,
    setpoint_from_command,
    setpoint_message,
)

__all__ = ["ServiceOptions", "TickStatus", "run", "serve"]

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
Address = tuple[str, int]


@dataclass(frozen=True, slots=True)
class ServiceOptions:
    """Command-line choices of the daemon.

    ``listen``: local UDP address to bind (PX4 SITL's offboard port 14540 by default);
    ``udp_out``: send to this fixed address instead of answering the vehicle's;
    ``exit_after_finish_s``: exit 0 this long after the trajectory ended (``None``: keep holding).
    """

    listen: Address = ("0.0.0.0", 14540)
    udp_out: Address | None = None
    engage: Literal["pilot", "auto"] = "pilot"
    system_id: int | None = None
    log_dir: Path | None = None
    exit_after_finish_s: float | None = None
    label: str = "daemon"


@dataclass(frozen=True, slots=True)
class TickStatus:
    """What a tick did, for the progress display: times (s), N, solve wait (ms), error (m)."""

    t_wall_s: float
    t_ref_s: float
    phase: str
    action: str
    horizon: int
    solve_ms: float
    pos_err_m: float
    fallback: bool


class _Shutdown(Exception):
    """Ends the task group: a signal or the end of the flight."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class _RateLimited:
    """A WARNING at most every ``period_s``; the suppressed count goes into the next one."""

    def __init__(self, period_s: float = 2.0) -> None:
        self.period_s = period_s
        self._last = -math.inf
        self._suppressed = 0

    def warn(self, now_s: float, msg: str, *args: Any) -> None:
        if now_s - self._last >= self.period_s:
            more = f" (+{self._suppressed} more since last report)" if self._suppressed else ""
            log.warning(msg + more, *args)
            self._last = now_s
            self._suppressed = 0
        else:
            self._suppressed += 1
            log.debug(msg, *args)


@dataclass(slots=True)
class _Solve:
    """A finished worker job: result (None when it raised), wall time t_p (s), error text."""

    result: StepResult | None
    t_p_s: float
    horizon: int
    error: str = ""


@dataclass(slots=True)
class _Metrics:
    """Link-level measurements for summary.json."""

    heartbeat_sent_s: list[float] = field(default_factory=list)
    setpoints: int = 0
    commands: int = 0
    guided_setpoint_s: list[float] = field(default_factory=list)
    late_solves: int = 0
    failed_solves: int = 0
    busy_ticks: int = 0
    skipped_ticks: int = 0

    def as_dict(self) -> dict[str, Any]:
        hb = np.diff(self.heartbeat_sent_s) if len(self.heartbeat_sent_s) > 1 else np.zeros(0)
        gaps = np.diff(self.guided_setpoint_s) if len(self.guided_setpoint_s) > 1 else np.zeros(0)
        return {
            "heartbeats": len(self.heartbeat_sent_s),
            "heartbeat_period_s_min": float(hb.min()) if hb.size else None,
            "heartbeat_period_s_max": float(hb.max()) if hb.size else None,
            "setpoints": self.setpoints,
            "commands": self.commands,
            "guided_setpoint_gap_s_max": float(gaps.max()) if gaps.size else None,
            "late_solves": self.late_solves,
            "failed_solves": self.failed_solves,
            "busy_ticks": self.busy_ticks,
            "skipped_ticks": self.skipped_ticks,
        }


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, svc: _Service) -> None:
        self.svc = svc

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.svc.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable while the vehicle is not up yet: not fatal
        self.svc.link_warn.warn(time.monotonic(), "UDP error: %s", exc)


class _Service:
    """State shared by the tasks of one daemon run."""

    def __init__(self, cfg: Config, opts: ServiceOptions,
                 progress: Callable[[TickStatus], None] | None) -> None:
        self.cfg = cfg
        self.opts = opts
        self.progress = progress
        self.dt_s = cfg.controller.dt_s
        svc = cfg.service
        self.wait_s = min(svc.solve_wait_s or 0.7 * self.dt_s, 0.95 * self.dt_s)
        self.codec = MavlinkCodec(opts.system_id or 1, COMPANION_COMPONENT_ID)
        self.companion = Companion(svc, duration_s=cfg.reference.duration_s, origin=cfg.reference.origin,
                                   engage=opts.engage, system_id=opts.system_id)
        # the worker owns this Guidance (and its CasADi solvers); the loop thread uses its own
        # h(x)-only instance so no CasADi object is ever shared between the two threads
        self.guidance = Guidance(cfg)
        self.lbsc = Guidance(cfg, controller="lbsc")
        self.policy = HorizonPolicy.from_config(cfg.horizon, self.dt_s)
        self.horizon = cfg.controller.horizon
        self.previous: Plan | None = None
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                              thread_name_prefix="mavguide-solver")
        self.pending: asyncio.Future[_Solve] | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: Address | None = opts.udp_out
        self.recorder = FlightRecorder(opts.log_dir, label=opts.label) if opts.log_dir else None
        self.metrics = _Metrics()
        self.link_warn = _RateLimited()
        self.fallback_warn = _RateLimited()
        self.fallback_run = 0  # consecutive guided ticks flown by h(x)
        self.fallback_since = math.nan
        self.t0 = time.monotonic()
        self.finished_at: float | None = None
        self.exit_reason = ""
        self.loop: asyncio.AbstractEventLoop | None = None
        self.loop_t0 = 0.0
        self.stopping = threading.Event()

    # ------------------------------------------------------------------ I/O edges

    def now(self) -> float:
        assert self.loop is not None
        return self.loop.time()

    def on_datagram(self, data: bytes, addr: Address) -> None:
        """Feed the codec and the companion; learn the vehicle's address. No maths here."""
        if self.recorder is not None:
            self.recorder.frame(data, time.time())
        now = self.now()
        comp = self.companion
        had_vehicle = comp.vehicle is not None
        for msg in self.codec.feed(data):
            comp.handle(msg, now)
            v = comp.vehicle
            if v is not None and msg.get_srcSystem() == v.system_id and msg.get_srcComponent() == 1:
                if self.opts.udp_out is None:
                    self.peer = (addr[0], addr[1])
        if not had_vehicle and comp.vehicle is not None:
            self.codec.system_id = comp.vehicle.system_id  # our HEARTBEAT carries the vehicle's id

    def send(self, msg: Any) -> bool:
        if self.transport is None or self.peer is None:
            return False
        data = self.codec.encode(msg)
        try:
            self.transport.sendto(data, self.peer)
        except OSError as exc:
            self.link_warn.warn(self.now(), "UDP send to %s failed: %s", self.peer, exc)
            return False
        if self.recorder is not None:
            self.recorder.frame(data, time.time())
        return True

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.t0) * 1000.0)

    def send_setpoint(self, u: NDArray[np.float64] | None, yaw_enu_rad: float = 0.0) -> bool:
        v = self.companion.vehicle
        if v is None:
            return False
        frame = self.cfg.service.setpoint_frame
        sp = hold_setpoint(frame) if u is None else setpoint_from_command(u, frame, yaw_enu_rad)
        ok = self.send(setpoint_message(sp, target_system=v.system_id, time_boot_ms=self.boot_ms()))
        self.metrics.setpoints += ok
        return ok

    # ------------------------------------------------------------------ tasks

    async def heartbeat(self) -> None:
        """HEARTBEAT at 1 Hz on monotonic deadlines (never waits for the solver)."""
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            if self.companion.vehicle is not None or self.opts.udp_out is not None:
                if self.send(heartbeat_message()):
                    self.metrics.heartbeat_sent_s.append(loop.time())
            next_t += HEARTBEAT_PERIOD_S
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    async def control(self) -> None:
        """The control loop: one tick every δ on deadlines of the monotonic clock."""
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += self.dt_s
            delay = next_t - loop.time()
            if delay < -self.dt_s:  # more than a whole period late: skip, do not bunch ticks
                missed = int(-delay / self.dt_s)
                self.metrics.skipped_ticks += missed
                next_t += missed * self.dt_s
                self.link_warn.warn(loop.time(), "control loop %d tick(s) late", missed)
                delay = next_t - loop.time()
            await asyncio.sleep(max(0.0, delay))
            await self.tick(loop.time())
            if self.finished_at is None and self.companion.phase in (Phase.FINISHED, Phase.LANDING):
                self.finished_at = loop.time()
            if (self.opts.exit_after_finish_s is not None and self.finished_at is not None
                    and loop.time() - self.finished_at >= self.opts.exit_after_finish_s):
                raise _Shutdown("flight finished")

    async def tick(self, now: float) -> None:
        plan = self.companion.tick(now)
        for level, text in plan.events:
            getattr(log, level)(text)
        v = self.companion.vehicle
        for req in plan.commands:
            if v is not None and self.send(command_long_message(req, target_system=v.system_id)):
                self.metrics.commands += 1
                log.debug("sent %s (confirmation %d)", req.label, req.confirmation)
        if plan.action is Action.GUIDE:
            await self.guide(plan, now)
        elif plan.action is Action.HOLD:
            self.send_setpoint(None)
            self.record(plan, now, np.zeros(4))
        elif v is not None:
            self.record(plan, now, np.full(4, np.nan))

    async def guide(self, plan: TickPlan, now: float) -> None:
        assert plan.x is not None
        x, t_ref, off = plan.x, plan.t_ref_s, plan.offset_m
        res: StepResult | None = None
        t_p = math.nan
        waited = math.nan
        reason = ""
        if self.pending is not None and not self.pending.done():
            self.metrics.busy_ticks += 1
            reason = "solver still busy with an overrun solve"
        else:
            fut = asyncio.get_running_loop().run_in_executor(
                self.executor, self.solve_job, x, t_ref, off, self.horizon, self.previous)
            fut.add_done_callback(self.on_solved)
            self.pending = fut
            t_sub = time.perf_counter()
            try:
                done = await asyncio.wait_for(asyncio.shield(fut), timeout=self.wait_s)
            except TimeoutError:
                self.metrics.late_solves += 1
                reason = f"solve overran its {self.wait_s * 1e3:.0f} ms cap"
            else:
                t_p = done.t_p_s
                if done.result is None:
                    self.metrics.failed_solves += 1
                    reason = f"solver raised: {done.error}"
                else:
                    res = done.result
            waited = (time.perf_counter() - t_sub) * 1e3
        if res is not None:
            u = res.command
            if not (np.all(np.isfinite(u)) and np.max(np.abs(u)) <= self.cfg.controller.u_max * (1 + 1e-9)):
                self.metrics.failed_solves += 1
                reason, res = "non-finite or out-of-box command from the solver", None
            elif res.diag.fallback:
                self.metrics.failed_solves += 1
                reason = res.diag.reason or f"NMPC {res.diag.status}"
        if res is None:
            fb = self.lbsc.fallback(x, t_ref, off, status="fallback", reason=reason, horizon=self.horizon)
            res = dataclasses.replace(fb, diag=dataclasses.replace(fb.diag, fallback=True))
        if res.diag.fallback:
            self.fallback_warn.warn(now, "NMPC fallback to h(x) at t = %.2f s: %s", t_ref,
                                    res.diag.reason or reason)
            if self.fallback_run == 0:
                self.fallback_since = t_ref
            self.fallback_run += 1
        elif self.fallback_run:
            log.warning("NMPC solves again at t = %.2f s after %d h(x) fallback tick(s) since t = %.2f s",
                        t_ref, self.fallback_run, self.fallback_since)
            self.fallback_run = 0
        if not self.companion.may_command():  # the pilot took over while we were solving
            log.debug("mode changed during the solve: command at t = %.2f s not sent", t_ref)
            self.record(plan, now, np.full(4, np.nan), res, waited, t_p)
            return
        self.send_setpoint(res.command, float(x[3]))
        self.metrics.guided_setpoint_s.append(asyncio.get_running_loop().time())
        self.record(plan, now, res.command, res, waited, t_p)

    def solve_job(self, x: NDArray[np.float64], t_ref: float, off: tuple[float, float, float], n: int,
                  previous: Plan | None) -> _Solve:
        """Runs on the worker thread: one guidance step, timed (wall clock), faults injected."""
        t0 = time.perf_counter()
        svc = self.cfg.service
        try:
            fault = svc.fault_solve if svc.fault_window_s[0] <= t_ref < svc.fault_window_s[1] else "none"
            if fault == "delay":
                time.sleep(svc.fault_delay_s)  # releases the GIL, like a long CasADi solve
            if fault == "fail":
                res = self.guidance.fallback(x, t_ref, off, status="injected_failure", horizon=n,
                                             reason="fault injection: service.fault_solve = 'fail'")
                res = dataclasses.replace(res, diag=dataclasses.replace(res.diag, fallback=True))
            else:
                res = self.guidance.step(x, t_ref, previous, horizon=n, offset_m=off)
                if fault == "nonfinite":
                    res = dataclasses.replace(res, command=np.full(4, np.nan))
        except Exception as exc:  # a solver bug must not stop the daemon: h(x) flies
            log.debug("solve raised", exc_info=True)
            return _Solve(None, time.perf_counter() - t0, n, f"{type(exc).__name__}: {exc}")
        return _Solve(res, time.perf_counter() - t0, n)

    def prebuild(self) -> int:
        """Worker thread, at start: build the solver of every horizon Algorithm 1 can pick.

        Building one takes longer than a solve; doing it on first use would count as a slow
        solve in t_p and fly h(x).  Interrupted by shutdown.  Returns the number built.
        """
        nmpc = self.guidance.nmpc
        if nmpc is None:
            return 0
        h = self.cfg.horizon
        ns = range(h.n_min, h.n_max + 1) if h.adaptive else [self.cfg.controller.horizon]
        built = 0
        for n in sorted(ns, key=lambda n: abs(n - self.cfg.controller.horizon)):
            if self.stopping.is_set():
                break
            nmpc.built(n)
            built += 1
        return built

    def on_solved(self, fut: asyncio.Future[_Solve]) -> None:
        """Every finished solve, on time or late: Algorithm 1 and the warm start."""
        if fut.cancelled():
            return
        done = fut.result()
        new_n = self.policy.next_n(done.horizon, done.t_p_s)
        if new_n != self.horizon:
            log.debug("horizon %d -> %d (t_p = %.1f ms)", self.horizon, new_n, done.t_p_s * 1e3)
        self.horizon = new_n
        if done.result is not None and done.result.plan is not None and done.result.plan.success:
            self.previous = done.result.plan

    def record(self, plan: TickPlan, now: float, u: NDArray[np.float64], res: StepResult | None = None,
               waited_ms: float = math.nan, t_p_s: float = math.nan) -> None:
        comp = self.companion
        x = plan.x if plan.x is not None else (comp.state() if comp.has_state else np.full(8, np.nan))
        t_ref = comp.reference_time_s(now)
        xr = self.lbsc.reference.at(t_ref, plan.offset_m)[0] if math.isfinite(t_ref) else np.full(8, np.nan)
        if self.recorder is not None:
            d = res.diag if res is not None else None
            self.recorder.tick(TickRecord(
                t_wall_s=now - self.loop_t0,
                t_ref_s=t_ref, phase=str(plan.phase), action=str(plan.action), x=np.asarray(x, float),
                x_ref=xr, u=np.asarray(u, float), horizon=d.horizon if d else 0, solve_wait_ms=waited_ms,
                t_p_ms=t_p_s * 1e3 if d and not d.fallback else math.nan, status=d.status if d else "",
                fallback=bool(d.fallback) if d else False, slack=d.slack if d else math.nan,
                lyapunov=d.lyapunov if d else math.nan, clearance_m=d.clearance_m if d else None,
                reason=d.reason if d else comp.reason,
            ))
        if self.progress is not None:
            err = float(np.linalg.norm(x[0:3] - xr[0:3])) if res is not None else math.nan
            self.progress(TickStatus(
                t_wall_s=now - self.loop_t0, t_ref_s=t_ref, phase=str(plan.phase),
                action=str(plan.action), horizon=res.diag.horizon if res else 0, solve_ms=waited_ms,
                pos_err_m=err, fallback=bool(res.diag.fallback) if res else False))

    # ------------------------------------------------------------------ shutdown

    def stop(self, reason: str) -> None:
        """Final zero-velocity setpoint (when we were commanding), logs, worker shutdown."""
        self.exit_reason = reason
        if self.companion.stop(reason) and self.send_setpoint(None):
            log.info("%s: sent a zero-velocity setpoint", reason)
        self.stopping.set()
        self.executor.shutdown(wait=False, cancel_futures=True)
        if self.recorder is not None:
            # a signalled daemon must exit within 1 s: the PNG is rendered by a child process
            summary = self.recorder.close(self.summary_extra(),
                                          plot="detached" if reason == "signal" else "inline")
            run = summary.get("runs", [{}])[0]
            log.info("wrote %s (steps %s, rmse_pos %s m)", self.recorder.out_dir, run.get("steps"),
                     run.get("rmse_pos_m"))

    def summary_extra(self) -> dict[str, Any]:
        v = self.companion.vehicle
        st = self.codec.stats
        return {
            "config": self.cfg.source,
            "exit_reason": self.exit_reason,
            "final_phase": str(self.companion.phase),
            "failsafe_reason": self.companion.reason,
            "vehicle": None if v is None else {"system_id": v.system_id, "autopilot": v.autopilot.value,
                                               "mode": v.mode, "armed": v.armed},
            "codec": {"datagrams": st.datagrams, "messages": st.messages, "bad": st.bad},
            "companion": self.companion.stats.as_dict(),
            "link": self.metrics.as_dict(),
        }


async def serve(cfg: Config, opts: ServiceOptions, *,
                progress: Callable[[TickStatus], None] | None = None,
                stop_event: asyncio.Event | None = None) -> dict[str, Any]:
    """Run the daemon until SIGINT/SIGTERM, ``stop_event`` or the end of the flight.

    Returns the summary extras (link and failsafe counters).  Raises :class:`LinkError`
    when the UDP socket cannot be bound.
    """
    loop = asyncio.get_running_loop()
    svc = _Service(cfg, opts, progress)
    svc.loop = loop
    svc.loop_t0 = loop.time()
    stop = stop_event or asyncio.Event()
    try:
        transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(svc), local_addr=opts.listen)
    except OSError as exc:
        svc.executor.shutdown(wait=False)
        raise LinkError(f"cannot bind UDP {opts.listen[0]}:{opts.listen[1]}: {exc}") from exc
    svc.transport = transport  # type: ignore[assignment]
    log.info("listening on udp %s:%d%s; engage %s; δ = %.0f ms, solve cap %.0f ms",
             *opts.listen, f", sending to {opts.udp_out[0]}:{opts.udp_out[1]}" if opts.udp_out else "",
             opts.engage, svc.dt_s * 1e3, svc.wait_s * 1e3)
    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)

    async def watch_stop() -> None:
        await stop.wait()
        raise _Shutdown("signal")

    reason = "stopped"
    prebuilt = loop.run_in_executor(svc.executor, svc.prebuild)
    prebuilt.add_done_callback(lambda f: log.debug("prebuilt %s solvers", f.result()) if not f.cancelled()
                               and f.exception() is None else None)
    svc.pending = prebuilt  # type: ignore[assignment]  # guided ticks fly h(x) until it is done
    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(svc.heartbeat(), name="heartbeat")
            tg.create_task(svc.control(), name="control")
            tg.create_task(watch_stop(), name="stop")
    except* _Shutdown as eg:
        first = eg.exceptions[0]
        reason = first.reason if isinstance(first, _Shutdown) else str(first)
    finally:
        for installed_sig in installed:
            loop.remove_signal_handler(installed_sig)
        svc.stop(reason)
        transport.close()
    return svc.summary_extra()


def run(cfg: Config, opts: ServiceOptions, *,
        progress: Callable[[TickStatus], None] | None = None) -> dict[str, Any]:
    """Blocking entry point: ``asyncio.run(serve(...))``."""
    return asyncio.run(serve(cfg, opts, progress=progress))
