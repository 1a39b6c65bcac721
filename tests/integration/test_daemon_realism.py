"""The daemon against the simulator's realism (issue 8) over loopback UDP, where the real peer is
the point: a telemetry blackout in the relay with a ground station on the simulator's port, a
pilot's own commands, the link latency TIMESYNC measures on real sockets.

The answers that are decisions of the loop alone (estimator resets and glitches, reboots, PX4's
indoor engage sequence, a pilot's mode change) fly on the virtual clock through the same loop and
simulation, PX4 and ArduCopter: tests/unit/test_flight_decisions.py.  What is measured goes to
measured.json.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
from daemon_helpers import flight, is_zero

from mavguide.app.replay import read_tlog
from mavguide.link.codec import MavlinkCodec, mavlink2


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
    # tc1 is on the clock of the setpoints' time_boot_ms: checked on the daemon's own send times (its
    # tlog, whole µs of the loop clock), not the relay's receive times, which a loaded machine skews
    codec = MavlinkCodec(255, 0)
    sent_sp: list[tuple[float, int]] = []
    sent_ans: list[tuple[float, int]] = []
    for rec in read_tlog(fl.daemon.log_dir / "flight.tlog"):
        if not rec.sent:
            continue
        for m in codec.feed(rec.data):
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                sent_sp.append((rec.t_unix_us / 1e6, int(m.time_boot_ms)))
            elif m.get_type() == "TIMESYNC" and m.tc1 != 0:
                sent_ans.append((rec.t_unix_us / 1e6, int(m.tc1)))
    assert len(sent_ans) >= len(v_ans) > 0
    assert sent_sp
    errs = []
    for t_a, tc1 in sent_ans:
        t_sp, boot_ms = min(sent_sp, key=lambda s, t_a=t_a: abs(s[0] - t_a))  # the nearest setpoint
        errs.append(tc1 / 1e6 - (boot_ms + 1e3 * (t_a - t_sp)))  # ms
    # one clock: time_boot_ms truncates to whole ms and is stamped just before its write (the
    # tlog's time), so the typical difference is about a millisecond; another origin would bias
    # every answer by the same amount
    assert abs(float(np.median(errs))) <= 2.0, errs
    assert max(abs(e) for e in errs) <= 25.0, errs
