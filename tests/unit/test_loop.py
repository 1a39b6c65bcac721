"""The daemon's decisions (mavguide.link.loop.GuidanceLoop) on a virtual clock.

No sockets, no threads, no sleeps: the test is the asyncio shell.  It feeds real MAVLink 2
frames built with the codec (the vehicle's ids, the vehicle's address) into
``datagram_received`` with the virtual time, calls ``tick`` / ``finish_tick`` on the control
period, plays the worker by running the job with a real :class:`Guidance` (or by *not*
reporting it, which is a late solve) and decodes every datagram the loop hands back.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from faults import Fault, FaultyController

from mavguide.config import Config, from_dict
from mavguide.control.guidance import Guidance, StepResult
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.loop import GuidanceLoop, SolveJob, TickEnd, Transmit, run_job
from mavguide.link.messages import SETPOINT_YAW_RATE_LIMIT_RAD_S

DT = 0.1
VEH_ADDR = ("127.0.0.1", 14580)
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

BASE: dict[str, Any] = {
    "controller": {"dt_s": DT, "horizon": 7, "u_max": 1.0},
    "horizon": {"adaptive": True, "n_min": 3, "n_max": 20, "delta_n": 2, "omega": 0.5},
    "reference": {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                  "speed": 0.3, "origin": "engage", "duration_s": 10.0},
    "service": {"state_timeout_s": 0.3, "hold_s": 1.0},
}


def config(**over: dict[str, Any]) -> Config:
    data = {k: dict(v) for k, v in BASE.items()}
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    return from_dict(data)


class Bench:
    """A vehicle (real frames) + the loop + a virtual clock + a worker run by hand."""

    def __init__(self, cfg: Config | None = None, *, engage: str = "pilot", **kw: Any) -> None:
        self.cfg = cfg or config()
        self.t = 100.0
        self.loop = GuidanceLoop(self.cfg, now_s=self.t, engage=engage, **kw)  # type: ignore[arg-type]
        self.worker = Guidance(self.cfg)
        self.tx = MavlinkCodec(1, 1)   # the vehicle's ids
        self.rx = MavlinkCodec(1, 1)   # decodes what the loop sends
        self.sent: list[tuple[float, Any, tuple[str, int]]] = []
        self.sent_commands: list[np.ndarray] = []  # the command (FLU) of every setpoint sent
        self.boot_ms = 5000
        self._tel_t: float | None = None  # virtual time of the last telemetry()
        self.mode, self.base = PX4_POSCTL, DISARMED
        self.pos_ned = (0.5, -0.2, -1.0)

    # --- the vehicle
    def send(self, msg: Any, addr: tuple[str, int] = VEH_ADDR, codec: MavlinkCodec | None = None) -> None:
        self.loop.datagram_received((codec or self.tx).encode(msg), addr, self.t)

    def heartbeat(self) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                     self.base, self.mode, mavlink2.MAV_STATE_ACTIVE, 3))

    def telemetry(self) -> None:
        # the vehicle's clock runs at the virtual clock's rate, as a real one does (the daemon maps
        # time_boot_ms onto its own clock and judges freshness on it)
        self.boot_ms += 20 if self._tel_t is None else max(1, round((self.t - self._tel_t) * 1000.0))
        self._tel_t = self.t
        self.send(mavlink2.MAVLink_local_position_ned_message(self.boot_ms, *self.pos_ned, 0.0, 0.0, 0.0))
        self.send(mavlink2.MAVLink_attitude_message(self.boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))

    # --- the shell
    def take(self, transmits: tuple[Transmit, ...] | list[Transmit]) -> list[Any]:
        msgs = []
        for data, addr in transmits:
            for m in self.rx.feed(data):
                self.sent.append((self.t, m, addr))
                msgs.append(m)
        return msgs

    def tick(self, *, solve: bool = True, t_p_s: float = 0.01, result: StepResult | None = None,
             before_finish: Any = None) -> tuple[list[Any], TickEnd, SolveJob | None]:
        """One control tick at the current virtual time; the worker answers within the wait
        (``solve``) or not at all (a late solve, reported later by the test)."""
        start = self.loop.tick(self.t)
        msgs = self.take(start.transmits)
        job = start.job
        if job is not None and solve:
            res = result if result is not None else run_job(job, self.worker)
            self.loop.solve_finished(job.job_id, res, t_p_s, "", self.t + t_p_s)
        if before_finish is not None:
            before_finish()
        end = self.loop.finish_tick(self.t + (start.wait_s if job is not None else 0.0))
        msgs += self.take(end.transmits)
        if setpoints(msgs) and end.record is not None:
            self.sent_commands.append(end.record.u.copy())
        return msgs, end, job

    def step(self, *, telemetry: bool = True, **kw: Any) -> tuple[list[Any], TickEnd, SolveJob | None]:
        """Telemetry (50 Hz worth: one sample per tick is enough here), a tick, δ forward."""
        if telemetry:
            self.telemetry()
        out = self.tick(**kw)
        self.t += DT
        return out

    def engage(self) -> None:
        self.loop.worker_ready(self.t)
        self.heartbeat()
        self.step()                       # standby: hold stream
        self.mode, self.base = PX4_OFFBOARD, ARMED
        self.heartbeat()                  # the pilot selects OFFBOARD


def setpoints(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def is_zero(sp: Any) -> bool:
    return sp.vx == 0.0 and sp.vy == 0.0 and sp.vz == 0.0 and sp.yaw_rate == 0.0


def test_blackout_zero_velocity_within_a_tick_then_silence_for_good() -> None:
    b = Bench()
    b.engage()
    for _ in range(20):
        msgs, end, job = b.step()
        assert job is not None
        assert end.record is not None
        assert end.record.action == "guide"
        assert len(setpoints(msgs)) == 1
        assert not is_zero(setpoints(msgs)[0])
    t_last = b.t - DT  # the last telemetry arrived at the last tick's time
    seen: list[tuple[float, Any]] = []
    for _ in range(30):  # 3 s without telemetry
        msgs, _end, job = b.step(telemetry=False)
        seen += [(b.t - DT, sp) for sp in setpoints(msgs)]
        if b.t - DT - t_last <= 0.3 + 1e-9:
            assert job is not None  # still fresh: guided
    zeros = [t for t, sp in seen if is_zero(sp)]
    guided_after = [t for t, sp in seen if not is_zero(sp)]
    # no command from state older than state_timeout_s, not even one computed while it was fresh
    # and ready after: the 0.3 s tick solves from a 0.3 s old state and holds at its end; zero
    # velocity from it on
    assert all(t - t_last < 0.3 - 1e-9 for t in guided_after)
    assert zeros[0] - t_last == pytest.approx(0.3)
    assert all(is_zero(sp) for t, sp in seen if t >= zeros[0])
    # zero velocity until hold_s after the timeout, then silence
    assert zeros[-1] - (t_last + 0.3) < 1.0
    assert zeros[-1] - (t_last + 0.3) >= 1.0 - DT - 1e-9
    assert str(b.loop.companion.phase) == "lost"
    # telemetry comes back: still silent (no silent re-engage)
    for _ in range(10):
        msgs, _end, job = b.step()
        assert setpoints(msgs) == []
        assert job is None
    b.take(b.loop.stop("signal", b.t))
    summary = b.loop.summary_extra()
    assert "stopped sending setpoints" in summary["failsafe_reason"]  # the first cause, not "signal"
    assert summary["exit_reason"] == "signal"


def test_late_solve_flies_hx_in_the_same_tick_and_its_t_p_shrinks_n() -> None:
    b = Bench()
    b.engage()
    b.step()
    n0 = b.loop.horizon
    msgs, end, job = b.step(solve=False)  # the worker does not answer within the cap
    assert job is not None
    sp = setpoints(msgs)
    assert len(sp) == 1  # a command in the same tick ...
    assert end.record is not None
    assert end.record.fallback
    assert end.record.status == "fallback"
    hx = b.loop.lbsc.fallback(job.x, job.t_ref_s).command
    np.testing.assert_allclose(end.record.u, hx)  # ... and it is h(x) saturated
    assert b.loop.metrics.late_solves == 1
    # the overrunning solve still owns the worker: the next tick flies h(x), submits nothing
    msgs, end, job2 = b.step()
    assert job2 is None
    assert b.loop.metrics.busy_ticks == 1
    assert len(setpoints(msgs)) == 1
    assert end.record is not None
    assert end.record.fallback
    # the late result arrives: its t_p > δ picks N − ΔN; it is not flown (too old)
    b.loop.solve_finished(job.job_id, run_job(job, b.worker), 0.25, "", b.t)
    assert b.loop.horizon == n0 - 2
    _msgs, end, job3 = b.step()
    assert job3 is not None
    assert job3.horizon == n0 - 2
    assert end.record is not None
    assert not end.record.fallback


def test_fast_solves_grow_n_to_n_max_and_warm_start_the_next() -> None:
    b = Bench()
    b.engage()
    jobs = []
    for _ in range(12):
        _msgs, _end, job = b.step(t_p_s=0.001)
        assert job is not None
        jobs.append(job)
    assert [j.horizon for j in jobs[:8]] == [7, 9, 11, 13, 15, 17, 19, 20]
    assert jobs[0].previous is None
    assert all(j.previous is not None for j in jobs[1:])  # the last good plan warm-starts


@pytest.mark.parametrize("bad", ["nan", "box", "raised"])
def test_bad_solver_output_is_never_flown(bad: str) -> None:
    b = Bench()
    b.engage()
    b.step()
    start = b.loop.tick(b.t)
    b.take(start.transmits)
    job = start.job
    assert job is not None
    good = run_job(job, b.worker)
    if bad == "raised":
        b.loop.solve_finished(job.job_id, None, 0.01, "RuntimeError: boom", b.t)
    else:
        u = np.full(4, math.nan) if bad == "nan" else np.array([0.0, 0.0, 1.5, 0.0])
        b.loop.solve_finished(job.job_id, dataclasses.replace(good, command=u), 0.01, "", b.t)
    end = b.loop.finish_tick(b.t + 0.01)
    sp = setpoints(b.take(end.transmits))
    assert len(sp) == 1
    v = np.array([sp[0].vx, sp[0].vy, sp[0].vz, sp[0].yaw_rate])
    assert np.all(np.isfinite(v))
    assert np.max(np.abs(v)) <= 1.0 + 1e-9
    assert end.record is not None
    assert end.record.fallback
    np.testing.assert_allclose(end.record.u, b.loop.lbsc.fallback(job.x, job.t_ref_s).command)
    assert b.loop.metrics.failed_solves == 1


def test_pilot_takeover_during_the_solve_sends_nothing_then_stops_for_good() -> None:
    b = Bench()
    b.engage()
    b.step()

    def pilot() -> None:
        b.mode = PX4_POSCTL
        b.heartbeat()

    msgs, end, job = b.step(before_finish=pilot)
    assert job is not None
    assert setpoints(msgs) == []
    assert end.record is not None
    assert np.all(np.isnan(end.record.u))
    for _ in range(10):
        msgs, _end, job = b.step()
        # nothing but the ground station's STATUSTEXT naming the takeover
        assert [m for m in msgs if m.get_type() != "STATUSTEXT"] == []
        assert job is None
    assert "pilot takeover (mode POSCTL)" in b.loop.companion.reason
    assert b.loop.stop("signal", b.t) == []  # not ours any more: no final setpoint
    assert "pilot takeover" in b.loop.summary_extra()["failsafe_reason"]


RATE = {"r_rate_diag": [50.0, 50.0, 500.0, 500.0]}
RAW = {"filter": False, "predict": False}  # no delay compensation: the law sees the measured state


def test_rate_term_is_measured_from_the_command_sent_after_a_fallback() -> None:
    """û₋₁ of the rate term is the command the vehicle got: after a late solve and a busy tick
    (both flew h(x)) the next job carries that h(x) command, not the û₀ of the late plan (which is
    still a valid warm start: the ticks in between guided), and the worker's solve uses it."""
    b = Bench(config(controller=RATE))
    b.engage()
    for _ in range(3):
        b.step()
    _msgs, end1, late = b.step(solve=False)  # overruns: h(x) flies
    _msgs, end2, busy = b.step()             # the worker is still busy: h(x) again
    assert late is not None
    assert busy is None
    assert end1.record is not None
    assert end2.record is not None
    assert end1.record.fallback
    assert end2.record.fallback
    b.loop.solve_finished(late.job_id, run_job(late, b.worker), 0.15, "", b.t)
    _msgs, _end, job = b.step()
    assert job is not None
    assert job.previous is not None  # the late plan warm-starts (the ticks in between guided) ...
    np.testing.assert_array_equal(job.u_prev, end2.record.u)  # ... but û₋₁ is what flew last
    assert np.max(np.abs(job.u_prev - job.previous.u0)) > 1e-3
    g = Guidance(b.cfg)
    mine = g.step(job.x, job.t_ref_s, job.previous, horizon=job.horizon, u_prev=end2.record.u)
    wrong = g.step(job.x, job.t_ref_s, job.previous, horizon=job.horizon)  # from the plan's û₀
    np.testing.assert_allclose(run_job(job, b.worker).command, mine.command, atol=1e-9)
    assert np.max(np.abs(mine.command - wrong.command)) > 1e-4


