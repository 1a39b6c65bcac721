"""Link set-ups of the daemon where the peer is the point: ``--udp-out HOST:PORT``, the demo, two
vehicles on one port (``--system-id``), signing over UDP, real MAVProxy, a slow serial line
(``--serial`` over a pty: test_daemon_serial.py).

The daemon's decisions about third parties on the link (``--engage pilot``, spoofed ids and a
router restart, a telemetry rate drop, a path far from the vehicle) fly on the virtual clock:
tests/unit/test_flight_third_parties.py."""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, free_udp_port, start_sim, stop_process
from daemon_helpers import BASE_CONFIG, flight, is_zero, merged, start_daemon

from mavguide.link.codec import MavlinkCodec, mavlink2


def test_udp_out_sends_to_a_fixed_address(tmp_path: Path) -> None:
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 5.0}})
    # --listen: the simulator streams only to whoever talks to it, so the daemon must speak first
    sim = start_sim(tmp_path / "sim", autopilot="px4", config=cfg, listen=True)
    try:
        daemon = start_daemon(tmp_path / "daemon", cfg, engage="auto",
                              extra_args=("--udp-out", f"{sim.address[0]}:{sim.address[1]}",
                                          "--exit-after-finish", "0.3"))
        rc = daemon.proc.wait(timeout=60)  # a hang guard: solver build, the PX4 takeoff, 5 s of path, logs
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
        # engaged = vehicle 2 in OFFBOARD after the PX4 takeoff climb (solver prebuild + climb: allow
        # a loaded machine its time; the decision, not the speed, is under test)
        deadline = time.monotonic() + 40.0
        while "guidance engaged" not in daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.1)
        sims[1].client.wait_for("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == 6 << 16,
                                timeout_s=20.0)
        modes = {s.system_id: s.client.latest("HEARTBEAT", 1.5, component=1) for s in sims}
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


def test_signing_key_signs_everything_and_refuses_unsigned_traffic(tmp_path: Path) -> None:
    """Issue 8 item 9: the simulator signs and refuses unsigned input (as ArduPilot/PX4 with
    signing on); the daemon with the same --signing-key flies it, every frame it sends is signed,
    and unsigned frames with the vehicle's ids are refused and counted."""
    keyfile = tmp_path / "key.txt"
    keyfile.write_text("a shared passphrase\n")
    over = {"reference": {"duration_s": 30.0}, "sim": {"signing_key_file": str(keyfile)}}
    from mavguide.link.signing import key_from_text

    with flight(tmp_path, over, daemon_args=("--signing-key", str(keyfile)),
                signing_key=key_from_text(keyfile.read_text())) as fl:
        fl.engaged()
        time.sleep(1.0)
        plain = MavlinkCodec(1, 1)
        for k in range(10):
            fl.relay.inject(plain.encode(mavlink2.MAVLink_local_position_ned_message(
                10**8 + k, 40.0, 40.0, -10.0, 0.0, 0.0, 0.0)))
        time.sleep(1.0)
        assert fl.daemon.stop(signal.SIGINT) == 0
    down = [s.msg for s in fl.relay.seen if not s.up]  # the relay decodes only valid signatures
    assert len(down) > 50
    assert fl.relay._down.stats.bad == 0  # nothing unsigned or wrongly signed from the daemon
    assert any(not is_zero(s.msg) for s in fl.setpoints())  # the signing vehicle took our commands
    summary = fl.daemon.summary()
    assert summary["signing"]["refused"] >= 10
    assert summary["signing"]["good_signature"] > 100
    rows = [r for r in fl.daemon.csv_rows() if r["action"] == "guide"]
    assert max(abs(float(r["x"])) for r in rows) < 10.0  # the unsigned 40 m never used


