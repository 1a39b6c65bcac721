"""The companion protocol and failsafe state machine, without sockets or clocks.

Messages are real MAVLink 2 frames: encoded by a codec with the sender's ids and decoded by
the companion's codec, so source ids, NaN fields and timestamps are what a vehicle would send.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mavguide.config import ServiceConfig
from mavguide.link.codec import MavlinkCodec, mavlink2
from mavguide.link.companion import Action, Companion, Phase
from mavguide.link.frames import state_from_mavlink
from mavguide.link.messages import (
    TYPE_MASK_VELOCITY_YAW_RATE,
    Autopilot,
    command_long_message,
    decode_mode,
    heartbeat_message,
    hold_setpoint,
    is_guided_mode,
    setpoint_message,
)

PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
PX4_LAND = (4 << 16) | (6 << 24)
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class Vehicle:
    """A scripted sender: real frames from (system_id, component_id) into the companion's codec."""

    def __init__(self, comp: Companion, sysid: int = 1, compid: int = 1,
                 autopilot: int = mavlink2.MAV_AUTOPILOT_PX4) -> None:
        self.comp = comp
        self.tx = MavlinkCodec(sysid, compid)
        self.rx = MavlinkCodec(191, 191)
        self.autopilot = autopilot
        self.boot_ms = 1000
        self._tel_now: float | None = None  # ``now`` of the last telemetry()

    def send(self, msg: object, now: float) -> None:
        for m in self.rx.feed(self.tx.encode(msg)):
            self.comp.handle(m, now)

    def heartbeat(self, now: float, custom_mode: int = PX4_POSCTL, base_mode: int = DISARMED,
                  mav_type: int = mavlink2.MAV_TYPE_QUADROTOR) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(mav_type, self.autopilot, base_mode, custom_mode,
                                                     mavlink2.MAV_STATE_STANDBY, 3), now)

    def telemetry(self, now: float, pos: tuple[float, float, float] = (1.0, 2.0, -3.0),
                  vel: tuple[float, float, float] = (0.1, 0.2, -0.3), yaw: float = 0.5,
                  yawspeed: float = 0.05, boot_ms: int | None = None) -> None:
        if boot_ms is None:  # the vehicle's clock runs at the rate of ``now``, as a real one does
            step = 20 if self._tel_now is None else max(1, round((now - self._tel_now) * 1000.0))
            boot_ms = self.boot_ms + step
        self.boot_ms, self._tel_now = boot_ms, now
        self.send(mavlink2.MAVLink_local_position_ned_message(self.boot_ms, *pos, *vel), now)
        self.send(mavlink2.MAVLink_attitude_message(self.boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, yawspeed), now)

    def ack(self, command: int, now: float, result: int = mavlink2.MAV_RESULT_ACCEPTED,
            target_component: int = 191) -> None:
        self.send(mavlink2.MAVLink_command_ack_message(command, result, 0, 0, 1, target_component), now)


def make(engage: str = "pilot", *, duration_s: float = 10.0, origin: str = "absolute",
         system_id: int | None = None, **service: object) -> Companion:
    return Companion(ServiceConfig(**service), duration_s=duration_s, origin=origin,  # type: ignore[arg-type]
                     engage=engage, system_id=system_id)  # type: ignore[arg-type]


def guiding(comp: Companion, veh: Vehicle, now: float = 0.0) -> float:
    """Bring a pilot-engage companion into GUIDING at ``now``; returns the time."""
    veh.heartbeat(now, PX4_OFFBOARD, ARMED)
    veh.telemetry(now)
    plan = comp.tick(now)
    assert plan.action is Action.GUIDE
    assert comp.phase is Phase.GUIDING
    return now


# ---------------------------------------------------------------------- modes


def test_px4_custom_mode_bytes() -> None:
    assert decode_mode(Autopilot.PX4, 393216) == "OFFBOARD"
    assert is_guided_mode(Autopilot.PX4, 393216)
    assert not is_guided_mode(Autopilot.PX4, PX4_POSCTL)
    assert decode_mode(Autopilot.PX4, PX4_LAND) == "AUTO.LAND"
    # the sub-mode byte must not make OFFBOARD look like something else, nor vice versa
    assert is_guided_mode(Autopilot.PX4, PX4_OFFBOARD | (3 << 24))
    assert not is_guided_mode(Autopilot.PX4, 6)