def test_the_setpoint_carries_the_plan_less_the_estimated_disturbance() -> None:
    """``compensation.disturbance``: every NMPC tick's setpoint carries the law's command less the
    compensator's estimated input disturbance and drift (:meth:`DelayCompensator.command_to_send`),
    the compensator's command history the command sent, and û₋₁ of the next job is the law's
    command before the correction; a tick that flies h(x) and the paper's LBSC (law = "lbsc")
    send their command unchanged."""
    b = Bench(config(controller=RATE))
    b.engage()
    for _ in range(3):
        b.step()
    comp = b.loop.compensator
    assert comp is not None
    est = comp.filter._est
    assert est is not None
    est.x[8:12] = [0.05, -0.04, 0.03, 0.02]  # a disturbance estimate in force (the filter's own is ~0 here)
    _msgs, end, job = b.step()
    assert job is not None
    assert end.record is not None
    assert not end.record.fallback
    sent = b.sent_commands[-1]
    planned = b.loop.last_command
    np.testing.assert_allclose(end.record.u, sent, atol=1e-6)
    assert np.max(np.abs(sent - planned)) > 0.01
    np.testing.assert_allclose(sent, comp.command_to_send(planned, 1.0), atol=2e-3)  # setpoint: float32
    np.testing.assert_allclose(comp.commands.at(b.t + 1.0), end.record.u)  # the history: what was sent
    _msgs, _end, job2 = b.step()
    assert job2 is not None
    np.testing.assert_array_equal(job2.u_prev, planned)
    # a late solve flies sat h(x) itself, uncorrected
    _msgs, end3, _late = b.step(solve=False)
    assert end3.record is not None
    assert end3.record.fallback
    np.testing.assert_allclose(b.loop.last_command, end3.record.u)
    lb = Bench(config(controller={"law": "lbsc"}))
    lb.engage()
    for _ in range(3):
        lb.step()
    lcomp = lb.loop.compensator
    assert lcomp is not None
    assert lcomp.filter._est is not None
    lcomp.filter._est.x[8:12] = [0.05, -0.04, 0.03, 0.02]
    _msgs, lend, _ = lb.step()
    assert lend.record is not None
    np.testing.assert_allclose(lb.loop.last_command, lend.record.u)


def test_a_tick_that_did_not_guide_drops_the_plan_and_the_rate_term_starts_from_the_hold() -> None:
    """Telemetry lost for 0.6 s (> state_timeout_s, < hold_s): zero-velocity ticks, then guidance
    resumes.  The first job after the blackout is not warm-started from the plan of before it and
    its û₋₁ is the zero velocity the hold sent, not the command before the blackout; a solve that
    was still running when the hold began does not become the warm start either (without the
    disturbance states, whose correction makes the command sent differ from the law's)."""
    b = Bench(config(controller=RATE, compensation={"disturbance": False}))
    b.engage()
    for _ in range(5):
        _msgs, end, job = b.step()
    assert job is not None
    assert end.record is not None
    assert np.max(np.abs(end.record.u)) > 0.05  # guiding: the last command before the blackout
    _msgs, _end, running = b.step(telemetry=False, solve=False)  # fresh still; its solve overruns
    assert running is not None
    holds = 0
    while True:
        msgs, end, job = b.step(telemetry=False)
        assert end.record is not None
        if end.record.action != "hold":
            continue
        holds += 1
        assert all(is_zero(sp) for sp in setpoints(msgs))
        if holds == 1:  # the overrunning solve finishes during the hold: not a warm start
            b.loop.solve_finished(running.job_id, run_job(running, b.worker), 0.3, "", b.t)
        if holds == 3:
            break
    assert b.loop.previous is None
    _msgs, end, job = b.step()  # fresh telemetry: guidance resumes
    assert job is not None
    assert end.record is not None
    assert end.record.action == "guide"
    assert job.previous is None
    np.testing.assert_array_equal(job.u_prev, np.zeros(4))
    resumed = b.sent_commands[-1]
    _msgs, _end, job = b.step()
    assert job is not None
    assert job.previous is not None  # guiding again: the new plan warm-starts the next tick
    np.testing.assert_array_equal(job.u_prev, resumed)


def test_an_unfinished_tick_leaves_no_trace_in_the_compensator() -> None:
    """A tick the shell never finished (tick() called again first) sent nothing: its command is not
    in the delay compensation's history, the setpoint count or û₋₁ (it used to be finished inside
    the next tick with its datagrams thrown away and its side effects kept)."""
    b = Bench(config(compensation={"filter": True, "predict": True}, controller=RATE))
    b.engage()
    for _ in range(3):
        b.step()
    comp = b.loop.compensator
    assert comp is not None
    n_cmd, n_sp = len(comp.commands), b.loop.metrics.setpoints
    u_last = b.loop.last_command.copy()
    b.telemetry()
    start = b.loop.tick(b.t)
    assert start.job is not None
    b.loop.solve_finished(start.job.job_id, run_job(start.job, b.worker), 0.01, "", b.t + 0.01)
    b.t += DT  # the shell never calls finish_tick for it
    b.telemetry()
    start2 = b.loop.tick(b.t)  # the next tick closes the old one without sending it
    assert b.take(start2.transmits) == []
    assert len(comp.commands) == n_cmd
    assert b.loop.metrics.setpoints == n_sp
    assert b.loop.metrics.abandoned_ticks == 1
    np.testing.assert_array_equal(b.loop.last_command, u_last)
    assert start2.job is not None
    np.testing.assert_array_equal(start2.job.u_prev, u_last)
    b.loop.solve_finished(start2.job.job_id, run_job(start2.job, b.worker), 0.01, "", b.t + 0.01)
    sp = setpoints(b.take(b.loop.finish_tick(b.t + 0.01).transmits))
    assert len(sp) == 1
    assert len(comp.commands) == n_cmd + 1
    assert b.loop.metrics.setpoints == n_sp + 1


def test_yaw_rate_clip_is_the_command_sent_logged_and_remembered() -> None:
    """A command whose |u_ψ| exceeds the setpoint's yaw-rate limit (below π) is clipped before it is
    sent; the record, the compensator and û₋₁ get the clipped command, the one the vehicle got
    (without the disturbance states, whose correction the record carries and û₋₁ does not)."""
    b = Bench(config(controller={"u_max": 5.0, **RATE}, compensation={"disturbance": False}))
    b.engage()
    _msgs, _end, job = b.step()
    assert job is not None
    big = dataclasses.replace(run_job(job, b.worker), command=np.array([0.2, 0.0, 0.0, 4.0]))
    msgs, end, _job = b.step(result=big)
    sp = setpoints(msgs)
    assert len(sp) == 1
    assert end.record is not None
    assert end.record.u[3] == pytest.approx(SETPOINT_YAW_RATE_LIMIT_RAD_S)
    assert -sp[0].yaw_rate == pytest.approx(end.record.u[3], abs=1e-6)  # BODY_NED: yaw_rate = −u_ψ
    np.testing.assert_array_equal(b.loop.last_command, end.record.u)
    assert b.loop.companion.stats.yaw_rate_clipped == 1


