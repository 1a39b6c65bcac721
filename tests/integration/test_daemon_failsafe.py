"""Failsafes of the daemon against the real simulator over loopback UDP.

A slow and a failing solver in the daemon's worker thread, one flight (h(x) flies and the log says
so; Algorithm 1 shrinks N and grows it back), SIGINT/SIGTERM (zero-velocity setpoint, clean exit),
fuzzed frames over a real socket.
A telemetry blackout with bad input (zero velocity, then silence that lasts when telemetry
returns; malformed datagrams, wrong ids, NaN, time going backwards: ignored and counted) and a
pilot takeover (commanding stops, no fight) fly on the virtual clock, PX4 and ArduCopter:
tests/unit/test_flight_third_parties.py, tests/unit/test_flight_decisions.py.
The timing of each rule is unit-tested on a virtual clock (tests/unit/test_loop.py); what the
real-time runs measure (gaps, delays, heartbeat periods, exit time) goes to measured.json.
"""

from __future__ import annotations

import json
import math
import random
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
from daemon_helpers import Flight, algorithm1_pairs, faulty_daemon, flight, is_zero, merged

from mavguide.config import from_dict
from mavguide.control.horizon import HorizonPolicy
from mavguide.link.codec import frame_v2, mavlink2


def _guided_rows(fl: Flight) -> list[dict[str, str]]:
    return [r for r in fl.daemon.csv_rows() if r["action"] == "guide"]


def _wait_ref_time(fl: Flight, engaged_at: float, t_ref_s: float) -> None:
    time.sleep(max(0.0, engaged_at + t_ref_s - time.monotonic()))


#: the slow solves' window and the failing solves' window (reference time, s), one flight for both
SLOW_S = (3.0, 5.0)
FAIL_S = (7.0, 9.0)


