"""The daemon's decisions against the simulator's realism, on the virtual clock (issue "one loop").

Moved here from the real-time integration tests (tests/integration/test_daemon_realism.py,
test_daemon_failsafe.py, test_daemon_bursty.py): each scripts a behaviour in the simulator
([sim] keys, modelled on PX4/ArduPilot, sources in sim/) and checks the daemon's answer, but the
answer is a decision of
:class:`~mavguide.link.loop.GuidanceLoop`, not a property of the UDP peer, so it flies through
:class:`mavguide_sim.flight.VirtualFlight` (the same loop and the same simulation exchanging
MAVLink bytes over the [sim] link model) in a fraction of the time and with exact timing, and
the ArduCopter flavour of each comes for a few seconds more.  The real-UDP smoke of each area
stays in tests/integration.  What the daemon sent and received is read from the flight's tlog.
"""

from __future__ import annotations

import itertools
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_pair import flight_config as _cfg
from sim_pair import fly as _fly
from sim_pair import is_zero as _zero
from sim_pair import max_speed
from sim_pair import of as _of

from mavguide.config import solve_timing
from mavguide.link.codec import mavlink2
from mavguide_sim.flight import FlightResult

PX4_POSCTL = 3 << 16
ARDU_LOITER = 5


def _speed(res: FlightResult, t0: float, t1: float) -> float:
    """Largest true horizontal speed (m/s) in [t0, t1] of simulator time, over 0.1 s."""
    return max_speed(res.truth, t0, t1)


