"""The daemon's guidance loop, sans I/O: every decision of a control tick, time passed in.

:class:`GuidanceLoop` is to :mod:`mavguide.app.service` what aioquic's ``QuicConnection`` is to its
``asyncio/protocol.py``: the asyncio shell hands it events with the time they happened (``now_s``,
monotonic seconds of the one injected clock) and sends what it returns; the loop never reads a
clock, a socket or a thread.  It owns the codec (bytes <-> messages), the
:class:`~mavguide.link.companion.Companion` (vehicle, modes, failsafes), the vehicle's address,
Algorithm 1 (:class:`~mavguide.control.horizon.HorizonPolicy`), the warm start, the output check,
the h(x) fallback and the link metrics.

Events (the shell calls them on the event-loop thread):

- :meth:`GuidanceLoop.datagram_received` ``(data, addr, now_s)``: one UDP datagram (the
  vehicle's address is fixed by its first heartbeat; see :meth:`GuidanceLoop._from_vehicle`);
  returns the datagrams to send at once (answers to the vehicle's TIMESYNC requests);
- :meth:`GuidanceLoop.heartbeat` ``(now_s)``: the 1 Hz timer; returns the HEARTBEAT to send;
- :meth:`GuidanceLoop.tick` ``(now_s)``: a control tick starts; returns the datagrams to send now
  and, on a guided tick with an idle worker, the :class:`SolveJob` to hand to the worker and how
  long to wait for it (``wait_s``);
- :meth:`GuidanceLoop.solve_finished` ``(job_id, result, t_p_s, error, now_s)``: the worker
  finished a job (on time or late): Algorithm 1 and the warm start;
- :meth:`GuidanceLoop.finish_tick` ``(now_s)``: the tick's wait is over (the result came or the
  cap passed): which command flies, the setpoint to send, the log record, whether to exit;
- :meth:`GuidanceLoop.worker_ready`, :meth:`GuidanceLoop.ticks_skipped`,
  :meth:`GuidanceLoop.link_error`, :meth:`GuidanceLoop.stop`.

Rules of a guided tick (unchanged from the earlier in-shell version):

- never two solves at once: while the worker is busy (building solvers at start, or a solve
  that overran its cap) a guided tick flies h(x) and counts a busy tick;
- a result that did not arrive within ``wait_s``, raised, is non-finite or outside the box
  ‖u‖∞ ≤ u_max, or is the NMPC's own fallback, flies h(x) saturated (:meth:`Guidance.fallback`
  of the injected ``fallback_controller``) in the same tick; fallback episodes are logged
  once at the start (rate limited) and once at the end;
- every finished solve's wall time t_p (late ones included) picks the next N (Algorithm 1),
  counted from its tick's deadline when that is longer (:meth:`GuidanceLoop.solve_finished`);
  a successful plan becomes the next warm start, unless a tick that did not guide (hold, stale
  state, silence) ended since its job was handed out: such a tick drops the warm start;
- the rate term's û₋₁ (``controller.r_rate_diag``) is the command actually sent last (h(x) on a
  fallback tick, zero on a hold, zero after a tick that sent nothing), never the last plan's û₀;
- a tick the shell never finished (:meth:`GuidanceLoop.tick` called again first) is abandoned:
  nothing of it was sent, so nothing of it reaches the delay compensation, the metrics or û₋₁;
- a command computed while a heartbeat showing a pilot takeover arrived is not sent;
- ``controller.law = "lbsc"``: every guided tick flies sat h(x) of (17)–(18) (the fallback
  controller's :meth:`Guidance.fallback`, status ``"lbsc"``, not counted as a fallback) computed
  on the loop thread from the same (compensated) state, and no job goes to the worker; the
  companion's failsafes (stale state, takeover, hold, reboot, …), the output check and the
  takeover-during-the-tick rule are the same as for the NMPC.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import Config, solve_timing
from mavguide.control.estimation import DelayCompensator
from mavguide.control.guidance import Guidance, StepResult
from mavguide.control.horizon import HorizonPolicy
from mavguide.control.nmpc import Plan
from mavguide.control.progress import Patience, ProgressClock
from mavguide.control.reference import PathError, Reference, at_rate, contour_lag
from mavguide.control.runtime import RuntimeParams
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.companion import Action, Autopilot, Companion, Phase, TickPlan
from mavguide.link.gcs import GroundStation, SaveRequest, event_severity, system_status
from mavguide.link.messages import (
    COMPANION_COMPONENT_ID,
    SETPOINT_YAW_RATE_LIMIT_RAD_S,
    command_long_message,
    heartbeat_message,
    hold_setpoint,
    setpoint_from_command,
    setpoint_message,
)
from mavguide.link.mission_plan import MissionPlan
from mavguide.link.mission_source import MissionSource
from mavguide.link.signing import enable_signing, signing_timestamp
from mavguide.link.tick_profile import Histogram, TickProfile
from mavguide.link.timesync import LinkLatency, TimesyncAnswerer

__all__ = [
    "Address",
    "Controller",
    "EventGaps",
    "GuidanceLoop",
    "LoopMetrics",
    "RateLimited",
    "SolveJob",
    "TickEnd",
    "TickRecord",
    "TickStart",
    "TickStatus",
    "Transmit",
    "run_job",
]

log = logging.getLogger(__name__)

#: The running mean of the solve time (the delay compensation's share for the solve) keeps
#: SOLVE_MEAN_KEEP of itself per SOLVE_MEAN_PERIOD_S of ticks: a time constant of 0.45 s at any δ.
SOLVE_MEAN_KEEP = 0.8
SOLVE_MEAN_PERIOD_S = 0.1

#: The shell's clock is read in whole µs: times closer than this are the same time (s).
CLOCK_RESOLUTION_S = 1e-6

Address = tuple[str, int]
#: A datagram to send: (bytes, destination address).
Transmit = tuple[bytes, Address]


class Controller(Protocol):
    """What the loop needs of a controller (the contract of :class:`Guidance`)."""

    reference: Reference

    def step(self, x: ArrayLike, t_s: float, previous: Plan | None = None, *,
             horizon: int | None = None, u_prev: ArrayLike | None = None,
             params: RuntimeParams | None = None) -> StepResult: ...

    def fallback(self, x: ArrayLike, t_s: float, *,
                 status: str = "lbsc", reason: str = "", horizon: int = 0,
                 params: RuntimeParams | None = None) -> StepResult: ...


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One control tick as logged (a row of ``guidance.csv``).

    Times (s): ``t_wall_s`` the tick, monotonic since the daemon started; ``t_ref_s`` the tick's
    reference time (tick − engage; NaN before the engage); ``t_x_s`` the reference time of the
    instant the logged ``x`` describes: its LOCAL_POSITION_NED's vehicle timestamp mapped onto the
    loop clock (:class:`~mavguide.control.estimation.VehicleClock`) minus the one-way link latency,
    minus the engage time (negative on the first guided tick: the sample predates the engage) —
    ``t_ref_s − t_x_s`` is the telemetry's age at the tick; ``t_law_s``
    the reference time the command was computed for (``t_ref_s`` plus the delay compensation's
    lead, the time of the predicted state; ``t_ref_s`` without it; NaN when nothing was computed).
    ``x`` (8,) ENU/FLU the measured state (the latest accepted telemetry at the tick, before any
    filter or prediction), ``x_ref`` the reference at ``t_x_s`` (so ``x − x_ref`` is the tracking
    error at one instant), NaN when unknown — positions in the path frame
    from the first guided tick on (``reference.origin = "engage"`` translates them there at engage,
    re-anchored on estimator resets), in the vehicle's local frame before; ``u`` (4,) the command
    sent (FLU, z up, CCW; zeros for hold, NaN when nothing was sent); ``solve_wait_ms`` how long
    the tick waited for the worker; ``t_p_ms`` the solver's wall time t_p of the solve whose
    command was sent (NaN for h(x)); ``t_horizon_ms`` the time Algorithm 1 judged that solve by
    (:meth:`GuidanceLoop.solve_finished`: the larger of t_p and the time from its tick's deadline
    to its result; the next guided tick's ``horizon`` follows from it; NaN for h(x)).

    Progress along the path (both timings; ``reference.timing = "progress"`` makes τ a decision,
    see :class:`~mavguide.control.progress.ProgressClock`): ``theta`` the path parameter
    θ = v_t·τ + φ at the tick (``t_ref_s``), ``v_theta`` dθ/dt from the tick on (v_t under the
    clock; NaN when not guiding), ``contouring_m`` ‖e_c‖ and ``lag_m`` e_l of ``x`` against the
    reference point at ``t_x_s`` (:func:`~mavguide.control.reference.contour_lag`: across and
    along the path's tangent there; ``lag_m`` > 0 ahead of it).
    """

    t_wall_s: float
    t_ref_s: float
    phase: str
    action: str
    x: NDArray[np.float64]
    x_ref: NDArray[np.float64]
    u: NDArray[np.float64]
    horizon: int = 0
    solve_wait_ms: float = math.nan
    t_p_ms: float = math.nan
    status: str = ""
    fallback: bool = False
    slack: float = math.nan
    lyapunov: float = math.nan
    clearance_m: float | None = None
    reason: str = ""
    cert_bound: float = math.nan   # the discrete certificate's bound on V at the next tick
    cert_scale: float = math.nan   # its projection of the plan's û₀ toward sat h (1: unchanged)
    t_x_s: float = math.nan        # the reference time the logged x describes (s)
    t_law_s: float = math.nan      # the reference time the command was computed for (s)
    theta: float = math.nan        # θ at the tick (path units)
    v_theta: float = math.nan      # dθ/dt from the tick on (path units per s)
    contouring_m: float = math.nan  # ‖e_c‖ of x at t_x_s (m)
    lag_m: float = math.nan        # e_l of x at t_x_s (m, > 0 ahead)
    cert_v1: float = math.nan      # the model's V(x̂₁) under the flown command (the certificate's left side)
    t_horizon_ms: float = math.nan  # the time Algorithm 1 judged the flown solve by (ms)
    #: the daemon's own position estimate (3,) at the tick (ENU, m, the frame of ``x``): the filter's
    #: (``compensation.filter``), else the measured position ``x`` (not in guidance.csv)
    est_pos_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    t_est_s: float = math.nan      # the reference time est_pos_m describes (s; the filter's own time)

    def row(self) -> list[Any]:
        """The CSV row (times to 0.1 ms, every other number to 6 significant digits)."""
        # one %-format for the 24 numbers, then split: the strings f"{v:.6g}" gives, at a fifth of
        # the cost of 24 format calls (no number's text has a comma)
        nums = (_ROW_NUMS % (*self.x.tolist(), *self.x_ref.tolist(), *self.u.tolist())).split(",")
        tail = (_ROW_TAIL % (self.solve_wait_ms, self.t_p_ms)).split(",")
        end = (_ROW_END % (self.cert_bound, self.cert_scale, self.theta, self.v_theta,
                           self.contouring_m, self.lag_m, self.cert_v1, self.t_horizon_ms)).split(",")
        return [_ROW_TIMES % self.t_wall_s, _ROW_TIMES % self.t_ref_s, _ROW_TIMES % self.t_x_s,
                _ROW_TIMES % self.t_law_s, self.phase, self.action, *nums,
                self.horizon, *tail, self.status, int(self.fallback),
                _ROW_G % self.slack, _ROW_G % self.lyapunov,
                "" if self.clearance_m is None else _ROW_G % self.clearance_m, self.reason, *end]


