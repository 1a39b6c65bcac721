"""mavguide-sim's realism (issue 8) over real loopback UDP, seen by a pymavlink client: link loss
(the server's own count) and MAVLink 2 signing (the server's codec, its key file).

Link latency in TIMESYNC, ArduPilot stream resets, PX4 and ArduCopter indoors, estimator resets,
reboots and the hidden truth vehicle fly on the virtual clock through the same server logic:
tests/unit/test_sim_realism_virtual.py."""

from __future__ import annotations

import time

import pytest

from mavguide.link.codec import mavlink2 as m
from mavguide.link.signing import enable_signing, key_from_text

ACCEPTED = m.MAV_RESULT_ACCEPTED
PX4_OFFBOARD = 6 << 16


def rate_hz(stamped: list) -> float:
    assert len(stamped) >= 3, f"only {len(stamped)} messages"
    return (len(stamped) - 1) / (stamped[-1][0] - stamped[0][0])


def test_downlink_loss_thins_the_streams(sim_factory):
    sim = sim_factory(autopilot="px4", config={"sim": {"downlink_loss": 0.5, "seed": 4}})
    got = sim.client.collect(3.0, ["ATTITUDE"])
    # 50 Hz sent, about half delivered (seeded; ±20 % of 75 expected)
    assert 55 <= len(got) <= 95, len(got)
    sim.stop()
    assert "link lost 0 of" in sim.stderr()


def test_signing_refuses_and_counts_unsigned_and_wrong_keys(sim_factory, tmp_path):
    key_file = tmp_path / "key.txt"
    key_file.write_text("correct horse battery staple\n")
    key = key_from_text(key_file.read_text())
    sim = sim_factory(autopilot="px4", config={"sim": {"signing_key_file": str(key_file)}}, signing_key=key)
    c = sim.client  # signs with the right key
    hb = c.wait_for("HEARTBEAT", lambda h: h.get_srcComponent() == 1, 2.0)
    assert hb.get_signed()  # everything the vehicle sends is signed
    # an unsigned and a wrongly signed arm command: refused, the vehicle stays disarmed
    plain = sim.new_client(system_id=249)
    plain.send(m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    wrong = sim.new_client(system_id=250)
    enable_signing(wrong.codec.mav, key_from_text("another key"), unix_time_s=time.time())
    wrong.send(m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert [x for _, x in plain.collect(0.5, ["COMMAND_ACK"])] == []
    assert [x for _, x in wrong.collect(0.1, ["COMMAND_ACK"])] == []
    hb = c.wait_for("HEARTBEAT", lambda h: h.get_srcComponent() == 1, 2.0)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.arm().result == ACCEPTED  # the right key works
    for cl in (plain, wrong):
        cl.close()
    sim.stop()
    assert "signing: 2 refused (1 with a wrong signature, 1 unsigned)" in sim.stderr()


def test_signing_key_file_errors_are_clear(sim_factory, tmp_path):
    empty = tmp_path / "empty.key"
    empty.write_text("")
    with pytest.raises(AssertionError, match=r"signing key file .*empty"):
        sim_factory(autopilot="px4", config={"sim": {"signing_key_file": str(empty)}})


