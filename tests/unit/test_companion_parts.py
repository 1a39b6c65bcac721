"""The companion's pieces on their own (the composed behaviour is in test_companion.py)."""

from __future__ import annotations

from mavguide.link.codec import mavlink2
from mavguide.link.command_retry import CommandRetry
from mavguide.link.companion_stats import CompanionStats
from mavguide.link.messages import CommandRequest, arm_request, message_interval_request
from mavguide.link.reboot_detector import REBOOT_SAMPLES, RebootDetector
from mavguide.link.stream_watch import StreamWatch, WantedStream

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
    watch = StreamWatch(0.5, retry, stats, lambda level, text: None)
    lpn = WantedStream(LPN, "LOCAL_POSITION_NED", 50.0, "position")
    out: list[CommandRequest] = []
    watch.request([lpn], 0.0, out)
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
    watch.request([lpn], t, out)
    assert len(out) == 1
    assert out[0].confirmation == 0


INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED


def test_one_request_per_command_id_in_flight_and_the_ack_goes_to_it_alone() -> None:
    """Three SET_MESSAGE_INTERVAL requests share id 511: one is in flight at a time (MAVSDK's
    MavlinkCommandSender), and one ACK acknowledges that one only (main: all three)."""
    retry = CommandRetry(lambda level, text: None)
    reqs = {mid: message_interval_request(mid, 10.0) for mid in (32, 30, 331)}
    sent: list[CommandRequest] = []

    def tick(now: float) -> list[int]:
        out: list[CommandRequest] = []
        for mid, req in reqs.items():
            retry.want(f"interval:{mid}", req, now, out)
        sent.extend(out)
        return [int(r.params[0]) for r in out]

    assert tick(0.0) == [32]          # the others wait behind it
    assert tick(0.1) == []            # unanswered, its retry not due: nothing of id 511 goes
    assert retry.in_flight(INTERVAL) == "interval:32"
    accepted = retry.on_ack(INTERVAL, ACCEPTED, 0.15)
    assert [k for k, _ in accepted] == ["interval:32"]
    assert retry.result("interval:30") is None
    assert retry.result("interval:331") is None
    assert tick(0.2) == [30]
    assert retry.on_ack(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED, 0.25) == []  # another id
    assert tick(0.3) == []
    # 30's request is lost: after retry_s it queues again behind 331, which goes first
    assert tick(1.2) == [331]
    assert [k for k, _ in retry.on_ack(INTERVAL, ACCEPTED, 1.25)] == ["interval:331"]
    assert tick(1.3) == [30]
    assert [r.confirmation for r in sent if int(r.params[0]) == 30] == [0, 1]
    assert [k for k, _ in retry.on_ack(INTERVAL, ACCEPTED, 1.35)] == ["interval:30"]
    # an ACK with nothing in flight is nobody's
    assert retry.on_ack(INTERVAL, ACCEPTED, 1.4) == []
    assert retry.unmatched_acks == 2  # this one and the ARM ACK above
    # other command ids are not held up by 511
    out: list[CommandRequest] = []
    retry.want("x", message_interval_request(33, 1.0), 2.0, out)
    retry.want("arm", arm_request(True), 2.0, out)
    assert [r.command for r in out] == [INTERVAL, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM]


def test_a_queued_request_no_longer_wanted_does_not_block_its_id() -> None:
    retry = CommandRetry(lambda level, text: None)
    out: list[CommandRequest] = []
    retry.want("interval:32", message_interval_request(32, 10.0), 0.0, out)
    retry.want("interval:30", message_interval_request(30, 10.0), 0.0, out)   # queued, then dropped
    retry.on_ack(INTERVAL, ACCEPTED, 0.1)
    out.clear()
    for k in range(30):  # 3 s later a third is wanted: it goes although 30 was queued first
        retry.want("interval:331", message_interval_request(331, 10.0), 2.0 + 0.1 * k, out)
    assert [int(r.params[0]) for r in out][:1] == [331]


