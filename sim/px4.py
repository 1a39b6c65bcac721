"""What PX4's commander and multicopter position controller do that a companion sees (pure).

The PX4 half of :class:`mavguide_sim.autopilot.Autopilot`, read from PX4-Autopilot ``main``
(``src/modules/commander``, ``src/modules/mc_pos_control``); every rule cites its function.

- :func:`offboard_loss_mode`: the nav_state PX4 flies when the offboard signal is lost in
  OFFBOARD: ``Failsafe::checkModeFallback`` (``failsafe/failsafe.cpp``) takes COM_OBL_RC_ACT
  (``fromOffboardLossActParam``); a Position / Altitude / Stabilized fallback without manual
  control (no RC) becomes NAV_RCL_ACT's action (``manualControlLossFallbackAction``); then
  ``FailsafeBase::getSelectedAction`` (``failsafe/framework.cpp``) falls through Hold -> RTL ->
  Land -> Descend while a mode cannot run (``modeCanRun``: Hold and RTL need a global
  position, ``ModeUtil/mode_requirements.cpp``).  No action while disarmed
  (``getSelectedAction``: ``if (!state.armed) action = None``); the action clears when its
  condition does (a fresh setpoint stream), so the vehicle goes back to OFFBOARD by itself,
  the user's intended mode, which a failsafe never changes.
- :func:`arming_refusal`: ``HealthAndArmingChecks`` ``canArm(nav_state)``: the selected mode's
  requirements (``checks/modeCheck.cpp``: offboard signal, global position; "Mode not suitable
  for arming" for Land / RTL / Descend, ``mode_req_prevent_arming``).  Commander::arm() then
  says only ``"Arming denied: Resolve system health failures first"`` (the specific reason
  goes out as an event, which a plain MAVLink client does not decode) and the ACK is
  ``MAV_RESULT_TEMPORARILY_REJECTED``.
- :class:`TakeoffHandling`: ``Takeoff/Takeoff.cpp`` ``TakeoffHandling::updateTakeoffState`` /
  ``updateRamp`` as ``MulticopterPositionControl::Run`` uses it: after arming the motors spool
  up for COM_SPOOLUP_TIME; until a setpoint asks to climb (``want_takeoff``) and the ramp has
  started, the companion's setpoints are replaced by "no thrust"; the climb-rate limit then
  ramps over MPC_TKO_RAMP_T from −g / MPC_Z_VEL_P_ACC (downwards: the vehicle only lifts off
  part-way into the ramp) to MPC_Z_VEL_MAX_UP; tilt is limited to MPC_TILTMAX_LND until the
  ramp ends.
- :class:`VelocityIntegrator`: the integral of ``PositionControl::_velocityControl`` on the velocity
  over ground, mapped onto the first-order model's velocity command (its docstring derives it).

Frames: ENU / FLU (z up), SI units.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from numpy.typing import ArrayLike

from mavguide.config import SimConfig

__all__ = ["GRAVITY_M_S2", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_P_ACC", "MPC_Z_VEL_I_ACC", "MPC_Z_VEL_P_ACC",
           "PX4_BODY_FULL_ATTITUDE", "TakeoffHandling", "TakeoffState", "VelocityIntegrator",
           "arming_refusal", "body_ned_full_attitude", "offboard_loss_mode", "prevents_arming"]

GRAVITY_M_S2 = 9.80665  # CONSTANTS_ONE_G
#: PX4's velocity PID defaults (src/modules/mc_pos_control/multicopter_position_control_gain_params.yaml):
#: P in (m/s^2) per (m/s), I in (m/s^2) per m of velocity integral
MPC_XY_VEL_P_ACC = 1.8
MPC_XY_VEL_I_ACC = 0.4
MPC_Z_VEL_P_ACC = 4.0
MPC_Z_VEL_I_ACC = 2.0
#: Hold (AUTO.LOITER) and RTL need a global position; Land only a local one (mode_requirements.cpp)
_NEEDS_GLOBAL = frozenset({"AUTO.LOITER", "AUTO.RTL", "AUTO.MISSION"})
#: modes with mode_req_prevent_arming (mode_requirements.cpp); DESCEND shows as AUTO.LAND here
_PREVENT_ARMING = frozenset({"AUTO.RTL", "AUTO.LAND", "AUTO.PRECLAND", "AUTO.FOLLOW_TARGET"})
#: COM_OBL_RC_ACT -> failsafe action (Failsafe::fromOffboardLossActParam)
_OBL_ACTION = {"position": "pos", "altitude": "alt", "stabilized": "stab", "return": "rtl",
               "land": "land", "hold": "hold"}
#: NAV_RCL_ACT -> action (Failsafe::fromNavDllOrRclActParam); "disabled": none
_RCL_ACTION = {"disabled": None, "hold": "hold", "return": "rtl", "land": "land"}
#: action -> nav_state shown in HEARTBEAT (FailsafeBase::modeFromAction); Descend as AUTO.LAND
_ACTION_MODE = {"pos": "POSCTL", "alt": "ALTCTL", "stab": "STABILIZED", "hold": "AUTO.LOITER",
                "rtl": "AUTO.RTL", "land": "AUTO.LAND"}
#: getSelectedAction's fall-through order
_FALLTHROUGH = ("pos", "alt", "stab", "hold", "rtl", "land")
#: PX4 versions whose MAV_FRAME_BODY_NED velocity is rotated by the full attitude: v1.12.0.
#: PR #17958 ("mavlink: fix offboard velocity input", 21 Jul 2021, backported to the 1.12 branch
#: as #17963) restored the yaw-only rotation of v1.11 and earlier: "with a velocity setpoint of
#: 5 m/s forward, the drone would in v1.11: fly forward with 5 m/s; v1.12: start to fly forward
#: by pitching down but then descend rapidly".  Later releases rotate by yaw only
#: (mavlink_receiver.cpp handle_message_set_position_target_local_ned).
PX4_BODY_FULL_ATTITUDE = ((1, 12, 0), (1, 12, 1))  # [from, to)


def body_ned_full_attitude(version: tuple[int, int, int]) -> bool:
    """Whether PX4 firmware ``version`` (major, minor, patch) rotates BODY_NED velocity
    setpoints by roll and pitch too (see :data:`PX4_BODY_FULL_ATTITUDE`)."""
    lo, hi = PX4_BODY_FULL_ATTITUDE
    return lo <= tuple(version) < hi


def prevents_arming(mode: str) -> bool:
    """``mode_req_prevent_arming``: arming in this mode is refused (Land, RTL, ...)."""
    return mode in _PREVENT_ARMING


def _can_run(action: str, cfg: SimConfig) -> bool:
    """``FailsafeBase::modeCanRun`` for the simulated estimates: always a local position and
    altitude; a global position only with ``sim.gps`` (home is set from it)."""
    if action in ("hold", "rtl"):
        return cfg.gps
    return True


def offboard_loss_mode(cfg: SimConfig) -> str | None:
    """The mode PX4 flies after losing the offboard signal in OFFBOARD, armed; None: no action
    (NAV_RCL_ACT disabled without RC: the vehicle goes on flying the last setpoint)."""
    action: str | None = _OBL_ACTION[cfg.offboard_loss_action]
    if not cfg.rc_link and action in ("pos", "alt", "stab"):
        # checkModeFallback: manual_control_signal_lost && manualControlFallbackAction(action)
        action = _RCL_ACTION[cfg.rc_loss_action]
    if action is None:
        return None
    for a in _FALLTHROUGH[_FALLTHROUGH.index(action):]:
        if _can_run(a, cfg):
            return _ACTION_MODE[a]
    return "AUTO.LAND"  # Descend


def arming_refusal(mode: str, cfg: SimConfig, *, offboard_signal: bool) -> str:
    """Why ``canArm`` fails in ``mode`` ("" when arming may proceed), as PX4's event says it."""
    if prevents_arming(mode):
        return "Mode not suitable for arming"
    if mode == "OFFBOARD" and not offboard_signal:
        return "No offboard signal"
    if mode in _NEEDS_GLOBAL and not cfg.gps:
        return "No valid global position estimate"
    return ""