def test_arducopter_mode_numbers() -> None:
    assert decode_mode(Autopilot.ARDUPILOT, 4) == "GUIDED"
    assert decode_mode(Autopilot.ARDUPILOT, 9) == "LAND"
    assert decode_mode(Autopilot.ARDUPILOT, 5) == "LOITER"
    assert is_guided_mode(Autopilot.ARDUPILOT, 4)
    assert not is_guided_mode(Autopilot.ARDUPILOT, PX4_OFFBOARD)


# ---------------------------------------------------------------------- vehicle selection


def test_first_autopilot_heartbeat_selects_vehicle_and_flavour() -> None:
    comp = make()
    Vehicle(comp, sysid=7, compid=191).heartbeat(0.0)           # a companion, not a vehicle
    Vehicle(comp, sysid=8, compid=1, autopilot=mavlink2.MAV_AUTOPILOT_INVALID).heartbeat(0.0)
    Vehicle(comp, sysid=9, compid=1).heartbeat(0.0, mav_type=mavlink2.MAV_TYPE_GCS)
    assert comp.vehicle is None
    assert comp.phase is Phase.WAITING
    Vehicle(comp, sysid=42, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA).heartbeat(0.1)
    Vehicle(comp, sysid=43).heartbeat(0.2)
    assert comp.vehicle is not None
    assert comp.vehicle.system_id == 42
    assert comp.vehicle.autopilot is Autopilot.ARDUPILOT
    assert comp.phase is Phase.STANDBY


def test_system_id_option_picks_the_vehicle() -> None:
    comp = make(system_id=5)
    Vehicle(comp, sysid=4).heartbeat(0.0)
    assert comp.vehicle is None
    Vehicle(comp, sysid=5).heartbeat(0.0)
    assert comp.vehicle is not None
    assert comp.vehicle.system_id == 5
    assert comp.vehicle.autopilot is Autopilot.PX4


def test_telemetry_only_from_vehicle_component_1() -> None:
    comp = make()
    veh = Vehicle(comp, sysid=1)
    veh.heartbeat(0.0)
    Vehicle(comp, sysid=2).telemetry(0.0)              # another system
    Vehicle(comp, sysid=1, compid=100).telemetry(0.0)  # a camera on the vehicle
    assert not comp.state_fresh(0.0)
    assert comp.stats.foreign == 4
    veh.telemetry(0.0, pos=(1.0, 2.0, -3.0), vel=(0.1, 0.2, -0.3), yaw=0.5, yawspeed=0.05)
    assert comp.state_fresh(0.0)
    np.testing.assert_allclose(comp.state(), state_from_mavlink((1, 2, -3), (0.1, 0.2, -0.3), 0.5, 0.05),
                               rtol=1e-6, atol=1e-6)


def test_foreign_heartbeat_does_not_change_mode() -> None:
    comp = make()
    veh = Vehicle(comp)
    guiding(comp, veh)
    Vehicle(comp, sysid=3).heartbeat(0.05, PX4_POSCTL, ARMED)
    assert comp.tick(0.1).action is Action.GUIDE


# ---------------------------------------------------------------------- bad input


def test_nan_fields_ignored_and_counted() -> None:
    comp = make()
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    veh.telemetry(0.1, pos=(math.nan, 0.0, -1.0))
    veh.telemetry(0.1, yaw=math.inf)
    assert comp.stats.nonfinite == 2
    plan = comp.tick(0.1)
    assert plan.x is not None
    assert np.all(np.isfinite(plan.x))
    np.testing.assert_allclose(plan.x[0:3], [2.0, 1.0, 3.0], atol=1e-6)  # the t = 0 sample


def test_finite_but_impossible_fields_ignored_and_counted() -> None:
    """A yaw rate of 3e38 rad/s (finite: it passes the NaN check) or a 500 m/s velocity is no
    vehicle's: never used, counted, one warning; the last good sample stays the state."""
    comp = make()
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    veh.telemetry(0.1, yawspeed=3e38)       # ATTITUDE ignored (its LOCAL_POSITION_NED is fine)
    veh.telemetry(0.12, vel=(500.0, 0.0, 0.0))  # LOCAL_POSITION_NED ignored
    veh.telemetry(0.14, pos=(0.0, 2e5, 0.0), yaw=7.0)  # both ignored
    assert comp.stats.implausible == 4
    assert comp.stats.nonfinite == 0
    plan = comp.tick(0.14)
    assert plan.x is not None
    assert abs(plan.x[7]) < 1.0
    assert np.max(np.abs(plan.x[4:7])) < 1.0
    warnings = [text for level, text in plan.events if level == "warning" and "cannot report" in text]
    assert len(warnings) == 1
    assert "yawspeed = 3e+38" in warnings[0]
    veh.telemetry(0.16, yawspeed=34.0)      # a fast but possible yaw rate is used
    assert comp.stats.implausible == 4
    assert comp.tick(0.16).x[7] == pytest.approx(-34.0, rel=1e-6)  # NED yaw rate -> ENU r


