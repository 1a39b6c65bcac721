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
  vehicle's system id and component 1. Non-finite fields and ``time_boot_ms`` going backwards
  or repeating (a duplicate or replayed frame never refreshes freshness) are ignored and counted
  in :attr:`Companion.stats`; nothing is ever computed from them.
- Modes: PX4 keeps its main mode in byte 2 of HEARTBEAT.custom_mode and the sub mode in byte 3
  (``union px4_custom_mode`` in PX4's ``src/modules/commander/px4_custom_mode.h``), OFFBOARD
  is main mode 6; ArduCopter's custom_mode is its mode number (``ArduCopter/mode.h``,
  ``enum class Number``), GUIDED is 4.  The table is :mod:`mavguide.link.modes`, shared with
  the simulator.
- Failsafes: state older than ``state_timeout_s`` is never used: zero velocity, and after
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
  telemetry intervals are requested again.
- Telemetry rates: a stream whose accepted rate over 1 s falls below ``rate_watch_fraction`` of
  ``telemetry_rate_hz`` after its interval was acknowledged gets SET_MESSAGE_INTERVAL again.

Phases: ``waiting`` (no vehicle) -> ``standby`` (streaming hold setpoints on PX4) -> [``starting``
(``--engage auto``: arm / GUIDED / takeoff / OFFBOARD)] -> ``guiding`` <-> ``stale`` ->
``finished`` | ``landing`` | ``takeover`` | ``lost`` | ``reboot`` | ``refused`` | ``stopped``.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mavguide.config import ServiceConfig
from mavguide.link.codec import all_finite, mavlink2
from mavguide.link.frames import state_from_mavlink
from mavguide.link.messages import (
    AUTOPILOT_COMPONENT_ID,
    COMPANION_COMPONENT_ID,
    Autopilot,
    CommandRequest,
    arm_request,
    decode_mode,
    is_guided_mode,
    is_land_mode,
    message_interval_request,
    on_lost_request,
    set_mode_request,
    takeoff_request,
)

__all__ = ["Action", "Companion", "CompanionStats", "Phase", "TickPlan", "Vehicle"]

#: COMMAND_ACK results that mean "the vehicle took it".
_ACK_OK = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_IN_PROGRESS)
#: Window of the telemetry-rate watch (s).
RATE_WINDOW_S = 1.0
#: Consecutive, increasing samples with time_boot_ms jumped back that (with a heartbeat since
#: the first of them) mean a reboot, not a replayed or reordered frame.
REBOOT_SAMPLES = 3

_LPN_FIELDS = ("x", "y", "z", "vx", "vy", "vz")
#: Estimator health and reset messages: PX4 ODOMETRY (reset_counter) and ESTIMATOR_STATUS,
#: ArduPilot EKF_STATUS_REPORT.
_ESTIMATOR_MESSAGES = ("ODOMETRY", "ESTIMATOR_STATUS", "EKF_STATUS_REPORT")
#: Flags an estimate needs for velocity guidance: attitude, horizontal and vertical velocity,
#: relative horizontal position (the same bits in ESTIMATOR_STATUS_FLAGS and EKF_STATUS_FLAGS).
_ESTIMATE_NEEDED = (mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ
                    | mavlink2.ESTIMATOR_VELOCITY_VERT | mavlink2.ESTIMATOR_POS_HORIZ_REL)
#: Flags that make an estimate unusable: constant-position mode; PX4 GPS glitch (1024, which is
#: EKF_UNINITIALIZED in ArduPilot's enum: unusable too); ArduPilot GPS glitching.
_ESTIMATE_BAD = {"ESTIMATOR_STATUS": mavlink2.ESTIMATOR_CONST_POS_MODE | mavlink2.ESTIMATOR_GPS_GLITCH,
                 "EKF_STATUS_REPORT": mavlink2.EKF_CONST_POS_MODE | mavlink2.EKF_UNINITIALIZED
                 | mavlink2.EKF_GPS_GLITCHING}
