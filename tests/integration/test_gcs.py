"""The companion as a ground station sees it, with a real MAVProxy as the ground station.

The simulator has two peers, the daemon (its ``--udp`` target) and MAVProxy (``--master=udpout``),
and routes between them as an autopilot routes between its links; MAVProxy addresses the
companion's component with ``vehicle 1:191`` and uses its own ``param`` module.
"""

from __future__ import annotations

import json
import signal
import time
import tomllib
from pathlib import Path

from conftest import start_sim
from daemon_helpers import BASE_CONFIG, merged, start_daemon
from mavproxy_helper import MavProxy
from pymavlink import mavutil


def _tlog(path: Path, types: set[str]) -> list[tuple[float, object]]:
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        m = log.recv_match(type=list(types))
        if m is None:
            return out
        out.append((m._timestamp, m))


def test_mavproxy_param_list_show_set_refused_set_and_save_in_flight(tmp_path: Path) -> None:
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 40.0}})
    daemon = start_daemon(tmp_path / "daemon", cfg, engage="auto")
    sim = start_sim(tmp_path / "sim", autopilot="px4", config=cfg, udp=("127.0.0.1", daemon.port))
    mp = MavProxy(tmp_path / "mavproxy", sim.address)
    try:
        deadline = time.monotonic() + 20.0
        while "guidance engaged" not in daemon.stderr() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "guidance engaged" in daemon.stderr(), daemon.stderr()
        mp.wait_for("Detected vehicle 1:191", 10.0)  # our heartbeat, routed by the vehicle
        mp.command("set param_ftp 0")  # the companion has no MAVLink FTP: the parameter protocol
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
        t_set = time.monotonic()
        at = mp.mark()
        mp.command("param set MG_Q_X 500")
        mp.wait_for("mavguide: MG_Q_X 1000 -> 500", 10.0, at)  # the companion's STATUSTEXT
        at = mp.mark()
        mp.command("param set MG_R_X 0")  # R must be > 0: refused, the old value stays
        mp.wait_for("MG_R_X 0 refused: allowed > 0", 10.0, at)
        mp.wait_for("Failed to set MG_R_X to 0 (invalid returned value 1.0)", 10.0, at)
        at = mp.mark()
        mp.command("param show MG_Q_X")
        mp.wait_for("MG_Q_X           500.0", 5.0, at)
        at = mp.mark()
        mp.command("param set MG_SAVE 1")
        mp.wait_for("saved 1 changed parameter(s)", 10.0, at)
        time.sleep(2.0)
        assert "guidance engaged" in daemon.stderr()
        assert daemon.stop(signal.SIGINT) == 0
    finally:
        mp.close()
        daemon.stop()
        sim.stop()
    summary = daemon.summary()
    gs = summary["ground_station"]
    assert gs["param_sets"] == 1
    assert gs["param_refused"] >= 1  # MAVProxy retries a refused set (3 attempts)
    assert gs["param_saves"] == 1
    assert gs["params"]["q_diag"][0] == 500.0
    assert gs["named_values"] > 20
    saved = tomllib.loads((daemon.log_dir / "params.toml").read_text())
    assert saved == {"controller": {"q_diag": [500.0, 1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0, 100.0]}}
    # the whole exchange is in the daemon's tlog: requests in, values and texts out
    kinds_wanted = {"PARAM_SET", "PARAM_VALUE", "STATUSTEXT", "PARAM_REQUEST_LIST"}
    rows = _tlog(daemon.log_dir / "flight.tlog", kinds_wanted)
    kinds = {m.get_type() for _t, m in rows}
    assert kinds == {"PARAM_SET", "PARAM_VALUE", "STATUSTEXT", "PARAM_REQUEST_LIST"}
    sets = [m for _t, m in rows if m.get_type() == "PARAM_SET"]
    assert {(m.param_id, m.param_value) for m in sets} >= {("MG_Q_X", 500.0), ("MG_R_X", 0.0)}
    # the guidance flew on through it: no fallback, no stop, and the weight was in force after
    assert summary["final_phase"] == "stopped"
    assert summary["link"]["failed_solves"] == 0
    (tmp_path / "measured.json").write_text(json.dumps({"param_sets": gs["param_sets"],
                                                        "set_at_s": t_set}))
