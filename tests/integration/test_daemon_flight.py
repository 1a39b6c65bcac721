"""The daemon flies the real simulator over loopback UDP: PX4 and ArduCopter flavours.

Behaviour checked (issue 4): convergence close to the in-process scenario, every setpoint with
type_mask 1479 and the configured frame, every guided tick's setpoint sent and the stream above
PX4's 2 Hz offboard floor, heartbeats with the vehicle's id, Algorithm 1's rule on every logged
solve, the .tlog readable by pymavlink with both directions, summary.json with the scenario keys.
Real-time numbers (largest setpoint gap while guiding, heartbeat periods, the largest N Algorithm 1
reached) go to measured.json, never into an assertion.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import OFFBOARD_FLOOR_GAP_S, algorithm1_pairs, flight, is_zero, merged
from pymavlink import mavutil

from mavguide.app.recorder import SUMMARY_KEYS
from mavguide.config import RunConfig, from_dict
from mavguide.control.guidance import Guidance
from mavguide.control.horizon import HorizonPolicy
from mavguide.link.messages import Autopilot, is_guided_mode
from mavguide_sim.scenarios import run_config, summarize

MASK = 1479


def _guided_window(fl, autopilot: Autopilot) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(first vehicle heartbeat in OFFBOARD/GUIDED as relayed, last non-zero setpoint)."""
    hbs = [s for s in fl.relay.messages("HEARTBEAT", up=True, src_comp=1)
           if is_guided_mode(autopilot, s.msg.custom_mode)]
    sps = [s for s in fl.setpoints() if not is_zero(s.msg)]
    assert hbs, "the vehicle never reported OFFBOARD/GUIDED"
    assert sps, "no guidance setpoint was sent"
    return hbs[0].t, sps[-1].t


def _close_to(run: dict, inproc: dict) -> None:  # type: ignore[type-arg]
    """Tracking after convergence (second half) close to the in-process closed loop of the same
    config: the link adds up to one δ of latency and the 30 % gain error is the same."""
    for key in ("rmse_pos_m", "max_pos_err_second_half_m", "final_pos_err_m"):
        assert run[key] <= 1.5 * inproc[key] + 0.01, (key, run[key], inproc[key])


