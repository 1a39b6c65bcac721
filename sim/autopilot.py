"""A sans-I/O autopilot: what a PX4 or ArduCopter flight stack shows an offboard companion.

:class:`Autopilot` is a pure state machine over decoded MAVLink messages: modes and arming in
the chosen autopilot's encoding, COMMAND_LONG / COMMAND_INT handling with a COMMAND_ACK for
every command, SET_POSITION_TARGET_LOCAL_NED handling as the real stack does, setpoint-loss
timeouts, and the telemetry schedule (SET_MESSAGE_INTERVAL).  :class:`Simulation` couples it
with the truth model (:class:`mavguide_sim.vehicle.TruthVehicle`) on a fixed-step clock.  Neither reads
a clock or a socket: every call takes ``now`` (monotonic seconds); ``mavguide_sim.server`` moves bytes.

Frames: the internal state is the paper's x = [x, y, z, ψ, u, v, w, r] (ENU / FLU heading
frame); the wire is NED / FRD, converted with :mod:`mavguide.link.frames` only.

Behaviour sources (``../shared/MAVLINK.md`` and the upstream code cited at each rule):

- PX4 ``Commander.cpp``: a DO_SET_MODE the state machine refuses is answered
  ``MAV_RESULT_TEMPORARILY_REJECTED``.
- PX4 ``HealthAndArmingChecks/checks/offboardCheck.cpp``: the offboard signal is present iff
  a setpoint arrived less than COM_OF_LOSS_T ago; OFFBOARD cannot be entered without it, and
  losing it in OFFBOARD runs the failsafe (here: Hold, i.e. AUTO.LOITER).
- PX4 ``mavlink_receiver.cpp``: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED or
  MAV_FRAME_BODY_NED only; body velocities rotated by the current yaw *on receipt*.
- ArduCopter ``GCS_MAVLink_Copter.cpp`` ``handle_message_set_position_target_local_ned``:
  ignored unless in a guided mode; frames 1, 7, 8, 9; unsupported input (other frame, force,
  non-finite velocity, no usable field) "stops" the vehicle (``mode_guided.init(true)``).
- ArduCopter ``mode_guided.cpp``: a velocity target aborts a running takeoff
  (``velaccel_control_start``); after GUID_TIMEOUT without a new velocity target the velocity
  and yaw-rate targets go to zero.
- MAVSDK ``telemetry_impl.cpp`` ``process_sys_status``: health = SYS_STATUS present & health
  bits (gyro, accel, mag, GPS -> local/global position), armable = PREARM_CHECK health bit;
  home OK once HOME_POSITION arrives (it re-requests it every 2 s until then).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.config import Config, SimConfig
from mavguide.link.codec import all_finite, mavlink2
from mavguide.link.frames import (
    VelocitySetpoint,
    body_velocity_from_inertial,
    enu_to_ned,
    inertial_velocity_from_body,
    ned_to_enu,
    setpoint_to_command,
    state_to_mavlink,
    wrap_angle,
    yaw_ned_to_enu,
)
from mavguide_sim.vehicle import TruthVehicle

__all__ = [
    "ARDUCOPTER_MODES",
    "PX4_MODES",
    "Autopilot",
    "Outgoing",
    "Simulation",
    "Target",
    "parse_setpoint",
]

log = logging.getLogger(__name__)

Flavour = Literal["px4", "ardupilot"]
Msg = Any  # a pymavlink MAVLink_message (generated classes carry no common typed interface)

# --------------------------------------------------------------------------- mode tables

# PX4 custom_mode: main mode in byte 2, sub mode in byte 3 (px4_custom_mode.h).
_PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
_PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

#: PX4 mode name -> HEARTBEAT.custom_mode
PX4_MODES: dict[str, int] = {
    **{name: main << 16 for name, main in _PX4_MAIN.items() if name != "AUTO"},
    **{f"AUTO.{sub}": (_PX4_MAIN["AUTO"] << 16) | (num << 24) for sub, num in _PX4_AUTO_SUB.items()},
}
#: ArduCopter mode name -> HEARTBEAT.custom_mode (the mode number)
ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "SMART_RTL": 21,
}

Behaviour = Literal["track", "hold", "zero", "takeoff", "land", "rtl"]
# What each simulated mode does.  "track": follow the companion's setpoints; "hold": hold the
# position captured on entry (sticks centred); "zero": zero velocity command (manual modes with
# centred sticks drift with the wind); the rest as named.  Modes absent here are refused.
_PX4_BEHAVIOUR: dict[str, Behaviour] = {
    "MANUAL": "zero", "STABILIZED": "zero", "ACRO": "zero", "ALTCTL": "zero", "POSCTL": "hold",
    "OFFBOARD": "track", "AUTO.LOITER": "hold", "AUTO.TAKEOFF": "takeoff", "AUTO.LAND": "land",
    "AUTO.RTL": "rtl",
}
_ARDU_BEHAVIOUR: dict[str, Behaviour] = {
    "STABILIZE": "zero", "ALT_HOLD": "zero", "GUIDED": "track", "LOITER": "hold", "POSHOLD": "hold",
    "BRAKE": "hold", "LAND": "land", "RTL": "rtl",
}
_ARDU_ARMABLE = {"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"}

# --------------------------------------------------------------------------- MAVLink constants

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

_MASK_POS = 0b111
_MASK_VEL = 0b111 << 3
_MASK_ACC = 0b111 << 6
_MASK_FORCE = 1 << 9
_MASK_YAW = 1 << 10
_MASK_YAW_RATE = 1 << 11

_ID = {
    "HEARTBEAT": mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    "GPS_RAW_INT": mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT,
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HOME_POSITION": mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    "EXTENDED_SYS_STATE": mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "AUTOPILOT_VERSION": mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}

_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)
_PREARM = mavlink2.MAV_SYS_STATUS_PREARM_CHECK

_EARTH_RADIUS_M = 6_378_137.0
_MAX_SPEED_XY_M_S = 12.0  # PX4 MPC_XY_VEL_MAX
_MAX_SPEED_Z_M_S = 3.0  # PX4 MPC_Z_VEL_MAX_UP
_MAX_YAW_RATE_RAD_S = math.radians(200.0)
_FALL_SPEED_M_S = 3.0  # a disarmed vehicle in the air comes down (crudely)
_YAW_GAIN = 2.0  # 1/s, yaw-angle targets
_ON_GROUND_M = 1e-6


def _clip_norm(v: NDArray[np.float64], limit: float) -> NDArray[np.float64]:
    n = float(np.linalg.norm(v))
    return v if n <= limit or n == 0.0 else v * (limit / n)


# --------------------------------------------------------------------------- setpoints


@dataclass(frozen=True, slots=True)
class Target:
    """A motion target as the autopilot holds it, inertial ENU.

    Attributes
    ----------
    pos_enu_m
        Position target (3,) ENU, m, or None.
    vel_enu_m_s
        Velocity target / feed-forward (3,) ENU, m/s, or None.  Body-frame setpoints are
        rotated into ENU by the vehicle's yaw at receipt, as PX4 and ArduCopter do.
    yaw_enu_rad
        Yaw target (ψ, CCW from east), or None.
    yaw_rate_enu_rad_s
        Yaw-rate target r (CCW positive), or None.  Both yaw fields None: PX4 holds the
        heading, ArduCopter turns toward the direction of travel.
    """

    pos_enu_m: NDArray[np.float64] | None = None
    vel_enu_m_s: NDArray[np.float64] | None = None
    yaw_enu_rad: float | None = None
    yaw_rate_enu_rad_s: float | None = None


def parse_setpoint(msg: Msg, flavour: Flavour, state: ArrayLike) -> Target | None:
    """SET_POSITION_TARGET_LOCAL_NED -> :class:`Target`, or None if the stack would not take it.

    Parameters
    ----------
    msg
        The decoded message (NED/FRD fields, type_mask bit set = ignore).
    flavour
        ``"px4"``: frames 1 and 8 (position only in frame 1); ``"ardupilot"``: 1, 7, 8, 9.
    state
        The vehicle's current state x (8,), ENU/FLU: its yaw rotates body-frame fields and
        its position anchors the offset frames.
    """
    x = np.asarray(state, dtype=float)
    frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
    frames = (1, 8) if flavour == "px4" else (1, 7, 8, 9)
    if frame not in frames:
        return None
    psi = float(x[3])
    pos_bits, vel_bits, acc_bits = mask & _MASK_POS, mask & _MASK_VEL, mask & _MASK_ACC
    if pos_bits not in (0, _MASK_POS) or vel_bits not in (0, _MASK_VEL):
        return None  # partial vectors: not simulated
    use_pos, use_vel = pos_bits == 0, vel_bits == 0
    if acc_bits != _MASK_ACC:
        return None  # acceleration / force targets are not simulated
    if not (use_pos or use_vel):
        return None
    if flavour == "px4" and use_pos and frame != 1:
        return None  # PX4 reads positions in LOCAL_NED only
    pos = vel = None
    if use_pos:
        if not all_finite(msg, ("x", "y", "z")):
            return None
        p_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        if frame in (8, 9):  # body offset: rotate (x fwd, y right) by the vehicle's heading
            p_b = np.array([p_ned[0], -p_ned[1], -p_ned[2]])
            pos = x[0:3] + inertial_velocity_from_body(p_b, psi)
        elif frame == 7:
            pos = x[0:3] + ned_to_enu(p_ned)
        else:
            pos = ned_to_enu(p_ned)
    if use_vel:
        if not all_finite(msg, ("vx", "vy", "vz")):
            return None
        sp = VelocitySetpoint(frame, float(msg.vx), float(msg.vy), float(msg.vz), 0.0)
        u = setpoint_to_command(sp, psi)  # heading-frame FLU at the current yaw
        vel = inertial_velocity_from_body(u[0:3], psi)
        vel[0:2] = _clip_norm(vel[0:2], _MAX_SPEED_XY_M_S)
        vel[2] = float(np.clip(vel[2], -_MAX_SPEED_Z_M_S, _MAX_SPEED_Z_M_S))
    yaw = yaw_rate = None
    if not mask & _MASK_YAW_RATE:
        if not all_finite(msg, ("yaw_rate",)):
            return None
        yaw_rate = float(np.clip(-float(msg.yaw_rate), -_MAX_YAW_RATE_RAD_S, _MAX_YAW_RATE_RAD_S))
    if not mask & _MASK_YAW:
        if not all_finite(msg, ("yaw",)):
            return None
        yaw = yaw_ned_to_enu(float(msg.yaw))
        if flavour == "ardupilot" and frame in (8, 9):  # relative yaw in body frames
            yaw = float(wrap_angle(psi - float(msg.yaw)))
    return Target(pos, vel, yaw, yaw_rate)


# --------------------------------------------------------------------------- outputs


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A message to send: ``to="reply"`` goes to the sender of what caused it, ``"all"`` to
    every peer."""

    msg: Msg
    to: Literal["reply", "all"] = "all"


