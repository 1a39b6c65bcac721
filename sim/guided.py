"""ArduCopter GUIDED velocity control: kinematic shaping and the position controller (pure).

A velocity target in GUIDED does not reach the motors as it is.  ``ModeGuided::velaccel_control_run``
(``ArduCopter/mode_guided.cpp``) hands it to ``AC_PosControl::input_vel_accel_NE_cm`` /
``input_vel_accel_U_cm`` (``libraries/AC_AttitudeControl/AC_PosControl.cpp``), which

1. moves the *desired* kinematic state forward (``update_pos_vel_accel_xy``: p_d += v_d dt + a_d dt²/2,
   v_d += a_d dt; ``libraries/AP_Math/control.cpp``);
2. shapes the desired acceleration toward the target velocity (``shape_vel_accel_xy``): a square-root
   controller on the velocity error with gain jerk_max / accel_max and second-order limit jerk_max,
   limited to accel_max (WPNAV_ACCEL, 2.5 m/s² since 4.1, 1.0 before; WPNAV_ACCEL_Z 1.0 m/s²
   vertically), then slewed at most jerk_max (PSC_JERK_XY, PSC_JERK_Z: 5 m/s³) per second
   (``shape_accel_xy``);
3. runs the position controller (``update_NE_controller``): the position error p_d − p through a
   square-root P controller (PSC_POSXY_P = PSC_POSZ_P = 1.0, second-order limit the acceleration
   limit) plus the desired velocity is the velocity target; the error is first limited to what
   that controller can turn into its speed limit (``AC_P_2D::update_all``: ``_error.limit_length(
   _error_max)`` moves the target to within it; ``_error_max = inv_sqrt_controller(speed, kP,
   accel)`` from ``set_max_speed_accel_NE_cm(WPNAV_SPEED, WPNAV_ACCEL)`` in
   ``ModeGuided::velaccel_control_start``: 21.25 m at 10 m/s and 2.5 m/s²; vertically ``AC_P_1D``
   with WPNAV_SPEED_UP 2.5 / WPNAV_SPEED_DN 1.5 m/s and WPNAV_ACCEL_Z: 3.6 m up, 1.6 m down); the
   horizontal velocity PID has an integrator (PSC_VELXY_I = 1.0 against PSC_VELXY_P = 2.0) on the
   measured *ground* velocity, the vertical one sits in the acceleration loop (PSC_ACCZ_I).

So the copter flies the integral of the shaped velocity: it holds that integrated position against
wind and against its own gain error, and after GUID_TIMEOUT (``velaccel_control_run``: "set velocity
to zero and stop rotating if no updates received", target velocity and acceleration zeroed) it
brakes, jerk-limited, and flies back to where the shaped path stopped: a vehicle that lagged its
targets (a gust it could not hold, a stale hold after the daemon's own estimate was off) goes back
by the whole lag, up to the error limit of 3.  GUID_OPTIONS bit 4 (DoNotStabilizePositionXY) zeroes the
position error every cycle (``stop_pos_NE_stabilisation``: the wind pushes again); bit 5
(DoNotStabilizeVelocityXY) also zeroes the velocity error (``stop_vel_NE_stabilisation``): modelled
like bit 4 plus no integrator.  Entering the velocity sub-mode (``velaccel_control_start`` ->
``pva_control_start`` -> ``init_NE_controller``) starts the desired state at the current position and
velocity with zero acceleration.  Yaw rate targets are slewed at ATC_ACCEL_Y_MAX (27000 cdeg/s²,
``AC_AttitudeControl::input_euler_rate_yaw_euler_angle_pitch_bf_roll`` input shaping).

Simplifications (the simulator's truth model is a first-order velocity response, the paper's (3)):
the velocity target plus the integrator and the acceleration feed-forward (a_d over the velocity
loop's P gain) is the command the truth vehicle's first-order response follows (it stands for
ArduCopter's velocity PID, attitude controller and airframe together);
``limit_accel_corner_xy`` (braking priority at corners) is a plain length limit; the over-speed gain
and the lean-angle limit are not modelled.  Frames: inertial ENU (m, m/s, m/s², z up), yaw CCW (rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["GUID_OPTION_NO_POS_XY", "GUID_OPTION_NO_VEL_XY", "GuidedLimits", "GuidedVelocityControl",
           "inv_sqrt_controller", "sqrt_controller", "sqrt_controller_accel", "sqrt_controller_xy"]

#: GUID_OPTIONS bits (``ArduCopter/mode.h`` ``ModeGuided::Option``)
GUID_OPTION_NO_POS_XY = 1 << 4  # DoNotStabilizePositionXY
GUID_OPTION_NO_VEL_XY = 1 << 5  # DoNotStabilizeVelocityXY
#: PSC_VELXY_I / PSC_VELXY_P of the Copter defaults (1.0 / 2.0): the integrator's rate on the
#: velocity error, expressed on the velocity command (1/s)
VEL_XY_I_PER_S = 0.5
#: PSC_VELXY_IMAX 1000 cm/s² over PSC_VELXY_P 2.0, on the velocity command (m/s)
VEL_XY_IMAX_M_S = 5.0
#: vertically the integrator sits in the acceleration loop (PSC_ACCZ_I 1.0 against PSC_ACCZ_P 0.5;
#: PSC_VELZ_I is 0): it makes the climb rate the target's whatever the hover throttle; on the
#: velocity command an integrator at PSC_ACCZ_I / PSC_ACCZ_P = 2/s (an approximation of that loop)
VEL_Z_I_PER_S = 2.0
VEL_Z_IMAX_M_S = 2.5
#: the desired acceleration is fed forward (``_accel_target = PID + _accel_desired``); on the velocity
#: command it enters as a_d / P of the velocity loop: PSC_VELXY_P 2.0, PSC_VELZ_P 5.0 (s)
ACCEL_FF_S = (0.5, 0.5, 0.2)


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt_s: float) -> float:
    """The square-root controller of ``AP_Math/control.cpp``: linear (``p``·error) near zero,
    √(2·lim·(|e| − lim/(2p²))) beyond lim/p², so that the output's rate stays within ``second_ord_lim``;
    clipped to |error| / dt (no overshoot within one step)."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error)
    else:
        linear = second_ord_lim / (p * p)
        if abs(error) > linear:
            rate = math.copysign(math.sqrt(2.0 * second_ord_lim * (abs(error) - 0.5 * linear)), error)
        else:
            rate = error * p
    if dt_s > 0.0:
        bound = abs(error) / dt_s
        rate = min(max(rate, -bound), bound)
    return rate