@pytest.mark.parametrize(("frame", "law"), [("body_ned", "nmpc"), ("local_ned", "lbsc")])
def test_px4_auto_engage_circle(tmp_path: Path, frame: str, law: str) -> None:
    """The NMPC in body_ned, and (controller.law = "lbsc") the paper's baseline in local_ned."""
    over = {"service": {"setpoint_frame": frame}, "horizon": {"n_max": 30}, "controller": {"law": law}}
    with flight(tmp_path, over, autopilot="px4", daemon_args=("--exit-after-finish", "0.5")) as fl:
        fl.engaged()
        # a hang guard, not a speed bound: 10 s of path + 0.5 s, then the finish draws flight.png
        # in-process (1.6 s of CPU idle; 9.3 s of the 20.1 s from engage to exit at load 6.3, past
        # 25 s at load 8-12 in a clean-clone CI)
        rc = fl.daemon.proc.wait(timeout=60)
    assert rc == 0, fl.daemon.stderr()
    # --- every setpoint: mask 1479, configured frame, finite, inside the box
    sps = fl.setpoints()
    want_frame = 8 if frame == "body_ned" else 1
    assert len(sps) > 80
    assert {s.msg.type_mask for s in sps} == {MASK}
    assert {s.msg.coordinate_frame for s in sps} == {want_frame}
    assert {(s.msg.target_system, s.msg.target_component) for s in sps} == {(1, 1)}
    v = np.array([[s.msg.vx, s.msg.vy, s.msg.vz, s.msg.yaw_rate] for s in sps])
    assert np.all(np.isfinite(v))
    assert np.max(np.abs(v[:, [2, 3]])) <= 1.0 + 1e-6
    # --- the stream never pauses long enough for PX4's offboard floor while guiding
    t0, t1 = _guided_window(fl, Autopilot.PX4)
    ts = np.array([s.t for s in sps if t0 <= s.t <= t1])
    gaps = np.diff(ts)
    assert len(ts) > 50  # the stream went on while guiding
    assert gaps.max() < OFFBOARD_FLOOR_GAP_S, f"setpoint stream paused {gaps.max():.2f} s while guiding"
    # --- heartbeats, as the vehicle received them, with the vehicle's system id
    hbs = fl.relay.messages("HEARTBEAT", up=False)
    assert {(h.msg.get_srcSystem(), h.msg.get_srcComponent(), h.msg.type, h.msg.autopilot)
            for h in hbs} == {(1, 191, 18, 8)}
    periods = np.diff([h.t for h in hbs])
    assert len(periods) >= 5
    # --- telemetry requested at 50 Hz (>= 30 Hz) with SET_MESSAGE_INTERVAL, and acknowledged
    req = {(c.msg.param1, c.msg.param2) for c in fl.relay.messages("COMMAND_LONG", up=False)
           if c.msg.command == 511}
    # ODOMETRY for reset_counter; ESTIMATOR_STATUS and EXTENDED_SYS_STATE at 2 Hz (the estimate's
    # health, the landed state)
    assert req == {(32.0, 20000.0), (30.0, 20000.0), (331.0, 100000.0), (230.0, 500000.0), (245.0, 500000.0)}
    assert (511, 0) in {(a.msg.command, a.msg.result) for a in fl.relay.messages("COMMAND_ACK", up=True)}
    # --- the logs
    summary = fl.daemon.summary()
    run = summary["runs"][0]
    assert set(SUMMARY_KEYS) <= set(run)
    assert run["label"] == "daemon"
    rows = fl.daemon.csv_rows()
    guided = [r for r in rows if r["action"] == "guide"]
    horizons = [int(r["horizon"]) for r in guided]
    cfg = from_dict(merged(fl.config, {"reference": {"origin": "absolute"}}))
    pairs = algorithm1_pairs(rows, cfg)
    (tmp_path / "measured.json").write_text(json.dumps({
        "max_gap_s": float(gaps.max()), "heartbeat_period_s_min": float(periods.min()),
        "heartbeat_period_s_max": float(periods.max()), "horizon_max": max(horizons),
        "ticks_at_n_max": sum(h == 30 for h in horizons), "algorithm1_pairs": len(pairs)}))
    # every tick's command was sent (one setpoint each, the exit's zero velocity besides), and the
    # vehicle got every one the daemon counted
    assert summary["link"]["setpoints"] == len(sps)
    commanded = sum(all(math.isfinite(float(r[k])) for k in ("u_x", "u_y", "u_z", "u_psi")) for r in rows)
    assert len(sps) - commanded in (0, 1)
    if law == "nmpc":
        # Algorithm 1 chose every N from the solve before it (how far N went is the machine's speed)
        policy = HorizonPolicy.from_config(cfg.horizon, cfg.controller.dt_s)
        assert len(pairs) >= 20, f"only {len(pairs)} consecutive on-time NMPC ticks"
        assert all(n1 == policy.next_n(n0, t_p) for n0, t_p, n1 in pairs), pairs
        assert {r["status"] for r in guided} != {"lbsc"}
    else:  # every guided tick flew sat h(x) of its logged state (no estimator in this config)
        assert summary["law"] == "lbsc"
        assert {(r["status"], r["fallback"], r["horizon"]) for r in guided} == {("lbsc", "0", "0")}
        g = Guidance(cfg, controller="lbsc")
        for r in guided:
            x = np.array([float(r[k]) for k in ("x", "y", "z", "psi", "u", "v", "w", "r")])
            # x_ref is the reference at the state's own time t_x_s; h(x) was evaluated at t_law_s
            t_x, t_law = float(r["t_x_s"]), float(r["t_law_s"])
            assert t_law == float(r["t_ref_s"])  # no delay compensation: the tick's reference time
            assert 0.0 < t_law - t_x < 0.3  # the telemetry's age at the tick (state_timeout_s bounds it)
            # positions are in the path frame: the logged x_ref is the path itself (CSV: 6 digits)
            x_ref = np.array([float(r[k]) for k in ("x_ref", "y_ref", "z_ref")])
            np.testing.assert_allclose(x_ref, g.reference.at(t_x)[0][0:3], atol=1e-4)
            u = np.array([float(r[k]) for k in ("u_x", "u_y", "u_z", "u_psi")])
            np.testing.assert_allclose(u, g.fallback(x, t_law).command, atol=2e-4)
    # --- convergence close to the in-process scenario of the same config (the same law; the path
    # from the engage point after the PX4 takeoff climb, as the daemon flew it)
    inproc = summarize(run_config(from_dict(fl.config), RunConfig(label="in-process", controller=law)))  # type: ignore[arg-type]
    assert run["steps"] >= 95
    _close_to(run, inproc)
    # --- the .tlog: both directions, readable by pymavlink
    mlog = mavutil.mavlink_connection(str(fl.daemon.log_dir / "flight.tlog"))
    comps: dict[int, set[str]] = {}
    while (m := mlog.recv_match()) is not None:
        comps.setdefault(m.get_srcComponent(), set()).add(m.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "COMMAND_ACK"} <= comps[1]
    assert {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"} <= comps[191]
    assert (fl.daemon.log_dir / "flight.png").read_bytes()[:4] == b"\x89PNG"


def test_arducopter_guided_takeoff_guidance_then_land(tmp_path: Path) -> None:
    # the simulator's defaults: the estimator's origin is not the takeoff point, the ground z is
    # not 0; the daemon's climb check is relative to the ground it saw.  The comparison below is
    # with the in-process closed loop, whose plant is first order: so is the vehicle here
    # (sim.guided_shaping = false); on ArduCopter's shaped GUIDED velocity the NMPC's first-order
    # model does not hold and the flight may limit-cycle (benchmarks/README.md, identify's verdict)
    over = {"service": {"takeoff_alt_m": 1.0, "on_finish": "land"}, "sim": {"guided_shaping": False}}
    with flight(tmp_path, over, autopilot="ardupilot", daemon_args=("--exit-after-finish", "2.0")) as fl:
        fl.engaged(timeout_s=15.0)
        rc = fl.daemon.proc.wait(timeout=60)  # a hang guard: path, land, flight.png drawn in-process
    assert rc == 0, fl.daemon.stderr()
    # end of trajectory with on_finish = "land": DO_SET_MODE LAND (9), accepted, then no setpoints
    land = [c for c in fl.relay.messages("COMMAND_LONG", up=False)
            if c.msg.command == 176 and c.msg.param2 == 9.0]
    assert land
    assert (176, 0) in {(a.msg.command, a.msg.result) for a in fl.relay.messages("COMMAND_ACK", up=True)
                        if a.t >= land[0].t}
    landing = [h for h in fl.relay.messages("HEARTBEAT", up=True, src_comp=1) if h.msg.custom_mode == 9]
    assert landing
    assert len([s for s in fl.setpoints() if s.t > landing[0].t]) <= 1  # at most the tick in flight
    cmds = [s.msg for s in fl.relay.messages("COMMAND_LONG", up=False)]
    assert {176, 400, 22} <= {c.command for c in cmds}  # GUIDED, arm, NAV_TAKEOFF
    takeoff = next(c for c in cmds if c.command == 22)
    assert takeoff.param7 == 1.0
    acks = {(s.msg.command, s.msg.result) for s in fl.relay.messages("COMMAND_ACK", up=True)}
    assert {(176, 0), (400, 0), (22, 0)} <= acks
    # no velocity target before the takeoff completed: the first setpoint comes after the climb
    first_sp = fl.setpoints()[0].t
    lpn = [s for s in fl.relay.messages("LOCAL_POSITION_NED", up=True) if s.t < first_sp]
    ground_z = lpn[0].msg.z  # the estimator's z of the ground (sim.ground_z_m), not 0
    assert ground_z - lpn[-1].msg.z >= 0.85
    sps = fl.setpoints()
    assert {s.msg.type_mask for s in sps} == {MASK}
    assert {s.msg.coordinate_frame for s in sps} == {8}
    t0, t1 = _guided_window(fl, Autopilot.ARDUPILOT)
    gaps = np.diff([s.t for s in sps if t0 <= s.t <= t1])
    (tmp_path / "measured.json").write_text(json.dumps({"max_gap_s": float(gaps.max())}))
    # ArduCopter has no setpoint-loss failsafe, but a paused stream is still a vehicle flying the
    # last velocity: the same floor as PX4's
    assert gaps.max() < OFFBOARD_FLOOR_GAP_S, f"setpoint stream paused {gaps.max():.2f} s while guiding"
    run = fl.daemon.summary()["runs"][0]
    assert run["steps"] >= 95
    cfg = from_dict(merged(fl.config, {"reference": {"origin": "absolute"}}))
    _close_to(run, summarize(run_config(cfg, RunConfig(label="in-process"))))
    # the path was translated to the engage point, after the takeoff (origin = "engage")
    rows = [r for r in fl.daemon.csv_rows() if r["action"] == "guide"]
    assert float(rows[0]["z_ref"]) == pytest.approx(float(rows[0]["z"]) + 1.5, abs=0.05)
