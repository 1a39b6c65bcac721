"""The one place where MAVLink's NED/FRD meets the paper's ENU/FLU frame.

Internal frame (the paper's): inertial ENU (x east, y north, z up), body FLU (u forward,
v left, w up), yaw ψ counter-clockwise from east.  MAVLink: inertial NED, body FRD, yaw
clockwise from north (``../shared/MAVLINK.md``).  Every conversion the daemon and the
simulator make goes through this module; ``tests/unit/test_frames.py`` pins every sign.

Yaw *errors* are wrapped with :func:`wrap_angle`; yaw *references* stay unwrapped
(:func:`unwrap_to`).  Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavguide.control.model import rotation

__all__ = [
    "VelocitySetpoint",
    "body_velocity_from_inertial",
    "body_velocity_from_ned",
    "command_to_body_ned",
    "command_to_local_ned",
    "enu_to_ned",
    "inertial_velocity_from_body",
    "ned_to_enu",
    "setpoint_to_command",
    "state_from_mavlink",
    "state_to_mavlink",
    "unwrap_to",
    "wrap_angle",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap an angle (rad) to (−π, π].

    >>> round(wrap_angle(3 * math.pi / 2), 6)
    -1.570796
    >>> wrap_angle(math.pi) == math.pi
    True
    """
    a = np.asarray(angle_rad, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    # np.mod can round a tiny negative argument up to exactly 2π, giving −π: fold it to +π
    w = np.where(w <= -np.pi, w + 2.0 * np.pi, w)
    return float(w) if w.ndim == 0 else w


def unwrap_to(angle_rad: float, near_rad: float) -> float:
    """Return ``angle_rad + 2πk`` closest to ``near_rad`` (continuous yaw reference).

    >>> round(unwrap_to(-3.1, 3.1), 4)
    3.1832
    """
    return near_rad + float(wrap_angle(angle_rad - near_rad))


def ned_to_enu(vec_ned: ArrayLike) -> NDArray[np.float64]:
    """Inertial NED vector (north, east, down) -> ENU (east, north, up). Same units."""
    v = np.asarray(vec_ned, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def enu_to_ned(vec_enu: ArrayLike) -> NDArray[np.float64]:
    """Inertial ENU vector -> NED. The map is its own inverse."""
    return ned_to_enu(vec_enu)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """MAVLink yaw (0 = north, + toward east) -> paper ψ (0 = east, + CCW), in (−π, π]."""
    return float(wrap_angle(math.pi / 2.0 - yaw_ned_rad))


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Paper ψ -> MAVLink yaw, in (−π, π]. The map is its own inverse."""
    return float(wrap_angle(math.pi / 2.0 - yaw_enu_rad))


def body_velocity_from_inertial(vel_enu_m_s: ArrayLike, yaw_enu_rad: float) -> NDArray[np.float64]:
    """Inertial ENU velocity -> heading-frame FLU velocity (u, v, w), m/s.

    u = cosψ·ẋ + sinψ·ẏ, v = −sinψ·ẋ + cosψ·ẏ, w = ż (roll and pitch neglected, as in (1)).
    """
    v = np.asarray(vel_enu_m_s, dtype=float)
    rot = rotation(yaw_enu_rad, np)  # Rᵀ(ψ) v, written element by element (no FMA: exact)
    return np.array([rot[0, 0] * v[0] + rot[1, 0] * v[1], rot[0, 1] * v[0] + rot[1, 1] * v[1], v[2]])


def body_velocity_from_ned(vel_ned_m_s: ArrayLike, yaw_ned_rad: ArrayLike) -> NDArray[np.float64]:
    """Logged NED velocities (n, 3) and MAVLink yaws (n,) -> heading-frame FLU (u, v, w) (n, 3), m/s.

    The vectorised form of ``body_velocity_from_inertial(ned_to_enu(v), yaw_ned_to_enu(yaw))``
    for log analysis: u = cos(yaw)·v_N + sin(yaw)·v_E, v = sin(yaw)·v_N − cos(yaw)·v_E, w = −v_D.
    """
    v = np.atleast_2d(np.asarray(vel_ned_m_s, dtype=float))
    yaw = np.asarray(yaw_ned_rad, dtype=float).reshape(-1)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * v[:, 0] + s * v[:, 1], s * v[:, 0] - c * v[:, 1], -v[:, 2]])


def inertial_velocity_from_body(vel_flu_m_s: ArrayLike, yaw_enu_rad: float) -> NDArray[np.float64]:
    """Heading-frame FLU velocity (u, v, w) -> inertial ENU velocity, m/s (R(ψ) of (1))."""
    b = np.asarray(vel_flu_m_s, dtype=float)
    rot = rotation(yaw_enu_rad, np)
    return np.array([rot[0, 0] * b[0] + rot[0, 1] * b[1], rot[1, 0] * b[0] + rot[1, 1] * b[1], b[2]])


def state_from_mavlink(
    pos_ned_m: ArrayLike,
    vel_ned_m_s: ArrayLike,
    yaw_ned_rad: float,
    yawspeed_frd_rad_s: float,
) -> NDArray[np.float64]:
    """LOCAL_POSITION_NED + ATTITUDE fields -> paper state x = [x, y, z, ψ, u, v, w, r].

    ``yawspeed_frd_rad_s`` is ATTITUDE.yawspeed, a body FRD rate; with roll and pitch
    neglected it equals the NED Euler yaw rate, and r (ENU, CCW) is its negative.
    """
    psi = yaw_ned_to_enu(yaw_ned_rad)
    pos = ned_to_enu(pos_ned_m)
    vel_b = body_velocity_from_inertial(ned_to_enu(vel_ned_m_s), psi)
    return np.array([pos[0], pos[1], pos[2], psi, vel_b[0], vel_b[1], vel_b[2], -yawspeed_frd_rad_s])


class MavlinkKinematics(NamedTuple):
    """What a vehicle reports: LOCAL_POSITION_NED and ATTITUDE fields (m, m/s, rad, rad/s)."""

    pos_ned_m: NDArray[np.float64]
    vel_ned_m_s: NDArray[np.float64]
    yaw_ned_rad: float
    yawspeed_frd_rad_s: float


def state_to_mavlink(state: ArrayLike) -> MavlinkKinematics:
    """Paper state x (ENU/FLU) -> the NED/FRD quantities a vehicle reports. Inverse of
    :func:`state_from_mavlink`."""
    x = np.asarray(state, dtype=float)
    vel_enu = inertial_velocity_from_body(x[4:7], float(x[3]))
    return MavlinkKinematics(
        pos_ned_m=enu_to_ned(x[0:3]),
        vel_ned_m_s=enu_to_ned(vel_enu),
        yaw_ned_rad=yaw_enu_to_ned(float(x[3])),
        yawspeed_frd_rad_s=-float(x[7]),
    )


class VelocitySetpoint(NamedTuple):
    """SET_POSITION_TARGET_LOCAL_NED velocity fields: m/s in ``frame``, yaw rate rad/s (NED, CW+)."""

    frame: int
    vx: float
    vy: float
    vz: float
    yaw_rate: float


def command_to_body_ned(cmd: ArrayLike) -> VelocitySetpoint:
    """Paper input u = [u_x, u_y, u_z, u_ψ] (FLU, z up, CCW) -> MAV_FRAME_BODY_NED setpoint.

    vx = u_x, vy = −u_y, vz = −u_z, yaw_rate = −u_ψ.
    """
    u = np.asarray(cmd, dtype=float)
    return VelocitySetpoint(MAV_FRAME_BODY_NED, float(u[0]), -float(u[1]), -float(u[2]), -float(u[3]))


def command_to_local_ned(cmd: ArrayLike, yaw_enu_rad: float) -> VelocitySetpoint:
    """Paper input u -> MAV_FRAME_LOCAL_NED setpoint, rotated by the service's ψ estimate.

    v_N = u_x·sinψ + u_y·cosψ, v_E = u_x·cosψ − u_y·sinψ, v_D = −u_z, yaw_rate = −u_ψ.
    """
    u = np.asarray(cmd, dtype=float)
    rot = rotation(yaw_enu_rad, np)  # ENU = R(ψ) u, then N = ENU y, E = ENU x
    return VelocitySetpoint(
        MAV_FRAME_LOCAL_NED,
        float(rot[1, 0] * u[0] + rot[1, 1] * u[1]),
        float(rot[0, 0] * u[0] + rot[0, 1] * u[1]),
        -float(u[2]),
        -float(u[3]),
    )


def setpoint_to_command(sp: VelocitySetpoint, yaw_enu_rad: float) -> NDArray[np.float64]:
    """A received velocity setpoint -> paper input u, as the vehicle applies it.

    ``yaw_enu_rad`` is the vehicle's own current yaw: BODY_NED (8, and ArduCopter's 9)
    velocities are rotated by it, as PX4 and ArduCopter do; LOCAL_NED (1, and 7) velocities
    are inertial and rotated into the heading frame. Raises ``ValueError`` for other frames.
    """
    if sp.frame in (MAV_FRAME_BODY_NED, 9):
        return np.array([sp.vx, -sp.vy, -sp.vz, -sp.yaw_rate], dtype=float)
    if sp.frame in (MAV_FRAME_LOCAL_NED, 7):
        vel_b = body_velocity_from_inertial(ned_to_enu([sp.vx, sp.vy, sp.vz]), yaw_enu_rad)
        return np.array([vel_b[0], vel_b[1], vel_b[2], -sp.yaw_rate], dtype=float)
    raise ValueError(f"unsupported MAV_FRAME {sp.frame} for a velocity setpoint")