def inv_sqrt_controller(output: float, p: float, d_max: float) -> float:
    """The error :func:`sqrt_controller` needs for ``output`` (``AP_Math/control.cpp``
    ``inv_sqrt_controller``): output / p in the linear region, d_max / (2p²) + output² / (2 d_max)
    beyond it."""
    if d_max > 0.0 and p == 0.0:
        return output * output / (2.0 * d_max)
    if d_max <= 0.0 and p != 0.0:
        return output / p
    if d_max <= 0.0 and p == 0.0:
        return 0.0
    linear_velocity = d_max / p
    if abs(output) < linear_velocity:
        return output / p
    return d_max / (2.0 * p * p) + output * output / (2.0 * d_max)


def sqrt_controller_accel(error: float, rate_cmd: float, rate_state: float, p: float,
                          second_ord_lim: float) -> float:
    """The rate of change the square-root controller's output will have (``AP_Math/control.cpp``
    ``sqrt_controller_accel``): −p·rate_state in the linear region, −(lim/|rate_cmd|)·rate_state in
    the square-root one, 0 when moving away from the target."""
    if rate_cmd * rate_state <= 0.0:
        return 0.0
    if second_ord_lim <= 0.0:
        return -p * rate_state
    if p <= 0.0 or abs(error) > second_ord_lim / (p * p):
        return 0.0 if rate_cmd == 0.0 else -(second_ord_lim / abs(rate_cmd)) * rate_state
    return -p * rate_state


def sqrt_controller_xy(error: NDArray[np.float64], p: float, second_ord_lim: float,
                       dt_s: float) -> NDArray[np.float64]:
    """:func:`sqrt_controller` on the length of a 2-vector, in its direction."""
    n = float(np.hypot(error[0], error[1]))
    if n == 0.0:
        return np.zeros(2)
    return error * (sqrt_controller(n, p, second_ord_lim, dt_s) / n)


def _limit_length(v: NDArray[np.float64], limit: float) -> NDArray[np.float64]:
    n = float(np.hypot(v[0], v[1]))
    return v if n <= limit or n == 0.0 else v * (limit / n)