def _fly_with_solve_times(b: Bench, t_p_of: Any, ticks: int) -> list[tuple[int, float, TickEnd]]:
    """Ticks with a worker whose solve of a job takes ``t_p_of(N, t)`` seconds of (virtual) wall
    time, as the asyncio shell plays it: a result within the tick's wait is flown in that tick;
    otherwise the tick ends at the cap (h(x)) and the result arrives t_p after the tick, the
    worker busy until then.  Returns (N, t_p, end) of every tick that handed out a job."""
    out = []
    pending: tuple[SolveJob, float, float] | None = None  # (job, t_done, t_p)
    for _ in range(ticks):
        b.telemetry()
        if pending is not None and pending[1] <= b.t:  # a late result arrives before this tick
            job, t_done, t_p = pending
            b.loop.solve_finished(job.job_id, run_job(job, b.worker), t_p, "", t_done)
            pending = None
        start = b.loop.tick(b.t)
        b.take(start.transmits)
        job = start.job
        t_end = b.t
        if job is not None:
            t_p = float(t_p_of(job.horizon, b.t))
            if t_p <= start.wait_s:
                b.loop.solve_finished(job.job_id, run_job(job, b.worker), t_p, "", b.t + t_p)
                t_end = b.t + t_p
            else:
                pending = (job, b.t + t_p, t_p)
                t_end = b.t + start.wait_s
        end = b.loop.finish_tick(t_end)
        b.take(end.transmits)
        if job is not None:
            out.append((job.horizon, t_p, end))
        b.t += DT
    return out


def test_one_budget_a_solve_judged_on_time_is_flown_and_n_shrinks_before_solves_are_late() -> None:
    """Algorithm 1's budget and the tick's wait are one budget (horizon.budget_s = 0.6·δ, the wait
    0.7·δ): the solve time per horizon step grows from 2 to 14 ms over 6 s (a machine getting
    busier).  N follows it down while every solve is still flown: no late solve, no h(x) tick.
    Before, Algorithm 1 judged against δ = 100 ms while the tick waited 70 ms: every solve in
    (70, 100] ms was late, h(x) flew and N did not shrink."""
    b = Bench(config(horizon={"n_min": 3, "n_max": 20, "delta_n": 1}))
    b.engage()
    t0 = b.t

    def t_p(n: int, t: float) -> float:
        return (0.002 + 0.012 * min(max(t - t0 - 2.0, 0.0) / 6.0, 1.0)) * n

    ticks = _fly_with_solve_times(b, t_p, 90)
    assert b.loop.metrics.late_solves == 0
    assert b.loop.metrics.busy_ticks == 0
    assert not [end for _n, _t, end in ticks if end.record is not None and end.record.fallback]
    assert all(tp <= b.loop.wait_s for _n, tp, _e in ticks)
    ns = [n for n, _t, _e in ticks]
    assert max(ns[:20]) >= 12   # fast at first: N grew (t_p < ω·budget)
    assert ns[-1] <= 4          # then shrank with the solve time: 14 ms per step at the end
    for (n0, tp0, _), (n1, _tp1, _) in itertools.pairwise(ticks):  # Algorithm 1 against the budget
        assert n1 == b.loop.policy.next_n(n0, tp0)
    assert (b.loop.policy.budget_s, b.loop.wait_s) == pytest.approx((0.06, 0.07))


def test_a_solve_over_the_budget_but_within_the_wait_is_flown_and_shrinks_n() -> None:
    b = Bench(config(horizon={"n_min": 3, "n_max": 20, "delta_n": 2}))
    b.engage()
    ticks = _fly_with_solve_times(b, lambda n, t: 0.065, 3)  # budget 60 ms < 65 ms < wait 70 ms
    assert [n for n, _t, _e in ticks] == [7, 5, 3]
    assert all(end.record is not None and not end.record.fallback for _n, _t, end in ticks)
    assert b.loop.metrics.late_solves == 0


def _fly_late_ticks(b: Bench, late_s: Callable[[int], float], t_p_s: float, ticks: int, *,
                    jitter_s: float = 0.0) -> list[tuple[int, float, float, TickEnd]]:
    """Ticks that start ``late_s(k)`` after their deadline (a scheduler's delay, the loop thread's
    own work: a computer short of CPU), each solve taking ``t_p_s``; the telemetry arrives
    ``jitter_s``·U(0, 1) before each deadline (seeded).  As the shell plays it: the result within
    the tick's wait is flown, else h(x) at the wait's end and the result t_p after the tick's
    start.  Returns (N, the tick's wait, when its setpoint left after the deadline, end)."""
    rng = np.random.default_rng(7)
    out = []
    pending: tuple[SolveJob, float] | None = None
    for k in range(ticks):
        due = b.t
        b.t = due - jitter_s * float(rng.uniform())
        b.telemetry()
        if pending is not None and pending[1] <= due:
            job, t_done = pending
            b.loop.solve_finished(job.job_id, run_job(job, b.worker), t_p_s, "", t_done)
            pending = None
        b.t = now = due + late_s(k)
        start = b.loop.tick(now, due_s=due)
        b.take(start.transmits)
        job = start.job
        t_end = now
        if job is not None:
            if t_p_s <= start.wait_s:
                b.loop.solve_finished(job.job_id, run_job(job, b.worker), t_p_s, "", now + t_p_s)
                t_end = now + t_p_s
            else:
                pending = (job, now + t_p_s)
                t_end = now + start.wait_s
        end = b.loop.finish_tick(t_end)
        b.take(end.transmits)
        if job is not None:
            out.append((job.horizon, start.wait_s, t_end - due, end))
        b.t = due + DT
    return out


@pytest.mark.parametrize("jitter_s", [0.0, 0.04])
def test_a_tick_short_of_cpu_shrinks_n_although_its_solve_is_fast(jitter_s: float) -> None:
    """A computer short of CPU: every tick starts 55 ms after its deadline (budget 60 ms, wait
    70 ms at δ = 100 ms) and its solve takes 10 ms, well under ω·budget = 30 ms.  The command is
    ready 65 ms after the deadline, over the budget: N shrinks to N_min (judged on the solve's
    10 ms alone it grew to N_max), the wait ends 70 ms after the deadline, never later, so every
    command is flown and leaves on time.  The same with the telemetry jittered over 40 ms."""
    b = Bench(config(horizon={"n_min": 3, "n_max": 20, "delta_n": 2}))
    b.engage()
    ticks = _fly_late_ticks(b, lambda k: 0.055, 0.010, 12, jitter_s=jitter_s)
    ns = [n for n, *_ in ticks]
    assert ns[:3] == [7, 5, 3]
    assert ns[-1] == 3
    assert all(w == pytest.approx(0.015) for _n, w, _t, _e in ticks)  # 70 ms from the deadline
    assert all(t <= 0.070 + 1e-9 for _n, _w, t, _e in ticks)
    assert all(e.record is not None and not e.record.fallback for *_, e in ticks)
    assert b.loop.metrics.late_solves == 0
    # guidance.csv shows both: the solve's own 10 ms and the 65 ms Algorithm 1 judged it by, from
    # which the next tick's N follows
    recs = [e.record for *_, e in ticks if e.record is not None]
    assert all((r.t_p_ms, r.t_horizon_ms) == pytest.approx((10.0, 65.0)) for r in recs)
    assert all(r1.horizon == b.loop.policy.next_n(r0.horizon, r0.t_horizon_ms / 1e3)
               for r0, r1 in itertools.pairwise(recs))
    # on time the same solves grow N: the lateness, not the solve, shrank it
    b2 = Bench(config(horizon={"n_min": 3, "n_max": 20, "delta_n": 2}))
    b2.engage()
    assert [n for n, *_ in _fly_late_ticks(b2, lambda k: 0.0, 0.010, 12, jitter_s=jitter_s)][-1] == 20


def test_a_tick_that_starts_past_its_wait_flies_hx_at_once_and_shrinks_n() -> None:
    """A tick 80 ms late (past the 70 ms wait from its deadline) gets no wait: h(x) at once, on its
    start; the solve it handed out finishes later and its time from the deadline shrinks N."""
    b = Bench(config(horizon={"n_min": 3, "n_max": 20, "delta_n": 2}))
    b.engage()
    ticks = _fly_late_ticks(b, lambda k: 0.080 if k == 1 else 0.0, 0.010, 4)
    (n0, w0, *_), (n1, w1, t1, e1), (n2, *_), (n3, *_) = ticks
    assert (w0, w1) == (pytest.approx(0.070), 0.0)
    assert t1 == pytest.approx(0.080)  # the setpoint left as the tick started
    assert e1.record is not None
    assert (e1.record.fallback, e1.record.status) == (True, "fallback")
    assert b.loop.metrics.late_solves == 1
    assert (n0, n1, n2, n3) == (7, 9, 7, 9)  # 10 ms: N + 2; 90 ms from its deadline: N − 2


def test_solve_budget_and_wait_are_validated_against_the_period() -> None:
    from mavguide.config import ConfigError

    cfg = config(horizon={"budget_s": 0.05}, service={"solve_margin_s": 0.02})
    loop = GuidanceLoop(cfg, now_s=0.0)
    assert (loop.policy.budget_s, loop.wait_s) == pytest.approx((0.05, 0.07))
    with pytest.raises(ConfigError, match=r"horizon\.budget_s.*0\.095"):
        config(horizon={"budget_s": 0.09})  # + the default 10 ms margin: past 0.95·δ
    with pytest.raises(ConfigError, match=r"service\.solve_wait_s.*removed.*horizon\.budget_s"):
        config(service={"solve_wait_s": 0.07})


