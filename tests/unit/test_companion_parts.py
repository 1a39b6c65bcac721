"""The companion's pieces on their own (the composed behaviour is in test_companion.py)."""

from __future__ import annotations

from mavguide.link.codec import mavlink2
from mavguide.link.command_retry import CommandRetry
from mavguide.link.companion_stats import CompanionStats
from mavguide.link.messages import CommandRequest, arm_request, message_interval_request
from mavguide.link.reboot_detector import REBOOT_SAMPLES, RebootDetector
from mavguide.link.stream_watch import StreamWatch

LPN = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED


def test_reboot_needs_a_run_of_increasing_back_jumped_samples_and_a_heartbeat() -> None:
    det = RebootDetector(backjump_s=1.0)
    # a replayed old frame (back 0.5 s) is not evidence; nor are samples with no heartbeat since
    assert not det.older("LPN", 20_000, 19_500, heartbeats=10)
    assert not any(det.older("LPN", 20_000, ms, heartbeats=10) for ms in (100, 120, 140, 160))
    det.reset()
    hits = [det.older("LPN", 20_000, 100 + 20 * i, heartbeats=10 + i) for i in range(REBOOT_SAMPLES)]
    assert hits == [False] * (REBOOT_SAMPLES - 1) + [True]
    # a run broken by a sample newer than the last accepted one starts again
    det.reset()
    det.older("LPN", 20_000, 100, heartbeats=1)
    det.older("LPN", 20_000, 120, heartbeats=2)
    det.newer("LPN")
    assert not det.older("LPN", 20_000, 140, heartbeats=3)


def test_retry_resends_until_acknowledged_then_waits_the_grace() -> None:
    events: list[tuple[str, str]] = []
    retry = CommandRetry(lambda level, text: events.append((level, text)), retry_s=1.0, accepted_grace_s=3.0)
    out: list[CommandRequest] = []
    for t in (0.0, 0.5, 1.0, 1.5, 2.0):
        retry.want("arm", arm_request(True), t, out)
    assert [r.confirmation for r in out] == [0, 1, 2]
    accepted = retry.on_ack(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_RESULT_ACCEPTED, 2.1)
    assert [k for k, _ in accepted] == ["arm"]
    assert events[-1][0] == "info"
    out.clear()
    for t in (3.0, 4.0, 5.0):
        retry.want("arm", arm_request(True), t, out)
    assert out == []  # within the grace after the ACK
    retry.want("arm", arm_request(True), 5.2, out)
    assert len(out) == 1


def test_stream_watch_requests_again_when_a_stream_slows_down() -> None:
    stats = CompanionStats()
    retry = CommandRetry(lambda level, text: None)
    watch = StreamWatch(50.0, 0.5, [(LPN, "LOCAL_POSITION_NED")], retry, stats, lambda level, text: None)
    out: list[CommandRequest] = []
    watch.request([(LPN, 50.0)], 0.0, out)
    assert out == [message_interval_request(LPN, 50.0)]
    for key, req in retry.on_ack(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_RESULT_ACCEPTED, 0.1):
        assert key == f"interval:{LPN}"
        watch.acknowledged(int(req.params[0]), 0.1)
    t = 0.1
    while t < 2.0:  # 50 Hz: fine
        t += 0.02
        watch.arrival(LPN, t)
        watch.check(t, t, t)
    assert stats.rate_reasserts == 0
    while t < 4.0:  # 10 Hz, heartbeats keep coming: too slow
        t += 0.1
        watch.arrival(LPN, t)
        watch.check(t, t, t)
    assert stats.rate_reasserts == 1
    out.clear()
    watch.request([(LPN, 50.0)], t, out)
    assert len(out) == 1
    assert out[0].confirmation == 0
