"""The identification flight (``mavguide identify --udp``) against the real simulator on loopback.

- a short flight of one axis identifies the simulator's hidden truth, and the offline form on the
  flight's own log directory gives the same numbers (the flight log is a normal daemon log);
- a wind gust pushes the vehicle out of ``identify.box_m``: the excitation stops (zero velocity,
  hold), the daemon stops, the exit code and identify.json say why, ``--write-config`` is untouched;
- SIGINT during the excitation: a clean stop and an "incomplete" report.

A pilot takeover (POSCTL) during the excitation, a decision of the daemon's loop, flies on the
virtual clock: tests/unit/test_identify_loop.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from tests.integration.conftest import REPO, SimHandle, free_udp_port, hover_config, write_toml

TRUTH_K = [1.25, 0.8, 1.4, 0.9]
TRUTH_TAU = [0.65, 0.4, 0.3, 0.25]


def _truth(**truth: Any) -> dict[str, Any]:
    cfg = hover_config(z_m=2.5, auto_disarm_s=0)
    cfg["model"] = {"gain": TRUTH_K, "tau_s": TRUTH_TAU}  # the simulator's truth = [model] × gain_factor
    cfg["truth"].update({"gain_factor": 1.0, "tau_s": TRUTH_TAU, "seed": 4,
                         "noise": {"pos_m": 0.02, "vel_m_s": 0.03, "yaw_rad": 0.005, "yaw_rate_rad_s": 0.02},
                         **truth})
    return cfg


def _daemon_cfg(path: Path, **identify: Any) -> Path:
    return write_toml(path, {"identify": {"axes": ["y"], "step_s": 1.2, "chirp_s": 4.0, "chirp_f0_hz": 0.3,
                                          "settle_s": 0.5, "climb_m": 0.0, **identify}})


def _identify(port: int, cfg: Path, out: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "mavguide", "identify", "--udp", f"127.0.0.1:{port}", "--config", str(cfg),
           "--out", str(out), "--engage", "auto", "--no-plots", *extra]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)


def _until_listening(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> str:
    """The daemon's output up to its "listening on udp" line (its imports and setup done)."""
    assert proc.stdout is not None
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:  # exited
            break
        lines.append(line)
        if "listening on udp" in line:
            return "".join(lines)
    raise AssertionError("the daemon never listened:\n" + "".join(lines))


def _setpoints(tlog: Path) -> list[tuple[float, Any]]:
    conn = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := conn.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        out.append((float(m._timestamp), m))
    return out


def test_flight_identifies_the_truth_and_reads_back(sim_factory: Callable[..., SimHandle],
                                                    tmp_path: Path) -> None:
    port = free_udp_port()
    cfg = _truth()
    # a 30 + 30 ms link: the identified delay is the whole loop; the round trip the daemon logged
    # over TIMESYNC comes out of compensation.actuation_delay_s (the simulator also sends its own
    # TIMESYNC requests, which the daemon answers: they are not the link's round trip)
    cfg["sim"].update({"uplink_delay_s": 0.03, "downlink_delay_s": 0.03, "uplink_jitter_s": 0.0,
                       "downlink_jitter_s": 0.0})
    # the hidden truth is a first-order K, τ on the plain first-order vehicle: PX4's velocity
    # integral (on by default) makes the closed loop what identify fits (K_y 0.88 against the
    # truth's 0.8 here; tests/unit/test_sysid_fit_quality.py)
    cfg["sim"].update({"px4_vel_i_xy": 0.0, "px4_vel_i_z": 0.0})
    sim_factory(config=cfg, udp=("127.0.0.1", port))
    out = tmp_path / "flight"
    vehicle = tmp_path / "vehicle.toml"
    proc = _identify(port, _daemon_cfg(vehicle), out, "--axes", "y", "--write-config", str(vehicle))
    text, _ = proc.communicate(timeout=90)
    assert proc.returncode == 0, text
    rep = json.loads((out / "identify.json").read_text())
    from mavguide.config import load

    y = rep["axes"]["y"]
    assert y["gain"] == pytest.approx(TRUTH_K[1], rel=0.05)
    assert y["tau_s"] == pytest.approx(TRUTH_TAU[1], rel=0.10)
    assert y["delay_s"] == pytest.approx(0.06, abs=0.02)  # the link, within one telemetry period
    assert load(vehicle).compensation.actuation_delay_s < 0.02  # no truth delay: the link taken out
    assert rep["flight"]["complete"] is True
    assert rep["flight"]["aborted"] == ""
    assert load(vehicle).model.gain[1] == pytest.approx(y["gain"], rel=1e-3)  # merged
    # the flight's directory is a normal daemon log: the offline form reads it back, same numbers
    cmd = [sys.executable, "-m", "mavguide", "identify", str(out), "--axes", "y",
           "--out", str(tmp_path / "offline"), "--no-plots"]
    again = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert again.returncode == 0, again.stdout + again.stderr
    y2 = json.loads((tmp_path / "offline" / "identify.json").read_text())["axes"]["y"]
    assert y2["gain"] == pytest.approx(y["gain"], rel=1e-9)
    assert y2["tau_s"] == pytest.approx(y["tau_s"], rel=1e-9)
    assert (out / "guidance.csv").exists()
    assert (out / "summary.json").exists()