def test_no_solve_while_the_worker_builds_its_solvers() -> None:
    b = Bench()
    b.heartbeat()
    b.step()
    b.mode, b.base = PX4_OFFBOARD, ARMED
    b.heartbeat()
    msgs, end, job = b.step()
    assert job is None
    assert b.loop.metrics.busy_ticks == 1
    assert end.record is not None
    assert end.record.fallback
    assert "being built" in end.record.reason
    assert len(setpoints(msgs)) == 1
    b.loop.worker_ready(b.t)
    _msgs, _end, job = b.step()
    assert job is not None


@pytest.mark.parametrize("fault", ["fail", "nonfinite"])
def test_faults_come_from_a_wrapper_around_the_worker_controller(fault: Fault) -> None:
    """Fault injection is no part of the loop (no config key, no fault field in the job): a wrapper
    around the worker's controller (tests/faults.py) fails the solves whose reference time is in
    [0.5, 1.0) s, and the loop flies h(x) on exactly those ticks — an injected failure as the
    solver's own fallback, a NaN command through the output check.  (Without the delay
    compensation, so that the logged state is the one h(x) was computed from.)"""
    b = Bench(config(compensation=RAW))
    worker = FaultyController(b.worker, fault, (0.5, 1.0))
    b.worker = worker  # type: ignore[assignment]
    b.engage()
    ticks = []
    for _ in range(15):
        _msgs, end, job = b.step()
        assert job is not None
        assert end.record is not None
        ticks.append((job.t_ref_s, end.record))
    assert "fault" not in {f.name for f in dataclasses.fields(SolveJob)}
    inside = [r for t, r in ticks if 0.5 <= t < 1.0]
    assert len(inside) == sum(on for _t, on in worker.calls) == 5
    assert all(r.fallback for r in inside)
    assert not any(r.fallback for t, r in ticks if not 0.5 <= t < 1.0)
    assert {r.status for r in inside} == {"injected_failure" if fault == "fail" else "fallback"}
    for r in inside:  # what flew: sat h(x) of the tick's state, finite and in the box
        np.testing.assert_allclose(r.u, b.loop.lbsc.fallback(r.x, r.t_law_s).command)
    assert b.loop.metrics.failed_solves == 5


def test_heartbeat_only_to_a_known_peer_with_the_vehicles_id() -> None:
    b = Bench()
    assert b.loop.heartbeat(b.t) == []  # nobody to talk to yet
    b.heartbeat()
    msgs = b.take(b.loop.heartbeat(b.t))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "TIMESYNC"]
    assert (msgs[0].get_srcSystem(), msgs[0].get_srcComponent(), msgs[0].type) == (1, 191, 18)
    assert msgs[1].tc1 == 0  # a request: the vehicle answers with its time and our ts1
    assert b.sent[-1][2] == VEH_ADDR
    fixed = ("127.0.0.1", 14555)
    b2 = Bench(udp_out=fixed)
    out = b2.loop.heartbeat(b2.t)
    assert [addr for _d, addr in out] == [fixed]


def test_timesync_round_trips_set_the_link_latency_of_the_delay_compensation() -> None:
    """Each 1 Hz heartbeat carries a TIMESYNC request; the vehicle's answers (PX4/ArduPilot: tc1 =
    its time, ts1 echoed) 40 ms later give a 20 ms one-way latency, which the compensation uses
    when compensation.link_latency_s is unset.  Echoes of nothing we sent, the vehicle's own requests
    (tc1 = 0) and answers from another system are ignored."""
    b = Bench(config(compensation={"filter": True, "predict": True}))
    b.heartbeat()
    assert b.loop._link_latency_s() == 0.0  # nothing measured yet
    for k, rtt in enumerate((0.040, 0.041, 0.300, 0.039, 0.040)):  # one slow answer among them
        req = next(m for m in b.take(b.loop.heartbeat(b.t)) if m.get_type() == "TIMESYNC")
        b.t += rtt
        b.send(mavlink2.MAVLink_timesync_message(int(5e9) + k, req.ts1))
        b.t += 1.0 - rtt
    ts = b.loop.summary_extra()["timesync"]
    assert ts["answers"] == 5
    assert abs(b.loop.timesync.one_way_s - 0.020) < 1e-6  # the median: the slow answer does not move it
    assert abs(b.loop._link_latency_s() - 0.020) < 1e-6
    b.send(mavlink2.MAVLink_timesync_message(123, 456))           # an echo of nothing we sent
    b.send(mavlink2.MAVLink_timesync_message(0, int(b.t * 1e9)))  # the vehicle's own request
    b.send(mavlink2.MAVLink_timesync_message(9, req.ts1), codec=MavlinkCodec(7, 1))  # another system
    ts = b.loop.summary_extra()["timesync"]
    assert ts["answers"] == 5
    assert ts["ignored"] == 1
    fixed = Bench(config(compensation={"filter": True, "predict": True, "link_latency_s": 0.05}))
    assert fixed.loop._link_latency_s() == 0.05  # a configured latency wins


def test_the_vehicles_own_timesync_requests_are_answered_with_our_time() -> None:
    """PX4 (10 Hz on an onboard link) and ArduPilot (every 10 s) send TIMESYNC requests: the loop
    answers each at once with tc1 = its time since start in ns (the clock of our setpoints'
    time_boot_ms) and ts1 echoed, also a few delivered at once; answers (tc1 != 0), other systems'
    requests and a flood (beyond 5 at once, 50/s) get none."""
    b = Bench()
    b.heartbeat()
    b.t = 100.0 + 2.5  # the loop started at 100 s

    def feed(msg: Any, codec: MavlinkCodec | None = None) -> list[Any]:
        return b.take(b.loop.datagram_received((codec or b.tx).encode(msg), VEH_ADDR, b.t))

    (ans,) = feed(mavlink2.MAVLink_timesync_message(0, 777_000_123))
    assert ans.get_type() == "TIMESYNC"
    assert (ans.tc1, ans.ts1) == (2_500_000_000, 777_000_123)
    assert (ans.get_srcSystem(), ans.get_srcComponent()) == (1, 191)
    b.t += 0.1
    (ans2,) = feed(mavlink2.MAVLink_timesync_message(0, -5))  # any ts1 is echoed unchanged
    assert (ans2.tc1, ans2.ts1) == (2_600_000_000, -5)
    b.telemetry()
    sp = setpoints(b.tick()[0])
    assert sp  # the standby hold stream, stamped with the same clock (ms, truncated)
    assert abs(sp[0].time_boot_ms - ans2.tc1 / 1e6) <= 1.0
    assert feed(mavlink2.MAVLink_timesync_message(5, 777)) == []  # an answer is not answered
    b.t += 0.1
    assert feed(mavlink2.MAVLink_timesync_message(0, 1), codec=MavlinkCodec(7, 1)) == []  # not the vehicle
    flood = [feed(mavlink2.MAVLink_timesync_message(0, k)) for k in range(10)]  # 10 at one instant
    assert [len(f) for f in flood] == [1] * 5 + [0] * 5
    b.t += 1.0
    assert len(feed(mavlink2.MAVLink_timesync_message(0, 11))) == 1  # the bucket refilled
    ts = b.loop.summary_extra()["timesync"]
    assert (ts["vehicle_requests_answered"], ts["vehicle_requests_dropped"]) == (8, 5)


def test_exit_after_finish_also_ends_a_flight_the_pilot_took_over() -> None:
    """With ``--exit-after-finish`` (``mavguide demo``) a takeover ends the run instead of leaving
    the daemon waiting for ever; without it the daemon stays up (and never re-engages)."""
    for exit_after in (0.25, None):
        b = Bench(exit_after_finish_s=exit_after)
        b.engage()
        b.step()
        b.mode = PX4_POSCTL
        b.heartbeat()
        reasons = [b.step()[1].exit_reason for _ in range(8)]
        if exit_after is None:
            assert reasons == [None] * 8
        else:
            assert reasons[:2] == [None, None]
            assert "flight ended (takeover)" in reasons


def test_exit_after_finish_and_yaw_rate_clip_counted() -> None:
    cfg = config(reference={"duration_s": 0.5}, controller={"u_max": 5.0})
    b = Bench(cfg, exit_after_finish_s=0.25)
    b.engage()
    _msgs, _end, job = b.step()
    assert job is not None
    big = dataclasses.replace(run_job(job, b.worker), command=np.array([0.0, 0.0, 0.0, 4.0]))
    msgs, _end, _job = b.step(result=big)
    sp = setpoints(msgs)
    assert abs(sp[0].yaw_rate) < math.pi
    assert b.loop.companion.stats.yaw_rate_clipped == 1
    exits = []
    for _ in range(12):
        _msgs, end, _job = b.step()
        exits.append((b.t - DT - 100.0, end.exit_reason))
    finished = [t for t, _r in exits if str(b.loop.companion.phase) == "finished"]
    assert finished
    first_exit = next(t for t, r in exits if r == "flight finished")
    assert b.loop.finished_at_s is not None
    since = first_exit - (b.loop.finished_at_s - 100.0)
    assert 0.25 <= since < 0.25 + DT  # the first tick at least 0.25 s after the end


def test_skipped_ticks_and_link_errors_are_counted() -> None:
    b = Bench()
    b.loop.ticks_skipped(3, b.t)
    b.loop.link_error("[Errno 111] Connection refused", b.t)
    link = b.loop.summary_extra()["link"]
    assert (link["skipped_ticks"], link["link_errors"]) == (3, 1)


# ---------------------------------------------------------------------- issue 8a: whose messages


SPOOF_ADDR = ("127.0.0.1", 40000)