def test_the_first_half_second_of_a_blackout_is_no_rate_drop() -> None:
    """A 40 Hz stream (50 requested, a loaded router) goes silent: 0.45 s later, with the last
    heartbeat just before the silence, its window ending now holds 22 samples (< 25) but the link
    may be going silent, not slow: judged up to its newest sample (main: re-asserted)."""
    stats = CompanionStats()
    retry = CommandRetry(lambda level, text: None)
    watch = StreamWatch(0.5, retry, stats, lambda level, text: None)
    lpn = WantedStream(LPN, "LOCAL_POSITION_NED", 50.0, "position")
    watch.request([lpn], 0.0, [])
    watch.acknowledged(LPN, 0.0)
    t = 0.0
    while t < 3.0:
        t += 0.025
        watch.arrival(LPN, t)
        watch.check(t, t, t - 0.3)
    last = t
    for dt in (0.1, 0.2, 0.3, 0.45):
        watch.check(last + dt, last, last - 0.1)
    assert stats.rate_reasserts == 0
    # a heartbeat half a second after the newest sample: the vehicle talks, the stream stopped
    watch.check(last + 0.7, last, last + 0.6)
    assert stats.rate_reasserts == 1


def test_stream_rate_counts_the_window_as_a_scan_does() -> None:
    """rate_hz bisects the sorted arrivals: the count of a scan over them, window edges included,
    for jittered arrivals at 100 Hz with bursts, repeats and an arrival older than the newest."""
    import random

    quiet = CommandRetry(lambda level, text: None)
    watch = StreamWatch(0.5, quiet, CompanionStats(), lambda level, text: None)
    lpn = WantedStream(LPN, "LOCAL_POSITION_NED", 100.0, "position")
    rnd = random.Random(3)
    seen: list[float] = []
    t = 0.0
    for k in range(1500):
        t += rnd.choice([0.0, 0.01, 0.01, 0.013, 0.002])
        arrival = t - 0.005 if k % 97 == 0 else t  # now and then one stamped before the newest
        watch.arrival(LPN, arrival)
        seen.append(arrival)
        horizon = arrival - 2.0  # what arrival keeps (the longest window in use)
        seen = [s for s in seen if s >= horizon] if k % 50 == 0 else seen
        newest = max(seen)
        kept = [s for s in seen if s >= newest - 2.0]  # the scan's window, once per arrival
        for end in (t, t - 0.3, seen[-1], t - 0.5 + 1e-12):
            want = sum(1 for s in kept if end - 1.0 <= s <= end) / 1.0
            assert watch.rate_hz(lpn, end) == want, (k, end)


def test_estimate_monitor_heading_reset_is_a_step_its_yawspeed_does_not_explain() -> None:
    """EstimateMonitor.on_attitude at 50 Hz: a 2 rad/s turn across ±π and a yawspeed spike with the
    yaw still are not resets; a 20° step is, untrusted until yaw_reset_hold_s of consistent samples."""
    import math

    from mavguide.link.estimate_monitor import EstimateMonitor

    stats = CompanionStats()
    said: list[str] = []
    mon = EstimateMonitor(0.5, 0.3, stats, lambda level, text: said.append(text),
                          yaw_jump_deg=10.0, yaw_reset_hold_s=0.3)
    yaw, t = 3.0, 0.0
    for k in range(50):  # 2 rad/s through +π -> −π
        t = k * 0.02
        mon.on_attitude(math.remainder(yaw + 2.0 * t, math.tau), 2.0, round(t * 1000), t)
    mon.on_attitude(math.remainder(yaw + 2.0 * 1.0, math.tau), 30.0, 1000, 1.0)  # spike, yaw follows 2 rad/s
    mon.on_attitude(math.remainder(yaw + 2.0 * 1.02, math.tau), 2.0, 1020, 1.02)
    assert stats.heading_resets == 0
    assert mon.trusted
    psi = math.remainder(yaw + 2.0 * 1.02, math.tau) + math.radians(20.0)  # the EKF re-aligns by +20°
    mon.on_attitude(psi + 2.0 * 0.02, 2.0, 1040, 1.04)
    assert stats.heading_resets == 1
    assert not mon.trusted
    assert "jumped +" in said[-1]
    for k in range(1, 20):  # consistent again; trusted after 0.3 s
        tk = 1.04 + 0.02 * k
        mon.on_attitude(psi + 2.0 * 0.02 * (k + 1), 2.0, round(tk * 1000), tk)
        assert mon.trusted == (tk - 1.04 >= 0.3 - 1e-9)
    assert stats.heading_resets == 1
