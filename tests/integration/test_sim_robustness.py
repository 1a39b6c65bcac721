"""mavguide-sim under garbage input, its command line and its clean shutdown; and the
repeatability of its truth trajectory."""

from __future__ import annotations

import csv
import random
import signal
import subprocess
import sys
import threading
import time

import pytest

from mavguide.link.codec import MavlinkCodec
from mavguide.link.codec import mavlink2 as m

REPO_ARGS = [sys.executable, "-m", "mavguide_sim"]


def garbage_datagrams(rng: random.Random) -> list[bytes]:
    """Random bytes, truncated frames, bad CRCs, wrong-length payloads, lone magic bytes."""
    codec = MavlinkCodec(66, 1)
    good = codec.encode(m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    out = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(20)]
    out += [good[: rng.randint(1, len(good) - 1)] for _ in range(20)]  # truncated
    for _ in range(20):
        bad = bytearray(good)
        bad[-1] ^= 0xFF  # bad CRC
        out.append(bytes(bad))
        flipped = bytearray(good)
        flipped[rng.randint(10, len(good) - 3)] ^= 1 << rng.randint(0, 7)  # corrupted payload
        out.append(bytes(flipped))
    out += [b"\xfd", b"\xfe", b"\xfd\xff" + b"\x00" * 8, b""]
    return out


def test_garbage_flood_does_not_disturb_the_streams(px4_sim):
    flood = px4_sim.new_client(system_id=66)
    rng = random.Random(7)
    pool = garbage_datagrams(rng)
    stop = threading.Event()
    sent = [0]

    def run_flood() -> None:
        nxt = time.monotonic()
        while not stop.is_set():
            flood.send_raw(rng.choice(pool))
            sent[0] += 1
            nxt += 1.0 / 400.0  # 400 datagrams per second
            time.sleep(max(0.0, nxt - time.monotonic()))

    th = threading.Thread(target=run_flood, daemon=True)
    th.start()
    try:
        got = px4_sim.client.collect(3.0, ["LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT"])
    finally:
        stop.set()
        th.join()
    assert sent[0] > 1000
    lpn = [t for t, x in got if x.get_type() == "LOCAL_POSITION_NED"]
    att = [t for t, x in got if x.get_type() == "ATTITUDE"]
    assert (len(lpn) - 1) / (lpn[-1] - lpn[0]) == pytest.approx(30.0, rel=0.2)
    assert (len(att) - 1) / (att[-1] - att[0]) == pytest.approx(50.0, rel=0.2)
    assert not any(x.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED for _, x in got if x.get_type() == "HEARTBEAT")
    # still answering commands afterwards
    assert px4_sim.client.command_long(m.MAV_CMD_REQUEST_MESSAGE, 0).result == m.MAV_RESULT_ACCEPTED
    assert px4_sim.proc.poll() is None
    flood.close()
    assert px4_sim.stop() == 0
    assert "bad dropped" in px4_sim.stderr()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_cleanly(sim_factory, sig):
    sim = sim_factory(autopilot="ardupilot", log=True)
    sim.client.collect(0.3)
    assert sim.stop(sig) == 0
    assert "Traceback" not in sim.stderr()
    with open(sim.log_path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:2] == ["t_s", "x_m"]
    assert len(rows) > 20  # 100 Hz rows were flushed on exit


def test_listen_mode_answers_whoever_talks(sim_factory):
    sim = sim_factory(autopilot="px4", listen=True)
    assert "(whoever talks to it)" in sim.start_line
    other = sim.new_client(system_id=77)
    other.heartbeat()
    hb = other.wait_for("HEARTBEAT", lambda h: h.get_srcComponent() == 1, 2.0)
    assert hb.autopilot == m.MAV_AUTOPILOT_PX4
    assert other.arm().result == m.MAV_RESULT_ACCEPTED
    other.close()


def test_start_line_is_the_only_stdout(sim_factory):
    sim = sim_factory(autopilot="px4")
    sim.client.collect(0.5)
    sim.stop()
    rest = sim.proc.stdout.read() if sim.proc.stdout else ""
    assert sim.start_line.startswith("mavguide-sim: px4 system 1 on udp 127.0.0.1:")
    assert rest == ""


@pytest.mark.parametrize(("args", "needle"), [
    (["--udp", "nonsense"], "HOST:PORT"),
    (["--system-id", "0"], "system-id"),
    (["--config", "/nonexistent/sim.toml"], "not found"),
])
def test_bad_command_lines_exit_2(args, needle):
    r = subprocess.run([*REPO_ARGS, *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert needle in r.stderr
    assert r.stdout == ""


def test_bad_config_key_is_named(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[sim]\nphysics_rate_hz = 10.0\n")
    r = subprocess.run([*REPO_ARGS, "--config", str(cfg)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "sim.physics_rate_hz" in r.stderr


def test_same_seed_same_truth_trajectory(sim_factory):
    # no commands over the network: gusts, noise and a scripted pilot event only, so the
    # fixed-step truth must repeat exactly, run after run
    cfg = {
        "sim": {"start_on_ground": False, "pilot_mode_events": [[1.0, "AUTO.LAND"]]},
        "truth": {
            "initial_state": [0.5, -0.5, 1.5, 0.3, 0.0, 0.0, 0.0, 0.0],
            "noise": {"pos_m": 0.05, "vel_m_s": 0.05},
            "gusts": [{"axis": "x", "start_s": 0.2, "duration_s": 1.0, "peak_m_s": 0.6}],
        },
    }
    runs = []
    for _ in range(2):
        sim = sim_factory(autopilot="px4", config=cfg, seed=3, log=True)
        sim.client.collect(2.5)
        sim.stop()
        with open(sim.log_path, newline="") as fh:
            runs.append(list(csv.reader(fh))[1:])
    n = min(len(runs[0]), len(runs[1]))
    assert n > 200
    assert runs[0][:n] == runs[1][:n]
    xs = [float(r[1]) for r in runs[0][:n]]
    assert max(xs) - min(xs) > 0.05  # the gust really moved it (the test can see a difference)
    assert runs[0][n - 1][16] == "AUTO.LAND"