def test_box_exit_holds_and_stops(sim_factory: Callable[..., SimHandle], tmp_path: Path) -> None:
    """A 2 m/s eastward gust during the excitation: the vehicle leaves the 1.5 m box."""
    port = free_udp_port()
    out = tmp_path / "flight"
    vehicle = _daemon_cfg(tmp_path / "vehicle.toml", box_m=1.5, amplitude=[0.3, 0.3, 0.3, 0.3])
    before = vehicle.read_text()
    # the daemon first, the vehicle once it listens: the gust is timed on the simulator's clock, so a
    # daemon slow to start (imports under load) must not move the excitation past it
    proc = _identify(port, vehicle, out, "--axes", "y", "--write-config", str(vehicle))
    head = _until_listening(proc)
    sim_factory(config=_truth(gusts=[{"axis": "x", "start_s": 6.0, "duration_s": 4.0, "peak_m_s": 2.0}]),
                udp=("127.0.0.1", port))
    rest, _ = proc.communicate(timeout=90)
    text = head + rest
    assert proc.returncode == 2, text
    assert "left the 1.5 m box" in text
    rep = json.loads((out / "identify.json").read_text())
    assert "left the 1.5 m box" in rep["flight"]["aborted"]
    assert vehicle.read_text() == before  # an aborted flight writes no model
    # from the box exit on the daemon sent zero velocity and yaw rate (2 s of hold at 10 Hz), then stopped
    lines = (out / "guidance.csv").read_text().splitlines()
    head = lines[0].split(",")
    iu = [head.index(k) for k in ("u_x", "u_y", "u_z", "u_psi")]
    abort_rows = [r.split(",") for r in lines[1:] if "identify_abort" in r]
    assert len(abort_rows) >= 15
    assert all(float(r[i]) == 0.0 for r in abort_rows for i in iu)
    sps = [m for _, m in _setpoints(out / "flight.tlog")]
    trailing = 0
    for m in reversed(sps):
        if (m.vx, m.vy, m.vz, m.yaw_rate) != (0.0, 0.0, 0.0, 0.0):
            break
        trailing += 1
    assert trailing >= len(abort_rows)
    assert any((m.vx, m.vy) != (0.0, 0.0) for m in sps)  # it did excite before


def test_sigint_stops_the_flight_cleanly(sim_factory: Callable[..., SimHandle], tmp_path: Path) -> None:
    port = free_udp_port()
    sim_factory(config=_truth(), udp=("127.0.0.1", port))
    out = tmp_path / "flight"
    proc = _identify(port, _daemon_cfg(tmp_path / "vehicle.toml"), out, "--axes", "y")
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not (out / "guidance.csv").exists():
        time.sleep(0.2)
    time.sleep(4.0)  # inside the excitation
    t = time.monotonic()
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=30)
    elapsed = time.monotonic() - t
    assert proc.returncode == 2, text
    assert "incomplete" in text
    rep = json.loads((out / "identify.json").read_text())
    assert rep["flight"]["exit_reason"] == "signal"
    assert rep["flight"]["aborted"] == "daemon exit (signal)"
    (tmp_path / "measured.json").write_text(json.dumps({"sigint_to_exit_s": elapsed}))
    # the last setpoint of the flight is the daemon's zero-velocity stop
    last = _setpoints(out / "flight.tlog")[-1][1]
    assert (last.vx, last.vy, last.vz, last.yaw_rate) == (0.0, 0.0, 0.0, 0.0)
