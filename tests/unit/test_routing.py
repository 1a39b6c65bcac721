"""The simulator routes between its peers as ArduPilot's MAVLink_routing does."""

from __future__ import annotations

from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide_sim.routing import Router

GCS, COMPANION, OTHER = ("127.0.0.1", 1000), ("127.0.0.1", 2000), ("127.0.0.1", 3000)
PEERS = [GCS, COMPANION, OTHER]


def _msg(codec: MavlinkCodec, m: object) -> object:
    rx = MavlinkCodec(9, 9)
    (out,) = rx.feed(codec.encode(m))
    return out


def test_routes_are_learned_and_addressed_messages_go_only_where_their_target_was_seen() -> None:
    r = Router(1)
    gcs, comp = MavlinkCodec(255, 190), MavlinkCodec(1, 191)
    hb_comp = _msg(comp, mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 3, 3))
    # a heartbeat goes everywhere but where its sender is
    assert r.forward(hb_comp, COMPANION, PEERS) == [GCS, OTHER]
    hb_gcs = _msg(gcs, mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    assert r.forward(hb_gcs, GCS, PEERS) == [COMPANION, OTHER]
    # the GCS's PARAM_SET to component 191 reaches the companion only
    ps = _msg(gcs, mavlink2.MAVLink_param_set_message(1, 191, b"MG_Q_X", 5.0, 9))
    assert r.forward(ps, GCS, PEERS) == [COMPANION]
    # the companion's PARAM_VALUE (no target) reaches every link with a route but its own
    pv = _msg(comp, mavlink2.MAVLink_param_value_message(b"MG_Q_X", 5.0, 9, 18, 0))
    assert r.forward(pv, COMPANION, PEERS) == [GCS]
    # a command to the autopilot itself is not forwarded; a broadcast is
    to_us = _msg(gcs, mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert r.forward(to_us, GCS, PEERS) == []
    bcast = _msg(gcs, mavlink2.MAVLink_param_request_list_message(1, 0))
    assert r.forward(bcast, GCS, PEERS) == [COMPANION]
    # an unseen component of our system: nowhere (the autopilot processes it itself)
    unseen = _msg(gcs, mavlink2.MAVLink_param_set_message(1, 100, b"X", 1.0, 9))
    assert r.forward(unseen, GCS, PEERS) == []
    # our own frame looped back is dropped, radio status never forwarded
    own = _msg(MavlinkCodec(1, 1), mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    assert r.forward(own, OTHER, PEERS) == []
    radio = _msg(gcs, mavlink2.MAVLink_radio_status_message(1, 1, 1, 1, 1, 0, 0))
    assert r.forward(radio, GCS, PEERS) == []
    r.forget(COMPANION)
    assert r.forward(ps, GCS, PEERS) == []
