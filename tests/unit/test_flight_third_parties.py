"""Third parties on the link: the daemon's decisions on the virtual clock (issue "one loop").

Moved here from the real-time integration tests (tests/integration/test_daemon_timestamps.py,
test_daemon_link.py, test_daemon_failsafe.py): each has a third party (a spoofer, a forger, a
ground station, a pilot, a router) act during a flight and checks the daemon's answer.  The
answer is a decision of :class:`~mavguide.link.loop.GuidanceLoop`, not a property of the socket,
so it flies through :class:`mavguide_sim.flight.VirtualFlight` with its third-party hooks
(``inject``, ``pilot``, ``readdress``, ``blackout``, ``at``): the same bytes at exact virtual
times.  The real-UDP smoke of each area stays in tests/integration (bad input and fuzz over UDP:
test_daemon_failsafe.py; a ground station over UDP: test_gcs.py, MAVProxy).
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_pair import Seen, flight, fly, is_zero, max_speed, of, tlog_messages

from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.loop import TickRecord
from mavguide_sim.flight import VirtualFlight


class Watch:
    """The flight's hooks as a test reads them: every message the daemon received and sent
    (``on_down``, ``on_up``: :attr:`seen`, as the tlog would give them), the last message of each
    type received from the vehicle's component 1 and the first guided tick's time (``on_tick``),
    which can start a script (``then(fn)``: ``fn(flight, t_engaged)`` once, at the first guided
    tick)."""

    def __init__(self) -> None:
        self.codec = MavlinkCodec(0, 0)
        self.up_codec = MavlinkCodec(0, 0)
        self.last: dict[str, Any] = {}
        self.seen: list[Seen] = []
        self.t_engaged: float | None = None
        self.fl: VirtualFlight | None = None
        self._then: list[Any] = []

    def down(self, data: bytes, now: float, _addr: Any) -> None:
        for m in self.codec.feed(data):
            self.seen.append(Seen(now, False, m))
            if m.get_srcComponent() == 1:
                self.last[m.get_type()] = m

    def up(self, data: bytes, now: float, _addr: Any) -> None:
        self.seen += [Seen(now, True, m) for m in self.up_codec.feed(data)]

    def tick(self, rec: TickRecord) -> None:
        if self.t_engaged is None and rec.action == "guide":
            self.t_engaged = rec.t_wall_s
            assert self.fl is not None
            for fn in self._then:
                fn(self.fl, rec.t_wall_s)

    def then(self, fn: Any) -> None:
        self._then.append(fn)

    def attach(self, fl: VirtualFlight) -> VirtualFlight:
        self.fl = fl
        return fl


def _flight(tmp_path: Path, over: dict[str, Any], autopilot: str = "px4", *,
            engage: str = "auto") -> tuple[VirtualFlight, Watch]:
    w = Watch()
    fl = w.attach(flight(tmp_path, over, autopilot, engage=engage, max_time_s=120.0,
                         on_down=w.down, on_up=w.up, on_tick=w.tick))
    return fl, w


def test_forged_forward_timestamp_mid_flight_is_ignored(tmp_path: Path) -> None:
    """One CRC-valid LOCAL_POSITION_NED from the vehicle's address, 2 m off and 5 s ahead of the
    vehicle's clock, 4 s into the guided flight (a bad bridge, a replay tool, a spoofer without
    signing).  Before the vehicle-clock check it was accepted (5 s ahead: the jump check skipped
    it as "after a gap"), flown for state_timeout_s (a dash toward the false position), and every
    genuine sample after it was "time going backwards" until the reboot detector stopped the
    daemon for good.  Moved from tests/integration/test_daemon_timestamps.py (same assertions;
    on the virtual clock also: not one tick in the 3 s after it leaves guidance)."""
    fl, w = _flight(tmp_path, {"reference": {"duration_s": 30.0}})
    forged_at: list[float] = []

    def forge(f: VirtualFlight, now: float) -> None:
        last = w.last["LOCAL_POSITION_NED"]
        forged = mavlink2.MAVLink_local_position_ned_message(
            last.time_boot_ms + 5000, last.x + 2.0, last.y, last.z, last.vx, last.vy, last.vz)
        f.inject(now, MavlinkCodec(1, 1).encode(forged))
        forged_at.append(now)
        f.max_time_s = now + 3.0

    w.then(lambda f, t_eng: f.at(t_eng + 4.0, forge))
    res = fl.run()
    summary = res.summary
    c = summary["companion"]
    t_f = forged_at[0]
    before = max_speed(res.truth, t_f - 3.0, t_f)
    after = max_speed(res.truth, t_f, t_f + 2.0)
    assert c["reboots"] == 0, summary["failsafe_reason"]
    assert "rebooted" not in summary["failsafe_reason"]
    assert c["time_ahead"] == 1
    assert c["time_backwards"] == 0  # the genuine samples after it were accepted
    assert c["glitches"] == 0
    assert summary["final_phase"] == "stopped"
    guided = [r for r in res.records if r.action == "guide"]
    assert max(r.t_ref_s for r in guided) > 6.0, "guidance did not go on after the forged frame"
    assert {r.action for r in res.records if r.t_wall_s > t_f} == {"guide"}  # no hold, no stop
    assert after <= before + 0.1  # no dash toward the forged position (0.3 m/s circle)
    xs = np.array([r.x[0:3] for r in guided])
    assert np.all(np.isfinite(xs))
    # the state flown is the vehicle's, never the forged +2 m: no jump between consecutive guided
    # ticks (0.3 m/s and 0.1 s ticks move it 3 cm; the forged sample would move it 2 m)
    assert float(np.max(np.linalg.norm(np.diff(xs, axis=0), axis=1))) < 0.2
    # the frame did reach the daemon (its tlog has it, once, at the injection time, to the tlog's µs)
    lpn = [s for s in of(tlog_messages(tmp_path), "LOCAL_POSITION_NED", sent=False)
           if abs(s.t - t_f) < 2e-6 and s.msg.time_boot_ms > 1000 * t_f + 4000]
    assert len(lpn) == 1


def test_spoofed_vehicle_ids_are_dropped_and_a_router_restart_recovers(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Issue 8 item 9 (ArduCopter: no setpoint-loss mode change, so the flight can go on after the
    outage).  A third party sends the vehicle's ids from its own address (a far position, a LAND
    heartbeat): dropped, counted, never used, no takeover.  Then a router restart (the vehicle's
    traffic now comes from a new address, the old one is gone): the daemon holds on stale state,
    re-pins after the old address's silence and fresh heartbeats from the new one, and guidance
    resumes there.  Moved from tests/integration/test_daemon_link.py (same assertions)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    over = {"reference": {"duration_s": 40.0},
            "service": {"hold_s": 6.0, "repin_silence_s": 1.0, "repin_heartbeats": 2}}
    fl, w = _flight(tmp_path, over, "ardupilot")
    spoofer, new = ("127.0.0.1", 40999), ("sim", 14581)
    t_restart: list[float] = []

    def spoof(f: VirtualFlight, t0: float) -> None:
        codec = MavlinkCodec(1, 1)
        for k in range(30):
            t = t0 + 0.01 * k
            f.inject(t, codec.encode(mavlink2.MAVLink_local_position_ned_message(
                10**8 + k, 80.0, 80.0, -30.0, 0.0, 0.0, 0.0)), spoofer)
            f.inject(t, codec.encode(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 9,
                mavlink2.MAV_STATE_ACTIVE, 3)), spoofer)
        t_restart.append(t0 + 1.3)
        f.readdress(t0 + 1.3, new)
        f.max_time_s = t0 + 1.3 + 10.0

    w.then(lambda f, t_eng: spoof(f, t_eng + 2.0))
    res = fl.run()
    err = caplog.text
    assert "pilot takeover" not in err  # the spoofed LAND heartbeat was not the vehicle's
    assert "vehicle address changed" in err
    assert f"to {new[0]}:{new[1]}" in err
    summary = res.summary
    assert summary["link"]["other_address"] >= 60
    assert summary["link"]["repins"] == 1
    rows = [r for r in res.records if r.action == "guide"]
    assert max(abs(float(r.x[0])) for r in rows) < 10.0  # the spoofed 80 m were never used
    seen = tlog_messages(tmp_path)
    t_r = t_restart[0]
    # what reached the vehicle: the daemon's sends to the old address after the restart are lost
    sps = [s for s in of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)]
    lost = {d for t, a, d in fl.undelivered}
    assert lost, "nothing was sent to the old address after the restart"
    resumed = [s for s in sps if s.t > t_r and not is_zero(s.msg)]
    assert resumed, "guidance did not resume after the re-pin"
    assert "zero velocity" in err  # the new address's telemetry was not trusted before the re-pin
    assert "fresh state again: guidance resumes" in err
    assert min(r.t_wall_s for r in rows if r.t_wall_s > t_r) - t_r < 10.0


def _command(command: int, *params: float) -> Any:
    """A ground station's COMMAND_LONG to the vehicle (system 1, component 1)."""
    p = [*map(float, params), *[0.0] * (7 - len(params))]
    return mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p)