def test_slow_solves_shrink_the_horizon_failing_solves_fly_fallback_and_sigterm_stops(tmp_path: Path) -> None:
    """The worker's solves take 0.15 s (> δ) in [3, 5) s of reference time and fail in [7, 9): the
    slow ones force N − ΔN down to n_min and h(x) flies their late ticks, Algorithm 1 grows N back
    after them; every failing tick flies h(x) and the stream goes on; SIGTERM then stops the daemon
    promptly with a zero-velocity setpoint.  (Two flights of the same faulty daemon before, 18.5 +
    17.2 s: one window each; SIGINT in flight ends the fuzzed flight below.)"""
    over = {"horizon": {"n_min": 3, "n_max": 15, "delta_n": 2}, "reference": {"duration_s": 30.0}}
    program = faulty_daemon("--fault", "delay", "--delay", "0.15", "--window", *map(str, SLOW_S),
                            "--fault", "fail", "--window", *map(str, FAIL_S))
    with flight(tmp_path, over, program=program) as fl:
        t_eng = fl.engaged()
        _wait_ref_time(fl, t_eng, FAIL_S[1] + 2.0)
        rc = fl.daemon.stop(signal.SIGTERM)
        assert rc == 0
        exit_s = fl.daemon.exited_at - fl.daemon.signalled_at
        t_sig = fl.daemon.signalled_at
        time.sleep(0.2)
    rows = _guided_rows(fl)
    sps = fl.setpoints()

    def horizons(a: float, b: float) -> list[int]:
        return [int(r["horizon"]) for r in rows if a <= float(r["t_ref_s"]) < b]

    def stream(window: tuple[float, float]) -> np.ndarray:
        return np.array([s.t for s in sps if t_eng + window[0] <= s.t <= t_eng + window[1]])

    ts_slow, ts_fail = stream(SLOW_S), stream(FAIL_S)
    periods = np.diff([h.t for h in fl.relay.messages("HEARTBEAT", up=False)])
    outside = [r for r in rows if not FAIL_S[0] - 0.05 <= float(r["t_ref_s"]) <= FAIL_S[1] + 0.05]
    (tmp_path / "measured.json").write_text(json.dumps({
        "horizon_before_max": max(horizons(2.0, 3.0)), "horizon_slow_min": min(horizons(3.0, 5.5)),
        "horizon_after_max": max(horizons(6.0, 7.0)), "grew_back": max(horizons(6.0, 7.0)) > 3,
        "slow_window_setpoint_gap_s_max": float(np.diff(ts_slow).max()),
        "heartbeat_period_s_min": float(periods.min()), "heartbeat_period_s_max": float(periods.max()),
        "sigterm_exit_s": exit_s, "fallback_window_setpoint_gap_s_max": float(np.diff(ts_fail).max()),
        "fallbacks_outside_the_window": sum(r["fallback"] == "1" for r in outside)}))
    err = fl.daemon.stderr()
    # --- the slow solves: the injected 0.15 s > δ solves force N − ΔN down to n_min; afterwards
    # every N is Algorithm 1's answer to the solve before it, so a solve under ω·budget grows it
    # again (how far: the machine)
    slow = [r for r in rows if SLOW_S[0] + 0.05 <= float(r["t_ref_s"]) <= SLOW_S[1] - 0.05]
    assert min(horizons(3.0, 5.5)) == 3
    cfg = from_dict(merged(fl.config, {}))
    # (the failing window's ticks are no pairs: algorithm1_pairs takes on-time solves only)
    after = algorithm1_pairs([r for r in rows if float(r["t_ref_s"]) >= SLOW_S[1] + 0.2], cfg)
    assert len(after) >= 10, f"only {len(after)} consecutive on-time NMPC ticks after the slow window"
    policy = HorizonPolicy.from_config(cfg.horizon, cfg.controller.dt_s)
    assert all(n1 == policy.next_n(n0, t_p) for n0, t_p, n1 in after), after
    assert sum(r["fallback"] == "1" for r in slow) >= len(slow) // 2  # late solves: h(x) flew
    assert "overran" in err
    assert "NMPC solves again" in err
    assert len(ts_slow) >= 10  # the setpoint stream went on during the slow solves
    assert fl.daemon.summary()["link"]["late_solves"] >= 5
    # --- the failing solves: every tick of the window flies h(x): the injected failure, or (a
    # starved machine) a late worker whose tick the deadline gave to h(x) as well; the failure is
    # the cause in most
    inside = [r for r in rows if FAIL_S[0] + 0.05 <= float(r["t_ref_s"]) <= FAIL_S[1] - 0.05]
    assert len(inside) >= 15
    assert all(r["fallback"] == "1" for r in inside)
    assert {r["status"] for r in inside} <= {"injected_failure", "fallback"}
    assert sum(r["status"] == "injected_failure" for r in inside) >= len(inside) // 2
    # outside the window nothing failed: a tick there flies h(x) only when its solve was late or the
    # worker still busy (the slow window's, or a loaded machine's timing), never a failure
    assert not [r for r in outside if r["status"] == "injected_failure"]
    late = ("overran", "still busy", "being built")
    assert all(any(w in r["reason"] for w in late) for r in outside if r["fallback"] == "1"), \
        {r["reason"] for r in outside if r["fallback"] == "1"}
    assert len(outside) >= 40
    u = np.array([[float(r[k]) for k in ("u_x", "u_y", "u_z", "u_psi")] for r in inside])
    assert np.all(np.isfinite(u))
    assert np.max(np.abs(u)) <= 1.0 + 1e-9
    assert np.max(np.abs(u)) > 0.05  # h(x) is really flying, not a zero hold
    assert "NMPC fallback to h(x)" in err
    assert "fault injection" in err
    assert f"NMPC solves again at t = {FAIL_S[1]:.0f}." in err
    assert len(ts_fail) >= 10  # the stream went on while h(x) flew
    # --- SIGTERM: promptly, a zero-velocity setpoint, then nothing
    assert exit_s <= 5.0, f"exit took {exit_s:.2f} s"  # smoke: it exits, promptly (timing in measured.json)
    final = [s for s in sps if s.t >= t_sig]
    assert len(final) >= 1
    assert is_zero(final[-1].msg)
    assert fl.daemon.summary()["exit_reason"] == "signal"
    png = fl.daemon.log_dir / "flight.png"  # rendered by a detached child after a signal
    deadline = time.monotonic() + 15.0
    while not png.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert png.exists()


