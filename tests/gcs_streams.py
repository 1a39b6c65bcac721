"""What a ground station asks an ArduCopter for on connect: shared by the integration tests' real
simulator fixture (tests/integration/conftest.py) and the unit tests' virtual one
(tests/unit/virtual_sim.py)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mavguide.link.codec import mavlink2


def request_gcs_streams(client: Any, system_id: int, config: Mapping[str, Any]) -> None:
    """What a ground station asks an ArduCopter for on connect (``client``: the integration
    tests' ``MavClient`` over UDP or the unit tests' ``VirtualClient``).

    REQUEST_DATA_STREAM (MAVProxy sends one for MAV_DATA_STREAM_ALL at its stream rate,
    ``mavproxy.py`` ``set_stream_rates``), here per stream group at the rates the simulator's
    PX4 flavour streams at unasked (position ``sim.local_position_rate_hz``, attitude
    ``sim.attitude_rate_hz``, status 2 Hz); EXTENDED_SYS_STATE, in no stream group, with
    SET_MESSAGE_INTERVAL (QGroundControl does since its PR #12567).
    """
    sim = dict(config.get("sim", {}))
    groups = ((mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS, 2), (mavlink2.MAV_DATA_STREAM_EXTRA3, 2),
              (mavlink2.MAV_DATA_STREAM_POSITION, round(sim.get("local_position_rate_hz", 30.0))),
              (mavlink2.MAV_DATA_STREAM_EXTRA1, round(sim.get("attitude_rate_hz", 50.0))))
    for stream_id, hz in groups:
        client.send(mavlink2.MAVLink_request_data_stream_message(system_id, 1, stream_id, hz, 1))
    ack = client.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                              float(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE), 5e5)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED, ack
