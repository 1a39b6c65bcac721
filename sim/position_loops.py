"""The simulated autopilot's own position and velocity loops: what each mode flies (pure).

A crude stand-in for PX4 ``mc_pos_control`` / ArduPilot ``AC_PosControl``: a P loop to a point
(gain ``[sim] hold_gain``, speed limit ``max_speed_m_s``) and the companion's targets as PX4
OFFBOARD and ArduCopter GUIDED fly them.  Everything is inertial ENU (m, m/s), yaw CCW (rad).

- ArduCopter ``mode_guided.cpp``: after GUID_TIMEOUT without a new velocity target the velocity
  and yaw-rate targets go to zero (the vehicle hovers, still in GUIDED); with both yaw bits
  set in the type_mask the copter turns to face its direction of travel.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mavguide.config import SimConfig
from mavguide.link.frames import wrap_angle
from mavguide.link.modes import Flavour
from mavguide_sim.setpoints import MC_YAWRATE_MAX_RAD_S, Target, clip_norm

__all__ = ["YAW_GAIN", "to_point", "track"]

YAW_GAIN = 2.0  # 1/s, yaw-angle targets


def to_point(cfg: SimConfig, p: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Velocity (3,) ENU m/s toward point ``p`` (3,) from state x (8,): P loop, speed-limited."""
    return clip_norm(cfg.hold_gain * (p - x[0:3]), cfg.max_speed_m_s)


def track(
    cfg: SimConfig,
    flavour: Flavour,
    target: Target | None,
    target_age_s: float,
    hold_pos: NDArray[np.float64],
    x: NDArray[np.float64],
) -> tuple[NDArray[np.float64], float]:
    """(velocity (3,) ENU m/s, yaw rate rad/s CCW) flying ``target`` set ``target_age_s`` ago.

    No target: hold ``hold_pos`` (PX4 cannot be in OFFBOARD without one; ArduCopter's GUIDED
    init stops the vehicle).
    """
    if target is None:
        return to_point(cfg, hold_pos, x), 0.0
    psi = float(x[3])
    if flavour == "ardupilot" and target.pos_enu_m is None and target_age_s > cfg.guided_timeout_s:
        return np.zeros(3), 0.0  # GUID_TIMEOUT: velocity and yaw-rate targets -> 0
    vel = np.zeros(3) if target.vel_enu_m_s is None else target.vel_enu_m_s.copy()
    if target.pos_enu_m is not None:
        vel = vel + to_point(cfg, target.pos_enu_m, x)
    if target.yaw_rate_enu_rad_s is not None:
        r = target.yaw_rate_enu_rad_s
    elif target.yaw_enu_rad is not None:
        r = YAW_GAIN * float(wrap_angle(target.yaw_enu_rad - psi))
    elif flavour == "ardupilot" and float(np.linalg.norm(vel[0:2])) > 0.3:
        r = YAW_GAIN * float(wrap_angle(math.atan2(vel[1], vel[0]) - psi))
    else:
        r = 0.0
    return vel, float(np.clip(r, -MC_YAWRATE_MAX_RAD_S, MC_YAWRATE_MAX_RAD_S))
