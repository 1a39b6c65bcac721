"""What the companion says when a reboot is what stopped the commanding (the vehicle comes back in
its default mode, or after a silence): the reason names the reboot, not a pilot takeover."""

from __future__ import annotations

import pytest
from test_companion import ARMED, DISARMED, PX4_OFFBOARD, PX4_POSCTL, Vehicle, make

from mavguide.link.companion import Phase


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
