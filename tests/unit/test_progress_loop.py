"""Progress timing in the daemon's loop (mavguide.link.loop.GuidanceLoop) on a virtual clock.

The loop keeps the reference time τ (:class:`~mavguide.control.progress.ProgressClock`): each
guided tick advances it at the rate the flown command was computed for, a tick that does not
guide stops it, the trajectory ends when τ reaches the path's end or at the time limit.  The
vehicle is the bench of ``test_loop`` (real MAVLink frames, the worker run by hand): a vehicle
that never moves, and one that is always exactly on the reference the loop flies.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
from test_loop import DT, RAW, Bench, config

from mavguide.app.recorder import CSV_HEADER, FlightRecorder, read_csv
from mavguide.control.reference import build_reference
from mavguide.link.codec import mavlink2

# the circle of test_loop's config, but starting at the engage point (S(0) = engage_point_m)
PROGRESS = {"timing": "progress", "duration_s": 4.0, "center_m": [-1.0, 0.0, 0.0]}


class Still(Bench):
    """The bench's vehicle (it never moves), its clock in step with the loop's (one sample a tick)."""

    def telemetry(self) -> None:
        self.boot_ms += 80  # + the bench's 20: 100 ms a tick
        super().telemetry()


class Follower(Bench):
    """A vehicle exactly on the reference the loop flies at the time of each sample: its position
    and velocity are S(θ(τ)) and its rate-scaled velocity (ENU, at the loop's τ), its yaw the
    path's heading."""

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self.ref = build_reference(cfg.reference)

    def telemetry(self) -> None:
        loop = self.loop
        tau = loop.reference_time_s(self.t)
        engaged = loop.companion.engaged_at_s
        if engaged is None or not math.isfinite(tau):  # before the engage: at rest at S(0)
            xr, _ = self.ref.at_rate(0.0, 0.0)
            p = np.array([self.pos_ned[1], self.pos_ned[0], -self.pos_ned[2]])
        else:
            xr, _ = self.ref.at_rate(tau, loop.progress.rate_at(self.t - engaged))
            # path frame -> the vehicle's local frame: the engage point (origin = "engage")
            p = xr[0:3] + loop.companion.path_origin_m
        ve = np.array([math.cos(xr[3]) * xr[4], math.sin(xr[3]) * xr[4], xr[6]])
        self.boot_ms += 100
        self.send(mavlink2.MAVLink_local_position_ned_message(self.boot_ms, p[1], p[0], -p[2],
                                                              ve[1], ve[0], -ve[2]))
        yaw_ned = math.remainder(math.pi / 2 - xr[3], 2 * math.pi)
        self.send(mavlink2.MAVLink_attitude_message(self.boot_ms, 0.0, 0.0, yaw_ned, 0.0, 0.0, -xr[7]))


def _fly(b: Bench, ticks: int) -> list[Any]:
    b.engage()
    records = []
    for _ in range(ticks):
        _msgs, end, _job = b.step()
        if end.record is not None:
            records.append(end.record)
    return records


def test_a_vehicle_that_does_not_move_holds_the_progress_reference_back_and_the_clock_runs_away() -> None:
    out = {}
    for timing in ("clock", "progress"):
        # the measured state (no delay compensation): with the daemon's default prediction the
        # still vehicle is predicted to move under its commands and progress creeps on (0.6 s of
        # reference time in 4 s; an open question for the progress timing, not this test's)
        b = Still(config(reference={"timing": timing, "duration_s": 10.0}, compensation=RAW))
        recs = [r for r in _fly(b, 40) if r.action == "guide"]
        assert len(recs) > 30
        out[timing] = recs
    clock, prog = out["clock"], out["progress"]
    v_t = 0.3
    # the clock's θ runs at v_t whatever the vehicle does; progress starts at rest and stays there
    assert clock[-1].theta == pytest.approx(v_t * clock[-1].t_ref_s)
    assert clock[-1].t_ref_s > 3.0
    # progress: the reference runs ahead by the lag deadband plus the reward's stretch of the
    # barrier (θ ≈ 0.26 m along the circle), then waits
    assert prog[-1].t_ref_s < 1.2
    assert all(r.v_theta < 0.01 for r in prog[-10:])
    assert all(r.v_theta == pytest.approx(v_t) for r in clock)
    assert all(r.v_theta <= v_t + 1e-9 for r in prog)
    # the vehicle hovers 1.5 m below S(0): the clock's reference leaves it behind along the path
    def horizontal(r: Any) -> float:
        return float(np.hypot(*(r.x[0:2] - r.x_ref[0:2])))

    assert horizontal(clock[-1]) > 0.8
    assert max(horizontal(r) for r in prog) < 0.35
    # θ never goes back, every row says where it is
    th = [r.theta for r in prog]
    assert all(b2 >= a - 1e-12 for a, b2 in itertools.pairwise(th))
    assert all(math.isfinite(r.contouring_m) for r in prog)


def test_progress_reaches_the_path_end_with_a_vehicle_on_the_reference_then_holds() -> None:
    b = Follower(config(reference=PROGRESS))
    recs = _fly(b, 90)
    guided = [r for r in recs if r.action == "guide"]
    assert str(b.loop.companion.phase) == "finished"
    assert guided[-1].t_ref_s == pytest.approx(4.0, abs=0.1)  # τ at the path's end ...
    t_engage = guided[0].t_wall_s
    assert guided[-1].t_wall_s - t_engage < 6.0  # ... soon after 4 s: only the start ramp is lost
    assert max(r.contouring_m for r in guided) < 0.05
    assert max(abs(r.lag_m) for r in guided) < 0.05
    after = [r for r in recs if r.t_wall_s > guided[-1].t_wall_s]
    assert after
    assert all(r.action == "hold" for r in after)
    assert all(r.t_ref_s == pytest.approx(4.0) for r in after)  # the end of the path ends θ


def test_a_vehicle_that_never_gets_there_ends_at_the_time_limit(caplog: pytest.LogCaptureFixture) -> None:
    b = Still(config(reference={**PROGRESS, "time_limit_s": 2.0}))
    with caplog.at_level("INFO"):
        recs = _fly(b, 40)
    guided = [r for r in recs if r.action == "guide"]
    assert str(b.loop.companion.phase) == "finished"
    assert guided[-1].t_wall_s - guided[0].t_wall_s == pytest.approx(2.0 - DT, abs=DT + 1e-9)
    assert guided[-1].t_ref_s < 1.0
    assert any("time limit (2 s) before the path's end" in m for m in caplog.messages)


def test_guidance_csv_appends_the_progress_columns_and_reads_them_back(tmp_path: Any) -> None:
    assert CSV_HEADER[-6:-1] == ["theta", "v_theta", "contouring_m", "lag_m", "cert_v1"]
    cfg = config(reference=PROGRESS)
    b = Follower(cfg)
    rec = FlightRecorder(tmp_path, reference=cfg.reference)
    sent = list(_fly(b, 60))
    for r in sent:
        rec.tick(r)
    summary = rec.close(b.loop.summary_extra(), plot="inline")
    back = read_csv(tmp_path / "guidance.csv")
    assert len(back) == len(sent)
    for a, r in zip(back, sent, strict=True):
        for k in ("theta", "v_theta", "contouring_m", "lag_m"):
            va, vr = getattr(a, k), getattr(r, k)
            assert (math.isnan(va) and math.isnan(vr)) or va == pytest.approx(vr, rel=1e-5, abs=1e-9)
    run = summary["runs"][0]
    assert run["path_complete_s"] is not None
    assert run["path_complete_s"] < 6.0
    assert run["rmse_contouring_m"] < 0.05
    assert summary["timing"] == "progress"
    assert summary["reference_speed"] == pytest.approx(0.3)
    assert (tmp_path / "flight.png").stat().st_size > 10_000


def test_the_delay_compensation_moves_tau_by_its_lead_at_the_rate_in_force() -> None:
    """With the filter and the prediction on, the command is computed for the state predicted a
    lead ahead and the reference time moves by the same lead: under the clock by the lead itself,
    under progress by the lead times the rate in force at the tick (the previous tick's)."""
    comp = {"filter": True, "predict": True, "actuation_delay_s": 0.05}
    c = Still(config(reference={"duration_s": 10.0}, compensation=comp))
    clock = [r for r in _fly(c, 30) if r.action == "guide"]
    leads = [r.t_law_s - r.t_ref_s for r in clock[5:]]
    assert min(leads) > 0.05  # at least the actuation delay
    v_t = 0.3
    for vehicle in (Still(config(reference={"timing": "progress", "duration_s": 10.0}, compensation=comp)),
                    Follower(config(reference={**PROGRESS, "duration_s": 8.0}, compensation=comp))):
        prog = [r for r in _fly(vehicle, 60) if r.action == "guide"]
        checked = 0
        for before, r in itertools.pairwise(prog[5:]):
            rate = before.v_theta / v_t  # in force at r's tick
            moved = r.t_law_s - r.t_ref_s
            if rate == 0.0:
                assert moved == pytest.approx(0.0, abs=1e-12)
            elif rate > 0.05:
                assert 0.8 * min(leads) <= moved / rate <= 1.2 * max(leads)
                checked += 1
        assert checked > 10