def test_time_going_backwards_ignored_and_counted() -> None:
    comp = make()
    veh = Vehicle(comp)
    veh.heartbeat(0.0, PX4_OFFBOARD, ARMED)
    veh.telemetry(0.0, pos=(1.0, 1.0, -1.0), boot_ms=5000)
    veh.telemetry(0.05, pos=(9.0, 9.0, -9.0), boot_ms=4000)
    assert comp.stats.time_backwards == 2
    np.testing.assert_allclose(comp.state()[0:3], [1.0, 1.0, 1.0], atol=1e-6)
    # the rejected sample does not refresh the state either
    assert not comp.state_fresh(0.0 + comp.cfg.state_timeout_s + 0.01)


def test_malformed_bytes_never_reach_the_companion() -> None:
    comp = make()
    rx = MavlinkCodec(191, 191)
    frame = MavlinkCodec(1, 1).encode(heartbeat_message())
    for junk in (b"", b"\xfd\x09", frame[:-3], bytes(reversed(frame)), b"\x00" * 300):
        for m in rx.feed(junk):
            comp.handle(m, 0.0)
    assert comp.vehicle is None
    assert rx.stats.bad >= 3


# ---------------------------------------------------------------------- engage


def test_pilot_engage_streams_hold_then_guides_on_offboard() -> None:
    comp = make(origin="engage")
    veh = Vehicle(comp)
    veh.heartbeat(0.0, PX4_POSCTL, ARMED)
    veh.telemetry(0.0)
    plan = comp.tick(0.0)
    assert plan.action is Action.HOLD  # PX4 needs the stream before OFFBOARD
    # the stream intervals, and AUTOPILOT_VERSION (the BODY_NED rotation depends on the version)
    assert {c.command for c in plan.commands} == {mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                  mavlink2.MAV_CMD_REQUEST_MESSAGE}
    assert not any(c.command == mavlink2.MAV_CMD_DO_SET_MODE for c in plan.commands)
    veh.heartbeat(1.0, PX4_OFFBOARD, ARMED)
    veh.telemetry(1.0)
    plan = comp.tick(1.0)
    assert plan.action is Action.GUIDE
    assert plan.t_ref_s == 0.0
    # the path frame's origin is the engage point, ENU of NED (1, 2, -3); positions are handed out
    # in that frame (the path and the obstacles of the config need no translation)
    assert comp.path_origin_m == pytest.approx((2.0, 1.0, 3.0), abs=1e-6)
    assert plan.x is not None
    assert plan.x[0:3] == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    veh.telemetry(1.25)
    assert comp.tick(1.25).t_ref_s == pytest.approx(0.25)
    assert any("engaged" in text for _, text in plan.events)


def _intervals(commands):  # type: ignore[no-untyped-def]
    """The SET_MESSAGE_INTERVAL requests among ``commands``."""
    return tuple(c for c in commands if c.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)


INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
PX4_STREAMS = [mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE,
               mavlink2.MAVLINK_MSG_ID_ODOMETRY, mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
               mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]


def _status(veh: Vehicle, now: float) -> None:
    """The PX4 status streams the daemon asks for besides position and attitude (one sample each;
    sent at 10 Hz by the tests, ODOMETRY's requested rate)."""
    nan21 = [float("nan")] * 21
    veh.send(mavlink2.MAVLink_odometry_message(int(now * 1e6), 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                               nan21, nan21, 0, 0, 100), now)
    flags = (mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ
             | mavlink2.ESTIMATOR_VELOCITY_VERT | mavlink2.ESTIMATOR_POS_HORIZ_REL)
    veh.send(mavlink2.MAVLink_estimator_status_message(int(now * 1e6), flags, 0, 0, 0, 0, 0, 0, 0, 0), now)
    veh.send(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_IN_AIR), now)