def test_vehicle_ids_from_another_address_are_dropped_and_counted() -> None:
    b = Bench()
    b.engage()
    for _ in range(3):
        b.step()
    x_before = b.loop.companion.state()
    spoof = MavlinkCodec(1, 1)  # the vehicle's ids, another sender
    for k in range(20):
        b.send(mavlink2.MAVLink_local_position_ned_message(b.boot_ms + 100 + k, 50.0, 50.0, -20.0, 0, 0, 0),
               SPOOF_ADDR, spoof)
        b.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                  ARMED, PX4_POSCTL, mavlink2.MAV_STATE_ACTIVE, 3),
               SPOOF_ADDR, spoof)
    np.testing.assert_array_equal(b.loop.companion.state(), x_before)  # never used
    assert b.loop.metrics.other_address == 40
    msgs, _end, job = b.step()
    assert job is not None  # the spoofed POSCTL heartbeat was no takeover
    assert [addr for _t, m, addr in b.sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][-1] == VEH_ADDR
    assert len(setpoints(msgs)) == 1
    assert b.loop.metrics.repins == 0  # the vehicle kept talking: no re-pin


def test_replayed_telemetry_never_keeps_the_state_fresh() -> None:
    b = Bench()
    b.engage()
    b.step()
    frames = [b.tx.encode(mavlink2.MAVLink_local_position_ned_message(b.boot_ms, *b.pos_ned, 0, 0, 0)),
              b.tx.encode(mavlink2.MAVLink_attitude_message(b.boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))]
    actions = []
    for _ in range(8):  # the same two frames, replayed from the vehicle's own address every tick
        for f in frames:
            b.loop.datagram_received(f, VEH_ADDR, b.t)
        _msgs, end, _job = b.step(telemetry=False)
        assert end.record is not None
        actions.append(end.record.action)
    assert actions[:2] == ["guide"] * 2  # age 0.1, 0.2 s: still fresh
    # 0.3 s: fresh at the tick, older than state_timeout_s once its command is ready: held; the
    # replays did not refresh it
    assert actions[2:] == ["hold"] * 6
    assert b.loop.companion.stats.duplicate == 16


def test_router_restart_repins_after_silence_and_fresh_heartbeats() -> None:
    cfg = config(service={"hold_s": 5.0, "repin_silence_s": 1.0, "repin_heartbeats": 2})
    b = Bench(cfg)
    b.engage()
    for _ in range(5):
        b.step()
    new_addr = ("127.0.0.1", 14999)
    t_restart = b.t
    hb_next = b.t + 0.5
    seen_actions = []
    while b.t < t_restart + 3.0:  # the vehicle now speaks from a new port (heartbeats at 1 Hz)
        if b.t >= hb_next:
            b.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                      b.base, b.mode, mavlink2.MAV_STATE_ACTIVE, 3), new_addr)
            hb_next += 1.0
        b.boot_ms += round(DT * 1000)  # one tick of the vehicle's clock
        b.send(mavlink2.MAVLink_local_position_ned_message(b.boot_ms, *b.pos_ned, 0.0, 0.0, 0.0), new_addr)
        b.send(mavlink2.MAVLink_attitude_message(b.boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0), new_addr)
        msgs, end, _job = b.step(telemetry=False)
        assert end.record is not None
        seen_actions.append((round(b.t - DT - t_restart, 2), end.record.action,
                             {addr for _t, m, addr in b.sent[-len(msgs):]} if msgs else set()))
    assert b.loop.metrics.repins == 1
    assert b.loop.vehicle_addr == new_addr
    # before the re-pin: no fresh state (the new port's telemetry is not yet trusted): hold
    assert all(a == "hold" for t, a, _addr in seen_actions if 0.35 <= t < 1.0)
    # the second heartbeat (t = 1.5 s) after >= 1 s of silence re-pins; guidance resumes there
    guided_after = [(t, addrs) for t, a, addrs in seen_actions if a == "guide" and t > 1.0]
    assert guided_after
    assert guided_after[0][0] == pytest.approx(1.5, abs=0.11)
    assert all(addrs == {new_addr} for _t, addrs in guided_after)


def test_no_repin_while_the_old_address_still_talks() -> None:
    b = Bench()
    b.engage()
    spoof = MavlinkCodec(1, 1)
    for _ in range(40):  # 4 s of a spoofer's fresh heartbeats while the vehicle keeps talking
        b.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                  ARMED, PX4_OFFBOARD, mavlink2.MAV_STATE_ACTIVE, 3),
               SPOOF_ADDR, spoof)
        b.step()
    assert b.loop.metrics.repins == 0
    assert b.loop.vehicle_addr == VEH_ADDR


# ---------------------------------------------------------------------- issue 8b: reboots


def _commands(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() == "COMMAND_LONG"]


def _intervals(msgs: list[Any]) -> list[Any]:
    return [m for m in _commands(msgs) if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]


def _status(b: Bench) -> None:
    """The PX4 streams the daemon asks for besides position and attitude, one sample each."""
    nan21 = [float("nan")] * 21
    us = int(b.t * 1e6)
    b.send(mavlink2.MAVLink_odometry_message(us, 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                             nan21, nan21, 0, 0, 100))
    flags = (mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ
             | mavlink2.ESTIMATOR_VELOCITY_VERT | mavlink2.ESTIMATOR_POS_HORIZ_REL)
    b.send(mavlink2.MAVLink_estimator_status_message(us, flags, 0, 0, 0, 0, 0, 0, 0, 0))
    b.send(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_IN_AIR))


def _step_answering(b: Bench) -> tuple[list[Any], TickEnd, SolveJob | None]:
    """A step of a vehicle that streams everything asked for (10 Hz here) and acknowledges each
    SET_MESSAGE_INTERVAL as it comes (one of id 511 is in flight at a time)."""
    _status(b)
    msgs, end, job = b.step()
    for _c in _intervals(msgs):
        b.send(mavlink2.MAVLink_command_ack_message(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 0, 1, 191))
    return msgs, end, job


def test_reboot_stops_commanding_rerequests_intervals_and_never_reengages() -> None:
    b = Bench(config(service={"rate_watch_fraction": 0.1}))  # 10 Hz here is no rate drop
    b.engage()
    for _ in range(10):
        _step_answering(b)
    b.boot_ms = 200  # the autopilot rebooted: its clock restarts (modes kept here to isolate the rule)
    steps = []
    for k in range(20):
        if k == 1:
            b.heartbeat()
        msgs, end, job = _step_answering(b)
        assert end.record is not None
        steps.append((k, end.record.phase, msgs, job))
    assert steps[0][3] is not None  # one old-looking sample is no reboot: the state is still fresh
    assert b.loop.companion.stats.reboots == 1
    assert str(b.loop.companion.phase) == "reboot"
    assert "vehicle rebooted" in b.loop.companion.reason
    # detected at the 3rd back-jumped sample (a heartbeat came since the 1st); no setpoint after
    k_reboot = next(k for k, phase, _m, _j in steps if phase == "reboot")
    assert k_reboot == 2
    assert all(setpoints(m) == [] and j is None for k, _p, m, j in steps if k >= k_reboot)
    out = [m for k, _p, ms, _j in steps if k >= k_reboot for m in ms]
    # SET_MESSAGE_INTERVAL again, every stream, one after the other
    assert [int(c.param1) for c in _intervals(out)] == [32, 30, 331, 230, 245]
    # ... and AUTOPILOT_VERSION (a reboot may come with new firmware)
    assert {(int(c.command), int(c.param1)) for c in _commands(out) if c not in _intervals(out)} == {
        (mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)}
    assert b.loop.companion.stats.rate_reasserts == 0  # ... because of the reboot
    for _ in range(20):  # fresh state on the new time base, still OFFBOARD: no silent re-engage
        msgs, _end, job = _step_answering(b)
        assert job is None
        assert setpoints(msgs) == []
    b.take(b.loop.stop("signal", b.t))
    assert "vehicle rebooted" in b.loop.summary_extra()["failsafe_reason"]


def test_replayed_old_frames_are_not_a_reboot() -> None:
    b = Bench()
    b.engage()
    for _ in range(5):
        b.step()
    old = [b.tx.encode(mavlink2.MAVLink_local_position_ned_message(10 + 20 * k, 9.0, 9.0, -9.0, 0, 0, 0))
           for k in range(5)]
    for f in old:  # increasing, far older, but no heartbeat since the first: not a new time base
        b.loop.datagram_received(f, VEH_ADDR, b.t)
    b.step()
    b.loop.datagram_received(old[0], VEH_ADDR, b.t)  # one old frame after a heartbeat: still not
    b.heartbeat()
    b.loop.datagram_received(old[1], VEH_ADDR, b.t)
    _msgs, _end, job = b.step()
    assert job is not None
    assert b.loop.companion.stats.reboots == 0
    assert b.loop.companion.stats.time_backwards == 7


def test_reboot_in_standby_only_rerequests_and_the_pilot_can_engage_later() -> None:
    b = Bench(config(service={"rate_watch_fraction": 0.1}))
    b.loop.worker_ready(b.t)
    b.heartbeat()
    for _ in range(6):  # the interval requests go out and are acknowledged
        _step_answering(b)
    b.boot_ms = 100
    out: list[Any] = []
    for k in range(8):
        if k == 1:
            b.heartbeat()
        out += _step_answering(b)[0]
    assert b.loop.companion.stats.reboots == 1
    assert str(b.loop.companion.phase) == "standby"
    assert [int(c.param1) for c in _intervals(out)] == [32, 30, 331, 230, 245]
    assert b.loop.companion.stats.rate_reasserts == 0
    b.mode, b.base = PX4_OFFBOARD, ARMED
    b.heartbeat()
    _msgs, _end, job = b.step()
    assert job is not None  # an explicit engage by the pilot after the reboot


# ---------------------------------------------------------------------- issue 8c: absolute origin


def test_absolute_origin_far_from_the_start_is_refused_naming_the_distance() -> None:
    # S(0) of the circle: centre (-1, 0, 1.5) + radius 1 along x = (0, 0, 1.5) ENU
    b = Bench(config(reference={"origin": "absolute", "max_start_distance_m": 2.0}))
    b.pos_ned = (3.0, 4.0, -1.5)  # ENU (4, 3, 1.5): 5 m from S(0)
    b.engage()
    msgs, _end, job = b.step()
    assert job is None
    assert not [sp for sp in setpoints(msgs) if not is_zero(sp)]
    assert str(b.loop.companion.phase) == "refused"
    reason = b.loop.companion.reason
    assert "5.00 m from the path's start" in reason
    assert "max_start_distance_m = 2 m" in reason
    for _ in range(5):
        msgs, _end, job = b.step()
        assert msgs == []
        assert job is None


