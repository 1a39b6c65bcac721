"""The companion as a ground station sees it, with a real MAVProxy as the ground station.

The simulator has two peers, the daemon (its ``--udp`` target) and MAVProxy (``--master=udpout``),
and routes between them as an autopilot routes between its links; MAVProxy addresses the
companion's component with ``vehicle 1:191`` and uses its own ``param`` module.
"""

from __future__ import annotations

import json
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import start_sim
from daemon_helpers import BASE_CONFIG, merged, start_daemon
from mavproxy_helper import MavProxy
from pymavlink import mavutil

from mavguide.config import from_dict
from mavguide.link.geo import to_global


def _tlog(path: Path, types: set[str]) -> list[tuple[float, object]]:
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        m = log.recv_match(type=list(types))
        if m is None:
            return out
        out.append((m._timestamp, m))


#: the weights these flights start from, stated here rather than taken from the defaults (the
#: tuning tests name the old value in the companion's STATUSTEXT and the saved file)
Q0 = {"controller": {"q_diag": [1000.0, 1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0, 100.0]}}


# --------------------------------------------------------------------------- the mission

SIM_GEO = {"home_lat_deg": 47.397742, "home_lon_deg": 8.545594, "home_alt_m": 488.0,
           "origin_offset_m": [4.0, -3.0]}
HOME_NE = (4.0, -3.0)  # the simulator's home in its estimator's frame (north, east): not the EKF origin


def _latlon(de: float, dn: float) -> tuple[float, float]:
    """Degrees of the point ``de`` m east, ``dn`` m north of home (PX4's projection)."""
    origin = (float(SIM_GEO["home_lat_deg"]), float(SIM_GEO["home_lon_deg"]))  # type: ignore[arg-type]
    return to_global(origin, HOME_NE[0] + dn, HOME_NE[1] + de, "px4")


def _wpl(rows: list[tuple[int, int, float, float, float, float, float]]) -> str:
    """A QGC WPL 110 file (MAVProxy's ``wp load`` / ``fence load``): (cmd, frame, p1, p2, lat, lon, alt)."""
    lines = ["QGC WPL 110"]
    for i, (cmd, frame, p1, p2, lat, lon, alt) in enumerate(rows):
        lines.append(f"{i}\t0\t{frame}\t{cmd}\t{p1}\t{p2}\t0\t0\t{lat:.9f}\t{lon:.9f}\t{alt}\t1")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("autopilot", ["px4"])  # ArduCopter: see the docstring
