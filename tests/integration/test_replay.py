"""A real loopback daemon flight replayed into the same loop on its recorded clock (issue "one loop").

The daemon (``python -m mavguide``) flies ``mavguide-sim`` over loopback UDP with its logs on;
:func:`mavguide.app.replay.replay` feeds the tlog's datagrams at their arrival times and
``loop_events.csv``'s ticks, solve reports (with the measured t_p), heartbeats and tick ends at
their times into a new :class:`~mavguide.link.loop.GuidanceLoop` with a new solver, and must send
what the daemon sent: every SET_POSITION_TARGET_LOCAL_NED field for field (float32 bit for bit),
every frame byte for byte, every guidance.csv row character for character.  Exact, not within a
tolerance: the loop is deterministic in its inputs, and the inputs are the same floats (the
shell reads its clock in whole µs; the logs hold those integers).  The delay compensation
(filter, prediction, link latency from TIMESYNC) and Algorithm 1 are on, so the times matter.
Mid-flight the daemon receives datagrams a tlog cannot delimit (garbage, a truncated frame,
trailing bytes, another companion's frames, from the vehicle's address and from elsewhere):
they go to loop_events.csv's raw rows and are fed back in their place; an edited raw row is a
clear ReplayError.
"""

from __future__ import annotations

import csv
import dataclasses
import shutil
import time
from pathlib import Path

import pytest
from daemon_helpers import flight

from mavguide.app.recorder import tlog_delimits
from mavguide.app.replay import ReplayError, read_events, read_tlog, replay
from mavguide.app.replay import main as replay_main
from mavguide.config import load
from mavguide.link.codec import MavlinkCodec, mavlink2

#: the delay compensation on (filter, prediction, TIMESYNC latency): every time the loop is given
#: moves the commands, so an off-by-a-microsecond replay would not match
COMPENSATED = {"compensation": {"filter": True, "predict": True},
               "controller": {"r_rate_diag": [50.0, 50.0, 500.0, 500.0]}}


def test_replay_of_a_daemon_flight_sends_what_the_daemon_sent(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    beat = MavlinkCodec(1, 191).encode(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
    lpn = MavlinkCodec(1, 1).encode(mavlink2.MAVLink_local_position_ned_message(10**9, 50.0, 0, 0, 0, 0, 0))
    junk = [b"\xfd\x10garbage", lpn[:-3], lpn + b"\x00\x01", b"\x00" * 40, beat]  # none delimitable
    assert not any(tlog_delimits(j) for j in junk)
    with flight(tmp_path, COMPENSATED, autopilot="px4", daemon_args=("--exit-after-finish", "0.5")) as fl:
        fl.engaged()
        for k, j in enumerate(junk):  # while guiding: from the vehicle's address, then from elsewhere
            (fl.relay.inject if k % 2 == 0 else fl.relay.inject_elsewhere)(j)
            time.sleep(0.3)
        rc = fl.daemon.proc.wait(timeout=60)  # a hang guard: the path, then flight.png drawn in-process
    assert rc == 0, fl.daemon.stderr()
    log_dir = fl.daemon.log_dir
    start, events = read_events(log_dir / "loop_events.csv")
    kinds = [e.kind for e in events]
    assert {"tick", "solved", "finish", "heartbeat", "ready", "stop"} <= set(kinds)
    # every datagram the tlog says arrived is the loop's input, at its arrival time in whole µs
    received = [f for f in read_tlog(log_dir / "flight.tlog") if not f.sent]
    raw = [e for e in events if e.kind == "raw"]
    assert [bytes.fromhex(e.text) for e in raw] == junk  # the garbage is in its side record, in order
    assert max(e.rx for e in events) == len(received) + len(raw)

    cfg = load(start["config"])
    res = replay(log_dir, cfg)
    assert res.first_difference() == "", res.first_difference()
    guided = [r for r in res.rows if r[5] == "guide"]
    assert len(guided) > 60  # a whole flight, on the NMPC
    assert res.solves > 60
    assert len(res.setpoints) > 80
    assert res.sent == res.logged
    assert res.setpoints == res.logged_setpoints
    assert res.rows == res.logged_rows

    # the command line says so too (mavguide replay LOG_DIR)
    assert replay_main([str(log_dir), "--config", start["config"]]) == 0
    assert "identical to the flight" in capsys.readouterr().out

    # an edited raw row is a clear error, not a silent different replay
    for what, edit in (("CRC-32", lambda r: {**r, "text": r["text"][:-2] + "00"}),
                       ("out of order", lambda r: {**r, "rx": "0"}),
                       ("not hex", lambda r: {**r, "text": "zz" + r["text"][2:]})):
        bad = tmp_path / f"tampered-{what}"
        shutil.copytree(log_dir, bad)
        with (log_dir / "loop_events.csv").open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        first = next(i for i, r in enumerate(rows) if r["event"] == "raw")
        if what == "out of order":  # every raw row after the first claims to be datagram 0
            rows = [edit(r) if i > first and r["event"] == "raw" else r for i, r in enumerate(rows)]
        else:
            rows[first] = edit(rows[first])
        with (bad / "loop_events.csv").open("w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
            wr.writeheader()
            wr.writerows(rows)
        with pytest.raises(ReplayError, match=what):
            replay(bad, cfg)

    # the comparison has teeth: the same input into a loop whose law differs slightly is caught
    other = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, u_max=0.95))
    assert replay(log_dir, other).first_difference() != ""