def test_absolute_origin_near_the_start_flies_the_path_as_given() -> None:
    b = Bench(config(reference={"origin": "absolute", "max_start_distance_m": 2.0}))
    b.pos_ned = (0.5, 0.5, -1.0)  # ENU (0.5, 0.5, 1.0): 0.87 m from S(0)
    b.engage()
    _msgs, _end, job = b.step()
    assert job is not None
    assert job.x[0:3] == pytest.approx((0.5, 0.5, 1.0), abs=1e-6)  # the path as given: no translation


def test_px4_auto_engage_refuses_before_arming() -> None:
    b = Bench(config(reference={"origin": "absolute", "max_start_distance_m": 1.0}), engage="auto")
    b.pos_ned = (0.0, 0.0, 0.0)  # on the ground: 1.5 m below S(0)
    b.loop.worker_ready(b.t)
    b.heartbeat()
    out = []
    for _ in range(20):
        out += b.step()[0]
    # no mode or arm request: only the stream intervals and the firmware version
    assert {int(c.command) for c in _commands(out)} <= {mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                        mavlink2.MAV_CMD_REQUEST_MESSAGE}
    assert str(b.loop.companion.phase) == "refused"
    assert "1.50 m from the path's start" in b.loop.companion.reason


def test_auto_engage_waits_for_the_solvers(caplog: pytest.LogCaptureFixture) -> None:
    """--engage auto arms and selects OFFBOARD only once the worker has built the solvers: the
    flight starts on the NMPC, not on h(x) for as long as the build takes (N up to 50 at 50 Hz:
    tens of seconds on a loaded computer).  Meanwhile PX4 gets the hold stream it needs."""
    b = Bench(engage="auto")
    b.heartbeat()
    out = []
    with caplog.at_level(logging.INFO, logger="mavguide.link.loop"):
        for _ in range(20):
            out += b.step()[0]
    assert {int(c.command) for c in _commands(out)} <= {mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                        mavlink2.MAV_CMD_REQUEST_MESSAGE}
    assert len(setpoints(out)) == 20
    assert all(is_zero(sp) for sp in setpoints(out))
    assert str(b.loop.companion.phase) == "standby"
    assert "engage auto: waiting until the solvers are built" in caplog.text
    b.loop.worker_ready(b.t)
    out = []
    for _ in range(20):
        out += b.step()[0]
    assert mavlink2.MAV_CMD_DO_SET_MODE in {int(c.command) for c in _commands(out)}  # OFFBOARD first


# ---------------------------------------------------------------------- issue 8d: estimator resets


def _odometry(counter: int) -> Any:
    nan9 = [math.nan] * 21
    return mavlink2.MAVLink_odometry_message(0, 1, 12, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                             0.0, 0.0, 0.0, nan9, nan9, counter, 0, 100)


GOOD_FLAGS = 1 | 2 | 4 | 8 | 16 | 32


@pytest.mark.parametrize("flag_first", [True, False])
def test_flagged_estimator_reset_reanchors_the_path_and_the_vehicle_does_not_move(flag_first: bool) -> None:
    """The job's state is the measured one here (compensation off: the assertion is on the state the
    companion hands out, before any prediction)."""
    b = Bench(config(compensation=RAW))
    b.engage()
    b.send(_odometry(0))
    for _ in range(5):
        b.step()
    _m, _e, job = b.step()
    assert job is not None
    x_before = job.x.copy()
    b.pos_ned = (b.pos_ned[0] + 3.0, b.pos_ned[1] - 1.0, b.pos_ned[2] + 0.5)  # the estimate jumps
    if flag_first:
        b.send(_odometry(1))
        actions = []
    else:
        _m, end, job = b.step()  # the jump arrives before ODOMETRY: held as a glitch for now
        assert job is None
        assert end.record is not None
        actions = [end.record.action]
        b.send(_odometry(1))
    for _ in range(5):
        _m, end, job = b.step()
        assert end.record is not None
        actions.append(end.record.action)
    assert actions[-5:] == ["guide"] * 5
    assert job is not None
    np.testing.assert_allclose(job.x, x_before, atol=1e-9)  # measured in the frame before the reset
    assert b.loop.companion.stats.estimator_resets == 1
    assert b.loop.companion.stats.glitches == (0 if flag_first else 1)


def test_glitch_without_flag_holds_until_the_estimate_comes_back() -> None:
    b = Bench()
    b.engage()
    for _ in range(5):
        b.step()
    good = b.pos_ned
    b.pos_ned = (good[0] + 4.0, good[1], good[2])  # no ODOMETRY reset: a glitch
    held = []
    for _ in range(5):
        msgs, _end, job = b.step()
        assert job is None
        held += setpoints(msgs)
    assert held
    assert all(is_zero(sp) for sp in held)
    assert b.loop.companion.stats.glitches == 1
    b.pos_ned = good  # the estimate comes back
    _m, _e, job = b.step()
    _m, _e, job = b.step()
    assert job is not None
    assert b.loop.companion.stats.estimator_resets == 0


def test_glitch_that_stays_goes_silent_after_hold_s() -> None:
    b = Bench()
    b.engage()
    b.step()
    b.pos_ned = (b.pos_ned[0], b.pos_ned[1] + 5.0, b.pos_ned[2])
    for _ in range(15):
        b.step()
    assert str(b.loop.companion.phase) == "lost"


@pytest.mark.parametrize("mtype", ["ESTIMATOR_STATUS", "EKF_STATUS_REPORT"])
def test_bad_estimate_flags_hold_and_good_flags_resume(mtype: str) -> None:
    def status(flags: int) -> Any:
        if mtype == "ESTIMATOR_STATUS":
            return mavlink2.MAVLink_estimator_status_message(0, flags, 0, 0, 0, 0, 0, 0, 0, 0)
        return mavlink2.MAVLink_ekf_status_report_message(flags, 0, 0, 0, 0, 0)

    b = Bench()
    b.engage()
    b.send(status(GOOD_FLAGS))
    _m, _e, job = b.step()
    assert job is not None
    b.send(status(GOOD_FLAGS & ~8))  # no relative horizontal position
    for _ in range(3):
        msgs, _e, job = b.step()
        assert job is None
        assert all(is_zero(sp) for sp in setpoints(msgs))
    b.send(status(GOOD_FLAGS))
    _m, _e, job = b.step()
    assert job is not None
    assert b.loop.companion.stats.bad_estimate == 1


# ---------------------------------------------------------------------- issue 8f: signing


def test_signing_signs_everything_and_refuses_unsigned_vehicle_traffic() -> None:
    from mavguide.link.signing import enable_signing, key_from_text

    key = key_from_text("correct horse battery staple")
    b = Bench(signing_key=key, unix_offset_s=1.7e9)
    signed_tx = b.tx
    enable_signing(signed_tx.mav, key, unix_time_s=1.7e9 + b.t)  # the same wall clock
    enable_signing(b.rx.mav, key, unix_time_s=1.7e9 + b.t)
    b.engage()
    for _ in range(5):
        b.step()
    frames = [data for data, _addr in b.loop.tick(b.t).transmits] + [
        data for data, _addr in b.loop.finish_tick(b.t).transmits]
    frames += [data for data, _addr in b.loop.heartbeat(b.t)]
    assert frames
    assert all(f[0] == 0xFD and f[2] & 0x01 for f in frames)  # MAVLINK_IFLAG_SIGNED on every frame
    assert b.loop.summary_extra()["signing"]["good_signature"] >= 10
    # the same vehicle ids, unsigned, from the vehicle's own address: refused, never used
    x_before = b.loop.companion.state()
    plain = MavlinkCodec(1, 1)
    for k in range(5):
        b.send(mavlink2.MAVLink_local_position_ned_message(b.boot_ms + 1 + k, 30.0, 30.0, -5.0, 0, 0, 0),
               codec=plain)
    np.testing.assert_array_equal(b.loop.companion.state(), x_before)
    assert b.loop.summary_extra()["signing"]["refused"] == 5
    # a wrong key: refused as well
    wrong = MavlinkCodec(1, 1)
    enable_signing(wrong.mav, key_from_text("another key"), unix_time_s=1.7e9 + b.t)
    b.send(mavlink2.MAVLink_local_position_ned_message(b.boot_ms + 50, 30.0, 30.0, -5.0, 0, 0, 0),
           codec=wrong)
    st = b.loop.summary_extra()["signing"]
    assert st["refused"] == 6
    assert st["bad_signature"] == 1


# ---------------------------------------------------------------------- controller.law


def _hx_of_record(cfg: Config, rec: Any) -> np.ndarray:
    """sat h(x) of (17)–(18) recomputed from a logged tick: its state at the reference time the
    law was evaluated at (``t_law_s``); the logged x_ref is the path itself at the state's own time
    ``t_x_s`` (positions are in the path frame: nothing is translated)."""
    g = Guidance(cfg, controller="lbsc")
    np.testing.assert_array_equal(rec.x_ref, g.reference.at(rec.t_x_s)[0])
    return g.fallback(rec.x, rec.t_law_s).command