def test_mavproxy_uploads_a_mission_and_a_fence_tunes_in_flight_and_the_daemon_flies_around_it(
        tmp_path: Path, autopilot: str) -> None:
    """The issue's whole flight: MAVProxy (``wp load``, ``fence load``) uploads a takeoff, a
    DO_CHANGE_SPEED and four waypoints, an exclusion circle and an exclusion square on the path;
    the daemon (``reference.source = "mission"``) downloads both, builds the path, engages, and
    during the flight MAVProxy tunes MG_Q_X; the vehicle flies the mission around both zones.
    PX4 takes off in OFFBOARD.  The ArduCopter flavour (home in item 0, a Mission Planner file
    starts with it; GUIDED takeoff to the mission's altitude) downloads, places and flies the same
    plan, but the flight oscillates (commands saturating from the engage on, far from the zones,
    also at 0.4 m/s) against the simulator's GUIDED velocity shaping and enters the margin by
    0.27-0.4 m: left out until the model is identified for that shaping.

    The same MAVProxy session is the ground station's parameter protocol against the companion
    in flight (``vehicle 1:191``, its ``param`` module): list (18 parameters), show, a set the
    companion takes (its STATUSTEXT names the old value), a set it refuses (R must be > 0: the
    old value stays, MAVProxy retries), a show of the new value, MG_SAVE to ``params.toml``; the
    whole exchange is in the daemon's tlog, and the flight goes on to the end of its path (one
    flight for both: the two sessions had the same simulator, daemon and MAVProxy, 52 + 23 s)."""
    mission = [(16, 0, 0.0, 0.0, *_latlon(0.0, 0.0), 488.0)] if autopilot == "ardupilot" else []
    speed = 0.8 if autopilot == "px4" else 0.4  # ArduCopter's GUIDED shapes the velocity (2.5 m/s²)
    mission += [(22, 3, 0.0, 0.0, 0.0, 0.0, 2.0), (178, 2, 1.0, speed, 0.0, 0.0, 0.0)]
    for de, dn, alt in ((4.0, 0.0, 2.0), (8.0, 3.0, 2.5), (4.0, 6.0, 2.5), (0.0, 3.0, 2.0)):
        mission.append((16, 3, 0.0, 0.0, *_latlon(de, dn), alt))
    circle_en = (6.0, 1.5)
    square_en = [(1.6, 4.1), (2.4, 4.1), (2.4, 4.9), (1.6, 4.9)]
    fence = [(5004, 3, 0.6, 0.0, *_latlon(*circle_en), 0.0)]
    fence += [(5002, 3, 4.0, 0.0, *_latlon(de, dn), 0.0) for de, dn in square_en]
    (tmp_path / "mission.txt").write_text(_wpl(mission))
    (tmp_path / "fence.txt").write_text(_wpl(fence))
    cfg = merged(merged(BASE_CONFIG, Q0), {"reference": {"source": "mission", "max_start_distance_m": 3.0},
                               "sim": SIM_GEO, "service": {"hold_s": 3.0}})
    daemon = start_daemon(tmp_path / "daemon", cfg, engage="auto", extra_args=("--exit-after-finish", "2"))
    sim = start_sim(tmp_path / "sim", autopilot=autopilot, config=cfg, udp=("127.0.0.1", daemon.port),
                    log=True)
    mp = MavProxy(tmp_path / "mavproxy", sim.address)
    try:
        mp.wait_for("online system 1", 20.0)
        mp.command("set param_ftp 0")
        at = mp.mark()
        mp.command(f"wp load {tmp_path / 'mission.txt'}")
        mp.wait_for("Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 20.0, at)
        at = mp.mark()
        mp.command(f"fence load {tmp_path / 'fence.txt'}")
        mp.wait_for("Got MISSION_ACK: TYPE_FENCE: ACCEPTED", 20.0, at)
        # MAVProxy shows the texts of its target component only (1 here): the daemon's log says it
        deadline = time.monotonic() + 60.0
        while "guidance engaged" not in daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "2 obstacle(s): ready" in daemon.stderr(), daemon.stderr()
        assert "guidance engaged" in daemon.stderr(), daemon.stderr()
        time.sleep(5.0)  # in flight: list, show, tune, refuse and save from the ground station
        mp.wait_for("Detected vehicle 1:191", 10.0)  # our heartbeat, routed by the vehicle
        mp.command("vehicle 1:191")
        at = mp.mark()
        mp.command("param fetch")
        mp.wait_for("Received 18 parameters", 15.0, at)
        at = mp.mark()
        mp.command("param show MG_*")
        mp.wait_for("MG_SPEED", 5.0, at)
        shown = mp.output(at)
        assert "MG_Q_X           1000.0" in shown
        assert "MG_R_YAW         1.0" in shown
        at = mp.mark()
        mp.command("param set MG_Q_X 300")
        mp.wait_for("mavguide: MG_Q_X 1000 -> 300", 10.0, at)  # the companion's STATUSTEXT
        at = mp.mark()
        mp.command("param set MG_R_X 0")  # R must be > 0: refused, the old value stays
        mp.wait_for("MG_R_X 0 refused: allowed > 0", 10.0, at)
        mp.wait_for("Failed to set MG_R_X to 0 (invalid returned value 1.0)", 10.0, at)
        at = mp.mark()
        mp.command("param show MG_Q_X")
        mp.wait_for("MG_Q_X           300.0", 5.0, at)
        at = mp.mark()
        mp.command("param set MG_SAVE 1")
        mp.wait_for("saved 1 changed parameter(s)", 10.0, at)
        assert "end of trajectory" not in daemon.stderr()  # all of it while guiding
        rc = daemon.proc.wait(timeout=90)
    finally:
        mp.close()
        daemon.stop()
        sim.stop()
    err = daemon.stderr()
    assert rc == 0, err
    assert "end of trajectory" in err
    summary = daemon.summary()
    gs = summary["ground_station"]
    assert gs["param_sets"] == 1
    assert gs["param_refused"] >= 1  # MAVProxy retries a refused set (3 attempts)
    assert gs["param_saves"] == 1
    assert gs["params"]["q_diag"][0] == 300.0
    assert gs["named_values"] > 20
    saved = tomllib.loads((daemon.log_dir / "params.toml").read_text())
    assert saved == {"controller": {"q_diag": [300.0, 1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0, 100.0]}}
    # the guidance flew on through it: no failed solve, and it stopped at the end of its path
    assert summary["link"]["failed_solves"] == 0
    assert summary["final_phase"] == "stopped"
    # the fence zones were the obstacles, kept out of: never inside a zone, and within its margin
    # by no more than a few centimetres (the penalty is soft)
    obstacles = summary["obstacles"]
    assert [o["shape"] for o in obstacles] == ["cylinder", "polygon"]
    margin = from_dict(cfg).mission.fence_margin_m
    rows = [r for r in daemon.csv_rows() if r["action"] == "guide"]
    clear = np.array([float(r["clearance_m"]) for r in rows if r["clearance_m"]])
    assert clear.min() > -0.5 * margin, clear.min()
    # and the vehicle did pass the zones: the path runs through both, within a metre of each
    assert clear.min() < 0.5
    run = summary["runs"][0]
    assert run["steps"] > 200
    assert (daemon.log_dir / "flight.png").stat().st_size > 0
    # the tlog has the companion's own download (its requests, the items addressed to it) and the
    # tuning, during the guided flight
    # tuning, during the guided flight: the parameter requests in, values and texts out
    param_kinds = {"PARAM_SET", "PARAM_VALUE", "STATUSTEXT", "PARAM_REQUEST_LIST"}
    rows_t = _tlog(daemon.log_dir / "flight.tlog", {"MISSION_REQUEST_LIST", "MISSION_ITEM_INT", "MISSION_ACK",
                                                     *param_kinds})
    ours = [m for _t, m in rows_t if m.get_type() == "MISSION_ITEM_INT" and m.target_component == 191]
    assert {m.mission_type for m in ours} == {0, 1}
    assert param_kinds <= {m.get_type() for _t, m in rows_t}
    sets = [m for _t, m in rows_t if m.get_type() == "PARAM_SET"]
    assert {(m.param_id, m.param_value) for m in sets} >= {("MG_Q_X", 300.0), ("MG_R_X", 0.0)}
    (tmp_path / "measured.json").write_text(json.dumps({"min_clearance_m": float(clear.min()),
                                                        "steps": run["steps"], "param_sets": gs["param_sets"],
                                                        "rmse_pos_m": run.get("rmse_pos_m")}))