class TakeoffState(enum.IntEnum):
    """``TakeoffState`` (``Takeoff/Takeoff.hpp``), ordered as PX4 compares them."""

    DISARMED = 0
    SPOOLUP = 1
    READY_FOR_TAKEOFF = 2
    RAMPUP = 3
    FLIGHT = 4


class TakeoffHandling:
    """PX4's smooth takeoff (``Takeoff.cpp``), pure; time ``now`` (s) is an argument.

    Parameters
    ----------
    spoolup_s
        COM_SPOOLUP_TIME (s): after arming, no thrust for this long.
    ramp_s
        MPC_TKO_RAMP_T (s): the climb-rate limit's ramp; 0: none (flight at once).
    z_vel_p_acc
        MPC_Z_VEL_P_ACC (1/s): the ramp starts at −g / this (m/s, ENU z up).
    """

    def __init__(self, spoolup_s: float, ramp_s: float, z_vel_p_acc: float) -> None:
        self.spoolup_s, self.ramp_s = float(spoolup_s), float(ramp_s)
        self.vz_init_m_s = -GRAVITY_M_S2 / max(z_vel_p_acc, 0.01)  # generateInitialRampValue
        self.state = TakeoffState.DISARMED
        self.progress = 0.0
        self._armed_since: float | None = None
        self._last_s: float | None = None

    def update(self, now: float, *, armed: bool, landed: bool, want_takeoff: bool, skip: bool) -> None:
        """``updateTakeoffState`` at ``now``; ``skip``: a mode without altitude control."""
        dt = 0.0 if self._last_s is None else max(0.0, now - self._last_s)
        self._last_s = now
        if not armed:
            self._armed_since = None
            self.state = TakeoffState.DISARMED
            return
        if self._armed_since is None:
            self._armed_since = now
        if skip:
            self.state = TakeoffState.FLIGHT
            return
        if self.state == TakeoffState.DISARMED:
            self.state = TakeoffState.SPOOLUP
        if self.state == TakeoffState.SPOOLUP and now - self._armed_since >= self.spoolup_s:
            self.state = TakeoffState.READY_FOR_TAKEOFF
        if self.state == TakeoffState.READY_FOR_TAKEOFF and want_takeoff:
            self.state = TakeoffState.RAMPUP
            self.progress = 0.0
            dt = 0.0  # the ramp starts now
        if self.state == TakeoffState.RAMPUP:
            done = self.ramp_s <= dt or self.ramp_s <= 0.0
            self.progress = 1.0 if done else self.progress + dt / self.ramp_s
            if self.progress >= 1.0:
                self.state = TakeoffState.FLIGHT
        elif self.state == TakeoffState.FLIGHT and landed:
            self.state = TakeoffState.READY_FOR_TAKEOFF

    @property
    def no_thrust(self) -> bool:
        """Not taken off yet (``< rampup``): the setpoints are replaced by "no thrust"."""
        return self.state < TakeoffState.RAMPUP

    @property
    def tilt_limited(self) -> bool:
        """``< flight``: tilt limited to MPC_TILTMAX_LND."""
        return self.state < TakeoffState.FLIGHT

    def climb_limit_m_s(self, max_up_m_s: float) -> float:
        """``updateRamp``: the upward velocity limit (m/s, ENU up; negative early in the ramp)."""
        if self.state < TakeoffState.RAMPUP:
            return self.vz_init_m_s
        if self.state == TakeoffState.RAMPUP and self.progress < 1.0:
            return self.vz_init_m_s + self.progress * (max_up_m_s - self.vz_init_m_s)
        return max_up_m_s


