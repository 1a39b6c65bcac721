"""The simulated autopilot's state machine: what a PX4 or ArduCopter stack shows a companion.

:class:`Autopilot` is pure over decoded MAVLink messages: modes and arming in the chosen
autopilot's encoding (:mod:`mavguide.link.modes`), COMMAND_LONG / COMMAND_INT handling with a
COMMAND_ACK for every command, SET_POSITION_TARGET_LOCAL_NED (parsed by
:mod:`mavguide_sim.setpoints`), setpoint-loss timeouts, what each mode flies
(:mod:`mavguide_sim.modes`, :mod:`mavguide_sim.position_loops`) and the telemetry schedule
(:mod:`mavguide_sim.streams`, built by :mod:`mavguide_sim.telemetry`).  It reads no clock and
no socket: every call takes ``now`` (monotonic seconds).
:class:`mavguide_sim.simulation.Simulation` couples it with the truth model.

Frames: the internal state is the paper's x = [x, y, z, ψ, u, v, w, r] (ENU / FLU heading
frame); the wire is NED / FRD, converted with :mod:`mavguide.link.frames` only.

Behaviour sources (``../shared/MAVLINK.md`` and the upstream code cited at each rule):

- PX4 ``Commander.cpp``: a DO_SET_MODE the state machine refuses is answered
  ``MAV_RESULT_TEMPORARILY_REJECTED``.
- PX4 ``HealthAndArmingChecks/checks/offboardCheck.cpp``: the offboard signal is present iff
  a setpoint arrived less than COM_OF_LOSS_T ago; armed, OFFBOARD cannot be entered without it,
  and losing it in OFFBOARD runs the failsafe chain of :func:`mavguide_sim.px4.offboard_loss_mode`
  until the signal returns (then the vehicle is back in OFFBOARD by itself).
- PX4 ``UserModeIntention::change``: any mode change is accepted while disarmed; the refusal
  comes at arming (:func:`mavguide_sim.px4.arming_refusal`), with a STATUSTEXT.  On disarm the
  intended mode goes back to the last one that allows arming (``UserModeIntention::onDisarm``).
- PX4 ``Commander::handleAutoDisarm``: after a takeoff, disarm COM_DISARM_LAND after landing in
  any mode; before one, COM_DISARM_PRFLT after arming.
- PX4 ``MulticopterPositionControl::Run`` with ``TakeoffHandling`` (:mod:`mavguide_sim.px4`):
  spool-up, the takeoff ramp and its tilt limit.
- ArduCopter ``GCS_MAVLink_Copter.cpp`` ``handle_message_set_position_target_local_ned``:
  ignored unless in a guided mode; unsupported input (other frame, force, non-finite
  velocity, no usable field) "stops" the vehicle (``mode_guided.init(true)``).
- ArduCopter ``mode_guided.cpp``: a velocity target aborts a running takeoff
  (``velaccel_control_start``); after GUID_TIMEOUT without a new velocity target the velocity
  and yaw-rate targets go to zero.  ``velaccel_control_run`` flies a velocity target through
  AC_PosControl's jerk-limited shaping and position controller (:mod:`mavguide_sim.guided`,
  ``sim.guided_shaping``): the copter holds the integrated position of the shaped velocity.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import ModelParams, SimConfig
from mavguide.link.codec import mavlink2
from mavguide.link.frames import body_velocity_from_inertial, inertial_velocity_from_body
from mavguide.link.modes import ARDUCOPTER_MODES, PX4_MODES, Flavour, decode_set_mode, mode_table
from mavguide_sim import px4, telemetry
from mavguide_sim.bandwidth import ARDUPILOT_RETRY_S, SerialTx, frame_bytes, px4_rate_mult
from mavguide_sim.guided import GuidedLimits, GuidedVelocityControl
from mavguide_sim.mission import MissionServer, MissionStore
from mavguide_sim.modes import ARDU_ARMABLE, behaviour_table, mode_names
from mavguide_sim.position_loops import to_point, track
from mavguide_sim.setpoints import MAX_SPEED_Z_M_S, Target, parse_setpoint
from mavguide_sim.streams import StreamSchedule
from mavguide_sim.telemetry import ID, Outgoing, Stream, build

__all__ = [
    "ARDUCOPTER_MODES",
    "PX4_MODES",
    "Autopilot",
    "Outgoing",
    "Target",
    "mode_names",
    "parse_setpoint",
]

log = logging.getLogger(__name__)

Msg = Any  # a pymavlink MAVLink_message (generated classes carry no common typed interface)

_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
_TEMP_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
_DENIED = mavlink2.MAV_RESULT_DENIED
_UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED
_FAILED = mavlink2.MAV_RESULT_FAILED

_CMD_ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM  # 400
_CMD_SET_MODE = mavlink2.MAV_CMD_DO_SET_MODE  # 176
_CMD_SET_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
_CMD_GET_INTERVAL = mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL  # 510
_CMD_REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE  # 512
_CMD_REQUEST_CAPABILITIES = mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES  # 520
_CMD_GET_HOME = mavlink2.MAV_CMD_GET_HOME_POSITION  # 410
_CMD_TAKEOFF = mavlink2.MAV_CMD_NAV_TAKEOFF  # 22
_CMD_LAND = mavlink2.MAV_CMD_NAV_LAND  # 21
_CMD_RTL = mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH  # 20
_FORCE_MAGIC = 21196  # ARM_DISARM param2: force (both stacks)

#: PX4 modes that need a global position (ModeUtil/mode_requirements.cpp: mode_req_global_position)
_PX4_NEEDS_GLOBAL = frozenset({"AUTO.LOITER", "AUTO.RTL", "AUTO.MISSION"})
#: ArduCopter modes with requires_GPS() (a position estimate): refused without an EKF origin
_ARDU_NEEDS_POSITION = frozenset({"GUIDED", "LOITER", "POSHOLD", "BRAKE", "RTL"})
#: the version AUTOPILOT_VERSION reports without sim.firmware_version
_DEFAULT_VERSION = {"px4": (1, 15, 0), "ardupilot": (4, 5, 7)}
#: MulticopterPositionControl::Run: a setpoint older than this does not ask for a takeoff (s)
_PX4_TAKEOFF_SETPOINT_AGE_S = 1.0
_FALL_SPEED_M_S = 3.0  # a disarmed vehicle in the air comes down (crudely)
_ON_GROUND_M = 1e-6


class Autopilot:
    """Modes, arming, commands, setpoints and telemetry of a PX4- or ArduCopter-like stack.

    Parameters
    ----------
    cfg
        The ``[sim]`` section (flavour, rates, timeouts, home, scripted pilot events).
    system_id
        Our MAVLink system id (component is always 1, the autopilot).
    state0
        Initial state x (8,), ENU/FLU; decides landed/airborne start and home.
    now
        Monotonic time (s) of boot; ``time_boot_ms`` counts from here.
    ground_z_enu_m
        z (ENU, up) of the ground in this (the estimator's local) frame; home sits on it.
    powered_up_in_air
        True after a reboot: the vehicle boots disarmed wherever it is (motors stopped).
    plant
        The vehicle's true K, τ (heading frame): the simulated attitude (ATTITUDE roll and pitch,
        PX4 1.12.0's BODY_NED rotation) and the takeoff tilt limit need the acceleration a
        command makes; None: level attitude, no tilt limit.
    missions
        The stored plans (:class:`mavguide_sim.mission.MissionStore`): survive a reboot.
    saved_sr_hz
        ArduPilot: the SRn_* group rates a REQUEST_DATA_STREAM saved before a reboot (EEPROM;
        :attr:`mavguide_sim.streams.StreamSchedule.saved_sr_hz`).

    ArduPilot says "ArduPilot Ready" (STATUSTEXT, INFO) when it has booted: ``AP_Vehicle::setup``
    (``libraries/AP_Vehicle/AP_Vehicle.cpp``) ends with it, on every boot.

    Notes
    -----
    Starting airborne (``start_on_ground = false``) means armed and holding: PX4 in
    AUTO.LOITER (Hold), ArduCopter in LOITER.  On the ground: disarmed, PX4 in AUTO.LOITER,
    ArduCopter in STABILIZE.
    """

    def __init__(
        self,
        cfg: SimConfig,
        *,
        system_id: int,
        state0: ArrayLike,
        now: float,
        ground_z_enu_m: float = 0.0,
        powered_up_in_air: bool = False,
        plant: ModelParams | None = None,
        missions: MissionStore | None = None,
        saved_sr_hz: Mapping[int, float] | None = None,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError("system_id must be in 1..255")
        self.cfg = cfg
        self.flavour: Flavour = cfg.autopilot
        self.system_id = system_id
        self.t_boot = float(now)
        self._modes = mode_table(self.flavour)
        self._behaviour = behaviour_table(self.flavour)
        x0 = np.asarray(state0, dtype=float)
        #: z (ENU) of the ground in the local frame; the simulation keeps it current
        self.ground_z_enu_m = float(ground_z_enu_m)
        self.home_enu_m = np.array([x0[0], x0[1], self.ground_z_enu_m])
        airborne = x0[2] > self.ground_z_enu_m + _ON_GROUND_M and not powered_up_in_air
        self.armed = bool(airborne)
        #: estimator health and PX4 reset counter as telemetry shows them (the simulation sets them)
        self.ekf_healthy = True
        self.reset_counter = 0
        #: the EKF has an origin: from GPS, or (ArduPilot without GPS) from SET_GPS_GLOBAL_ORIGIN
        self.ekf_origin_set = cfg.gps or self.flavour == "px4"
        self.mode = ("AUTO.LOITER" if self.flavour == "px4" else ("LOITER" if airborne else "STABILIZE"))
        #: PX4: the user's intended mode (UserModeIntention); the HEARTBEAT shows :attr:`mode`
        #: (nav_state), which a failsafe replaces while :attr:`failsafe`
        self.user_mode = self.mode
        self.failsafe = False
        self._mode_after_disarm = self.mode
        self.plant = plant
        self.firmware_version: tuple[int, int, int] = tuple(  # type: ignore[assignment]
            cfg.firmware_version or _DEFAULT_VERSION[self.flavour])
        #: roll, pitch (rad, FRD) the last command tilts the vehicle to (ATTITUDE reports them)
        self.attitude_rp_rad = (0.0, 0.0)
        self._takeoff = px4.TakeoffHandling(cfg.spoolup_time_s, cfg.takeoff_ramp_s, 4.0)
        if airborne:
            self._takeoff.update(float(now), armed=True, landed=False, want_takeoff=False, skip=True)
        self._taken_off = bool(airborne)  # Commander::_have_taken_off_since_arming
        self._rtl_landing = False  # PX4 RTL at home: descending (still AUTO.RTL)
        self._statustext_id = 0  # PX4 STATUSTEXT.hpp: id of the next (possibly chunked) text
        self._armed_s = float(now) if airborne else -math.inf
        self._hold_pos: NDArray[np.float64] = x0[0:3].copy()
        self._hold_yaw_s = 0.0
        self.target: Target | None = None  # the setpoint being tracked (track modes)
        self.last_setpoint_s: float | None = None  # last *valid* setpoint (PX4 offboard signal)
        self._target_s = -math.inf  # when the current target was set (ArduCopter GUID_TIMEOUT)
        self._guided_takeoff = False  # ArduCopter GUIDED takeoff sub-mode
        self._takeoff_alt_m = cfg.takeoff_alt_m
        self._ground_since: float | None = None if airborne or powered_up_in_air else float(now)
        self._events = sorted(cfg.pilot_mode_events)
        for _, name in self._events:
            if name.upper() not in self._modes:
                raise ValueError(f"sim.pilot_mode_events: unknown {self.flavour} mode {name!r}")
        self._pending: list[Outgoing] = []
        self._x = x0.copy()
        #: the wind (3,) ENU m/s the EKF's ground velocity contains (the simulation keeps it current)
        self.wind_enu_m_s = np.zeros(3)
        #: ArduCopter GUIDED velocity sub-mode (``sim.guided_shaping``); re-initialised on entry
        self.guided = GuidedVelocityControl(GuidedLimits(
            accel_xy_m_s2=cfg.guided_accel_m_s2, jerk_xy_m_s3=cfg.guided_jerk_m_s3,
            accel_z_m_s2=cfg.guided_accel_z_m_s2, jerk_z_m_s3=cfg.guided_jerk_z_m_s3,
            pos_p=cfg.guided_pos_p, yaw_accel_rad_s2=cfg.guided_yaw_accel_rad_s2, options=cfg.guided_options,
        ))
        self._guided_t: float | None = None  # time of the last GUIDED velocity cycle
        #: PX4's velocity PID integral (``sim.px4_vel_i_xy`` / ``_z``), reset as PX4 resets it
        self.vel_integral = px4.VelocityIntegrator(cfg.px4_vel_i_xy, cfg.px4_vel_i_z)
        self._vel_int_t: float | None = None  # time of the last PX4 velocity-loop cycle
        self.schedule = StreamSchedule(cfg, now, saved_sr_hz)
        if self.flavour == "ardupilot":  # AP_Vehicle::setup, every boot
            self._statustext("ArduPilot Ready", mavlink2.MAV_SEVERITY_INFO)
            if self.ekf_origin_set:  # with GPS: the EKF origin and home are set at once here
                self._home_set(now)
        #: the serial line's transmit side (``sim.baud`` > 0; set by the simulation): PX4 scales its
        #: streams to baud / 20, ArduPilot defers a message until it fits (:mod:`mavguide_sim.bandwidth`)
        self.tx: SerialTx | None = None
        self.deferred = 0  # ArduPilot: stream messages put off for want of transmit space
        self.stream_scaling = cfg.stream_scaling if cfg.stream_scaling is not None else self.flavour == "px4"
        #: mission / fence / rally storage (kept across reboots by the simulation) and its protocol
        self.missions = MissionServer(missions if missions is not None else MissionStore(), system_id, now,
                                      home=self._home_global if self.flavour == "ardupilot" else None)
        self.counters: dict[str, int] = {"commands": 0, "setpoints": 0, "setpoints_rejected": 0, "ignored": 0,
                                         "data_stream_requests": 0, "timesync_answers": 0,
                                         "timesync_answers_ignored": 0}
        self.timesync_rtt_s: list[float] = []  # round trips of our own TIMESYNC requests (last 100)

    # ------------------------------------------------------------------ identity / encoding

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the current mode, in the flavour's encoding."""
        return self._modes[self.mode]

    def time_boot_ms(self, now: float) -> int:
        """Milliseconds since boot, wrapped to uint32."""
        return int(max(0.0, now - self.t_boot) * 1000.0) & 0xFFFFFFFF

    def time_boot_ns(self, now: float) -> int:
        """Nanoseconds since boot at µs resolution (PX4 ``hrt_absolute_time() * 1000``)."""
        return round(max(0.0, now - self.t_boot) * 1e6) * 1000

    def on_ground(self, state: ArrayLike | None = None) -> bool:
        """True when the vehicle rests on the ground (z ≤ :attr:`ground_z_enu_m`, ENU)."""
        x = self._x if state is None else np.asarray(state, dtype=float)
        return bool(x[2] <= self.ground_z_enu_m + _ON_GROUND_M)

    def height_m(self, state: ArrayLike | None = None) -> float:
        """Height above home (m): z − home z, ENU."""
        x = self._x if state is None else np.asarray(state, dtype=float)
        return float(x[2] - self.home_enu_m[2])

    def on_estimator_reset(self, delta_enu_m: ArrayLike) -> None:
        """A flagged estimator reset moved the local frame by Δ (3,) ENU: shift every
        local-frame setpoint by it, so the vehicle does not move (PX4
        ``MulticopterPositionControl`` on ``xy_reset_counter`` / ``z_reset_counter``;
        ArduPilot ``AC_PosControl::handle_ekf_xy_reset`` / ``handle_ekf_z_reset``)."""
        d = np.asarray(delta_enu_m, dtype=float).reshape(3)
        self._hold_pos = self._hold_pos + d
        self.home_enu_m = self.home_enu_m + d
        self.guided.shift(d)
        tg = self.target
        if tg is not None and tg.pos_enu_m is not None:
            self.target = Target(tg.pos_enu_m + d, tg.vel_enu_m_s, tg.yaw_enu_rad, tg.yaw_rate_enu_rad_s)

    def on_heading_reset(self, dpsi_enu_rad: float) -> None:
        """The EKF reset its heading by Δψ (rad, ENU): shift a yaw target by it, so the vehicle does
        not turn (PX4 ``MulticopterPositionControl`` adds ``delta_heading`` on a new
        ``heading_reset_counter``; ArduCopter ``check_ekf_reset`` ->
        ``AC_AttitudeControl::inertial_frame_reset``); ArduPilot says so (EKF3
        ``controlMagYawReset``: "EKF3 IMU0 in-flight yaw alignment complete", INFO)."""
        tg = self.target
        if tg is not None and tg.yaw_enu_rad is not None:
            self.target = Target(tg.pos_enu_m, tg.vel_enu_m_s, tg.yaw_enu_rad + dpsi_enu_rad,
                                 tg.yaw_rate_enu_rad_s)
        if self.flavour == "ardupilot":
            self._statustext("EKF3 IMU0 in-flight yaw alignment complete", mavlink2.MAV_SEVERITY_INFO)

    # ------------------------------------------------------------------ inputs

    def handle(self, msg: Msg, now: float) -> list[Outgoing]:
        """Process one decoded message from a peer; returns replies and broadcasts.

        Messages from our own ids are dropped (as PX4 does); commands and setpoints addressed
        to another system, or to a component other than 0/1, are ignored; everything else
        not handled here (other systems' HEARTBEATs, telemetry) is ignored silently.
        """
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if src_sys == self.system_id and src_comp == 1:
            self.counters["ignored"] += 1
            return []
        mtype = msg.get_type()
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(msg):
                self.counters["ignored"] += 1
                return []
            return self._command(msg, now)
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg):
                self._setpoint(msg, now)
            else:
                self.counters["ignored"] += 1
            return []
        if mtype == "TIMESYNC":
            return self._timesync(msg, now)
        if mtype.startswith("MISSION_"):
            return self._mission(self.missions.handle(msg, now))
        if mtype == "REQUEST_DATA_STREAM":
            if self.flavour == "ardupilot" and self._for_us(msg):
                self._request_data_stream(msg, now)
            return []
        if mtype == "SET_GPS_GLOBAL_ORIGIN":
            # ArduPilot GCS_Common.cpp handle_set_gps_global_origin -> AP_AHRS::set_origin: the
            # way to give the EKF an origin indoors (mocap / flow); a GPS origin is not replaced
            if self.flavour == "ardupilot" and int(msg.target_system) in (0, self.system_id):
                if not self.ekf_origin_set:
                    self.ekf_origin_set = True
                    self._statustext("EKF3 origin set", mavlink2.MAV_SEVERITY_INFO)
                    self._home_set(now)  # Copter::update_home_from_EKF: home once the origin is there
            return self._drain()
        return []

    def _home_global(self) -> tuple[int, int, float]:
        """Home as (lat degE7, lon degE7, alt m AMSL): ArduPilot's mission item 0."""
        lat, lon, alt_mm = telemetry.geodetic(self.cfg, self.home_enu_m)
        return lat, lon, alt_mm * 1e-3

    def _mission(self, out: list[Outgoing]) -> list[Outgoing]:
        """The mission server's messages and its STATUSTEXTs (:mod:`mavguide_sim.mission`)."""
        for severity, text in self.missions.texts:
            self._statustext(text, severity)
        self.missions.texts.clear()
        return out + self._drain()

    def _timesync(self, msg: Msg, now: float) -> list[Outgoing]:
        """Answer a TIMESYNC request (tc1 == 0) on the link it came from: tc1 = our time since
        boot in ns (µs resolution), ts1 echoed.  PX4 ``mavlink_timesync.cpp``
        ``MavlinkTimesync::handle_message`` (``hrt_absolute_time() * 1000``) and ArduPilot
        ``GCS_Common.cpp`` ``GCS_MAVLINK::handle_timesync`` (``AP_HAL::micros64() * 1000``);
        An answer (tc1 != 0) to one of our own requests gives the round trip now − ts1 (PX4
        ``Timesync::update``, which takes tc1 > 0 as the companion's time; ArduPilot
        ``handle_timesync`` logs the round trip of its ``_timesync_request``)."""
        if int(msg.tc1) != 0:
            rtt_ns = self.time_boot_ns(now) - int(msg.ts1)
            if int(msg.tc1) > 0 and 0 <= rtt_ns <= 2_000_000_000:  # a request of ours (ts1 = our boot ns)
                self.counters["timesync_answers"] += 1
                self.timesync_rtt_s = [*self.timesync_rtt_s[-99:], rtt_ns * 1e-9]
            else:
                self.counters["timesync_answers_ignored"] += 1
            return []
        return [Outgoing(mavlink2.MAVLink_timesync_message(self.time_boot_ns(now), int(msg.ts1)), "reply")]

    def _request_data_stream(self, msg: Msg, now: float) -> None:
        """ArduPilot REQUEST_DATA_STREAM: re-applies a group rate (:mod:`mavguide_sim.streams`)."""
        if self.schedule.request_data_stream(int(msg.req_stream_id), int(msg.req_message_rate),
                                             int(msg.start_stop), now):
            self.counters["data_stream_requests"] += 1

    def _for_us(self, msg: Msg) -> bool:
        return int(msg.target_system) in (0, self.system_id) and int(msg.target_component) in (0, 1)

    # ------------------------------------------------------------------ setpoints

    def _setpoint(self, msg: Msg, now: float) -> None:
        if self.flavour == "ardupilot" and self._behaviour.get(self.mode) != "track":
            self.counters["ignored"] += 1  # ArduCopter: only in guided modes
            return
        full = self.flavour == "px4" and px4.body_ned_full_attitude(self.firmware_version)
        target = parse_setpoint(msg, self.flavour, self._x,
                                attitude_rp_rad=self.attitude_rp_rad if full else None)
        if target is None:
            self.counters["setpoints_rejected"] += 1
            if self.flavour == "ardupilot":
                # mode_guided.init(true): stop where we are
                self._guided_takeoff = False
                if self.cfg.guided_shaping:  # velaccel_control_start with zero targets: a shaped stop
                    self.target = None
                    self.guided.active = False
                else:
                    self.target = Target(pos_enu_m=self._x[0:3].copy())
                self._target_s = now
            return
        self.counters["setpoints"] += 1
        self.last_setpoint_s = now
        self.target = target
        self._target_s = now
        if self.flavour == "ardupilot" and self._guided_takeoff:
            self._guided_takeoff = False  # velaccel_control_start() aborts the takeoff
            self.guided.active = False  # ... and starts the velocity sub-mode afresh
            log.info("GUIDED takeoff aborted by a new target")

    def offboard_signal(self, now: float) -> bool:
        """PX4's offboard signal: a valid setpoint less than COM_OF_LOSS_T ago."""
        return self.last_setpoint_s is not None and now - self.last_setpoint_s < self.cfg.offboard_loss_s

    # ------------------------------------------------------------------ commands

    def _ack(self, msg: Msg, command: int, result: int) -> Outgoing:
        return Outgoing(
            mavlink2.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
            "reply",
        )

    def _command(self, msg: Msg, now: float) -> list[Outgoing]:
        self.counters["commands"] += 1
        cmd = int(msg.command)
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if msg.get_type() == "COMMAND_LONG":
            p += [float(msg.param5), float(msg.param6), float(msg.param7)]
        else:
            p += [float(msg.x), float(msg.y), float(msg.z)]
        handler = _COMMANDS.get(cmd)
        result, extra = (_UNSUPPORTED, []) if handler is None else handler(self, cmd, p, now)
        if result == _UNSUPPORTED:
            log.debug("unsupported command %d from %d/%d", cmd, msg.get_srcSystem(), msg.get_srcComponent())
        # the ACK goes first, the requested message after it (both stacks reply in this order)
        return [self._ack(msg, cmd, result), *extra, *self._drain()]

    # each command handler: (cmd, params[7], now) -> (MAV_RESULT, messages to send after the ACK)

    def _cmd_arm(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        return self._arm_command(p[0], p[1], now), []

    def _cmd_set_mode(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        return self._set_mode_command(p[0], p[1], p[2], now), []

    def _cmd_set_interval(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        return self.schedule.set_interval(p[0], p[1], now), []

    def _cmd_get_interval(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        us = self.schedule.interval_us(int(p[0])) if math.isfinite(p[0]) else None
        if us is None:
            return _UNSUPPORTED, []
        return _ACCEPTED, [Outgoing(mavlink2.MAVLink_message_interval_message(int(p[0]), us), "reply")]

    def _cmd_request_message(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        implied = {_CMD_REQUEST_CAPABILITIES: ID["AUTOPILOT_VERSION"], _CMD_GET_HOME: ID["HOME_POSITION"]}
        mid = implied.get(cmd, int(p[0]) if math.isfinite(p[0]) else -1)
        m = build(mid, self, now, self._x)
        if m is None:
            return (_UNSUPPORTED if cmd == _CMD_REQUEST_MESSAGE else _FAILED), []
        return _ACCEPTED, [Outgoing(m, "reply")]

    def _cmd_takeoff(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        return self._takeoff_command(p[6], now), []

    def _cmd_land(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        return self._switch("AUTO.LAND" if self.flavour == "px4" else "LAND", now, reject=True), []

    def _cmd_rtl(self, cmd: int, p: list[float], now: float) -> tuple[int, list[Outgoing]]:
        return self._switch("AUTO.RTL" if self.flavour == "px4" else "RTL", now, reject=True), []

    def _refused(self) -> int:
        return _TEMP_REJECTED if self.flavour == "px4" else _FAILED

    def _arm_command(self, p1: float, p2: float, now: float) -> int:
        force = math.isfinite(p2) and round(p2) == _FORCE_MAGIC
        if not math.isfinite(p1):
            return _DENIED
        if p1 > 0.5:
            if self.armed:
                return _ACCEPTED
            if not self.on_ground() and not force:
                return self._refused()
            if self.cfg.preflight_failure and not force:
                # a failing health check: PX4's legacy text (e.g. rcAndDataLinkCheck.cpp "Preflight
                # Fail: ...") then Commander::arm's; ArduPilot AP_Arming "PreArm: ..."
                if self.flavour == "px4":
                    self._statustext(f"Preflight Fail: {self.cfg.preflight_failure}",
                                     mavlink2.MAV_SEVERITY_CRITICAL)
                    self._statustext("Arming denied: Resolve system health failures first",
                                     mavlink2.MAV_SEVERITY_CRITICAL)
                    return _TEMP_REJECTED
                self._statustext(f"PreArm: {self.cfg.preflight_failure}", mavlink2.MAV_SEVERITY_CRITICAL)
                return _FAILED
            if self.flavour == "ardupilot" and self.mode not in ARDU_ARMABLE and not force:
                self._statustext("Arm: Mode not armable", mavlink2.MAV_SEVERITY_CRITICAL)
                return _FAILED
            if (self.flavour == "ardupilot" and not self.ekf_origin_set
                    and self.mode in _ARDU_NEEDS_POSITION and not force):
                self._statustext("PreArm: Need Position Estimate", mavlink2.MAV_SEVERITY_CRITICAL)
                return _FAILED
            if self.flavour == "px4" and not force:
                why = px4.arming_refusal(self.mode, self.cfg, offboard_signal=self.offboard_signal(now))
                if why:
                    # Commander::arm: canArm(nav_state) failed; the reason itself goes out as an
                    # event (modeCheck.cpp), the STATUSTEXT is generic; ACK TEMPORARILY_REJECTED
                    log.info("arming refused in %s: %s", self.mode, why)
                    self._statustext("Arming denied: Resolve system health failures first",
                                     mavlink2.MAV_SEVERITY_CRITICAL)
                    return _TEMP_REJECTED
            if self.flavour == "ardupilot" and self.on_ground() and self.ekf_origin_set:
                # AP_Arming_Copter::arm: home to where it arms (set_home_to_current_location)
                self.home_enu_m = np.array([self._x[0], self._x[1], self.ground_z_enu_m])
                self._home_set(now)
            self.armed = True
            self._ground_since = now if self.on_ground() else None
            self._armed_s = now
            self._taken_off = not self.on_ground()
            log.info("armed (%s)", self.mode)
            return _ACCEPTED
        if not self.armed:
            return _ACCEPTED
        if not self.on_ground() and not force:
            return self._refused()  # both stacks refuse a disarm in flight unless forced
        self._disarm("command")
        return _ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._guided_takeoff = False
        if self.flavour == "px4":
            # UserModeIntention::onDisarm: back to the last intended mode that allows arming;
            # no failsafe while disarmed (FailsafeBase::getSelectedAction)
            self.failsafe = False
            self.user_mode = self._mode_after_disarm
            if self.mode != self.user_mode:
                self._enter(self.user_mode, 0.0)
        log.info("disarmed (%s)", why)

    def _set_mode_command(self, p1: float, p2: float, p3: float, now: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return _DENIED
        if not int(p1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return _UNSUPPORTED  # base-mode-only requests are not simulated
        name = decode_set_mode(self.flavour, int(p2), int(p3) if math.isfinite(p3) else 0)
        if name is None:
            return self._refused()
        return self._switch(name, now, reject=True)

    def can_enter(self, name: str, now: float) -> bool:
        """Whether the stack would accept a switch to mode ``name`` right now (PX4: any known
        mode while disarmed, ``UserModeIntention::change``; armed, one that can run)."""
        beh = self._behaviour.get(name)
        if beh is None:
            return False
        if self.flavour == "px4" and not self.armed:
            return True
        if self.flavour == "px4" and name == "OFFBOARD":
            return self.offboard_signal(now)  # offboardCheck.cpp: needs a recent setpoint
        if self.flavour == "px4" and not self.cfg.gps and name in _PX4_NEEDS_GLOBAL:
            return False  # ModeUtil/mode_requirements.cpp: mode_req_global_position
        if self.flavour == "ardupilot" and not self.ekf_origin_set and name in _ARDU_NEEDS_POSITION:
            return False  # ArduCopter/mode.cpp Copter::set_mode: requires_GPS() && !position_ok()
        if beh == "takeoff":
            return self.on_ground()
        return True

    def _switch(self, name: str, now: float, *, reject: bool) -> int:
        if name == self.mode and not (self.flavour == "px4" and self.failsafe):
            return _ACCEPTED
        if not self.can_enter(name, now):
            if reject:
                what = "no offboard signal" if name == "OFFBOARD" else "not available"
                self._statustext(f"Switching to {name} is currently not possible: {what}",
                                 mavlink2.MAV_SEVERITY_CRITICAL)
            return self._refused()
        if self.flavour == "px4":
            # UserModeIntention::change: the new intended mode; a user mode change during a
            # failsafe is a takeover (the fallback of the old mode no longer applies)
            self.user_mode = name
            if not (px4.prevents_arming(name) or self._behaviour[name] == "takeoff"):
                self._mode_after_disarm = name
            if self.failsafe:
                log.info("failsafe ended by a mode change to %s", name)
            self.failsafe = False
        if name != self.mode:
            self._enter(name, now)
        return _ACCEPTED

    def _enter(self, name: str, now: float) -> None:
        old = self.mode
        self.mode = name
        self._hold_pos = self._x[0:3].copy()
        self._guided_takeoff = False
        self._rtl_landing = False
        if self._behaviour[name] == "track":
            # entering OFFBOARD/GUIDED: PX4 flies the streamed setpoint; ArduCopter stops
            # (guided init) until a new target arrives.
            if self.flavour == "ardupilot":
                self.target = None
                self._target_s = -math.inf
        if self._behaviour[name] == "rtl":
            h = self.home_enu_m
            self._hold_pos = np.array([h[0], h[1], max(self._x[2], h[2])])
        if old != name:
            log.info("mode %s -> %s", old, name)

    def _takeoff_command(self, alt_param: float, now: float) -> int:
        if not self.on_ground():
            return self._refused()
        if self.flavour == "px4":
            # PX4: param7 is AMSL; NaN -> MIS_TAKEOFF_ALT above home
            home_amsl_m = self.cfg.home_alt_m + float(self.home_enu_m[2])
            rel = alt_param - home_amsl_m if math.isfinite(alt_param) else self.cfg.takeoff_alt_m
            self._takeoff_alt_m = max(rel, 0.5)
            if not self.armed:
                return _TEMP_REJECTED
            self._auto_transition("AUTO.TAKEOFF", now)
            return _ACCEPTED
        # ArduCopter: GUIDED, armed, landed; param7 = altitude above home (m)
        if self.mode != "GUIDED" or not self.armed or not math.isfinite(alt_param) or alt_param <= 0.0:
            return _FAILED
        self._takeoff_alt_m = alt_param
        self._guided_takeoff = True
        self.target = None
        self._hold_pos = self._x[0:3].copy()
        return _ACCEPTED

    def _auto_transition(self, name: str, now: float) -> None:
        """A mode change of the stack's own (takeoff done, RTL at home, NAV_TAKEOFF): PX4's
        intended mode follows it unless a failsafe flies (its end returns to the user's)."""
        if self.flavour == "px4" and not self.failsafe:
            self.user_mode = name
        self._enter(name, now)

    def _px4_failsafe(self, now: float) -> None:
        """PX4's offboard-loss failsafe (``Failsafe::checkModeFallback``, mode chain in
        :func:`mavguide_sim.px4.offboard_loss_mode`): while armed with the intended mode OFFBOARD
        and no offboard signal, fly the fallback; it clears when the condition does (setpoints
        again: back to OFFBOARD by itself) or on disarm; none while disarmed."""
        lost = self.user_mode == "OFFBOARD" and not self.offboard_signal(now)
        if self.armed and lost and not self.failsafe:
            fallback = px4.offboard_loss_mode(self.cfg)
            if fallback is None:
                return  # NAV_RCL_ACT disabled without RC: no action, the last setpoint flies on
            self.failsafe = True
            # FailsafeBase::notifyUser: mavlink_log_critical "Failsafe activated" (the cause and
            # the new mode go out as an event)
            self._statustext("Failsafe activated", mavlink2.MAV_SEVERITY_CRITICAL)
            log.info("failsafe: offboard signal lost -> %s", fallback)
            self._enter(fallback, now)
        elif self.failsafe and not lost:
            self.failsafe = False
            log.info("failsafe cleared (offboard signal back): %s", self.user_mode)
            if self.mode != self.user_mode:
                self._enter(self.user_mode, now)

    def _px4_want_takeoff(self, now: float, x: NDArray[np.float64]) -> bool:
        """``MulticopterPositionControl::Run``: OFFBOARD wants a takeoff while a setpoint less
        than 1 s old climbs (velocity up, or a position above); AUTO.TAKEOFF always."""
        beh = self._behaviour[self.mode]
        if beh == "takeoff":
            return True
        tg = self.target
        if beh != "track" or tg is None or self.last_setpoint_s is None:
            return False
        if now - self.last_setpoint_s >= _PX4_TAKEOFF_SETPOINT_AGE_S:
            return False
        up = tg.vel_enu_m_s is not None and float(tg.vel_enu_m_s[2]) > 0.0
        return up or (tg.pos_enu_m is not None and float(tg.pos_enu_m[2]) > float(x[2]))

    def _px4_auto_disarm(self, now: float, x: NDArray[np.float64]) -> None:
        """``Commander::handleAutoDisarm``: taken off since arming -> COM_DISARM_LAND after landing
        (any mode); not yet -> COM_DISARM_PRFLT after arming."""
        if not self.on_ground(x):
            self._taken_off = True
            return
        if self._taken_off:
            if self.cfg.disarm_land_s > 0 and self._ground_since is not None \
                    and now - self._ground_since >= self.cfg.disarm_land_s:
                self._statustext("Disarmed by landing", mavlink2.MAV_SEVERITY_INFO)
                self._disarm("landed")
        elif self.cfg.auto_disarm_s > 0 and now - self._armed_s > self.cfg.auto_disarm_s:
            self._statustext("Disarmed by auto preflight disarming", mavlink2.MAV_SEVERITY_INFO)
            self._disarm("auto-disarm on the ground")

    def _statustext(self, text: str, severity: int) -> None:
        """STATUSTEXT to every peer; PX4 (``streams/STATUSTEXT.hpp``) sends a text longer than 50
        characters in 50-character chunks sharing one ``id`` (counted from 0), ``chunk_seq`` 0, 1, …;
        ArduPilot's texts are cut at 50."""
        raw = text.encode()
        if self.flavour != "px4":
            self._pending.append(Outgoing(mavlink2.MAVLink_statustext_message(severity, raw[:50]), "all"))
            return
        tid, self._statustext_id = self._statustext_id, (self._statustext_id + 1) & 0xFFFF
        for seq, i in enumerate(range(0, max(len(raw), 1), 50)):
            msg = mavlink2.MAVLink_statustext_message(severity, raw[i:i + 50], tid, seq)
            self._pending.append(Outgoing(msg, "all"))

    def _home_set(self, now: float) -> None:
        """ArduPilot ``AP_AHRS::set_home``: HOME_POSITION and GPS_GLOBAL_ORIGIN to every peer
        (``GCS_SEND_MESSAGE(MSG_HOME)``, ``(MSG_ORIGIN)``); no stream sends them unasked."""
        for mid in (ID["HOME_POSITION"], ID["GPS_GLOBAL_ORIGIN"]):
            m = build(mid, self, now, self._x)
            if m is not None:
                self._pending.append(Outgoing(m, "all"))

    def _drain(self) -> list[Outgoing]:
        out, self._pending = self._pending, []
        return out

    # ------------------------------------------------------------------ the control law

    def update(self, now: float, state: ArrayLike) -> list[Outgoing]:
        """Run timeouts and scripted events at ``now`` given the true state; returns broadcasts."""
        x = np.asarray(state, dtype=float)
        self._x = x.copy()
        t = now - self.t_boot
        while self._events and self._events[0][0] <= t:
            _, name = self._events.pop(0)
            res = self._switch(name.upper(), now, reject=True)
            log.info("pilot switched to %s at t=%.2f s: %s", name, t, "ok" if res == _ACCEPTED else "refused")
        if self.flavour == "px4":
            self._px4_failsafe(now)
        beh = self._behaviour[self.mode]
        if self.armed and self.on_ground(x):
            if self._ground_since is None:
                self._ground_since = now
        else:
            self._ground_since = None
        if self.armed and self.flavour == "px4":
            self._px4_auto_disarm(now, x)
        elif self.armed and self._ground_since is not None:
            if beh == "land" and now - self._ground_since > 2.0:
                self._disarm("landed")  # ArduCopter land-complete disarm
            elif self.cfg.auto_disarm_s > 0 and now - self._ground_since > self.cfg.auto_disarm_s:
                self._statustext("Disarmed by auto preflight disarming", mavlink2.MAV_SEVERITY_INFO)
                self._disarm("auto-disarm on the ground")
        beh = self._behaviour[self.mode]
        if self.flavour == "px4":
            landed = self.on_ground(x)
            in_air_unramped = self.armed and not landed and self._takeoff.state < px4.TakeoffState.RAMPUP
            self._takeoff.update(now, armed=self.armed, landed=landed,
                                 want_takeoff=self._px4_want_takeoff(now, x),
                                 skip=beh == "zero" or in_air_unramped)
        if beh == "takeoff" and self.height_m(x) >= self._takeoff_alt_m - 0.05:
            self._auto_transition("AUTO.LOITER", now)
        if self._guided_takeoff and self._guided_takeoff_complete(x):
            self._guided_takeoff = False
            self._hold_pos = np.array([x[0], x[1], self.home_enu_m[2] + self._takeoff_alt_m])
            log.info("GUIDED takeoff complete at %.2f m", x[2])
        if beh == "rtl" and float(np.linalg.norm(x[0:2] - self._hold_pos[0:2])) < 0.3:
            if self.flavour == "px4":
                self._rtl_landing = True  # PX4 RTL lands at home in AUTO.RTL (RTL's land phase)
            else:
                self._enter("LAND", now)
        return self._drain()

    def command(self, now: float, state: ArrayLike) -> NDArray[np.float64]:
        """The input u = [u_x, u_y, u_z, u_ψ] (heading-frame FLU m/s, rad/s CCW) applied now;
        also sets :attr:`attitude_rp_rad`, the tilt that command makes."""
        x = np.asarray(state, dtype=float)
        u = self._law(now, x)
        self.attitude_rp_rad = self._tilt(u, x)
        return u

    def _law(self, now: float, x: NDArray[np.float64]) -> NDArray[np.float64]:
        psi = float(x[3])
        if not self.armed:
            self._px4_reset_integral()  # disarmed: TakeoffState::disarmed < rampup
            if self.on_ground(x):
                return np.zeros(4)
            return np.array([0.0, 0.0, -_FALL_SPEED_M_S, 0.0])
        beh = self._behaviour[self.mode]
        if beh == "zero":
            self._px4_reset_integral()  # the position controller does not run (manual modes)
        vel = np.zeros(3)
        yaw_rate = 0.0
        if beh == "hold":
            vel = to_point(self.cfg, self._hold_pos, x)
        elif beh == "takeoff" or self._guided_takeoff:
            vel = to_point(self.cfg, np.array([*self._hold_pos[0:2], x[2]]), x)
            vel[2] = self.cfg.takeoff_speed_m_s
        elif beh == "land":
            vel = to_point(self.cfg, np.array([*self._hold_pos[0:2], x[2]]), x)
            vel[2] = -self.cfg.land_speed_m_s
        elif beh == "rtl" and self._rtl_landing:
            vel = to_point(self.cfg, np.array([*self._hold_pos[0:2], x[2]]), x)
            vel[2] = -self.cfg.land_speed_m_s
        elif beh == "rtl":
            vel = to_point(self.cfg, self._hold_pos, x)
        elif beh == "track":
            age_s = now - self._target_s
            vel, yaw_rate = track(self.cfg, self.flavour, self.target, age_s, self._hold_pos, x)
        shaped = self._guided_velocity(now, beh, vel, yaw_rate, x)
        if shaped is not None:
            vel, yaw_rate = shaped
        if self.flavour == "px4" and beh != "zero":
            # MulticopterPositionControl::Run + TakeoffHandling: before the ramp the setpoint is
            # replaced by "no thrust"; during it the climb rate is limited (from -g/MPC_Z_VEL_P_ACC)
            if self._takeoff.no_thrust and self.on_ground(x):
                self._px4_reset_integral()
                return np.zeros(4)
            vel[2] = min(float(vel[2]), self._takeoff.climb_limit_m_s(MAX_SPEED_Z_M_S))
            if self.vel_integral.enabled:
                return self._px4_velocity_loop(now, vel, yaw_rate, x)
        u = np.array([*body_velocity_from_inertial(vel, psi), yaw_rate])
        if self.on_ground(x) and self.flavour == "ardupilot" and beh == "track" and not self._guided_takeoff:
            # ArduCopter GUIDED on the ground: make_safe_ground_handling() until NAV_TAKEOFF
            return np.zeros(4)
        if self.on_ground(x) and u[2] <= 0.0:
            return np.zeros(4)  # sitting on the ground: nothing moves until it climbs
        if self.flavour == "px4":
            u = self._limit_tilt(u, x, self._px4_tilt_limit_deg())
        return u

    def _px4_tilt_limit_deg(self) -> float:
        """``MulticopterPositionControl::Run``: MPC_TILTMAX_LND until the takeoff ramp ends,
        MPC_TILTMAX_AIR after it (deg)."""
        return self.cfg.takeoff_tilt_max_deg if self._takeoff.tilt_limited else self.cfg.tilt_max_deg

    def _px4_reset_integral(self) -> None:
        """``PositionControl::resetIntegral`` (``MulticopterPositionControl::Run``: not taken off,
        ground contact, position control not running)."""
        self.vel_integral.reset()
        self._vel_int_t = None

    def _px4_velocity_loop(self, now: float, vel_sp: NDArray[np.float64], yaw_rate: float,
                           x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The command u (4,) of PX4's velocity PID with its integral
        (:class:`mavguide_sim.px4.VelocityIntegrator`) for the velocity setpoint ``vel_sp`` (3,) ENU
        m/s: u = v_sp + c, the tilt limit, then the integral's update on the velocity over ground
        with tracking anti-windup on what the limit cut (``PositionControl::_velocityControl``)."""
        psi = float(x[3])
        vi = self.vel_integral
        u = np.array([*body_velocity_from_inertial(vel_sp + vi.offset_enu_m_s, psi), yaw_rate])
        if self.on_ground(x) and u[2] <= 0.0:
            # flying_but_ground_contact / sitting on the ground: no corrections, no windup
            self._px4_reset_integral()
            return np.zeros(4)
        u_lim = self._limit_tilt(u, x, self._px4_tilt_limit_deg())
        # one cycle per physics step, as the GUIDED loop (a stall the simulation skipped is no time)
        last, step = self._vel_int_t, 1.0 / self.cfg.physics_rate_hz
        dt = 0.0 if last is None else min(max(0.0, now - last), step)
        self._vel_int_t = now
        v_ground = inertial_velocity_from_body(x[4:7], psi) + self.wind_enu_m_s
        cut = inertial_velocity_from_body(np.array([u[0] - u_lim[0], u[1] - u_lim[1], 0.0]), psi)
        vi.update(vel_sp, v_ground, cut[0:2], dt)
        return u_lim

    def _horizontal_acc(self, u: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Heading-frame horizontal acceleration (2,) m/s² that ``u`` makes under the true
        first-order model, a = (K·u − v)/τ (zero without :attr:`plant`)."""
        if self.plant is None:
            return np.zeros(2)
        k = np.asarray(self.plant.gain[0:2], dtype=float)
        tau = np.asarray(self.plant.tau_s[0:2], dtype=float)
        return (k * u[0:2] - x[4:6]) / tau

    def _limit_tilt(self, u: NDArray[np.float64], x: NDArray[np.float64],
                    tilt_deg: float) -> NDArray[np.float64]:
        """``u`` with its horizontal part reduced so the acceleration it makes needs at most
        ``tilt_deg`` of tilt (``PositionControl`` limits the thrust vector's tilt)."""
        if self.plant is None:
            return u
        a = self._horizontal_acc(u, x)
        a_max = px4.horizontal_acc_limit_m_s2(tilt_deg)
        n = float(np.linalg.norm(a))
        if n <= a_max:
            return u
        k = np.asarray(self.plant.gain[0:2], dtype=float)
        tau = np.asarray(self.plant.tau_s[0:2], dtype=float)
        out = u.copy()
        out[0:2] = (x[4:6] + tau * a * (a_max / n)) / k
        return out

    def _tilt(self, u: NDArray[np.float64], x: NDArray[np.float64]) -> tuple[float, float]:
        """(roll, pitch) rad, FRD Euler angles of a thrust vector that makes the horizontal
        acceleration of ``u`` plus a linear drag ``sim.tilt_drag_per_s``·v, holding altitude:
        pitch = atan2(−a_fwd, g), roll = asin(a_right / |(a, g)|)."""
        if self.plant is None or self.on_ground(x):
            return (0.0, 0.0)
        a = self._horizontal_acc(u, x) + self.cfg.tilt_drag_per_s * x[4:6]
        a_fwd, a_right = float(a[0]), -float(a[1])  # FLU left -> FRD right
        g = px4.GRAVITY_M_S2
        roll = math.asin(a_right / math.sqrt(a_fwd * a_fwd + a_right * a_right + g * g))
        return (roll, math.atan2(-a_fwd, g))

    def _guided_takeoff_complete(self, x: NDArray[np.float64]) -> bool:
        """ArduCopter ``_AutoTakeoff::run``: complete when the *desired* altitude is within the stopping
        distance of 10 % of the climb speed of the target and the desired climb rate below 10 % of
        it (shaped takeoff); the first-order takeoff: within 5 cm of the altitude."""
        if not (self.cfg.guided_shaping and self.guided.active):
            return self.height_m(x) >= self._takeoff_alt_m - 0.05
        speed = self.cfg.takeoff_speed_m_s
        stop_m = 0.5 * (0.1 * speed) ** 2 / self.cfg.guided_accel_z_m_s2
        reached = float(self.guided.pos_d[2]) >= self.home_enu_m[2] + self._takeoff_alt_m - stop_m
        return reached and float(self.guided.vel_d[2]) < 0.1 * speed

    def _guided_velocity(
        self, now: float, beh: str, vel_in: NDArray[np.float64], yaw_rate_in: float, x: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], float] | None:
        """ArduCopter GUIDED through AC_PosControl (:mod:`mavguide_sim.guided`, ``sim.guided_shaping``):
        (velocity command (3,) ENU m/s, yaw rate rad/s), or None when this cycle is neither the
        velocity sub-mode nor the takeoff (then the sub-mode starts afresh next time).

        ``ModeGuided::velaccel_control_run``: the velocity target ``vel_in`` / ``yaw_rate_in`` shaped;
        no target (GUIDED just entered, ``ModeGuided::init``) and GUID_TIMEOUT (``track`` returns
        zeros then) are a zero velocity target.  ``ModeGuided::takeoff_run`` (``AC_AutoTakeoff::run``):
        the climb to the takeoff altitude through ``shape_pos_vel_accel`` (jerk- and accel-limited,
        the climb rate capped at the climb speed), so the copter arrives at the altitude slowing
        down, not at full climb rate."""
        tg = self.target
        takeoff = self._guided_takeoff
        active = (self.flavour == "ardupilot" and self.cfg.guided_shaping and beh == "track" and self.armed
                  and (takeoff or ((tg is None or tg.pos_enu_m is None) and not self.on_ground(x))))
        if not active:
            self.guided.active = False
            self._guided_t = None
            return None
        psi = float(x[3])
        v_ground = inertial_velocity_from_body(x[4:7], psi) + self.wind_enu_m_s
        if not self.guided.active or self._guided_t is None:
            self.guided.start(x[0:3], v_ground, float(x[7]))
            self._guided_t = now - 1.0 / self.cfg.physics_rate_hz  # a cycle spans one loop period
        # one cycle per physics step: a longer gap is time the simulation skipped after a stall
        # (Simulation._run_steps), in which the truth did not move; the shaped path must not run on
        # alone (it ran ahead by v_d times the stall, and the position controller flew the vehicle
        # after it on the next zero velocity); ArduCopter's 400 Hz loop never skips
        dt = min(max(0.0, now - self._guided_t), 1.0 / self.cfg.physics_rate_hz)
        self._guided_t = now
        if takeoff:
            return self.guided.step(np.zeros(3), 0.0, x[0:3], v_ground, dt,
                                    alt_target_m=float(self.home_enu_m[2] + self._takeoff_alt_m),
                                    climb_max_m_s=self.cfg.takeoff_speed_m_s)
        if tg is None:
            vel_in, yaw_rate_in = np.zeros(3), 0.0
        return self.guided.step(vel_in, yaw_rate_in, x[0:3], v_ground, dt)

    # ------------------------------------------------------------------ telemetry

    @property
    def streams(self) -> dict[int, Stream]:
        """Message id -> its periodic schedule (see :class:`mavguide_sim.streams.StreamSchedule`)."""
        return self.schedule.streams

    def next_due(self) -> float:
        """Earliest time (monotonic s) a telemetry stream or the mission server is due."""
        return min(self.schedule.next_due(), self.missions.next_due())

    def telemetry(self, now: float, measured: ArrayLike, true_state: ArrayLike) -> list[Outgoing]:
        """Streams due at ``now``: one message each, built from the measured state (8,)."""
        out: list[Outgoing] = []
        meas = np.asarray(measured, dtype=float)
        self._x = np.asarray(true_state, dtype=float).copy()
        tx = self.tx
        if tx is not None and self.flavour == "px4" and self.stream_scaling:
            # Mavlink::update_rate_mult: _datarate = _baudrate / 20 (MAV_x_RATE 0)
            streams = ((mid, st.interval_s) for mid, st in self.schedule.streams.items())
            self.schedule.rate_mult = px4_rate_mult(streams, tx.bytes_per_s * 10.0 / 20.0)
        room = tx.free_bytes(now) if tx is not None and self.flavour == "ardupilot" else math.inf
        for mid in self.schedule.due(now):
            if room < math.inf:
                need = frame_bytes(mid)
                if need > room:  # HAVE_PAYLOAD_SPACE fails: the message stays due, tried again soon
                    self.schedule.streams[mid].next_s = now + ARDUPILOT_RETRY_S
                    self.deferred += 1
                    continue
                room -= need
            m = build(mid, self, now, meas)
            if m is not None:
                out.append(Outgoing(m, "all"))
        if self.missions.next_due() <= now:
            out += self._mission(self.missions.poll(now))
        return out

    def heartbeat(self) -> Msg:
        """HEARTBEAT of component 1: QUADROTOR, our autopilot, mode, armed flag, status."""
        return telemetry.heartbeat(self)

    def landed_state(self) -> int:
        """MAV_LANDED_STATE of EXTENDED_SYS_STATE."""
        beh = self._behaviour[self.mode]
        if self.on_ground():
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self.armed and (beh == "takeoff" or self._guided_takeoff):
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        if self.armed and (beh == "land" or (beh == "rtl" and self._rtl_landing)):
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR


_Handler = Callable[[Autopilot, int, list[float], float], tuple[int, list[Outgoing]]]
#: MAV_CMD -> handler; anything else is answered MAV_RESULT_UNSUPPORTED
_COMMANDS: dict[int, _Handler] = {
    _CMD_ARM: Autopilot._cmd_arm,
    _CMD_SET_MODE: Autopilot._cmd_set_mode,
    _CMD_SET_INTERVAL: Autopilot._cmd_set_interval,
    _CMD_GET_INTERVAL: Autopilot._cmd_get_interval,
    _CMD_REQUEST_MESSAGE: Autopilot._cmd_request_message,
    _CMD_REQUEST_CAPABILITIES: Autopilot._cmd_request_message,
    _CMD_GET_HOME: Autopilot._cmd_request_message,
    _CMD_TAKEOFF: Autopilot._cmd_takeoff,
    _CMD_LAND: Autopilot._cmd_land,
    _CMD_RTL: Autopilot._cmd_rtl,
}