def test_message_intervals_requested_one_at_a_time_each_until_its_own_ack() -> None:
    """SET_MESSAGE_INTERVAL requests share command id 511: one in flight at a time, each until
    its own ACK (main: one ACK marked all three done); every stream the daemon relies on."""
    comp = make(telemetry_rate_hz=50.0)
    veh = Vehicle(comp)
    veh.heartbeat(0.0)
    cmds = _intervals(comp.tick(0.0).commands)
    assert [(int(c.params[0]), c.params[1]) for c in cmds] == [(32, pytest.approx(20000.0))]
    assert _intervals(comp.tick(0.5).commands) == ()          # in flight, its retry not due
    veh.ack(INTERVAL, 0.6, target_component=190)             # a GCS's answer: not ours
    assert comp.retry.result("interval:32") is None
    veh.ack(INTERVAL, 0.7)
    asked = []
    t = 0.7
    for k in range(200):  # the vehicle streams at the requested rates and answers each request
        t += 0.02
        veh.telemetry(t)
        if k % 5 == 0:
            _status(veh, t)
            for c in _intervals(comp.tick(t).commands):
                asked.append((int(c.params[0]), c.params[1]))
                veh.ack(INTERVAL, t + 0.01)
    assert asked == [(30, pytest.approx(20000.0)), (331, pytest.approx(1e5)), (230, pytest.approx(5e5)),
                     (245, pytest.approx(5e5))]
    assert _intervals(comp.tick(t).commands) == ()
    assert comp.stats.rate_reasserts == 0
    assert comp.streams.missing(t) == []


def _engaged_px4(rate_hz: float = 50.0, **service: object) -> tuple[Companion, Vehicle, float]:
    """A PX4 companion whose every interval request was answered (returns the time)."""
    comp = make(telemetry_rate_hz=rate_hz, **service)
    veh = Vehicle(comp)
    veh.heartbeat(0.0)
    t = 0.0
    for _ in range(len(PX4_STREAMS) + 2):
        for _c in _intervals(comp.tick(t).commands):
            veh.ack(INTERVAL, t + 0.005)
        t += 0.01
    assert all(comp.streams.is_acknowledged(mid) for mid in PX4_STREAMS)
    return comp, veh, t


def test_telemetry_rate_drop_reasserts_the_interval() -> None:
    """ArduPilot re-applies its SR* rates when a GCS sends REQUEST_DATA_STREAM: 50 Hz -> 4 Hz."""
    comp, veh, t0 = _engaged_px4(rate_watch_fraction=0.5)
    sent: list[tuple[float, int]] = []
    for k in range(300):  # 6 s: 2 s at 50 Hz, then 4 Hz (the slow status streams go on)
        t = t0 + 0.02 + 0.02 * k
        if t < 2.0 or k % 12 == 0:
            veh.telemetry(t)
        if k % 5 == 0:
            _status(veh, t)
            for c in _intervals(comp.tick(t).commands):
                sent.append((t, int(c.params[0])))
                veh.ack(INTERVAL, t + 0.005)
    assert sent, "the rate drop was never answered"
    assert 2.5 <= sent[0][0] <= 3.1  # once the 1 s window holds only the low rate
    assert {mid for _t, mid in sent} == {30, 32}
    # answered, the rate still low: again two windows after the last time, not every tick
    firsts = sorted({t for t, mid in sent if mid == 32})
    assert len(firsts) >= 2
    assert all(b - a >= 2.0 - 1e-9 for a, b in itertools.pairwise(firsts))
    assert comp.stats.rate_reasserts == len(sent)


def test_telemetry_blackout_is_not_a_rate_drop() -> None:
    """A silent link (no telemetry, no heartbeat) re-asserts nothing, during it or just after it;
    streams stopped while heartbeats go on (SR* = 0) still are a rate drop."""
    comp, veh, t0 = _engaged_px4(rate_watch_fraction=0.5)
    sent: list[float] = []
    for k in range(400):  # 8 s at 50 Hz with a 3 s blackout (2–5 s) of everything
        t = t0 + 0.02 + 0.02 * k
        if not 2.0 <= t < 5.0:
            veh.telemetry(t)
            if k % 5 == 0:
                _status(veh, t)
            if k % 50 == 0:
                veh.heartbeat(t)
        if k % 5 == 0:
            sent += [t for c in comp.tick(t).commands if c.command == INTERVAL]
    assert [t for t in sent if t > 0.5] == []
    assert comp.stats.rate_reasserts == 0
    for k in range(150):  # then the streams stop but the heartbeats go on: that is a rate drop
        t = 8.02 + 0.02 * k
        if k % 50 == 0:
            veh.heartbeat(t)
        comp.tick(t)
    assert comp.stats.rate_reasserts == len(PX4_STREAMS)  # every watched stream


