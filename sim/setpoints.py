"""SET_POSITION_TARGET_LOCAL_NED as PX4 and ArduCopter take it: frames, type_mask, limits.

- PX4 ``mavlink_receiver.cpp`` ``handle_message_set_position_target_local_ned``: frames
  MAV_FRAME_LOCAL_NED (1) and MAV_FRAME_BODY_NED (8) only, positions in LOCAL_NED only; body
  velocities rotated by the current yaw *on receipt*.  PX4 v1.12.0 rotated them by the full
  attitude (roll, pitch, yaw) instead, until PR #17958 ("mavlink: fix offboard velocity input"):
  a forward command on a pitched vehicle also climbs or descends (``attitude_rp_rad``).
- ArduCopter ``GCS_MAVLink_Copter.cpp`` ``handle_message_set_position_target_local_ned``:
  frames 1, 7, 8, 9; relative yaw in the body frames.

Pure: the vehicle state is an argument.  ENU/FLU inside, NED/FRD on the wire, converted with
:mod:`mavguide.link.frames` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.link.codec import all_finite
from mavguide.link.frames import (
    VelocitySetpoint,
    inertial_velocity_from_body,
    ned_to_enu,
    setpoint_to_command,
    wrap_angle,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from mavguide.link.modes import Flavour

__all__ = [
    "MAX_SPEED_XY_M_S", "MAX_SPEED_Z_M_S", "MC_YAWRATE_MAX_RAD_S", "Target", "clip_norm", "parse_setpoint",
]

Msg = Any  # a pymavlink MAVLink_message

MASK_POS = 0b111
MASK_VEL = 0b111 << 3
MASK_ACC = 0b111 << 6
MASK_FORCE = 1 << 9
MASK_YAW = 1 << 10
MASK_YAW_RATE = 1 << 11

MAX_SPEED_XY_M_S = 12.0  # PX4 MPC_XY_VEL_MAX
MAX_SPEED_Z_M_S = 3.0  # PX4 MPC_Z_VEL_MAX_UP
MC_YAWRATE_MAX_RAD_S = math.radians(200.0)  # PX4 MC_YAWRATE_MAX (200°/s): the vehicle's yaw-rate limit


def clip_norm(v: NDArray[np.float64], limit: float) -> NDArray[np.float64]:
    """``v`` scaled down to Euclidean norm ``limit`` if longer."""
    n = float(np.linalg.norm(v))
    return v if n <= limit or n == 0.0 else v * (limit / n)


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


def parse_setpoint(msg: Msg, flavour: Flavour, state: ArrayLike, *,
                   attitude_rp_rad: tuple[float, float] | None = None) -> Target | None:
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
    attitude_rp_rad
        PX4 v1.12.0 only: the vehicle's (roll, pitch), rad, FRD; a BODY_NED (8) velocity is then
        rotated by the full attitude R = Rz(ψ)·Ry(θ)·Rx(φ) (NED), not by ψ alone.  None: yaw only.
    """
    x = np.asarray(state, dtype=float)
    frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
    frames = (1, 8) if flavour == "px4" else (1, 7, 8, 9)
    if frame not in frames:
        return None
    psi = float(x[3])
    pos_bits, vel_bits, acc_bits = mask & MASK_POS, mask & MASK_VEL, mask & MASK_ACC
    if pos_bits not in (0, MASK_POS) or vel_bits not in (0, MASK_VEL):
        return None  # partial vectors: not simulated
    use_pos, use_vel = pos_bits == 0, vel_bits == 0
    if acc_bits != MASK_ACC:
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
        if attitude_rp_rad is not None and frame == 8:
            vel = ned_to_enu(_frd_to_ned(np.array([msg.vx, msg.vy, msg.vz], dtype=float),
                                         *attitude_rp_rad, yaw_enu_to_ned(psi)))
        vel[0:2] = clip_norm(vel[0:2], MAX_SPEED_XY_M_S)
        vel[2] = float(np.clip(vel[2], -MAX_SPEED_Z_M_S, MAX_SPEED_Z_M_S))
    yaw = yaw_rate = None
    if not mask & MASK_YAW_RATE:
        if not all_finite(msg, ("yaw_rate",)):
            return None
        yaw_rate = float(np.clip(-float(msg.yaw_rate), -MC_YAWRATE_MAX_RAD_S, MC_YAWRATE_MAX_RAD_S))
    if not mask & MASK_YAW:
        if not all_finite(msg, ("yaw",)):
            return None
        yaw = yaw_ned_to_enu(float(msg.yaw))
        if flavour == "ardupilot" and frame in (8, 9):  # relative yaw in body frames
            yaw = float(wrap_angle(psi - float(msg.yaw)))
    return Target(pos, vel, yaw, yaw_rate)


def _frd_to_ned(v_frd: NDArray[np.float64], roll: float, pitch: float, yaw_ned: float) -> NDArray[np.float64]:
    """Body FRD -> NED by the ZYX Euler angles (rad): R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw_ned), math.sin(yaw_ned))
    r = np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
    return r @ v_frd
