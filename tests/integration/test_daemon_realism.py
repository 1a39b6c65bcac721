"""The daemon against the simulator's realism (issue 8): estimator resets and glitches, reboots.

Each test scripts the behaviour in the simulator ([sim] keys, modelled on PX4/ArduPilot) and
checks the daemon's answer over loopback UDP; the vehicle's true motion comes from the
simulator's truth log.  What is measured goes to measured.json.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
from daemon_helpers import Flight, flight, is_zero

from mavguide.link.codec import mavlink2


def _truth(fl: Flight) -> dict[str, np.ndarray]:
    assert fl.sim.log_path is not None
    with fl.sim.log_path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("t_s", "x_m", "y_m", "z_m")}


def _speed(tr: dict[str, np.ndarray], t0: float, t1: float) -> float:
    """Largest true horizontal speed (m/s) in [t0, t1] of simulator time, from positions."""
    m = (tr["t_s"] >= t0) & (tr["t_s"] <= t1)
    t, x, y = tr["t_s"][m], tr["x_m"][m], tr["y_m"][m]
    k = 10  # 0.1 s at the 100 Hz physics rate
    v = np.hypot(x[k:] - x[:-k], y[k:] - y[:-k]) / (t[k:] - t[:-k])
    return float(v.max())


def test_estimator_reset_reanchors_and_a_glitch_holds(tmp_path: Path) -> None:
    """PX4: a flagged reset of (3, −2) m at 9 s and an unflagged glitch of 2 m at 15 s (1.5 s).
    Without the re-anchoring the reset would fly the vehicle 3.6 m at u_max; without the glitch
    hold it would fly 2 m toward the wrong estimate and back."""
    over: dict[str, Any] = {
        "reference": {"duration_s": 40.0},
        "sim": {"estimator_events": [[9.0, "reset", 3.0, -2.0, 0.0], [15.0, "glitch", 2.0, 0.0, 0.0]],
                "glitch_duration_s": 1.5},
    }
    with flight(tmp_path, over, sim_log=True) as fl:
        t_start = time.monotonic()
        fl.engaged()
        time.sleep(max(0.0, t_start + 19.0 - time.monotonic()))
        assert fl.daemon.stop(signal.SIGINT) == 0
        fl.sim.stop()
    err = fl.daemon.stderr()
    summary = fl.daemon.summary()
    c = summary["companion"]
    assert c["estimator_resets"] == 1
    assert "estimator reset" in err
    assert "path and obstacles re-anchored" in err
    assert c["glitches"] >= 1
    assert "position estimate back after the glitch" in err
    tr = _truth(fl)
    v_before = _speed(tr, 5.0, 8.9)
    v_reset = _speed(tr, 9.0, 12.0)
    v_glitch = _speed(tr, 15.0, 16.4)
    rows = [r for r in fl.daemon.csv_rows() if r["action"] == "guide" and float(r["t_ref_s"]) > 5.0]
    err_m = [math.dist((float(r["x"]), float(r["y"]), float(r["z"])),
                       (float(r["x_ref"]), float(r["y_ref"]), float(r["z_ref"]))) for r in rows]
    (tmp_path / "measured.json").write_text(json.dumps({
        "true_speed_m_s_before": v_before, "true_speed_m_s_after_reset": v_reset,
        "true_speed_m_s_during_glitch": v_glitch, "tracking_error_m_max_after_5s": max(err_m)}))
    # the vehicle kept flying the path at its speed (0.3 m/s): not toward the reset's offset
    assert v_reset < 0.6, v_reset
    assert v_glitch < 0.45, v_glitch
    assert max(err_m) < 0.5  # converged before the reset (1.5 m climb), and stayed on the path
    # guidance went on after both
    sps = fl.setpoints()
    assert any(not is_zero(s.msg) for s in sps[-20:])


def test_reboot_stops_commanding_and_rerequests_the_intervals(tmp_path: Path) -> None:
    """PX4 reboots at 10 s (silent 2 s, then time_boot_ms, modes and rates start over): the
    daemon holds on the silence, recognises the reboot, never commands again, and asks for its
    telemetry rates again (the reboot reset them to the defaults)."""
    over: dict[str, Any] = {"reference": {"duration_s": 40.0}, "service": {"hold_s": 6.0},
                            "sim": {"reboot_at_s": 10.0, "reboot_duration_s": 2.0}}
    with flight(tmp_path, over) as fl:
        t_start = time.monotonic()
        fl.engaged()
        time.sleep(max(0.0, t_start + 17.0 - time.monotonic()))
        assert fl.daemon.stop(signal.SIGINT) == 0
    err = fl.daemon.stderr()
    assert "vehicle rebooted" in err
    summary = fl.daemon.summary()
    assert summary["companion"]["reboots"] == 1
    assert summary["final_phase"] == "stopped"
    assert "vehicle rebooted" in summary["failsafe_reason"]
    # the first telemetry on the new time base
    lpn = fl.relay.messages("LOCAL_POSITION_NED", up=True)
    t_back = next(b.t for a, b in itertools.pairwise(lpn) if b.msg.time_boot_ms < a.msg.time_boot_ms)
    sps = fl.setpoints()
    after = [s for s in sps if s.t > t_back + 0.5]
    assert not [s for s in after if not is_zero(s.msg)], "commanded after the reboot"
    again = [c for c in fl.relay.messages("COMMAND_LONG", up=False)
             if c.t > t_back and c.msg.command == 511]
    assert {c.msg.param1 for c in again} >= {30.0, 32.0}
    cmds_after = {c.msg.command for c in fl.relay.messages("COMMAND_LONG", up=False) if c.t > t_back}
    assert cmds_after <= {511, 512}  # no arm, no mode request: no silent re-engage (intervals, version)
    (tmp_path / "measured.json").write_text(json.dumps({
        "intervals_again_after_s": again[0].t - t_back, "setpoints_after_reboot": len(after)}))


def test_arducopter_gives_up_into_on_lost_mode(tmp_path: Path) -> None:
    """ArduCopter has no setpoint-loss failsafe (GUID_TIMEOUT: hover in GUIDED forever): when the
    daemon gives up (telemetry lost for hold_s) it requests service.on_lost (LOITER) itself; the
    uplink still works, the vehicle switches."""
    over: dict[str, Any] = {"reference": {"duration_s": 40.0},
                            "service": {"hold_s": 1.0, "on_lost": "loiter"}}
    with flight(tmp_path, over, autopilot="ardupilot") as fl:
        fl.engaged(timeout_s=15.0)
        time.sleep(2.0)
        t_black = time.monotonic()
        fl.relay.blackout(t_black, 30.0)  # vehicle -> daemon only
        deadline = t_black + 8.0
        loiter = None
        while time.monotonic() < deadline and loiter is None:
            fl.sim.client.heartbeat()  # a ground station watching (stays the simulator's peer)
            hbs = [m for _t, m in fl.sim.client.collect(1.1, ["HEARTBEAT"]) if m.get_srcComponent() == 1]
            loiter = next((m for m in hbs if m.custom_mode == 5), None)
        assert fl.daemon.stop(signal.SIGINT) == 0
    assert loiter is not None, "the vehicle never left GUIDED"
    err = fl.daemon.stderr()
    assert "requesting LOITER (service.on_lost)" in err
    reqs = [c for c in fl.relay.messages("COMMAND_LONG", up=False) if c.t > t_black and c.msg.command == 176]
    assert reqs
    assert {c.msg.param2 for c in reqs} == {5.0}
    (tmp_path / "measured.json").write_text(json.dumps({
        "on_lost_request_after_blackout_s": reqs[0].t - t_black}))


def test_px4_indoors_auto_engage_selects_offboard_then_arms(tmp_path: Path) -> None:
    """PX4 without a global position (``sim.gps = false``: mocap or optical flow indoors) refuses to
    arm in Hold (PX4 ``ModeUtil/mode_requirements.cpp``).  The daemon's ``--engage auto`` streams,
    selects OFFBOARD while disarmed, and only then arms: it flies, and no arm request is refused."""
    with flight(tmp_path, {"reference": {"duration_s": 20.0}, "sim": {"gps": False}}) as fl:
        fl.engaged(timeout_s=15.0)
        time.sleep(2.0)
        assert fl.daemon.stop(signal.SIGINT) == 0
    cmds = [s for s in fl.relay.messages("COMMAND_LONG", up=False)]
    offboard = [s.t for s in cmds if s.msg.command == 176 and s.msg.param2 == 6.0]
    arm = [s.t for s in cmds if s.msg.command == 400 and s.msg.param1 == 1.0]
    assert offboard
    assert arm
    assert offboard[0] < arm[0]
    first_sp = fl.setpoints()[0].t
    assert first_sp < offboard[0]  # the stream comes first (OFFBOARD needs it)
    acks = [(a.msg.command, a.msg.result) for a in fl.relay.messages("COMMAND_ACK", up=True)]
    assert (176, 0) in acks
    assert (400, 0) in acks
    assert all(r == 0 for c, r in acks if c == 400)
    assert any(not is_zero(s.msg) for s in fl.setpoints())


def test_arducopter_armed_in_guided_on_the_ground_is_not_guided_until_airborne(tmp_path: Path) -> None:
    """ArduCopter ignores velocity targets while landed (``mode_guided.cpp`` ground handling), so the
    reference clock must not start on the ground.  A pilot arms in GUIDED and waits on the ground:
    no guidance and no setpoints; after the pilot's NAV_TAKEOFF the daemon engages in the air."""
    with flight(tmp_path, {"reference": {"duration_s": 20.0}}, autopilot="ardupilot",
                engage="pilot") as fl:
        pilot = fl.sim.client
        assert pilot.set_mode_ardupilot(4).result == mavlink2.MAV_RESULT_ACCEPTED
        assert pilot.arm().result == mavlink2.MAV_RESULT_ACCEPTED
        time.sleep(3.0)  # armed in GUIDED on the ground (auto-disarm of the simulator: 10 s)
        assert "guidance engaged" not in fl.daemon.stderr()
        t_takeoff = time.monotonic()
        assert pilot.command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5).result == \
            mavlink2.MAV_RESULT_ACCEPTED
        fl.engaged(timeout_s=15.0)
        time.sleep(2.0)
        assert fl.daemon.stop(signal.SIGINT) == 0
    sps = fl.setpoints()
    assert not [s for s in sps if s.t < t_takeoff]  # nothing while it sat armed on the ground
    assert any(not is_zero(s.msg) for s in sps)
    assert "not in the air" in fl.daemon.stderr()