def test_law_lbsc_flies_hx_on_every_guided_tick_without_the_worker() -> None:
    """controller.law = "lbsc": no job is ever handed to the worker (not even while it still
    builds its solvers), every guided tick sends sat h(x) of the tick's state in the same tick,
    logged as status "lbsc" (not a fallback, no t_p, N 0); the default law hands out solves.
    (Without the delay compensation, so that the logged state is the one h(x) was computed from.)"""
    cfg = config(controller={"law": "lbsc"}, compensation=RAW)
    b = Bench(cfg)
    b.heartbeat()
    b.step()
    b.mode, b.base = PX4_OFFBOARD, ARMED
    b.heartbeat()  # the pilot selects OFFBOARD; the worker never reported ready
    guided = 0
    for _ in range(25):
        msgs, end, job = b.step()
        assert job is None
        assert end.record is not None
        if end.record.action != "guide":
            continue
        guided += 1
        sp = setpoints(msgs)
        assert len(sp) == 1
        assert not is_zero(sp[0])
        rec = end.record
        assert (rec.status, rec.fallback, rec.horizon) == ("lbsc", False, 0)
        assert math.isnan(rec.t_p_ms)
        np.testing.assert_allclose(rec.u, _hx_of_record(cfg, rec), atol=1e-12)
        assert np.max(np.abs(rec.u)) <= 1.0
    assert guided == 25
    m = b.loop.metrics
    assert (m.busy_ticks, m.failed_solves, m.late_solves) == (0, 0, 0)
    assert b.loop.summary_extra()["law"] == "lbsc"
    nmpc = Bench()
    nmpc.engage()
    _msgs, end, job = nmpc.step()
    assert job is not None  # the default law solves on the worker
    assert end.record is not None
    assert end.record.status != "lbsc"
    assert nmpc.loop.summary_extra()["law"] == "nmpc"


def test_law_lbsc_keeps_every_failsafe() -> None:
    """Under controller.law = "lbsc" stale state still gives zero velocity then silence, and a
    pilot takeover during the tick still sends nothing and ends the flight."""
    b = Bench(config(controller={"law": "lbsc"}))
    b.engage()
    for _ in range(5):
        msgs, end, _job = b.step()
        assert end.record is not None
        assert end.record.status == "lbsc"
    seen = []
    for _ in range(20):  # 2 s without telemetry
        msgs, end, _job = b.step(telemetry=False)
        seen += setpoints(msgs)
    assert not any(is_zero(sp) for sp in seen[:3])  # fresh for 0.3 s: h(x) ...
    assert len(seen) >= 8
    assert all(is_zero(sp) for sp in seen[3:])      # ... then zero velocity for hold_s
    assert str(b.loop.companion.phase) == "lost"          # ... then silence
    t = Bench(config(controller={"law": "lbsc"}))
    t.engage()
    t.step()

    def pilot() -> None:
        t.mode = PX4_POSCTL
        t.heartbeat()

    msgs, end, _job = t.step(before_finish=pilot)
    assert setpoints(msgs) == []
    assert end.record is not None
    assert np.all(np.isnan(end.record.u))
    for _ in range(5):
        msgs, _end, _job = t.step()
        assert [m for m in msgs if m.get_type() != "STATUSTEXT"] == []  # the takeover's text only
    assert "pilot takeover" in t.loop.companion.reason


class _StateLostFor:
    """The real sat h(x) law, handed a non-finite state on ticks ``a <= t < b`` (s of reference
    time): what :class:`Guidance` does with a state it cannot use (zero velocity, flagged)."""

    def __init__(self, cfg: Config, a: float, b: float) -> None:
        self.g = Guidance(cfg, controller="lbsc")
        self.reference = self.g.reference
        self.window = (a, b)

    def step(self, x: Any, t_s: float, previous: Any = None, *, horizon: int | None = None,
             u_prev: Any = None, params: Any = None) -> StepResult:
        return self.g.step(x, t_s, previous, horizon=horizon, u_prev=u_prev, params=params)

    def fallback(self, x: Any, t_s: float, *, status: str = "lbsc",
                 reason: str = "", horizon: int = 0, params: Any = None) -> StepResult:
        if self.window[0] <= t_s < self.window[1]:
            x = np.full(8, np.nan)
        return self.g.fallback(x, t_s, status=status, reason=reason, horizon=horizon, params=params)


def test_law_lbsc_says_lbsc_and_what_flies_when_its_command_is_replaced(caplog: pytest.LogCaptureFixture
                                                                        ) -> None:
    """Under controller.law = "lbsc" a tick whose h(x) cannot be computed (a non-finite state)
    flies zero velocity and the warning says so and names the LBSC, not an "NMPC fallback to
    h(x)"; the end of the episode is logged as the law flying again.  Under the NMPC the same
    invalid-state result says "NMPC fallback to zero velocity"."""
    cfg = config(controller={"law": "lbsc"})
    b = Bench(cfg, fallback_controller=_StateLostFor(cfg, 0.25, 0.55))
    b.engage()
    caplog.set_level("WARNING", logger="mavguide.link.loop")
    recs = []
    for _ in range(10):
        msgs, end, _job = b.step()
        assert end.record is not None
        assert end.record.action == "guide"
        recs.append((end.record, setpoints(msgs)))
    bad = [(r, sp) for r, sp in recs if 0.25 <= r.t_ref_s < 0.55]
    assert len(bad) == 3
    assert all(r.fallback and r.status == "invalid_state" and is_zero(sp[0]) for r, sp in bad)
    assert all(not r.fallback and r.status == "lbsc" for r, _sp in recs if not 0.25 <= r.t_ref_s < 0.55)
    text = "\n".join(m.getMessage() for m in caplog.records)
    assert "LBSC command replaced by zero velocity at t = 0.3" in text
    assert "non-finite state" in text
    assert "LBSC law flies again at t = 0.6" in text
    assert "after 3 fallback tick(s)" in text
    assert "NMPC" not in text
    caplog.clear()
    n = Bench()
    n.engage()
    n.step()
    _msgs, end, _job = n.step(result=n.worker.step(np.full(8, np.nan), 0.1))
    assert end.record is not None
    assert end.record.fallback
    assert np.all(end.record.u == 0.0)
    assert "NMPC fallback to zero velocity at t = " in "\n".join(m.getMessage() for m in caplog.records)


def test_identification_flight_flies_its_excitation_whatever_the_law() -> None:
    """mavguide identify hands the daemon its excitation as the worker's controller: a vehicle
    config with controller.law = "lbsc" must not make the loop fly h(x) instead."""
    from mavguide.app.identify import flight_config

    assert flight_config(config(controller={"law": "lbsc"})).controller.law == "nmpc"


# ---------------------------------------------------------------------- the logged tracking error


def _fly_the_reference_over_a_slow_downlink(cfg: Config, *, down_s: float, up_s: float,
                                            until_s: float = 104.0) -> tuple[list[Any], list[Any],
                                                                              list[tuple[float, float, Any]]]:
    """A vehicle that is exactly on the reference (from the engage on, S(0) before), 50 Hz
    telemetry stamped with its own clock (booted at loop time 90 s) that reaches the loop
    ``down_s`` later, the loop's TIMESYNC requests answered over an ``up_s`` uplink, 10 Hz ticks
    5 ms after a sample.  Returns the tick ends, the statuses and the samples sent
    (true loop time, vehicle ms, ENU position)."""
    import heapq

    g = Guidance(cfg, controller="lbsc")
    loop = GuidanceLoop(cfg, now_s=99.0)
    tx = MavlinkCodec(1, 1)
    rx = MavlinkCodec(1, 1)
    mode, base = PX4_POSCTL, DISARMED
    events: list[tuple[float, int, str, Any]] = []
    seq = iter(range(10**9))

    def at(t: float, kind: str, data: Any = None) -> None:
        heapq.heappush(events, (t, next(seq), kind, data))

    for k in range(int((until_s - 99.0) / 0.02)):
        at(99.0 + 0.02 * k, "sample")
    for k in range(int((until_s - 99.0) / 0.1)):
        at(99.005 + 0.1 * k, "tick")
        if k % 5 == 0:
            at(99.01 + 0.1 * k, "vehicle_heartbeat")
        if k % 10 == 0:
            at(99.02 + 0.1 * k, "loop_heartbeat")
    at(100.5, "offboard")
    ends, statuses, samples = [], [], []

    def position_enu(t: float) -> np.ndarray:
        te = loop.companion.engaged_at_s
        return g.reference.position(0.0 if te is None else max(0.0, t - te))

    def deliver(now: float, transmits: Any) -> None:  # what the loop sends, seen by the vehicle
        for data, _addr in transmits:
            for m in rx.feed(data):
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    at(now + up_s, "timesync_request", int(m.ts1))

    while events:
        t, _, kind, data = heapq.heappop(events)
        if kind == "sample":
            boot_ms = round((t - 90.0) * 1000.0)
            tv = 90.0 + boot_ms / 1000.0  # the instant the sample describes, on the loop clock
            p, v = position_enu(tv), (position_enu(tv + 1e-3) - position_enu(tv - 1e-3)) / 2e-3
            samples.append((tv, boot_ms, p))
            lpn = mavlink2.MAVLink_local_position_ned_message(boot_ms, p[1], p[0], -p[2], v[1], v[0], -v[2])
            att = mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0)
            at(t + down_s, "datagram", tx.encode(lpn) + tx.encode(att))
        elif kind == "datagram":
            deliver(t, loop.datagram_received(data, VEH_ADDR, t))
        elif kind == "vehicle_heartbeat":
            hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                    base, mode, mavlink2.MAV_STATE_ACTIVE, 3)
            at(t + down_s, "datagram", tx.encode(hb))
        elif kind == "timesync_request":  # the autopilot answers with its own time, ts1 echoed
            ans = mavlink2.MAVLink_timesync_message(round((t - 90.0) * 1e9), data)
            at(t + down_s, "datagram", tx.encode(ans))
        elif kind == "loop_heartbeat":
            deliver(t, loop.heartbeat(t))
        elif kind == "offboard":
            mode, base = PX4_OFFBOARD, ARMED
        elif kind == "tick":
            start = loop.tick(t)
            deliver(t, start.transmits)
            assert start.job is None  # law = "lbsc": no worker
            end = loop.finish_tick(t)
            deliver(t, end.transmits)
            ends.append(end)
            statuses.append(end.status)
    return ends, statuses, samples


@pytest.mark.parametrize("compensation", [{"filter": False, "predict": False},
                                          {"filter": True, "predict": True, "actuation_delay_s": 0.03}],
                         ids=["raw", "filter+predict"])
