"""The companion computer's MAVLink protocol and failsafes, sans I/O.

:class:`Companion` is a pure state machine: the asyncio layer (:mod:`mavguide.app.service`) hands it
every decoded message with :meth:`Companion.handle` and asks it once per control tick what to do
with :meth:`Companion.tick`; both take the monotonic time ``now_s`` as an argument and neither
reads a clock or a socket, so every rule below is unit-tested without sleeping.

Rules (``../shared/MAVLINK.md``):

- Vehicle selection: the first HEARTBEAT from component 1 of a system id ≠ 0 whose autopilot is
  not MAV_AUTOPILOT_INVALID (or the one ``system_id`` given); its autopilot field chooses PX4 or
  ArduPilot behaviour (MAV_AUTOPILOT_ARDUPILOTMEGA = 3 -> ArduPilot, anything else PX4-like).
- Telemetry (LOCAL_POSITION_NED, ATTITUDE, HEARTBEAT, COMMAND_ACK) is accepted only from the
  vehicle's system id and component 1. Non-finite fields, ``time_boot_ms`` going backwards
  or repeating (a duplicate or replayed frame never refreshes freshness) or ahead of the
  vehicle-clock mapping (a forged timestamp) are ignored and counted in :attr:`Companion.stats`;
  nothing is ever computed from them.
- Modes: PX4 keeps its main mode in byte 2 of HEARTBEAT.custom_mode and the sub mode in byte 3
  (``union px4_custom_mode`` in PX4's ``src/modules/commander/px4_custom_mode.h``), OFFBOARD
  is main mode 6; ArduCopter's custom_mode is its mode number (``ArduCopter/mode.h``,
  ``enum class Number``), GUIDED is 4.  The table is :mod:`mavguide.link.modes`, shared with
  the simulator.
- Failsafes: state older than ``state_timeout_s`` (by the samples' mapped vehicle times, not
  their arrival) is never used: zero velocity, and after
  ``hold_s`` more without fresh state, silence (the autopilot's own failsafe takes over); the
  mode leaving OFFBOARD/GUIDED, or a disarm, while commanding (pilot takeover) stops commanding
  at the next tick for good (no re-request, no fighting); the end of the trajectory holds (zero
  velocity) or lands.

- Estimator: a LOCAL_POSITION_NED farther than ``position_jump_m`` from the previous sample's
  prediction (samples at most ``state_timeout_s`` apart) is a jump.  With a reset flag (PX4
  ODOMETRY ``reset_counter`` changing within ``RESET_MATCH_S``) the jump is taken out of every
  later position (re-anchoring the path and the obstacles); without one it is a glitch: not
  used (zero velocity) until the estimate comes back.  ESTIMATOR_STATUS / EKF_STATUS_REPORT
  flags lacking attitude, velocity or relative position (or in constant-position mode, GPS
  glitching) also make the estimate unusable.
- Reboots: ``time_boot_ms`` jumping back by more than ``reboot_backjump_s`` on 3 samples in a
  row that increase among themselves, with a HEARTBEAT since the first of them, is a reboot (a
  single replayed or reordered frame is not): commanding stops for good (``reboot``), the
  telemetry intervals are requested again.  ArduCopter streams nothing after a reboot until asked
  (SRn_* = 0; SET_MESSAGE_INTERVAL rates live in RAM, ``GCS_MAVLINK::set_message_interval``), so
  no sample shows the new time base: its boot banner does (STATUSTEXT "ArduPilot Ready" /
  "Initialising ArduPilot", ``AP_Vehicle::setup``; :func:`~mavguide.link.vehicle_texts.is_boot_banner`)
  from a vehicle that had sent telemetry, and, should the banner be lost, the rate watch goes on
  after a takeover or a loss (never a command to fly): an acknowledged stream that stopped while
  the heartbeat goes on is requested again, and its restarted ``time_boot_ms`` is the reboot.
- Telemetry streams: every message the daemon relies on
  (:func:`~mavguide.link.stream_watch.wanted_streams`: position, attitude, PX4 ODOMETRY and
  ESTIMATOR_STATUS, ArduPilot EKF_STATUS_REPORT, EXTENDED_SYS_STATE) is requested with
  SET_MESSAGE_INTERVAL, one request of that id in flight at a time (a COMMAND_ACK names only
  the command id), and watched: below ``rate_watch_fraction`` of its requested rate once
  acknowledged, it is requested again.  Guidance does not engage without a required one (the
  landed state on ArduCopter): it waits while the request is pending, then refuses, naming
  what is missing; an engage without one of the others says what that costs.

The rules are small objects the companion composes; it keeps the vehicle, the phases and the
failsafes: :class:`~mavguide.link.sample_gate.SampleGate` (telemetry acceptance, freshness),
:class:`~mavguide.link.estimate_monitor.EstimateMonitor` (the vehicle's estimate: resets, jumps,
trust), :class:`~mavguide.link.reboot_detector.RebootDetector`,
:class:`~mavguide.link.stream_watch.StreamWatch` (interval requests and rate watch),
:class:`~mavguide.link.command_retry.CommandRetry` (COMMAND_LONG resends and ACKs) and
:class:`~mavguide.link.engage.EngageSequence`.

Phases: ``waiting`` (no vehicle) -> ``standby`` (streaming hold setpoints on PX4) -> [``starting``
(``--engage auto``: arm / GUIDED / takeoff / OFFBOARD)] -> ``guiding`` <-> ``stale`` ->
``finished`` | ``landing`` | ``takeover`` | ``failsafe`` | ``lost`` | ``reboot`` | ``refused`` |
``stopped``.

- Vehicle failsafes: while commanding, a HEARTBEAT with system_status CRITICAL (PX4
  ``streams/HEARTBEAT.hpp``: armed with ``vehicle_status.failsafe``; ArduCopter the same on any
  failsafe) or a STATUSTEXT naming a failsafe ("Failsafe activated") is the vehicle's own
  decision, not the pilot's: phase ``failsafe``, silence for good.  PX4 leaves the failsafe of a
  lost offboard signal by itself as soon as setpoints arrive again (the intended mode stays
  OFFBOARD, ``Failsafe::checkModeFallback``), so the daemon never streams again, not even a
  final setpoint at shutdown, and says so when it sees the vehicle back in OFFBOARD.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mavguide.config import ServiceConfig
from mavguide.link.bandwidth import fit_streams
from mavguide.link.codec import mavlink2
from mavguide.link.command_retry import CommandRetry
from mavguide.link.companion_stats import CompanionStats
from mavguide.link.engage import EngageSequence, EngageStep
from mavguide.link.estimate_monitor import ESTIMATOR_MESSAGES, EstimateMonitor
from mavguide.link.frames import state_from_mavlink_fields
from mavguide.link.messages import (
    AUTOPILOT_COMPONENT_ID,
    COMPANION_COMPONENT_ID,
    Autopilot,
    CommandRequest,
    decode_mode,
    is_guided_mode,
    is_land_mode,
    on_lost_request,
    request_message_request,
    set_mode_request,
)
from mavguide.link.reboot_detector import RebootDetector
from mavguide.link.sample_gate import SampleGate, Stream, Verdict
from mavguide.link.stream_watch import StreamWatch, WantedStream, wanted_streams
from mavguide.link.vehicle_texts import StatusTexts, body_ned_is_yaw_only, is_boot_banner, version_of

__all__ = ["Action", "Companion", "CompanionStats", "Phase", "TickPlan", "Vehicle"]

#: MAV_CMD_REQUEST_MESSAGE tries for AUTOPILOT_VERSION before the version counts as unknown.
VERSION_TRIES = 5


class Phase(enum.StrEnum):
    """Where the companion is in its life cycle (see the module docstring)."""

    WAITING = "waiting"
    STANDBY = "standby"
    STARTING = "starting"
    GUIDING = "guiding"
    STALE = "stale"
    FINISHED = "finished"
    LANDING = "landing"
    TAKEOVER = "takeover"
    LOST = "lost"
    FAILSAFE = "failsafe"
    REBOOT = "reboot"
    REFUSED = "refused"
    STOPPED = "stopped"


class Action(enum.StrEnum):
    """What the service sends this tick: nothing, a zero-velocity setpoint, or a guidance command."""

    NONE = "none"
    HOLD = "hold"
    GUIDE = "guide"
    CLIMB = "climb"  # PX4 takeoff: the climb command of TickPlan.command


@dataclass(slots=True)
class Vehicle:
    """What the companion knows of the selected vehicle (from its HEARTBEAT)."""

    system_id: int
    autopilot: Autopilot
    autopilot_id: int
    vehicle_type: int
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    last_heartbeat_s: float = -math.inf

    @property
    def armed(self) -> bool:
        """base_mode has MAV_MODE_FLAG_SAFETY_ARMED (128)."""
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        """Decoded flight mode name."""
        return decode_mode(self.autopilot, self.custom_mode)

    @property
    def guided(self) -> bool:
        """In OFFBOARD (PX4) / GUIDED (ArduCopter)."""
        return is_guided_mode(self.autopilot, self.custom_mode)


@dataclass(frozen=True, slots=True)
class TickPlan:
    """What one control tick does.

    ``x`` is the measured state (8,) ENU/FLU (only for ``Action.GUIDE``), ``t_ref_s`` the
    reference time (s since engage), ``commands`` COMMAND_LONGs due now, ``events`` (level, text)
    to log once each; ``command`` the setpoint (4,) FLU of ``Action.CLIMB`` (the PX4 takeoff).
    """

    action: Action
    phase: Phase
    x: NDArray[np.float64] | None = None
    t_ref_s: float = math.nan
    commands: tuple[CommandRequest, ...] = ()
    events: tuple[tuple[str, str], ...] = ()
    command: NDArray[np.float64] | None = None


class Companion:
    """The companion's protocol and failsafe state machine (pure; time is an argument).

    Parameters
    ----------
    service
        The ``[service]`` section: timeouts, frame, on_finish, telemetry rate, takeoff altitude.
    duration_s
        Length of the trajectory (s of reference time); afterwards hold or land.
    origin
        ``"absolute"``: the path and obstacles in the estimator's local frame; ``"engage"``:
        in a frame whose point ``engage_point_m`` is where the vehicle engages (positions are
        translated into that frame, so path and obstacles move together).
    engage
        ``"pilot"``: start guiding when the pilot selects OFFBOARD/GUIDED (armed);
        ``"auto"``: arm, take off (ArduCopter) and request the mode ourselves.
    system_id
        Only this vehicle; ``None``: the first autopilot heartbeat decides.
    prestream_s
        PX4 auto engage: hold setpoints stream this long before the mode request (s).
    start_m, max_start_distance_m
        ``origin = "absolute"``: the path's start S(0) (ENU, m) and the largest distance from it
        at which guidance may engage (m); farther, the companion refuses (phase ``refused``)
        instead of flying at u_max toward coordinates of an estimator origin it cannot trust.
    reference_clock, time_limit_s
        ``reference.timing = "progress"``: the reference time τ(e) (s) as a function of the time
        since engage e (s), kept by the loop (:class:`~mavguide.control.progress.ProgressClock`;
        ``None``: τ = e), and the longest guided time (s; ``None``: no limit): the trajectory ends
        when τ reaches ``duration_s`` or e reaches ``time_limit_s``.
    """

    def __init__(
        self,
        service: ServiceConfig,
        *,
        duration_s: float,
        origin: Literal["absolute", "engage"] = "absolute",
        engage: Literal["pilot", "auto"] = "pilot",
        system_id: int | None = None,
        prestream_s: float = 1.0,
        start_m: tuple[float, float, float] | None = None,
        max_start_distance_m: float = math.inf,
        engage_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        reference_clock: Callable[[float], float] | None = None,
        time_limit_s: float | None = None,
    ) -> None:
        self.cfg = service
        self.duration_s = float(duration_s)
        self.reference_clock = reference_clock
        self.time_limit_s = time_limit_s
        self.origin = origin
        self.engage = engage
        self.wanted_system_id = system_id
        self.vehicle: Vehicle | None = None
        self.stats = CompanionStats()
        self.phase = Phase.WAITING
        self.engaged_at_s: float | None = None
        #: where the path frame's origin is in the estimator's local frame (ENU, m): positions
        #: handed out (:meth:`state`) are in the path frame, so the path and the obstacles of the
        #: config (both in that frame) need no translation
        self.path_origin_m: NDArray[np.float64] = np.zeros(3)
        self.engage_point_m = engage_point_m
        self.reason = ""
        self._events: list[tuple[str, str]] = []
        emit = self._event
        self.samples = SampleGate(self.stats, emit, service.time_ahead_max_s)
        self.estimate = EstimateMonitor(service.position_jump_m, service.state_timeout_s, self.stats, emit,
                                        yaw_jump_deg=service.yaw_jump_deg,
                                        yaw_reset_hold_s=service.yaw_reset_hold_s)
        self.reboots = RebootDetector(service.reboot_backjump_s)
        self.retry = CommandRetry(emit)
        self.streams = StreamWatch(service.rate_watch_fraction, self.retry, self.stats, emit)
        #: the vehicle's STATUSTEXTs (chunks joined), quoted when it refuses something
        self.texts = StatusTexts()
        #: AUTOPILOT_VERSION (major, minor, patch), None until it arrives
        self.firmware_version: tuple[int, int, int] | None = None
        self._frame_warned = False
        self.engage_seq = EngageSequence(emit, prestream_s=prestream_s, takeoff_alt_m=service.takeoff_alt_m,
                                         origin=origin, start_m=start_m,
                                         max_start_distance_m=max_start_distance_m,
                                         attempts=service.engage_attempts, texts=self.texts,
                                         takeoff_speed_m_s=service.takeoff_speed_m_s,
                                         takeoff_timeout_s=service.takeoff_timeout_s)
        self._climb: NDArray[np.float64] | None = None  # this tick's PX4 takeoff command
        self._now_s = -math.inf  # the tick being decided
        #: the wanted streams fitted to the link, and what they were fitted for
        self._fit: tuple[tuple[Autopilot, float, int | None], tuple[WantedStream, ...]] | None = None
        self._on_lost_pending = False  # ArduCopter: request service.on_lost after giving up
        #: COMMAND_LONGs to send with the final setpoint at :meth:`stop` (ArduCopter: on_lost)
        self.stop_commands: tuple[CommandRequest, ...] = ()
        self._mode_owned = False  # in OFFBOARD/GUIDED on our behalf: leaving it is a takeover
        #: ``--engage auto`` does not start (arm, mode, takeoff) while this says why (the owner,
        #: the loop, sets it while its worker builds the solvers); "" lets it start
        self.auto_wait = ""
        self._auto_wait_told = ""
        self._gate_told = ""  # what the stream gate said last: "", "wait", "missing"
        self._armed_seen = False  # armed while owned: a disarm is a takeover
        self._takeover_why = ""  # what the takeover saw: "mode POSCTL" / "disarm"
        self._back_in_guided_logged = False  # phase failsafe: the vehicle was seen in OFFBOARD again
        self._failsafe_disarm_logged = False  # phase failsafe: the vehicle disarmed (landed)
        #: why there is nothing to fly yet ("" when there is): ``reference.source = "mission"``
        #: before the vehicle's plan is downloaded and built.  An auto engage waits in standby;
        #: a pilot's engage is refused.
        self.plan_pending = ""

    @property
    def landed_state(self) -> int | None:
        """MAV_LANDED_STATE of the last EXTENDED_SYS_STATE (None before any)."""
        return self.engage_seq.landed_state

    # ------------------------------------------------------------------ input

    def handle(self, msg: Any, now_s: float) -> None:
        """Take one decoded message received at monotonic time ``now_s`` (s)."""
        mtype = msg.get_type()
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, src_sys, src_comp, now_s)
            return
        if mtype not in ("LOCAL_POSITION_NED", "ATTITUDE", "COMMAND_ACK", "EXTENDED_SYS_STATE",
                         "STATUSTEXT", "AUTOPILOT_VERSION", *ESTIMATOR_MESSAGES):
            self.stats.other += 1
            return
        v = self.vehicle
        if v is None or src_sys != v.system_id or src_comp != AUTOPILOT_COMPONENT_ID:
            self.stats.foreign += 1
            return
        if mtype == "EXTENDED_SYS_STATE":
            self.engage_seq.landed_state = int(msg.landed_state)
            self.streams.arrival(int(msg.get_msgId()), now_s)
        elif mtype == "STATUSTEXT":
            text = self.texts.handle(msg, now_s)
            if text is not None and text.severity <= mavlink2.MAV_SEVERITY_WARNING:
                self._event("warning", f"vehicle says: {text.text}")
            if (text is not None and is_boot_banner(v.autopilot.value, text.text)
                    and max(self.samples.position.boot_ms, self.samples.attitude.boot_ms) >= 0):
                self._on_reboot(f"its boot banner STATUSTEXT '{text.text.strip()}' after telemetry")
        elif mtype == "AUTOPILOT_VERSION":
            self._on_version(int(msg.flight_sw_version))
        elif mtype in ESTIMATOR_MESSAGES:
            self.estimate.on_status(msg, mtype, now_s)
            self.streams.arrival(int(msg.get_msgId()), now_s)
        elif mtype == "LOCAL_POSITION_NED":
            lpn = self.samples.position
            if self._on_sample(lpn, msg, now_s):
                self.estimate.on_position(lpn.values, lpn.boot_ms, now_s)
        elif mtype == "ATTITUDE":
            att = self.samples.attitude
            if self._on_sample(att, msg, now_s):
                self.estimate.on_attitude(att.values[2], att.values[3], att.boot_ms, now_s)
        else:
            self._on_ack(msg, now_s)

    def _on_heartbeat(self, msg: Any, src_sys: int, src_comp: int, now_s: float) -> None:
        v = self.vehicle
        if v is None:
            if not self._is_vehicle_heartbeat(msg, src_sys, src_comp):
                self.stats.foreign += 1
                return
            ardu = msg.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
            ap = Autopilot.ARDUPILOT if ardu else Autopilot.PX4
            v = Vehicle(system_id=src_sys, autopilot=ap, autopilot_id=int(msg.autopilot),
                        vehicle_type=int(msg.type))
            self.vehicle = v
            self.phase = Phase.STANDBY
            self._event("info", f"vehicle: system {src_sys}, autopilot {msg.autopilot} ({ap.value}), "
                                f"type {msg.type}")
        elif src_sys != v.system_id or src_comp != AUTOPILOT_COMPONENT_ID:
            self.stats.foreign += 1
            return
        self.stats.heartbeats += 1
        old_mode, old_armed = v.mode, v.armed
        v.base_mode, v.custom_mode = int(msg.base_mode), int(msg.custom_mode)
        v.system_status, v.last_heartbeat_s = int(msg.system_status), now_s
        if v.mode != old_mode or v.armed != old_armed:
            self._event("info", f"vehicle mode {v.mode}, {'armed' if v.armed else 'disarmed'}")

    def _is_vehicle_heartbeat(self, msg: Any, src_sys: int, src_comp: int) -> bool:
        if src_sys == 0 or src_comp != AUTOPILOT_COMPONENT_ID:
            return False
        if self.wanted_system_id is not None and src_sys != self.wanted_system_id:
            return False
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return False
        return int(msg.type) not in (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)

    def _on_sample(self, stream: Stream, msg: Any, now_s: float) -> bool:
        """Accept a telemetry sample; False when it was ignored (and counted)."""
        last_ms = stream.boot_ms
        verdict = self.samples.accept(stream, msg, now_s)
        if verdict is Verdict.OLDER:
            if self.reboots.older(stream.name, last_ms, int(msg.time_boot_ms), self.stats.heartbeats):
                self._on_reboot(f"{stream.name} time_boot_ms {last_ms} -> {int(msg.time_boot_ms)} with a new "
                                "heartbeat")
            return False
        if verdict in (Verdict.NONFINITE, Verdict.IMPLAUSIBLE, Verdict.AHEAD):
            return False
        self.reboots.newer(stream.name)
        if verdict is Verdict.DUPLICATE:
            return False
        self.streams.arrival(stream.message_id, now_s)
        return True

    def _on_reboot(self, seen: str) -> None:
        """The vehicle rebooted (``seen``: what showed it)."""
        self.stats.reboots += 1
        # a new time base: forget both streams (the next samples are accepted afresh) and the
        # acknowledged intervals (a reboot resets the stream rates: request them again)
        self.samples.forget()
        self.reboots.reset()
        self.streams.reset()
        self.estimate.new_estimate()
        self.firmware_version = None  # a reboot may come with new firmware: ask again
        self.retry.forget("version")
        what = f"vehicle rebooted ({seen})"
        again = "telemetry intervals requested again"
        if self.phase in (Phase.STARTING, Phase.GUIDING, Phase.STALE, Phase.FINISHED, Phase.LANDING):
            self._terminal(Phase.REBOOT,
                           f"{what}: stopped commanding; restart the daemon to fly again; {again}")
        elif self.phase in (Phase.LOST, Phase.TAKEOVER):
            # what stopped the commanding (the silence, the mode the vehicle came back in) was the
            # reboot: say so, keep the link's intervals up
            seen = ("the telemetry silence before was the reboot" if self.phase is Phase.LOST else
                    f"the {self._takeover_why} that stopped the commanding was the reboot, not the pilot")
            self.phase = Phase.REBOOT
            self.reason = f"{what}: {seen}; restart the daemon to fly again; {again}"
            self._event("warning", self.reason)
        else:
            self._event("warning", f"{what}: {again}")

    def _on_version(self, flight_sw_version: int) -> None:
        version = version_of(flight_sw_version)
        if version != self.firmware_version:
            self.firmware_version = version
            self._event("info", "vehicle firmware {}.{}.{}".format(*version))

    @property
    def setpoint_frame(self) -> Literal["body_ned", "local_ned"]:
        """The frame setpoints go out in: ``service.setpoint_frame``, except LOCAL_NED where
        BODY_NED is not known to be rotated by the yaw alone (PX4 v1.12.0 rotates it by the full
        attitude, :func:`~mavguide.link.vehicle_texts.body_ned_is_yaw_only`; PX4 before its
        AUTOPILOT_VERSION answered)."""
        want = self.cfg.setpoint_frame
        v = self.vehicle
        if want != "body_ned" or v is None or v.autopilot is Autopilot.ARDUPILOT:
            return want
        if self.firmware_version is not None and body_ned_is_yaw_only("px4", self.firmware_version):
            return want
        if not self._frame_warned and (self.firmware_version is not None or self.phase is Phase.GUIDING):
            self._frame_warned = True
            why = ("PX4 {}.{}.{} rotates BODY_NED velocity by the full attitude (a forward command on a "
                   "pitched vehicle descends; fixed by PR #17958)".format(*self.firmware_version)
                   if self.firmware_version is not None else "its firmware version is not known "
                   "(no AUTOPILOT_VERSION); PX4 1.12.0 rotates BODY_NED by the full attitude")
            self._event("warning", f"service.setpoint_frame = 'body_ned', but {why}: sending LOCAL_NED")
        return "local_ned"

    def _on_ack(self, msg: Any, now_s: float) -> None:
        if int(getattr(msg, "target_component", 0)) not in (0, COMPANION_COMPONENT_ID):
            self.stats.other += 1  # the answer to someone else's command (e.g. the pilot's GCS)
            return
        self.stats.acks += 1
        before = self.retry.unmatched_acks
        accepted = self.retry.on_ack(int(msg.command), int(msg.result), now_s)
        self.stats.unmatched_acks += self.retry.unmatched_acks - before
        for key, req in accepted:
            if key.startswith("interval:"):
                self.streams.acknowledged(int(req.params[0]), now_s)

    # ------------------------------------------------------------------ state

    @property
    def has_state(self) -> bool:
        """Both LOCAL_POSITION_NED and ATTITUDE have been accepted at least once."""
        return self.samples.has_state

    @property
    def position_boot_ms(self) -> int:
        """``time_boot_ms`` of the last accepted LOCAL_POSITION_NED (−1 before any)."""
        return self.samples.position.boot_ms

    @property
    def position_t_s(self) -> float:
        """The last accepted LOCAL_POSITION_NED's ``time_boot_ms`` on the loop clock (s): when it
        would have arrived over the fastest path seen (the vehicle-clock mapping; −inf before any)."""
        return self.samples.position.t_s

    @property
    def position_rx_s(self) -> float:
        """Receive time (s, loop clock) of the last accepted LOCAL_POSITION_NED."""
        return self.samples.position.rx_s

    @property
    def attitude_t_s(self) -> float:
        """The last accepted ATTITUDE's ``time_boot_ms`` on the loop clock (s; its stream's own
        vehicle-clock mapping; −inf before any)."""
        return self.samples.attitude.t_s

    @property
    def attitude_rx_s(self) -> float:
        """Receive time (s, loop clock) of the last accepted ATTITUDE."""
        return self.samples.attitude.rx_s

    @property
    def state_rx_s(self) -> float:
        """Receive time (s, loop clock) of the newer of the last accepted LOCAL_POSITION_NED and
        ATTITUDE: a new value means a new state sample (−inf before any)."""
        return self.samples.newest_rx_s

    def state_age_s(self, now_s: float) -> float:
        """Age of the older of the last accepted LOCAL_POSITION_NED and ATTITUDE (s)."""
        return self.samples.age_s(now_s)

    def state_fresh(self, now_s: float) -> bool:
        """Both telemetry streams younger than ``state_timeout_s``."""
        return self.state_age_s(now_s) <= self.cfg.state_timeout_s

    def state(self) -> NDArray[np.float64]:
        """Paper state x (8,) ENU/FLU from the latest accepted samples (check freshness first)."""
        x, y, z, vx, vy, vz = self.samples.position.values
        _roll, _pitch, yaw, yawspeed = self.samples.attitude.values
        cx, cy, cz = self.estimate.shift_ned
        st = state_from_mavlink_fields(x - cx, y - cy, z - cz, vx, vy, vz, yaw, yawspeed)  # floats
        ox, oy, oz = self.path_origin_m.tolist()
        st[0] -= ox
        st[1] -= oy
        st[2] -= oz
        return np.array(st, dtype=float)

    @property
    def trusted(self) -> bool:
        """The vehicle's estimate may be used: no unresolved position glitch, no bad-estimate flag."""
        return self.estimate.trusted

    def reference_time_s(self, now_s: float) -> float:
        """Reference time τ (s; NaN before the engage): the time since engage, or τ of
        ``reference_clock`` at it (progress timing)."""
        if self.engaged_at_s is None:
            return math.nan
        e = now_s - self.engaged_at_s
        return e if self.reference_clock is None else self.reference_clock(e)

    # ------------------------------------------------------------------ tick

    def tick(self, now_s: float) -> TickPlan:
        """Decide this tick: action, state and reference time for guidance, commands, events."""
        commands: list[CommandRequest] = []
        self._climb = None
        action = self._decide(now_s, commands)
        x = None
        t_ref = math.nan
        if action is Action.GUIDE:
            x = self.state()
            t_ref = self.reference_time_s(now_s)
        events = tuple(self._events)
        self._events.clear()
        return TickPlan(action, self.phase, x, t_ref, tuple(commands), events,
                        self._climb if action is Action.CLIMB else None)

    def _decide(self, now_s: float, commands: list[CommandRequest]) -> Action:
        self._now_s = now_s
        v = self.vehicle
        if v is not None and self._on_lost_pending and self.phase in (Phase.LOST, Phase.REFUSED):
            if v.guided:  # until the vehicle left GUIDED (to that mode, or the pilot's)
                self.retry.want("on_lost", on_lost_request(self.cfg.on_lost), now_s, commands)
            else:
                self._on_lost_pending = False
        if (v is not None and self.phase is Phase.FAILSAFE and not v.armed
                and not self._failsafe_disarm_logged):
            self._failsafe_disarm_logged = True  # e.g. the RTL or Land of its failsafe landed it
            self._event("warning", f"vehicle disarmed during its failsafe (now {v.mode}, landed state "
                                   f"{self.landed_state}): the failsafe landed it")
        if (v is not None and self.phase is Phase.FAILSAFE and v.guided and v.armed
                and not self._back_in_guided_logged):
            self._back_in_guided_logged = True
            self._event("warning", f"vehicle back in {v.mode} by itself (its failsafe cleared: setpoints "
                                   "reached it again, not ours); guidance does not resume: restart the "
                                   "daemon to fly again")
        if v is None or self.phase in (Phase.WAITING, Phase.STOPPED, Phase.REFUSED, Phase.FAILSAFE):
            return Action.NONE
        self.streams.check(now_s, self.samples.newest_rx_s, v.last_heartbeat_s)
        if self.phase in (Phase.TAKEOVER, Phase.LOST):
            # never again on our own; only an acknowledged stream that stopped while the vehicle's
            # heartbeat goes on is asked for again: a reboot may be what stopped the commanding
            # (ArduCopter sends nothing after one until asked), the answer's time_boot_ms shows it
            self.streams.request(self.wanted_streams(v), now_s, commands, dropped_only=True)
            return Action.NONE
        self.streams.request(self.wanted_streams(v), now_s, commands)
        if self.firmware_version is None and self.retry.tries("version") < VERSION_TRIES:
            self.retry.want("version", request_message_request(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                            now_s, commands)
        if self.phase is Phase.REBOOT:  # never again on our own; the link stays up
            return Action.NONE
        fresh = self.state_fresh(now_s) and self.trusted
        # pilot takeover: the mode left OFFBOARD/GUIDED or the vehicle disarmed while we own it
        if self._mode_owned and not (self.phase is Phase.LANDING and self._landed_mode(v)):
            if failsafe := self._vehicle_failsafe(v):
                return self._terminal(Phase.FAILSAFE, failsafe)
            self._armed_seen = self._armed_seen or v.armed
            if not v.guided or (self._armed_seen and not v.armed):
                why = f"mode {v.mode}" if not v.guided else "disarmed"
                self._takeover_why = f"mode {v.mode}" if not v.guided else "disarm"
                if not self.state_fresh(now_s):  # after a silence: a reboot comes back like this too
                    why += f"; no fresh telemetry for {self.state_age_s(now_s):.1f} s"
                return self._terminal(Phase.TAKEOVER,
                                      f"pilot takeover ({why}): stopped commanding; restart to fly again")
        if self.phase is Phase.LANDING:
            if self._landed_mode(v):
                return Action.NONE
            self.retry.want("land", set_mode_request(v.autopilot, "land"), now_s, commands)
            return Action.HOLD
        if self.phase in (Phase.GUIDING, Phase.STALE, Phase.FINISHED):
            return self._commanding(now_s, fresh)
        # standby / starting: no guidance yet
        self.engage_seq.state_fresh(now_s, fresh)
        if not fresh:
            if self._silent_after_stale(now_s):
                return Action.NONE
            return self._standby_stream_action(v)
        if self.engage == "pilot":
            if v.guided and v.armed:
                gate = self._stream_gate(now_s, "the pilot selected " + v.mode)
                if gate:
                    return self._terminal(Phase.REFUSED, gate)
                if gate is None and self.engage_seq.px4_needs_takeoff(v):
                    # PX4 on the ground in OFFBOARD: climb until airborne and following, then the path
                    return self._engage_step(self.engage_seq.takeoff_step(
                        self.state(), now_s, "pilot selected " + v.mode))
                if gate is None and self.engage_seq.airborne(v):
                    return self._start_guiding(now_s, "pilot selected " + v.mode)
            else:
                self._stream_gate(now_s, "")  # says once what an engage would lack
            return self._standby_stream_action(v)
        return self._auto_sequence(v, now_s, commands)

    def _stream_gate(self, now_s: float, engaging: str) -> str | None:
        """Whether the streams guidance needs are there (``engaging``: why it would start now,
        "" when nothing is engaging yet): None when every required wanted stream arrived
        within its window; "" while one is missing but its request has not had its chance
        (wait); else the refusal naming what is missing.  The landed state unknown is never
        taken for airborne."""
        required = [s for s in self.streams.missing(now_s) if s.required]
        if not required:
            self._gate_told = ""
            return None
        lacking = "; ".join(self.streams.describe(s, now_s) for s in required)
        if not all(self.streams.settled(s, now_s) for s in required):
            if engaging and self._gate_told != "wait":
                self._gate_told = "wait"
                self._event("info", f"engage waits for {', '.join(s.name for s in required)} "
                                    "(requested, not arrived yet)")
            return ""
        why = f"missing {lacking}; guidance needs it (the landed state unknown is not taken for airborne)"
        if not engaging:
            if self._gate_told != "missing":
                self._gate_told = "missing"
                self._event("warning", f"an engage would be refused now: {why}")
            return ""
        return f"refused to engage ({engaging}): {why}; restart the daemon once the vehicle sends it"

    def _vehicle_failsafe(self, v: Vehicle) -> str:
        """Why the vehicle is in a failsafe of its own while we command it ("" when it is not):
        HEARTBEAT system_status CRITICAL while armed, or a STATUSTEXT since the engage naming a
        failsafe (not its end)."""
        critical = v.armed and v.system_status == mavlink2.MAV_STATE_CRITICAL
        since = self.engaged_at_s if self.engaged_at_s is not None else math.inf
        said = [t.text for t in self.texts.since(since, mavlink2.MAV_SEVERITY_WARNING)
                if "failsafe" in t.text.lower() and "clear" not in t.text.lower()]
        if not (critical or said):
            return ""
        seen = [f"mode {v.mode}"] + (["HEARTBEAT system_status CRITICAL"] if critical else []) \
            + ([f"STATUSTEXT '{said[-1]}'"] if said else [])
        if v.autopilot is Autopilot.PX4:
            cause = ("if OFFBOARD was left: our setpoints did not reach it for COM_OF_LOSS_T, or another "
                     "failsafe triggered; PX4 would go back to OFFBOARD by itself if setpoints reached it "
                     "again, so none are sent")
        else:
            cause = "ArduCopter's own failsafe (radio, GCS, battery, EKF)"
        return (f"vehicle failsafe ({', '.join(seen)}): {cause}; stopped commanding for good, the vehicle "
                "flies its failsafe; restart the daemon to fly again")

    def _commanding(self, now_s: float, fresh: bool) -> Action:
        if not fresh:
            if self._silent_after_stale(now_s):
                return self._terminal(
                    Phase.LOST, f"no fresh state for {self.cfg.hold_s:g} s after the "
                                f"{self.cfg.state_timeout_s:g} s timeout (or an untrusted estimate): "
                                "stopped sending setpoints (the autopilot's failsafe takes over)")
            if self.phase is not Phase.FINISHED:
                if self.phase is not Phase.STALE and self.state_fresh(now_s):
                    self._event("warning", "the vehicle's estimate is not trusted: zero velocity")
                elif self.phase is not Phase.STALE:
                    self._event("warning", f"state older than {self.cfg.state_timeout_s:g} s "
                                           f"(age {self.state_age_s(now_s):.2f} s): zero velocity")
                self.phase = Phase.STALE
            return Action.HOLD
        if self.phase is Phase.STALE:
            self.phase = Phase.GUIDING
            self._event("warning", "fresh state again: guidance resumes")
        if self.phase is Phase.FINISHED:
            return Action.HOLD
        timed_out = (self.time_limit_s is not None and self.engaged_at_s is not None
                     and now_s - self.engaged_at_s >= self.time_limit_s)
        if self.reference_time_s(now_s) >= self.duration_s or timed_out:
            what = (f"time limit ({self.time_limit_s:g} s) before the path's end (reference time "
                    f"{self.reference_time_s(now_s):.1f} of {self.duration_s:g} s)" if timed_out
                    and self.reference_time_s(now_s) < self.duration_s
                    else f"end of trajectory ({self.duration_s:g} s)")
            if self.cfg.on_finish == "land":
                self.phase = Phase.LANDING
                self._event("info", f"{what}: landing")
                return Action.HOLD
            self.phase = Phase.FINISHED
            self._event("info", f"{what}: holding (zero velocity)")
            return Action.HOLD
        return Action.GUIDE

    def _silent_after_stale(self, now_s: float) -> bool:
        stale_since = self.samples.oldest_t_s + self.cfg.state_timeout_s
        if not self.state_fresh(now_s):
            stale_since = min(stale_since, self.estimate.untrusted_since_s)
        else:
            stale_since = self.estimate.untrusted_since_s
        return now_s - stale_since >= self.cfg.hold_s

    def _standby_stream_action(self, v: Vehicle) -> Action:
        # PX4 needs the setpoint stream before OFFBOARD can be selected; ArduCopter does not, and
        # a velocity target would cut short a GUIDED takeoff started by a ground station.
        return Action.HOLD if v.autopilot is Autopilot.PX4 else Action.NONE

    def _auto_sequence(self, v: Vehicle, now_s: float, commands: list[CommandRequest]) -> Action:
        x = self.state()
        if self.phase is Phase.STANDBY and self.plan_pending:
            return self._standby_stream_action(v)  # nothing to fly yet: wait (the plan is coming)
        if self.phase is Phase.STANDBY and self.auto_wait:  # e.g. the solvers are still being built
            if self._auto_wait_told != self.auto_wait:
                self._auto_wait_told = self.auto_wait
                self._event("info", f"engage auto: waiting until {self.auto_wait}")
            return self._standby_stream_action(v)
        if self.phase is Phase.STANDBY:
            gate = self._stream_gate(now_s, "engage auto")  # before arming: nothing moved yet
            if gate:
                return self._terminal(Phase.REFUSED, gate)
            if gate is not None:
                return self._standby_stream_action(v)
            if v.autopilot is Autopilot.PX4 and (refusal := self.engage_seq.refusal(x)):  # before arming
                return self._terminal(Phase.REFUSED, refusal)
            self.phase = Phase.STARTING
            self._event("info", "engage auto: starting (arm, mode" +
                        (", takeoff" if v.autopilot is Autopilot.ARDUPILOT else "") + ")")
        step = self.engage_seq.auto_step(v, x, now_s, self._mode_owned, self.retry, commands)
        return self._engage_step(step)

    def _engage_step(self, step: EngageStep) -> Action:
        self._mode_owned = self._mode_owned or step.owns_mode
        if step.refuse:
            return self._terminal(Phase.REFUSED, step.refuse)
        if step.engage:
            return self._start_guiding(self._now_s, step.engage)
        if step.climb is not None:
            if self.phase is Phase.STANDBY:  # pilot engage: the takeoff is ours now
                self.phase = Phase.STARTING
            self._climb = step.climb
            return Action.CLIMB
        return Action.HOLD if step.hold else Action.NONE

    def _start_guiding(self, now_s: float, why: str) -> Action:
        if self.plan_pending:
            return self._terminal(Phase.REFUSED, f"refused to engage: {self.plan_pending}")
        if refusal := self.engage_seq.refusal(self.state()):
            return self._terminal(Phase.REFUSED, refusal)
        self.phase = Phase.GUIDING
        self._mode_owned = True
        self._armed_seen = True
        self.engaged_at_s = now_s
        if self.origin == "engage":  # the path frame: the engage point is at engage_point_m
            x = self.state()
            self.path_origin_m = self.path_origin_m + x[0:3] - np.asarray(self.engage_point_m, float)
        o = self.path_origin_m
        for stream in self.streams.missing(now_s):  # not required: say what flies without it
            self._event("warning", f"engaging without {self.streams.describe(stream, now_s)}")
        self._event("info", f"guidance engaged ({why}); reference t = 0, path frame origin "
                            f"({o[0]:.2f}, {o[1]:.2f}, {o[2]:.2f}) m ENU in the estimator's frame")
        return Action.GUIDE

    def _terminal(self, phase: Phase, reason: str) -> Action:
        v = self.vehicle
        if (phase in (Phase.LOST, Phase.REFUSED) and v is not None and v.autopilot is Autopilot.ARDUPILOT
                and v.guided and self.cfg.on_lost != "none"):
            # ArduCopter has no setpoint-loss failsafe: after GUID_TIMEOUT it hovers in GUIDED forever
            self._on_lost_pending = True
            reason += f"; requesting {self.cfg.on_lost.upper()} (service.on_lost)"
        self.phase = phase
        self.reason = reason
        self._mode_owned = False
        self._event("warning", reason)
        return Action.NONE

    def _landed_mode(self, v: Vehicle) -> bool:
        return is_land_mode(v.autopilot, v.custom_mode)

    def wanted_streams(self, v: Vehicle) -> tuple[WantedStream, ...]:
        """Every stream the daemon requests from ``v``
        (:func:`~mavguide.link.stream_watch.wanted_streams`), at rates that fit
        ``service.link_baud`` (:func:`~mavguide.link.bandwidth.fit_streams`; said once)."""
        key = (v.autopilot, self.cfg.telemetry_rate_hz, self.cfg.link_baud)
        if self._fit is None or self._fit[0] != key:
            fit = fit_streams(wanted_streams(v.autopilot, self.cfg.telemetry_rate_hz), self.cfg.link_baud,
                              v.autopilot, self.cfg.state_timeout_s)
            if fit.warning:
                self._event("warning", fit.warning)
            self._fit = (key, fit.streams)
            # a stream PX4 keeps slower than an accepted request is its rate multiplier's doing (it
            # has no ground-station override of rates); on ArduPilot only a known slow link says so
            # (a ground station's REQUEST_DATA_STREAM overrides, and asking again does help there)
            self.streams.vehicle_limits = v.autopilot is Autopilot.PX4 or self.cfg.link_baud is not None
        return self._fit[1]

    def may_command(self) -> bool:
        """Whether a command computed this tick may still be sent (checked after the solve):
        False once a message received meanwhile shows the pilot took over (mode, disarm), the
        vehicle rebooted (phase ``reboot``) or went into a failsafe of its own (HEARTBEAT CRITICAL,
        a failsafe STATUSTEXT): the next tick ends the commanding, this one sends nothing."""
        v = self.vehicle
        if v is None or self.phase not in (Phase.GUIDING, Phase.STALE):
            return False
        return v.guided and v.armed and not self._vehicle_failsafe(v)

    # ------------------------------------------------------------------ shutdown

    def stop(self, reason: str = "shutdown") -> bool:
        """Enter ``stopped``; returns True when a final zero-velocity setpoint should be sent.

        :attr:`reason` keeps an earlier failsafe cause (lost, takeover); ``reason`` is used only
        when there was none.

        Only while we own OFFBOARD/GUIDED (the vehicle flies our setpoints): never after a
        takeover or once the landing mode took over, never in another mode.
        """
        v = self.vehicle
        send = (v is not None and v.guided and self.phase in (
            Phase.STARTING, Phase.GUIDING, Phase.STALE, Phase.FINISHED, Phase.LANDING))
        self.stop_commands = ()
        if send and v is not None and v.autopilot is Autopilot.ARDUPILOT and self.cfg.on_lost != "none":
            self.stop_commands = (on_lost_request(self.cfg.on_lost),)  # no hovering in GUIDED forever
        self.phase = Phase.STOPPED
        if not self.reason:  # keep the first cause (e.g. "no fresh state ...", a takeover)
            self.reason = reason
        return send

    def _event(self, level: str, text: str) -> None:
        self._events.append((level, text))