def test_through_real_mavproxy_with_its_request_data_stream(tmp_path: Path) -> None:
    """sim (ArduCopter) -> real MAVProxy (--master udpin, --out udp to the daemon) -> daemon, as
    the README's command.  Mid-flight MAVProxy restarts: it comes back from a new source port, and
    ~15 s after its start sends REQUEST_DATA_STREAM(ALL, --streamrate 4) to the vehicle it has seen
    (MAVProxy mavproxy.py ``set_stream_rates``: ``msg_period`` is 1/15 Hz, and only vehicles in
    ``vehicle_link_map`` are asked, so the request at its start reaches nobody), which re-applies
    ArduPilot's SR* rates over ours; the daemon re-pins to the new port (after the silence, which
    itself is no rate drop), then sees 4 Hz, re-asserts SET_MESSAGE_INTERVAL and flies on."""
    mavproxy = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
    if not Path(mavproxy).exists():
        # the README's test command installs it: a skip here would let CI pass without the router
        pytest.fail("MAVProxy is not installed: the README's test command installs it "
                    "(pip install --no-deps mavproxy)")
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 40.0},
                               "service": {"hold_s": 8.0, "repin_silence_s": 1.0}})
    daemon = start_daemon(tmp_path / "daemon", cfg, engage="auto")
    master = free_udp_port()

    def start_proxy(n: int) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, mavproxy, f"--master=udpin:127.0.0.1:{master}",
             f"--out=udp:127.0.0.1:{daemon.port}", "--daemon", "--non-interactive", "--nowait",
             f"--state-basedir={tmp_path}", "--streamrate=4"],
            cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=(tmp_path / f"mavproxy{n}.stderr").open("w"))

    proxy = start_proxy(1)
    sim = None
    try:
        sim = start_sim(tmp_path / "sim", autopilot="ardupilot", config=cfg, udp=("127.0.0.1", master))
        deadline = time.monotonic() + 25.0
        while "guidance engaged" not in daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "guidance engaged" in daemon.stderr(), daemon.stderr()
        time.sleep(2.0)
        stop_process(proxy, signal.SIGTERM, 5.0)
        proxy = start_proxy(2)
        t_restart = time.monotonic()
        deadline = t_restart + 24.0
        while "SET_MESSAGE_INTERVAL 50 Hz again" not in daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(1.5)
        assert daemon.stop(signal.SIGINT) == 0
    finally:
        daemon.stop()
        stop_process(proxy, signal.SIGTERM, 5.0)
        if sim is not None:
            sim.stop()
    err = daemon.stderr()
    summary = daemon.summary()
    (tmp_path / "measured.json").write_text(json.dumps({
        "rate_reasserts": summary["companion"]["rate_reasserts"], "repins": summary["link"]["repins"],
        "steps": summary["runs"][0]["steps"]}))
    assert summary["link"]["repins"] == 1, err  # MAVProxy's new source port
    assert summary["companion"]["rate_reasserts"] >= 1, err  # its REQUEST_DATA_STREAM was answered
    # the re-assert answers MAVProxy's periodic request, not the silence of its restart
    stamp = {key: dt.datetime.strptime(re.search(r"^(\S+ \S+) .*" + key, err, re.M).group(1),
                                       "%Y-%m-%d %H:%M:%S,%f")
             for key in ("vehicle address changed", "SET_MESSAGE_INTERVAL 50 Hz again")}
    repin, reassert = stamp["vehicle address changed"], stamp["SET_MESSAGE_INTERVAL 50 Hz again"]
    assert (reassert - repin).total_seconds() >= 5.0, err
    assert err.index("vehicle address changed") < err.rindex("fresh state again: guidance resumes")
    assert summary["final_phase"] == "stopped"
    assert "stopped sending" not in err  # it never gave up


def test_slow_serial_link_the_daemon_fits_its_rates_and_they_arrive(tmp_path: Path) -> None:
    """The simulator's link as a 57600-baud serial line (sim.baud: every frame through PX4's
    transmit buffer at baud/10, its streams scaled to baud/20) and the daemon told the baud
    (service.link_baud): it asks for rates that fit, warns once with the bytes/s, and they arrive
    at those rates through the simulator's real UDP server, never asked for again."""
    over = {"reference": {"duration_s": 30.0}, "sim": {"baud": 57600}, "service": {"link_baud": 57600}}
    with flight(tmp_path, over) as fl:
        fl.engaged()
        time.sleep(4.0)
        t_end = time.monotonic()
        assert fl.daemon.stop(signal.SIGINT) == 0
    err = fl.daemon.stderr()
    assert err.count("the serial link at 57600 baud carries 5760 B/s") == 1
    asked = {int(c.msg.param1): 1e6 / c.msg.param2 for c in fl.relay.messages("COMMAND_LONG", up=False)
             if c.msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL}
    lpn_hz = asked[mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
    assert 5.0 < lpn_hz < 20.0
    lpn = [s.t for s in fl.relay.messages("LOCAL_POSITION_NED", up=True) if t_end - 3.0 <= s.t < t_end]
    assert len(lpn) / 3.0 == pytest.approx(lpn_hz, rel=0.25)
    assert "SET_MESSAGE_INTERVAL" not in err.split("guidance engaged")[-1]  # never asked again
