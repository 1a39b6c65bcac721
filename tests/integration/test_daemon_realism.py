"""The daemon against the simulator's realism (issue 8) over loopback UDP, where the real peer is
the point: the link latency TIMESYNC measures on real sockets.

The answers that are decisions of the loop alone (estimator resets and glitches, reboots, PX4's
indoor engage sequence, a pilot's mode change, ArduCopter's on_lost request after a blackout, a
pilot arming in GUIDED on the ground) fly on the virtual clock through the same loop and
simulation: tests/unit/test_flight_decisions.py, tests/unit/test_flight_third_parties.py.
What is measured goes to measured.json.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
from daemon_helpers import flight

from mavguide.app.replay import read_tlog
from mavguide.link.codec import MavlinkCodec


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
    # The loop clock's origin on the tlog's clock, from the setpoints: each is stamped (time_boot_ms,
    # truncated to whole ms) before it is written, so write - stamp >= origin for every one, and the
    # smallest difference over the flight is the origin to within the quickest write (well under a
    # ms of the hundreds written). A tick's setpoint waits for its solve before the write, so any
    # single one may be late by tens of ms on a loaded machine: only the minimum is used.
    origin_ms = min(1e3 * t - boot_ms for t, boot_ms in sent_sp)
    # each answer's tc1 against its own write on that origin: causal (tc1 is stamped before the write:
    # never later, to within the origin's estimate and the ms truncation) and, typically, at the write
    # (answers go out as their request is read); another clock or origin would shift every one
    errs = [tc1 / 1e6 - (1e3 * t_a - origin_ms) for t_a, tc1 in sent_ans]  # ms
    assert max(errs) <= 1.5, errs
    assert abs(float(np.median(errs))) <= 2.0, errs
