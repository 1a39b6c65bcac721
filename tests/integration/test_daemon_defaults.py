"""The daemon's own defaults, against the real simulator over loopback UDP: a config that names only
its ``[reference]`` (a new user's first file) flies as well over a slow link as over an ideal one,
and the link latency its compensation uses is the one TIMESYNC measures on the real sockets (the
second flight's, 40 ms each way: :func:`_check_timesync`). The defaults are the safe ones (telemetry
filter, delay prediction, input-rate weights, ``mavguide/config.py``); the paper's settings are
``profile = "paper"`` and fly only the section-5 scenarios. Before, the code's defaults were the
paper's: over a 40 ms link each way this circle flew with an input total variation 22× and a
position RMSE 7.3× those without latency (TV 363 vs 16, RMSE 0.046 vs 0.0064 m, one 20 s flight each
on a loaded machine); with the safe defaults 1.2× and 2.4× (TV 12.5 vs 10.2, RMSE 0.021 vs 0.0089
m). The figures go to measured.json. What is asserted holds also on a starved machine (one run here:
27 late solves and 3 stale ticks in the 40 ms flight, RMSE 5× yet TV 1.07×): the commands stay as
smooth as without the delay (the old defaults oscillate), and both flights stay on the path. The
RMSE ratio belongs to the virtual-clock version of this flight, where load plays no part.

The flights are 10 s of path (were 20 s): the assertions do not need the length. The old defaults'
oscillation is there from the start: on the virtual clock (``VirtualFlight``, this config)
``profile = "paper"`` over the 40 ms link flies TV 166 against 4.0 without latency in 10 s (351 vs 4.0 in 20
s), 27× the bound, while the defaults fly 5.0 vs 4.6 (5.1 vs 4.7 in 20 s: the TV is the engage's,
both lengths); the second half's RMSE is the engage transient's tail, 0.017 m in 10 s against 0.004
m in 20 s on the virtual clock (0.017 / 0.018 m on the wall clock, load 3.3), a sixth of the bound.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from conftest import start_sim
from daemon_helpers import Daemon, Relay, start_daemon

from mavguide.app.replay import read_tlog
from mavguide.link.codec import MavlinkCodec

#: the whole daemon config: a 1 m circle at 0.2 m/s starting 1.5 m above the engage point, 10 s
REFERENCE: dict[str, Any] = {"path": "circle", "center_m": [-1.0, 0.0, 1.5], "radius_m": [1.0, 1.0],
                             "speed": 0.2, "origin": "engage", "duration_s": 10.0}
SIM: dict[str, Any] = {"auto_disarm_s": 0.0, "ekf_noise_pos_m": 0.0, "uplink_jitter_s": 0.0,
                       "downlink_jitter_s": 0.0}


def _fly(workdir: Path, link_s: float) -> tuple[dict[str, Any], Daemon, Relay]:
    """One flight of the reference-only config against the simulator with ``link_s`` each way:
    TV of the commands sent over the guided ticks, position RMSE over the second half (the
    summary's), fallbacks, stale ticks; and the daemon and the relay, for their records."""
    daemon = start_daemon(workdir / "daemon", {"reference": REFERENCE}, engage="auto",
                          extra_args=("--exit-after-finish", "1"))
    relay = Relay(("127.0.0.1", daemon.port))
    sim = None
    try:
        sim = start_sim(workdir / "sim", config={"sim": {**SIM, "uplink_delay_s": link_s,
                                                         "downlink_delay_s": link_s}},
                        udp=("127.0.0.1", relay.port))
        daemon.proc.wait(timeout=REFERENCE["duration_s"] + 60.0)
    finally:
        daemon.stop()
        if sim is not None:
            sim.stop()
        relay.close()
    assert daemon.proc.returncode == 0, daemon.stderr()
    rows = [r for r in daemon.csv_rows() if r["action"] == "guide"]
    u = np.array([[float(r[k]) for k in ("u_x", "u_y", "u_z", "u_psi")] for r in rows])
    u = u[np.all(np.isfinite(u), axis=1)]
    summary = daemon.summary()
    run = summary["runs"][0]
    return {"tv": float(np.sum(np.abs(np.diff(u, axis=0)))), "rmse_pos_m": float(run["rmse_pos_m"]),
            "fallback_steps": int(run["fallback_steps"]), "guided_ticks": len(rows),
            "t_ref_max_s": max(float(r["t_ref_s"]) for r in rows),
            "stale_ticks": sum(r["phase"] == "stale" for r in daemon.csv_rows()),
            "exit_reason": summary["exit_reason"], "timesync": summary["timesync"]}, daemon, relay


def _check_timesync(daemon: Daemon, relay: Relay, link_s: float) -> None:
    """A round trip of ``link_s`` each way (the simulator's link delays, no jitter) is measured by
    the daemon's TIMESYNC requests, answered as PX4 answers them; the measured one-way latency never
    comes out below the link's own delay (it cannot be faster than the link).  The vehicle's own
    10 Hz requests are answered with the daemon's time."""
    ts = daemon.summary()["timesync"]
    assert ts["answers"] >= 3
    assert ts["one_way_ms"] >= 1e3 * link_s - 1.0  # the link's delay (timer resolution aside), never less
    down = relay.messages("TIMESYNC", up=False)
    up = relay.messages("TIMESYNC", up=True)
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
    for rec in read_tlog(daemon.log_dir / "flight.tlog"):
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


def test_a_config_naming_only_its_reference_flies_as_well_over_a_40_ms_link(tmp_path: Path) -> None:
    ideal, _, _ = _fly(tmp_path / "ideal", 0.0)
    slow, slow_daemon, slow_relay = _fly(tmp_path / "slow", 0.04)
    (tmp_path / "measured.json").write_text(json.dumps({"ideal": ideal, "link_40ms": slow}))
    # TIMESYNC on the slow link (once a flight of its own, 20 ms each way)
    _check_timesync(slow_daemon, slow_relay, 0.04)
    for f in (ideal, slow):
        assert f["exit_reason"] == "flight finished"
        assert f["t_ref_max_s"] >= REFERENCE["duration_s"] - 0.2  # the whole path flown
        assert f["rmse_pos_m"] < 0.1  # on the 1 m circle: a tenth of its radius
    # the commands stay about as smooth as without the delay: no oscillation of the loop
    assert slow["tv"] <= 1.5 * ideal["tv"], (slow, ideal)