_ROW_TIMES = "%.4f"
_ROW_G = "%.6g"
_ROW_NUMS = ",".join(["%.6g"] * 20)
_ROW_TAIL = "%.6g,%.6g"
_ROW_END = ",".join(["%.6g"] * 8)


@dataclass(frozen=True, slots=True)
class TickStatus:
    """What a tick did, for the progress display: times (s), N, solve wait (ms), error (m).

    ``pos_err_m``: ‖p − p_r‖ of the record, the measured position against the reference at the
    time it describes (:class:`TickRecord` ``t_x_s``); NaN when no command was computed."""

    t_wall_s: float
    t_ref_s: float
    phase: str
    action: str
    horizon: int
    solve_ms: float
    pos_err_m: float
    fallback: bool


class RateLimited:
    """A WARNING at most every ``period_s`` (of the ``now_s`` passed in); the suppressed count
    goes into the next one."""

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


@dataclass(frozen=True, slots=True)
class SolveJob:
    """One guidance step for the worker: state x (8,) ENU/FLU in the path frame, reference time (s),
    horizon N, warm start, ``u_prev`` (4,) FLU the last command actually sent (the rate term's
    û₋₁) and the run-time parameters of the problem at the tick (``None``: the configured ones)."""

    job_id: int
    x: NDArray[np.float64]
    t_ref_s: float
    horizon: int
    previous: Plan | None
    u_prev: NDArray[np.float64] = field(default_factory=lambda: np.zeros(4))
    params: RuntimeParams | None = None
    rate_prev: float | None = None  # progress timing: the rate dτ/dt flown last (None: the clock)
    rate_min: float = 0.0  # progress timing: the patience floor s_min (mavguide.control.progress.Patience)


def run_job(job: SolveJob, controller: Controller) -> StepResult:
    """The worker's computation of a job: ``controller.step`` (faults are injected by wrapping
    the controller, as the tests do, never here)."""
    if job.rate_prev is None:
        return controller.step(job.x, job.t_ref_s, job.previous, horizon=job.horizon, u_prev=job.u_prev,
                               params=job.params)
    # progress timing: only Guidance takes the last rate (the keyword is not in Controller)
    step = typing.cast(Any, controller).step
    return step(job.x, job.t_ref_s, job.previous, horizon=job.horizon,  # type: ignore[no-any-return]
                u_prev=job.u_prev, params=job.params, rate_prev=job.rate_prev, rate_min=job.rate_min)


#: phases in which the ground station gets NAMED_VALUE_FLOAT (a flight in progress)
_FLYING = (Phase.STARTING, Phase.GUIDING, Phase.STALE, Phase.LANDING, Phase.FINISHED)
#: phases a flight never leaves by itself (restart the daemon to fly again)
_ENDED = (Phase.TAKEOVER, Phase.FAILSAFE, Phase.LOST, Phase.REBOOT, Phase.REFUSED)


@dataclass(frozen=True, slots=True)
class TickStart:
    """What to do when a tick starts: send ``transmits``; hand ``job`` (if any) to the worker
    and wait at most ``wait_s`` (s) for it before calling :meth:`GuidanceLoop.finish_tick`."""

    transmits: tuple[Transmit, ...]
    job: SolveJob | None
    wait_s: float


@dataclass(frozen=True, slots=True)
class TickEnd:
    """What a tick ends with: datagrams to send, the log record, the progress line, and
    ``exit_reason`` when the daemon should exit now (``--exit-after-finish``, or the flown
    controller's own end of the flight: ``Diagnostics.finished``)."""

    transmits: tuple[Transmit, ...]
    record: TickRecord | None
    status: TickStatus | None
    exit_reason: str | None = None


@dataclass(slots=True)
class EventGaps:
    """Count of events and the smallest and largest gap between consecutive ones (s), kept as
    running values (constant memory over a flight of any length; the same floats as
    ``np.diff`` of the times)."""

    count: int = 0
    last_s: float = math.nan
    min_gap_s: float | None = None
    max_gap_s: float | None = None

    def add(self, t_s: float) -> None:
        """An event at ``t_s`` (s, not before the last)."""
        if self.count:
            gap = t_s - self.last_s
            self.min_gap_s = gap if self.min_gap_s is None else min(self.min_gap_s, gap)
            self.max_gap_s = gap if self.max_gap_s is None else max(self.max_gap_s, gap)
        self.count += 1
        self.last_s = t_s


@dataclass(slots=True)
class LoopMetrics:
    """Link-level measurements for summary.json (times in the loop's clock, s)."""

    heartbeats_sent: EventGaps = field(default_factory=EventGaps)
    setpoints: int = 0
    commands: int = 0
    guided_setpoints: EventGaps = field(default_factory=EventGaps)  # guided setpoints sent
    late_solves: int = 0
    failed_solves: int = 0
    busy_ticks: int = 0
    skipped_ticks: int = 0
    abandoned_ticks: int = 0  # ticks the shell never finished (nothing of them sent)
    #: guided ticks that held instead: the state went bad while their command was computed
    held_after_solve: int = 0
    link_errors: int = 0
    other_address: int = 0  # messages with the vehicle's system id from another address (dropped)
    repins: int = 0         # vehicle address changes (router restart)
    #: per guided setpoint sent: its send time minus the arrival of the newest telemetry sample
    #: (LOCAL_POSITION_NED or ATTITUDE) the tick's state was built from (ms, loop clock)
    telemetry_to_setpoint_ms: Histogram = field(default_factory=Histogram)

    def as_dict(self) -> dict[str, Any]:
        hb, sp = self.heartbeats_sent, self.guided_setpoints
        return {
            "heartbeats": hb.count,
            "heartbeat_period_s_min": hb.min_gap_s,
            "heartbeat_period_s_max": hb.max_gap_s,
            "setpoints": self.setpoints,
            "commands": self.commands,
            "guided_setpoint_gap_s_max": sp.max_gap_s,
            "late_solves": self.late_solves,
            "failed_solves": self.failed_solves,
            "busy_ticks": self.busy_ticks,
            "skipped_ticks": self.skipped_ticks,
            "abandoned_ticks": self.abandoned_ticks,
            "held_after_solve": self.held_after_solve,
            "link_errors": self.link_errors,
            "other_address": self.other_address,
            "repins": self.repins,
        }

    def latency_dict(self) -> dict[str, Any]:
        """Telemetry-to-setpoint latency of the guided setpoints (ms): count, mean, p50, p90, p99, max."""
        return self.telemetry_to_setpoint_ms.summary(digits=3)