def test_auto_engage_px4_prestreams_offboard_then_arms() -> None:
    """PX4's documented order: stream setpoints, select OFFBOARD (accepted disarmed), then arm
    (arming first would need Hold, which needs a global position: refused indoors)."""
    comp = make("auto")
    veh = Vehicle(comp)
    veh.heartbeat(0.0, PX4_POSCTL, DISARMED)
    veh.ack(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0.0)
    t = 0.0
    sent: list[tuple[float, int]] = []
    while t < 1.0:
        veh.telemetry(t)
        plan = comp.tick(t)
        assert plan.action is Action.HOLD
        sent += [(t, c.command) for c in plan.commands if c.command not in (
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE)]  # streams, version
        t = round(t + 0.1, 6)
    assert sent == []  # streaming only, for prestream_s
    veh.telemetry(t)
    plan = comp.tick(t)
    mode_cmd = [c for c in plan.commands if c.command == mavlink2.MAV_CMD_DO_SET_MODE]
    assert mode_cmd
    assert mode_cmd[0].params[:3] == (1.0, 6.0, 0.0)
    assert not [c for c in plan.commands if c.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM]
    veh.heartbeat(t, PX4_OFFBOARD, DISARMED)
    plan = comp.tick(t + 0.1)
    assert [c for c in plan.commands if c.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM]
    assert plan.action is Action.HOLD
    veh.heartbeat(t + 0.2, PX4_OFFBOARD, ARMED)
    veh.telemetry(t + 0.2)
    # armed on the ground: the takeoff climb (a vertical velocity setpoint), not the path yet
    plan = comp.tick(t + 0.2)
    assert plan.action is Action.CLIMB
    assert plan.command is not None
    assert plan.command[2] > 0
    assert not np.any(plan.command[[0, 1, 3]])
    assert comp.engaged_at_s is None


def _climb(comp: Companion, veh: Vehicle, t0: float, alt_m: float, landed: int | None,
           until_s: float) -> list[tuple[float, Action, float]]:
    """Tick a PX4 takeoff from t0 to until_s with a vehicle that follows the climb command at
    once (its velocity = the last command); (t, action, z up) per tick."""
    out = []
    z, vz = 0.0, 0.0
    t = t0
    while t < until_s:
        if landed is not None:
            veh.send(mavlink2.MAVLink_extended_sys_state_message(
                0, mavlink2.MAV_LANDED_STATE_IN_AIR if (z > 0.1 and landed < 0) else
                (landed if landed >= 0 else mavlink2.MAV_LANDED_STATE_ON_GROUND)), t)
        veh.heartbeat(t, PX4_OFFBOARD, ARMED)
        veh.telemetry(t, pos=(0.0, 0.0, -z), vel=(0.0, 0.0, -vz), yaw=0.0, yawspeed=0.0)
        plan = comp.tick(t)
        out.append((t, plan.action, z))
        if plan.action is Action.GUIDE or comp.phase is Phase.REFUSED:
            break
        vz = float(plan.command[2]) if plan.command is not None else 0.0
        z += vz * 0.1
        t = round(t + 0.1, 6)
    return out


@pytest.mark.parametrize("landed", [-1, None])  # -1: EXTENDED_SYS_STATE says in air once off the ground
def test_px4_takeoff_starts_the_path_once_airborne_and_following(landed: int | None) -> None:
    comp = make("auto", takeoff_alt_m=1.0, takeoff_speed_m_s=0.5)
    veh = Vehicle(comp)
    veh.heartbeat(0.0, PX4_OFFBOARD, ARMED)
    veh.telemetry(0.0, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yawspeed=0.0)
    comp.tick(0.0)
    ticks = _climb(comp, veh, 1.1, 1.0, landed, 20.0)
    t_eng, action, z = ticks[-1]
    assert action is Action.GUIDE
    assert comp.engaged_at_s == t_eng
    assert comp.reference_time_s(t_eng) == 0.0  # the path starts now, not at arming
    assert z >= 0.9  # climbed to within 10 % of takeoff_alt_m
    climbs = [a for _t, a, _z in ticks[:-1]]
    assert set(climbs) == {Action.CLIMB}
    # the command slowed toward the climb's end: the path starts from a hover, not a climb
    assert abs(ticks[-2][2] - ticks[-3][2]) < 0.02


def test_px4_takeoff_waits_for_the_landed_state_then_refuses_after_the_timeout() -> None:
    comp = make("auto", takeoff_alt_m=1.0, takeoff_timeout_s=5.0)
    veh = Vehicle(comp)
    veh.heartbeat(0.0, PX4_OFFBOARD, ARMED)
    veh.telemetry(0.0, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yawspeed=0.0)
    comp.tick(0.0)
    # climbed and following, but the vehicle keeps saying "on ground" (e.g. its land detector)
    ticks = _climb(comp, veh, 1.1, 1.0, mavlink2.MAV_LANDED_STATE_ON_GROUND, 20.0)
    assert all(a is not Action.GUIDE for _t, a, _z in ticks)
    assert comp.phase is Phase.REFUSED
    assert "no takeoff within 5 s" in comp.reason
    assert "landed state on ground" in comp.reason
    assert ticks[-1][0] == pytest.approx(1.1 + 5.0, abs=0.11)  # 5 s after the first climb setpoint