def _acks(fl: VirtualFlight, command: int) -> list[int]:
    """The results of the autopilot's COMMAND_ACKs of ``command`` to the ground station."""
    return [int(m.result) for _t, m in fl.pilot_replies
            if m.get_type() == "COMMAND_ACK" and m.command == command]


def test_pilot_engage_streams_hold_until_the_pilot_selects_offboard(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """``--engage pilot`` (the default) on PX4: the daemon streams the zero-velocity hold and waits;
    the pilot (a ground station on its own link) arms and selects OFFBOARD, which PX4 accepts only
    because the hold stream is already there; then the daemon's takeoff climb and guidance.  The
    daemon never arms or switches modes itself.  Moved from tests/integration/test_daemon_link.py
    (same assertions; on the virtual clock also: not one guided tick before the pilot's OFFBOARD)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    fl, _w = _flight(tmp_path, {"reference": {"duration_s": 30.0}}, engage="pilot")
    t_mode = 4.0
    fl.pilot(t_mode - 0.1, _command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
    fl.pilot(t_mode, _command(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 6.0))
    guided: list[float] = []

    def engaged(f: VirtualFlight, t_eng: float) -> None:
        guided.append(t_eng)
        f.max_time_s = t_eng + 3.0

    _w.then(engaged)
    fl.max_time_s = t_mode + 20.0
    res = fl.run()
    assert _acks(fl, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM) == [mavlink2.MAV_RESULT_ACCEPTED]
    assert _acks(fl, mavlink2.MAV_CMD_DO_SET_MODE) == [mavlink2.MAV_RESULT_ACCEPTED]
    assert guided, "guidance never engaged"
    assert guided[0] > t_mode
    assert not [r for r in res.records if r.action == "guide" and r.t_wall_s <= t_mode]
    assert "guidance engaged" in caplog.text
    seen = tlog_messages(tmp_path)
    sps = of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    before = [s for s in sps if s.t < t_mode]
    assert len(before) >= 15
    assert all(is_zero(s.msg) for s in before)
    assert any(not is_zero(s.msg) for s in sps if s.t > t_mode)
    # in pilot mode the daemon never arms or switches modes itself (stream intervals and the
    # firmware version only)
    cmds = {s.msg.command for s in of(seen, "COMMAND_LONG", sent=True)}
    assert cmds == {mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE}


def test_telemetry_rate_drop_is_reasserted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A ground station slows LOCAL_POSITION_NED and ATTITUDE to 4 Hz 2 s into the guided flight
    (what ArduPilot's REQUEST_DATA_STREAM does to the SR* rates): the daemon sees the rate drop and
    sends SET_MESSAGE_INTERVAL again; the rates come back.  Moved from
    tests/integration/test_daemon_link.py (same assertions)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    fl, w = _flight(tmp_path, {"reference": {"duration_s": 30.0}})
    t_slow: list[float] = []

    def slow(f: VirtualFlight, t_eng: float) -> None:
        t = t_eng + 2.0
        t_slow.append(t)
        for mid in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE):
            f.pilot(t, _command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), 250000.0))
        f.max_time_s = t + 5.0

    w.then(slow)
    res = fl.run()
    assert _acks(fl, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL) == [mavlink2.MAV_RESULT_ACCEPTED] * 2
    t0, t_end = t_slow[0], res.virtual_s
    seen = tlog_messages(tmp_path)
    again = [c for c in of(seen, "COMMAND_LONG", sent=True)
             if c.t > t0 and c.msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
             and c.msg.get_srcComponent() == 191]
    assert {c.msg.param1 for c in again} == {30.0, 32.0}
    assert {c.msg.param2 for c in again} == {20000.0}
    lpn = [s.t for s in of(seen, "LOCAL_POSITION_NED", sent=False)]
    slowed = [t for t in lpn if t0 + 0.3 < t < again[0].t]
    assert len(slowed) <= 4 * (again[0].t - t0) + 1  # it really was 4 Hz until the daemon asked again
    recovered = [t for t in lpn if t_end - 1.0 <= t < t_end]
    assert len(recovered) > 25  # back near the requested 50 Hz (4 Hz if nobody re-asserted)
    assert res.summary["companion"]["rate_reasserts"] >= 1
    assert "SET_MESSAGE_INTERVAL 50 Hz again" in caplog.text


def test_absolute_path_far_from_the_vehicle_is_refused(tmp_path: Path,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """origin = "absolute" with S(0) 20 m away: the daemon refuses to engage (before arming, on
    PX4), names the distance, and never commands the vehicle.  Moved from
    tests/integration/test_daemon_link.py (same assertions)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    over = {"reference": {"origin": "absolute", "center_m": [19.0, 0.0, 1.5], "max_start_distance_m": 2.0},
            # the estimator's origin is not the start point (the simulator's defaults, pinned here):
            # the vehicle sits at ENU (-3, 4, -0.6), S(0) = (20, 0, 1.5): 23.44 m
            "sim": {"origin_offset_m": [4.0, -3.0], "ground_z_m": 0.6}}
    res, seen = fly(tmp_path, over, max_time_s=10.0)
    err = caplog.text
    lpn = of(seen, "LOCAL_POSITION_NED", sent=False)[-1].msg  # on the ground, not moving
    d = math.dist((lpn.y, lpn.x, -lpn.z), (20.0, 0.0, 1.5))  # ENU of the estimate vs S(0)
    assert f"refused to engage: the vehicle is {d:.2f} m from the path's start" in err
    hbs = [s.msg for s in of(seen, "HEARTBEAT", sent=False) if s.msg.get_srcComponent() == 1]
    assert not [h for h in hbs if h.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED]  # never armed
    assert not [r for r in res.truth if r.armed]
    cmds = {s.msg.command for s in of(seen, "COMMAND_LONG", sent=True)}
    # no arm, no mode request (stream intervals and the firmware version only)
    assert cmds == {mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE}
    assert not [s for s in of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True) if not is_zero(s.msg)]
    assert res.summary["final_phase"] == "stopped"
    assert "refused to engage" in res.summary["failsafe_reason"]


