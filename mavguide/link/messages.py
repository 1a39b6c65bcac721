"""What the companion sends, and the autopilot conventions it is built on: pure message builders.

- :class:`Autopilot` (PX4 or ArduPilot, from HEARTBEAT.autopilot) and the mode tests over the
  shared table :mod:`mavguide.link.modes`.
- :class:`CommandRequest`: a COMMAND_LONG (mode, arm, takeoff, SET_MESSAGE_INTERVAL) in the
  autopilot's form, and :func:`command_long_message` to frame it.
- The velocity setpoint (SET_POSITION_TARGET_LOCAL_NED, type_mask 1479, the paper's FLU command
  converted by :mod:`mavguide.link.frames`) and the companion's HEARTBEAT.

No state, no clock, no socket: :mod:`mavguide.link.companion` decides *when*, this says *what*.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mavguide.link import modes
from mavguide.link.codec import mavlink2
from mavguide.link.frames import VelocitySetpoint, command_to_body_ned, command_to_local_ned
from mavguide.link.modes import (
    ARDUCOPTER_GUIDED,
    ARDUCOPTER_LAND,
    ARDUCOPTER_MODE_NUMBERS,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
)

__all__ = [
    "AUTOPILOT_COMPONENT_ID",
    "COMPANION_COMPONENT_ID",
    "SETPOINT_YAW_RATE_LIMIT_RAD_S",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "Autopilot",
    "CommandRequest",
    "arm_request",
    "command_long_message",
    "decode_mode",
    "heartbeat_message",
    "hold_setpoint",
    "is_guided_mode",
    "is_land_mode",
    "message_interval_request",
    "on_lost_request",
    "request_message_request",
    "set_mode_request",
    "setpoint_from_command",
    "setpoint_message",
    "takeoff_request",
]

#: SET_POSITION_TARGET_LOCAL_NED type_mask: ignore position, acceleration, force and yaw;
#: use velocity and yaw rate (X 1 + Y 2 + Z 4 + AX 64 + AY 128 + AZ 256 + FORCE 512 + YAW 1024;
#: MAVSDK's offboard velocity mask).
TYPE_MASK_VELOCITY_YAW_RATE = 1479

COMPANION_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = 1

#: The largest |yaw_rate| a setpoint of ours carries (rad/s): below π (MAVLINK.md; a limit of the
#: message as the autopilots read it, not of the vehicle; the loop clips the command to it before
#: sending, so the command it logs and remembers is the one sent).
SETPOINT_YAW_RATE_LIMIT_RAD_S = math.pi - 1e-3


class Autopilot(enum.Enum):
    """Which autopilot's conventions the daemon follows (from HEARTBEAT.autopilot)."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"

def _flavour(autopilot: Autopilot) -> modes.Flavour:
    return "ardupilot" if autopilot is Autopilot.ARDUPILOT else "px4"


def decode_mode(autopilot: Autopilot, custom_mode: int) -> str:
    """Human-readable flight mode of HEARTBEAT.custom_mode (:func:`mavguide.link.modes.mode_name`).

    >>> decode_mode(Autopilot.PX4, 6 << 16), decode_mode(Autopilot.PX4, (4 << 16) | (6 << 24))
    ('OFFBOARD', 'AUTO.LAND')
    >>> decode_mode(Autopilot.ARDUPILOT, 4), decode_mode(Autopilot.ARDUPILOT, 99)
    ('GUIDED', 'MODE_99')
    """
    return modes.mode_name(_flavour(autopilot), custom_mode)


def is_guided_mode(autopilot: Autopilot, custom_mode: int) -> bool:
    """True when the vehicle follows external setpoints: PX4 OFFBOARD or ArduCopter GUIDED.

    >>> is_guided_mode(Autopilot.PX4, 393216), is_guided_mode(Autopilot.ARDUPILOT, 4)
    (True, True)
    >>> is_guided_mode(Autopilot.PX4, 3 << 16), is_guided_mode(Autopilot.ARDUPILOT, 5)
    (False, False)
    """
    return modes.is_guided_mode(_flavour(autopilot), custom_mode)


def is_land_mode(autopilot: Autopilot, custom_mode: int) -> bool:
    """True for PX4 AUTO.LAND or ArduCopter LAND."""
    return modes.is_land_mode(_flavour(autopilot), custom_mode)


