"""``mavguide identify`` offline form: log readers (a third-party tlog, a ULog), bad logs, outputs, CLI.

The tlog is written the way MAVProxy writes one (``struct('>Q', t_us) + msg.pack(mav)`` per
message, pymavlink's MAVLink 2 classes, a GCS as sysid 255) from an ArduCopter-like vehicle
whose physics is written here in FRD, independently of mavguide's frames module.  The ULog is a
small fixture written by this file (the ULog format spec: header, B, F, A, D messages) and read
back by the real pyulog.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavguide.app import cli
from mavguide.app.identify import (
    merge_keys,
    merge_model,
    read_log,
    read_logs,
    run_offline,
)
from mavguide.config import ConfigError, ModelParams, load
from mavguide.control.sysid import MixedVehiclesError, NoCommandsError, SysidError

TRUE_K = (1.2, 0.9, 1.1)  # forward, right (= left), down (= up)
TRUE_TAU = (0.5, 0.35, 0.3)
YAW_NED = 0.7  # the vehicle faces 40° east of north: LOCAL_NED commands must be rotated


def _chirp_doublet(t: float, amp: float, t0: float) -> float:
    s = t - t0
    if s < 0.0:
        return 0.0
    if s < 2.0:
        return amp
    if s < 4.0:
        return -amp
    if s < 6.0:
        return 0.0
    s -= 6.0
    if s < 12.0:
        return amp * math.sin(2 * math.pi * (0.2 * s + 0.5 * (1.3 / 12.0) * s * s))
    return 0.0


def write_third_party_tlog(path: Path, *, loiter: tuple[float, float] = (20.0, 26.0),
                           second_vehicle: bool = False, duration_s: float = 60.0,
                           timesync_rtt_s: float | None = None, cmd_delay_s: float = 0.0,
                           vehicle_timesync: bool = False) -> None:
    """An ArduCopter (GUIDED = mode 4) flown by a GCS with LOCAL_NED velocity setpoints at 10 Hz.

    Axis excitation: forward 2..20 s, right 28..46 s, up 46..60 s (heading-frame commands the GCS
    rotates into NED itself).  During ``loiter`` the pilot switched to LOITER: the GCS keeps
    sending, the vehicle ignores it and holds (brakes to zero with τ = 0.2 s).
    """
    fh = path.open("wb")
    veh = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    veh2 = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    companion = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    t_unix0 = 1.7e9

    def put(t: float, msg: object, mav: mavlink2.MAVLink) -> None:
        fh.write(struct.pack(">Q", int((t_unix0 + t) * 1e6)) + msg.pack(mav))  # type: ignore[attr-defined]

    dt = 0.01
    state = np.zeros(3)  # forward, right, down (FRD heading frame), m/s
    cmd_frd = np.zeros(3)
    in_flight: list[tuple[float, np.ndarray]] = []  # commands on their way (cmd_delay_s)
    rng = np.random.default_rng(5)
    c, s = math.cos(YAW_NED), math.sin(YAW_NED)
    for k in range(int(duration_s / dt)):
        t = k * dt
        guided = not (loiter[0] <= t < loiter[1])
        mode = 4 if guided else 5
        if k % 100 == 0:
            put(t, mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, 3, 217, mode, 4, 3), veh)
            put(t, mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, 8, 0, 0, 0, 3), gcs)
            put(t, mavlink2.MAVLink_extended_sys_state_message(0, 2), veh)  # IN_AIR
            if timesync_rtt_s is not None:  # the logger's TIMESYNC request and the vehicle's answer
                put(t, mavlink2.MAVLink_timesync_message(0, k), gcs)
                put(t + timesync_rtt_s, mavlink2.MAVLink_timesync_message(int(t * 1e9) + 1, k), veh)
        if k % 10 == 0 and vehicle_timesync:
            put(t, mavlink2.MAVLink_timesync_message(0, int(t * 1e9) + 7), veh)
            put(t + 0.001, mavlink2.MAVLink_timesync_message(int(t * 1e9) + 99, int(t * 1e9) + 7), companion)
        if k % 10 == 0:
            fwd = _chirp_doublet(t, 0.5, 2.0)
            right = _chirp_doublet(t, 0.5, 28.0) if t < 46.0 else 0.0
            up = _chirp_doublet(t, 0.4, 46.0)
            v_n, v_e = fwd * c - right * s, fwd * s + right * c
            mask = 0b0000_1001_1100_0111 | (1 << 11)  # velocity only; yaw and yaw rate ignored
            put(t, mavlink2.MAVLink_set_position_target_local_ned_message(
                int(t * 1e3), 1, 1, 1, mask, 0, 0, 0, v_n, v_e, -up, 0, 0, 0, 0, 0), gcs)
            if guided:
                # the vehicle receives it (cmd_delay_s later) and rotates it back into its heading frame
                in_flight.append((t + cmd_delay_s, np.array([v_n * c + v_e * s, -v_n * s + v_e * c, -up])))
        while in_flight and in_flight[0][0] <= t + 1e-9:
            cmd_frd = in_flight.pop(0)[1]
        # exact zero-order-hold step of the first-order lag (the command holds over dt)
        if guided:
            target, decay = np.array(TRUE_K) * cmd_frd, np.exp(-dt / np.array(TRUE_TAU))
        else:
            target, decay = np.zeros(3), np.full(3, math.exp(-dt / 0.2))
        state = target + (state - target) * decay
        if k % 2 == 0:
            noisy = state + rng.normal(0.0, 0.02, 3)
            vn = noisy[0] * c - noisy[1] * s
            ve = noisy[0] * s + noisy[1] * c
            lpn = mavlink2.MAVLink_local_position_ned_message
            put(t + 0.001, lpn(int(t * 1e3), 0, 0, -3, vn, ve, noisy[2]), veh)
            put(t + 0.001, mavlink2.MAVLink_attitude_message(int(t * 1e3), 0, 0, YAW_NED, 0, 0, 0), veh)
            if second_vehicle:
                put(t + 0.002, lpn(int(t * 1e3), 5, 5, -3, 0, 0, 0), veh2)
    fh.close()


@pytest.fixture(scope="module")
def tlog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("tlog") / "mavproxy.tlog"
    write_third_party_tlog(p)
    return p


def test_third_party_tlog_recovers_the_vehicle(tlog: Path, tmp_path: Path) -> None:
    report = run_offline([tlog], tmp_path / "out", axes=("x", "y", "z", "yaw"))
    for i, a in enumerate("xyz"):
        f = report.fits[a]
        assert f.gain == pytest.approx(TRUE_K[i], rel=0.03), a
        assert f.tau_s == pytest.approx(TRUE_TAU[i], rel=0.06), a
        assert f.delay_s < 0.03
    # the GCS ignored the yaw rate (type_mask bit 11): yaw is not identified, and says why
    assert "yaw" in report.errors
    assert "no yaw commands" in report.errors["yaw"]
    assert report.vehicle == "system 1 (ardupilot)"
    out = tmp_path / "out"
    snippet = (out / "model.toml").read_text()
    import tomllib

    assert tomllib.loads(snippet)["model"]["gain"][0] == pytest.approx(report.fits["x"].gain, rel=1e-3)
    data = json.loads((out / "identify.json").read_text())
    assert data["axes"]["x"]["samples"] > 500
    for a in "xyz":
        assert (out / f"identify_{a}.png").stat().st_size > 10_000


def test_commands_outside_guided_are_not_used(tmp_path: Path) -> None:
    """The LOITER stretch (commands sent, vehicle braking) must not bias the fit: moved into the
    excitation of the forward axis it would, if the reader used it."""
    p = tmp_path / "loiter.tlog"
    write_third_party_tlog(p, loiter=(8.0, 14.0))
    d = read_log(p)
    assert not np.any((d.cmd_t_s - d.start_s > 8.0 + 1.0) & (d.cmd_t_s - d.start_s < 14.0 - 1.0))
    report = run_offline([p], tmp_path / "out", axes=("x",), plots=False)
    assert report.fits["x"].gain == pytest.approx(TRUE_K[0], rel=0.05)


def test_mixed_vehicles_need_a_system_id(tmp_path: Path) -> None:
    p = tmp_path / "two.tlog"
    write_third_party_tlog(p, second_vehicle=True, duration_s=25.0)
    with pytest.raises(MixedVehiclesError, match="--system-id"):
        read_log(p)
    d = read_log(p, system_id=1)
    assert d.vehicle.startswith("system 1")
    with pytest.raises(SysidError, match="no telemetry from system 7"):
        read_log(p, system_id=7)


def test_window_selects_an_axis(tlog: Path, tmp_path: Path) -> None:
    report = run_offline([tlog], tmp_path / "w", window_s=(27.0, 46.0), plots=False)
    assert set(report.fits) == {"y"}  # only the right/left excitation moves inside the window
    assert report.fits["y"].gain == pytest.approx(TRUE_K[1], rel=0.03)


# --------------------------------------------------------------------------- ULog


def _ulog_fixture(path: Path, duration_s: float = 30.0) -> None:
    """A PX4-like ULog: OFFBOARD (nav_state 14) from 1 s, trajectory_setpoint (NED velocities,
    yawspeed) at 20 Hz, vehicle_local_position at 50 Hz, vehicle_angular_velocity at 100 Hz."""
    formats = {
        "trajectory_setpoint":
            "uint64_t timestamp;float[3] position;float[3] velocity;float yaw;float yawspeed;",
        "vehicle_local_position": "uint64_t timestamp;float vx;float vy;float vz;float heading;",
        "vehicle_angular_velocity": "uint64_t timestamp;float[3] xyz;",
        "vehicle_status": "uint64_t timestamp;uint8_t nav_state;uint8_t[7] _padding0;",
    }
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += struct.pack("<HB", 40, ord("B")) + bytes(16) + struct.pack("<3Q", 0, 0, 0)

    def msg(kind: str, payload: bytes) -> None:
        out.extend(struct.pack("<HB", len(payload), ord(kind)) + payload)

    for name, fields in formats.items():
        msg("F", f"{name}:{fields}".encode())
    ids = {name: i for i, name in enumerate(formats)}
    for name, i in ids.items():
        msg("A", struct.pack("<BH", 0, i) + name.encode())
    k_fwd, tau_fwd, k_yaw, tau_yaw, yaw0 = 1.3, 0.45, 0.85, 0.22, -1.2
    dt = 0.005
    fwd = 0.0
    r = 0.0
    yaw = yaw0
    cmd = (0.0, 0.0)
    rng = np.random.default_rng(2)
    nan = math.nan
    for k in range(int(duration_s / dt)):
        t = k * dt
        us = int(t * 1e6) + 1000
        if k % 200 == 0:
            msg("D", struct.pack("<HQB7x", ids["vehicle_status"], us, 14 if t >= 1.0 else 4))
        if k % 10 == 0:
            c_f = _chirp_doublet(t, 0.6, 1.5)
            c_r = _chirp_doublet(t, 0.5, 1.5)  # yaw rate excited with the same shape (rad/s, CCW)
            vn, ve = c_f * math.cos(yaw), c_f * math.sin(yaw)
            msg("D", struct.pack("<HQ8f", ids["trajectory_setpoint"], us, nan, nan, nan, vn, ve, 0.0, nan,
                                 -c_r))
            # PX4 holds the inertial velocity setpoint: the heading-frame command follows the yaw
            cmd = (c_f, c_r)
        fwd += dt * (k_fwd * cmd[0] - fwd) / tau_fwd
        r += dt * (k_yaw * cmd[1] - r) / tau_yaw
        yaw -= dt * r  # NED heading turns clockwise: r (CCW) decreases it
        if k % 4 == 0:
            v = fwd + rng.normal(0, 0.02)
            msg("D", struct.pack("<HQ4f", ids["vehicle_local_position"], us, v * math.cos(yaw),
                                 v * math.sin(yaw), 0.0, math.remainder(yaw, 2 * math.pi)))
        if k % 2 == 0:
            msg("D", struct.pack("<HQ3f", ids["vehicle_angular_velocity"], us, 0.0, 0.0,
                                 -r + rng.normal(0, 0.02)))
    path.write_bytes(bytes(out))


def test_ulog_through_pyulog(tmp_path: Path) -> None:
    pytest.importorskip("pyulog")
    p = tmp_path / "flight.ulg"
    _ulog_fixture(p)
    report = run_offline([p], tmp_path / "out", axes=("x", "yaw"), plots=False)
    assert report.fits["x"].gain == pytest.approx(1.3, rel=0.05)
    assert report.fits["x"].tau_s == pytest.approx(0.45, rel=0.1)
    assert report.fits["yaw"].gain == pytest.approx(0.85, rel=0.03)
    assert report.fits["yaw"].tau_s == pytest.approx(0.22, rel=0.06)
    assert report.vehicle == "PX4 (ULog)"


# --------------------------------------------------------------------------- bad logs


@pytest.mark.parametrize(("name", "content", "match"), [
    ("random.tlog", np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes(),
     "LOCAL_POSITION_NED"),
    ("empty.tlog", b"", "LOCAL_POSITION_NED"),
    ("random.ulg", b"not a ulog at all" * 10, "cannot read as a ULog"),
    ("bad.csv", b"a,b,c\n1,2,3\n", "not a guidance.csv"),
    ("notes.txt", b"hello", "unknown log type"),
])
def test_bad_logs_give_a_clear_error(tmp_path: Path, name: str, content: bytes, match: str) -> None:
    if name.endswith(".ulg"):
        pytest.importorskip("pyulog")
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(SysidError, match=match):
        read_logs([p])


def test_truncated_tlog_still_reads(tlog: Path, tmp_path: Path) -> None:
    p = tmp_path / "cut.tlog"
    data = tlog.read_bytes()
    p.write_bytes(data[: len(data) // 2 + 7])  # cut inside a frame
    d = read_log(p)
    assert d.cmd_t_s.size > 50


def test_log_without_commands(tmp_path: Path) -> None:
    p = tmp_path / "nocmd.tlog"
    fh = p.open("wb")
    veh = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(200):
        t = 1.7e9 + k * 0.02
        for m in (mavlink2.MAVLink_heartbeat_message(2, 12, 0, 6 << 16, 4, 3),
                  mavlink2.MAVLink_local_position_ned_message(k * 20, 0, 0, 0, 0, 0, 0),
                  mavlink2.MAVLink_attitude_message(k * 20, 0, 0, 0, 0, 0, 0)):
            fh.write(struct.pack(">Q", int(t * 1e6)) + m.pack(veh))
    fh.close()
    with pytest.raises(NoCommandsError, match="no velocity setpoints"):
        read_log(p)


def test_cli_reports_errors_without_a_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "missing.tlog"
    assert cli.main(["identify", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert "no such log file" in capsys.readouterr().err
    assert cli.main(["identify", str(missing), "--out", str(tmp_path / "o"), "--axes", "x,q"]) == 2
    assert "unknown axis q" in capsys.readouterr().err
    assert cli.main(["identify", str(missing), "--out", str(tmp_path / "o"), "--window", "5:2"]) == 2
    assert "START < END" in capsys.readouterr().err


def test_cli_write_config_merges_the_model(tlog: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text("# my vehicle\n[model]\ngain = [1.0, 1.0, 1.0, 1.0]  # placeholder\n"
                   "tau_s = [0.5, 0.5, 0.5, 0.5]\n\n[controller]\nu_max = 1.5\n")
    rc = cli.main(["identify", str(tlog), "--out", str(tmp_path / "o"), "--write-config", str(cfg),
                   "--no-plots", "--axes", "y,yaw"])
    assert rc == 1  # yaw was not identified: the exit code says so
    c = load(cfg)
    assert c.model.gain[1] == pytest.approx(TRUE_K[1], rel=0.03)
    assert c.model.tau_s[1] == pytest.approx(TRUE_TAU[1], rel=0.06)
    assert c.model.gain[0] == 1.0  # not asked for: kept
    assert c.model.gain[3] == 1.0
    assert c.model.tau_s[3] == 0.5
    assert c.controller.u_max == 1.5
    # the delay goes to the estimator's prediction (the section was added; link latency unset: 0)
    assert 0.0 <= c.compensation.actuation_delay_s < 0.03
    text = cfg.read_text()
    assert text.startswith("# my vehicle")
    assert "# placeholder" in text


def test_merge_keys_replaces_in_place_and_keeps_comments() -> None:
    text = ("[model]  # mine\ngain = [1, 1, 1, 1]  # old\n[compensation]\nfilter = true\n"
            "actuation_delay_s = 0.0   # set by identify\n[[obstacles]]\ncenter_m = [1.0, 2.0, 3.0]\n")
    merged = merge_keys(text, {"model": {"gain": [2, 2, 2, 2]}, "compensation": {"actuation_delay_s": 0.045}})
    assert "gain = [2, 2, 2, 2]  # old" in merged
    assert "actuation_delay_s = 0.045  # set by identify" in merged
    assert merged.count("[compensation]") == 1
    assert "filter = true" in merged
    assert "center_m = [1.0, 2.0, 3.0]" in merged
    with pytest.raises(ConfigError, match="out of range"):
        merge_keys(text, {"compensation": {"actuation_delay_s": 5.0}})  # validated as a whole config


def test_merge_model_adds_a_missing_section() -> None:
    merged = merge_model("[controller]\nu_max = 2.0\n", (1.1, 1.2, 1.3, 1.4), (0.1, 0.2, 0.3, 0.4))
    import tomllib

    d = tomllib.loads(merged)
    assert d["model"]["gain"] == [1.1, 1.2, 1.3, 1.4]
    assert d["controller"]["u_max"] == 2.0
    assert ModelParams(gain=tuple(d["model"]["gain"]), tau_s=tuple(d["model"]["tau_s"])).tau_s[3] == 0.4


def test_logged_timesync_round_trip_is_taken_out_of_the_actuation_delay(tmp_path: Path) -> None:
    """The daemon's tlog holds its TIMESYNC requests and the vehicle's answers: with
    compensation.link_latency_s unset, the logged round trip (uplink + downlink) is subtracted from the
    identified whole-loop delay, since the daemon adds the measured latency itself when it flies."""
    log_path = tmp_path / "with-timesync.tlog"
    write_third_party_tlog(log_path, timesync_rtt_s=0.06, cmd_delay_s=0.1)
    (d,) = read_logs([log_path])
    assert d.link_rtt_s == pytest.approx(0.06, abs=1e-5)
    cfg_a, cfg_b = tmp_path / "a.toml", tmp_path / "b.toml"
    cfg_a.write_text("[compensation]\nactuation_delay_s = 0.5\n")
    cfg_b.write_text("[compensation]\nactuation_delay_s = 0.5\nlink_latency_s = 0.0\n")
    ra = run_offline([log_path], tmp_path / "oa", axes=("x",), write_config=cfg_a, plots=False)
    run_offline([log_path], tmp_path / "ob", axes=("x",), write_config=cfg_b, plots=False)
    whole = load(cfg_b).compensation.actuation_delay_s  # latency pinned to 0: the whole loop
    assert whole == pytest.approx(ra.fits["x"].delay_s, abs=1e-3)
    assert whole == pytest.approx(0.1, abs=0.02)  # the log's command delay
    assert load(cfg_a).compensation.actuation_delay_s == pytest.approx(whole - 0.06, abs=1e-3)


def test_vehicle_timesync_requests_and_their_answers_are_not_the_link_round_trip(tmp_path: Path) -> None:
    """PX4 sends its own TIMESYNC requests and mavguide answers them at once, under the vehicle's
    system id: those pairs (≈ 1 ms) must not be taken for the link's round trip (else the whole loop
    would go to compensation.actuation_delay_s and the daemon would count the link twice)."""
    log_path = tmp_path / "both-ways.tlog"
    write_third_party_tlog(log_path, timesync_rtt_s=0.06, duration_s=20.0, vehicle_timesync=True)
    (d,) = read_logs([log_path])
    assert d.link_rtt_s == pytest.approx(0.06, abs=1e-5)