TIMEOUT_S = 0.3
HOLD_S = 1.0


def _bad_input(f: VirtualFlight, t: float) -> None:
    """Malformed datagrams and well-formed messages the daemon must not use, from the vehicle's
    address at ``t`` (s)."""
    lpn = mavlink2.MAVLink_local_position_ned_message
    far = (100.0, 100.0, -50.0, 0.0, 0.0, 0.0)
    good = MavlinkCodec(1, 1)  # the vehicle's ids
    frame = good.encode(lpn(10**9, *far))
    for junk in (b"\xfd\x10garbage", frame[:-4], bytes(reversed(frame)), b"\x00" * 64, b"\xfe"):
        f.inject(t, junk)  # malformed: dropped by the codec
    f.inject(t, good.encode(lpn(10**9, math.nan, 0.0, -1.0, 0.0, 0.0, 0.0)))  # NaN
    f.inject(t, good.encode(mavlink2.MAVLink_attitude_message(10**9, 0.0, 0.0, math.inf, 0.0, 0.0, 0.0)))
    f.inject(t, good.encode(lpn(1, *far)))  # time going backwards
    f.inject(t, MavlinkCodec(2, 1).encode(lpn(10**9, *far)))  # another system
    f.inject(t, MavlinkCodec(1, 50).encode(lpn(10**9, *far)))  # another component


