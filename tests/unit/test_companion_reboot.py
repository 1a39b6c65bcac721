"""What the companion says when a reboot is what stopped the commanding (the vehicle comes back in
its default mode, or after a silence): the reason names the reboot, not a pilot takeover."""

from __future__ import annotations

import pytest
from test_companion import ARMED, DISARMED, PX4_OFFBOARD, PX4_POSCTL, Vehicle, make

from mavguide.link.codec import mavlink2
from mavguide.link.companion import Action, Phase


def _fly_then_reboot(silence_s: float) -> tuple[Vehicle, float]:
    comp = make(state_timeout_s=0.3, hold_s=2.0)
    veh = Vehicle(comp)
    t = 0.0
    veh.heartbeat(t, PX4_OFFBOARD, ARMED)
    while t < 1.0:
        veh.telemetry(t)
        comp.tick(t)
        t = round(t + 0.02, 3)
    assert comp.phase is Phase.GUIDING
    end = t + silence_s  # the autopilot reboots: silent (ticks go on), then back in its default mode
    while t < end:
        comp.tick(t)
        t = round(t + 0.1, 3)
    veh.heartbeat(t, PX4_POSCTL, DISARMED)
    comp.tick(t)
    return veh, t


@pytest.mark.parametrize(("silence_s", "first", "seen"), [
    (1.0, Phase.TAKEOVER, "the mode POSCTL that stopped the commanding was the reboot, not the pilot"),
    (3.0, Phase.LOST, "the telemetry silence before was the reboot"),
])
def test_reboot_reason_names_the_reboot_not_a_takeover(silence_s: float, first: Phase, seen: str) -> None:
    veh, t = _fly_then_reboot(silence_s)
    comp = veh.comp
    assert comp.phase is first
    if first is Phase.TAKEOVER:  # at the time it looks like a takeover; the text says after what
        assert "pilot takeover (mode POSCTL; no fresh telemetry for" in comp.reason
    for k in range(4):  # the new time base: time_boot_ms from 100 ms, a heartbeat among them
        veh.telemetry(t, boot_ms=100 + 20 * k)
        if k == 1:
            veh.heartbeat(t, PX4_POSCTL, DISARMED)
        comp.tick(t)
        t += 0.02
    assert comp.phase is Phase.REBOOT
    assert comp.stats.reboots == 1
    assert comp.reason.startswith("vehicle rebooted (LOCAL_POSITION_NED time_boot_ms ")
    assert seen in comp.reason
    assert "pilot takeover" not in comp.reason
    assert "seen first as" not in comp.reason


ARDU_GUIDED, ARDU_STABILIZE = 4, 0
INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL


def _ardu_guiding() -> tuple[Vehicle, float]:
    """An ArduCopter companion guiding (pilot engage, in the air), every interval acknowledged."""
    comp = make(state_timeout_s=0.3, hold_s=2.0)
    veh = Vehicle(comp, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    veh.boot_ms = 600_000  # up for ten minutes
    t = 0.0
    veh.heartbeat(t, ARDU_GUIDED, ARMED)
    while t < 1.0:
        veh.telemetry(t)
        veh.send(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_IN_AIR), t)
        for c in comp.tick(t).commands:
            if c.command == INTERVAL:
                veh.ack(INTERVAL, t + 0.005)
        t = round(t + 0.02, 3)
    assert comp.phase is Phase.GUIDING
    return veh, t


def _ready(veh: Vehicle, now: float) -> None:
    """ArduPilot's boot banner (AP_Vehicle::setup)."""
    veh.send(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_INFO, b"ArduPilot Ready"), now)


def test_arducopter_boot_banner_is_a_reboot_and_the_intervals_go_again() -> None:
    """ArduCopter after a reboot streams nothing until asked (SRn_* = 0): no sample shows the new
    time base, its "ArduPilot Ready" does; commanding stops, every interval is requested again."""
    veh, t = _ardu_guiding()
    comp = veh.comp
    t += 2.0  # silent while it reboots (no tick needed), then its heartbeat and banner
    veh.heartbeat(t, ARDU_STABILIZE, DISARMED)
    _ready(veh, t)
    plan = comp.tick(t)
    assert comp.phase is Phase.REBOOT
    assert comp.stats.reboots == 1
    assert "boot banner STATUSTEXT 'ArduPilot Ready'" in comp.reason
    assert plan.action is Action.NONE
    assert [int(c.params[0]) for c in plan.commands if c.command == INTERVAL] == [32]  # the first again
    _ready(veh, t + 0.1)  # a second banner before any telemetry: the same reboot
    assert comp.stats.reboots == 1


def test_arducopter_boot_banner_before_any_telemetry_is_no_reboot() -> None:
    """The daemon started while the vehicle boots: its banner comes before any telemetry."""
    comp = make()
    veh = Vehicle(comp, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    veh.heartbeat(0.0, ARDU_STABILIZE, DISARMED)
    _ready(veh, 0.1)
    comp.tick(0.1)
    assert comp.stats.reboots == 0
    assert comp.phase is Phase.STANDBY


def test_arducopter_reboot_without_its_banner_is_found_by_the_rate_watch() -> None:
    """The banner lost on the link: the heartbeat back in STABILIZE reads as a takeover (commanding
    stops at once); the rate watch goes on, asks for the streams that no longer come, and the
    restarted time_boot_ms of the answer is the reboot."""
    veh, t = _ardu_guiding()
    comp = veh.comp
    t += 2.0
    asked: list[float] = []
    while t < 8.0:  # heartbeats at 1 Hz, nothing else until an interval is asked for again
        if round(t * 50) % 50 == 0:
            veh.heartbeat(t, ARDU_STABILIZE, DISARMED)
        plan = comp.tick(t)
        assert plan.action is Action.NONE
        assert {c.command for c in plan.commands} <= {INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE}
        if any(c.command == INTERVAL for c in plan.commands):
            asked.append(t)
            veh.ack(INTERVAL, t + 0.005)
        if asked:  # the streams the vehicle was asked for: on the new time base
            veh.telemetry(t, boot_ms=3000 + round((t - asked[0]) * 1000))  # booted 3 s ago
        if comp.phase is Phase.REBOOT:
            break
        t = round(t + 0.02, 3)
    assert asked, "the streams were never asked for again"
    assert comp.phase is Phase.REBOOT
    assert comp.stats.reboots == 1
    assert "the mode STABILIZE that stopped the commanding was the reboot" in comp.reason