@dataclass(frozen=True, slots=True)
class CommandRequest:
    """A COMMAND_LONG to send to the vehicle: MAV_CMD id, its 7 params, a label for logs."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    label: str
    confirmation: int = 0


def set_mode_request(autopilot: Autopilot, mode: Literal["guided", "land"]) -> CommandRequest:
    """MAV_CMD_DO_SET_MODE (176) for OFFBOARD/GUIDED or LAND in the autopilot's form.

    PX4: param1 = 1 (custom mode enabled), param2 = main mode (6 OFFBOARD, 4 AUTO),
    param3 = sub mode (6 AUTO.LAND); ArduCopter: param1 = 1, param2 = mode number (4, 9).
    """
    if autopilot is Autopilot.ARDUPILOT:
        num = ARDUCOPTER_GUIDED if mode == "guided" else ARDUCOPTER_LAND
        return CommandRequest(mavlink2.MAV_CMD_DO_SET_MODE, (1.0, float(num), 0.0, 0.0, 0.0, 0.0, 0.0),
                              f"set mode {ARDUCOPTER_MODE_NUMBERS[num]}")
    if mode == "guided":
        return CommandRequest(mavlink2.MAV_CMD_DO_SET_MODE,
                              (1.0, float(PX4_MAIN_OFFBOARD), 0.0, 0.0, 0.0, 0.0, 0.0), "set mode OFFBOARD")
    return CommandRequest(mavlink2.MAV_CMD_DO_SET_MODE,
                          (1.0, float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LAND), 0.0, 0.0, 0.0, 0.0),
                          "set mode AUTO.LAND")


#: service.on_lost -> ArduCopter mode number (ArduCopter/mode.h, enum class Number)
_ON_LOST_MODES = {"brake": 17, "loiter": 5, "land": 9}


def on_lost_request(mode: str) -> CommandRequest:
    """MAV_CMD_DO_SET_MODE of ``service.on_lost`` for ArduCopter (BRAKE 17, LOITER 5, LAND 9)."""
    num = _ON_LOST_MODES[mode]
    return CommandRequest(mavlink2.MAV_CMD_DO_SET_MODE, (1.0, float(num), 0.0, 0.0, 0.0, 0.0, 0.0),
                          f"set mode {ARDUCOPTER_MODE_NUMBERS[num]} (service.on_lost)")


def arm_request(arm: bool = True) -> CommandRequest:
    """MAV_CMD_COMPONENT_ARM_DISARM (400), param1 = 1 arm / 0 disarm."""
    return CommandRequest(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                          (1.0 if arm else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "arm" if arm else "disarm")


def takeoff_request(altitude_m: float) -> CommandRequest:
    """MAV_CMD_NAV_TAKEOFF (22), param7 = altitude above home (m); ArduCopter GUIDED."""
    return CommandRequest(mavlink2.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(altitude_m)),
                          f"takeoff to {altitude_m:g} m")


def message_interval_request(message_id: int, rate_hz: float) -> CommandRequest:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 = message id, param2 = interval (µs)."""
    return CommandRequest(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                          (float(message_id), 1e6 / rate_hz, 0.0, 0.0, 0.0, 0.0, 0.0),
                          f"message {message_id} at {rate_hz:g} Hz")


def request_message_request(message_id: int) -> CommandRequest:
    """MAV_CMD_REQUEST_MESSAGE (512): param1 = message id (e.g. 148 AUTOPILOT_VERSION)."""
    return CommandRequest(mavlink2.MAV_CMD_REQUEST_MESSAGE, (float(message_id), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                          f"request message {message_id}")


def hold_setpoint(frame: Literal["body_ned", "local_ned"]) -> VelocitySetpoint:
    """Zero velocity and zero yaw rate in the configured frame."""
    return command_to_body_ned(np.zeros(4)) if frame == "body_ned" else command_to_local_ned(np.zeros(4), 0.0)


def setpoint_from_command(u: NDArray[np.float64], frame: Literal["body_ned", "local_ned"],
                          yaw_enu_rad: float) -> VelocitySetpoint:
    """The paper's command -> a velocity setpoint in the configured MAVLink frame.

    Parameters
    ----------
    u : ndarray, shape (4,)
        [u_x, u_y, u_z, u_ψ]: FLU velocity (m/s; forward, left, up), yaw rate (rad/s, CCW).
    frame : {"body_ned", "local_ned"}
        ``service.setpoint_frame``: MAV_FRAME_BODY_NED (8) or MAV_FRAME_LOCAL_NED (1).
    yaw_enu_rad : float
        The daemon's ψ estimate (rad, ENU); used by LOCAL_NED only.

    Returns
    -------
    VelocitySetpoint
        NED velocities (m/s) and yaw rate (rad/s, clockwise) in that frame.
    """
    if frame == "body_ned":
        return command_to_body_ned(u)
    return command_to_local_ned(u, yaw_enu_rad)


def setpoint_message(sp: VelocitySetpoint, *, target_system: int, time_boot_ms: int) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED carrying velocity and yaw rate (type_mask 1479).

    Position, acceleration, force and yaw are ignored by the mask; the yaw rate is always sent
    (0 holds the heading) and clipped to |yaw_rate| < π rad/s.

    Parameters
    ----------
    sp : VelocitySetpoint
        Frame (1 or 8), velocities (m/s, NED axes), yaw rate (rad/s, clockwise).
    target_system : int
        The vehicle's system id (target component 1, the autopilot).
    time_boot_ms : int
        Our time since start (ms); neither PX4 nor ArduCopter reads it, but it is filled.

    Returns
    -------
    pymavlink MAVLink_set_position_target_local_ned_message
        The message, to encode with :meth:`MavlinkCodec.encode`.
    """
    yaw_rate = max(-SETPOINT_YAW_RATE_LIMIT_RAD_S, min(SETPOINT_YAW_RATE_LIMIT_RAD_S, sp.yaw_rate))
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, AUTOPILOT_COMPONENT_ID, sp.frame,
        TYPE_MASK_VELOCITY_YAW_RATE, 0.0, 0.0, 0.0, sp.vx, sp.vy, sp.vz, 0.0, 0.0, 0.0, 0.0, yaw_rate,
    )


def heartbeat_message(system_status: int = mavlink2.MAV_STATE_ACTIVE) -> Any:
    """The companion's HEARTBEAT: ONBOARD_CONTROLLER (18), autopilot INVALID (8), base and custom
    mode 0, ``system_status`` a MAV_STATE (:func:`mavguide.link.gcs.system_status` of the phase)."""
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, system_status, 3,
    )


def command_long_message(req: CommandRequest, *, target_system: int) -> Any:
    """COMMAND_LONG of a request, to the vehicle's autopilot component (1)."""
    return mavlink2.MAVLink_command_long_message(
        target_system, AUTOPILOT_COMPONENT_ID, req.command, req.confirmation, *req.params,
    )