def test_estimator_reset_reanchors_and_a_glitch_holds(tmp_path: Path,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """A flagged reset of (3, −2) m at 9 s and an unflagged glitch of 2 m at 15 s (1.5 s).
    Without the re-anchoring the reset would fly the vehicle 3.6 m at u_max; without the glitch
    hold it would fly 2 m toward the wrong estimate and back.  ``service.hold_s`` = 2 s covers the
    glitch: with the integration flight's 1 s the daemon, by its rules, ends the hold in silence
    before the estimate is back (on the virtual clock every time; the real-time flight passed on
    its timing)."""
    over: dict[str, Any] = {
        "reference": {"duration_s": 40.0}, "service": {"hold_s": 2.0},
        "sim": {"estimator_events": [[9.0, "reset", 3.0, -2.0, 0.0], [15.0, "glitch", 2.0, 0.0, 0.0]],
                "glitch_duration_s": 1.5},
    }
    caplog.set_level(logging.INFO, logger="mavguide")
    res, seen = _fly(tmp_path, over, max_time_s=20.5)  # 2 s past the glitch hold's end (~17 s)
    c = res.summary["companion"]
    assert c["estimator_resets"] == 1
    assert "estimator reset" in caplog.text
    assert "path and obstacles re-anchored" in caplog.text
    assert c["glitches"] >= 1
    assert "position estimate back after the glitch" in caplog.text
    assert any(r.action == "guide" and r.t_wall_s < 9.0 for r in res.records)  # guiding before the reset
    rows = [r for r in res.records if r.action == "guide" and r.t_ref_s > 5.0]
    assert rows
    # the glitch's hold: zero velocity while the reference runs on; guidance resumes behind it
    t_hold = min(r.t_wall_s for r in res.records if r.action == "hold" and r.t_wall_s > 15.0 - 0.2)
    t_resume = min(r.t_wall_s for r in rows if r.t_wall_s > t_hold)

    def err_m(t0: float, t1: float) -> float:
        return max(float(np.linalg.norm(r.x[0:3] - r.x_ref[0:3])) for r in rows if t0 <= r.t_wall_s < t1)

    # the vehicle kept flying the path at its speed (0.3 m/s): not toward the reset's offset
    assert _speed(res, 9.0, 12.0) < 0.6
    assert _speed(res, 15.0, 16.4) < 0.45
    # converged before the reset (1.5 m climb), and stayed on the path through it up to the glitch
    assert err_m(0.0, t_hold) < 0.5
    # and back on it within 2 s of the glitch hold's end.  (The catch-up's own peak is the
    # reference's lead over the hold: 0.42 m on the plain first-order vehicle, 0.51 m with PX4's
    # velocity integral, which also creeps the vehicle back while it unwinds the gain error it held
    # off: sim/px4.py VelocityIntegrator.)
    assert err_m(t_resume + 2.0, math.inf) < 0.05
    sps = _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert any(not _zero(s.msg) for s in sps if s.t > 17.0)  # guidance went on after both


YAW_RESET_S, YAW_RESET_DEG = 12.0, 35.0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_heading_reset_holds_then_resumes_from_the_new_heading(tmp_path: Path, autopilot: str,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    """The vehicle's EKF re-aligns its heading by 35° at 12 s while the daemon guides (the
    simulator's ``sim.yaw_resets``: PX4 counts it in ODOMETRY.reset_counter, ArduPilot does not).
    The daemon sees an ATTITUDE step its yawspeed does not explain: from that sample on no guided
    setpoint until the heading has been consistent for ``service.yaw_reset_hold_s`` (zero velocity
    meanwhile), then it guides again from the new heading (its filter restarted on it: every guided
    state after the reset within 5° of the truth, which the new heading is), to the path's end."""
    over: dict[str, Any] = {
        "reference": {"duration_s": 20.0},
        "compensation": {"filter": True, "predict": True},
        "sim": {"yaw_resets": [[YAW_RESET_S, YAW_RESET_DEG]]},
    }
    caplog.set_level(logging.INFO, logger="mavguide")
    res, seen = _fly(tmp_path, over, autopilot, max_time_s=18.0)
    hold_s = _cfg(over, autopilot).service.yaw_reset_hold_s
    assert res.summary["companion"]["heading_resets"] == 1
    assert "heading estimate jumped" in caplog.text
    att = [s for s in _of(seen, "ATTITUDE", sent=False) if s.msg.get_srcComponent() == 1]
    steps = [(b.t, math.degrees(math.remainder(b.msg.yaw - a.msg.yaw, math.tau)))
             for a, b in itertools.pairwise(att)]
    t_jump, step = max(steps, key=lambda ts: abs(ts[1]))
    assert step == pytest.approx(YAW_RESET_DEG, abs=3.0)  # the daemon received the step (NED, +east)
    assert YAW_RESET_S <= t_jump < YAW_RESET_S + 0.2
    guided = [r for r in res.records if r.action == "guide"]
    assert any(r.t_wall_s < t_jump for r in guided)  # it guided before the reset
    # nothing guided from the jumped sample on until the hold ended; zero velocity meanwhile
    assert not [r for r in guided if t_jump <= r.t_wall_s < t_jump + hold_s]
    sps = _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert all(_zero(s.msg) for s in sps if t_jump < s.t < t_jump + hold_s), (
        t_jump, [(s.t, s.msg.vx, s.msg.yaw_rate) for s in sps if t_jump - 0.2 < s.t < t_jump + hold_s],
        [(r.t_wall_s, r.action) for r in res.records if t_jump - 0.3 < r.t_wall_s < t_jump + hold_s])
    after = [r for r in guided if r.t_wall_s >= t_jump]
    assert after, "guidance never resumed"
    assert after[0].t_wall_s < t_jump + hold_s + 0.3
    # from the new heading, not a mix: the new heading is the truth (the reset corrected it)
    truth_t = np.array([row.t_s for row in res.truth])
    psi_true = np.array([row.state[3] for row in res.truth])
    err = [abs(math.degrees(math.remainder(r.x[3] - float(np.interp(r.t_wall_s, truth_t, psi_true)),
                                           math.tau))) for r in after]
    assert max(err) < 5.0, err[:10]
    assert res.exit_reason in ("flight finished", "time limit")
    assert max(r.t_ref_s for r in after) > 8.0  # the path went on after the hold


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_reboot_stops_commanding_and_rerequests_the_intervals(tmp_path: Path, autopilot: str,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    """The autopilot reboots at 10 s (silent 2 s, then time_boot_ms, modes and rates start over):
    the daemon holds on the silence, recognises the reboot, never commands again, and asks for its
    telemetry rates again (the reboot reset them to the defaults).  PX4 streams at boot, so its
    samples' time_boot_ms show it; ArduCopter streams nothing until asked (SRn_* = 0): its boot
    banner ("ArduPilot Ready") shows it, and the re-requested streams come on the new time base."""
    over: dict[str, Any] = {"reference": {"duration_s": 40.0}, "service": {"hold_s": 6.0},
                            "sim": {"reboot_at_s": 10.0, "reboot_duration_s": 2.0}}
    caplog.set_level(logging.INFO, logger="mavguide")
    res, seen = _fly(tmp_path, over, autopilot, max_time_s=19.0)
    assert "vehicle rebooted" in caplog.text
    assert res.summary["companion"]["reboots"] == 1
    assert res.summary["final_phase"] == "stopped"
    assert "vehicle rebooted" in res.summary["failsafe_reason"]
    rx = [s for s in seen if not s.sent]
    # the vehicle's first message after its silence: the reboot is over
    t_boot = next(b.t for a, b in itertools.pairwise(rx) if b.t - a.t > 1.5)
    lpn = _of(seen, "LOCAL_POSITION_NED", sent=False)
    back = [b.t for a, b in itertools.pairwise(lpn) if b.msg.time_boot_ms < a.msg.time_boot_ms]
    assert len(back) == 1  # the first telemetry on the new time base
    assert back[0] >= t_boot
    sps = _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert any(not _zero(s.msg) for s in sps if s.t < 10.0)  # it was guiding before
    assert not [s for s in sps if s.t > t_boot and not _zero(s.msg)], "commanded after the reboot"
    cmds = _of(seen, "COMMAND_LONG", sent=True)
    again = [c for c in cmds if c.t > t_boot and c.msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert {c.msg.param1 for c in again} >= {30.0, 32.0}
    # no arm, no mode request, no takeoff: no silent re-engage (intervals and the version only)
    assert {c.msg.command for c in cmds if c.t > t_boot} <= {511, 512}


def test_px4_indoors_auto_engage_selects_offboard_then_arms(tmp_path: Path) -> None:
    """PX4 without a global position (``sim.gps = false``: mocap or optical flow indoors) refuses to
    arm in Hold (PX4 ``ModeUtil/mode_requirements.cpp``).  The daemon's ``--engage auto`` streams,
    selects OFFBOARD while disarmed, and only then arms: it flies, and no arm request is refused."""
    res, seen = _fly(tmp_path, {"reference": {"duration_s": 20.0}, "sim": {"gps": False}}, max_time_s=10.0)
    cmds = _of(seen, "COMMAND_LONG", sent=True)
    offboard = [s.t for s in cmds if s.msg.command == 176 and s.msg.param2 == 6.0]
    arm = [s.t for s in cmds if s.msg.command == 400 and s.msg.param1 == 1.0]
    assert offboard
    assert arm
    assert offboard[0] < arm[0]
    sps = _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert sps[0].t < offboard[0]  # the stream comes first (OFFBOARD needs it)
    acks = [(a.msg.command, a.msg.result) for a in _of(seen, "COMMAND_ACK", sent=False)]
    assert (176, 0) in acks
    assert (400, 0) in acks
    assert all(r == 0 for c, r in acks if c == 400)
    assert any(not _zero(s.msg) for s in sps)
    assert res.run["steps"] > 0


@pytest.mark.parametrize(("autopilot", "mode", "custom_mode"),
                         [("px4", "POSCTL", PX4_POSCTL), ("ardupilot", "LOITER", ARDU_LOITER)])
def test_pilot_mode_change_stops_commanding_within_one_tick(tmp_path: Path, autopilot: str, mode: str,
                                                            custom_mode: int,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    """The pilot switches out of OFFBOARD/GUIDED at 12 s: at most the tick already in flight when
    the heartbeat arrived sends one more setpoint, no command fights the pilot, the mode stays."""
    caplog.set_level(logging.INFO, logger="mavguide")
    over = {"sim": {"pilot_mode_events": [[12.0, mode]]}, "reference": {"duration_s": 30.0}}
    _res, seen = _fly(tmp_path, over, autopilot, max_time_s=15.0)
    hbs = [s for s in _of(seen, "HEARTBEAT", sent=False) if s.msg.get_srcComponent() == 1]
    t_hb = next(s.t for s in hbs if s.msg.custom_mode == custom_mode)
    sps = _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert any(s.t < t_hb and not _zero(s.msg) for s in sps), "was not guiding before the takeover"
    late = [s for s in sps if s.t > t_hb]
    assert len(late) <= 1
    assert not [s for s in _of(seen, "COMMAND_LONG", sent=True) if s.t > t_hb], "the daemon fought the pilot"
    assert hbs[-1].msg.custom_mode == custom_mode
    assert f"pilot takeover (mode {mode})" in caplog.text
    assert math.isfinite(t_hb)


def test_bursty_loss_holds_in_long_bursts_resumes_and_never_guides_on_stale_state(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A Wi-Fi-like link (``[sim] burst_*``, Gilbert-Elliott in both directions: one burst every
    ~1.5 s, 0.25 s long on average, a quarter of them longer than ``state_timeout_s``): a short
    burst is flown through on the last sample; a longer one makes the daemon send zero velocity
    (hold) until telemetry returns, then guidance resumes; no guidance command ever leaves later
    than ``state_timeout_s`` plus the tick's solve after the last telemetry that arrived.  On the
    virtual clock the bounds are exact: the tlog's times are the loop's (moved from
    tests/integration/test_daemon_bursty.py, whose relay needed 50 ms margins)."""
    timeout_s = 0.3
    over = {"service": {"state_timeout_s": timeout_s, "hold_s": 3.0}, "reference": {"duration_s": 40.0},
            "sim": {"burst_good_s": 1.25, "burst_bad_s": 0.25, "seed": 3}}
    caplog.set_level(logging.INFO, logger="mavguide")
    cfg = _cfg(over)
    # 26 s: the seeded bursts' second long one ends at 24.7 s; PX4's velocity integral makes the
    # climb's settle longer here (the engage at 11.9 s, 8.6 s on the plain first-order vehicle),
    # which left the first long burst (9.3 s) before the engage
    res, seen = _fly(tmp_path, over, max_time_s=26.0)
    _budget, wait_s = solve_timing(cfg)
    t_eng = next(r.t_wall_s for r in res.records if r.action == "guide")
    tel = np.array([s.t for s in _of(seen, "LOCAL_POSITION_NED", sent=False) if s.t >= t_eng - 1.0])
    sps = [s for s in _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True) if s.t >= t_eng]
    gaps = [(a, b) for a, b in itertools.pairwise(tel) if b - a > timeout_s + wait_s + cfg.controller.dt_s]
    short = [(a, b) for a, b in itertools.pairwise(tel) if 0.1 < b - a < timeout_s]
    assert len(gaps) >= 2, "no burst outlasted the timeout"
    assert short, "no short burst"
    for s in sps:  # never a guidance command on state older than the timeout (plus its solve)
        if _zero(s.msg):
            continue
        before = tel[tel <= s.t]
        assert before.size, "guided before any telemetry"
        age = s.t - before[-1]
        assert age <= timeout_s + wait_s, f"guidance {age:.4f} s after the last telemetry"
    # the daemon's own record dates each guided tick's sample by its vehicle time: the timeout on its
    # arrival plus the downlink's delay and jitter
    ages = [r.t_ref_s - r.t_x_s for r in res.records if r.action == "guide"]
    assert max(ages) <= timeout_s + cfg.sim.downlink_delay_s + cfg.sim.downlink_jitter_s + 1e-9
    t_end = res.virtual_s
    for a, b in gaps:  # each long silence: zero velocity inside it, guidance again after it
        inside = [s for s in sps if a + timeout_s + wait_s + cfg.controller.dt_s < s.t < b]
        assert inside, f"nothing sent in the silence {a:.2f}-{b:.2f} s"
        assert all(_zero(s.msg) for s in inside)
        if b < t_end - 1.0:
            assert [s for s in sps if b < s.t < b + 1.0 and not _zero(s.msg)], f"no guidance after {b:.2f} s"
    for a, b in short:  # short bursts are flown through: no zero-velocity setpoint inside them
        assert not [s for s in sps if a < s.t < b and _zero(s.msg)]
    assert caplog.text.count("zero velocity") >= 2
    assert "guidance resumes" in caplog.text
    assert "stopped sending setpoints" not in caplog.text


def test_arducopter_auto_engage_climbs_settles_and_turns_before_the_path(tmp_path: Path) -> None:
    """ArduCopter ignores velocity targets on the ground (mode_guided.cpp velaccel_control_run):
    NAV_TAKEOFF lifts it; in the air at 90 % velocity targets finish the climb, settle it and turn
    it to the path's heading, and the path starts from that hover (it used to start at 90 % of
    the climb, still moving, and turn out the heading error at u_max: |u_ψ| = 1 rad/s for 1 s)."""
    res, seen = _fly(tmp_path, {"reference": {"duration_s": 6.0}}, "ardupilot", max_time_s=16.0)
    guided = [r for r in res.records if r.action == "guide"]
    assert guided, res.summary.get("failsafe_reason")
    first = guided[0]
    in_air = next(s.t for s in _of(seen, "EXTENDED_SYS_STATE", sent=False)
                  if s.msg.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR)
    sps = _of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert sps
    assert sps[0].t >= in_air  # no velocity target before it was in the air (it would end the takeoff)
    x = first.x  # the state the path starts from: a hover on the path's heading
    heading_error = abs(math.remainder(float(x[3] - first.x_ref[3]), 2 * math.pi))
    assert heading_error <= 0.1 + 0.05, heading_error  # YAW_TOLERANCE_RAD, and the path's first tick
    assert float(np.max(np.abs(x[4:7]))) <= 0.15  # VEL_TOLERANCE_M_S
