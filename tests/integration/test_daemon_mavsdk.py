"""The daemon against MAVSDK's autopilot-side server (MAVSDK-Python 4, ComponentType.AUTOPILOT).

MAVSDK plays the vehicle: its TelemetryServer publishes LOCAL_POSITION_NED and ATTITUDE of a
small kinematic model (it flies the BODY_NED velocity setpoints it receives), its ActionServer
answers the daemon's arm and OFFBOARD requests and reports them in its HEARTBEAT, and its
MavlinkDirectServer hands us every SET_POSITION_TARGET_LOCAL_NED it receives.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from daemon_helpers import BASE_CONFIG, merged, start_daemon

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action_server import ActionServer, AllowableFlightModes, FlightMode  # noqa: E402
from mavsdk.plugins.mavlink_direct_server import MavlinkDirectServer  # noqa: E402
from mavsdk.plugins.telemetry_server import (  # noqa: E402
    AngularVelocityBody,
    EulerAngle,
    PositionNed,
    PositionVelocityNed,
    TelemetryServer,
    VelocityNed,
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_daemon_with_mavsdk_autopilot_server(tmp_path: Path) -> None:
    cfg = merged(BASE_CONFIG, {"reference": {"duration_s": 30.0}})
    daemon = start_daemon(tmp_path, cfg, engage="auto")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    try:
        assert int(sdk.add_any_connection(f"udpout://127.0.0.1:{daemon.port}")) == 0  # SUCCESS
        comp = sdk.server_component()
        tel = TelemetryServer(comp)
        act = ActionServer(comp)
        act.set_armable(True, True)
        act.set_disarmable(True, True)
        act.set_allowable_flight_modes(AllowableFlightModes(True, True, True))
        events: list[tuple[str, Any]] = []
        act.subscribe_arm_disarm(lambda res, arm, ud: events.append(("arm", arm.arm)))
        act.subscribe_flight_mode_change(lambda res, mode, ud: events.append(("mode", mode)))
        lock = threading.Lock()
        received: list[tuple[float, dict[str, Any]]] = []
        last_sp: dict[str, Any] = {}

        def on_setpoint(m: Any, _ud: Any) -> None:
            f = json.loads(m.fields_json)
            f["src"] = (m.system_id, m.component_id)
            with lock:
                received.append((time.monotonic(), f))
                last_sp.clear()
                last_sp.update(f)

        direct = MavlinkDirectServer(comp)
        direct.subscribe_message("SET_POSITION_TARGET_LOCAL_NED", on_setpoint)
        # a kinematic vehicle flying the BODY_NED setpoints: NED position, yaw (rad, CW from north)
        pos = [0.0, 0.0, -1.0]
        yaw = 0.0
        dt = 0.02
        t_boot = time.monotonic()
        t_end = t_boot + 15.0  # the daemon climbs service.takeoff_alt_m (PX4 takeoff) before the path
        while time.monotonic() < t_end:
            with lock:
                sp = dict(last_sp)
            if sp:
                c, s = math.cos(yaw), math.sin(yaw)
                vn, ve = c * sp["vx"] - s * sp["vy"], s * sp["vx"] + c * sp["vy"]
                vd = sp["vz"]
                r = sp["yaw_rate"]
            else:
                vn = ve = vd = r = 0.0
            pos = [pos[0] + vn * dt, pos[1] + ve * dt, pos[2] + vd * dt]
            yaw = math.remainder(yaw + r * dt, 2 * math.pi)
            tel.publish_position_velocity_ned(PositionVelocityNed(PositionNed(*pos), VelocityNed(vn, ve, vd)))
            # a real autopilot stamps ATTITUDE with its boot time (PX4 streams/ATTITUDE.hpp,
            # ArduPilot GCS_Common.cpp send_attitude); with timestamp_us = 0 every sample would look
            # like a replay of the first, and the daemon rightly never engages
            boot_us = int((time.monotonic() - t_boot) * 1e6)
            tel.publish_attitude(EulerAngle(0.0, 0.0, math.degrees(yaw), boot_us),
                                 AngularVelocityBody(0.0, 0.0, r))
            time.sleep(dt)
        t_sig = time.monotonic()
        assert daemon.stop(signal.SIGINT) == 0
        time.sleep(0.3)
    finally:
        daemon.stop()
        sdk.destroy()
    err = daemon.stderr()
    assert "vehicle: system 1" in err
    assert "guidance engaged" in err
    assert ("arm", True) in events
    assert ("mode", FlightMode.OFFBOARD) in events
    summary = daemon.summary()
    assert summary["companion"]["local_position"] > 100
    assert summary["companion"]["attitude"] > 100
    assert summary["runs"][0]["steps"] > 40
    with lock:
        got = list(received)
    assert len(got) > 60
    assert {f["type_mask"] for _, f in got} == {1479}
    assert {f["coordinate_frame"] for _, f in got} == {8}
    assert {(f["target_system"], f["target_component"]) for _, f in got} == {(1, 1)}
    assert {f["src"] for _, f in got} == {(1, 191)}
    moving = [f for _, f in got if abs(f["vx"]) + abs(f["vz"]) > 0.05]
    assert len(moving) > 30  # guidance setpoints, not only the hold stream
    assert -pos[2] > 1.0 + 1.0  # climbed towards the path 1.5 m above the engage point
    after = [f for t, f in got if t >= t_sig]
    assert after
    assert (after[-1]["vx"], after[-1]["vy"], after[-1]["vz"], after[-1]["yaw_rate"]) == (0.0, 0.0, 0.0, 0.0)
