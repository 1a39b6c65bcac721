"""Forged telemetry timestamps against the real daemon and the real simulator over loopback UDP.

One CRC-valid LOCAL_POSITION_NED from the vehicle's address, 2 m off and 5 s ahead of the
vehicle's clock, in the middle of a flight (what a bad bridge, a replay tool or a spoofer without
signing can send).  Before the vehicle-clock check it was accepted (5 s ahead: the jump check
skipped it as "after a gap"), flown for state_timeout_s (a dash toward the false position), and
every genuine sample after it was "time going backwards" until the reboot detector stopped the
daemon for good.  The true motion comes from the simulator's truth log; measured.json has the
speeds.
"""

from __future__ import annotations

import csv
import json
import signal
import time
from pathlib import Path

import numpy as np
from daemon_helpers import Flight, flight

from mavguide.link.codec import MavlinkCodec, mavlink2


def _truth(fl: Flight) -> dict[str, np.ndarray]:
    """The simulator's truth CSV (``sim_log=True``) as arrays of t_s, x_m, y_m, z_m."""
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


def test_forged_forward_timestamp_mid_flight_is_ignored(tmp_path: Path) -> None:
    over = {"reference": {"duration_s": 30.0}}
    with flight(tmp_path, over, sim_log=True) as fl:
        fl.engaged()
        time.sleep(4.0)
        last = fl.relay.messages("LOCAL_POSITION_NED", up=True, src_comp=1)[-1].msg
        forged = mavlink2.MAVLink_local_position_ned_message(
            last.time_boot_ms + 5000, last.x + 2.0, last.y, last.z, last.vx, last.vy, last.vz)
        fl.relay.inject(MavlinkCodec(1, 1).encode(forged))
        time.sleep(3.0)
        assert fl.daemon.stop(signal.SIGINT) == 0
        fl.sim.stop()
    summary = fl.daemon.summary()
    c = summary["companion"]
    tr = _truth(fl)
    t_sim = last.time_boot_ms / 1000.0  # the simulator's clock: time_boot_ms counts from its start
    before = _speed(tr, t_sim - 3.0, t_sim)
    after = _speed(tr, t_sim, t_sim + 2.0)
    rows = fl.daemon.csv_rows()
    t_ref_guided = [float(r["t_ref_s"]) for r in rows if r["action"] == "guide"]
    (tmp_path / "measured.json").write_text(json.dumps({
        "max_speed_before_m_s": before, "max_speed_after_m_s": after,
        "companion": c, "final_phase": summary["final_phase"],
        "failsafe_reason": summary["failsafe_reason"]}))
    print(f"speed before {before:.2f} m/s, after {after:.2f} m/s; {summary['failsafe_reason']!r}; {c}")
    assert c["reboots"] == 0, summary["failsafe_reason"]
    assert "rebooted" not in summary["failsafe_reason"]
    assert c["time_ahead"] == 1
    assert c["time_backwards"] == 0  # the genuine samples after it were accepted
    assert c["glitches"] == 0
    assert summary["final_phase"] == "stopped"
    assert summary["exit_reason"] == "signal"
    assert max(t_ref_guided) > 6.0, "guidance did not go on after the forged frame (injected at t ~ 4 s)"
    assert after <= before + 0.1  # no dash toward the forged position (0.3 m/s circle)
    xs = np.array([[float(r["x"]), float(r["y"])] for r in rows if r["action"] == "guide"])
    assert np.all(np.isfinite(xs))
