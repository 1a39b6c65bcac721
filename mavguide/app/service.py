"""The daemon's asyncio shell: it moves bytes, owns the worker thread and the timers, and
reads one injected clock.  Every decision is made by the pure :class:`mavguide.link.loop.GuidanceLoop`
(which owns the codec, the :class:`~mavguide.link.companion.Companion` and Algorithm 1).

Tasks, in one :class:`asyncio.TaskGroup` (one failing cancels the rest):

- the UDP endpoint's ``datagram_received`` hands each datagram to the loop (no maths, no awaits);
- ``heartbeat``: calls :meth:`GuidanceLoop.heartbeat` at 1 Hz on deadlines of the clock;
- ``control``: a tick every δ on deadlines (``next += δ``; late ticks are skipped, never
  bunched): :meth:`GuidanceLoop.tick`, then, when it returns a solve job, the job on the one
  dedicated worker thread and a wait of at most ``wait_s`` (< δ) for it, then
  :meth:`GuidanceLoop.finish_tick`; the worker measures the wall time t_p of every job with the
  same clock and reports it (late ones too) with :meth:`GuidanceLoop.solve_finished`;
- ``stop``: SIGINT/SIGTERM end the group; ``finally`` sends what :meth:`GuidanceLoop.stop`
  returns (a zero-velocity setpoint while we were commanding).

The clock (``clock``, default :func:`time.monotonic`, the clock of asyncio's default loop) is
the only time source, read in whole microseconds (:func:`microsecond_clock`); ``flight.tlog``'s
Unix timestamps (integer µs) are that clock plus the epoch offset (integer µs) taken once at
start, so each datagram's arrival time in the tlog is exactly the ``now_s`` the loop got; every
other call into the loop is in ``loop_events.csv`` with its time (a replay feeds both to the same
loop: :mod:`mavguide.app.replay`).  The compiled ``fastrti`` step (a ctypes call) and CasADi's numeric calls
release the GIL while they run; the Python around each solve (warm start, arguments, the plan,
the diagnostics: tens of µs with ``fastrti``, a few tenths of a ms with ``rti``) holds it, so the
event loop (heartbeat, reads) can wait that long behind the worker, never a whole solve.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import gc
import json
import logging
import os
import queue
import resource
import select
import signal
import socket
import threading
import time
from collections.abc import Callable, Coroutine, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, TypeVar

from mavguide.app.recorder import FlightRecorder
from mavguide.config import Config
from mavguide.control import estimation, fastrti
from mavguide.control.guidance import Guidance, StepResult
from mavguide.errors import LinkError, MavguideError
from mavguide.link.codec import MavlinkCodec
from mavguide.link.loop import Address, Controller, GuidanceLoop, SolveJob, TickStatus, Transmit, run_job
from mavguide.link.schedule import (
    HEARTBEAT_PERIOD_S,
    RETRY_PREBUILD_SPAN,
    Deadlines,
    prebuild_solvers,
    tick_wait_until,
)
from mavguide.link.tick_profile import TickProfile
from mavguide.link.write_queue import WriteQueue

__all__ = ["HEARTBEAT_PERIOD_S", "RETRY_PREBUILD_SPAN", "ServiceOptions", "TickStatus", "microsecond_clock",
           "run", "serve"]

log = logging.getLogger(__name__)
_T = TypeVar("_T")

Clock = Callable[[], float]


def microsecond_clock(clock: Clock) -> Clock:
    """``clock`` read in whole microseconds: ``round(clock() * 1e6) / 1e6`` (s).

    Every time the shell hands the loop is then ``k / 1e6`` for an integer ``k`` that a log in
    integer µs (``flight.tlog``, ``loop_events.csv``) holds exactly, and ``round(t * 1e6)``
    gives ``k`` back (exact for any clock below 2**53 µs, 285 years).
    """
    def read() -> float:
        return round(clock() * 1e6) / 1e6

    return read


def _us(t_s: float) -> int:
    """A :func:`microsecond_clock` time (s) as its integer µs."""
    return round(t_s * 1e6)


@dataclass(frozen=True, slots=True)
class ServiceOptions:
    """Command-line choices of the daemon.

    ``listen``: local UDP address to bind (PX4 SITL's offboard port 14540 by default);
    ``udp_out``: send to this fixed address instead of answering the vehicle's;
    ``exit_after_finish_s``: exit 0 this long after the trajectory ended (``None``: keep holding);
    ``serial``: talk over this serial device at this baud rate instead of UDP (a companion wired
    to the flight controller's TELEM port; pyserial, non-blocking in the event loop).
    """

    listen: Address = ("0.0.0.0", 14540)
    udp_out: Address | None = None
    engage: Literal["pilot", "auto"] = "pilot"
    system_id: int | None = None
    log_dir: Path | None = None
    exit_after_finish_s: float | None = None
    label: str = "daemon"
    signing_key: bytes | None = None  # MAVLink 2 signing (--signing-key FILE)
    serial: tuple[str, int] | None = None  # (device, baud): a serial link instead of UDP
    params_file: Path | None = None  # where a ground station's parameter save is written (TOML)


#: The "address" of the vehicle on a serial link (one peer; the loop's pinning still applies).
SERIAL_ADDR: Address = ("serial", 0)


def _open_serial(device: str, baud: int, svc: _Service) -> Any:
    """pyserial, non-blocking both ways (timeout = write_timeout = 0).  Only its reads and its
    fd are used: writes go through the event loop (:meth:`_Service.serial_writable`), because
    pyserial's ``write`` with ``write_timeout = 0`` returns a short count on POSIX (the frame's
    tail would be lost) and loops on EAGAIN (the event loop would spin)."""
    try:
        import serial  # pyserial, the optional extra "serial"
    except ImportError:
        svc.executor.shutdown(wait=False)
        raise LinkError("--serial needs pyserial: pip install 'mavguide[serial]'") from None
    try:
        return serial.Serial(device, baud, timeout=0, write_timeout=0)
    except (OSError, ValueError) as exc:
        svc.executor.shutdown(wait=False)
        raise LinkError(f"cannot open serial {device} at {baud} baud: {exc}") from exc


class SolverThread(concurrent.futures.Executor):
    """The one solver thread, as an executor: jobs run one at a time, in order.

    A daemon thread, unlike a ``ThreadPoolExecutor``'s (joined at interpreter exit): a Ctrl-C
    during a solver build or a fastrti compile (seconds, on a Raspberry Pi tens of seconds) exits
    at once instead of waiting for it; a compiler still running is killed
    (:func:`mavguide.control.fastrti.cancel_compiles`).  Nothing the thread computes outlives the
    process: the compile cache is written atomically.
    """

    def __init__(self, name: str = "mavguide-solver") -> None:
        self._jobs: queue.SimpleQueue[tuple[concurrent.futures.Future[Any], Callable[..., Any],
                                            tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[Any]:
        """Queue ``fn(*args, **kwargs)``; its future."""
        if self._closed:
            raise RuntimeError("the solver thread is shut down")
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._jobs.put((fut, functools.partial(fn, **kwargs) if kwargs else fn, args))
        return fut

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            fut, fn, args = item
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:  # the future carries it to the event loop
                fut.set_exception(exc)

    def shutdown(self, wait: bool = False, *, cancel_futures: bool = True) -> None:
        """No more jobs; queued ones are cancelled; the running one is left to the process's exit
        (``wait`` joins it: only for tests)."""
        self._closed = True
        while cancel_futures:
            try:
                item = self._jobs.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                item[0].cancel()
        self._jobs.put(None)
        if wait:
            self._thread.join()


def loop_factory(name: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The event loop ``service.event_loop`` names: ``"asyncio"`` the standard library's,
    ``"uvloop"`` uvloop's (libuv; None when it is not installed), ``"auto"`` uvloop's when
    installed, else the standard library's."""
    if name == "asyncio":
        return asyncio.new_event_loop
    try:
        import uvloop  # an optional extra: pip install 'mavguide[fast]'
    except ImportError:
        return asyncio.new_event_loop if name == "auto" else None
    return uvloop.new_event_loop  # type: ignore[no-any-return]


def event_loop_name(loop: asyncio.AbstractEventLoop) -> str:
    """``"uvloop"`` or ``"asyncio"``: which event loop runs (summary.json ``event_loop``)."""
    return "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio"


async def handoff_direct(loop: asyncio.AbstractEventLoop, executor: concurrent.futures.Executor,
                         fn: Callable[[Any], Any], arg: Any, deadline_s: float,
                         on_done: Callable[[concurrent.futures.Future[Any]], None] | None = None,
                         submitted: Callable[[], None] | None = None) -> concurrent.futures.Future[Any]:
    """Run ``fn(arg)`` on ``executor`` (the one solver thread) and wait until it ends or the loop's
    clock reaches ``deadline_s`` (``loop.time()``, s), whichever is first; its future, done or not.

    The end comes back with one ``loop.call_soon_threadsafe`` onto one asyncio future and the
    timeout is one ``loop.call_at``: no ``wrap_future`` and no ``asyncio.wait`` (a set, a waiter
    and callbacks per call), the cheaper hand-off at 50 Hz (``benchmarks/asyncio_floor.py``).
    ``on_done(fut)`` runs on the event loop when the job ends, also after the wait gave up (a
    late solve is reported when it ends); never after the loop closed.  ``submitted()`` runs once
    the job is queued (the profile's "handoff" lap); a deadline already past does not wait."""
    waiter = loop.create_future()

    def wake() -> None:
        if not waiter.done():
            waiter.set_result(None)

    def ended(cf: concurrent.futures.Future[Any]) -> None:  # the solver thread (or here, if done)
        def on_loop() -> None:
            wake()
            if on_done is not None:
                on_done(cf)
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: nobody waits
            loop.call_soon_threadsafe(on_loop)

    cf = executor.submit(fn, arg)
    cf.add_done_callback(ended)
    if submitted is not None:
        submitted()
    if deadline_s <= loop.time():
        return cf
    timer = loop.call_at(deadline_s, wake)
    try:
        await waiter
    finally:
        timer.cancel()
    return cf


class _CpuMeter:
    """The daemon process's CPU time (all threads: the loop and the solver) over the guided part
    of the flight, against the injected clock: from the first guided tick to the last tick that
    still guided (pauses in between count), and the peak resident set size.  CPU time is
    ``time.process_time`` (user + system of this process), not wall time, so a loaded machine does
    not inflate it; it is read only when guiding starts or stops."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.t0_s, self.cpu0_s = clock(), time.process_time()
        self._on = False
        self.first: tuple[float, float] | None = None  # (clock, process CPU) at the first guided tick
        self.last: tuple[float, float] | None = None   # ... when guiding last stopped

    def guiding(self, on: bool) -> None:
        """The tick just finished guided (``on``) or not."""
        if on == self._on:
            return
        self._on = on
        mark = (self.clock(), time.process_time())
        if on and self.first is None:
            self.first = mark
        if not on:
            self.last = mark

    def as_dict(self) -> dict[str, Any]:
        """``process_cpu_s`` / ``process_wall_s`` since the service started (imports and solver
        builds before it excluded), the same over the guided part and its share of one core
        (``guided_core_share``, 0.05 = 5 %), and ``max_rss_mb`` (the process's peak RSS)."""
        now, cpu = self.clock(), time.process_time()
        out: dict[str, Any] = {"process_cpu_s": round(cpu - self.cpu0_s, 4),
                               "process_wall_s": round(now - self.t0_s, 4),
                               "guided_cpu_s": None, "guided_wall_s": None, "guided_core_share": None}
        if self.first is not None and self.last is not None and self.last[0] > self.first[0]:
            wall, used = self.last[0] - self.first[0], self.last[1] - self.first[1]
            out.update(guided_cpu_s=round(used, 4), guided_wall_s=round(wall, 4),
                       guided_core_share=round(used / wall, 5))
        # Linux reports ru_maxrss in KiB (macOS in bytes; the daemon targets Linux computers)
        out["max_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
        return out


class _Shutdown(Exception):
    """Ends the task group: a signal or the end of the flight."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


_JobDone = tuple[StepResult | None, float, str]


#: datagrams read per wake-up after the one asyncio hands over, while more are queued (bounded, so
#: a flood cannot starve the timers)
DRAIN_MAX = 16
#: the largest datagram read (asyncio's datagram transport reads this much too)
_MAX_DATAGRAM = 256 * 1024


class _Protocol(asyncio.DatagramProtocol):
    """The UDP socket's events to the service.  After each datagram asyncio hands over, the
    datagrams already queued in the socket (up to :data:`DRAIN_MAX`) are read in the same
    event-loop iteration, in their order: LOCAL_POSITION_NED and ATTITUDE often arrive back to
    back, and an event-loop iteration per datagram cost more than the datagram's own work
    (``benchmarks/asyncio_floor.py``)."""

    def __init__(self, svc: _Service) -> None:
        self.svc = svc
        self.sock: socket.socket | None = None  # a dup of the transport's socket (set by serve)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.svc.on_datagram(data, addr)
        sock = self.sock
        if sock is None:
            return
        for _ in range(DRAIN_MAX):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # as asyncio's transport: to error_received, not fatal
                self.error_received(exc)
                return
            self.svc.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable while the vehicle is not up yet: not fatal
        self.svc.link_error(str(exc), self.svc.clock())


class _Service:
    """The I/O of one daemon run: socket, worker thread, timers, recorder, one clock."""

    def __init__(self, cfg: Config, opts: ServiceOptions, progress: Callable[[TickStatus], None] | None,
                 clock: Clock, controller: Controller | None,
                 fallback_controller: Controller | None = None) -> None:
        if opts.serial is not None and cfg.service.link_baud is None:
            # the line's rate is known: the requested telemetry rates are fitted to it
            cfg = replace(cfg, service=replace(cfg.service, link_baud=opts.serial[1]))
        self.cfg = cfg
        self.opts = opts
        self.progress = progress
        self.clock = clock = microsecond_clock(clock)
        self.dt_s = cfg.controller.dt_s
        now = clock()
        # read once: Unix time of the tlog = clock + epoch (both whole µs, so the sum is exact)
        self.epoch_us = _us(time.time() - now)
        self.epoch_s = self.epoch_us / 1e6
        #: the event-loop thread's time per section (wall ns; summary.json "profile")
        self.prof = TickProfile(time.perf_counter_ns, time.thread_time_ns)
        estimation.defer_compile()  # built by the solver thread after the solvers (prebuild)
        self.loop = GuidanceLoop(cfg, now_s=now, engage=opts.engage, system_id=opts.system_id,
                                 udp_out=opts.udp_out, exit_after_finish_s=opts.exit_after_finish_s,
                                 fallback_controller=fallback_controller,
                                 signing_key=opts.signing_key, unix_offset_s=self.epoch_s,
                                 profile=self.prof)
        self.cpu = _CpuMeter(clock)
        # the worker owns this controller (and its CasADi solvers); the loop thread uses the
        # GuidanceLoop's own h(x)-only instance so no CasADi object is shared between threads
        # (controller.law = "lbsc": the loop flies h(x) itself; this one then builds no NMPC)
        self.custom_controller = controller is not None
        self.controller: Controller = controller or Guidance(cfg, controller=cfg.controller.law)
        self.executor = SolverThread()
        self.transport: asyncio.DatagramTransport | None = None
        self.serial: Any = None  # a pyserial Serial with timeout = write_timeout = 0
        self.serial_out = WriteQueue(cfg.service.serial_queue_bytes)  # frames waiting for the device
        self._rx_frames = MavlinkCodec(0, 0)  # the serial byte stream cut into frames for the tlog
        self._writer_on = False  # the event loop watches the device for writability
        self.recorder = (FlightRecorder(opts.log_dir, label=opts.label, obstacles=cfg.obstacles,
                                        reference=cfg.reference)
                         if opts.log_dir else None)
        self.stopping = threading.Event()
        self._rx = 0  # datagrams (serial: chunks) handed to the loop so far (loop_events.csv's rx)
        self._rx_addr: Address | None = None  # the source of the last one
        self._reported = 0  # the last job whose solve_finished was called
        self.event("start", now, text=json.dumps({
            "t0_us": _us(now), "epoch_us": self.epoch_us, "engage": opts.engage, "system_id": opts.system_id,
            "udp_out": None if opts.udp_out is None else f"{opts.udp_out[0]}:{opts.udp_out[1]}",
            "exit_after_finish_s": opts.exit_after_finish_s, "config": cfg.source,
            "serial": opts.serial is not None, "signing": opts.signing_key is not None,
            "controller": "custom" if controller is not None else cfg.controller.law,
            "fallback_controller": "custom" if fallback_controller is not None else "lbsc"}))

    def event(self, kind: str, now: float, **kw: Any) -> None:
        """A call into the loop at ``now`` (s), for ``loop_events.csv`` (nothing without a log dir)."""
        if self.recorder is not None:
            self.recorder.events.write(kind, _us(now), self._rx, **kw)

    def frame(self, data: bytes, now: float) -> None:
        """Bytes sent or received at ``now`` (the clock, s) into the tlog (with a log dir)."""
        if self.recorder is not None:
            self.recorder.frame_us(data, self.epoch_us + _us(now))

    def link_error(self, text: str, now: float) -> None:
        self.event("link_error", now, text=text)
        self.loop.link_error(text, now)

    # ------------------------------------------------------------------ bytes

    def on_datagram(self, data: bytes, addr: Address) -> None:
        self.prof.start()
        now = self.clock()
        addr = (addr[0], addr[1])
        if self.recorder is not None:
            if addr != self._rx_addr:
                self._rx_addr = addr
                self.event("addr", now, text=f"{addr[0]}:{addr[1]}")
            # flight.tlog, or loop_events.csv's raw row for bytes a tlog cannot delimit
            self.recorder.received(data, self.epoch_us + _us(now), _us(now), self._rx)
            self.prof.lap("recorder")
        self._rx += 1
        self.send(self.loop.datagram_received(data, addr, now))
        self.save_params()
        self.build_plan()

    def save_params(self) -> None:
        """A parameter save the ground station asked for: the TOML overlay to ``params_file``
        (a small file, written atomically on the event loop), then its STATUSTEXT and ACK."""
        req = self.loop.take_param_save()
        if req is None:
            return
        path = self.opts.params_file
        if path is None:
            ok, detail = False, "no parameter file (start the daemon with --log-dir or --params-file)"
        else:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_text(req.text)
                tmp.replace(path)
                ok, detail = True, str(path)
            except OSError as exc:
                ok, detail = False, f"{path}: {exc}"
        now = self.clock()
        self.event("param_saved", now, n=int(ok), text=detail)
        self.send(self.loop.param_file_written(req, ok, detail, now))

    def on_serial_readable(self) -> None:
        """The serial device has bytes: hand them to the loop as the next chunk of the stream."""
        assert self.serial is not None
        try:
            data = self.serial.read(4096)
        except OSError as exc:  # pyserial's SerialException is an OSError
            self.link_error(f"serial read failed: {exc}", self.clock())
            return
        if not data:
            return
        self.prof.start()
        now = self.clock()
        if self.recorder is not None:  # whole frames: a read's chunk may end inside one
            for frame in self._rx_frames.feed(data, stream=True):
                self.frame(bytes(frame.get_msgbuf()), now)
            self.prof.lap("recorder")
        self._rx += 1
        self.send(self.loop.datagram_received(data, SERIAL_ADDR, now, stream=True))
        self.save_params()

    def send(self, transmits: Iterable[Transmit]) -> None:
        for data, addr in transmits:
            if self.serial is not None:
                self.serial_out.push(data)  # whole frames; the queue's rules when it is full
                continue
            if self.transport is None:
                return
            try:
                self.transport.sendto(data, addr)
            except OSError as exc:
                self.link_error(f"send to {addr[0]}:{addr[1]} failed: {exc}", self.clock())
                continue
            self.prof.lap("send")
            if self.recorder is not None:
                self.frame(data, self.clock())
                self.prof.lap("recorder")

        if self.serial is not None and len(self.serial_out):
            self.serial_writable()
            self.prof.lap("send")

    def serial_writable(self) -> None:
        """Write what the device takes now; while bytes remain the event loop calls this again
        when the device is writable (never a busy loop, never a partial frame given up)."""
        want = self._write_some()
        if want != self._writer_on:
            loop = asyncio.get_running_loop()
            if want:
                loop.add_writer(self.serial.fileno(), self.serial_writable)
            else:
                loop.remove_writer(self.serial.fileno())
            self._writer_on = want

    def _write_some(self) -> bool:
        """Offer the queue to the non-blocking device fd until it takes no more; a frame is
        logged when its last byte went.  A hard error (an unplugged adapter) drops the queue,
        counted.  Returns whether bytes remain."""
        fd = self.serial.fileno()
        while len(self.serial_out):
            chunk = self.serial_out.head()
            try:
                n = os.write(fd, chunk)
            except BlockingIOError:
                self.serial_out.blocked()
                return True
            except OSError as exc:
                self.link_error(f"serial write failed: {exc}", self.clock())
                self.serial_out.clear()
                return False
            for frame in self.serial_out.wrote(n, len(chunk)):
                if self.recorder is not None:
                    self.frame(frame, self.clock())
            if n < len(chunk):
                return True
        return False

    def summary_extra(self) -> dict[str, Any]:
        """The loop's summary extras, the process's CPU use (``cpu``), and on a serial link its
        write counters (``serial``)."""
        extra = {**self.loop.summary_extra(), "cpu": self.cpu.as_dict(),
                 "event_loop": event_loop_name(asyncio.get_running_loop())}
        if self.serial is not None:
            extra["serial"] = self.serial_out.stats.as_dict()
        return extra

    def drain_serial(self, timeout_s: float = 0.2) -> None:
        """At exit: wait up to ``timeout_s`` for the device to take what is queued (the final
        zero-velocity setpoint), so it does not go out cut short."""
        if self.serial is None:
            return
        deadline = time.monotonic() + timeout_s
        fd = self.serial.fileno()
        while self._write_some():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                log.warning("serial: %d byte(s) not written at exit (the device did not take them)",
                            self.serial_out.queued_bytes)
                return
            select.select([], [fd], [], remaining)

    # ------------------------------------------------------------------ tasks

    async def heartbeat(self) -> None:
        """HEARTBEAT at 1 Hz on deadlines of the clock (never waits for the solver;
        :class:`~mavguide.link.schedule.Deadlines`, as the virtual flight)."""
        beats = Deadlines(HEARTBEAT_PERIOD_S, start_s=self.clock())
        while True:
            self.prof.start()
            now = self.clock()
            self.event("heartbeat", now)
            self.send(self.loop.heartbeat(now))
            next_t, _ = beats.next(self.clock())
            await asyncio.sleep(max(0.0, next_t - self.clock()))

    async def control(self) -> None:
        """The control loop: one tick every δ on deadlines of the clock; a deadline more than a
        period past is skipped, never bunched (:class:`~mavguide.link.schedule.Deadlines`)."""
        ticks = Deadlines(self.dt_s, start_s=self.clock())
        while True:
            next_t, missed = ticks.next(self.clock())
            if missed:
                now = self.clock()
                self.event("skipped", now, n=missed)
                self.loop.ticks_skipped(missed, now)
            await asyncio.sleep(max(0.0, next_t - self.clock()))
            end = await self.tick(self.clock(), next_t)
            if end is not None:
                raise _Shutdown(end)

    async def tick(self, now: float, due: float | None = None) -> str | None:
        """One tick at ``now`` for the deadline ``due`` (s; default ``now``): start, run the solve
        job (if any) for at most its wait, finish.  The tick's lateness behind its deadline (whole
        µs) goes to ``loop_events.csv`` (the tick row's ``n``), so a replay hands the loop the same
        deadline."""
        prof = self.prof
        prof.start()
        late_us = 0 if due is None else max(0, _us(now) - _us(due))
        self.event("tick", now, n=late_us)
        start = self.loop.tick(now, due_s=(_us(now) - late_us) / 1e6)
        self.send(start.transmits)
        job = start.job
        if job is not None:
            loop = asyncio.get_running_loop()
            remaining = tick_wait_until(now, start) - self.clock()
            fut = await handoff_direct(loop, self.executor, self.work, job, loop.time() + remaining,
                                       functools.partial(self.report, job.job_id),
                                       functools.partial(prof.lap, "handoff"))
            prof.start()  # the wait is not the loop thread's work
            if fut.done():
                self.report(job.job_id, fut)  # idempotent: the callback may not have run yet
        t_end = self.clock()
        self.event("finish", t_end)
        end = self.loop.finish_tick(t_end)
        self.send(end.transmits)
        self.build_plan()
        if end.record is not None:
            if self.recorder is not None:
                self.recorder.tick(end.record)
                prof.lap("recorder")
            self.cpu.guiding(end.record.action == "guide")
        if end.status is not None and self.progress is not None:
            self.progress(end.status)
            prof.lap("record")
        return end.exit_reason

    def work(self, job: SolveJob) -> _JobDone:
        """Worker thread: one job, timed with the clock."""
        t0 = self.clock()
        try:
            res = run_job(job, self.controller)
        except Exception as exc:  # a solver bug must not stop the daemon: h(x) flies
            log.debug("solve raised", exc_info=True)
            return None, self.clock() - t0, f"{type(exc).__name__}: {exc}"
        return res, self.clock() - t0, ""

    def report(self, job_id: int, fut: concurrent.futures.Future[_JobDone]) -> None:
        if fut.cancelled() or fut.exception() is not None:
            return
        self.prof.start()
        res, t_p, err = fut.result()
        now = self.clock()
        if job_id > self._reported:  # a second report of a job changes nothing in the loop
            self._reported = job_id
            self.event("solved", now, job=job_id, t_p_s=t_p)
        self.loop.solve_finished(job_id, res, t_p, err, now)

    def build_plan(self) -> None:
        """The vehicle's mission is downloaded and placed (``reference.source = "mission"``): build
        its solvers on the worker thread (the worker's controller, this thread's h(x) law, every
        horizon Algorithm 1 can pick), then hand them to the loop on the event loop."""
        plan = self.loop.take_plan_request()
        if plan is None:
            return
        law = plan.cfg.controller.law
        if self.custom_controller:
            log.warning("reference.source = 'mission' with a custom controller: the worker keeps it; "
                        "the loop's h(x) flies the mission's path")

        def build() -> tuple[Controller, Controller, int]:
            g: Controller = Guidance(plan.cfg, controller=law)
            lbsc: Controller = Guidance(plan.cfg, controller="lbsc")
            return g, lbsc, self._prebuild_for(getattr(g, "nmpc", None), plan.cfg)

        def done(fut: asyncio.Future[tuple[Controller, Controller, int]]) -> None:
            if fut.cancelled():
                return
            if fut.exception() is not None:
                log.warning("building the mission's solvers failed: %s", fut.exception())
                return
            g, lbsc, n = fut.result()
            if not self.custom_controller:
                self.controller = g  # the worker is idle: the loop submits nothing until plan_ready
            if self.recorder is not None:
                self.recorder.use_plan(plan.cfg.obstacles, plan.cfg.reference)
            log.debug("mission plan: %d solvers built", n)
            now = self.clock()
            self.event("plan_ready", now)
            self.loop.plan_ready(plan, lbsc, now)

        asyncio.get_running_loop().run_in_executor(self.executor, build).add_done_callback(done)

    def _prebuild_for(self, nmpc: Any, cfg: Config) -> int:
        """Build the solver of every horizon Algorithm 1 can pick for ``cfg`` (worker thread)."""
        return prebuild_solvers(nmpc, cfg, stopping=self.stopping.is_set, clock=time.monotonic)

    def prebuild(self) -> int:
        """Worker thread, at start: build the solver of every horizon Algorithm 1 can pick.

        Building one takes longer than a solve; doing it on first use would count as a slow
        solve in t_p and fly h(x).  Interrupted by shutdown.  Returns the number built.
        """
        if self.cfg.reference.source == "mission":
            n = 0  # the path comes with the vehicle's mission (build_plan)
        else:
            n = self._prebuild_for(getattr(self.controller, "nmpc", None), self.cfg)
        if not self.stopping.is_set():  # the Kalman filter's C (estimation.defer_compile): filters
            estimation.compiled_filter(build=True)  # switch to it at their next sample
        return n

    def prebuilt(self, fut: asyncio.Future[int]) -> None:
        if fut.cancelled():
            return
        if fut.exception() is not None:  # solves will build on first use (and may fly h(x) then)
            log.warning("building the solvers failed: %s", fut.exception())
        else:
            log.debug("prebuilt %s solvers", fut.result())
        # everything alive now (modules, solvers, config) lives as long as the daemon: out of the
        # cyclic collector's way, so no full collection scans it mid-flight (one such collection
        # was a 46 ms pause of the event loop at 50 Hz, loaded); --engage auto engages after this,
        # so the one collection here delays no setpoint
        gc.collect()
        gc.freeze()
        now = self.clock()
        self.event("ready", now)
        self.loop.worker_ready(now)

    # ------------------------------------------------------------------ shutdown

    def stop(self, reason: str) -> None:
        """Final zero-velocity setpoint (when we were commanding), logs, worker shutdown."""
        now = self.clock()
        self.event("stop", now, text=reason)
        self.send(self.loop.stop(reason, now))
        self.drain_serial()
        self.stopping.set()
        self.executor.shutdown(wait=False, cancel_futures=True)
        fastrti.cancel_compiles()  # a compile in progress on the solver thread: its compiler killed
        self.cpu.guiding(False)
        if self.recorder is not None:
            # a signalled daemon must exit within 1 s: the PNG is rendered by a child process
            summary = self.recorder.close(self.summary_extra(),
                                          plot="detached" if reason == "signal" else "inline")
            run = summary.get("runs", [{}])[0]
            log.info("wrote %s (steps %s, rmse_pos %s m)", self.recorder.out_dir, run.get("steps"),
                     run.get("rmse_pos_m"))


async def _open_udp(svc: _Service, listen: Address) -> tuple[asyncio.DatagramTransport, socket.socket]:
    """Bind the daemon's UDP socket on ``listen`` for ``svc`` (its transport; the socket's
    events to :class:`_Protocol`), and a duplicate of the socket, non-blocking, that the protocol
    drains queued datagrams from (close it after the transport).  Raises OSError."""
    loop = asyncio.get_running_loop()
    transport, protocol = await loop.create_datagram_endpoint(lambda: _Protocol(svc), local_addr=listen)
    svc.transport = transport
    drain: socket.socket = transport.get_extra_info("socket").dup()  # the same socket, readable here
    drain.setblocking(False)
    protocol.sock = drain
    return transport, drain


async def serve(cfg: Config, opts: ServiceOptions, *,
                progress: Callable[[TickStatus], None] | None = None,
                stop_event: asyncio.Event | None = None,
                clock: Clock = time.monotonic,
                controller: Controller | None = None,
                fallback_controller: Controller | None = None) -> dict[str, Any]:
    """Run the daemon until SIGINT/SIGTERM, ``stop_event`` or the end of the flight.

    ``clock``: the one monotonic time source (s) of the loop, the timers and t_p;
    ``controller``: the worker's controller (the :class:`Guidance` contract; default
    ``Guidance(cfg)``), e.g. an identification excitation or an estimator in front of the NMPC;
    ``fallback_controller``: the law the loop thread flies when a solve is missing or bad
    (default h(x) of ``cfg``); a controller whose own fallback is not h(x) of the configured
    path (the identification excitation) passes itself here.
    Returns the summary extras (link and failsafe counters).  Raises :class:`LinkError`
    when the UDP socket cannot be bound.
    """
    loop = asyncio.get_running_loop()
    svc = _Service(cfg, opts, progress, clock, controller, fallback_controller)
    stop = stop_event or asyncio.Event()
    transport: asyncio.DatagramTransport | None = None
    drain: socket.socket | None = None
    if opts.serial is not None:
        svc.serial = _open_serial(*opts.serial, svc)
        loop.add_reader(svc.serial.fileno(), svc.on_serial_readable)
        log.info("listening on serial %s at %d baud; engage %s; δ = %.0f ms, solve cap %.0f ms",
                 *opts.serial, opts.engage, svc.dt_s * 1e3, svc.loop.wait_s * 1e3)
    else:
        try:
            transport, drain = await _open_udp(svc, opts.listen)
        except OSError as exc:
            svc.executor.shutdown(wait=False)
            raise LinkError(f"cannot bind UDP {opts.listen[0]}:{opts.listen[1]}: {exc}") from exc
        log.info("listening on udp %s:%d%s; engage %s; δ = %.0f ms, solve cap %.0f ms",
                 *opts.listen, f", sending to {opts.udp_out[0]}:{opts.udp_out[1]}" if opts.udp_out else "",
                 opts.engage, svc.dt_s * 1e3, svc.loop.wait_s * 1e3)
    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)

    async def watch_stop() -> None:
        await stop.wait()
        raise _Shutdown("signal")

    reason = "stopped"
    # guided ticks fly h(x) until the worker has built its solvers
    loop.run_in_executor(svc.executor, svc.prebuild).add_done_callback(svc.prebuilt)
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
        if transport is not None:
            transport.close()
        if drain is not None:
            drain.close()
        if svc.serial is not None:
            loop.remove_reader(svc.serial.fileno())
            if svc._writer_on:
                loop.remove_writer(svc.serial.fileno())
            svc.serial.close()
    return svc.summary_extra()


def run(cfg: Config, opts: ServiceOptions, *,
        progress: Callable[[TickStatus], None] | None = None) -> dict[str, Any]:
    """Blocking entry point: ``serve(...)`` on the event loop of ``service.event_loop``."""
    return run_on_loop(cfg, serve(cfg, opts, progress=progress))


def run_on_loop(cfg: Config, main: Coroutine[Any, Any, _T]) -> _T:
    """Run ``main`` to completion on a new event loop of ``service.event_loop`` (as ``asyncio.run``)."""
    factory = loop_factory(cfg.service.event_loop)
    if factory is None:
        main.close()
        raise MavguideError(f"service.event_loop = {cfg.service.event_loop!r} but uvloop is not installed "
                            "(pip install 'mavguide[fast]')")
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)