def test_logged_error_compares_the_sample_with_the_reference_at_its_time(
        compensation: dict[str, Any]) -> None:
    """A vehicle exactly on the reference at 0.6 m/s, its telemetry 45 ms old at every tick (50 Hz,
    40 ms downlink, a sample 5 ms before the tick): the logged x is the measured sample and x_ref
    the reference at the time the sample describes (its vehicle timestamp on the loop clock minus
    the TIMESYNC one-way latency), so the logged error and RMSE are ~0, not speed × age (27 mm with
    the reference at the tick, as logged before); ``t_ref_s`` stays the tick's, ``t_ref_s − t_x_s``
    is the telemetry's age, ``t_law_s`` the time the command was computed for (the prediction's,
    ahead of the tick, with the delay compensation on)."""
    from mavguide.app.recorder import summarize

    cfg = config(controller={"law": "lbsc"}, compensation=compensation,
                 reference={"origin": "absolute", "speed": 0.6, "duration_s": 20.0})
    ends, statuses, samples = _fly_the_reference_over_a_slow_downlink(cfg, down_s=0.04, up_s=0.04)
    recs = [e.record for e in ends if e.record is not None and e.record.action == "guide"]
    assert len(recs) >= 30
    engaged = recs[0].t_wall_s + 99.0  # the engage tick (t_ref = 0), on the loop clock
    assert recs[0].t_ref_s == 0.0
    errs, ages = [], []
    for rec in recs:
        tick = rec.t_wall_s + 99.0
        tv, _ms, p = max((s for s in samples if s[0] + 0.04 <= tick + 1e-9), key=lambda s: s[0])
        np.testing.assert_allclose(rec.x[0:3], p, atol=1e-6)  # the measured sample, float32 on the wire
        assert rec.t_ref_s == pytest.approx(tick - engaged, abs=1e-9)
        assert rec.t_x_s == pytest.approx(tv - engaged, abs=1e-6)  # the sample's own time
        ages.append(rec.t_ref_s - rec.t_x_s)
        if compensation["predict"]:  # the command was computed for the predicted state's time, ahead
            assert rec.t_law_s > rec.t_ref_s + 0.03
        else:
            assert rec.t_law_s == rec.t_ref_s
        if rec.t_x_s >= 0.0:  # (before the engage the vehicle hovered at S(0))
            errs.append(float(np.linalg.norm(rec.x[0:3] - rec.x_ref[0:3])))
    assert ages == pytest.approx([0.045] * len(ages), abs=1e-6)  # 40 ms downlink + 5 ms to the tick
    assert max(errs) < 1e-3, max(errs)  # was speed × age: 0.6 m/s × 45 ms
    st = [s for s in statuses if s is not None and s.action == "guide" and math.isfinite(s.pos_err_m)]
    assert max(s.pos_err_m for s in st[1:]) < 1e-3
    assert summarize(recs)["rmse_pos_m"] < 1e-3


@pytest.mark.parametrize("rate_hz", [10.0, 50.0, 100.0])
def test_the_solve_time_mean_has_one_time_constant_at_every_control_rate(rate_hz: float) -> None:
    """The delay compensation adds the running mean of the solve time to its lead (``t_law_s −
    t_ref_s``); after a step of the solve time from 0 to 2 ms that mean has moved 1 − 0.8³ of the
    way 0.3 s later at 10, 50 and 100 Hz alike (0.8 per tick made it 1 − 0.8¹⁵ at 50 Hz)."""
    dt = 1.0 / rate_hz
    b = Bench(config(controller={"dt_s": dt, "horizon": 3},
                     horizon={"adaptive": False, "n_min": 3, "n_max": 3},
                     compensation={"link_latency_s": 0.0}))
    b.engage()
    leads: list[tuple[float, float]] = []
    while not leads or leads[-1][0] < 0.5:
        b.telemetry()
        _msgs, end, _job = b.tick(t_p_s=0.002)
        b.t += dt
        rec = end.record
        if rec is not None and rec.action == "guide" and not rec.fallback:
            leads.append((rec.t_ref_s, rec.t_law_s - rec.t_ref_s))
    t0, lead0 = leads[0]
    moved = {round(t - t0, 6): (lead - lead0) / 0.002 for t, lead in leads}
    assert moved[0.3] == pytest.approx(1.0 - 0.8**3, abs=1e-6), moved
    assert moved[0.1] == pytest.approx(0.2, abs=1e-6)


# ------------------------------------------- a "do not command" condition arriving during the solve


def _lpn(b: Bench, pos_ned: tuple[float, float, float]) -> None:
    """One LOCAL_POSITION_NED at ``pos_ned`` (m NED, at rest), 10 ms after the last sample."""
    b.boot_ms += 10
    b.send(mavlink2.MAVLink_local_position_ned_message(b.boot_ms, *pos_ned, 0.0, 0.0, 0.0))


def _glitch(b: Bench) -> None:
    """The position estimate jumps 2 m north without a reset flag (position_jump_m 0.5)."""
    n, e, d = b.pos_ned
    _lpn(b, (n + 2.0, e, d))


def _flagged_reset(b: Bench) -> None:
    """PX4 ODOMETRY.reset_counter moves and the position jumps 2 m north with it (a flagged
    reset: re-anchored, the path follows)."""
    nan21 = [float("nan")] * 21
    b.send(mavlink2.MAVLink_odometry_message(int(b.t * 1e6), 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                             nan21, nan21, 1, 0, 100))
    n, e, d = b.pos_ned
    _lpn(b, (n + 2.0, e, d))


def _bad_flags(b: Bench) -> None:
    """ESTIMATOR_STATUS without the relative horizontal position (PX4's estimate lost it)."""
    flags = mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ | mavlink2.ESTIMATOR_VELOCITY_VERT
    b.send(mavlink2.MAVLink_estimator_status_message(int(b.t * 1e6), flags, 0, 0, 0, 0, 0, 0, 0, 0))


def _heading_reset(b: Bench) -> None:
    """ATTITUDE's heading steps 30 deg with a zero yawspeed (an EKF heading reset)."""
    b.boot_ms += 10
    b.send(mavlink2.MAVLink_attitude_message(b.boot_ms, 0.0, 0.0, 0.3 + math.radians(30.0), 0.0, 0.0, 0.0))


@pytest.mark.parametrize("event", [_glitch, _flagged_reset, _bad_flags, _heading_reset],
                         ids=["glitch", "flagged_reset", "bad_flags", "heading_reset"])
def test_estimate_event_during_the_solve_holds_that_tick(event: Any) -> None:
    """The vehicle's estimate jumps (a glitch, or a flagged reset), flags itself bad or resets its
    heading after a guided tick's solve started and before its command goes out: the command was
    computed from the estimate before, so that tick sends zero velocity instead of it (and records
    a hold), as every later tick does until the estimate is usable again.  Without the check at the
    tick's end the solve's non-zero command goes out after the event."""
    b = Bench()
    b.engage()
    for _ in range(10):
        _status(b)
        msgs, end, job = b.step()
        assert job is not None
        assert end.record is not None
        assert end.record.action == "guide"
        assert not is_zero(setpoints(msgs)[0])  # a circle from off the path: moving
    _status(b)
    msgs, end, job = b.step(before_finish=lambda: event(b))
    assert job is not None  # the tick started guided: its solve ran
    assert [is_zero(sp) for sp in setpoints(msgs)] == [True]
    assert end.record is not None
    assert end.record.action == "hold"
    assert b.loop.metrics.held_after_solve == 1
    assert b.loop.summary_extra()["link"]["held_after_solve"] == 1


def test_state_gone_stale_during_the_solve_holds_that_tick() -> None:
    """The last telemetry is 0.3 s old (state_timeout_s) when a tick starts: fresh, it solves; by
    the time its command is ready the state is older than state_timeout_s, which is never used:
    that tick sends zero velocity, not the command."""
    b = Bench()
    b.engage()
    for _ in range(10):
        b.step()
    t_last = b.t - DT
    b.step(telemetry=False)
    b.step(telemetry=False)
    assert b.t - t_last == pytest.approx(0.3)
    msgs, end, job = b.step(telemetry=False)
    assert job is not None  # 0.3 s old at the tick: still fresh, solved
    assert b.loop.wait_s > 0.0
    assert [is_zero(sp) for sp in setpoints(msgs)] == [True]  # ... but not sent once older
    assert end.record is not None
    assert end.record.action == "hold"


def _reboot(b: Bench) -> None:
    """The autopilot rebooted: time_boot_ms restarts on 3 samples in a row with a heartbeat."""
    b.boot_ms = 200
    b.telemetry()
    b.heartbeat()
    b.telemetry()
    b.telemetry()


def _failsafe_text(b: Bench) -> None:
    b.send(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_CRITICAL, b"Failsafe activated"))


def _critical(b: Bench) -> None:
    b.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                              b.base, b.mode, mavlink2.MAV_STATE_CRITICAL, 3))


def _takeover(b: Bench) -> None:
    b.mode = PX4_POSCTL
    b.heartbeat()


@pytest.mark.parametrize("event", [_reboot, _failsafe_text, _critical, _takeover],
                         ids=["reboot", "failsafe_statustext", "heartbeat_critical", "takeover"])
def test_end_of_commanding_during_the_solve_sends_nothing(event: Any) -> None:
    """A reboot, a failsafe of the vehicle's own or the pilot's takeover seen after a guided tick's
    solve started: commanding ends (the next tick's phase says which), so that tick sends nothing,
    neither its command nor a hold (a setpoint would pull PX4 back into OFFBOARD out of its failsafe)."""
    b = Bench()
    b.engage()
    for _ in range(10):
        b.step()
    msgs, _end, job = b.step(before_finish=lambda: event(b))
    assert job is not None
    assert setpoints(msgs) == []
    msgs, _end, job = b.step()
    assert job is None
    assert setpoints(msgs) == []
    assert str(b.loop.companion.phase) in ("reboot", "failsafe", "takeover")
