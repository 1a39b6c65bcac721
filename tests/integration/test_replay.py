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
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from daemon_helpers import flight

from mavguide.app.replay import main as replay_main
from mavguide.app.replay import read_events, read_tlog, replay
from mavguide.config import load

#: the delay compensation on (filter, prediction, TIMESYNC latency): every time the loop is given
#: moves the commands, so an off-by-a-microsecond replay would not match
COMPENSATED = {"compensation": {"filter": True, "predict": True},
               "controller": {"r_rate_diag": [50.0, 50.0, 500.0, 500.0]}}


def test_replay_of_a_daemon_flight_sends_what_the_daemon_sent(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    with flight(tmp_path, COMPENSATED, autopilot="px4", daemon_args=("--exit-after-finish", "0.5")) as fl:
        fl.engaged()
        rc = fl.daemon.proc.wait(timeout=30)
    assert rc == 0, fl.daemon.stderr()
    log_dir = fl.daemon.log_dir
    start, events = read_events(log_dir / "loop_events.csv")
    kinds = [e.kind for e in events]
    assert {"tick", "solved", "finish", "heartbeat", "ready", "stop"} <= set(kinds)
    # every datagram the tlog says arrived is the loop's input, at its arrival time in whole µs
    received = [f for f in read_tlog(log_dir / "flight.tlog") if not f.sent]
    assert max(e.rx for e in events) == len(received)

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

    # the comparison has teeth: the same input into a loop whose law differs slightly is caught
    other = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, u_max=0.95))
    assert replay(log_dir, other).first_difference() != ""