def test_px4_pilot_offboard_on_the_ground_climbs_first_in_the_air_guides_at_once() -> None:
    comp = make("pilot", takeoff_alt_m=1.0)
    veh = Vehicle(comp)
    veh.heartbeat(0.0, PX4_OFFBOARD, ARMED)
    _ext_sys_state(veh, mavlink2.MAV_LANDED_STATE_ON_GROUND, 0.0)
    veh.telemetry(0.0, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yawspeed=0.0)
    assert comp.tick(0.0).action is Action.CLIMB
    assert comp.phase is Phase.STARTING
    ticks = _climb(comp, veh, 0.1, 1.0, -1, 20.0)
    assert ticks[-1][1] is Action.GUIDE
    assert ticks[-1][2] >= 0.9
    # a pilot who leaves OFFBOARD during the climb took over
    comp2 = make("pilot", takeoff_alt_m=1.0)
    veh2 = Vehicle(comp2)
    veh2.heartbeat(0.0, PX4_OFFBOARD, ARMED)
    _ext_sys_state(veh2, mavlink2.MAV_LANDED_STATE_ON_GROUND, 0.0)
    veh2.telemetry(0.0, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yawspeed=0.0)
    assert comp2.tick(0.0).action is Action.CLIMB
    veh2.heartbeat(0.1, PX4_POSCTL, ARMED)
    veh2.telemetry(0.1, pos=(0.0, 0.0, -0.05), vel=(0.0, 0.0, -0.3), yawspeed=0.0)
    assert comp2.tick(0.1).action is Action.NONE
    assert comp2.phase is Phase.TAKEOVER
    # already in the air when the pilot selects OFFBOARD: the path starts at once
    comp3 = make("pilot")
    veh3 = Vehicle(comp3)
    veh3.heartbeat(0.0, PX4_OFFBOARD, ARMED)
    _ext_sys_state(veh3, mavlink2.MAV_LANDED_STATE_IN_AIR, 0.0)
    veh3.telemetry(0.0)
    assert comp3.tick(0.0).action is Action.GUIDE


def _ext_sys_state(veh: Vehicle, landed_state: int, now: float) -> None:
    veh.send(mavlink2.MAVLink_extended_sys_state_message(0, landed_state), now)