@dataclass(slots=True)
class _Stream:
    default_interval_s: float
    interval_s: float  # <= 0: disabled
    next_s: float = 0.0


# --------------------------------------------------------------------------- autopilot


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

    Notes
    -----
    Starting airborne (``start_on_ground = false``) means armed and holding: PX4 in
    AUTO.LOITER (Hold), ArduCopter in LOITER.  On the ground: disarmed, PX4 in AUTO.LOITER,
    ArduCopter in STABILIZE.
    """

    def __init__(self, cfg: SimConfig, *, system_id: int, state0: ArrayLike, now: float) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError("system_id must be in 1..255")
        self.cfg = cfg
        self.flavour: Flavour = cfg.autopilot
        self.system_id = system_id
        self.t_boot = float(now)
        self._modes = PX4_MODES if self.flavour == "px4" else ARDUCOPTER_MODES
        self._behaviour = _PX4_BEHAVIOUR if self.flavour == "px4" else _ARDU_BEHAVIOUR
        x0 = np.asarray(state0, dtype=float)
        self.home_enu_m = np.array([x0[0], x0[1], 0.0])
        airborne = x0[2] > _ON_GROUND_M
        self.armed = bool(airborne)
        self.mode = ("AUTO.LOITER" if self.flavour == "px4" else ("LOITER" if airborne else "STABILIZE"))
        self._hold_pos: NDArray[np.float64] = x0[0:3].copy()
        self._hold_yaw_s = 0.0
        self.target: Target | None = None  # the setpoint being tracked (track modes)
        self.last_setpoint_s: float | None = None  # last *valid* setpoint (PX4 offboard signal)
        self._target_s = -math.inf  # when the current target was set (ArduCopter GUID_TIMEOUT)
        self._guided_takeoff = False  # ArduCopter GUIDED takeoff sub-mode
        self._takeoff_alt_m = cfg.takeoff_alt_m
        self._ground_since: float | None = None if airborne else float(now)
        self._events = sorted(cfg.pilot_mode_events)
        for _, name in self._events:
            if name.upper() not in self._modes:
                raise ValueError(f"sim.pilot_mode_events: unknown {self.flavour} mode {name!r}")
        self._pending: list[Outgoing] = []
        self._x = x0.copy()
        s = _ID
        self.streams: dict[int, _Stream] = {}
        for mid, hz in (
            (s["HEARTBEAT"], 1.0), (s["SYS_STATUS"], 2.0), (s["EXTENDED_SYS_STATE"], 2.0),
            (s["GPS_RAW_INT"], 1.0), (s["HOME_POSITION"], 0.5), (s["GLOBAL_POSITION_INT"], 10.0),
            (s["LOCAL_POSITION_NED"], cfg.local_position_rate_hz), (s["ATTITUDE"], cfg.attitude_rate_hz),
        ):
            self.streams[mid] = _Stream(1.0 / hz, 1.0 / hz, float(now))
        self.counters: dict[str, int] = {"commands": 0, "setpoints": 0, "setpoints_rejected": 0, "ignored": 0}

    # ------------------------------------------------------------------ identity / encoding

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the current mode, in the flavour's encoding."""
        return self._modes[self.mode]

    def time_boot_ms(self, now: float) -> int:
        """Milliseconds since boot, wrapped to uint32."""
        return int(max(0.0, now - self.t_boot) * 1000.0) & 0xFFFFFFFF

    def on_ground(self, state: ArrayLike | None = None) -> bool:
        """True when the vehicle rests on the ground plane (z ≤ 0, ENU)."""
        x = self._x if state is None else np.asarray(state, dtype=float)
        return bool(x[2] <= _ON_GROUND_M)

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
        if mtype == "TIMESYNC" and int(msg.tc1) == 0:
            # answer a timesync request: tc1 = our time (ns), ts1 echoed
            return [Outgoing(mavlink2.MAVLink_timesync_message(int(now * 1e9), int(msg.ts1)), "reply")]
        return []

    def _for_us(self, msg: Msg) -> bool:
        return int(msg.target_system) in (0, self.system_id) and int(msg.target_component) in (0, 1)

    # ------------------------------------------------------------------ setpoints

    def _setpoint(self, msg: Msg, now: float) -> None:
        if self.flavour == "ardupilot" and self._behaviour.get(self.mode) != "track":
            self.counters["ignored"] += 1  # ArduCopter: only in guided modes
            return
        target = parse_setpoint(msg, self.flavour, self._x)
        if target is None:
            self.counters["setpoints_rejected"] += 1
            if self.flavour == "ardupilot":
                # mode_guided.init(true): stop where we are
                self._guided_takeoff = False
                self.target = Target(pos_enu_m=self._x[0:3].copy())
                self._target_s = now
            return
        self.counters["setpoints"] += 1
        self.last_setpoint_s = now
        self.target = target
        self._target_s = now
        if self.flavour == "ardupilot" and self._guided_takeoff:
            self._guided_takeoff = False  # velaccel_control_start() aborts the takeoff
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
        extra: list[Outgoing] = []
        result = _UNSUPPORTED
        if cmd == _CMD_ARM:
            result = self._arm_command(p[0], p[1], now)
        elif cmd == _CMD_SET_MODE:
            result = self._set_mode_command(p[0], p[1], p[2], now)
        elif cmd == _CMD_SET_INTERVAL:
            result = self._set_interval(p[0], p[1], now)
        elif cmd == _CMD_GET_INTERVAL:
            stream = self.streams.get(int(p[0]))
            if stream is None:
                result = _UNSUPPORTED
            else:
                us = int(stream.interval_s * 1e6) if stream.interval_s > 0 else -1
                extra.append(Outgoing(mavlink2.MAVLink_message_interval_message(int(p[0]), us), "reply"))
                result = _ACCEPTED
        elif cmd in (_CMD_REQUEST_MESSAGE, _CMD_REQUEST_CAPABILITIES, _CMD_GET_HOME):
            implied = {
                _CMD_REQUEST_CAPABILITIES: _ID["AUTOPILOT_VERSION"], _CMD_GET_HOME: _ID["HOME_POSITION"]
            }
            mid = implied.get(cmd, int(p[0]) if math.isfinite(p[0]) else -1)
            m = self._make(mid, now, self._x)
            if m is None:
                result = _UNSUPPORTED if cmd == _CMD_REQUEST_MESSAGE else _FAILED
            else:
                extra.append(Outgoing(m, "reply"))
                result = _ACCEPTED
        elif cmd == _CMD_TAKEOFF:
            result = self._takeoff_command(p[6], now)
        elif cmd == _CMD_LAND:
            result = self._switch("AUTO.LAND" if self.flavour == "px4" else "LAND", now, reject=True)
        elif cmd == _CMD_RTL:
            result = self._switch("AUTO.RTL" if self.flavour == "px4" else "RTL", now, reject=True)
        if result == _UNSUPPORTED:
            log.debug("unsupported command %d from %d/%d", cmd, msg.get_srcSystem(), msg.get_srcComponent())
        # the ACK goes first, the requested message after it (both stacks reply in this order)
        return [self._ack(msg, cmd, result), *extra, *self._drain()]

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
            if self.flavour == "ardupilot" and self.mode not in _ARDU_ARMABLE and not force:
                self._statustext("Arm: Mode not armable", mavlink2.MAV_SEVERITY_CRITICAL)
                return _FAILED
            if self.flavour == "px4" and self._behaviour[self.mode] in ("land", "rtl") and not force:
                return _TEMP_REJECTED
            self.armed = True
            self._ground_since = now if self.on_ground() else None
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
        if self.flavour == "px4" and self._behaviour[self.mode] in ("land", "rtl", "takeoff"):
            self._enter("AUTO.LOITER", 0.0)
        log.info("disarmed (%s)", why)

    def _set_mode_command(self, p1: float, p2: float, p3: float, now: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return _DENIED
        if not int(p1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return _UNSUPPORTED  # base-mode-only requests are not simulated
        name = self._decode_mode(int(p2), int(p3) if math.isfinite(p3) else 0)
        if name is None:
            return self._refused()
        return self._switch(name, now, reject=True)

    def _decode_mode(self, main: int, sub: int) -> str | None:
        if self.flavour == "ardupilot":
            return next((n for n, v in ARDUCOPTER_MODES.items() if v == main), None)
        for n, v in PX4_MODES.items():
            if (v >> 16) & 0xFF == main and (main != _PX4_MAIN["AUTO"] or (v >> 24) & 0xFF == sub):
                return n
        return None

    def can_enter(self, name: str, now: float) -> bool:
        """Whether the stack would accept a switch to mode ``name`` right now."""
        beh = self._behaviour.get(name)
        if beh is None:
            return False
        if self.flavour == "px4" and name == "OFFBOARD":
            return self.offboard_signal(now)  # offboardCheck.cpp: needs a recent setpoint
        if beh == "takeoff":
            return self.on_ground()
        return True

    def _switch(self, name: str, now: float, *, reject: bool) -> int:
        if name == self.mode:
            return _ACCEPTED
        if not self.can_enter(name, now):
            if reject:
                what = "no offboard signal" if name == "OFFBOARD" else "not available"
                self._statustext(f"Switching to {name} is currently not possible: {what}",
                                 mavlink2.MAV_SEVERITY_CRITICAL)
            return self._refused()
        self._enter(name, now)
        return _ACCEPTED

    def _enter(self, name: str, now: float) -> None:
        old = self.mode
        self.mode = name
        self._hold_pos = self._x[0:3].copy()
        self._guided_takeoff = False
        if self._behaviour[name] == "track":
            # entering OFFBOARD/GUIDED: PX4 flies the streamed setpoint; ArduCopter stops
            # (guided init) until a new target arrives.
            if self.flavour == "ardupilot":
                self.target = None
                self._target_s = -math.inf
        if self._behaviour[name] == "rtl":
            self._hold_pos = np.array([self.home_enu_m[0], self.home_enu_m[1], max(self._x[2], 0.0)])
        if old != name:
            log.info("mode %s -> %s", old, name)

    def _takeoff_command(self, alt_param: float, now: float) -> int:
        if not self.on_ground():
            return self._refused()
        if self.flavour == "px4":
            # PX4: param7 is AMSL; NaN -> MIS_TAKEOFF_ALT above home
            rel = alt_param - self.cfg.home_alt_m if math.isfinite(alt_param) else self.cfg.takeoff_alt_m
            self._takeoff_alt_m = max(rel, 0.5)
            if not self.armed:
                return _TEMP_REJECTED
            self._enter("AUTO.TAKEOFF", now)
            return _ACCEPTED
        # ArduCopter: GUIDED, armed, landed; param7 = altitude above home (m)
        if self.mode != "GUIDED" or not self.armed or not math.isfinite(alt_param) or alt_param <= 0.0:
            return _FAILED
        self._takeoff_alt_m = alt_param
        self._guided_takeoff = True
        self.target = None
        self._hold_pos = self._x[0:3].copy()
        return _ACCEPTED

    def _set_interval(self, p1: float, p2: float, now: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return _DENIED
        stream = self.streams.get(int(p1))
        if stream is None:
            return _UNSUPPORTED
        us = int(p2)
        if us == -1:
            stream.interval_s = 0.0
        elif us == 0:
            stream.interval_s = stream.default_interval_s
        elif us > 0:
            stream.interval_s = max(us * 1e-6, 0.002)  # at most 500 Hz
        else:
            return _DENIED
        stream.next_s = now
        return _ACCEPTED

    def _statustext(self, text: str, severity: int) -> None:
        msg = mavlink2.MAVLink_statustext_message(severity, text.encode()[:50])
        self._pending.append(Outgoing(msg, "all"))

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
        beh = self._behaviour[self.mode]
        if self.flavour == "px4" and self.mode == "OFFBOARD" and not self.offboard_signal(now):
            self._statustext("Failsafe: no offboard signal, Hold", mavlink2.MAV_SEVERITY_WARNING)
            self._enter("AUTO.LOITER", now)  # COM_OBL_RC_ACT -> hold position
        if self.armed and self.on_ground(x):
            if self._ground_since is None:
                self._ground_since = now
            elif beh == "land" and now - self._ground_since > 2.0:
                self._disarm("landed")  # COM_DISARM_LAND / ArduCopter land-complete disarm
            elif self.cfg.auto_disarm_s > 0 and now - self._ground_since > self.cfg.auto_disarm_s:
                self._statustext("Disarmed by auto preflight disarming", mavlink2.MAV_SEVERITY_INFO)
                self._disarm("auto-disarm on the ground")
        else:
            self._ground_since = None
        if beh == "takeoff" and x[2] >= self._takeoff_alt_m - 0.05:
            self._enter("AUTO.LOITER", now)
        if self._guided_takeoff and x[2] >= self._takeoff_alt_m - 0.05:
            self._guided_takeoff = False
            self._hold_pos = np.array([x[0], x[1], self._takeoff_alt_m])
            log.info("GUIDED takeoff complete at %.2f m", x[2])
        if beh == "rtl" and float(np.linalg.norm(x[0:2] - self._hold_pos[0:2])) < 0.3:
            self._enter("AUTO.LAND" if self.flavour == "px4" else "LAND", now)
        return self._drain()

    def command(self, now: float, state: ArrayLike) -> NDArray[np.float64]:
        """The input u = [u_x, u_y, u_z, u_ψ] (heading-frame FLU m/s, rad/s CCW) applied now."""
        x = np.asarray(state, dtype=float)
        psi = float(x[3])
        if not self.armed:
            if self.on_ground(x):
                return np.zeros(4)
            return np.array([0.0, 0.0, -_FALL_SPEED_M_S, 0.0])
        beh = self._behaviour[self.mode]
        vel = np.zeros(3)
        yaw_rate = 0.0
        if beh == "hold":
            vel = self._to_point(self._hold_pos, x)
        elif beh == "takeoff" or self._guided_takeoff:
            vel = self._to_point(np.array([*self._hold_pos[0:2], x[2]]), x)
            vel[2] = self.cfg.takeoff_speed_m_s
        elif beh == "land":
            vel = self._to_point(np.array([*self._hold_pos[0:2], x[2]]), x)
            vel[2] = -self.cfg.land_speed_m_s
        elif beh == "rtl":
            vel = self._to_point(self._hold_pos, x)
        elif beh == "track":
            vel, yaw_rate = self._track(now, x)
        u = np.array([*body_velocity_from_inertial(vel, psi), yaw_rate])
        if self.on_ground(x) and self.flavour == "ardupilot" and beh == "track" and not self._guided_takeoff:
            # ArduCopter GUIDED on the ground: make_safe_ground_handling() until NAV_TAKEOFF
            return np.zeros(4)
        if self.on_ground(x) and u[2] <= 0.0:
            return np.zeros(4)  # sitting on the ground: nothing moves until it climbs
        return u

    def _to_point(self, p: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
        return _clip_norm(self.cfg.hold_gain * (p - x[0:3]), self.cfg.max_speed_m_s)

    def _track(self, now: float, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        tg = self.target
        if tg is None:  # PX4 without a setpoint cannot be in OFFBOARD; ArduCopter: stopped
            return self._to_point(self._hold_pos, x), 0.0
        psi = float(x[3])
        if (
            self.flavour == "ardupilot" and tg.pos_enu_m is None
            and now - self._target_s > self.cfg.guided_timeout_s
        ):
            return np.zeros(3), 0.0  # GUID_TIMEOUT: velocity and yaw-rate targets -> 0
        vel = np.zeros(3) if tg.vel_enu_m_s is None else tg.vel_enu_m_s.copy()
        if tg.pos_enu_m is not None:
            vel = vel + self._to_point(tg.pos_enu_m, x)
        if tg.yaw_rate_enu_rad_s is not None:
            r = tg.yaw_rate_enu_rad_s
        elif tg.yaw_enu_rad is not None:
            r = _YAW_GAIN * float(wrap_angle(tg.yaw_enu_rad - psi))
        elif self.flavour == "ardupilot" and float(np.linalg.norm(vel[0:2])) > 0.3:
            # ArduCopter with both yaw bits set faces the direction of travel
            r = _YAW_GAIN * float(wrap_angle(math.atan2(vel[1], vel[0]) - psi))
        else:
            r = 0.0
        return vel, float(np.clip(r, -_MAX_YAW_RATE_RAD_S, _MAX_YAW_RATE_RAD_S))

    # ------------------------------------------------------------------ telemetry

    def next_due(self) -> float:
        """Earliest time (monotonic s) a telemetry stream is due; inf if all are disabled."""
        due = [s.next_s for s in self.streams.values() if s.interval_s > 0]
        return min(due) if due else math.inf

    def telemetry(self, now: float, measured: ArrayLike, true_state: ArrayLike) -> list[Outgoing]:
        """Streams due at ``now``: one message each, built from the measured state (8,)."""
        out: list[Outgoing] = []
        meas = np.asarray(measured, dtype=float)
        self._x = np.asarray(true_state, dtype=float).copy()
        for mid, st in self.streams.items():
            if st.interval_s <= 0 or st.next_s > now:
                continue
            st.next_s += st.interval_s
            if st.next_s <= now:  # fell behind (e.g. process stalled): resynchronise
                st.next_s = now + st.interval_s
            m = self._make(mid, now, meas)
            if m is not None:
                out.append(Outgoing(m, "all"))
        return out

    def _geodetic(self, pos_enu_m: NDArray[np.float64]) -> tuple[int, int, int]:
        """ENU position -> (lat degE7, lon degE7, alt mm AMSL), flat earth about the origin."""
        lat0 = math.radians(self.cfg.home_lat_deg)
        lat = self.cfg.home_lat_deg + math.degrees(pos_enu_m[1] / _EARTH_RADIUS_M)
        lon = self.cfg.home_lon_deg + math.degrees(pos_enu_m[0] / (_EARTH_RADIUS_M * math.cos(lat0)))
        alt = self.cfg.home_alt_m + float(pos_enu_m[2])
        return round(lat * 1e7), round(lon * 1e7), round(alt * 1e3)

    def heartbeat(self) -> Msg:
        """HEARTBEAT of component 1: QUADROTOR, our autopilot, mode, armed flag, status."""
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR,
            mavlink2.MAV_AUTOPILOT_PX4 if self.flavour == "px4" else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            self.custom_mode,
            mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY,
            3,
        )

    def landed_state(self) -> int:
        """MAV_LANDED_STATE of EXTENDED_SYS_STATE."""
        beh = self._behaviour[self.mode]
        if self.on_ground():
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self.armed and (beh == "takeoff" or self._guided_takeoff):
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        if self.armed and beh == "land":
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    def _make(self, mid: int, now: float, x: NDArray[np.float64]) -> Msg | None:
        """Build message ``mid`` from state x (8,); None if we do not produce that message."""
        tb = self.time_boot_ms(now)
        if mid == _ID["HEARTBEAT"]:
            return self.heartbeat()
        if mid == _ID["SYS_STATUS"]:
            # PREARM_CHECK: enabled always, healthy when armable or armed (MAVSDK "is_armable")
            health = _SENSORS | (_PREARM if (self.armed or self.on_ground()) else 0)
            return mavlink2.MAVLink_sys_status_message(
                _SENSORS | _PREARM, _SENSORS | _PREARM, health, 250, 16200, 500, 90, 0, 0, 0, 0, 0, 0
            )
        if mid == _ID["EXTENDED_SYS_STATE"]:
            return mavlink2.MAVLink_extended_sys_state_message(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
            )
        if mid == _ID["AUTOPILOT_VERSION"]:
            caps = (
                mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            )
            # flight_sw_version: major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE_OFFICIAL
            major, minor, patch = (1, 15, 0) if self.flavour == "px4" else (4, 5, 7)
            ver = major << 24 | minor << 16 | patch << 8 | 255
            return mavlink2.MAVLink_autopilot_version_message(
                caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D41564755494445 + self.system_id
            )
        kin = state_to_mavlink(x)
        if mid == _ID["HOME_POSITION"]:
            lat, lon, alt = self._geodetic(self.home_enu_m)
            h_ned = enu_to_ned(self.home_enu_m)
            return mavlink2.MAVLink_home_position_message(
                lat, lon, alt, float(h_ned[0]), float(h_ned[1]), float(h_ned[2]),
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6) & 0xFFFFFFFFFFFFFFFF,
            )
        if mid == _ID["LOCAL_POSITION_NED"]:
            p, v = kin.pos_ned_m, kin.vel_ned_m_s
            return mavlink2.MAVLink_local_position_ned_message(tb, *map(float, p), *map(float, v))
        if mid == _ID["ATTITUDE"]:
            # roll and pitch are neglected by the model (1); yawspeed is the FRD body rate
            return mavlink2.MAVLink_attitude_message(
                tb, 0.0, 0.0, kin.yaw_ned_rad, 0.0, 0.0, kin.yawspeed_frd_rad_s
            )
        lat, lon, alt = self._geodetic(x[0:3])
        v_ned = kin.vel_ned_m_s
        if mid == _ID["GLOBAL_POSITION_INT"]:
            hdg = round(math.degrees(kin.yaw_ned_rad) * 100.0) % 36000
            return mavlink2.MAVLink_global_position_int_message(
                tb, lat, lon, alt, round(float(x[2] - self.home_enu_m[2]) * 1e3),
                *(round(float(c) * 100.0) for c in v_ned), hdg,
            )
        if mid == _ID["GPS_RAW_INT"]:
            speed = float(np.hypot(v_ned[0], v_ned[1]))
            cog = round(math.degrees(math.atan2(v_ned[1], v_ned[0])) * 100.0) % 36000
            return mavlink2.MAVLink_gps_raw_int_message(
                int(now * 1e6), mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 70, 110,
                round(speed * 100.0), cog, 14,
            )
        return None


# --------------------------------------------------------------------------- simulation


@dataclass(slots=True)
class TruthRow:
    """One row of the truth log: time (s since start), state x (8,), applied u (4,), wind (3,)."""

    t_s: float
    state: NDArray[np.float64]
    command: NDArray[np.float64]
    wind_enu_m_s: NDArray[np.float64]
    mode: str
    armed: bool

    HEADER: ClassVar[tuple[str, ...]] = (
        "t_s", "x_m", "y_m", "z_m", "psi_rad", "u_m_s", "v_m_s", "w_m_s", "r_rad_s",
        "ux_m_s", "uy_m_s", "uz_m_s", "upsi_rad_s", "wind_x_m_s", "wind_y_m_s", "wind_z_m_s",
        "mode", "armed",
    )

    def values(self) -> list[str | float | int]:
        """The CSV cells, in :attr:`HEADER` order (ENU/FLU, SI units)."""
        return [
            round(self.t_s, 6), *map(float, self.state), *map(float, self.command),
            *map(float, self.wind_enu_m_s), self.mode, int(self.armed),
        ]


class Simulation:
    """The whole simulated vehicle, pure: truth model + autopilot on a fixed-step clock.

    Parameters
    ----------
    cfg
        The configuration (``[sim]``, ``[truth]``, ``[model]`` are read).
    system_id
        MAVLink system id of the vehicle.
    now
        Monotonic start time (s).
    on_row
        Called with every :class:`TruthRow` (one per physics step) if given.

    Notes
    -----
    :meth:`advance` integrates in steps of exactly ``1 / physics_rate_hz`` until the simulation
    clock reaches ``now``, so the truth trajectory depends only on *which step* each message
    arrived before, never on wall-clock jitter of the steps themselves.
    """

    MAX_CATCH_UP_S = 0.5

    def __init__(
        self,
        cfg: Config,
        *,
        system_id: int = 1,
        now: float = 0.0,
        on_row: Callable[[TruthRow], None] | None = None,
    ) -> None:
        sim, truth = cfg.sim, cfg.truth
        x0 = np.asarray(truth.initial_state, dtype=float).copy()
        if sim.start_on_ground:
            x0[2] = 0.0
            x0[4:8] = 0.0
        self.dt_s = 1.0 / sim.physics_rate_hz
        self.vehicle = TruthVehicle(
            truth.params(cfg.model), x0, gusts=truth.gusts, noise=truth.noise, seed=truth.seed,
            substeps=truth.substeps, ground=True,
        )
        self.autopilot = Autopilot(sim, system_id=system_id, state0=x0, now=now)
        self.t0 = float(now)
        self.steps = 0
        self.on_row = on_row
        self.u = np.zeros(4)
        self.skipped_s = 0.0

    @property
    def sim_time_s(self) -> float:
        """Simulated seconds since start (steps · dt)."""
        return self.steps * self.dt_s

    def next_deadline(self) -> float:
        """Next time (monotonic s) :meth:`advance` has work: a physics step or a stream."""
        return min(self.t0 + (self.steps + 1) * self.dt_s, self.autopilot.next_due())

    def receive(self, msg: Msg, now: float) -> list[Outgoing]:
        """Hand one decoded message to the autopilot; returns what to send."""
        return self.autopilot.handle(msg, now)

    def advance(self, now: float) -> list[Outgoing]:
        """Integrate up to ``now`` in fixed steps, then emit the telemetry that is due."""
        out: list[Outgoing] = []
        ap = self.autopilot
        behind = now - (self.t0 + self.steps * self.dt_s)
        if behind > self.MAX_CATCH_UP_S:  # stalled (debugger, suspend): do not fast-forward
            skip = int((behind - self.dt_s) / self.dt_s)
            self.t0 += skip * self.dt_s
            self.skipped_s += skip * self.dt_s
            log.warning("simulation fell %.2f s behind real time; skipped ahead", behind)
        while self.t0 + (self.steps + 1) * self.dt_s <= now:
            t_step = self.t0 + (self.steps + 1) * self.dt_s
            x = self.vehicle.state
            out += ap.update(t_step, x)
            self.u = ap.command(t_step, x)
            self.vehicle.step(self.u, self.dt_s)
            self.steps += 1
            if self.on_row is not None:
                self.on_row(TruthRow(self.sim_time_s, self.vehicle.state, self.u.copy(),
                                     self.vehicle.wind(), ap.mode, ap.armed))
        if ap.next_due() <= now:
            out += ap.telemetry(now, self.vehicle.measure(), self.vehicle.state)
        return out


def mode_names(flavour: Flavour) -> Sequence[str]:
    """Names of the modes the simulator can fly for ``flavour``."""
    return tuple(_PX4_BEHAVIOUR if flavour == "px4" else _ARDU_BEHAVIOUR)