@dataclass(frozen=True, slots=True)
class GuidedLimits:
    """The parameters of the shaping and the position controller (SI units)."""

    accel_xy_m_s2: float = 2.5     # WPNAV_ACCEL (1.0 before 4.1)
    jerk_xy_m_s3: float = 5.0      # PSC_JERK_XY
    accel_z_m_s2: float = 1.0      # WPNAV_ACCEL_Z
    jerk_z_m_s3: float = 5.0       # PSC_JERK_Z
    pos_p: float = 1.0             # PSC_POSXY_P, PSC_POSZ_P (1/s)
    yaw_accel_rad_s2: float = math.radians(270.0)  # ATC_ACCEL_Y_MAX 27000 cdeg/s²
    options: int = 0               # GUID_OPTIONS
    speed_xy_m_s: float = 10.0     # WPNAV_SPEED (1000 cm/s): the position error limit's speed
    speed_up_m_s: float = 2.5      # WPNAV_SPEED_UP
    speed_down_m_s: float = 1.5    # WPNAV_SPEED_DN

    def error_max_xy_m(self) -> float:
        """``AC_P_2D`` ``_error_max``: ``inv_sqrt_controller(WPNAV_SPEED, PSC_POSXY_P, WPNAV_ACCEL)`` (m)."""
        return inv_sqrt_controller(self.speed_xy_m_s, self.pos_p, self.accel_xy_m_s2)

    def error_max_z_m(self) -> tuple[float, float]:
        """``AC_P_1D`` error limits (down, up) (m, both > 0) from WPNAV_SPEED_DN / _UP and WPNAV_ACCEL_Z."""
        return (inv_sqrt_controller(self.speed_down_m_s, self.pos_p, self.accel_z_m_s2),
                inv_sqrt_controller(self.speed_up_m_s, self.pos_p, self.accel_z_m_s2))