#: A reset flag (ODOMETRY.reset_counter changing) and a position jump belong together when they
#: arrive within this time of each other (s).
RESET_MATCH_S = 0.5
#: PX4: ODOMETRY requested at this rate (Hz) for its reset_counter (230-byte frames).
ODOMETRY_RATE_HZ = 10.0
_ATT_FIELDS = ("roll", "pitch", "yaw", "yawspeed")
#: Largest |value| a real vehicle can report, per used field: beyond it a finite value is corrupt
#: (a bad frame whose CRC happened to match, a broken bridge, a spoof) and is never used.
#: Position: 100 km from the estimator's origin; velocity: 100 m/s (no multicopter); angles: 2π
#: (ATTITUDE gives roll, yaw in [−π, π] and pitch in [−π/2, π/2]; 2π also admits a yaw in
#: [0, 2π)); yaw rate: 35 rad/s, the ±2000 °/s full scale PX4 and ArduPilot configure their gyros
#: to (e.g. PX4 ``ICM42688P`` driver ``GYRO_RANGE`` 2000 dps), so no gyro reports more.
PLAUSIBLE_ABS = {"x": 1e5, "y": 1e5, "z": 1e5, "vx": 100.0, "vy": 100.0, "vz": 100.0,
                 "roll": 2 * math.pi, "pitch": 2 * math.pi, "yaw": 2 * math.pi, "yawspeed": 35.0}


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
    REBOOT = "reboot"
    REFUSED = "refused"
    STOPPED = "stopped"


class Action(enum.StrEnum):
    """What the service sends this tick: nothing, a zero-velocity setpoint, or a guidance command."""

    NONE = "none"
    HOLD = "hold"
    GUIDE = "guide"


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


