"""``mavguide --serial DEVICE:BAUD`` end to end over a real pty, and when the device stops taking
bytes (issue 17 item 6).

The daemon opens the slave of a pty pair with pyserial (as a companion wired to TELEM2); a bridge
of this test moves bytes between the pty's master and the real simulator's UDP port, the
vehicle's bytes in arbitrary chunks as a UART delivers them (frames split across reads, which
the daemon must reassemble: no bad frame, more pieces than frames), and stops reading the
master for 12 s mid-flight (the flight controller's side not reading: its
UART buffer full, a busy autopilot), while the telemetry keeps coming in.  The pty's buffer
(about 19 kB) fills and the daemon's writes come back short, then EAGAIN.  Checked: the daemon
kept ticking (no busy loop on EAGAIN: pyserial's write with write_timeout = 0 spun inside the event
loop), every frame reached the reader whole (a short count ignored lost the frame's tail and
corrupted the next), what flight.tlog logs as sent is exactly what the reader got, and what the
full queue dropped is counted in summary.json (``serial``).
"""

from __future__ import annotations

import itertools
import json
import os
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest
from conftest import REPO, start_sim, stop_process, write_toml
from daemon_helpers import BASE_CONFIG, merged
from pymavlink import mavutil

from mavguide.link.codec import MavlinkCodec, mavlink2

STALL_S = 12.0


def _fill(device: str, n_bytes: int) -> None:
    """Write ``n_bytes`` (well below the pty's ~19 kB buffer, so never a partial frame) of whole
    frames of another system (77, not counted by the reader) into the pty from the daemon's side,
    as a second writer: the daemon's own writes (about 2 kB/s) fill the rest within the stall."""
    fd = os.open(device, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
    codec = MavlinkCodec(77, 1)
    try:
        written = 0
        while written < n_bytes:
            written += os.write(fd, codec.encode(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)))
    finally:
        os.close(fd)


def test_a_slow_serial_reader_gets_whole_frames_and_the_daemon_keeps_ticking(tmp_path: Path) -> None:
    pytest.importorskip("serial")
    master_fd, slave_fd = os.openpty()
    tty.setraw(master_fd)  # the master's own line discipline must not touch the bytes either
    device = os.ttyname(slave_fd)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    sim_addr: list[tuple[str, int]] = []
    stop = threading.Event()
    stall = {"from": float("inf"), "to": float("inf")}
    reader = MavlinkCodec(250, 250)  # decodes everything the daemon wrote, as the autopilot would
    got: list[tuple[float, int, int]] = []  # (t, component, msg id) of the daemon's frames received
    chunks = [0]

    def bridge() -> None:
        rng = random.Random(5)
        while not stop.is_set():
            t = time.monotonic()
            reading = not stall["from"] <= t < stall["to"]
            r, _, _ = select.select([master_fd, udp] if reading else [udp], [], [], 0.02)
            if udp in r:
                data, addr = udp.recvfrom(65536)
                sim_addr[:] = [addr]
                i = 0
                while i < len(data):  # as a UART: the bytes arrive in pieces
                    n = rng.randint(1, 40)
                    os.write(master_fd, data[i:i + n])
                    chunks[0] += 1
                    i += n
            if master_fd in r:
                try:
                    data = os.read(master_fd, 4096)
                except OSError:
                    continue
                for m in reader.feed(data, stream=True):
                    got.append((time.monotonic(), m.get_srcComponent(), m.get_msgId()))
                if sim_addr:
                    udp.sendto(data, sim_addr[0])

    th = threading.Thread(target=bridge, daemon=True)
    th.start()
    # 50 Hz setpoints: about 3 kB/s, so the pty's buffer fills within the stall
    # (the simulated PX4's offboard loss after 30 s: the setpoints it misses meanwhile must not end
    # OFFBOARD, or the daemon would stop commanding and stop writing)
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 60.0}, "controller": {"dt_s": 0.02},
                               "service": {"hold_s": 30.0}, "sim": {"offboard_loss_s": 30.0}})
    cfg_path = write_toml(tmp_path / "daemon.toml", cfg)
    err_path = tmp_path / "daemon.stderr"
    logs = tmp_path / "logs"
    sim = None
    with err_path.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mavguide", "--serial", f"{device}:57600", "--config", str(cfg_path),
             "--engage", "auto", "--log-dir", str(logs)],
            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        sim = start_sim(tmp_path / "sim", autopilot="px4", config=cfg, udp=udp.getsockname())
        deadline = time.monotonic() + 30.0
        while "guidance engaged" not in err_path.read_text():
            assert time.monotonic() < deadline, err_path.read_text()
            assert proc.poll() is None, err_path.read_text()
            time.sleep(0.1)
        time.sleep(2.0)
        stall["from"] = time.monotonic()
        stall["to"] = stall["from"] + STALL_S
        _fill(device, 12_000)
        time.sleep(STALL_S + 3.0)
        rc = stop_process(proc, signal.SIGINT, 10.0) and proc.returncode
        time.sleep(0.5)  # the reader takes the rest
    finally:
        stop_process(proc, signal.SIGINT, 5.0)
        stop.set()
        th.join(1.0)
        if sim is not None:
            sim.stop()
        udp.close()
        os.close(master_fd)
        os.close(slave_fd)
    text = err_path.read_text()
    assert rc == 0, text
    assert f"listening on serial {device} at 57600 baud" in text
    assert "guidance engaged" in text
    summary = json.loads((logs / "summary.json").read_text())
    assert summary["vehicle"]["autopilot"] == "px4"
    assert summary["runs"][0]["steps"] >= 30
    assert summary["codec"]["bad"] == 0  # frames split across reads were reassembled
    assert chunks[0] > summary["codec"]["messages"]  # more pieces than frames: really split
    ser = summary["serial"]
    rows = (logs / "guidance.csv").read_text().splitlines()
    head = rows[0].split(",")
    t_wall = [float(r.split(",")[head.index("t_wall_s")]) for r in rows[1:]]
    gaps = [b - a for a, b in itertools.pairwise(t_wall)]
    in_stall = [t for t, _c, _i in got if stall["from"] + 1.0 < t < stall["to"]]
    (tmp_path / "measured.json").write_text(json.dumps({"serial": ser, "max_tick_gap_s": max(gaps),
                                                        "codec_bad_at_reader": reader.stats.bad}))
    print(f"serial {ser}; max tick gap {max(gaps):.3f} s; reader bad {reader.stats.bad}")
    # the device did fill: short writes and EAGAIN, and the queue's decision was taken and counted
    assert ser["would_block"] > 0
    assert ser["short_writes"] > 0
    assert ser["superseded_setpoints"] + ser["dropped_frames"] > 0
    assert in_stall == []  # (the reader really stalled)
    # no busy loop: the daemon kept ticking through the stall (a spin in write() stops the loop)
    assert max(gaps) < 0.5
    # whole frames only: nothing the reader got was cut short ...
    assert reader.stats.bad == 0
    # ... and what the tlog says was sent is what arrived, frame for frame
    sent = []
    conn = mavutil.mavlink_connection(str(logs / "flight.tlog"))
    while (m := conn.recv_match()) is not None:
        if m.get_srcComponent() == 191 and m.get_type() != "BAD_DATA":
            sent.append(m.get_msgId())
    received = [i for _t, c, i in got if c == 191]
    assert sent == received