def test_arducopter_pilot_engage_waits_until_airborne() -> None:
    comp = make("pilot")
    veh = Vehicle(comp, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    veh.heartbeat(0.0, 4, ARMED)  # GUIDED, armed, but on the ground
    _ext_sys_state(veh, mavlink2.MAV_LANDED_STATE_ON_GROUND, 0.0)
    for k in range(5):
        veh.telemetry(0.1 * k)
        assert comp.tick(0.1 * k).action is Action.NONE  # no velocity target while landed
    _ext_sys_state(veh, mavlink2.MAV_LANDED_STATE_IN_AIR, 0.5)
    veh.telemetry(0.6)
    assert comp.tick(0.6).action is Action.GUIDE


def test_arducopter_on_lost_requested_when_giving_up_and_at_stop() -> None:
    comp = make("pilot", on_lost="brake", hold_s=0.5)
    veh = Vehicle(comp, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    veh.heartbeat(0.0, 4, ARMED)
    _ext_sys_state(veh, mavlink2.MAV_LANDED_STATE_IN_AIR, 0.0)
    veh.telemetry(0.0)
    assert comp.tick(0.0).action is Action.GUIDE
    cmds = []
    for k in range(1, 20):  # telemetry stops: stale, then lost
        veh.heartbeat(0.1 * k, 4, ARMED)
        cmds += [c for c in comp.tick(0.1 * k).commands if c.command == mavlink2.MAV_CMD_DO_SET_MODE]
    assert comp.phase is Phase.LOST
    assert cmds
    assert cmds[0].params[:2] == (1.0, 17.0)  # BRAKE
    assert "requesting BRAKE" in comp.reason
    veh.heartbeat(2.1, 17, ARMED)  # the vehicle is in BRAKE: no more requests
    assert [c for c in comp.tick(2.2).commands if c.command == mavlink2.MAV_CMD_DO_SET_MODE] == []
    # stopped while guiding: the final setpoint and the on_lost mode
    comp2 = make("pilot", on_lost="land")
    veh2 = Vehicle(comp2, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    veh2.heartbeat(0.0, 4, ARMED)
    _ext_sys_state(veh2, mavlink2.MAV_LANDED_STATE_IN_AIR, 0.0)
    veh2.telemetry(0.0)
    assert comp2.tick(0.0).action is Action.GUIDE
    assert comp2.stop("signal")
    assert [c.params[:2] for c in comp2.stop_commands] == [(1.0, 9.0)]  # LAND


def test_auto_engage_arducopter_guided_arm_takeoff_then_guides() -> None:
    comp = make("auto", takeoff_alt_m=1.0)
    veh = Vehicle(comp, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    veh.heartbeat(0.0, 0, DISARMED)  # STABILIZE
    veh.telemetry(0.0, pos=(0.0, 0.0, 0.0))
    _ext_sys_state(veh, mavlink2.MAV_LANDED_STATE_ON_GROUND, 0.0)  # the landed state is known
    plan = comp.tick(0.0)
    assert plan.action is Action.NONE  # no velocity targets before/while taking off
    mode = [c for c in plan.commands if c.command == mavlink2.MAV_CMD_DO_SET_MODE]
    assert mode[0].params[:2] == (1.0, 4.0)
    veh.heartbeat(0.1, 4, DISARMED)
    veh.telemetry(0.1, pos=(0.0, 0.0, 0.0))
    plan = comp.tick(0.1)
    assert any(c.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM for c in plan.commands)
    assert comp.phase is Phase.STARTING  # not a takeover although not armed yet
    veh.heartbeat(0.2, 4, ARMED)
    veh.telemetry(0.2, pos=(0.0, 0.0, 0.0))
    plan = comp.tick(0.2)
    takeoff = [c for c in plan.commands if c.command == mavlink2.MAV_CMD_NAV_TAKEOFF]
    assert takeoff[0].params[6] == 1.0
    assert plan.action is Action.NONE
    veh.telemetry(0.3, pos=(0.0, 0.0, -0.5))
    assert comp.tick(0.3).action is Action.NONE  # still climbing
    veh.telemetry(0.4, pos=(0.0, 0.0, -0.95))
    _ext_sys_state(veh, mavlink2.MAV_LANDED_STATE_IN_AIR, 0.4)
    plan = comp.tick(0.4)
    # in the air at 90 %: velocity targets (ArduCopter takes them in the air) finish the climb
    assert plan.action is Action.CLIMB
    assert plan.command is not None
    assert plan.command[2] == pytest.approx(1.5 * 0.05)  # the last 5 cm, up
    t = 0.4
    while plan.action is Action.CLIMB:  # hovering at 1 m, following: the path starts after 0.5 s
        t = round(t + 0.1, 3)
        veh.telemetry(t, pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), yawspeed=0.0)
        plan = comp.tick(t)
    assert plan.action is Action.GUIDE
    # over the last SETTLE_S (0.4 to 0.9 s) in the air, at the altitude, and following on average
    # (the 0.4 s sample's 0.3 m/s climb among five of hovering: a mean of 0.05 m/s)
    assert t == pytest.approx(0.9)
    assert plan.t_ref_s == 0.0


# ---------------------------------------------------------------------- failsafes


def test_stale_state_zero_velocity_then_silence_after_hold() -> None:
    comp = make(state_timeout_s=0.3, hold_s=1.0)
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    assert comp.tick(0.3).action is Action.GUIDE       # exactly at the timeout: still fresh
    plan = comp.tick(0.31)
    assert plan.action is Action.HOLD
    assert plan.x is None                                # stale state is never handed out
    assert comp.phase is Phase.STALE
    assert any("zero velocity" in text for _, text in plan.events)
    assert comp.tick(1.29).action is Action.HOLD
    assert comp.tick(1.29).events == ()                  # logged once
    plan = comp.tick(1.31)
    assert plan.action is Action.NONE
    assert comp.phase is Phase.LOST
    assert any("stopped sending" in text for _, text in plan.events)
    veh.telemetry(1.4)                                   # state back: no re-engagement
    assert comp.tick(1.4).action is Action.NONE


def test_stale_then_fresh_resumes_guiding() -> None:
    comp = make(state_timeout_s=0.3, hold_s=2.0)
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    assert comp.tick(0.5).action is Action.HOLD
    veh.telemetry(0.6)
    plan = comp.tick(0.6)
    assert plan.action is Action.GUIDE
    assert plan.t_ref_s == pytest.approx(0.6)


def test_hold_zero_means_silence_right_after_timeout() -> None:
    comp = make(state_timeout_s=0.3, hold_s=0.0)
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    assert comp.tick(0.31).action is Action.NONE


@pytest.mark.parametrize(("custom_mode", "base_mode"), [(PX4_POSCTL, ARMED), (PX4_OFFBOARD, DISARMED)])
def test_pilot_takeover_stops_at_next_tick_for_good(custom_mode: int, base_mode: int) -> None:
    comp = make()
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    assert comp.may_command()
    veh.heartbeat(0.05, custom_mode, base_mode)  # arrives while the 0.0 tick is still solving
    assert not comp.may_command()                # so its command is not sent either
    veh.telemetry(0.05)
    plan = comp.tick(0.1)
    assert plan.action is Action.NONE
    assert plan.commands == ()  # no mode re-request: never fight the pilot
    assert comp.phase is Phase.TAKEOVER
    assert any("takeover" in text for _, text in plan.events)
    veh.heartbeat(0.5, PX4_OFFBOARD, ARMED)
    veh.telemetry(0.5)
    assert comp.tick(0.6).action is Action.NONE


def test_end_of_trajectory_holds() -> None:
    comp = make(duration_s=2.0)
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    veh.telemetry(1.9)
    assert comp.tick(1.9).action is Action.GUIDE
    veh.telemetry(2.0)
    plan = comp.tick(2.0)
    assert plan.action is Action.HOLD
    assert comp.phase is Phase.FINISHED
    assert plan.commands == ()
    veh.telemetry(5.0)
    assert comp.tick(5.0).action is Action.HOLD


def test_end_of_trajectory_lands_and_then_stops_commanding() -> None:
    comp = make(duration_s=1.0, on_finish="land")
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    veh.telemetry(1.0)
    plan = comp.tick(1.0)
    assert comp.phase is Phase.LANDING
    veh.telemetry(1.1)
    plan = comp.tick(1.1)
    land = [c for c in plan.commands if c.command == mavlink2.MAV_CMD_DO_SET_MODE]
    assert land[0].params[:3] == (1.0, 4.0, 6.0)  # PX4 AUTO.LAND
    assert plan.action is Action.HOLD
    veh.heartbeat(1.2, PX4_LAND, ARMED)
    veh.telemetry(1.2)
    plan = comp.tick(1.2)
    assert plan.action is Action.NONE
    assert comp.phase is Phase.LANDING  # an expected mode change, not a takeover
    assert not comp.stop()  # and no final setpoint once LAND flies the vehicle


def test_stop_asks_for_a_final_zero_setpoint_only_when_commanding() -> None:
    comp = make()
    veh = Vehicle(comp)
    guiding(comp, veh, 0.0)
    assert comp.stop()
    assert comp.tick(0.1).action is Action.NONE
    idle = make()
    assert not idle.stop()
    standby = make()
    veh = Vehicle(standby)
    veh.heartbeat(0.0, PX4_POSCTL, ARMED)
    veh.telemetry(0.0)
    assert standby.tick(0.0).action is Action.HOLD
    assert not standby.stop()  # a hold stream in POSCTL flies nothing: no final setpoint


# ---------------------------------------------------------------------- messages


def test_setpoint_message_mask_frame_and_yaw_rate_clip() -> None:
    sp = hold_setpoint("body_ned")
    msg = setpoint_message(sp._replace(yaw_rate=10.0), target_system=3, time_boot_ms=1234)
    assert msg.type_mask == TYPE_MASK_VELOCITY_YAW_RATE == 1479
    assert msg.coordinate_frame == mavlink2.MAV_FRAME_BODY_NED
    assert msg.target_system == 3
    assert msg.target_component == 1
    assert abs(msg.yaw_rate) < math.pi
    assert hold_setpoint("local_ned").frame == mavlink2.MAV_FRAME_LOCAL_NED
    hb = heartbeat_message()
    assert (hb.type, hb.autopilot) == (18, 8)


def test_command_long_carries_retry_confirmation() -> None:
    comp = make("auto")
    veh = Vehicle(comp)
    veh.heartbeat(0.0)
    first = comp.tick(0.0).commands[0]
    # unanswered, it queues behind the other requests of its id (one in flight at a time)
    again = next(c for k in range(10, 60) for c in comp.tick(0.1 * k).commands if c.params == first.params)
    assert (first.confirmation, again.confirmation) == (0, 1)
    msg = command_long_message(again, target_system=1)
    assert (msg.target_system, msg.target_component, msg.confirmation) == (1, 1, 1)
