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
    "state_from_mavlink_fields",
    "state_to_mavlink",
    "unwrap_to",
    "wrap_angle",
    "wrap_angle_float",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8


def wrap_angle(angle_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap an angle to (−π, π].

    Parameters
    ----------
    angle_rad : array_like
        Angle or angles (rad), any frame.

    Returns
    -------
    float or ndarray
        The same angle(s) in (−π, π] (rad); a float for a scalar input.

    Examples
    --------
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
    """The angle ``angle_rad + 2πk`` closest to ``near_rad``: a continuous yaw reference.

    Parameters
    ----------
    angle_rad : float
        Angle (rad), e.g. a wrapped yaw.
    near_rad : float
        Angle (rad) to continue from, e.g. the previous unwrapped yaw.

    Returns
    -------
    float
        ``angle_rad`` shifted by a whole number of turns, within π of ``near_rad`` (rad).

    Examples
    --------
    >>> round(unwrap_to(-3.1, 3.1), 4)
    3.1832
    """
    return near_rad + float(wrap_angle(angle_rad - near_rad))


def ned_to_enu(vec_ned: ArrayLike) -> NDArray[np.float64]:
    """Inertial NED vector -> ENU: x_enu = y_ned, y_enu = x_ned, z_enu = −z_ned.

    Parameters
    ----------
    vec_ned : array_like, shape (3,)
        (north, east, down), any unit (m for positions, m/s for velocities).

    Returns
    -------
    ndarray, shape (3,)
        (east, north, up), same unit. The map is its own inverse (:func:`enu_to_ned`).
    """
    v = np.asarray(vec_ned, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def enu_to_ned(vec_enu: ArrayLike) -> NDArray[np.float64]:
    """Inertial ENU vector -> NED; the same map as :func:`ned_to_enu` (its own inverse).

    Parameters
    ----------
    vec_enu : array_like, shape (3,)
        (east, north, up), any unit.

    Returns
    -------
    ndarray, shape (3,)
        (north, east, down), same unit.
    """
    return ned_to_enu(vec_enu)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """MAVLink yaw -> the paper's ψ: ψ = wrap(π/2 − yaw).

    Parameters
    ----------
    yaw_ned_rad : float
        Yaw as MAVLink reports it (rad): 0 = north, positive toward east (clockwise from above).

    Returns
    -------
    float
        ψ (rad) in (−π, π]: 0 = east, positive counter-clockwise (ENU).
    """
    return wrap_angle_float(math.pi / 2.0 - float(yaw_ned_rad))


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """The paper's ψ -> MAVLink yaw; the same map as :func:`yaw_ned_to_enu` (its own inverse).

    Parameters
    ----------
    yaw_enu_rad : float
        ψ (rad): 0 = east, positive counter-clockwise.

    Returns
    -------
    float
        Yaw (rad) in (−π, π]: 0 = north, positive toward east.
    """
    return wrap_angle_float(math.pi / 2.0 - float(yaw_enu_rad))


def body_velocity_from_inertial(vel_enu_m_s: ArrayLike, yaw_enu_rad: float) -> NDArray[np.float64]:
    """Inertial velocity -> heading-frame body velocity: Rᵀ(ψ) of (1).

    u = cosψ·ẋ + sinψ·ẏ, v = −sinψ·ẋ + cosψ·ẏ, w = ż (roll and pitch neglected, as in (1)).

    Parameters
    ----------
    vel_enu_m_s : array_like, shape (3,)
        Inertial velocity (ẋ, ẏ, ż), ENU, m/s.
    yaw_enu_rad : float
        ψ (rad), ENU, counter-clockwise from east.

    Returns
    -------
    ndarray, shape (3,)
        (u, v, w), FLU in the heading frame (forward, left, up), m/s.
    """
    v = np.asarray(vel_enu_m_s, dtype=float)
    rot = rotation(yaw_enu_rad, np)  # Rᵀ(ψ) v, written element by element (no FMA: exact)
    return np.array([rot[0, 0] * v[0] + rot[1, 0] * v[1], rot[0, 1] * v[0] + rot[1, 1] * v[1], v[2]])


def body_velocity_from_ned(vel_ned_m_s: ArrayLike, yaw_ned_rad: ArrayLike) -> NDArray[np.float64]:
    """Logged NED velocities and MAVLink yaws -> heading-frame FLU velocities, vectorised.

    The vectorised form of ``body_velocity_from_inertial(ned_to_enu(v), yaw_ned_to_enu(yaw))`` for
    log analysis: u = cos(yaw)·v_N + sin(yaw)·v_E, v = sin(yaw)·v_N − cos(yaw)·v_E, w = −v_D.

    Parameters
    ----------
    vel_ned_m_s : array_like, shape (n, 3)
        (v_N, v_E, v_D) per sample, m/s (LOCAL_POSITION_NED vx, vy, vz).
    yaw_ned_rad : array_like, shape (n,)
        MAVLink yaw per sample (rad, 0 = north, positive toward east).

    Returns
    -------
    ndarray, shape (n, 3)
        (u, v, w) per sample, FLU, m/s.
    """
    v = np.atleast_2d(np.asarray(vel_ned_m_s, dtype=float))
    yaw = np.asarray(yaw_ned_rad, dtype=float).reshape(-1)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * v[:, 0] + s * v[:, 1], s * v[:, 0] - c * v[:, 1], -v[:, 2]])