@dataclass(slots=True)
class CompanionStats:
    """Counters of accepted and ignored input (all ignored input is counted, never used)."""

    heartbeats: int = 0
    local_position: int = 0
    attitude: int = 0
    acks: int = 0
    foreign: int = 0          # wrong system id or component
    nonfinite: int = 0        # NaN/inf in a used field
    implausible: int = 0      # a finite used field beyond what a vehicle can report (PLAUSIBLE_ABS)
    time_backwards: int = 0   # time_boot_ms older than the last accepted sample
    duplicate: int = 0        # time_boot_ms equal to the last accepted sample (duplicate / replay)
    reboots: int = 0          # vehicle reboots detected (time_boot_ms restarted)
    estimator_resets: int = 0  # flagged resets: path re-anchored
    glitches: int = 0         # position jumps without a reset flag: held
    bad_estimate: int = 0     # estimator status messages flagging a bad estimate
    rate_reasserts: int = 0   # SET_MESSAGE_INTERVAL sent again because a stream's rate dropped
    other: int = 0            # messages of types the companion does not use
    yaw_rate_clipped: int = 0  # setpoints whose |yaw rate| was clipped below π rad/s (counted by the loop)

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (summary.json)."""
        return {k: int(getattr(self, k)) for k in self.__slots__}  # type: ignore[attr-defined]


@dataclass(frozen=True, slots=True)
class TickPlan:
    """What one control tick does.

    ``x`` is the measured state (8,) ENU/FLU (only for ``Action.GUIDE``), ``t_ref_s`` the
    reference time (s since engage), ``commands`` COMMAND_LONGs due now, ``events`` (level, text)
    to log once each.
    """

    action: Action
    phase: Phase
    x: NDArray[np.float64] | None = None
    t_ref_s: float = math.nan
    commands: tuple[CommandRequest, ...] = ()
    events: tuple[tuple[str, str], ...] = ()


@dataclass(slots=True)
class _Sample:
    """The last accepted sample of one telemetry stream, its arrival times (rate watch) and the
    run of samples whose time_boot_ms jumped back (reboot detection)."""

    name: str = ""
    message_id: int = 0
    rx_s: float = -math.inf
    boot_ms: int = -1
    values: tuple[float, ...] = ()
    rx_times: collections.deque[float] = field(default_factory=collections.deque)
    jump_boot_ms: list[int] = field(default_factory=list)
    jump_heartbeats: int = 0  # stats.heartbeats when the run of back-jumped samples began


@dataclass(slots=True)
class _Slot:
    """Retry bookkeeping of one wanted command."""

    req: CommandRequest
    next_s: float
    tries: int = 0
    result: int | None = None


@dataclass(slots=True)
class _Retry:
    """Retry policy: resend every ``retry_s`` until done; ``accepted_grace_s`` after an ACK."""

    retry_s: float = 1.0
    accepted_grace_s: float = 3.0
    slots: dict[str, _Slot] = field(default_factory=dict)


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
    ) -> None:
        self.cfg = service
        self.start_m = start_m
        self.max_start_distance_m = float(max_start_distance_m)
        self.duration_s = float(duration_s)
        self.origin = origin
        self.engage = engage
        self.wanted_system_id = system_id
        self.prestream_s = prestream_s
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
        self._lpn = _Sample("LOCAL_POSITION_NED", mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        self._att = _Sample("ATTITUDE", mavlink2.MAVLINK_MSG_ID_ATTITUDE)
        self._reset_shift_ned: tuple[float, ...] = (0.0, 0.0, 0.0)  # sum of flagged reset jumps (m)
        self._odom_resets: int | None = None
        self._reset_flag_s = -math.inf
        self._lpn_prev: tuple[float, ...] = ()
        self._lpn_prev_ms = -1
        # unresolved glitch: (sample before, its time_boot_ms, jump NED (m), when)
        self._glitch: tuple[tuple[float, ...], int, tuple[float, ...], float] | None = None
        self._estimate_flagged = False
        self._untrusted_since_s = math.inf
        self.landed_state: int | None = None  # MAV_LANDED_STATE of the last EXTENDED_SYS_STATE
        self._landed_logged = False
        self._landed_unknown_logged = False
        self._on_lost_pending = False  # ArduCopter: request service.on_lost after giving up
        self._interval_acked_s: dict[int, float] = {}  # message id -> when its interval was acknowledged
        self._rate_asserted_s: dict[int, float] = {}
        self._rate_quiet_until_s = -math.inf  # no rate judgement until a window after a silent link
        self._events: list[tuple[str, str]] = []
        #: COMMAND_LONGs to send with the final setpoint at :meth:`stop` (ArduCopter: on_lost)
        self.stop_commands: tuple[CommandRequest, ...] = ()
        self._retry = _Retry()
        self._stream_since_s: float | None = None
        self._ground_z_m: float | None = None
        self._mode_owned = False  # in OFFBOARD/GUIDED on our behalf: leaving it is a takeover
        self._armed_seen = False  # armed while owned: a disarm is a takeover
        self._intervals_done: set[int] = set()
        self._stale_logged = False

    # ------------------------------------------------------------------ input

    def handle(self, msg: Any, now_s: float) -> None:
        """Take one decoded message received at monotonic time ``now_s`` (s)."""
        mtype = msg.get_type()
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, src_sys, src_comp, now_s)
            return
        if mtype not in ("LOCAL_POSITION_NED", "ATTITUDE", "COMMAND_ACK", "EXTENDED_SYS_STATE",
                         *_ESTIMATOR_MESSAGES):
            self.stats.other += 1
            return
        v = self.vehicle
        if v is None or src_sys != v.system_id or src_comp != AUTOPILOT_COMPONENT_ID:
            self.stats.foreign += 1
            return
        if mtype == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif mtype in _ESTIMATOR_MESSAGES:
            self._on_estimator(msg, mtype, now_s)
        elif mtype == "LOCAL_POSITION_NED":
            if self._on_sample(self._lpn, msg, _LPN_FIELDS, now_s):
                self._check_jump(now_s)
        elif mtype == "ATTITUDE":
            self._on_sample(self._att, msg, _ATT_FIELDS, now_s)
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

    def _on_sample(self, sample: _Sample, msg: Any, fields: Sequence[str], now_s: float) -> bool:
        """Accept a telemetry sample; False when it was ignored (and counted)."""
        if not all_finite(msg, fields):
            self.stats.nonfinite += 1
            return False
        wild = [f for f in fields if abs(float(getattr(msg, f))) > PLAUSIBLE_ABS[f]]
        if wild:
            self.stats.implausible += 1
            if self.stats.implausible == 1:  # once: the counter in summary.json has the rest
                f = wild[0]
                self._event("warning", f"{sample.name} with {f} = {float(getattr(msg, f)):.3g} "
                                       f"(|{f}| > {PLAUSIBLE_ABS[f]:g}) ignored: a real vehicle cannot "
                                       "report that (counted in companion.implausible)")
            return False
        boot_ms = int(msg.time_boot_ms)
        if boot_ms < sample.boot_ms:
            self.stats.time_backwards += 1
            self._reboot_evidence(sample, boot_ms, now_s)
            return False
        sample.jump_boot_ms.clear()
        if boot_ms == sample.boot_ms:  # a duplicate or a replay: never refreshes freshness
            self.stats.duplicate += 1
            return False
        sample.rx_s, sample.boot_ms = now_s, boot_ms
        sample.values = tuple(float(getattr(msg, f)) for f in fields)
        sample.rx_times.append(now_s)
        while sample.rx_times and sample.rx_times[0] < now_s - RATE_WINDOW_S:
            sample.rx_times.popleft()
        if sample is self._lpn:
            self.stats.local_position += 1
        else:
            self.stats.attitude += 1
        return True

    def _reboot_evidence(self, sample: _Sample, boot_ms: int, now_s: float) -> None:
        """A sample older than the last accepted one: a reboot when ``REBOOT_SAMPLES`` such
        samples in a row jumped back more than ``service.reboot_backjump_s``, increase among
        themselves (a new time base), and a HEARTBEAT arrived since the first of them."""
        if sample.boot_ms - boot_ms < self.cfg.reboot_backjump_s * 1000.0:
            sample.jump_boot_ms.clear()  # a reordered or replayed frame, not a restart of the clock
            return
        run = sample.jump_boot_ms
        if run and boot_ms <= run[-1]:
            run.clear()
        if not run:
            sample.jump_heartbeats = self.stats.heartbeats
        run.append(boot_ms)
        if len(run) >= REBOOT_SAMPLES and self.stats.heartbeats > sample.jump_heartbeats:
            self._on_reboot(sample, boot_ms, now_s)

    def _on_reboot(self, sample: _Sample, boot_ms: int, now_s: float) -> None:
        old_ms = sample.boot_ms
        self.stats.reboots += 1
        # a new time base: forget both streams (the next samples are accepted afresh) and the
        # acknowledged intervals (a reboot resets the stream rates: request them again)
        self._lpn = _Sample(self._lpn.name, self._lpn.message_id)
        self._att = _Sample(self._att.name, self._att.message_id)
        self._intervals_done.clear()
        self._interval_acked_s.clear()
        self._lpn_prev, self._lpn_prev_ms, self._glitch = (), -1, None  # a new estimate
        self._settle_trust()
        for key in [k for k in self._retry.slots if k.startswith("interval:")]:
            del self._retry.slots[key]
        what = (f"vehicle rebooted ({sample.name} time_boot_ms {old_ms} -> {boot_ms} with a new "
                "heartbeat): telemetry intervals requested again")
        if self.phase in (Phase.STARTING, Phase.GUIDING, Phase.STALE, Phase.FINISHED, Phase.LANDING):
            self._terminal(Phase.REBOOT, what + "; stopped commanding; restart the daemon to fly again")
        elif self.phase in (Phase.LOST, Phase.TAKEOVER):
            # the silence or the mode change was the reboot: say so, keep the link's intervals up
            self.phase = Phase.REBOOT
            self.reason = f"{what} (seen first as: {self.reason})"
            self._event("warning", self.reason)
        else:
            self._event("warning", what)

    def _watch_rates(self, now_s: float) -> None:
        """Re-assert SET_MESSAGE_INTERVAL for an acknowledged stream whose accepted rate over the
        last ``RATE_WINDOW_S`` fell below ``service.rate_watch_fraction`` of the requested rate
        (ArduPilot re-applies its SR* stream rates when a ground station sends
        REQUEST_DATA_STREAM; a reboot resets them).  At most once per 2 windows per stream.
        A silent link (no sample of either stream for half a window and no heartbeat since) is a
        blackout, not a slow stream: no re-assert during it, nor in the first window after it."""
        want = self.cfg.telemetry_rate_hz * self.cfg.rate_watch_fraction
        newest = max(self._lpn.rx_s, self._att.rx_s)
        heard = self.vehicle.last_heartbeat_s if self.vehicle is not None else -math.inf
        if now_s - newest > RATE_WINDOW_S / 2 and heard - newest < RATE_WINDOW_S / 2:
            # neither stream for half a window and no heartbeat since they stopped: the link is
            # silent (a blackout, a cable), not a stream that was slowed down; re-asserting an
            # interval would not help, and the window after the link returns is not a rate either
            self._rate_quiet_until_s = now_s + RATE_WINDOW_S
            return
        if now_s < self._rate_quiet_until_s:
            return
        for sample in (self._lpn, self._att):
            mid = sample.message_id
            acked = self._interval_acked_s.get(mid)
            if acked is None or now_s - acked < RATE_WINDOW_S:
                continue
            if now_s - self._rate_asserted_s.get(mid, -math.inf) < 2 * RATE_WINDOW_S:
                continue
            while sample.rx_times and sample.rx_times[0] < now_s - RATE_WINDOW_S:
                sample.rx_times.popleft()
            rate = len(sample.rx_times) / RATE_WINDOW_S
            if rate >= want:
                continue
            self.stats.rate_reasserts += 1
            self._rate_asserted_s[mid] = now_s
            self._intervals_done.discard(mid)
            self._interval_acked_s.pop(mid, None)
            self._retry.slots.pop(f"interval:{mid}", None)
            self._event("warning", f"{sample.name} at {rate:.0f} Hz (< {want:g} Hz): "
                                   f"SET_MESSAGE_INTERVAL {self.cfg.telemetry_rate_hz:g} Hz again")

    def _on_ack(self, msg: Any, now_s: float) -> None:
        if int(getattr(msg, "target_component", 0)) not in (0, COMPANION_COMPONENT_ID):
            self.stats.other += 1  # the answer to someone else's command (e.g. the pilot's GCS)
            return
        self.stats.acks += 1
        for key, slot in self._retry.slots.items():
            if slot.req.command != msg.command or slot.tries == 0:
                continue
            result = int(msg.result)
            if result != slot.result:
                ok = result in _ACK_OK
                self._event("info" if ok else "warning",
                            f"{slot.req.label}: {'accepted' if ok else f'refused (MAV_RESULT {result})'}")
            slot.result = result
            if result in _ACK_OK:
                slot.next_s = max(slot.next_s, now_s + self._retry.accepted_grace_s)
            if key.startswith("interval:") and result in _ACK_OK:
                mid = int(slot.req.params[0])
                if mid not in self._intervals_done:
                    self._interval_acked_s[mid] = now_s
                self._intervals_done.add(mid)

    # ------------------------------------------------------------------ state

    @property
    def has_state(self) -> bool:
        """Both LOCAL_POSITION_NED and ATTITUDE have been accepted at least once."""
        return bool(self._lpn.values) and bool(self._att.values)

    @property
    def position_boot_ms(self) -> int:
        """``time_boot_ms`` of the last accepted LOCAL_POSITION_NED (−1 before any)."""
        return self._lpn.boot_ms

    @property
    def position_rx_s(self) -> float:
        """Receive time (s, loop clock) of the last accepted LOCAL_POSITION_NED."""
        return self._lpn.rx_s

    @property
    def state_rx_s(self) -> float:
        """Receive time (s, loop clock) of the newer of the last accepted LOCAL_POSITION_NED and
        ATTITUDE: a new value means a new state sample (−inf before any)."""
        return max(self._lpn.rx_s, self._att.rx_s)

    def state_age_s(self, now_s: float) -> float:
        """Age of the older of the last accepted LOCAL_POSITION_NED and ATTITUDE (s)."""
        return now_s - min(self._lpn.rx_s, self._att.rx_s)

    def state_fresh(self, now_s: float) -> bool:
        """Both telemetry streams younger than ``state_timeout_s``."""
        return self.state_age_s(now_s) <= self.cfg.state_timeout_s

    def state(self) -> NDArray[np.float64]:
        """Paper state x (8,) ENU/FLU from the latest accepted samples (check freshness first)."""
        x, y, z, vx, vy, vz = self._lpn.values
        _roll, _pitch, yaw, yawspeed = self._att.values
        cx, cy, cz = self._reset_shift_ned
        st = state_from_mavlink((x - cx, y - cy, z - cz), (vx, vy, vz), yaw, yawspeed)
        st[0:3] -= self.path_origin_m
        return st

    @property
    def trusted(self) -> bool:
        """The estimate may be used: no unresolved position glitch, no bad-estimate flag."""
        return self._glitch is None and not self._estimate_flagged

    def _on_estimator(self, msg: Any, mtype: str, now_s: float) -> None:
        if mtype == "ODOMETRY":
            counter = int(getattr(msg, "reset_counter", 0))
            if self._odom_resets is not None and counter != self._odom_resets:
                self._reset_flag_s = now_s
                if self._glitch is not None and now_s - self._glitch[3] <= RESET_MATCH_S:
                    jump = self._glitch[2]
                    self._glitch = None
                    self._re_anchor(jump, "the jump came first")
            self._odom_resets = counter
            return
        flags = int(msg.flags)
        bad = (flags & _ESTIMATE_NEEDED) != _ESTIMATE_NEEDED or bool(flags & _ESTIMATE_BAD[mtype])
        if bad and not self._estimate_flagged:
            self.stats.bad_estimate += 1
            self._untrusted_since_s = min(self._untrusted_since_s, now_s)
            self._event("warning", f"{mtype} flags 0x{flags:x}: estimate not usable for guidance: "
                                   "zero velocity")
        elif not bad and self._estimate_flagged:
            self._event("warning", f"{mtype} flags 0x{flags:x}: estimate usable again")
        self._estimate_flagged = bad
        self._settle_trust()

    def _check_jump(self, now_s: float) -> None:
        """A new LOCAL_POSITION_NED: compare it with the previous sample's prediction."""
        cur = self._lpn.values
        prev, prev_ms = self._lpn_prev, self._lpn_prev_ms
        self._lpn_prev, self._lpn_prev_ms = cur, self._lpn.boot_ms
        if not prev:
            return
        if self._glitch is not None:  # back near where the estimate was before the glitch?
            ref, ref_ms = self._glitch[0], self._glitch[1]
            dt = (self._lpn.boot_ms - ref_ms) / 1000.0
            pred = [ref[i] + ref[3 + i] * dt for i in range(3)]
            if math.dist(cur[0:3], pred) <= self.cfg.position_jump_m:
                self._glitch = None
                self._event("warning", "position estimate back after the glitch: trusted again")
                self._settle_trust()
            return
        dt = (self._lpn.boot_ms - prev_ms) / 1000.0
        if dt > self.cfg.state_timeout_s:  # after a gap the vehicle's motion is not predictable
            return
        pred = [prev[i] + prev[3 + i] * dt for i in range(3)]
        jump = tuple(cur[i] - pred[i] for i in range(3))
        if math.hypot(*jump) <= self.cfg.position_jump_m:
            return
        if now_s - self._reset_flag_s <= RESET_MATCH_S:
            self._re_anchor(jump, "flagged by ODOMETRY.reset_counter")
            return
        self.stats.glitches += 1
        self._glitch = (prev, prev_ms, jump, now_s)
        self._untrusted_since_s = min(self._untrusted_since_s, now_s)
        self._event("warning", f"position estimate jumped {math.hypot(*jump):.2f} m without a reset flag "
                               "(glitch): not used, zero velocity")

    def _re_anchor(self, jump_ned: tuple[float, ...], how: str) -> None:
        """A flagged estimator reset moved the estimate by ``jump_ned`` (m, NED): measure from
        now on in the frame before the reset, so the path and the obstacles (given in that
        frame) stay where they were relative to the vehicle, which did not move."""
        self.stats.estimator_resets += 1
        self._reset_shift_ned = tuple(self._reset_shift_ned[i] + jump_ned[i] for i in range(3))
        n, e, d = jump_ned
        self._event("warning", f"estimator reset ({how}): position jumped {math.hypot(*jump_ned):.2f} m "
                               f"(N {n:+.2f}, E {e:+.2f}, D {d:+.2f}); path and obstacles re-anchored")
        self._settle_trust()

    def _settle_trust(self) -> None:
        if self.trusted:
            self._untrusted_since_s = math.inf

    def reference_time_s(self, now_s: float) -> float:
        """Reference time t (s since engage; NaN before)."""
        return math.nan if self.engaged_at_s is None else now_s - self.engaged_at_s

    # ------------------------------------------------------------------ tick

    def tick(self, now_s: float) -> TickPlan:
        """Decide this tick: action, state and reference time for guidance, commands, events."""
        commands: list[CommandRequest] = []
        action = self._decide(now_s, commands)
        x = None
        t_ref = math.nan
        if action is Action.GUIDE:
            x = self.state()
            t_ref = self.reference_time_s(now_s)
        events = tuple(self._events)
        self._events.clear()
        return TickPlan(action, self.phase, x, t_ref, tuple(commands), events)

    def _decide(self, now_s: float, commands: list[CommandRequest]) -> Action:
        v = self.vehicle
        if v is not None and self._on_lost_pending and self.phase in (Phase.LOST, Phase.REFUSED):
            if v.guided:  # until the vehicle left GUIDED (to that mode, or the pilot's)
                self._want("on_lost", on_lost_request(self.cfg.on_lost), now_s, commands)
            else:
                self._on_lost_pending = False
        if v is None or self.phase in (Phase.WAITING, Phase.STOPPED, Phase.TAKEOVER, Phase.LOST,
                                       Phase.REFUSED):
            return Action.NONE
        self._watch_rates(now_s)
        self._request_telemetry(now_s, commands)
        if self.phase is Phase.REBOOT:  # never again on our own; the link stays up
            return Action.NONE
        fresh = self.state_fresh(now_s) and self.trusted
        # pilot takeover: the mode left OFFBOARD/GUIDED or the vehicle disarmed while we own it
        if self._mode_owned and not (self.phase is Phase.LANDING and self._landed_mode(v)):
            self._armed_seen = self._armed_seen or v.armed
            if not v.guided or (self._armed_seen and not v.armed):
                why = f"mode {v.mode}" if not v.guided else "disarmed"
                return self._terminal(Phase.TAKEOVER,
                                      f"pilot takeover ({why}): stopped commanding; restart to fly again")
        if self.phase is Phase.LANDING:
            if self._landed_mode(v):
                return Action.NONE
            self._want("land", set_mode_request(v.autopilot, "land"), now_s, commands)
            return Action.HOLD
        if self.phase in (Phase.GUIDING, Phase.STALE, Phase.FINISHED):
            return self._commanding(now_s, fresh)
        # standby / starting: no guidance yet
        if not fresh:
            self._stream_since_s = None
            if self._silent_after_stale(now_s):
                return Action.NONE
            return self._standby_stream_action(v)
        if self._stream_since_s is None:
            self._stream_since_s = now_s
        if self.engage == "pilot":
            if v.guided and v.armed and self._airborne(v):
                return self._start_guiding(now_s, "pilot selected " + v.mode)
            return self._standby_stream_action(v)
        return self._auto_sequence(v, now_s, commands)

    def _commanding(self, now_s: float, fresh: bool) -> Action:
        if not fresh:
            if self._silent_after_stale(now_s):
                return self._terminal(
                    Phase.LOST, f"no fresh state for {self.cfg.hold_s:g} s after the "
                                f"{self.cfg.state_timeout_s:g} s timeout (or an untrusted estimate): "
                                "stopped sending setpoints (the autopilot's failsafe takes over)")
            if self.phase is not Phase.FINISHED:
                if self.phase is not Phase.STALE and self.state_fresh(now_s):
                    self._event("warning", "estimate not trusted: zero velocity")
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
        if self.reference_time_s(now_s) >= self.duration_s:
            if self.cfg.on_finish == "land":
                self.phase = Phase.LANDING
                self._event("info", f"end of trajectory ({self.duration_s:g} s): landing")
                return Action.HOLD
            self.phase = Phase.FINISHED
            self._event("info", f"end of trajectory ({self.duration_s:g} s): holding (zero velocity)")
            return Action.HOLD
        return Action.GUIDE

    def _silent_after_stale(self, now_s: float) -> bool:
        stale_since = min(self._lpn.rx_s, self._att.rx_s) + self.cfg.state_timeout_s
        if not self.state_fresh(now_s):
            stale_since = min(stale_since, self._untrusted_since_s)
        else:
            stale_since = self._untrusted_since_s
        return now_s - stale_since >= self.cfg.hold_s

    def _standby_stream_action(self, v: Vehicle) -> Action:
        # PX4 needs the setpoint stream before OFFBOARD can be selected; ArduCopter does not, and
        # a velocity target would cut short a GUIDED takeoff started by a ground station.
        return Action.HOLD if v.autopilot is Autopilot.PX4 else Action.NONE

    def _auto_sequence(self, v: Vehicle, now_s: float, commands: list[CommandRequest]) -> Action:
        if self.phase is Phase.STANDBY:
            if v.autopilot is Autopilot.PX4 and (refusal := self._start_refusal()):  # before arming
                return self._terminal(Phase.REFUSED, refusal)
            self.phase = Phase.STARTING
            self._event("info", "engage auto: starting (arm, mode" +
                        (", takeoff" if v.autopilot is Autopilot.ARDUPILOT else "") + ")")
        x = self.state()
        if v.autopilot is Autopilot.PX4:
            assert self._stream_since_s is not None
            if now_s - self._stream_since_s < self.prestream_s:
                return Action.HOLD
            # the documented order: stream, select OFFBOARD (accepted while disarmed with a live
            # stream, UserModeIntention), then arm; arming first needs a mode that may need a
            # global position (Hold, mode_requirements.cpp), which indoors there is not
            if not v.guided:
                self._want("mode", set_mode_request(v.autopilot, "guided"), now_s, commands)
                return Action.HOLD
            if not v.armed:
                self._want("arm", arm_request(True), now_s, commands)
                return Action.HOLD
            return self._start_guiding(now_s, "OFFBOARD engaged")
        # ArduCopter: GUIDED, arm, NAV_TAKEOFF, climb; no velocity targets meanwhile
        if not v.guided and not self._mode_owned:
            self._want("mode", set_mode_request(v.autopilot, "guided"), now_s, commands)
            return Action.NONE
        self._mode_owned = True
        if self._ground_z_m is None:
            self._ground_z_m = float(x[2])
        if not v.armed:
            self._want("arm", arm_request(True), now_s, commands)
            return Action.NONE
        climb_m = float(x[2]) - self._ground_z_m
        if climb_m < 0.9 * self.cfg.takeoff_alt_m or not self._airborne(v):
            self._want("takeoff", takeoff_request(self.cfg.takeoff_alt_m), now_s, commands, grace_s=10.0)
            return Action.NONE
        return self._start_guiding(now_s, f"GUIDED at {climb_m:.2f} m after takeoff")

    def _airborne(self, v: Vehicle) -> bool:
        """ArduCopter ignores velocity targets while landed (mode_guided.cpp ->
        make_safe_ground_handling) and a target ends a takeoff: guide only when
        EXTENDED_SYS_STATE says in the air (PX4 takes off in OFFBOARD itself).  Without
        EXTENDED_SYS_STATE the landed state is unknown: allowed, with a warning once."""
        if v.autopilot is not Autopilot.ARDUPILOT:
            return True
        if self.landed_state is None:
            if not self._landed_unknown_logged:
                self._landed_unknown_logged = True
                self._event("warning", "no EXTENDED_SYS_STATE from the vehicle: cannot tell whether it "
                                       "is airborne")
            return True
        if self.landed_state != mavlink2.MAV_LANDED_STATE_IN_AIR:
            if not self._landed_logged:
                self._landed_logged = True
                self._event("info", f"GUIDED but not in the air (landed state {self.landed_state}): "
                                    "guidance waits for the takeoff")
            return False
        return True

    def _start_refusal(self) -> str:
        """Why guidance may not engage from here ("" when it may): ``origin = "absolute"`` and
        the vehicle farther from S(0) than ``max_start_distance_m``."""
        if self.origin != "absolute" or self.start_m is None:
            return ""
        x = self.state()
        d = math.dist((float(x[0]), float(x[1]), float(x[2])), self.start_m)
        if d <= self.max_start_distance_m:
            return ""
        return (f"refused to engage: the vehicle is {d:.2f} m from the path's start S(0) = "
                f"({self.start_m[0]:.2f}, {self.start_m[1]:.2f}, {self.start_m[2]:.2f}) m ENU "
                f"(reference.origin = 'absolute', reference.max_start_distance_m = "
                f"{self.max_start_distance_m:g} m); use origin = 'engage' or fly closer")

    def _start_guiding(self, now_s: float, why: str) -> Action:
        if refusal := self._start_refusal():
            return self._terminal(Phase.REFUSED, refusal)
        self.phase = Phase.GUIDING
        self._mode_owned = True
        self._armed_seen = True
        self.engaged_at_s = now_s
        if self.origin == "engage":  # the path frame: the engage point is at engage_point_m
            x = self.state()
            self.path_origin_m = self.path_origin_m + x[0:3] - np.asarray(self.engage_point_m, float)
        o = self.path_origin_m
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

    def _request_telemetry(self, now_s: float, commands: list[CommandRequest]) -> None:
        wanted = [(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.telemetry_rate_hz),
                  (mavlink2.MAVLINK_MSG_ID_ATTITUDE, self.cfg.telemetry_rate_hz)]
        if self.vehicle is not None and self.vehicle.autopilot is Autopilot.PX4:
            # ODOMETRY for its reset_counter (estimator resets), at a rate a serial link can carry
            wanted.append((mavlink2.MAVLINK_MSG_ID_ODOMETRY, ODOMETRY_RATE_HZ))
        for mid, rate_hz in wanted:
            if mid in self._intervals_done:
                continue
            key = f"interval:{mid}"
            slot = self._retry.slots.get(key)
            if slot is not None and slot.tries >= 5:
                continue  # the vehicle does not answer: use whatever rate it streams at
            self._want(key, message_interval_request(mid, rate_hz), now_s, commands)

    def _want(self, key: str, req: CommandRequest, now_s: float, commands: list[CommandRequest],
              grace_s: float | None = None) -> None:
        slot = self._retry.slots.get(key)
        if slot is None:
            slot = self._retry.slots[key] = _Slot(req, now_s)
        if now_s >= slot.next_s:
            slot.tries += 1
            slot.next_s = now_s + (grace_s if grace_s is not None and slot.result in _ACK_OK
                                   else self._retry.retry_s)
            commands.append(dataclasses.replace(req, confirmation=min(slot.tries - 1, 255)))

    def may_command(self) -> bool:
        """Whether a command computed this tick may still be sent (checked after the solve):
        False once a heartbeat received meanwhile shows the pilot took over."""
        v = self.vehicle
        if v is None or self.phase not in (Phase.GUIDING, Phase.STALE):
            return False
        return v.guided and v.armed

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
