"""Link set-ups of the daemon: ``--engage pilot`` (the default) and ``--udp-out HOST:PORT``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO, start_sim
from daemon_helpers import BASE_CONFIG, flight, is_zero, merged, start_daemon

from mavguide.link.codec import mavlink2


def test_pilot_engage_streams_hold_until_the_pilot_selects_offboard(tmp_path: Path) -> None:
    with flight(tmp_path, {"reference": {"duration_s": 30.0}}, engage="pilot") as fl:
        fl.relay.wait_for(lambda s: not s.up and s.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED",
                          10.0, "the hold stream")
        time.sleep(1.5)
        assert "guidance engaged" not in fl.daemon.stderr()
        pilot = fl.sim.client  # a ground station on the simulator's own port
        assert pilot.arm().result == mavlink2.MAV_RESULT_ACCEPTED
        t_mode = time.monotonic()
        # OFFBOARD is accepted only because the daemon's hold stream is already there (PX4 rule)
        assert pilot.set_mode_px4(6).result == mavlink2.MAV_RESULT_ACCEPTED
        fl.engaged(timeout_s=5.0)
        time.sleep(3.0)
        assert fl.daemon.stop(signal.SIGINT) == 0
    sps = fl.setpoints()
    before = [s for s in sps if s.t < t_mode]
    assert len(before) >= 15
    assert all(is_zero(s.msg) for s in before)
    assert any(not is_zero(s.msg) for s in sps if s.t > t_mode)
    # in pilot mode the daemon never arms or switches modes itself
    cmds = {s.msg.command for s in fl.relay.messages("COMMAND_LONG", up=False)}
    assert cmds == {mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL}


def test_udp_out_sends_to_a_fixed_address(tmp_path: Path) -> None:
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 5.0}})
    # --listen: the simulator streams only to whoever talks to it, so the daemon must speak first
    sim = start_sim(tmp_path / "sim", autopilot="px4", config=cfg, listen=True)
    try:
        daemon = start_daemon(tmp_path / "daemon", cfg, engage="auto",
                              extra_args=("--udp-out", f"{sim.address[0]}:{sim.address[1]}",
                                          "--exit-after-finish", "0.3"))
        rc = daemon.proc.wait(timeout=25)
    finally:
        sim.stop()
    assert rc == 0, daemon.stderr()
    summary = daemon.summary()
    assert summary["vehicle"]["autopilot"] == "px4"
    assert summary["runs"][0]["steps"] >= 45
    assert summary["companion"]["local_position"] > 100


def test_demo_flies_the_scenario_and_writes_everything(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "mavguide", "demo", "--scenario", "circle", "--duration", "4",
         "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "guiding" in proc.stdout   # the one-line progress display
    assert "rmse_pos_m" in proc.stdout
    for name in ("flight.tlog", "guidance.csv", "summary.json", "flight.png", "truth.csv"):
        assert (out / name).stat().st_size > 0, name
    run = json.loads((out / "summary.json").read_text())["runs"][0]
    assert run["steps"] >= 35


def test_system_id_picks_the_vehicle_when_several_talk(tmp_path: Path) -> None:
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 30.0}})
    daemon = start_daemon(tmp_path / "daemon", cfg, engage="auto", extra_args=("--system-id", "2"))
    sims = []
    try:
        for sysid in (1, 2):  # both stream to the daemon's port
            sims.append(start_sim(tmp_path / f"sim{sysid}", autopilot="px4", config=cfg, system_id=sysid,
                                  udp=("127.0.0.1", daemon.port)))
        deadline = time.monotonic() + 12.0
        while "guidance engaged" not in daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)
        modes = {s.system_id: s.client.latest("HEARTBEAT") for s in sims}
        assert daemon.stop(signal.SIGINT) == 0
    finally:
        daemon.stop()
        for s in sims:
            s.stop()
    assert "vehicle: system 2" in daemon.stderr()
    assert "guidance engaged" in daemon.stderr()
    armed = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert modes[2].custom_mode == 6 << 16
    assert modes[2].base_mode & armed
    assert not modes[1].base_mode & armed  # the other vehicle was left alone
    summary = daemon.summary()
    assert summary["vehicle"]["system_id"] == 2
    assert summary["companion"]["foreign"] > 50  # system 1's telemetry, ignored