def inertial_velocity_from_body(vel_flu_m_s: ArrayLike, yaw_enu_rad: float) -> NDArray[np.float64]:
    """Heading-frame body velocity -> inertial velocity: R(ψ) of (1).

    Parameters
    ----------
    vel_flu_m_s : array_like, shape (3,)
        (u, v, w), FLU (forward, left, up), m/s.
    yaw_enu_rad : float
        ψ (rad), ENU, counter-clockwise from east.

    Returns
    -------
    ndarray, shape (3,)
        (ẋ, ẏ, ż), ENU, m/s. Inverse of :func:`body_velocity_from_inertial`.
    """
    b = np.asarray(vel_flu_m_s, dtype=float)
    rot = rotation(yaw_enu_rad, np)
    return np.array([rot[0, 0] * b[0] + rot[0, 1] * b[1], rot[1, 0] * b[0] + rot[1, 1] * b[1], b[2]])


def state_from_mavlink(
    pos_ned_m: ArrayLike,
    vel_ned_m_s: ArrayLike,
    yaw_ned_rad: float,
    yawspeed_frd_rad_s: float,
) -> NDArray[np.float64]:
    """LOCAL_POSITION_NED and ATTITUDE fields -> the paper's state x.

    Parameters
    ----------
    pos_ned_m : array_like, shape (3,)
        LOCAL_POSITION_NED x, y, z (m, NED, relative to the estimator's origin).
    vel_ned_m_s : array_like, shape (3,)
        LOCAL_POSITION_NED vx, vy, vz (m/s, NED).
    yaw_ned_rad : float
        ATTITUDE.yaw (rad, 0 = north, positive toward east).
    yawspeed_frd_rad_s : float
        ATTITUDE.yawspeed (rad/s), a body FRD rate; with roll and pitch neglected it equals the NED
        Euler yaw rate, and r (ENU, counter-clockwise) is its negative.

    Returns
    -------
    ndarray, shape (8,)
        x = [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU heading-frame
        velocity (m/s), yaw rate (rad/s, CCW).
    """
    psi = yaw_ned_to_enu(yaw_ned_rad)
    pos = ned_to_enu(pos_ned_m)
    vel_b = body_velocity_from_inertial(ned_to_enu(vel_ned_m_s), psi)
    return np.array([pos[0], pos[1], pos[2], psi, vel_b[0], vel_b[1], vel_b[2], -yawspeed_frd_rad_s])


def wrap_angle_float(angle_rad: float) -> float:
    """:func:`wrap_angle` of one float on plain floats (Python's ``%`` is ``np.mod``: the same
    remainder and sign rule), bitwise the same value; about a tenth of the array form's cost.

    >>> wrap_angle_float(3 * math.pi / 2) == wrap_angle(3 * math.pi / 2)
    True
    """
    w = math.pi - (math.pi - angle_rad) % (2.0 * math.pi)
    return w + 2.0 * math.pi if w <= -math.pi else w


def state_from_mavlink_fields(x_ned_m: float, y_ned_m: float, z_ned_m: float, vx_ned_m_s: float,
                              vy_ned_m_s: float, vz_ned_m_s: float, yaw_ned_rad: float,
                              yawspeed_frd_rad_s: float) -> list[float]:
    """:func:`state_from_mavlink` of one sample's fields on plain floats, the same arithmetic
    operation for operation (the daemon builds a state from every 100 Hz telemetry sample; the
    array form's numpy calls were most of its cost).  ``tests/unit/test_frames.py`` pins the two
    to each other (bitwise on a machine whose numpy cos/sin are libm's).

    Returns
    -------
    list of 8 floats
        x = [x, y, z, ψ, u, v, w, r]: ENU position (m), ψ (rad, CCW from east), FLU heading-frame
        velocity (m/s), yaw rate (rad/s, CCW).
    """
    psi = wrap_angle_float(math.pi / 2.0 - yaw_ned_rad)
    c, s = math.cos(psi), math.sin(psi)
    ve, vn, vu = vy_ned_m_s, vx_ned_m_s, -vz_ned_m_s  # ned_to_enu
    # Rᵀ(ψ) v as body_velocity_from_inertial writes it: rot[0,0]·v0 + rot[1,0]·v1, rot[0,1]·v0 + rot[1,1]·v1
    return [y_ned_m, x_ned_m, -z_ned_m, psi, c * ve + s * vn, -s * ve + c * vn, vu, -yawspeed_frd_rad_s]