def test_blackout_zero_velocity_then_silence_and_bad_input_ignored(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Bad input 2.5 s into the guided flight (ignored, counted, never used), then a 3 s telemetry
    blackout at 3.5 s (vehicle -> daemon): zero velocity once the state is stale, then silence,
    which lasts when the telemetry comes back.  Moved from tests/integration/test_daemon_failsafe.py
    (same assertions, the SIGINT exit aside; on the virtual clock also: the zero velocity within a
    tick of the timeout, the silence within a tick of the hold); bad input and fuzz over a real
    socket stay there (test_fuzzed_frames_over_udp_during_a_flight)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    over = {"service": {"state_timeout_s": TIMEOUT_S, "hold_s": HOLD_S}, "reference": {"duration_s": 30.0}}
    fl, w = _flight(tmp_path, over)
    t_black: list[float] = []

    def script(f: VirtualFlight, t_eng: float) -> None:
        _bad_input(f, t_eng + 2.5)
        t_black.append(t_eng + 3.5)
        f.blackout(t_eng + 3.5, 3.0)
        f.max_time_s = t_eng + 7.0

    w.then(script)
    res = fl.run()
    tb = t_black[0]
    seen = w.seen
    # the garbage went to loop_events.csv's raw rows (their place among the datagrams, hex), not
    # into the tlog, which reads back as exactly what the hooks saw
    with (tmp_path / "loop_events.csv").open(newline="") as fh:
        raw = [r for r in csv.DictReader(fh) if r["event"] == "raw"]
    assert len(raw) == 5  # _bad_input's five malformed datagrams
    logged = tlog_messages(tmp_path)
    assert [(s.sent, s.msg.get_msgbuf()) for s in logged] == [(s.sent, s.msg.get_msgbuf()) for s in seen]
    assert max(abs(a.t - b.t) for a, b in zip(logged, seen, strict=True)) < 2e-6  # whole µs in the tlog
    t_last = max(s.t for s in seen if not s.sent and s.t < tb)  # last telemetry the daemon got
    assert not [s for s in seen if not s.sent and tb <= s.t < tb + 3.0]  # the blackout
    assert [s for s in seen if not s.sent and s.t >= tb + 3.0], "telemetry never came back"
    sps = of(seen, "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    zeros = [s for s in sps if s.t > t_last and is_zero(s.msg)]
    assert zeros, "no zero-velocity setpoint after the state went stale"
    dt = fl.cfg.controller.dt_s
    assert zeros[0].t <= t_last + TIMEOUT_S + dt + 1e-6  # at the first tick after the timeout
    # zero velocity from then on, then silence, also after the telemetry came back
    assert all(is_zero(s.msg) for s in sps if s.t >= zeros[0].t)
    assert sps[-1].t < tb + 3.0, "still sending when the telemetry came back"
    assert sps[-1].t <= zeros[0].t + HOLD_S + dt + 1e-6  # silent after hold_s of zero velocity
    assert caplog.text.count("zero velocity") == 1
    assert caplog.text.count("stopped sending setpoints") == 1
    summary = res.summary
    c = summary["companion"]
    assert c["nonfinite"] >= 2
    assert c["time_backwards"] >= 1
    assert c["foreign"] >= 2
    assert summary["codec"]["bad"] >= 3
    assert summary["final_phase"] == "stopped"
    assert "stopped sending" in summary["failsafe_reason"]  # the first cause, kept to the end
    xs = np.array([r.x[0:3] for r in res.records if r.action == "guide"])
    assert np.all(np.isfinite(xs))
    assert np.max(np.abs(xs)) < 10.0  # the injected 100 m positions were never used
    v = np.array([[s.msg.vx, s.msg.vy, s.msg.vz, s.msg.yaw_rate] for s in sps])
    assert np.all(np.isfinite(v))


def test_arducopter_gives_up_into_on_lost_mode(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """ArduCopter has no setpoint-loss failsafe (GUID_TIMEOUT: hover in GUIDED forever): when the
    daemon gives up (telemetry lost for hold_s) it requests service.on_lost (LOITER) itself; the
    uplink still works, the vehicle switches.  Moved from tests/integration/test_daemon_realism.py
    (same assertions; the vehicle's mode read from the simulator's truth rows, as the ground
    station there read it from the simulator's heartbeats)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    over: dict[str, Any] = {"reference": {"duration_s": 40.0},
                            "service": {"hold_s": 1.0, "on_lost": "loiter"}}
    fl, w = _flight(tmp_path, over, "ardupilot")
    t_black: list[float] = []

    def script(f: VirtualFlight, t_eng: float) -> None:
        t_black.append(t_eng + 2.0)
        f.blackout(t_eng + 2.0, 30.0)  # vehicle -> daemon only
        f.max_time_s = t_eng + 2.0 + 8.0

    w.then(script)
    res = fl.run()
    tb = t_black[0]
    assert {r.mode for r in res.truth if r.t_s < tb and r.armed} >= {"GUIDED"}
    loiter = [r.t_s for r in res.truth if r.t_s > tb and r.mode == "LOITER"]
    assert loiter, "the vehicle never left GUIDED"
    assert "requesting LOITER (service.on_lost)" in caplog.text
    reqs = [c for c in of(tlog_messages(tmp_path), "COMMAND_LONG", sent=True)
            if c.t > tb and c.msg.command == 176]
    assert reqs
    assert {c.msg.param2 for c in reqs} == {5.0}
    assert reqs[0].t < loiter[0]


def test_arducopter_armed_in_guided_on_the_ground_is_not_guided_until_airborne(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """ArduCopter ignores velocity targets while landed (``mode_guided.cpp`` ground handling), so the
    reference clock must not start on the ground.  A pilot arms in GUIDED and waits on the ground
    3 s: no guidance and no setpoints; after the pilot's NAV_TAKEOFF the daemon engages in the air.
    Moved from tests/integration/test_daemon_realism.py (same assertions)."""
    caplog.set_level(logging.INFO, logger="mavguide")
    fl, w = _flight(tmp_path, {"reference": {"duration_s": 20.0}}, "ardupilot", engage="pilot")
    t_arm, t_takeoff = 3.0, 6.0
    fl.pilot(t_arm - 0.1, _command(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 4.0))
    fl.pilot(t_arm, _command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
    fl.pilot(t_takeoff, _command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5))
    w.then(lambda f, t_eng: setattr(f, "max_time_s", t_eng + 2.0))
    fl.max_time_s = t_takeoff + 20.0
    res = fl.run()
    m = mavlink2
    for cmd in (m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_NAV_TAKEOFF):
        assert _acks(fl, cmd) == [mavlink2.MAV_RESULT_ACCEPTED], cmd
    assert w.t_engaged is not None, "guidance never engaged"
    assert [r for r in res.truth if t_arm < r.t_s < t_takeoff and r.armed and r.mode == "GUIDED"]
    sps = of(tlog_messages(tmp_path), "SET_POSITION_TARGET_LOCAL_NED", sent=True)
    assert not [s for s in sps if s.t < t_takeoff]  # nothing while it sat armed on the ground
    assert any(not is_zero(s.msg) for s in sps)
    assert "not in the air" in caplog.text