class GuidedVelocityControl:
    """The desired kinematic state (p_d, v_d, a_d), the integrator and the yaw-rate slew of one
    GUIDED velocity sub-mode; :meth:`step` once per autopilot cycle."""

    def __init__(self, limits: GuidedLimits) -> None:
        self.limits = limits
        self.active = False
        self.pos_d = np.zeros(3)
        self.vel_d = np.zeros(3)
        self.acc_d = np.zeros(3)
        self.integ_xy = np.zeros(2)
        self.integ_z = 0.0
        self.yaw_rate_d = 0.0

    def start(self, pos_enu_m: ArrayLike, vel_enu_m_s: ArrayLike, yaw_rate_rad_s: float) -> None:
        """``init_NE_controller`` / ``init_U_controller``: desired state = the current one, a_d = 0."""
        self.pos_d = np.asarray(pos_enu_m, dtype=float).reshape(3).copy()
        self.vel_d = np.asarray(vel_enu_m_s, dtype=float).reshape(3).copy()
        self.acc_d = np.zeros(3)
        self.integ_xy = np.zeros(2)
        self.integ_z = 0.0
        self.yaw_rate_d = float(yaw_rate_rad_s)
        self.active = True

    def shift(self, delta_enu_m: ArrayLike) -> None:
        """An EKF position reset moved the frame by Δ (3,): the desired position moves with it
        (``AC_PosControl::handle_ekf_xy_reset`` / ``handle_ekf_z_reset``)."""
        self.pos_d = self.pos_d + np.asarray(delta_enu_m, dtype=float).reshape(3)

    def step(
        self,
        vel_target_enu_m_s: ArrayLike,
        yaw_rate_target_rad_s: float,
        pos_enu_m: ArrayLike,
        vel_ground_enu_m_s: ArrayLike,
        dt_s: float,
        *,
        alt_target_m: float | None = None,
        climb_max_m_s: float = math.inf,
    ) -> tuple[NDArray[np.float64], float]:
        """One cycle of ``dt_s`` toward the velocity target (3,) ENU m/s and yaw-rate target (rad/s,
        CCW) given the estimated position (3,) and ground velocity (3,); returns (velocity command
        (3,) ENU m/s, yaw-rate command rad/s) for the vehicle's inner loops.

        With ``alt_target_m`` the vertical axis flies to that altitude instead (z, ENU m; the
        takeoff: ``input_pos_vel_accel_D_m`` -> ``shape_pos_vel_accel``), the correction velocity
        capped at ``climb_max_m_s``."""
        lim = self.limits
        v_in = np.asarray(vel_target_enu_m_s, dtype=float).reshape(3)
        pos = np.asarray(pos_enu_m, dtype=float).reshape(3)
        vel = np.asarray(vel_ground_enu_m_s, dtype=float).reshape(3)
        no_vel = bool(lim.options & GUID_OPTION_NO_VEL_XY)
        no_pos = no_vel or bool(lim.options & GUID_OPTION_NO_POS_XY)
        if dt_s > 0.0:
            # update_pos_vel_accel_xy / update_pos_vel_accel: the desired state moves on
            self.pos_d = self.pos_d + self.vel_d * dt_s + 0.5 * self.acc_d * dt_s * dt_s
            self.vel_d = self.vel_d + self.acc_d * dt_s
            # shape_vel_accel_xy: sqrt controller on the velocity error, accel limit, jerk slew
            kpa = lim.jerk_xy_m_s3 / lim.accel_xy_m_s2
            a_xy = sqrt_controller_xy(v_in[0:2] - self.vel_d[0:2], kpa, lim.jerk_xy_m_s3, dt_s)
            a_xy = _limit_length(a_xy, lim.accel_xy_m_s2)
            self.acc_d[0:2] = self.acc_d[0:2] + _limit_length(a_xy - self.acc_d[0:2], lim.jerk_xy_m_s3 * dt_s)
            kpz = lim.jerk_z_m_s3 / lim.accel_z_m_s2
            if alt_target_m is None:
                # shape_vel_accel (vertical): the same with WPNAV_ACCEL_Z and PSC_JERK_Z
                a_z = sqrt_controller(float(v_in[2] - self.vel_d[2]), kpz, lim.jerk_z_m_s3, dt_s)
            else:
                # shape_pos_vel_accel: a velocity correction from the position error (sqrt, gain
                # k_v = jerk / accel, limit accel) biased by the rate it will change at
                # (sqrt_controller_accel), capped, then the acceleration k_v·(v_t − v_d)
                err = alt_target_m - float(self.pos_d[2])
                v_corr = sqrt_controller(err, kpz, lim.accel_z_m_s2, dt_s)
                bias = sqrt_controller_accel(err, v_corr, float(self.vel_d[2]), kpz, lim.accel_z_m_s2)
                v_corr += bias / kpz
                v_corr = min(v_corr, climb_max_m_s)
                a_z = (v_corr - float(self.vel_d[2])) * kpz
            a_z = min(max(a_z, -lim.accel_z_m_s2), lim.accel_z_m_s2)
            step_z = lim.jerk_z_m_s3 * dt_s
            self.acc_d[2] += min(max(a_z - self.acc_d[2], -step_z), step_z)
            # ATC_ACCEL_Y_MAX: the yaw-rate target is slewed
            step_r = lim.yaw_accel_rad_s2 * dt_s
            self.yaw_rate_d += min(max(yaw_rate_target_rad_s - self.yaw_rate_d, -step_r), step_r)
        if no_pos:  # stop_pos_NE_stabilisation: position target = the estimate
            self.pos_d[0:2] = pos[0:2]
        if no_vel:  # stop_vel_NE_stabilisation: velocity target = the estimate
            self.vel_d[0:2] = vel[0:2]
        # AC_P_2D / AC_P_1D update_all: the error limited, the target moved to within it
        err_xy = _limit_length(self.pos_d[0:2] - pos[0:2], lim.error_max_xy_m())
        self.pos_d[0:2] = pos[0:2] + err_xy
        down, up = lim.error_max_z_m()
        self.pos_d[2] = min(max(float(self.pos_d[2]), float(pos[2]) - down), float(pos[2]) + up)
        # update_NE_controller / update_U_controller: position P (sqrt) + desired velocity
        corr_xy = sqrt_controller_xy(self.pos_d[0:2] - pos[0:2], lim.pos_p, lim.accel_xy_m_s2, dt_s)
        corr_z = sqrt_controller(float(self.pos_d[2] - pos[2]), lim.pos_p, lim.accel_z_m_s2, dt_s)
        vel_t = self.vel_d + np.array([corr_xy[0], corr_xy[1], corr_z])
        if not no_vel and dt_s > 0.0:  # the velocity PID's integrator, on the ground velocity
            self.integ_xy = _limit_length(self.integ_xy + VEL_XY_I_PER_S * (vel_t[0:2] - vel[0:2]) * dt_s,
                                          VEL_XY_IMAX_M_S)
        elif no_vel:
            self.integ_xy = np.zeros(2)
        if dt_s > 0.0:
            iz = self.integ_z + VEL_Z_I_PER_S * float(vel_t[2] - vel[2]) * dt_s
            self.integ_z = min(max(iz, -VEL_Z_IMAX_M_S), VEL_Z_IMAX_M_S)
        cmd = vel_t + self.acc_d * np.asarray(ACCEL_FF_S)
        cmd[0:2] += self.integ_xy
        cmd[2] += self.integ_z
        return cmd, self.yaw_rate_d