VEHICLE_STREAMS = {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY", "ESTIMATOR_STATUS",
                   "EKF_STATUS_REPORT"}


def _frame(rng: random.Random, msg_id: int, cls: Any, sysid: int, compid: int, seq: int) -> bytes:
    """A CRC-valid MAVLink 2 frame of ``msg_id`` with a random payload of any length up to the
    message's full one."""
    n = rng.randint(1, cls.unpacker.size)
    return frame_v2(msg_id, rng.randbytes(n), system_id=sysid, component_id=compid, seq=seq)


def test_fuzzed_frames_over_udp_during_a_flight(tmp_path: Path) -> None:
    """The UDP version of tests/unit/test_loop_fuzz.py (10⁵ frames there): 6000 CRC-valid random
    frames of every message id, truncated and bit-flipped ones, from the vehicle's address and
    from a third one, during a guided flight.  The daemon never crashes, keeps streaming, every
    command is finite and in the box; the largest setpoint gap is recorded.  Then Ctrl-C in flight
    (issue 17 item 7, the flying phase of test_daemon_interrupt.py): the daemon exits (code 0)
    promptly, its final setpoint, sent at the stop, is zero velocity."""
    rng = random.Random(3)
    classes = sorted(mavlink2.mavlink_map.items())
    with flight(tmp_path, {"reference": {"duration_s": 30.0}}) as fl:
        t_eng = fl.engaged()
        time.sleep(2.0)
        t0 = time.monotonic()
        for k in range(6000):
            msg_id, cls = classes[k % len(classes)]
            own = cls.msgname not in VEHICLE_STREAMS and rng.random() < 0.5
            data = _frame(rng, msg_id, cls, 1 if own else 77, 1 if own else 190, rng.randrange(256))
            if rng.random() < 0.2:
                data = data[: rng.randrange(1, len(data))]
            (fl.relay.inject if rng.random() < 0.7 else fl.relay.inject_elsewhere)(data)
            if k % 200 == 199:
                time.sleep(0.05)
        t1 = time.monotonic()
        time.sleep(1.0)
        assert fl.daemon.proc.poll() is None, fl.daemon.stderr()
        assert fl.daemon.stop(signal.SIGINT, timeout_s=20.0) == 0
        exit_s = fl.daemon.exited_at - fl.daemon.signalled_at
        t_sig = fl.daemon.signalled_at
        time.sleep(0.3)
    assert exit_s <= 5.0, f"exit took {exit_s:.2f} s"  # the target is 1 s: measured.json has it
    final = fl.setpoints()[-1]
    assert final.t >= t_sig - 0.2  # the final setpoint went out at the stop ...
    assert is_zero(final.msg)      # ... and is zero velocity
    sps = [s for s in fl.setpoints() if s.t > t_eng + 1.0]
    v = np.array([[s.msg.vx, s.msg.vy, s.msg.vz, s.msg.yaw_rate] for s in sps])
    assert np.all(np.isfinite(v))
    assert np.max(np.abs(v)) <= 1.0 + 1e-9
    during = np.array([s.t for s in sps if t0 <= s.t <= t1 + 0.5])
    (tmp_path / "measured.json").write_text(json.dumps({
        "fuzz_s": t1 - t0, "setpoint_gap_s_max_during_fuzz": float(np.diff(during).max()),
        "setpoints_during_fuzz": len(during), "sigint_exit_s": exit_s}))
    # it kept guiding and streaming: from the engage to the signal every tick guided (the fuzz
    # never made the state stale or untrusted) and sent its setpoint (the exit's zero besides)
    rows = fl.daemon.csv_rows()
    first = next(i for i, r in enumerate(rows) if r["action"] == "guide")
    assert {r["action"] for r in rows[first:]} == {"guide"}
    commanded = sum(all(math.isfinite(float(r[k])) for k in ("u_x", "u_y", "u_z", "u_psi")) for r in rows)
    assert len(fl.setpoints()) - commanded in (0, 1)
    assert len(during) >= 1
    summary = fl.daemon.summary()
    assert summary["final_phase"] == "stopped"
    assert summary["exit_reason"] == "signal"
    assert "pilot takeover" not in fl.daemon.stderr()
    assert summary["codec"]["bad"] > 500