@dataclass(slots=True)
class _Done:
    result: StepResult | None
    t_p_s: float
    error: str
    t_horizon_s: float  # the time Algorithm 1 judged the solve by (s; :meth:`GuidanceLoop.solve_finished`)


@dataclass(slots=True)
class _Tick:
    """The tick between :meth:`GuidanceLoop.tick` and :meth:`GuidanceLoop.finish_tick`."""

    now_s: float
    plan: TickPlan
    job: SolveJob | None = None
    busy_reason: str = ""
    measured: TickPlan | None = None  # the companion's plan before delay compensation (recorded)
    sample_s: float = math.nan  # loop-clock time the measured state describes (s)
    sample_rx_s: float = math.nan  # arrival of the newest telemetry sample the state is built from (s)
    law_lbsc: bool = False  # controller.law = "lbsc": h(x) flies, no job
    params: RuntimeParams | None = None  # the run-time parameters at the tick's start
    estimate_events: int = 0  # the vehicle-estimate events (jumps, resets, bad flags) seen at its start



def _yaw_rate_clipped(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """``u`` (4,) FLU with u_ψ clipped to ±:data:`SETPOINT_YAW_RATE_LIMIT_RAD_S` (a new array), or
    ``u`` itself when within."""
    lim = SETPOINT_YAW_RATE_LIMIT_RAD_S
    if abs(float(u[3])) <= lim:
        return u
    out = np.array(u, dtype=float)
    out[3] = math.copysign(lim, float(u[3]))
    return out

class GuidanceLoop:
    """Every decision of the daemon (pure: events in with ``now_s``, datagrams and records out).

    Parameters
    ----------
    cfg
        The whole configuration.
    now_s
        The loop clock at start (s); ``time_boot_ms`` of our setpoints and ``t_wall_s`` of the
        records count from here.
    engage, system_id
        As :class:`~mavguide.link.companion.Companion`.
    udp_out
        Send to this fixed address; ``None``: to the vehicle's address.
    exit_after_finish_s
        :meth:`finish_tick` asks to exit this long after the trajectory ended (``None``: never).
    signing_key, unix_offset_s
        MAVLink 2 signing (``--signing-key``): the 32-byte key; everything sent is signed,
        unsigned or wrongly signed input is refused (pymavlink's counters, in the summary).
        ``unix_offset_s``: Unix time minus the loop clock (s), for the signing timestamps.
    profile
        A :class:`~mavguide.link.tick_profile.TickProfile` with the shell's counter: the events
        lap its sections from the shell's :meth:`TickProfile.start` (default: off).
    fallback_controller
        The h(x) law flown when a solve is missing or bad (the loop thread's own instance, so no
        CasADi object is shared with the worker); default ``Guidance(cfg, controller="lbsc")``.
        The worker's controller (``Guidance.step``) is the shell's: the loop only describes the
        job (:class:`SolveJob`, :func:`run_job`).
    """

    def __init__(self, cfg: Config, *, now_s: float, engage: Literal["pilot", "auto"] = "pilot",
                 system_id: int | None = None, udp_out: Address | None = None,
                 exit_after_finish_s: float | None = None,
                 fallback_controller: Controller | None = None,
                 signing_key: bytes | None = None, unix_offset_s: float = 0.0,
                 profile: TickProfile | None = None) -> None:
        self.cfg = cfg
        #: where the event-loop thread's time goes (the shell's counter; off by default)
        self.profile = profile or TickProfile()
        self.dt_s = cfg.controller.dt_s
        svc = cfg.service
        # one budget: Algorithm 1 judges t_p against budget_s, the tick waits budget_s + the margin
        budget_s, self.wait_s = solve_timing(cfg)
        self.codec = MavlinkCodec(system_id or 1, COMPANION_COMPONENT_ID)
        self.lbsc: Controller = fallback_controller or Guidance(cfg, controller="lbsc")
        self.law = cfg.controller.law  # "nmpc": solves on the worker; "lbsc": h(x) here, no worker
        s0 = self.lbsc.reference.at(0.0, (0.0, 0.0, 0.0))[0]
        ref = cfg.reference
        #: the reference time τ of the flight: τ = time since engage (clock), or the NMPC's
        #: progress, advanced at the rate each guided tick flies (progress; 0 while not guiding)
        self.progress = ProgressClock(ref.timing, ref.duration_s)
        #: progress timing: when the reference moves on although the obstacle penalty holds the
        #: vehicle back beside a clear path (its floor is the next job's rate_min)
        self.patience = Patience(cfg.controller.progress_patience_s, rate_max=ref.rate_max,
                                 deadband_m=cfg.controller.lag_deadband_m)
        self.companion = Companion(svc, duration_s=ref.duration_s, origin=ref.origin,
                                   engage=engage, system_id=system_id,
                                   start_m=(float(s0[0]), float(s0[1]), float(s0[2])),
                                   max_start_distance_m=ref.max_start_distance_m,
                                   engage_point_m=ref.engage_point_m,
                                   reference_clock=self.progress.tau if self.progress.progress else None,
                                   time_limit_s=ref.progress_time_limit_s if self.progress.progress else None)
        #: the PX4 takeoff climb turns toward the path's initial heading ψ_r(0) (ENU)
        self.companion.engage_seq.start_yaw_rad = float(s0[3])
        self.policy = HorizonPolicy.from_config(cfg.horizon, self.dt_s)
        assert self.policy.budget_s == budget_s
        self.horizon = cfg.controller.horizon
        self.previous: Plan | None = None
        self.last_command = np.zeros(4)  # the last command actually sent (FLU): the rate term's û₋₁
        self._epoch = 0  # ticks that did not guide so far: a job from an older epoch warm-starts nothing
        self._in_flight_epoch = 0
        self.udp_out = udp_out
        self.peer: Address | None = udp_out
        self.vehicle_addr: Address | None = None  # where the vehicle's messages must come from
        self._vehicle_rx_s = -math.inf
        self._candidates: dict[Address, set[int]] = {}  # new addresses: heartbeat sequence numbers
        self.exit_after_finish_s = exit_after_finish_s
        self.metrics = LoopMetrics()
        self.link_warn = RateLimited()
        self.fallback_warn = RateLimited()
        self.fallback_run = 0  # consecutive guided ticks flown by h(x)
        self.fallback_since = math.nan
        self.t0_s = now_s
        self.finished_at_s: float | None = None
        self.exit_reason = ""
        self.controller_finished = ""  # the flown controller's own end of the flight (Diagnostics.finished)
        self._job_ids = itertools.count(1)
        self._in_flight: int | None = None  # the job the worker is computing
        self._in_flight_due_s = now_s  # the deadline of that job's tick (s)
        self._prebuilding = True  # the worker builds the solvers first (worker_ready ends it)
        self._done: dict[int, _Done] = {}
        self._tick: _Tick | None = None
        self._now_s = now_s  # the latest event's time (signing timestamps)
        self.unix_offset_s = unix_offset_s
        self.signing = signing_key is not None
        if signing_key is not None:
            enable_signing(self.codec.mav, signing_key, unix_time_s=unix_offset_s + now_s)
        # [compensation]: mavguide's own Kalman filter / delay compensation before the controller
        est = cfg.compensation
        self.compensator = DelayCompensator(cfg.model, est) if (est.filter or est.predict) else None
        self._sample_rx_s = -math.inf
        self._attitude_rx_s = -math.inf
        self._frame = (0.0, 0.0, 0.0)  # the companion's path_origin_m the compensator's estimate is in
        self.timesync = LinkLatency()  # one-way latency from our TIMESYNC round trips
        self.timesync_answers = TimesyncAnswerer()  # the vehicle's own TIMESYNC requests
        self._solve_s = 0.0  # running mean of the solve time (s): how long after the tick a command leaves
        # its weight per solve for a time constant, not a count (0.8 per tick was 0.45 s at 10 Hz
        # but 0.09 s at 50 Hz): 0.8 per SOLVE_MEAN_PERIOD_S, whatever δ
        self._solve_keep = SOLVE_MEAN_KEEP ** (self.dt_s / SOLVE_MEAN_PERIOD_S)
        #: the problem's run-time parameters (weights, λ, k, timing law); a change takes effect
        #: from the next tick (the one in progress keeps its own): :meth:`set_params`
        self.params = RuntimeParams.from_config(cfg)
        #: parameters, STATUSTEXT and NAMED_VALUE_FLOAT for the ground station (component 191)
        self.gcs = GroundStation(cfg, speed_factor_max=self._speed_factor_max(),
                                 named_value_rate_hz=svc.status_rate_hz)
        self._outbox: list[Any] = []  # STATUSTEXTs raised between the entry points, sent by the next
        #: (t_wall_s, text) of what the ground station changed: parameter sets, a mission plan
        self.gcs_events: list[tuple[float, str]] = []
        #: reference.source = "mission": the vehicle's plans as the path (None: the config's path)
        self.mission = (MissionSource(cfg, COMPANION_COMPONENT_ID) if cfg.reference.source == "mission"
                        else None)
        if self.mission is not None:
            self.companion.plan_pending = self.mission.pending
            self._prebuilding = True  # nothing to build until the plan is there
        # earlier values and the reference time they were replaced at: a logged sample older than
        # a change is compared with the reference of the timing law in force when it was taken
        self._params_before: list[tuple[float, RuntimeParams]] = []
        self._sched_speed: float | None = None  # the mission speed schedule's last value applied

    def set_params(self, params: RuntimeParams, now_s: float) -> None:
        """New run-time parameter values (already validated, e.g. by :mod:`mavguide.link.params`)
        at ``now_s``, applied between ticks: from the next tick's job, h(x) and record on (a tick
        in progress keeps its own).  Never rebuilds a solver.  A timing-law change must keep θ
        continuous (:meth:`RuntimeParams.with_speed` at :meth:`reference_time_s` of ``now_s``)."""
        n_obs = len(self.cfg.obstacles)
        if len(params.obstacle_weight) != n_obs or len(params.obstacle_sharpness) != n_obs:
            raise ValueError("run-time parameters must name every configured obstacle")
        t_ref = self.reference_time_s(now_s)
        if math.isfinite(t_ref):
            self._params_before = [*self._params_before[-7:], (t_ref, self.params)]
        self.params = params

    def _speed_factor_max(self) -> float:
        """2 when the path passes Assumption 3.1 over twice its configured θ range (so any v_t up
        to twice the configured one keeps it for the whole flight), else 1 (slower only)."""
        try:
            self.lbsc.reference.validate(2.0 * (self.cfg.reference.duration_s + 10.0 * self.dt_s))
        except (PathError, AttributeError, NotImplementedError):  # the identification hold point: no path
            return 1.0
        return 2.0

    def apply_params(self, params: RuntimeParams, now_s: float) -> None:
        """:meth:`set_params`, and the end of the flight moved so the path still ends where it was
        configured to (θ_end = configured v_t · ``reference.duration_s``) after a speed change."""
        old = self.params
        self.set_params(params, now_s)
        if (params.speed, params.phase) != (old.speed, old.phase):
            theta_end = self.gcs.params.configured.speed * self.cfg.reference.duration_s
            self.companion.duration_s = (theta_end - params.phase) / params.speed

    def _status(self, severity: int, text: str) -> None:
        """A STATUSTEXT for the ground station (sent with the next datagrams)."""
        self._outbox += self.gcs.statustext(severity, text)

    def _flush(self) -> list[Transmit]:
        out: list[Transmit] = []
        for m in self._outbox:
            out += self._send(m)
        self._outbox = []
        return out

    def _ground_station(self, msg: Any, now_s: float) -> list[Transmit]:
        """A message for our component (parameters, a command to 191): answers and new values."""
        msgs, params = self.gcs.handle(msg, self.codec.system_id, self.params, self.reference_time_s(now_s),
                                       now_s)
        if params is not None:
            self.apply_params(params, now_s)
        out: list[Transmit] = []
        for _sev, text in self.gcs.last_texts:
            log.info("ground station: %s", text)
            if params is not None:
                self.gcs_events.append((now_s - self.t0_s, text))
        for m in msgs:
            out += self._send(m)
        return out

    def take_param_save(self) -> SaveRequest | None:
        """A parameter save the ground station asked for (MG_SAVE = 1, MAV_CMD_PREFLIGHT_STORAGE):
        the shell writes ``text`` to its parameter file and reports with :meth:`param_file_written`."""
        return self.gcs.take_save()

    def param_file_written(self, req: SaveRequest, ok: bool, detail: str, now_s: float) -> list[Transmit]:
        """The shell wrote the parameter file (``detail``: its path) or could not (the error)."""
        self._now_s = now_s
        (log.info if ok else log.warning)("parameters %s: %s", "saved" if ok else "not saved", detail)
        out: list[Transmit] = []
        for m in self.gcs.saved(req, ok, detail, self.params):
            out += self._send(m)
        return out

    def reference_time_s(self, now_s: float) -> float:
        """The reference time at ``now_s`` (s since engage; NaN before the engage)."""
        return self.companion.reference_time_s(now_s)

    def _params_at(self, t_ref_s: float, current: RuntimeParams) -> RuntimeParams:
        """The run-time parameters in force at reference time ``t_ref_s`` (``current`` after the
        last change)."""
        for t_change, before in self._params_before:
            if t_ref_s < t_change:
                return before
        return current

    # ------------------------------------------------------------------ input events

    def datagram_received(self, data: bytes, addr: Address, now_s: float, *,
                          stream: bool = False) -> list[Transmit]:
        """Feed one datagram (``stream``: the next chunk of a serial byte stream) to the codec and
        the companion (address rules: :meth:`_from_vehicle`); returns what to send now: the
        answers to the vehicle's TIMESYNC requests (``tc1`` = our time in ns since start, the clock
        of our ``time_boot_ms``; ``ts1`` echoed; :class:`TimesyncAnswerer`), which PX4 and ArduPilot send."""
        self._now_s = now_s
        comp = self.companion
        prof = self.profile
        out: list[Transmit] = []
        msgs = self.codec.feed(data, stream=stream)
        prof.lap("decode")
        for msg in msgs:
            v = comp.vehicle
            claims_vehicle = v is not None and msg.get_srcSystem() == v.system_id
            if claims_vehicle and not self._from_vehicle(msg, addr, now_s):
                self.metrics.other_address += 1
                continue
            comp.handle(msg, now_s)
            prof.lap("companion")
            if not claims_vehicle:
                out += self._ground_station(msg, now_s)
            elif self.mission is not None and msg.get_srcComponent() == 1:
                for m in self.mission.handle(msg, now_s):
                    out += self._send(m)
            if claims_vehicle and msg.get_type() == "TIMESYNC" and msg.get_srcComponent() == 1:
                self.timesync.handle(int(msg.tc1), int(msg.ts1), now_s)
                ans = self.timesync_answers.answer(int(msg.tc1), int(msg.ts1), now_s, self.t0_s)
                if ans is not None:
                    out += self._send(mavlink2.MAVLink_timesync_message(*ans))
                prof.lap("timesync")
            self._observe_state()
            prof.lap("estimator")
            if v is None and comp.vehicle is not None:  # this heartbeat selected the vehicle: pin it
                self.vehicle_addr = addr
                self._vehicle_rx_s = now_s
                if self.udp_out is None:
                    self.peer = addr
                self.codec.system_id = comp.vehicle.system_id  # our HEARTBEAT carries the vehicle's id
                log.info("vehicle address %s:%d (fixed; it changes only after %g s of silence and %d "
                         "heartbeats from the new one)", addr[0], addr[1], self.cfg.service.repin_silence_s,
                         self.cfg.service.repin_heartbeats)
        return out

    # ------------------------------------------------------------------ [compensation]: filter, prediction

    def _link_latency_s(self) -> float:
        """One-way latency (s): ``compensation.link_latency_s``; without it half the median TIMESYNC
        round trip measured on the link (0 before the first answer)."""
        measured = self.timesync.one_way_s
        if self.compensator is not None:
            return self.compensator.link_latency(measured)
        if self.cfg.compensation.link_latency_s is not None:  # the compensator's rule, without one
            return self.cfg.compensation.link_latency_s
        return measured if measured is not None and math.isfinite(measured) else 0.0

    def _sample_time_s(self) -> float:
        """When the latest accepted LOCAL_POSITION_NED was measured, on the loop clock (s): its
        vehicle timestamp mapped onto the loop clock (:class:`VehicleClock`: the fastest arrival
        seen) minus the one-way link latency; its arrival minus the latency before the mapping
        exists; NaN before any sample."""
        comp = self.companion
        if comp.position_boot_ms < 0:
            return math.nan
        return comp.position_t_s - self._link_latency_s()

    def _check_frame(self) -> None:
        """The companion moved its path frame (the engage re-anchors it): the compensator's estimate
        and samples are in the old frame, so restart it on the latest sample in the new one.
        Without this the first guided tick would fly from a state metres off (the frame shift)."""
        if self.compensator is None:
            return
        o = self.companion.path_origin_m
        frame = (float(o[0]), float(o[1]), float(o[2]))
        if frame != self._frame:
            self._frame = frame
            self.compensator.reset()
            self._sample_rx_s = -math.inf
            self._attitude_rx_s = -math.inf
            self._observe_state()

    def _observe_state(self) -> None:
        """Feed a newly accepted, trusted state sample to the compensator, timed by its vehicle
        timestamp mapped onto the loop clock (:class:`VehicleClock`: fastest arrival seen) minus
        the one-way link latency."""
        comp = self.companion
        self._check_frame()
        if self.compensator is None or not comp.has_state:
            return
        new_pos = comp.position_rx_s > self._sample_rx_s
        new_att = comp.attitude_rx_s > self._attitude_rx_s
        if not (new_pos or new_att):
            return
        self._sample_rx_s = comp.position_rx_s
        self._attitude_rx_s = comp.attitude_rx_s
        if not comp.trusted:  # a glitch or a bad-estimate flag: the companion holds; never filter it in
            return
        # each sample once, at its own time: a LOCAL_POSITION_NED is the full state (with the
        # latest heading); an ATTITUDE in between adds its heading alone (fusing the position
        # sample again with each ATTITUDE counted it twice at 100 Hz + 100 Hz)
        if new_pos:
            self.compensator.observe(comp.state(), self._sample_time_s())
        else:
            self.compensator.observe_heading(comp.state(), comp.attitude_t_s - self._link_latency_s())

    def _compensated(self, plan: TickPlan, now_s: float) -> TickPlan:
        """The tick's plan with the filtered state predicted to when its command acts, and the
        reference time moved by the same lead; unchanged without a compensator or a finite estimate."""
        if self.compensator is None or plan.x is None:
            return plan
        self._check_frame()
        x, lead = self.compensator.state_for_tick(now_s, solve_s=self._solve_s,
                                                  link_latency_s=self._link_latency_s())
        if not (np.all(np.isfinite(x)) and math.isfinite(lead)):
            return plan
        # the reference time moves by the lead at the rate in force (1 under the clock)
        return dataclasses.replace(plan, x=x, t_ref_s=plan.t_ref_s + lead * self.progress.rate)

    def _sent(self, u: NDArray[np.float64], now_s: float, planned: NDArray[np.float64] | None = None) -> None:
        """A setpoint carrying command ``u`` (4,) FLU left now: û₋₁ and the delay compensation.
        ``planned``: the guidance law's command that ``u`` carries less the estimated disturbance
        (:meth:`DelayCompensator.command_to_send`): û₋₁ of the rate term is in the law's terms."""
        self.last_command = np.array(u if planned is None else planned, dtype=float)
        if self.compensator is not None:
            self.compensator.command_sent(u, now_s, self._link_latency_s())

    def _disturbance_corrected(self, u: NDArray[np.float64], *, fallback: bool) -> NDArray[np.float64]:
        """The command (4,) FLU to send for the guidance law's ``u``: the NMPC's plan less the
        compensator's estimated input disturbance and drift (the NMPC's integral action); ``u``
        as it is without a compensator, on a tick that flies h(x) (``fallback``: sat h(x) exactly)
        and for the paper's LBSC (``controller.law = "lbsc"``: sat h(x) alone, from the same state)."""
        if self.compensator is None or self.law != "nmpc" or fallback:
            return u
        return self.compensator.command_to_send(u, self.cfg.controller.u_max)

    def _from_vehicle(self, msg: Any, addr: Address, now_s: float) -> bool:
        """Whether a message claiming the vehicle's system id is the vehicle's.

        The vehicle's address is fixed by the heartbeat that selected it.  A message with its id
        from another address is dropped (spoofing, a loop in a router), unless the address
        really changed (a router or MAVProxy restarted, a new source port): the old address has
        been silent for ``service.repin_silence_s`` and ``service.repin_heartbeats`` vehicle
        HEARTBEATs with distinct sequence numbers came from the new one meanwhile.  Then the
        daemon re-pins (logged, counted in ``link.repins``) and answers there; the companion's
        failsafes ran as usual during the silence (stale -> zero velocity -> silence).
        """
        if addr == self.vehicle_addr:
            self._vehicle_rx_s = now_s
            self._candidates.clear()
            return True
        if msg.get_type() != "HEARTBEAT" or msg.get_srcComponent() != 1:
            return False
        seqs = self._candidates.setdefault(addr, set())
        seqs.add(int(msg.get_seq()))  # a replayed frame repeats its sequence number
        svc = self.cfg.service
        silent_s = now_s - self._vehicle_rx_s
        if len(seqs) < svc.repin_heartbeats or silent_s < svc.repin_silence_s:
            return False
        old = self.vehicle_addr
        self.vehicle_addr = addr
        self._vehicle_rx_s = now_s
        self._candidates.clear()
        if self.udp_out is None:
            self.peer = addr
        self.metrics.repins += 1
        self.timesync.reset()  # another route: its round trips are measured anew
        log.warning("vehicle address changed from %s to %s:%d after %.1f s of silence (router restart?)",
                    f"{old[0]}:{old[1]}" if old else "?", addr[0], addr[1], silent_s)
        return True

    def link_error(self, text: str, now_s: float) -> None:
        """A socket error (e.g. ICMP port unreachable while the vehicle is not up yet): logged,
        rate limited, counted; never fatal."""
        self.metrics.link_errors += 1
        self.link_warn.warn(now_s, "UDP error: %s", text)

    def ticks_skipped(self, n: int, now_s: float) -> None:
        """The shell's timer ran more than a period late and dropped ``n`` ticks (never bunched)."""
        self.metrics.skipped_ticks += n
        self.link_warn.warn(now_s, "control loop %d tick(s) late", n)

    def worker_ready(self, now_s: float) -> None:
        """The worker finished building the solvers; guided ticks may submit solves."""
        if self.mission is None or self.mission.flying is not None:
            self._prebuilding = False

    # ------------------------------------------------------------------ the vehicle's mission

    def _mission_tick(self, now_s: float) -> list[Transmit]:
        """``reference.source = "mission"``: downloads, a new plan, the speed schedule."""
        ms = self.mission
        if ms is None:
            return []
        comp = self.companion
        v = comp.vehicle
        if v is not None:
            ms.vehicle(v.system_id, "ardupilot" if v.autopilot is Autopilot.ARDUPILOT else "px4")
        out: list[Transmit] = []
        for m in ms.poll(now_s, guiding=comp.engaged_at_s is not None):
            out += self._send(m)
        for level, text in ms.events:
            getattr(log, level)(text)
            self._status(mavlink2.MAV_SEVERITY_WARNING if level == "warning" else mavlink2.MAV_SEVERITY_INFO,
                         text)
        ms.events.clear()
        comp.plan_pending = ms.pending
        t_ref = comp.reference_time_s(now_s)
        if math.isfinite(t_ref) and comp.phase is Phase.GUIDING:
            v_sched = ms.speed_at(self.params.theta(t_ref))
            if v_sched is not None and v_sched != self._sched_speed:
                self._sched_speed = v_sched
                if v_sched != self.params.speed:
                    log.info("mission speed %g m/s from θ = %.2f m", v_sched, self.params.theta(t_ref))
                    self.apply_params(self.params.with_speed(v_sched, t_ref), now_s)
        return out

    def take_plan_request(self) -> MissionPlan | None:
        """A mission plan whose solvers the shell should build now (off the event loop: the
        worker's ``Guidance(plan.cfg)`` and the loop's h(x) instance), then :meth:`plan_ready`."""
        if self.mission is None:
            return None
        plan = self.mission.take_request()
        if plan is not None:
            self._prebuilding = True
        return plan

    def plan_ready(self, plan: MissionPlan, lbsc: Controller, now_s: float) -> None:
        """The shell built ``plan`` (``lbsc``: its h(x) law for this thread): fly it from the next
        tick.  Only called while not guiding (:class:`MissionSource` hands plans out then)."""
        self._now_s = now_s
        assert self.mission is not None
        if self.companion.engaged_at_s is not None:
            log.warning("mission plan built after the engage: not swapped in")
            return
        cfg = plan.cfg
        self.cfg = cfg
        self.lbsc = lbsc
        s0 = lbsc.reference.at(0.0)[0]
        comp = self.companion
        comp.cfg = cfg.service
        comp.origin = cfg.reference.origin
        comp.engage_seq.origin = cfg.reference.origin
        comp.engage_seq.start_m = (float(s0[0]), float(s0[1]), float(s0[2]))
        comp.engage_seq.start_yaw_rad = float(s0[3])
        comp.engage_seq.takeoff_alt_m = cfg.service.takeoff_alt_m
        comp.duration_s = cfg.reference.duration_s
        self.params = RuntimeParams.from_config(cfg)
        self._params_before = []
        self._sched_speed = None
        self.gcs.use_config(cfg, n_obstacles=len(cfg.obstacles) - plan.n_fence_obstacles)
        self.mission.built(plan)
        self.gcs_events.append((now_s - self.t0_s, plan.summary))
        comp.plan_pending = ""
        self._prebuilding = False

    def heartbeat(self, now_s: float) -> list[Transmit]:
        """The 1 Hz timer: our HEARTBEAT once someone is there to hear it."""
        self._now_s = now_s
        if self.companion.vehicle is None and self.udp_out is None:
            return []
        out = self._send(heartbeat_message(system_status(self.companion.phase)))
        self.profile.lap("encode")
        if out:
            self.metrics.heartbeats_sent.add(now_s)
            if self.companion.vehicle is not None:  # a TIMESYNC request: the link's round trip
                out += self._send(mavlink2.MAVLink_timesync_message(0, self.timesync.request(now_s)))
                self.profile.lap("timesync")
        return out

    # ------------------------------------------------------------------ the tick

    @property
    def worker_busy(self) -> bool:
        """The worker is building solvers or still computing a job (late or not)."""
        return self._prebuilding or self._in_flight is not None

    def tick(self, now_s: float, *, due_s: float | None = None) -> TickStart:
        """Start a control tick at ``now_s``: companion decision, commands, the solve to run.

        ``due_s``: the deadline the shell's timer aimed this tick at (s, ≤ ``now_s``; default
        ``now_s``).  The period is counted from it, not from when the thread got to run: the
        tick's wait for its solve ends at ``due_s`` + the wait (``TickStart.wait_s`` is what is
        left of it), and Algorithm 1 judges the whole time from the deadline to the solve's
        result on this thread (:meth:`solve_finished`), so a scheduler's delay and the tick's
        own work before the solve shrink N as a slow solve does."""
        self._now_s = now_s
        due = now_s if due_s is None else min(due_s, now_s)
        prof = self.profile
        prof.period()  # the control period since the last tick ends here
        if self._tick is not None:  # the shell never finished the last tick: nothing of it was sent
            self._abandon_tick(now_s)
        # --engage auto starts once the NMPC can fly, not on h(x) while the solvers are built
        self.companion.auto_wait = "the solvers are built" if self.law == "nmpc" and self._prebuilding else ""
        plan = self.companion.tick(now_s)
        comp = self.companion
        for level, text in plan.events:
            getattr(log, level)(text)
            ended = comp.phase if comp.phase in _ENDED and text == comp.reason else None
            sev = event_severity(level, text, ended)
            if sev is not None:
                self._status(sev, text)
        prof.lap("companion")
        out: list[Transmit] = self._mission_tick(now_s) + self._flush()
        for m in self.gcs.params.poll(self.params, now_s):  # the rest of a parameter list request
            out += self._send(m)
        v = self.companion.vehicle
        for req in plan.commands:
            if v is not None:
                sent = self._send(command_long_message(req, target_system=v.system_id))
                if sent:
                    self.metrics.commands += 1
                    log.debug("sent %s (confirmation %d)", req.label, req.confirmation)
                out += sent
        prof.lap("encode")
        measured = plan
        if plan.action is Action.GUIDE:
            prof.guided()
            plan = self._compensated(plan, now_s)
            prof.lap("prediction")
        tk = _Tick(now_s, plan, measured=measured, sample_s=self._sample_time_s(), params=self.params,
                   sample_rx_s=self.companion.state_rx_s,
                   estimate_events=self.companion.estimate.events)
        self._tick = tk
        if plan.action is not Action.GUIDE:
            prof.lap("companion")
            return TickStart(tuple(out), None, 0.0)
        assert plan.x is not None
        if self.law == "lbsc":  # the baseline law: computed in finish_tick, the worker is not used
            tk.law_lbsc = True
            return TickStart(tuple(out), None, 0.0)
        if self.worker_busy:
            self.metrics.busy_ticks += 1
            tk.busy_reason = ("solver still being built" if self._prebuilding
                              else "solver still busy with an overrun solve")
            return TickStart(tuple(out), None, 0.0)
        job = SolveJob(next(self._job_ids), plan.x, plan.t_ref_s, self.horizon, self.previous,
                       self.last_command.copy(), tk.params,
                       rate_prev=self.progress.rate if self.progress.progress else None,
                       rate_min=self.patience.floor)
        self._in_flight = job.job_id
        self._in_flight_epoch = self._epoch
        self._in_flight_due_s = due
        tk.job = job
        prof.lap("companion")
        # the wait ends wait_s after the deadline: a late start leaves less of it (none: h(x) at once)
        return TickStart(tuple(out), job, max(0.0, self.wait_s - (now_s - due)))

    def solve_finished(self, job_id: int, result: StepResult | None, t_p_s: float, error: str,
                       now_s: float) -> None:
        """The worker finished job ``job_id`` (``result`` None when it raised, with ``error``);
        ``t_p_s`` its wall time (s).  Algorithm 1 and the warm start; idempotent per job.

        Algorithm 1's t_p is the larger of the solve's own wall time and the time from its tick's
        deadline (:meth:`tick`'s ``due_s``) to ``now_s``: what the command really took of the
        period (the scheduler's delay, the tick's work before the solve, the hand-offs, the
        solve), so a computer short of CPU shrinks N even when the solve itself stays fast."""
        if job_id in self._done or job_id != self._in_flight:
            return
        self._in_flight = None
        # from the deadline, unless within the clock's 1 µs of t_p (the tick began at its deadline
        # and the result came at once: a virtual clock's rounding must not move N)
        t_cmd_s = now_s - self._in_flight_due_s
        if not (math.isfinite(t_p_s) and t_cmd_s > t_p_s + CLOCK_RESOLUTION_S):
            t_cmd_s = t_p_s
        if math.isfinite(t_p_s):
            keep = self._solve_keep
            self._solve_s = keep * self._solve_s + (1.0 - keep) * min(t_p_s, self.wait_s)
        tk = self._tick
        if tk is not None and tk.job is not None and tk.job.job_id == job_id:
            self._done[job_id] = _Done(result, t_p_s, error, t_cmd_s)  # in time for this tick
        new_n = self.policy.next_n(self.horizon, t_cmd_s)
        if new_n != self.horizon:
            log.debug("horizon %d -> %d (t_p = %.1f ms, %.1f ms from the deadline)", self.horizon, new_n,
                      t_p_s * 1e3, t_cmd_s * 1e3)
        self.horizon = new_n
        if (result is not None and result.plan is not None and result.plan.success
                and self._in_flight_epoch == self._epoch):  # no tick stopped guiding meanwhile
            self.previous = result.plan
        self.profile.lap("handoff")

    def finish_tick(self, now_s: float) -> TickEnd:
        """End the tick at ``now_s`` (its result arrived or the wait cap passed)."""
        self._now_s = now_s
        tk = self._tick
        if tk is None:
            return TickEnd((), None, None)
        self._tick = None
        if tk.plan.action is Action.GUIDE and self.companion.may_command():
            if why := self._stale_command(tk, now_s):  # the plan was computed from a state gone bad
                log.debug("command of the tick at %.3f s not sent: %s; zero velocity", tk.now_s, why)
                self.metrics.held_after_solve += 1
                if tk.job is not None:
                    self._done.pop(tk.job.job_id, None)
                held = dataclasses.replace(tk.plan, action=Action.HOLD)
                tk = dataclasses.replace(tk, plan=held, measured=dataclasses.replace(tk.measured or held,
                                                                                     action=Action.HOLD))
        plan = tk.plan
        out: list[Transmit] = []
        rec: TickRecord | None = None
        status: TickStatus | None = None
        if plan.action is Action.GUIDE:
            out, rec, status = self._finish_guided(tk, now_s)
        else:  # hold, stale state, silence: the warm start and the rate term's û₋₁ start over
            self._drop_plan()
            self._set_rate(tk.now_s, 0.0)  # progress: the reference waits while we do not guide
            if plan.action is Action.HOLD:
                out = self._send_setpoint(None, now_s)
                if out:
                    self._sent(np.zeros(4), now_s)
                rec, status = self._record(tk, np.zeros(4))
            elif plan.action is Action.CLIMB and plan.command is not None:  # the PX4 takeoff's climb
                u = np.asarray(plan.command, float)
                out = self._send_setpoint(u, now_s)
                if out:
                    self._sent(u, now_s)
                rec, status = self._record(tk, u)
            elif self.companion.vehicle is not None:
                rec, status = self._record(tk, np.full(4, np.nan))
            self.profile.lap("record")
        if (rec is not None and status is not None and self.companion.vehicle is not None
                and self.companion.phase in _FLYING):
            out += self._named_values(rec, status, now_s)
        out += self._flush()
        phase = self.companion.phase
        if self.finished_at_s is None and phase in (Phase.FINISHED, Phase.LANDING, *_ENDED):
            self.finished_at_s = now_s
        exit_reason = None
        if self.controller_finished:  # e.g. the identification excitation: complete, or aborted
            exit_reason = self.controller_finished
        elif (self.exit_after_finish_s is not None and self.finished_at_s is not None
                and now_s - self.finished_at_s >= self.exit_after_finish_s):
            # a flight that ended in a failsafe never re-engages by itself: a scripted run
            # (--exit-after-finish, mavguide demo) exits instead of waiting for ever
            exit_reason = f"flight ended ({phase})" if phase in _ENDED else "flight finished"
        return TickEnd(tuple(out), rec, status, exit_reason)

    def _stale_command(self, tk: _Tick, now_s: float) -> str:
        """Why the command of guided tick ``tk``, ready at ``now_s``, must not be sent ("" when it
        may): the companion's "do not command" conditions, judged again when the command is ready,
        for those that can arrive while it is computed (the pilot's takeover, a reboot and a
        vehicle failsafe end the commanding: :meth:`Companion.may_command`, nothing is sent).

        - The vehicle's estimate jumped, reset its position or heading, or flagged itself bad
          (:attr:`EstimateMonitor.events` moved): the command was computed from the estimate before,
          and the autopilot now flies it against the new one (a BODY_NED setpoint rotated by a heading
          that moved, a velocity toward a point that is not there).
        - The estimate is untrusted or the state older than ``service.state_timeout_s`` now: the
          command comes from a state the rule forbids using by the time it would go out.
        In each case the tick holds (zero velocity), as the next tick's decision will."""
        comp = self.companion
        if comp.estimate.events != tk.estimate_events:
            return "the vehicle's estimate jumped, reset or went bad during the solve"
        if not comp.trusted:
            return "the vehicle's estimate is not trusted"
        if not comp.state_fresh(now_s):
            return f"the state it was computed from is {comp.state_age_s(now_s):.2f} s old by now"
        return ""

    def _named_values(self, rec: TickRecord, status: TickStatus, now_s: float) -> list[Transmit]:
        """NAMED_VALUE_FLOAT at ``service.status_rate_hz``: t_p (ms), N, ‖p − p_r‖ (m), progress
        along the path (0–1: reference time over the flight's duration), 1 on an h(x) tick."""
        if self.cfg.service.status_rate_hz <= 0 or not self.gcs.named.due(now_s):
            return []
        guided = rec.action == str(Action.GUIDE)
        t_ref = rec.t_ref_s
        progress = (min(max(t_ref / self.companion.duration_s, 0.0), 1.0)
                    if math.isfinite(t_ref) and self.companion.duration_s > 0 else math.nan)
        values = [("MG_TP_MS", rec.t_p_ms), ("MG_N", float(rec.horizon) if guided else math.nan),
                  ("MG_ERR_M", status.pos_err_m), ("MG_PROG", progress),
                  ("MG_FB", float(rec.fallback) if guided else math.nan)]
        out: list[Transmit] = []
        for m in self.gcs.named.messages(now_s, self._boot_ms(now_s), values):
            out += self._send(m)
        return out

    def _drop_plan(self) -> None:
        """A tick that did not guide: no warm start from before it (nor from a solve still in
        flight), and û₋₁ = 0 (a hold sends zero velocity; after silence nothing of ours acts)."""
        self.previous = None
        self.last_command = np.zeros(4)
        self._epoch += 1

    def _abandon_tick(self, now_s: float) -> None:
        """Close a tick the shell never finished (:meth:`tick` came first): its command was never
        sent, so it leaves no trace in the delay compensation, the metrics or û₋₁; its result,
        if one came, is discarded (the solve's t_p still counted for Algorithm 1)."""
        tk = self._tick
        self._tick = None
        if tk is None:
            return
        if tk.job is not None:
            self._done.pop(tk.job.job_id, None)
        self.metrics.abandoned_ticks += 1
        self.link_warn.warn(now_s, "control tick at %.3f s never finished: nothing sent for it", tk.now_s)

    def _finish_guided(self, tk: _Tick, now_s: float
                       ) -> tuple[list[Transmit], TickRecord | None, TickStatus | None]:
        plan = tk.plan
        assert plan.x is not None
        prof = self.profile
        x, t_ref = plan.x, plan.t_ref_s
        res: StepResult | None = None
        t_p = t_h = math.nan
        waited_ms = math.nan
        reason = tk.busy_reason
        if tk.job is not None:
            waited_ms = (now_s - tk.now_s) * 1e3
            done = self._done.pop(tk.job.job_id, None)
            if done is None:
                self.metrics.late_solves += 1
                reason = f"solve overran its {self.wait_s * 1e3:.0f} ms cap"
            else:
                t_p, t_h = done.t_p_s, done.t_horizon_s
                if done.result is None:
                    self.metrics.failed_solves += 1
                    reason = f"solver raised: {done.error}"
                else:
                    res = done.result
        elif tk.law_lbsc:  # controller.law = "lbsc": sat h(x), the fallback's own law, is the command
            prof.lap("handoff")
            res = self._fallback(x, t_ref, self.cfg.reference.rate_max, status="lbsc", params=tk.params)
            prof.lap("law")
        law = "LBSC" if tk.law_lbsc else "NMPC"  # the log names the law that was meant to fly
        if res is not None:
            u = res.command
            if not (np.all(np.isfinite(u)) and np.max(np.abs(u)) <= self.cfg.controller.u_max * (1 + 1e-9)):
                self.metrics.failed_solves += 1
                reason, res = f"non-finite or out-of-box command from the {law} law", None
            elif res.diag.fallback:
                self.metrics.failed_solves += 1
                reason = res.diag.reason or f"{law} {res.diag.status}"
        if res is None:
            prof.lap("handoff")
            fb = self._fallback(x, t_ref, self.progress.rate, status="fallback", reason=reason,
                                horizon=self.horizon, params=tk.params)
            res = dataclasses.replace(fb, diag=dataclasses.replace(fb.diag, fallback=True))
            prof.lap("law")
        if res.diag.fallback:
            # what flies instead: sat h(x), or zero velocity when h(x) cannot be computed either
            # (Guidance's invalid-state result); under law = "lbsc" h(x) is the law itself
            flown = "zero velocity" if res.diag.status == "invalid_state" else "h(x)"
            what = f"NMPC fallback to {flown}" if law == "NMPC" else f"LBSC command replaced by {flown}"
            self.fallback_warn.warn(now_s, "%s at t = %.2f s: %s", what, t_ref, res.diag.reason or reason)
            if self.fallback_run == 0:
                self.fallback_since = t_ref
                self._status(mavlink2.MAV_SEVERITY_WARNING,
                             f"{what} at t = {t_ref:.1f} s: {res.diag.reason or reason}")
            self.fallback_run += 1
        elif self.fallback_run:
            again = "NMPC solves again" if law == "NMPC" else "LBSC law flies again"
            log.warning("%s at t = %.2f s after %d fallback tick(s) since t = %.2f s",
                        again, t_ref, self.fallback_run, self.fallback_since)
            self._status(mavlink2.MAV_SEVERITY_INFO,
                         f"{again} at t = {t_ref:.1f} s after {self.fallback_run} fallback tick(s)")
            self.fallback_run = 0
        if not self.companion.may_command():  # the pilot took over while we were solving
            log.debug("mode changed during the solve: command at t = %.2f s not sent", t_ref)
            self._set_rate(tk.now_s, 0.0)
            prof.lap("companion")
            rec, status = self._record(tk, np.full(4, np.nan), res, waited_ms, t_p, t_h)
            prof.lap("record")
            return [], rec, status
        # progress: from the tick on the reference advances at the rate the flown command was
        # computed for (the NMPC's ŝ₀, or the fallback's: the last rate)
        self._set_rate(tk.now_s, res.rate)
        engaged = self.companion.engaged_at_s
        if self.progress.progress and engaged is not None and not res.diag.fallback:
            self.patience.update(tk.now_s - engaged, res.rate, res.hold)
        # the plan's command, less the disturbance the front end estimates (compensation.disturbance)
        u = self._as_sent(self._disturbance_corrected(res.command, fallback=res.diag.fallback))
        prof.lap("companion")
        out = self._send_setpoint(u, now_s, float(x[3]))
        prof.lap("encode")
        if out:
            self.metrics.guided_setpoints.add(now_s)
            self.metrics.telemetry_to_setpoint_ms.add((now_s - tk.sample_rx_s) * 1e3)
            self._sent(u, now_s, planned=_yaw_rate_clipped(res.command))
            prof.lap("estimator")
            if res.diag.finished and not self.controller_finished:
                self.controller_finished = res.diag.finished
                log.info("the controller ended the flight at t = %.2f s: %s", t_ref, res.diag.finished)
        rec, status = self._record(tk, u, res, waited_ms, t_p, t_h)
        prof.lap("record")
        return out, rec, status

    def _fallback(self, x: NDArray[np.float64], t_ref: float, rate: float, **kw: Any) -> StepResult:
        """The h(x) law's command; under progress timing against the reference advancing at
        ``rate`` (:meth:`Guidance.fallback`'s ``rate``; under the clock the keyword is not passed,
        so a controller without it, e.g. the identification's, still fits :class:`Controller`)."""
        if self.progress.progress:
            return typing.cast(Any, self.lbsc).fallback(x, t_ref, rate=rate, **kw)  # type: ignore[no-any-return]
        return self.lbsc.fallback(x, t_ref, **kw)

    def _set_rate(self, now_s: float, rate: float) -> None:
        """Progress timing: τ advances at ``rate`` from ``now_s`` on (no effect under the clock or
        before the engage)."""
        engaged = self.companion.engaged_at_s
        if self.progress.progress and engaged is not None:
            self.progress.set_rate(now_s - engaged, rate)

    def _as_sent(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The command (4,) FLU as the setpoint carries it: u_ψ clipped to
        ±:data:`SETPOINT_YAW_RATE_LIMIT_RAD_S` (counted), the rest unchanged."""
        out = _yaw_rate_clipped(u)
        if out is not u:
            self.companion.stats.yaw_rate_clipped += 1
        return out

    # ------------------------------------------------------------------ output

    def _send(self, msg: Any) -> list[Transmit]:
        if self.peer is None:
            return []
        if self.signing:  # the signing timestamp follows the wall clock (and never goes back)
            sig = self.codec.mav.signing
            sig.timestamp = max(sig.timestamp, signing_timestamp(self.unix_offset_s + self._now_s))
        return [(self.codec.encode(msg), self.peer)]

    def _boot_ms(self, now_s: float) -> int:
        return int((now_s - self.t0_s) * 1000.0)

    def _send_setpoint(self, u: NDArray[np.float64] | None, now_s: float,
                       yaw_enu_rad: float = 0.0) -> list[Transmit]:
        v = self.companion.vehicle
        if v is None:
            return []
        if u is None:  # zero velocity is zero in any rotation: the configured frame
            sp = hold_setpoint(self.cfg.service.setpoint_frame)
        else:  # LOCAL_NED where the firmware's BODY_NED is not yaw-only
            sp = setpoint_from_command(u, self.companion.setpoint_frame, yaw_enu_rad)
        out = self._send(setpoint_message(sp, target_system=v.system_id, time_boot_ms=self._boot_ms(now_s)))
        self.metrics.setpoints += len(out)
        return out

    def _record(self, tk: _Tick, u: NDArray[np.float64], res: StepResult | None = None,
                waited_ms: float = math.nan, t_p_s: float = math.nan, t_horizon_s: float = math.nan
                ) -> tuple[TickRecord, TickStatus]:
        """The tick's record: the measured state (the companion's plan before delay compensation)
        against the reference at the time that state describes (``t_x_s``), not at the tick."""
        comp = self.companion
        plan = tk.measured or tk.plan
        now_s = tk.now_s
        if plan.x is not None:
            x, sample_s = plan.x, tk.sample_s
        elif comp.has_state:  # not guiding: the latest sample, read now
            x, sample_s = comp.state(), self._sample_time_s()
        else:
            x, sample_s = np.full(8, np.nan), math.nan
        t_ref = comp.reference_time_s(now_s)
        t_x = comp.reference_time_s(sample_s) if math.isfinite(sample_s) else math.nan
        rp_x = self._params_at(t_x, tk.params or self.params)
        timing = rp_x.timing()
        engaged = comp.engaged_at_s
        rate_x = (self.progress.rate_at(sample_s - engaged)
                  if engaged is not None and math.isfinite(sample_s) else math.nan)
        if math.isfinite(t_x):
            xr_clock = self.lbsc.reference.at(t_x, timing=timing)[0]
            xr = at_rate(xr_clock, np.zeros(4), rate_x)[0] if self.progress.progress else xr_clock
            e_c, e_l = contour_lag(x[0:3], xr_clock)
            contouring, lag = float(np.linalg.norm(e_c)), float(e_l)
        else:
            xr = np.full(8, np.nan)
            contouring = lag = math.nan
        est_pos, t_est = self._own_estimate(x, t_x)
        rp_t = tk.params or self.params
        guided = res is not None and engaged is not None
        d = res.diag if res is not None else None
        rec = TickRecord(
            t_wall_s=now_s - self.t0_s,
            t_ref_s=t_ref, t_x_s=t_x, t_law_s=tk.plan.t_ref_s if res is not None else math.nan,
            phase=str(plan.phase), action=str(plan.action), x=np.asarray(x, float),
            x_ref=xr, u=np.asarray(u, float), horizon=d.horizon if d else 0, solve_wait_ms=waited_ms,
            t_p_ms=t_p_s * 1e3 if d and not d.fallback else math.nan, status=d.status if d else "",
            fallback=bool(d.fallback) if d else False, slack=d.slack if d else math.nan,
            lyapunov=d.lyapunov if d else math.nan, clearance_m=d.clearance_m if d else None,
            reason=d.reason if d else comp.reason,
            cert_bound=d.certificate_bound if d else math.nan,
            cert_scale=d.certificate_scale if d else math.nan,
            cert_v1=d.certificate_v1 if d else math.nan,
            t_horizon_ms=t_horizon_s * 1e3 if d and not d.fallback else math.nan,
            theta=rp_t.theta(t_ref) if math.isfinite(t_ref) else math.nan,
            v_theta=rp_t.speed * self.progress.rate_at(now_s - engaged) if guided and engaged is not None
            else math.nan,
            contouring_m=contouring, lag_m=lag, est_pos_m=est_pos, t_est_s=t_est,
        )
        err = float(np.linalg.norm(x[0:3] - xr[0:3])) if res is not None else math.nan
        status = TickStatus(
            t_wall_s=now_s - self.t0_s, t_ref_s=t_ref, phase=str(plan.phase), action=str(plan.action),
            horizon=d.horizon if d else 0, solve_ms=waited_ms, pos_err_m=err,
            fallback=bool(d.fallback) if d else False)
        return rec, status

    def _own_estimate(self, x: NDArray[np.float64], t_x: float) -> tuple[tuple[float, float, float], float]:
        """(position (3,) ENU m, its reference time s): what the daemon itself believes the position
        was: the filter's estimate at its own time (its latest sample's), else the measured
        position ``x`` at ``t_x`` (no filter: the raw sample is the estimate flown from)."""
        comp = self.compensator
        if comp is not None and comp.cfg.filter and comp.filter.initialised:
            f = comp.filter
            px, py, pz = f.x[0:3].tolist()
            return (px, py, pz), self.companion.reference_time_s(f.t_s)
        px, py, pz = np.asarray(x[0:3], float).tolist()
        return (px, py, pz), t_x

    # ------------------------------------------------------------------ shutdown

    def stop(self, reason: str, now_s: float) -> list[Transmit]:
        """Enter ``stopped``: the final zero-velocity setpoint when we were commanding."""
        self.exit_reason = reason
        self._tick = None
        self._now_s = now_s
        if self.companion.stop(reason):
            out = self._send_setpoint(None, now_s)
            if out:
                log.info("%s: sent a zero-velocity setpoint", reason)
            v = self.companion.vehicle
            for req in self.companion.stop_commands:
                if v is not None:
                    sent = self._send(command_long_message(req, target_system=v.system_id))
                    if sent:
                        log.info("%s: sent %s", reason, req.label)
                    out += sent
            return out
        return []

    def summary_extra(self) -> dict[str, Any]:
        """Link, codec and failsafe counters for summary.json."""
        v = self.companion.vehicle
        st = self.codec.stats
        return {
            "config": self.cfg.source,
            "law": self.law,
            "exit_reason": self.exit_reason,
            "final_phase": str(self.companion.phase),
            "failsafe_reason": self.companion.reason,
            "vehicle": None if v is None else {"system_id": v.system_id, "autopilot": v.autopilot.value,
                                               "mode": v.mode, "armed": v.armed},
            "codec": {"datagrams": st.datagrams, "messages": st.messages, "bad": st.bad},
            "companion": self.companion.stats.as_dict(),
            "link": self.metrics.as_dict(),
            "telemetry_to_setpoint_ms": self.metrics.latency_dict(),
            "profile": self.profile.as_dict(),
            "timesync": {**self.timesync.as_dict(),
                         "vehicle_requests_answered": self.timesync_answers.answered,
                         "vehicle_requests_dropped": self.timesync_answers.dropped},
            "ground_station": {"param_sets": self.gcs.params.sets, "param_refused": self.gcs.params.refused,
                               "param_saves": self.gcs.saves, "statustexts": len(self.gcs.text.sent),
                               "named_values": self.gcs.named.sent, "events": self.gcs_events,
                               "params": dataclasses.asdict(self.params)},
            "signing": None if not self.signing else {
                "refused": int(self.codec.mav.signing.reject_count),
                "bad_signature": int(self.codec.mav.signing.badsig_count),
                "good_signature": int(self.codec.mav.signing.goodsig_count)},
        }