def horizontal_acc_limit_m_s2(tilt_deg: float) -> float:
    """Largest horizontal acceleration (m/s²) at tilt ``tilt_deg`` with thrust holding altitude."""
    return GRAVITY_M_S2 * math.tan(math.radians(tilt_deg))


class VelocityIntegrator:
    """The integral term of PX4's velocity PID, on the first-order model's velocity command (pure).

    PX4 (``src/modules/mc_pos_control/PositionControl/PositionControl.cpp``
    ``PositionControl::_velocityControl``) computes, in NED on the EKF's velocity *over ground*,

        vel_error = vel_sp − vel;  acc_sp = P·vel_error + _vel_int − D·vel_dot
        _vel_int += vel_error ⊙ I · dt

    with P = MPC_XY_VEL_P_ACC / MPC_Z_VEL_P_ACC and I = MPC_XY_VEL_I_ACC / MPC_Z_VEL_I_ACC.  The
    simulator's truth model (the paper's (3), v̇ = (K·u − v)/τ on the air velocity) stands for the
    P loop, the attitude loop and the airframe together: the command u plays the role of vel_sp in
    P·(vel_sp − vel).  Written as P·(vel_error + _vel_int / P), the integral is an offset
    c = _vel_int / P added to the velocity command, and its update is

        ċ = (I / P) · (v_sp − v_ground)         [1/s · m/s]

    so the keys ``sim.px4_vel_i_xy`` = I/P (0.4 / 1.8 = 0.2222 1/s) and ``sim.px4_vel_i_z`` (2.0 / 4.0 =
    0.5 1/s) are PX4's gain ratios, and the command is u = v_sp + c.  In steady state the ground
    velocity equals the setpoint whatever the wind or the gain K (the truth's 30 % error included);
    the integral's own pole is near −K·I/P (about 4.5 s horizontally at K = 1, 2 s vertically).

    Limits, as PX4's:

    - vertical: ``_vel_int(2)`` is clamped to ±g (``// limit thrust integral``), i.e. |c_z| ≤ g / P_z
      (2.45 m/s at the defaults);
    - horizontal: tracking anti-windup (Rundqwist): the error integrated is vel_error_xy −
      (2 / P_xy)·(acc_sp_xy − acc_sp_xy limited), the acceleration cut by the tilt limit
      (``_accelerationControl`` → ``ControlMath::limitTilt``: MPC_TILTMAX_LND in the takeoff,
      MPC_TILTMAX_AIR after it).  On the command, P·Δu is that acceleration cut, so the error
      integrated is (v_sp − v_ground) − 2·(u − u limited).

    Reset (``_control.resetIntegral()`` in ``MulticopterPositionControl::Run``): while not taken off
    (``_takeoff.getTakeoffState() < rampup``: disarmed, spooling up, waiting for a climb setpoint),
    with ground contact (``flying_but_ground_contact``), and while the position controller does not
    run (the manual modes; PX4 main resets it in that branch).  A switch between modes that all run
    the position controller (Hold, OFFBOARD, Position, Land, RTL, Takeoff) keeps it: one
    ``PositionControl`` object, one ``_vel_int``.  The derivative term is not modelled (the first-
    order model has no separate acceleration state to damp).  Frame: inertial ENU (m/s), z up.
    """

    def __init__(self, i_xy_per_s: float, i_z_per_s: float) -> None:
        self.i_xy_per_s, self.i_z_per_s = float(i_xy_per_s), float(i_z_per_s)
        #: the offset c (3,) ENU m/s added to the velocity setpoint
        self.offset_enu_m_s = np.zeros(3)
        self.c_z_max_m_s = GRAVITY_M_S2 / MPC_Z_VEL_P_ACC

    @property
    def enabled(self) -> bool:
        """Either gain is non-zero."""
        return self.i_xy_per_s > 0.0 or self.i_z_per_s > 0.0

    def reset(self) -> None:
        """``PositionControl::resetIntegral``: ``_vel_int`` = 0."""
        self.offset_enu_m_s = np.zeros(3)

    def update(self, vel_sp_enu_m_s: ArrayLike, vel_ground_enu_m_s: ArrayLike, cut_xy_m_s: ArrayLike,
               dt_s: float) -> None:
        """One cycle of ``dt_s`` (s): the setpoint (3,) and the ground velocity (3,) ENU m/s, and
        ``cut_xy_m_s`` (2,) ENU m/s, how much of the horizontal command the tilt limit removed
        (u − u limited; zeros when it did not bind)."""
        if dt_s <= 0.0:
            return
        e = np.asarray(vel_sp_enu_m_s, dtype=float).reshape(3) - np.asarray(vel_ground_enu_m_s, dtype=float)
        e[0:2] = e[0:2] - 2.0 * np.asarray(cut_xy_m_s, dtype=float).reshape(2)
        c = self.offset_enu_m_s.copy()
        c[0:2] += self.i_xy_per_s * e[0:2] * dt_s
        c[2] = min(max(c[2] + self.i_z_per_s * e[2] * dt_s, -self.c_z_max_m_s), self.c_z_max_m_s)
        self.offset_enu_m_s = c