def test_timesync_measures_the_link_latency_the_compensation_uses(tmp_path: Path) -> None:
    """A 40 ms round trip (20 ms each way, as the simulator's link delays) is measured by the
    daemon's TIMESYNC requests, answered as PX4 answers them; the measured one-way latency never
    comes out below the link's own delay (it cannot be faster than the link).  The vehicle's own
    10 Hz requests are answered with the daemon's time."""
    over = {"reference": {"duration_s": 20.0},
            "sim": {"uplink_delay_s": 0.02, "downlink_delay_s": 0.02,
                    "uplink_jitter_s": 0.0, "downlink_jitter_s": 0.0}}
    with flight(tmp_path, over) as fl:
        fl.engaged(timeout_s=15.0)
        time.sleep(4.0)
        assert fl.daemon.stop(signal.SIGINT) == 0
    ts = fl.daemon.summary()["timesync"]
    (tmp_path / "measured.json").write_text(json.dumps({"timesync": ts}))
    assert ts["answers"] >= 3
    assert ts["one_way_ms"] >= 19.0  # 20 ms each way (timer resolution aside), never less
    down = fl.relay.messages("TIMESYNC", up=False)
    up = fl.relay.messages("TIMESYNC", up=True)
    requests = [s for s in down if s.msg.tc1 == 0]  # ours, one per heartbeat
    answers = [s for s in up if s.msg.tc1 != 0]
    assert requests
    assert {a.msg.ts1 for a in answers} <= {r.msg.ts1 for r in requests}
    # the vehicle's own requests (PX4: 10 Hz on an onboard link) are answered by the daemon at once:
    # tc1 = the daemon's time (ns) — the clock of its setpoints' time_boot_ms — and ts1 echoed
    v_req = [s for s in up if s.msg.tc1 == 0]
    v_ans = [s for s in down if s.msg.tc1 != 0]
    assert len(v_req) >= 20
    t_end = down[-1].t
    assert {r.msg.ts1 for r in v_req if r.t < t_end - 0.5} <= {a.msg.ts1 for a in v_ans}
    assert ts["vehicle_requests_answered"] >= len(v_ans) > 0
    sps = fl.setpoints()
    for a in v_ans:
        sp = min(sps, key=lambda s, a=a: abs(s.t - a.t))  # the setpoint sent nearest in time
        assert abs(a.msg.tc1 / 1e6 - (sp.msg.time_boot_ms + 1e3 * (a.t - sp.t))) <= 25.0  # ms