class MavlinkKinematics(NamedTuple):
    """What a vehicle reports, in MAVLink's frames: LOCAL_POSITION_NED and ATTITUDE fields.

    ``pos_ned_m`` (3,) m and ``vel_ned_m_s`` (3,) m/s, NED; ``yaw_ned_rad`` rad, 0 = north, positive
    toward east; ``yawspeed_frd_rad_s`` rad/s, the FRD body yaw rate.
    """

    pos_ned_m: NDArray[np.float64]
    vel_ned_m_s: NDArray[np.float64]
    yaw_ned_rad: float
    yawspeed_frd_rad_s: float


def state_to_mavlink(state: ArrayLike) -> MavlinkKinematics:
    """The paper's state x -> the NED/FRD quantities a vehicle reports.

    Inverse of :func:`state_from_mavlink` (what the simulator sends).

    Parameters
    ----------
    state : array_like, shape (8,)
        x = [x, y, z, ψ, u, v, w, r], ENU/FLU, SI units.

    Returns
    -------
    MavlinkKinematics
        Position and velocity NED, yaw (0 = north, CW positive), FRD yaw rate.
    """
    x = np.asarray(state, dtype=float)
    vel_enu = inertial_velocity_from_body(x[4:7], float(x[3]))
    return MavlinkKinematics(
        pos_ned_m=enu_to_ned(x[0:3]),
        vel_ned_m_s=enu_to_ned(vel_enu),
        yaw_ned_rad=yaw_enu_to_ned(float(x[3])),
        yawspeed_frd_rad_s=-float(x[7]),
    )


class VelocitySetpoint(NamedTuple):
    """The velocity fields of a SET_POSITION_TARGET_LOCAL_NED.

    ``frame`` is MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_BODY_NED (8); ``vx``, ``vy``, ``vz`` (m/s) are
    NED axes (BODY_NED: forward, right, down, rotated by yaw only); ``yaw_rate`` (rad/s) is positive
    clockwise seen from above.
    """

    frame: int
    vx: float
    vy: float
    vz: float
    yaw_rate: float


def command_to_body_ned(cmd: ArrayLike) -> VelocitySetpoint:
    """The paper's command -> a MAV_FRAME_BODY_NED (8) velocity setpoint.

    vx = u_x, vy = −u_y, vz = −u_z, yaw_rate = −u_ψ. Both PX4 and ArduCopter rotate BODY_NED
    velocity by the vehicle's own current yaw only, so no yaw estimate is needed here.

    Parameters
    ----------
    cmd : array_like, shape (4,)
        u = [u_x, u_y, u_z, u_ψ]: FLU velocity command (m/s; forward, left, up) and yaw-rate
        command (rad/s, counter-clockwise).

    Returns
    -------
    VelocitySetpoint
        Frame 8, velocities m/s (forward, right, down), yaw rate rad/s (clockwise).
    """
    u = np.asarray(cmd, dtype=float)
    return VelocitySetpoint(MAV_FRAME_BODY_NED, float(u[0]), -float(u[1]), -float(u[2]), -float(u[3]))


def command_to_local_ned(cmd: ArrayLike, yaw_enu_rad: float) -> VelocitySetpoint:
    """The paper's command -> a MAV_FRAME_LOCAL_NED (1) velocity setpoint.

    v_N = u_x·sinψ + u_y·cosψ, v_E = u_x·cosψ − u_y·sinψ, v_D = −u_z, yaw_rate = −u_ψ.

    Parameters
    ----------
    cmd : array_like, shape (4,)
        u = [u_x, u_y, u_z, u_ψ], FLU (m/s) and yaw rate (rad/s, counter-clockwise).
    yaw_enu_rad : float
        The daemon's estimate of ψ (rad, ENU): the rotation uses it, so a stale estimate rotates
        the command wrongly (BODY_NED does not have this problem).

    Returns
    -------
    VelocitySetpoint
        Frame 1, NED velocities (m/s), yaw rate (rad/s, clockwise).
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
    """A received velocity setpoint -> the paper's command, as the vehicle applies it.

    Parameters
    ----------
    sp : VelocitySetpoint
        The setpoint's frame and fields.
    yaw_enu_rad : float
        The vehicle's own current ψ (rad, ENU). BODY_NED (8, and ArduCopter's 9) velocities are
        rotated by it, as PX4 and ArduCopter do; LOCAL_NED (1, and 7) velocities are inertial and
        rotated into the heading frame.

    Returns
    -------
    ndarray, shape (4,)
        u = [u_x, u_y, u_z, u_ψ], FLU (m/s) and yaw rate (rad/s, counter-clockwise).

    Raises
    ------
    ValueError
        For any other frame.
    """
    if sp.frame in (MAV_FRAME_BODY_NED, 9):
        return np.array([sp.vx, -sp.vy, -sp.vz, -sp.yaw_rate], dtype=float)
    if sp.frame in (MAV_FRAME_LOCAL_NED, 7):
        vel_b = body_velocity_from_inertial(ned_to_enu([sp.vx, sp.vy, sp.vz]), yaw_enu_rad)
        return np.array([vel_b[0], vel_b[1], vel_b[2], -sp.yaw_rate], dtype=float)
    raise ValueError(f"unsupported MAV_FRAME {sp.frame} for a velocity setpoint")
